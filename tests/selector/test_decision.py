"""Theorem 1 / Lemma 1: the threshold, the strict decision, and the Decision record's JSON form."""

from __future__ import annotations

import json
import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from selector import ConfigError, Decision, RewardWeights, decide, threshold

HYP = settings(max_examples=80, deadline=None, database=None)

W = RewardWeights(alpha=1.0, beta=0.003)


# --------------------------------------------------------------------------------------------- threshold


def test_threshold_is_lambda_times_c_slow():
    assert threshold(2.5, W) == pytest.approx(0.0075)
    assert threshold(2.5, RewardWeights(alpha=2.0, beta=0.5)) == pytest.approx(0.625)
    assert threshold(0.0, W) == 0.0
    assert threshold(math.inf, W) == math.inf


@pytest.mark.parametrize("bad", [-1e-9, -1.0, math.nan])
def test_threshold_rejects_bad_c_slow(bad):
    with pytest.raises(ConfigError, match="c_slow must lie in"):
        threshold(bad, W)


# -------------------------------------------------------------------------------------------- the decision


def test_paper_example_offloads():
    d = decide(0.02, c_slow=2.5, weights=W, estimator="lr_bound")
    assert d.model == "slow" and d.use_slow and d.action == 1
    assert d.threshold == pytest.approx(0.0075)
    assert d.loss_gap == 0.02 and d.c_slow == 2.5 and d.lam == pytest.approx(0.003)
    assert d.estimator == "lr_bound" and d.policy == "selector"
    assert "0.02 > threshold 0.0075" in d.reason


def test_strict_inequality_at_and_around_threshold():
    w = RewardWeights(alpha=1.0, beta=0.5)  # threshold = 0.5 * 2 = 1.0 exactly
    thr = threshold(2.0, w)
    assert thr == 1.0
    at = decide(thr, 2.0, w)
    assert at.model == "fast" and at.action == 0  # equality keeps the fast answer
    assert "<= threshold" in at.reason
    assert decide(math.nextafter(thr, math.inf), 2.0, w).model == "slow"
    assert decide(math.nextafter(thr, -math.inf), 2.0, w).model == "fast"
    assert decide(thr + 1e-6, 2.0, w).model == "slow"
    assert decide(thr - 1e-6, 2.0, w).model == "fast"


def test_unreachable_slow_tier_keeps_fast_whatever_the_gap():
    d = decide(1e300, math.inf, W)
    assert d.model == "fast" and d.threshold == math.inf and d.c_slow == math.inf
    assert "unreachable" in d.reason


def test_free_slow_tier_offloads_any_positive_gap():
    assert decide(1e-12, 0.0, W).model == "slow"
    assert decide(0.0, 0.0, W).model == "fast"  # a zero gap does not beat a zero threshold
    assert decide(-0.1, 0.0, W).model == "fast"  # Theorem 1 gaps may be negative


def test_decide_rejects_nan_gap_and_bad_cost():
    with pytest.raises(ConfigError, match="NaN"):
        decide(math.nan, 1.0, W)
    with pytest.raises(ConfigError):
        decide(0.1, -1.0, W)
    with pytest.raises(ConfigError):
        decide(0.1, math.nan, W)


@pytest.mark.parametrize("alpha", [0.0, -1.0])
def test_non_positive_alpha_is_a_config_error(alpha):
    with pytest.raises(ConfigError):
        decide(0.1, 1.0, RewardWeights(alpha=alpha, beta=1.0))


def test_only_the_ratio_of_weights_matters():
    for gap in (0.001, 0.0074, 0.0076, 0.5):
        a = decide(gap, 2.5, RewardWeights(alpha=1.0, beta=0.003)).model
        b = decide(gap, 2.5, RewardWeights(alpha=10.0, beta=0.03)).model
        assert a == b


# --------------------------------------------------------------------------------------------------- JSON


def _assert_strict_json(text: str) -> dict:
    assert "Infinity" not in text and "NaN" not in text
    return json.loads(text)


def test_decision_json_round_trip_finite():
    d = decide(0.02, 2.5, W, estimator="lr_bound", policy="selector:lr_bound")
    data = _assert_strict_json(d.to_json())
    assert data == d.to_dict()
    assert set(data) == {"model", "loss_gap", "threshold", "c_slow", "lam", "policy", "estimator", "reason",
                         "score", "score_value", "target_share", "score_threshold"}
    assert Decision.from_dict(data) == d
    assert Decision.from_dict(d.to_dict()) == d
    scored = decide(0.02, 2.5, W, estimator="empirical", score="score:gap_head", score_value=-6.5)
    assert Decision.from_dict(_assert_strict_json(scored.to_json())) == scored
    assert "from score:gap_head = -6.5" in scored.reason


def test_decision_json_round_trip_writes_inf_as_null():
    d = decide(0.3, math.inf, W, estimator="dnn_bound")
    data = _assert_strict_json(d.to_json())
    assert data["threshold"] is None and data["c_slow"] is None
    back = Decision.from_dict(data)
    assert back.threshold == math.inf and back.c_slow == math.inf
    assert back == d


def test_decision_without_gap_round_trips():
    d = Decision("slow", None, 0.1, 1.0, 0.1, policy="slow", reason="always")
    data = _assert_strict_json(d.to_json())
    assert data["loss_gap"] is None and data["estimator"] is None
    assert Decision.from_dict(data) == d


def test_decision_from_dict_rejects_unknown_fields_and_models():
    base = decide(0.02, 2.5, W).to_dict()
    with pytest.raises(ConfigError, match="unknown decision fields"):
        Decision.from_dict({**base, "extra": 1})
    with pytest.raises(ConfigError, match="model must be"):
        Decision.from_dict({**base, "model": "medium"})


# ------------------------------------------------------------------------------------------ properties

gaps = st.floats(min_value=-10.0, max_value=10.0, allow_nan=False)
costs = st.floats(min_value=0.0, max_value=1e4, allow_nan=False)
lams = st.floats(min_value=1e-6, max_value=1e3)


@HYP
@given(g1=gaps, g2=gaps, c=costs, lam=lams)
def test_decision_monotone_in_gap(g1, g2, c, lam):
    w = RewardWeights.from_lambda(lam)
    lo, hi = sorted((g1, g2))
    assert decide(lo, c, w).action <= decide(hi, c, w).action


@HYP
@given(g=gaps, c1=costs, c2=costs, lam=lams)
def test_decision_monotone_in_c_slow(g, c1, c2, lam):
    w = RewardWeights.from_lambda(lam)
    lo, hi = sorted((c1, c2))
    assert decide(g, lo, w).action >= decide(g, hi, w).action
    assert decide(g, math.inf, w).action == 0


@HYP
@given(g=gaps, c=st.one_of(costs, st.just(math.inf)), lam=lams)
def test_decision_matches_lemma1_and_round_trips(g, c, lam):
    w = RewardWeights.from_lambda(lam)
    d = decide(g, c, w)
    assert d.use_slow == (lam * c < g)
    assert Decision.from_dict(json.loads(d.to_json())) == d
