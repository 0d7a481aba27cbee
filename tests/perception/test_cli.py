from __future__ import annotations

import json

import numpy as np
import pytest

from perception.cli import main
from perception.dataset import read_folder


def test_generate_split_and_sequence(tmp_path, capsys):
    assert main(["generate", "--split", "calibration", "--n", "5", "--out", str(tmp_path / "cal")]) == 0
    folder = read_folder(tmp_path / "cal")
    assert len(folder) == 5 and (folder.s >= 1700).all()
    assert main(["generate", "--sequence", "--frames", "20", "--fps", "10", "--speed", "4",
                 "--condition", "night", "--out", str(tmp_path / "run")]) == 0
    run = read_folder(tmp_path / "run")
    assert run.conditions == ["night"] * 20
    np.testing.assert_allclose(np.diff(run.s), 0.4, atol=1e-5)
    assert "wrote 20 images" in capsys.readouterr().out


def test_errors_exit_2_with_a_message(tmp_path, capsys):
    assert main(["install", "--from", str(tmp_path / "nothing"), "--assets", str(tmp_path / "a")]) == 2
    assert "run edgecloud-train" in capsys.readouterr().err
    assert main(["generate", "--sequence", "--frames", "5000", "--speed", "50", "--out", str(tmp_path / "x")]) == 2
    assert "leaves the runway" in capsys.readouterr().err
    assert main(["evaluate", "--assets", str(tmp_path / "empty")]) == 2
    assert "not found" in capsys.readouterr().err
    assert main(["evaluate", "--engine", "onednn", "--record"]) == 2  # refused before any work
    assert "the model card holds the x86 engine's figures" in capsys.readouterr().err
    assert main(["bench", "--engines", "x86,tpu"]) == 2
    err = capsys.readouterr()
    assert "unknown quantized engine 'tpu'" in err.err and "renderer" not in err.out


@pytest.mark.model
def test_bench_times_the_fast_tier_under_each_engine_beside_the_slow_model(tmp_path, capsys, x86_twin):
    import torch

    out = tmp_path / "bench.json"
    try:
        assert main(["bench", "--engines", f"auto,{x86_twin}", "--repeats", "10", "--render-n", "4",
                     "--json", str(out)]) == 0
    finally:
        torch.backends.quantized.engine = "x86"
    res = json.loads(out.read_text())
    twin = f"fast@{x86_twin}"
    assert res["engines"] == ["x86", x86_twin] and set(res["models"]) == {"slow", "fast", twin}
    assert res["engine_differences"][twin]["max_theta_deg"] == 0.0  # x86 runs these convolutions on it
    assert 0 < res["fast_over_slow_latency"] and 0 < res["models"][twin]["over_slow_latency"]
    text = capsys.readouterr().out
    assert "the fast tier's quantized engine: x86" in text and f"{twin}: latency x" in text


