from __future__ import annotations

import json

import pytest
import torch

from perception.pipeline import main
from perception.train import TrainConfig, train

pytestmark = [pytest.mark.model, pytest.mark.usefixtures("first_scene")]  # a test below sets its own scene


def _cfg(tmp_path, name, **kw):
    return TrainConfig(**{"out": str(tmp_path / name), "n_train": 64, "n_val": 16, "n_test": 16, "epochs": 2,
                          "batch_size": 16, "height": 32, "width": 48, "warmup_steps": 2, "checkpoint_every": 3,
                          "threads": 1, **kw})


@pytest.mark.parametrize("augment", [0.0, 0.5])
def test_tiny_run_writes_weights_record_and_resumes_to_the_same_result(tmp_path, augment):
    full = train(_cfg(tmp_path, "full", augment=augment), quiet=True)
    assert full is not None
    assert len(full["history"]) == 2 and full["history"][-1]["step"] == 8
    assert full["test_mse_normalized"] > 0 and full["trivial_test_mse_normalized"] > 0
    rec = json.loads((tmp_path / "full" / "training.json").read_text())
    assert rec["config"]["n_train"] == 64 and rec["preprocess"]["height"] == 32
    assert rec["config"]["augment"] == augment
    assert (rec["jitter"] is None) == (augment == 0) and (not augment or rec["jitter"]["p"] == augment)

    cfg = _cfg(tmp_path, "split", augment=augment)
    assert train(cfg, quiet=True, max_steps=5) is None  # stops inside the second epoch
    ck = torch.load(tmp_path / "split" / "checkpoint.pt", weights_only=True)
    assert ck["step"] == 5
    resumed = train(cfg, quiet=True, resume=True)
    assert resumed is not None and resumed["history"][-1]["step"] == 8
    a = torch.load(tmp_path / "full" / "resnet18_taxinet_fp32.pt", weights_only=True)
    b = torch.load(tmp_path / "split" / "resnet18_taxinet_fp32.pt", weights_only=True)
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=1e-4, atol=1e-5)
    if augment:  # the jitter reached the batches: the same run without it ends elsewhere
        plain = train(_cfg(tmp_path, "plain"), quiet=True)
        assert plain is not None and plain["history"][0]["train_mse"] != full["history"][0]["train_mse"]


def test_resume_refuses_another_configuration_and_a_missing_checkpoint(tmp_path, capsys):
    cfg = _cfg(tmp_path, "run")
    with pytest.raises(FileNotFoundError):
        train(cfg, resume=True, quiet=True)
    train(cfg, quiet=True, max_steps=2)
    with pytest.raises(ValueError, match="another configuration"):
        train(TrainConfig(**{**cfg.__dict__, "lr": 1e-4}), resume=True, quiet=True)
    with pytest.raises(ValueError, match="augment"):
        TrainConfig(augment=1.5)
    assert main(["--out", str(tmp_path / "x"), "--slow-epochs", "0"]) == 2
    assert "epochs must be >= 1" in capsys.readouterr().err


def test_a_run_draws_its_scene_and_resumes_only_with_it(tmp_path, monkeypatch):
    import os

    from perception.pipeline import use_scene
    from perception.scenes import ENV, default_scene

    monkeypatch.delenv(ENV, raising=False)
    with use_scene(tmp_path / "a", "xplane"):
        assert default_scene() == "xplane" and os.environ[ENV] == "xplane"  # what worker processes inherit
    assert ENV not in os.environ and (tmp_path / "a" / "scene").read_text().strip() == "xplane"
    with pytest.raises(ValueError, match="started with scene 'xplane'"), use_scene(tmp_path / "a", "taxinet-v1"):
        pass
    (tmp_path / "old" / "slow").mkdir(parents=True)
    (tmp_path / "old" / "slow" / "training.json").write_text("{}")  # a run from before scenes were recorded
    with pytest.raises(ValueError, match="started with scene 'taxinet-v1'"), use_scene(tmp_path / "old", "xplane"):
        pass
    with use_scene(tmp_path / "old", "taxinet-v1"):
        pass


def test_the_training_set_rendered_by_workers_is_the_one_rendered_in_process():
    import numpy as np

    from perception.dataset import iter_generate
    from perception.preprocess import Preprocessor
    from perception.train import _render

    pre = Preprocessor(18, 32)
    n = 260  # two chunks: two jobs, so two spawned workers render them
    x, y = _render("calibration", n, 3, pre, "val", True, workers=2)
    parts = list(iter_generate("calibration", n, seed=3))
    np.testing.assert_array_equal(x, np.concatenate([np.stack([pre.resize(im) for im in ims]) for ims, _ in parts]))
    np.testing.assert_array_equal(y, np.concatenate([p.targets for _, p in parts]))
    assert x.shape == (n, 18, 32, 3)


def test_sigterm_stops_the_run_and_its_render_workers(tmp_path):
    """A run stopped by SIGTERM (a scheduler, ``kill``) unwinds as Ctrl-C does: a clear message, exit 143,
    and no render worker left behind."""
    import os
    import signal
    import subprocess
    import sys
    import time

    log = tmp_path / "stderr"
    with log.open("wb") as err:
        proc = subprocess.Popen([sys.executable, "-m", "perception.pipeline", "--out", str(tmp_path / "run"),
                                 "--stages", "slow", "--slow-n-train", "8192", "--workers", "2", "--threads", "1"],
                                stdout=subprocess.DEVNULL, stderr=err, start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while b"render train" not in log.read_bytes():
            assert proc.poll() is None and time.monotonic() < deadline, log.read_text()
            time.sleep(0.2)
        time.sleep(3)  # the workers are up and rendering
        os.kill(proc.pid, signal.SIGTERM)
        assert proc.wait(timeout=60) == 128 + signal.SIGTERM, log.read_text()
        assert "terminated; the last checkpoint is kept" in log.read_text()
        deadline = time.monotonic() + 10
        while True:  # nothing of the run's session is left
            try:
                os.killpg(proc.pid, 0)
            except ProcessLookupError:
                break
            assert time.monotonic() < deadline, "render workers outlived the run"
            time.sleep(0.2)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
