"""Tables keyed on a score the fast tier emits: fitting, JSON, refusals, the decision record, a target share."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from selector import (
    Calibration,
    CalibrationError,
    ConfigError,
    DNNBound,
    RewardWeights,
    calibrate,
    make_policy,
    squared_l2,
)
from selector.budget import Budget, BudgetedPolicy

HYP = settings(max_examples=40, deadline=None, database=None)
W = RewardWeights(alpha=1.0, beta=0.01)


def _pairs(n: int = 3000, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A fast tier whose error scale is exp(s / 2), and which reports s (noisily) as its score."""
    rng = np.random.default_rng(seed)
    y_slow = rng.uniform(-0.5, 0.5, (n, 2))
    log_var = rng.uniform(-9, -3, n)
    y_fast = y_slow + rng.normal(size=(n, 2)) * np.exp(log_var / 2)[:, None]
    score = log_var + rng.normal(0, 0.5, n)
    return y_fast, y_slow, score


@pytest.fixture(scope="module")
def cal() -> Calibration:
    yf, ys, s = _pairs()
    return calibrate(yf, ys, delta=0.05, M=6.78, feature="score:gap_head", scores={"gap_head": s},
                     source="fast_tier_int8.pt@sha256:0123456789abcdef", n_bins=24, min_count=50)


def test_the_table_follows_the_score_and_is_monotone(cal):
    t = cal.table
    assert t is not None and t.feature == "score:gap_head" and t.source.endswith("0123456789abcdef")
    assert all(b >= a for a, b in zip(t.values, t.values[1:], strict=False))
    # the error variance is exp(s): the table spans the range of the calibration gaps
    assert t.values[-1] / t.values[0] > 50
    lo, hi = cal.estimator("empirical").estimate(np.zeros((2, 2)), scores={"gap_head": np.array([-8.5, -3.5])})
    assert 2 * math.exp(-8.5) / 3 < lo < 3 * math.exp(-8.5) and hi > 10 * lo


def test_a_score_keyed_calibration_round_trips_through_json(cal, tmp_path):
    path = cal.save(tmp_path / "cal.json")
    data = json.loads(path.read_text())
    assert data["schema_version"] == 2 and data["table"]["feature"] == "score:gap_head"
    assert len(data["table"]["score_quantiles"]) == 201
    back = Calibration.load(path)
    assert back == cal
    s = np.linspace(-9, -3, 50)
    np.testing.assert_array_equal(back.estimator("empirical").estimate(np.zeros((50, 2)), scores={"gap_head": s}),
                                  cal.estimator("empirical").estimate(np.zeros((50, 2)), scores={"gap_head": s}))


def test_the_table_refuses_an_input_without_its_score_and_another_model(cal):
    est = cal.estimator("empirical")
    with pytest.raises(ConfigError, match="keyed on the fast tier's score 'gap_head'.*scores given: none"):
        est.estimate([0.1, 0.2])
    with pytest.raises(ConfigError, match="scores given: mirror"):
        est.estimate([0.1, 0.2], scores={"mirror": 0.3})
    with pytest.raises(ConfigError, match="not finite"):
        est.estimate([0.1, 0.2], scores={"gap_head": float("nan")})
    cal.table.check_source("fast_tier_int8.pt@sha256:0123456789abcdef")
    with pytest.raises(CalibrationError, match="recalibrate"):
        cal.table.check_source("fast_tier_int8.pt@sha256:ffffffffffffffff")
    with pytest.raises(ConfigError, match="takes no center"):
        calibrate(*_pairs()[:2], feature="score:gap_head", scores={"gap_head": _pairs()[2]}, center="mean")


def test_the_decision_record_names_the_score_and_the_table_value(cal):
    policy = make_policy("selector", estimator=cal.estimator("empirical"))
    d = policy.decide([0.1, -0.2], c_slow=0.05, weights=W, scores={"gap_head": -4.0})
    assert d.score == "score:gap_head" and d.score_value == -4.0
    assert d.loss_gap == pytest.approx(cal.table.estimate([0.1, -0.2], scores={"gap_head": -4.0}))
    assert "from score:gap_head = -4" in d.reason
    # the vectorized path makes the same choices
    s = np.linspace(-9, -3, 200)
    a = policy.actions(np.zeros((200, 2)), 0.05, W, scores={"gap_head": s})
    ds = [policy.decide([0.0, 0.0], 0.05, W, scores={"gap_head": v}).action for v in s]
    assert a.tolist() == ds
    assert 0 < a.mean() < 1 and (np.diff(a) >= 0).all()  # the higher the score, the likelier the call


def test_a_budget_wrapper_passes_the_scores_through(cal):
    base = make_policy("selector", estimator=cal.estimator("empirical"))
    b = BudgetedPolicy(base, Budget("rate", 0.5))
    d = b.decide([0.0, 0.0], 0.05, W, scores={"gap_head": -3.0}, now=0.0)
    assert d.loss_gap == pytest.approx(cal.table.estimate([0.0, 0.0], scores={"gap_head": -3.0}))


@HYP
@given(share=st.floats(0.02, 0.98))
def test_a_target_share_offloads_that_share_of_calibration_like_traffic(cal, share):
    yf, _, s = _pairs(n=4000, seed=1)  # fresh frames from the calibration distribution
    policy = make_policy("selector", estimator=cal.estimator("empirical"), target_share=share)
    a = policy.actions(yf, 0.05, W, scores={"gap_head": s})
    assert abs(a.mean() - share) < 0.04
    # the frames it offloads are those with the highest scores
    assert s[a == 1].min() >= s[a == 0].max()


def test_a_target_share_is_recorded_and_still_stops_while_unreachable(cal):
    policy = make_policy("selector", estimator=cal.estimator("empirical"), target_share=0.3)
    d = policy.decide([0.0, 0.0], 0.05, W, scores={"gap_head": -2.0})
    assert d.model == "slow" and d.target_share == 0.3 and d.score_threshold == cal.table.feature_at_share(0.3)
    assert "target slow share 30%" in d.reason
    back = type(d).from_dict(json.loads(d.to_json()))
    assert back == d
    down = policy.decide([0.0, 0.0], math.inf, W, scores={"gap_head": -2.0})
    assert down.model == "fast" and down.target_share == 0.3
    with pytest.raises(ConfigError, match="target_share"):
        make_policy("selector", estimator=DNNBound(0.1, 0.05, 1.0), target_share=0.3)  # a bound has no quantiles
    with pytest.raises(ConfigError, match="target_share"):
        make_policy("selector", estimator=cal.estimator("empirical"), target_share=1.5)


def test_a_version_1_table_has_no_quantiles_and_refuses_a_target_share():
    yf, ys, _ = _pairs(500)
    d = calibrate(yf, ys, delta=0.05).to_dict()
    d["schema_version"] = 1
    for k in ("score_quantiles", "source"):
        del d["table"][k]
    old = Calibration.from_dict(d)
    assert old.table.score_quantiles is None
    with pytest.raises(CalibrationError, match="no score quantiles"):
        old.table.feature_at_share(0.2)
    assert float(old.estimator("empirical").estimate(yf[0])) > 0
    assert squared_l2(yf[0], ys[0]) >= 0