@pytest.mark.model
@pytest.mark.parametrize("fast", ["shipped", "ptq"])
def test_gap_analysis_prints_and_writes_every_score_in_both_accountings(tmp_path, capsys, fast):
    out = tmp_path / "gap.json"
    assert main(["gap-analysis", "--fast", fast, "--n", "96", "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    res = json.loads(out.read_text())
    assert set(res["accountings"]) == {"lemma1", "theorem1"}
    scores = set(res["accountings"]["lemma1"]["scores"])
    assert {"sq_norm", "abs_d", "abs_theta", "darkness"} <= scores
    # the shipped tier sees the mirror image already; the PTQ twin gets the mirror pass as a score
    assert ("gap_head" in scores) == (fast == "shipped") and ("mirror" in scores) == (fast == "ptq")
    for name, acc in res["accountings"].items():
        assert acc["ideal"]["headroom_recovered"] == 1.0 and acc["ideal"]["apgr"] > 0.5
        # the gap to the slow output is never negative, so no order recovers more than Slow's whole gain; the
        # gain against the truth is negative where the slow model is the worse one, and an order that calls
        # the cloud only where it gains can recover more than Slow does
        if name == "lemma1":
            assert acc["ideal"]["apgr"] <= 1.0
        assert len(acc["quantiles"]) == len(res["quantile_levels"])
    assert set(res["per_condition"]) <= {"morning", "afternoon", "overcast", "night"}
    assert "Lemma 1" in printed and "Theorem 1" in printed and "Spearman" in printed and "headroom" in printed


@pytest.mark.model
def test_evaluate_a_folder_scores_both_tiers_and_the_zero_baseline_per_condition(tmp_path, capsys):
    assert main(["generate", "--split", "test", "--n", "12", "--out", str(tmp_path / "frames")]) == 0
    out = tmp_path / "eval.json"
    assert main(["evaluate", "--folder", str(tmp_path / "frames"), "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    res = json.loads(out.read_text())
    labels = read_folder(tmp_path / "frames")
    assert res["n"] == 12 and set(res["models"]) == {"slow", "fast", "zero"}
    assert set(res["models"]["slow"]) == {"all", *labels.conditions}
    zero = res["models"]["zero"]["all"]  # independent of any model: the labels' own RMS
    assert zero["rmse_d_m"] == pytest.approx(float(np.sqrt(np.mean(labels.d ** 2))))
    assert zero["rmse_theta_deg"] == pytest.approx(float(np.sqrt(np.mean(labels.theta ** 2))))
    big = int((np.abs(labels.d) > 0.5).sum())
    for kind in ("slow", "fast"):
        r = res["models"][kind]["all"]
        assert r["sign_frames"] == big and r["sign_right"] >= 0.75 * big  # generated frames are the easy case
        assert r["rmse_d_m"] < 0.5 * zero["rmse_d_m"]
    assert "sign of d right" in printed and "zero" in printed


def test_evaluate_a_folder_without_labels_exits_2(tmp_path, capsys):
    (tmp_path / "frames").mkdir()
    assert main(["evaluate", "--folder", str(tmp_path / "frames")]) == 2
    assert "has no labels.csv" in capsys.readouterr().err


def test_side_by_side_pictures_real_frames_beside_renders_of_their_poses(tmp_path, capsys):
    from PIL import Image

    assert main(["generate", "--split", "test", "--n", "3", "--scene", "xplane", "--out", str(tmp_path / "f")]) == 0
    out = tmp_path / "sbs.png"
    assert main(["side-by-side", "--folder", str(tmp_path / "f"), "--frames", "0,2", "--scene", "xplane",
                 "--out", str(out)]) == 0
    assert Image.open(out).size == (720, 400)
    assert main(["side-by-side", "--folder", str(tmp_path / "f"), "--frames", "5", "--out", str(out)]) == 2
    assert "frames must lie in 0..2" in capsys.readouterr().err


@pytest.mark.model
def test_robustness_scores_both_tiers_on_the_same_perturbed_frames(tmp_path, capsys):
    from perception.cli import evaluate_models
    from perception.models import ASSETS

    out = tmp_path / "robust.json"
    assert main(["robustness", "--n", "24", "--perturbations", "clean,dark x0.6", "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    assert res["n"] == 24 and list(res["perturbations"]) == ["clean", "dark x0.6"]
    clean, dark = res["perturbations"]["clean"], res["perturbations"]["dark x0.6"]
    # the clean row is what evaluate measures on the same frames
    ev = evaluate_models(ASSETS, 24, 0, 2)["models"]
    for kind in ("slow", "fast"):
        assert clean[f"{kind}_rmse_d_m"] == pytest.approx(ev[kind]["all"]["rmse_d_m"], rel=1e-5)
        assert clean[f"{kind}_rmse_theta_deg"] == pytest.approx(ev[kind]["all"]["rmse_theta_deg"], rel=1e-5)
        assert dark[f"{kind}_rmse_d_m"] != clean[f"{kind}_rmse_d_m"]
    assert dark["ratio_theta"] == pytest.approx(dark["fast_rmse_theta_deg"] / dark["slow_rmse_theta_deg"])
    assert "dark x0.6" in capsys.readouterr().out


def test_robustness_refuses_unknown_perturbations_and_empty_selections(capsys):
    assert main(["robustness", "--perturbations", "clean,fisheye"]) == 2
    assert "unknown perturbation(s) ['fisheye']" in capsys.readouterr().err
    assert main(["robustness", "--n", "0"]) == 2
    assert "--n must be >= 1" in capsys.readouterr().err


def test_the_perturbations_keep_the_frame_and_are_deterministic():
    from perception.dataset import generate
    from perception.robustness import PERTURBATIONS

    frame = generate("test", 1, seed=0)[0][0]
    for name, f in PERTURBATIONS.items():
        a, b = f(frame), f(frame.copy())
        assert a.shape == frame.shape and a.dtype == np.uint8, name
        np.testing.assert_array_equal(a, b, err_msg=name)
        assert (name == "clean") == np.array_equal(a, frame), name
