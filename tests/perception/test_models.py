"""The shipped models: they load safely, are made as the card says, beat a trivial predictor, and the fast
tier's score ranks its own gap; the selector's calibration images touch nothing else."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest
import torch
from PIL import Image

from perception.dataset import generate
from perception.models import ASSETS, MODEL_CARD, ModelCard, build_slow
from perception.predictor import Predictor
from perception.selector_calibration import CALIBRATION_IMAGES, paired_outputs
from selector import Calibration, make_policy
from selector.ranking import spearman

pytestmark = pytest.mark.model

N_TEST = 256


@pytest.fixture(scope="module")
def card() -> ModelCard:
    return ModelCard.load()


@pytest.fixture(scope="module")
def tiers() -> tuple[Predictor, Predictor]:
    return Predictor.load("fast"), Predictor.load("slow")


@pytest.fixture(scope="module")
def pairs(tiers):
    fast, slow = tiers
    return paired_outputs(fast, slow, "test", 0, N_TEST)


def _mse(a, b):
    return float(np.mean(np.square(a - b).sum(axis=1)))


def test_shipped_weights_are_small_state_dicts_loaded_safely(card):
    slow_w, fast_w = (ASSETS / card.model(k)["weights"] for k in ("slow", "fast"))
    assert slow_w.stat().st_size < 50e6 and fast_w.stat().st_size < 20e6
    state = torch.load(slow_w, map_location="cpu", weights_only=True)
    assert isinstance(state, dict) and state["fc.weight"].shape == (2, 512)
    build_slow().load_state_dict(state)
    assert not [p for p in ASSETS.glob("*.pt") if p not in (slow_w, fast_w)]  # no stale weights ship


@pytest.mark.parametrize("kind", ["fast", "slow"])
def test_the_traced_model_that_serves_computes_what_the_eager_one_does(tiers, kind):
    p = dict(zip(("fast", "slow"), tiers, strict=True))[kind]
    assert isinstance(p.model, torch.jit.ScriptModule)
    x = torch.from_numpy(p.preprocessor.batch(generate("test", 5)[0]))
    with torch.inference_mode():
        for n in (1, 2, 5):  # traced at batch 1, exact at every batch size
            torch.testing.assert_close(p.model(x[:n]), p.eager(x[:n]), rtol=1e-5, atol=1e-6)


def test_the_card_records_how_each_tier_was_made(card, tiers):
    fast, slow = tiers
    s, f = card.model("slow"), card.model("fast")
    for key in ("seed", "n_train", "epochs", "height", "width", "batch_size", "lr"):
        assert key in s["training"]["config"] and key in f["training"]["config"]
    assert len(s["training"]["history"]) == s["training"]["config"]["epochs"]
    fc = f["training"]["config"]
    assert len(f["training"]["history"]) == fc["epochs"] + fc["qat_epochs"] and fc["qat_epochs"] >= 1
    assert [h["phase"] for h in f["training"]["history"]][-1] == "qat"
    # the fast tier sees 0.6 of the slow model's side
    assert card.input_size("slow") == (90, 160) and card.input_size("fast") == (54, 96)
    assert (fast.preprocessor.height, slow.preprocessor.height) == (54, 90)
    assert f["identity"] == fast.identity and s["identity"] == slow.identity
    assert fast.score_names == ("gap_head",)
    # the trunk is int8, the heads float
    kinds = {type(m) for m in fast.eager.modules()}
    assert torch.ao.nn.intrinsic.quantized.ConvReLU2d in kinds and torch.ao.nn.quantized.Conv2d in kinds
    assert isinstance(fast.eager.head, torch.nn.Linear) and type(fast.eager.head) is torch.nn.Linear
    assert card.data["runs"] and card.data["evaluation"]["n"] >= 2000


def test_the_shipped_slow_model_is_what_its_card_says_and_slow_from_takes_it(card, tmp_path):
    """``perception/assets`` is an assets folder whose slow entry is the one the pipeline writes, so
    ``edgecloud-train --slow-from perception/assets`` reuses the shipped slow model as the teacher."""
    from perception.models import weights_identity
    from perception.pipeline import _slow_from, slow_entry
    from perception.scenes import scene_of_card

    entry = card.model("slow")
    assert weights_identity(ASSETS / entry["weights"]) == entry["identity"]  # the file the card describes
    assert entry == slow_entry(entry["training"], ASSETS / entry["weights"])  # the entry the pipeline writes
    assert entry["preprocess"]["height"] == 90 and entry["preprocess"]["width"] == 160
    assert entry["training"]["config"]["height"] == 90 and scene_of_card(MODEL_CARD) == "xplane"
    assert entry["training"]["test_mse_normalized"] < 0.0060  # the bar the 90x160 model was adopted by
    build_slow().load_state_dict(torch.load(ASSETS / entry["weights"], weights_only=True))
    record = _slow_from(ASSETS, tmp_path / "slow")
    assert record["reused_from"] == str(ASSETS) and (tmp_path / "slow" / "resnet18_taxinet_fp32.pt").is_file()
    fast = card.model("fast")
    assert fast["preprocess"]["height"] == 54 and fast["training"]["teacher"]["preprocess"]["height"] == 90
    assert card.data["evaluation"]["models"]["fast"]["all"]["mse_normalized"] < 0.00988  # the bar it was adopted by


def test_the_selector_calibration_images_touch_no_other_stage(card):
    roles = card.data["data"]
    names = {r["role"] for r in roles}
    assert {"slow.train", "slow.val", "fast.train", "fast.val", "selector.calibration", "evaluation.test"} <= names

    def overlap(a, b):
        return a["split"] == b["split"] and a["start"] < b["start"] + b["n"] and b["start"] < a["start"] + a["n"]

    cal = next(r for r in roles if r["role"] == "selector.calibration")
    for r in roles:
        if r is not cal:
            assert not overlap(cal, r), f"the selector's calibration images overlap {r['role']}"
    fitting = [r for r in roles if r["role"].endswith((".train", ".val"))]
    tests = [r for r in roles if r["role"].endswith(".test")]
    assert not any(overlap(t, f) for t in tests for f in fitting)
    # and the shipped calibration says it was fitted on exactly those images
    m = Calibration.load(ASSETS / "selector_calibration.json").metadata
    assert (m["split"], m["start"], m["n"]) == (cal["split"], cal["start"], cal["n"]) == CALIBRATION_IMAGES


def test_both_tiers_beat_a_trivial_predictor_and_the_fast_one_is_the_worse(pairs):
    y = pairs["y_true"]
    trivial = _mse(np.broadcast_to(y.mean(axis=0), y.shape), y)
    slow, fast = _mse(pairs["y_slow"], y), _mse(pairs["y_fast"], y)
    assert slow < 0.02 * trivial and fast < 0.05 * trivial
    assert fast > slow


def test_the_fast_tiers_score_ranks_its_own_gap(pairs):
    gap = np.square(pairs["y_fast"] - pairs["y_slow"]).sum(axis=1)
    assert spearman(pairs["score:gap_head"], gap) > 0.3
    night = pairs["condition"] == "night"
    assert pairs["score:gap_head"][night].mean() > pairs["score:gap_head"][~night].mean()


def test_the_shipped_calibration_belongs_to_the_shipped_fast_tier(tiers, pairs):
    fast, _ = tiers
    cal = Calibration.load(MODEL_CARD.parent / "selector_calibration.json")
    assert Calibration.from_dict(json.loads(cal.to_json())) == cal
    assert cal.M_source == "physical" and cal.finite_sample and cal.table.feature == "score:gap_head"
    cal.table.check_source(fast.identity)
    # the table is monotone and spans a wide range of expected gaps
    v = cal.table.values
    assert all(b >= a for a, b in zip(v, v[1:], strict=False)) and v[-1] > 10 * v[0]
    policy = make_policy("selector", estimator=cal.estimator("empirical"))
    a = policy.actions(pairs["y_fast"], 0.05, _weights(0.02), scores={"gap_head": pairs["score:gap_head"]})
    assert 0.05 < a.mean() < 0.95  # graded, not all or nothing


def _weights(lam):
    from selector import RewardWeights

    return RewardWeights.from_lambda(lam)


def test_predictor_serves_bytes_of_any_size_in_three_timed_stages(tiers):
    images, poses = generate("test", 3)
    y = poses.targets
    for p in tiers:
        buf = io.BytesIO()
        Image.fromarray(images[0]).resize((720, 400)).convert("L").save(buf, "JPEG")
        png = io.BytesIO()
        Image.fromarray(images[1]).save(png, "PNG")
        preds = p.predict([buf.getvalue(), png.getvalue(), images[2]])
        assert [q.model for q in preds] == [p.kind] * 3
        assert abs(preds[1].d_m / 10 - y[1, 0]) < 0.15 and abs(preds[2].theta_deg / 30 - y[2, 1]) < 0.15
        t = preds[0].timings
        assert t.batch_size == 3 and t.inference_ms > 0 and t.preprocess_ms > 0
        d = preds[0].to_dict()
        assert set(d) == {"model", "d_m", "theta_deg", "normalized", "scores", "timings"}
        assert set(d["scores"]) == set(p.score_names)
        json.dumps(d)


def test_answers_are_clipped_to_the_label_box(tiers):
    noise = np.random.default_rng(0).integers(0, 256, (8, 200, 360, 3), dtype=np.uint8)
    for p in tiers:
        y, _ = p.outputs(p.preprocessor.batch(noise))
        assert (np.abs(y[:, 0]) <= 1.0).all() and (np.abs(y[:, 1]) <= 25 / 30 + 1e-9).all()


@pytest.fixture
def engine_restored():
    before = torch.backends.quantized.engine
    yield
    torch.backends.quantized.engine = before


def test_auto_takes_x86_where_torch_has_it_and_the_next_engine_where_it_does_not(monkeypatch, engine_restored):
    from perception.engines import quant_engine
    from perception.errors import ArtifactError

    assert quant_engine("auto") == "x86" and quant_engine("onednn") == "onednn"
    with pytest.raises(ArtifactError, match="unknown quantized engine 'tpu'"):
        quant_engine("tpu")
    # an aarch64 build of torch: no x86 or fbgemm engine
    monkeypatch.setattr(type(torch.backends.quantized), "supported_engines",
                        property(lambda self: ["qnnpack", "none"]))
    assert quant_engine("auto") == "qnnpack"
    with pytest.raises(ArtifactError, match="no 'x86' quantized engine .*qnnpack"):
        quant_engine("x86")
    monkeypatch.setattr(type(torch.backends.quantized), "supported_engines", property(lambda self: ["none"]))
    with pytest.raises(ArtifactError, match="no quantized engine"):
        quant_engine("auto")


def test_the_fast_tier_runs_under_each_engine_with_nearly_the_card_engines_answers(tiers, engine_restored, x86_twin):
    """Each engine's kernels round in their own way: the answers agree to within a few thousandths of the label
    range, and a predictor keeps its own engine however the process's setting moves between calls."""
    x86 = tiers[0]
    assert x86.engine == "x86" and tiers[1].engine is None
    x = x86.preprocessor.batch(generate("test", 16, seed=3)[0])
    ref = x86.infer_tensor(x)
    for engine in [e for e in ("fbgemm", "onednn", "qnnpack") if e in torch.backends.quantized.supported_engines]:
        other = Predictor.load("fast", engine=engine)
        assert other.engine == engine and torch.backends.quantized.engine == engine
        y = other.infer_tensor(x)
        assert np.abs(y[:, :2] - ref[:, :2]).max() < 0.05  # normalized: 0.5 m, 1.5 deg
        if engine == x86_twin:  # the kernels x86 itself runs these convolutions on, on this CPU
            np.testing.assert_array_equal(y, ref)
        np.testing.assert_array_equal(x86.infer_tensor(x), ref)  # back under x86 for x86's predictor
        assert torch.backends.quantized.engine == "x86"
