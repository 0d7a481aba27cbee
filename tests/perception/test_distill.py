"""The fast tier's network and its training: int8 round trip, resumable distillation, the whole protocol."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest
import torch

from perception.dataset import _CHUNK
from perception.distill import (
    DistillConfig,
    condition_weight,
    distill,
    distillation_set,
    gap_loss_fn,
    regression_loss,
)
from perception.fast_tier import (
    GAMMA,
    PHOTOMETRIC_VIEWS,
    FastTierNet,
    convert_fast_tier,
    load_fast_tier,
    prepare_qat,
    view_kinds,
)
from perception.models import build_slow, quantization_warnings_filtered
from perception.pipeline import main as train_main
from perception.pipeline import run
from perception.predictor import Predictor
from perception.preprocess import Preprocessor
from perception.train import TrainConfig
from selector import Calibration

pytestmark = pytest.mark.model


@pytest.mark.parametrize("views", [1, 2, "frame,mirror,gamma", "frame,bright"])
def test_the_int8_fast_tier_round_trips_through_its_state_dict(tmp_path, views):
    torch.manual_seed(0)
    # a photometric view's normalization travels in the state dict: another one than the default here
    m = prepare_qat(FastTierNet(hidden=16, views=views, mean=(0.5, 0.4, 0.3), std=(0.2, 0.25, 0.3)))
    x = torch.randn(8, 3, 36, 64)
    m.train()
    m(x).sum().backward()  # a training step's forward and backward work with fake quantization
    m.eval()
    with torch.no_grad():
        m(x)
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)  # the quantization deprecations are filtered, no others
        int8 = convert_fast_tier(m)
        torch.save(int8.state_dict(), tmp_path / "f.pt")
        back = load_fast_tier(tmp_path / "f.pt", hidden=16, views=views)
    with torch.inference_mode():
        a, b = int8(x), back(x)
    assert a.shape == (8, 3)
    torch.testing.assert_close(a, b)
    # the heads stay in float: the answer is not on an int8 grid
    assert isinstance(back.head, torch.nn.Linear) and isinstance(back.gap_head[0], torch.nn.Linear)
    assert back.view_kinds == view_kinds(views)
    if set(back.view_kinds) & set(PHOTOMETRIC_VIEWS):
        torch.testing.assert_close(back.pixel_std.flatten(), torch.tensor([0.2, 0.25, 0.3]))
    else:
        assert back.pixel_std is None and "pixel_std" not in back.state_dict()


def test_views_are_named_the_frame_first_and_old_counts_still_read():
    assert view_kinds(1) == view_kinds("1") == ("frame",)
    assert view_kinds(2) == view_kinds(" 2 ") == ("frame", "mirror")  # model cards before named views
    assert view_kinds("frame, gamma") == view_kinds(["frame", "gamma"]) == ("frame", "gamma")
    for bad, message in ((3, "1 or 2"), (True, "not a view count"), ("frame,blur", "unknown view"),
                         ("frame,mirror,frame", "named twice"), ("mirror,frame", "first view must be 'frame'"),
                         ([], "first view must be 'frame'")):
        with pytest.raises(ValueError, match=message):
            view_kinds(bad)
    with pytest.raises(ValueError, match="std > 0"):
        FastTierNet(views="frame,gamma", std=(0.2, 0.0, 0.2))
    assert DistillConfig(views=2).views == ("frame", "mirror")
    assert DistillConfig(views=["frame", "gamma"]) == DistillConfig(views=("frame", "gamma"))  # as JSON reads back


def test_the_gamma_view_darkens_the_pixels_and_keeps_the_answers_sign():
    torch.manual_seed(0)
    mean, std = (0.4, 0.4, 0.4), (0.25, 0.25, 0.25)
    m = FastTierNet(hidden=8, views="frame,mirror,gamma", mean=mean, std=std).eval()
    pixels = torch.rand(3, 3, 36, 64)
    x = (pixels - 0.4) / 0.25
    with torch.no_grad():
        ys, s = m.both_views(x)
        y, s1 = m.both(x)
        seen = m.view(x, "gamma") * 0.25 + 0.4
        by_hand = m.head(m.features(torch.cat([x, torch.flip(x, dims=[3]), (pixels ** GAMMA - 0.4) / 0.25])))
    torch.testing.assert_close(seen, pixels ** GAMMA)
    assert float((seen - pixels).max()) <= 1e-6 and float((seen - pixels).mean()) < -0.05  # darker, never lighter
    assert ys.shape == (3, 3, 2) and s.shape == (3,)
    # the frame's view as is, the mirror's negated back, the gamma copy's as is (its pose is the frame's)
    torch.testing.assert_close(ys[0], by_hand[:3])
    torch.testing.assert_close(ys[1], -by_hand[3:6])
    torch.testing.assert_close(ys[2], by_hand[6:])
    torch.testing.assert_close(y, ys.mean(dim=0))
    torch.testing.assert_close(s, s1)
    assert m.gap_head[0].in_features == 3 * (512 + 2)


def test_the_bright_view_lifts_the_shadows_most_and_keeps_the_answers_sign():
    torch.manual_seed(0)
    m = FastTierNet(hidden=8, views="frame,bright", mean=(0.4, 0.4, 0.4), std=(0.25, 0.25, 0.25)).eval()
    pixels = torch.rand(2, 3, 36, 64) * 0.2  # a night frame: near-black
    x = (pixels - 0.4) / 0.25
    with torch.no_grad():
        ys, _ = m.both_views(x)
        seen = m.view(x, "bright") * 0.25 + 0.4
        by_hand = m.head(m.features(torch.cat([x, (pixels ** (1 / GAMMA) - 0.4) / 0.25])))
    torch.testing.assert_close(seen, pixels ** (1 / GAMMA))
    lift = seen - pixels
    assert float(lift.min()) >= -1e-6 and float(lift.mean()) > 0.04  # lighter, never darker
    dark = pixels < 0.05
    assert float(lift[dark].mean() / pixels[dark].mean()) > float(lift[~dark].mean() / pixels[~dark].mean())
    torch.testing.assert_close(ys[1], by_hand[2:])  # the bright copy's answer as is: its pose is the frame's
    assert view_kinds("frame,mirror,bright") == ("frame", "mirror", "bright")


def _small_tier(views: int) -> FastTierNet:
    """A float fast tier with a small gap head, the same weights every call, in eval mode."""
    torch.manual_seed(0)
    return FastTierNet(hidden=8, views=views).eval()


def test_two_views_answer_the_mean_of_a_frame_and_its_mirror():
    m = _small_tier(views=2)
    x = torch.randn(3, 3, 36, 64)
    with torch.no_grad():
        y, _ = m.both(x)
        f = m.features(torch.cat([x, torch.flip(x, dims=[3])]))
        yy = m.head(f)
    torch.testing.assert_close(y, 0.5 * (yy[:3] - yy[3:]))


def test_each_view_answers_in_the_frames_orientation_and_the_answer_is_their_mean():
    m = _small_tier(views=2)
    x = torch.randn(3, 3, 36, 64)
    with torch.no_grad():
        ys, s = m.both_views(x)
        mirrored, _ = m.both_views(torch.flip(x, dims=[3]))
        y, s1 = m.both(x)
    assert ys.shape == (2, 3, 2)
    # the mirror image's own view is the frame's mirrored view, and the other way round; each answers in its
    # own frame's orientation, where d and theta change sign
    torch.testing.assert_close(mirrored[0], -ys[1])
    torch.testing.assert_close(mirrored[1], -ys[0])
    torch.testing.assert_close(y, ys.mean(dim=0))
    torch.testing.assert_close(s, s1)


@pytest.mark.parametrize("views", [1, 2])
def test_fitting_each_view_costs_at_least_the_answers_gap(views):
    m = _small_tier(views)
    x, y_slow = torch.randn(4, 3, 36, 64), 0.1 * torch.randn(4, 2)
    with torch.no_grad():
        err_a, reg_a, s_a = regression_loss(m, x, y_slow, "answer", detach_gap=False)
        err_e, reg_e, s_e = regression_loss(m, x, y_slow, "each", detach_gap=False)
        y, _ = m.both(x)
    # both report the answer's gap and rank it with the same score; only what is minimized differs
    torch.testing.assert_close(err_a, (y - y_slow).square().sum(dim=1))
    torch.testing.assert_close(err_e, err_a)
    torch.testing.assert_close(s_e, s_a)
    torch.testing.assert_close(reg_a, err_a.mean())
    if views == 1:
        torch.testing.assert_close(reg_e, reg_a)
    else:  # the mean of the views' squared errors bounds the squared error of their mean (Jensen)
        assert reg_e.item() > reg_a.item()


@pytest.mark.parametrize("view_loss", ["answer", "each"])
def test_frame_weights_make_the_loss_a_weighted_mean_of_the_frames_losses(view_loss):
    m = _small_tier(views=2)
    x, y_slow = torch.randn(4, 3, 36, 64), 0.1 * torch.randn(4, 2)
    with torch.no_grad():
        err, reg, _ = regression_loss(m, x, y_slow, view_loss, detach_gap=False)
        _, reg_ones, _ = regression_loss(m, x, y_slow, view_loss, detach_gap=False, weight=torch.full((4,), 3.0))
        # frame by frame, the loss each frame contributes alone
        alone = torch.stack([regression_loss(m, x[i:i + 1], y_slow[i:i + 1], view_loss, detach_gap=False)[1]
                             for i in range(4)])
        w = torch.tensor([2.0, 1.0, 1.0, 0.5])
        _, reg_w, _ = regression_loss(m, x, y_slow, view_loss, detach_gap=False, weight=w)
    torch.testing.assert_close(reg_ones, reg)  # equal weights, whatever their scale, change nothing
    torch.testing.assert_close(reg, alone.mean())
    torch.testing.assert_close(reg_w, (w * alone).sum() / w.sum())
    assert err.shape == (4,)


def test_a_frames_weight_is_its_conditions_and_a_weight_must_name_a_condition_of_the_frames():
    conditions = np.array(["morning", "night", "overcast", "night"])
    np.testing.assert_array_equal(condition_weight(conditions, {"night": 2.0}), [1.0, 2.0, 1.0, 2.0])
    np.testing.assert_array_equal(condition_weight(conditions, {}), [1.0] * 4)
    with pytest.raises(ValueError, match="no training frame has"):
        condition_weight(conditions, {"afternoon": 2.0})
    with pytest.raises(ValueError, match="unknown condition"):
        DistillConfig(condition_weights={"nigth": 2.0})
    for weight in (0.0, -1.0, float("inf")):
        with pytest.raises(ValueError, match="must be finite and > 0"):
            DistillConfig(condition_weights={"night": weight})


def test_the_view_loss_must_be_one_of_the_two():
    with pytest.raises(ValueError, match="view_loss"):
        DistillConfig(view_loss="mean")  # type: ignore[arg-type]


def test_the_gap_losses_prefer_a_score_that_orders_the_gaps():
    e = torch.tensor([1e-5, 1e-4, 1e-3, 1e-2])
    good, bad = torch.log(e), -torch.log(e)
    for kind in ("rank", "nll"):
        assert gap_loss_fn(kind, good, e, 0.25) < gap_loss_fn(kind, bad, e, 0.25)
    # the NLL's minimum is at s = log e, and it is 0 there
    assert gap_loss_fn("nll", torch.log(e), e, 0.25).item() == pytest.approx(0.0, abs=1e-3)


def _teacher(tmp_path):
    torch.manual_seed(0)
    path = tmp_path / "teacher.pt"
    torch.save(build_slow().state_dict(), path)
    return path, Preprocessor(32, 48)


def _cfg(tmp_path, name, **kw):
    base = dict(out=str(tmp_path / name), n_train=96, n_val=32, val_start=0, epochs=1, qat_epochs=1, batch_size=32,
                height=24, width=40, hidden=8, warmup_steps=1, checkpoint_every=2, workers=1, threads=1)
    return DistillConfig(**(base | kw))


@pytest.mark.parametrize(("augment", "weights", "views"),
                         [(0.0, {}, 2), (0.5, {}, 2), (0.0, {"night": 2.0}, 2), (0.0, {}, "frame,gamma")],
                         ids=["plain", "jitter", "night-weighted", "gamma-view"])
def test_distillation_resumes_to_the_same_weights(tmp_path, first_scene, augment, weights, views):
    """Also with photometric jitter (its draws are seeded by the step, so a resumed run jitters the same),
    with a condition weighted (the weights survive the checkpoint's configuration) and with named views
    (they survive it too, and the photometric view's normalization is the student's preprocessing)."""
    teacher, pre = _teacher(tmp_path)
    full = distill(_cfg(tmp_path, "full", augment=augment, condition_weights=weights, views=views), teacher, pre,
                   quiet=True)
    assert full is not None and [h["phase"] for h in full["history"]] == ["float", "qat"]
    assert {"mse_to_slow", "score_spearman", "score_headroom"} <= set(full["val_int8"])
    assert full["config"]["augment"] == augment and full["config"]["condition_weights"] == weights
    assert (full["jitter"] is None) == (augment == 0) and (not augment or full["jitter"]["p"] == augment)
    assert full["config"]["views"] == view_kinds(views)
    cfg = _cfg(tmp_path, "split", augment=augment, condition_weights=weights, views=views)
    assert distill(cfg, teacher, pre, quiet=True, max_steps=4) is None  # stops in the QAT phase
    assert torch.load(tmp_path / "split" / "checkpoint.pt", weights_only=True)["phase"] == "qat"
    resumed = distill(cfg, teacher, pre, quiet=True, resume=True)
    assert resumed is not None
    with quantization_warnings_filtered():  # torch's own loader of quantized tensors warns (TypedStorage)
        a = torch.load(tmp_path / "full" / "fast_tier_int8.pt", weights_only=True)
        b = torch.load(tmp_path / "split" / "fast_tier_int8.pt", weights_only=True)
    assert ("pixel_mean" in a) == bool(set(view_kinds(views)) & set(PHOTOMETRIC_VIEWS))
    if "pixel_mean" in a:
        torch.testing.assert_close(a["pixel_mean"].flatten(), torch.tensor(Preprocessor(24, 40).mean))
    for k, v in a.items():
        if isinstance(v, torch.Tensor) and v.is_floating_point():
            torch.testing.assert_close(v, b[k], rtol=1e-4, atol=1e-5)
    if weights:  # the weights reach the training: without them the same run ends elsewhere
        assert distill(_cfg(tmp_path, "plain", augment=augment), teacher, pre, quiet=True) is not None
        with quantization_warnings_filtered():
            c = torch.load(tmp_path / "plain" / "fast_tier_int8.pt", weights_only=True)
        assert not torch.allclose(a["head.weight"], c["head.weight"])
    with pytest.raises(ValueError, match="another configuration"):
        distill(_cfg(tmp_path, "split", augment=augment, condition_weights=weights, lr=1e-4), teacher, pre,
                quiet=True, resume=True)
    with pytest.raises(ValueError, match="gap_loss"):
        _cfg(tmp_path, "x", gap_loss="mse")
    with pytest.raises(ValueError, match="augment"):
        _cfg(tmp_path, "x", augment=1.5)


def test_a_run_with_the_same_teacher_weights_reuses_the_rendered_images_wherever_they_are(
        tmp_path, first_scene, monkeypatch):
    """The image cache is keyed on the teacher's weights, not on their path: ``--slow-from`` copies the slow
    model into each run folder, and a new run with the same teacher must not render 60,000 images again."""
    import shutil

    from perception import distill as module

    teacher, pre = _teacher(tmp_path)
    assert distill(_cfg(tmp_path, "a"), teacher, pre, quiet=True, max_steps=0) is None  # renders, trains nothing
    shutil.copytree(tmp_path / "a", tmp_path / "b")
    rendered: list[str] = []
    real = module.distillation_set
    monkeypatch.setattr(module, "distillation_set", lambda *a, **k: rendered.append(a[3]) or real(*a, **k))
    same = tmp_path / "copy" / "teacher.pt"
    same.parent.mkdir()
    shutil.copy(teacher, same)
    distill(_cfg(tmp_path, "b"), same, pre, quiet=True, max_steps=0)
    assert rendered == []
    torch.manual_seed(1)
    other = tmp_path / "other" / "teacher.pt"  # the same name, other weights
    other.parent.mkdir()
    torch.save(build_slow().state_dict(), other)
    distill(_cfg(tmp_path, "b"), other, pre, quiet=True, max_steps=0)
    assert rendered == ["train", "calibration"]


def _chunk(split, start, n, seed, sizes):
    """A stand-in for ``render_resized``: the same chunk for the same arguments, at once (the test is about
    which chunks get rendered and kept, not about the renderer)."""
    rng = np.random.default_rng([seed, start])
    images = [rng.integers(0, 256, (n, h, w, 3), dtype=np.uint8) for h, w in sizes]
    return images, rng.normal(size=(n, 2)).astype(np.float32), np.array(["night"] * n)


def test_an_interrupted_render_resumes_from_the_chunks_it_finished(tmp_path, monkeypatch):
    monkeypatch.setattr("perception.distill.render_resized", _chunk)  # pickled by name for the worker
    pre = Preprocessor(18, 32)
    calls = []

    def teacher(x):
        calls.append(len(x))
        if len(calls) == 2 and stop:
            raise KeyboardInterrupt
        return x.mean(axis=(2, 3))[:, :2]

    kw = dict(split="train", start=_CHUNK - 3, n=6, workers=1, quiet=True)  # two chunks of three images
    stop = True
    with pytest.raises(KeyboardInterrupt):
        distillation_set(teacher, pre, pre, **kw, parts=tmp_path / "parts")
    assert len(list((tmp_path / "parts").glob("*.npz"))) == 1
    stop, calls[:] = False, []
    resumed = distillation_set(teacher, pre, pre, **kw, parts=tmp_path / "parts")
    assert calls == [3]  # only the missing chunk was rendered
    whole = distillation_set(teacher, pre, pre, **kw)
    assert resumed.keys() == whole.keys() and len(whole["x"]) == 6
    for k in whole:
        np.testing.assert_array_equal(resumed[k], whole[k])


def test_the_protocol_runs_end_to_end_and_records_where_every_image_went(tmp_path):
    slow = TrainConfig(out=str(tmp_path / "run" / "slow"), n_train=64, n_val=16, n_test=16, epochs=1,
                       batch_size=32, height=32, width=48, warmup_steps=1, checkpoint_every=10, threads=1)
    card = run(tmp_path / "run", slow, _cfg(tmp_path, "run/fast", val_start=16), calibration=("calibration", 48, 64),
               n_test=32, threads=1, quiet=True, scene="taxinet-v1")  # the faster scene to render (first_scene)
    assert card is not None and card["scene"] == "taxinet-v1"
    assets = tmp_path / "run" / "assets"
    assert {m["architecture"] for m in card["models"].values()} == {"resnet18", "fast_tier"}
    roles = {r["role"]: r for r in card["data"]}
    assert roles["selector.calibration"] == {**roles["selector.calibration"], "split": "calibration", "start": 48,
                                             "n": 64}
    cal = Calibration.load(assets / "selector_calibration.json")
    fast = Predictor.load("fast", assets=assets)
    assert cal.table.feature == "score:gap_head" and cal.table.source == fast.identity
    assert fast.score_names == ("gap_head",) and fast.preprocessor.height == 24
    [p] = fast.predict([np.zeros((200, 360, 3), np.uint8)])
    assert set(p.scores) == {"gap_head"}
    assert card["evaluation"]["n"] == 32 and card["benchmark"]["fast_views"] == 2
    assert card["models"]["fast"]["views"] == ["frame", "mirror"] == list(fast.view_kinds)
    assert card["benchmark"]["fast_view_kinds"] == ["frame", "mirror"]
    # run again: every stage is found done, nothing is retrained
    before = (tmp_path / "run" / "fast" / "fast_tier_int8.pt").stat().st_mtime_ns
    again = run(tmp_path / "run", slow, _cfg(tmp_path, "run/fast", val_start=16), calibration=("calibration", 48, 64),
                n_test=32, threads=1, quiet=True, stages=("slow", "fast", "assets"), scene="taxinet-v1")
    assert again is not None and len(again["runs"]) == 2
    assert (tmp_path / "run" / "fast" / "fast_tier_int8.pt").stat().st_mtime_ns == before
    json.dumps(again, allow_nan=False)


def test_the_command_refuses_bad_arguments(tmp_path, capsys):
    assert train_main(["--out", str(tmp_path / "x"), "--slow-epochs", "0"]) == 2
    assert "epochs must be >= 1" in capsys.readouterr().err
    assert train_main(["--out", str(tmp_path / "x"), "--stages", "slow,paint"]) == 2
    assert "unknown stage" in capsys.readouterr().err
    for views, message in (("frame,sepia", "unknown view"), ("mirror", "first view must be 'frame'"), ("3", "1 or 2")):
        with pytest.raises(SystemExit) as exc:
            train_main(["--out", str(tmp_path / "x"), "--views", views])
        assert exc.value.code == 2 and message in capsys.readouterr().err
    assert train_main(["--out", str(tmp_path / "x"), "--slow-from", str(tmp_path / "nowhere")]) == 2
    assert "model_card.json not found" in capsys.readouterr().err
    for flag in ("--slow-augment", "--augment"):
        assert train_main(["--out", str(tmp_path / "x"), flag, "1.5"]) == 2
        assert "augment must be a probability" in capsys.readouterr().err
    for item, message in (("night", "expected CONDITION=W"), ("night=much", "expected CONDITION=W"),
                          ("dusk=2", "unknown condition"), ("night=-1", "must be finite and > 0"),
                          ("night=inf", "must be finite and > 0")):
        assert train_main(["--out", str(tmp_path / "x"), "--condition-weight", item]) == 2
        assert message in capsys.readouterr().err
    assert train_main(["--out", str(tmp_path / "x"), "--condition-weight", "night=2",
                       "--condition-weight", "night=3"]) == 2
    assert "given twice" in capsys.readouterr().err


def test_fast_init_seed_reaches_the_fast_tier_alone(tmp_path, monkeypatch, capsys):
    import perception.pipeline as pipeline

    seen = {}

    def fake_run(out, slow_cfg, fast_cfg, **kwargs):
        seen["slow"], seen["fast"] = slow_cfg, fast_cfg
        return None  # as a run stopped before its end

    monkeypatch.setattr(pipeline, "run", fake_run)
    assert train_main(["--out", str(tmp_path / "x"), "--seed", "4", "--fast-init-seed", "7"]) == 1
    assert (seen["fast"].seed, seen["fast"].init_seed, seen["slow"].seed) == (4, 7, 4)
    assert train_main(["--out", str(tmp_path / "x")]) == 1
    assert seen["fast"].init_seed is None  # then --seed seeds everything
    assert train_main(["--out", str(tmp_path / "x"), "--fast-init-seed", "-1"]) == 2
    assert "init_seed must be >= 0" in capsys.readouterr().err


def test_cached_arrays_makes_its_folder_and_reuses_what_it_wrote(tmp_path):
    from perception.distill import cached_arrays

    calls = []

    def build():
        calls.append(1)
        return {"x": np.arange(3)}

    path = tmp_path / "new" / "folder" / "pairs.npz"  # a folder that does not exist yet
    first = cached_arrays(path, build, {"k": 1})
    again = cached_arrays(path, build, {"k": 1})
    other = cached_arrays(path, build, {"k": 2})
    assert path.is_file() and len(calls) == 2
    assert first["x"].tolist() == again["x"].tolist() == other["x"].tolist() == [0, 1, 2]
