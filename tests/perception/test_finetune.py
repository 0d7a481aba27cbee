"""Fine-tuning on a user's folder: the int8 round trip, the split, and one small run end to end."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from perception.fast_tier import view_kinds
from perception.finetune import qat_from_int8, split_groups
from perception.pipeline import main

pytestmark = pytest.mark.model


def test_the_int8_fast_tier_converts_back_from_its_qat_twin_exactly():
    from perception.dataset import generate
    from perception.fast_tier import convert_fast_tier
    from perception.models import ModelCard, quantization_warnings_filtered
    from perception.predictor import Predictor

    card = ModelCard.load().model("fast")
    fast = Predictor.load("fast", trace=False)
    int8 = fast.model
    images, _ = generate("test", 8)
    x = torch.from_numpy(fast.preprocessor.batch(images))
    with torch.inference_mode():
        before = int8(x).numpy()
    q = qat_from_int8(int8)
    assert sum(p.requires_grad for p in q.parameters()) > 0
    q.eval()
    q.apply(torch.ao.quantization.disable_observer)
    with torch.inference_mode(), quantization_warnings_filtered():
        emulated = q(x).numpy()
    # fake quantization emulates the int8 kernels up to their rounding of the accumulators, which compounds
    # over the 18 layers (on 64 test frames: median 0.006, largest 0.08, answers of typical size 0.46)
    err = np.abs(emulated[:, :2] - before[:, :2])
    assert np.median(err) < 0.02 and err.max() < 0.15
    again = convert_fast_tier(q)
    with torch.inference_mode():
        after = again(x).numpy()
    np.testing.assert_array_equal(after, before)
    assert view_kinds(card.get("views", 1)) == q.view_kinds == int8.view_kinds


def test_a_photometric_views_normalization_survives_the_qat_twin():
    from perception.fast_tier import FastTierNet, convert_fast_tier, prepare_qat

    torch.manual_seed(0)
    m = prepare_qat(FastTierNet(hidden=8, views="frame,mirror,gamma,bright", mean=(0.5, 0.4, 0.3),
                                std=(0.2, 0.25, 0.3)))
    x = torch.randn(4, 3, 36, 64)
    m.eval()
    with torch.no_grad():
        m(x)
    int8 = convert_fast_tier(m)
    q = qat_from_int8(int8)
    assert q.view_kinds == int8.view_kinds
    torch.testing.assert_close(q.pixel_mean, int8.pixel_mean)
    torch.testing.assert_close(q.pixel_std, int8.pixel_std)
    for kind in ("gamma", "bright"):
        torch.testing.assert_close(q.view(x, kind), int8.view(x, kind))


def test_split_keeps_episodes_and_blocks_together():
    names = [f"MWH_Runway04_morning_clear_{ep:02d}_{k:04d}.png" for ep in range(4) for k in range(100)]
    role = split_groups(names, holdout=0.3, block=25, seed=0)
    assert set(role) == {"train", "calibration", "evaluation"}
    for ep in range(4):
        for b in range(4):
            members = role[ep * 100 + b * 25:ep * 100 + (b + 1) * 25]
            assert len(set(members)) == 1  # a block of consecutive frames never straddles two parts
    held = np.mean(role != "train")
    assert 0.2 <= held <= 0.45
    np.testing.assert_array_equal(role, split_groups(names, holdout=0.3, block=25, seed=0))
    # names without an episode and index are blocks in file order
    role2 = split_groups([f"frame{k}.jpg" for k in range(60)], holdout=0.3, block=10, seed=1)
    assert all(len(set(role2[i:i + 10])) == 1 for i in range(0, 60, 10))


def test_split_refuses_a_folder_too_small_to_hold_out():
    from perception.errors import DatasetError

    with pytest.raises(DatasetError, match="at least 3"):
        split_groups([f"a_{k}.png" for k in range(20)], holdout=0.3, block=25, seed=0)


@pytest.fixture(scope="module")
def scaled_folder(tmp_path_factory):
    """A small labelled folder whose camera reads 1.5 times the cross-track distance the models expect (as
    if its lens had another field of view): something to learn that mirroring keeps."""
    from perception.dataset import generate, write_folder
    from perception.scenes import make_renderer

    r = make_renderer()
    images, poses = generate("test", 96, renderer=r)
    poses = type(poses)(poses.d * 1.5, poses.theta, poses.s, poses.condition, poses.occluder, poses.cloud)
    folder = tmp_path_factory.mktemp("user_folder")
    write_folder(folder, images, poses, d_sign=r.D_SIGN)
    return folder


@pytest.fixture(scope="module")
def finetuned(scaled_folder, tmp_path_factory):
    out = tmp_path_factory.mktemp("finetune_run")
    rc = main(["--folder", str(scaled_folder), "--from-shipped", "--out", str(out), "--ft-epochs", "6",
               "--ft-batch-size", "16", "--ft-slow-lr", "1e-4", "--ft-fast-lr", "1e-4", "--ft-replay", "0",
               "--ft-cal-synthetic", "0", "--ft-block", "8", "--n-test", "0", "--workers", "1", "--quiet"])
    assert rc == 0
    return out / "finetune" / "assets"


def test_finetuning_learns_the_folder_in_both_tiers(finetuned):
    held = json.loads((finetuned / "model_card.json").read_text())["finetune"]["heldout"]["models"]
    for kind in ("slow", "fast"):
        base, new = held[f"base.{kind}"]["all"]["rmse_d_m"], held[f"finetuned.{kind}"]["all"]["rmse_d_m"]
        assert new < 0.75 * base, (kind, base, new)


def test_finetuned_assets_load_install_and_say_what_they_used(finetuned, scaled_folder, tmp_path, capsys):
    from perception.cli import main as perception_main
    from perception.predictor import Predictor
    from selector import Calibration

    card = json.loads((finetuned / "model_card.json").read_text())
    ft = card["finetune"]
    split = json.loads((finetuned / "split.json").read_text())
    parts = [set(split[r]) for r in ("train", "calibration", "evaluation")]
    assert sum(len(p) for p in parts) == 96 and len(set().union(*parts)) == 96
    assert ft["frames"] == {r: len(split[r]) for r in ("train", "calibration", "evaluation")}
    assert {d["role"] for d in card["data"]} >= {"finetune.train", "finetune.calibration", "finetune.evaluation"}
    cal = Calibration.load(finetuned / "selector_calibration.json")
    fast = Predictor.load("fast", assets=finetuned)
    assert cal.table is not None and cal.table.source == fast.identity == card["models"]["fast"]["identity"]
    assert card["selector_calibration"]["sources"] == [
        {"images": "folder", "folder": str(scaled_folder), "n": ft["frames"]["calibration"]}]
    dest = tmp_path / "installed"
    assert perception_main(["install", "--from", str(finetuned), "--assets", str(dest)]) == 0
    assert (dest / "fast_tier_int8.pt").read_bytes() == (finetuned / "fast_tier_int8.pt").read_bytes()
    # and the installed pair evaluates on the user's folder like any other
    assert perception_main(["evaluate", "--folder", str(scaled_folder), "--assets", str(dest)]) == 0
    assert "fast tier's RMSE vs the slow model's" in capsys.readouterr().out


def test_finetune_refuses_bad_input_with_a_message(tmp_path, capsys):
    assert main(["--from-shipped", "--out", str(tmp_path / "o")]) == 2
    assert "--from-shipped needs --folder" in capsys.readouterr().err
    assert main(["--folder", str(tmp_path / "nowhere"), "--from-shipped", "--out", str(tmp_path / "o")]) == 2
    assert "no labels.csv" in capsys.readouterr().err
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "labels.csv").write_text("image_filename,distance_to_centerline_meters\nx.png,1\n")
    assert main(["--folder", str(bad), "--from-shipped", "--out", str(tmp_path / "o")]) == 2
    assert "heading_error_degrees" in capsys.readouterr().err
