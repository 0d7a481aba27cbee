"""The measured slow-tier cost: EWMA and quantile estimates, staleness, reachability, snapshots."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from selector import ConfigError, CostSnapshot, CostTracker


def test_prior_before_first_sample():
    t = CostTracker()
    assert t.estimate(now=0.0) == math.inf  # never seen the tier answer: do not offload
    assert t.n_samples == 0 and t.age(0.0) is None and t.is_stale(0.0)
    assert CostTracker(prior=0.05).estimate(now=0.0) == 0.05
    assert CostTracker(mode="quantile", prior=0.2).estimate(now=0.0) == 0.2


def test_ewma_hand_computed():
    t = CostTracker(mode="ewma", ewma_weight=0.25, prior=9.0)
    t.observe(0.100, now=1.0)
    assert t.estimate(now=1.0) == pytest.approx(0.100)  # the first sample replaces the prior
    t.observe(0.200, now=2.0)
    assert t.estimate(now=2.0) == pytest.approx(0.25 * 0.2 + 0.75 * 0.1)  # 0.125
    t.observe(0.000, now=3.0)
    assert t.estimate(now=3.0) == pytest.approx(0.75 * 0.125)  # 0.09375
    t.observe(1.0, now=4.0)
    assert t.estimate(now=4.0) == pytest.approx(0.25 + 0.75 * 0.09375)
    assert t.n_samples == 4


def test_ewma_weight_one_tracks_the_last_sample():
    t = CostTracker(ewma_weight=1.0)
    for i, x in enumerate([0.3, 0.1, 0.7]):
        t.observe(x, now=float(i))
        assert t.estimate(now=float(i)) == x


def test_quantile_over_the_window_hand_computed():
    t = CostTracker(mode="quantile", window=5, quantile=0.9)
    for i in range(1, 11):
        t.observe(float(i), now=float(i))
    # the last 5 samples are 6..10; p90 with linear interpolation: 6 + 0.9 * 4 = 9.6
    assert t.estimate(now=10.0) == pytest.approx(9.6)
    assert t.n_samples == 10
    med = CostTracker(mode="quantile", window=64, quantile=0.5)
    for i, x in enumerate([0.04, 0.01, 0.03, 0.02]):
        med.observe(x, now=float(i))
    assert med.estimate(now=4.0) == pytest.approx(0.025)
    lo = CostTracker(mode="quantile", window=3, quantile=0.0)
    for i, x in enumerate([5.0, 1.0, 2.0, 3.0]):
        lo.observe(x, now=float(i))
    assert lo.estimate(now=4.0) == 1.0  # window holds 1, 2, 3


def test_quantile_is_robust_to_one_fast_call():
    t = CostTracker(mode="quantile", window=10, quantile=0.9)
    for i in range(9):
        t.observe(0.5, now=float(i))
    t.observe(0.01, now=9.0)
    assert t.estimate(now=9.0) == pytest.approx(0.5)


def test_staleness_with_explicit_now():
    t = CostTracker(max_age=10.0)
    t.observe(0.1, now=100.0)
    assert t.age(100.0) == 0.0 and t.age(104.5) == pytest.approx(4.5)
    assert t.age(90.0) == 0.0  # a clock reading before the sample is clamped
    assert not t.is_stale(105.0)
    assert not t.is_stale(110.0)  # exactly max_age is still fresh
    assert t.is_stale(110.001)
    t.observe(0.1, now=110.5)
    assert not t.is_stale(115.0)
    # the estimate does not decay with age, staleness is only the cue to probe
    assert t.estimate(now=1e6) == pytest.approx(0.1)


def test_unreachable_after_consecutive_failures_and_recovery():
    t = CostTracker(failures_to_unreachable=3, ewma_weight=0.5)
    t.observe(0.2, now=0.0)
    t.record_failure(now=1.0, reason="timeout")
    t.record_failure(now=2.0)
    assert t.reachable and t.estimate(now=2.0) == pytest.approx(0.2)
    t.record_failure(now=3.0, reason="connection refused")
    assert not t.reachable and t.estimate(now=3.0) == math.inf
    snap = t.snapshot(now=3.0)
    assert snap.consecutive_failures == 3 and snap.last_failure == "connection refused" and not snap.reachable
    assert t.snapshot(now=3.75).last_failure_age_s == pytest.approx(0.75)  # the time of the failure is kept
    t.record_failure(now=4.0)
    assert t.estimate(now=4.0) == math.inf and t.snapshot(4.0).last_failure == "failure"
    # the next successful sample recovers, and the EWMA continues from where it was
    t.observe(0.4, now=5.0)
    assert t.reachable and t.estimate(now=5.0) == pytest.approx(0.5 * 0.4 + 0.5 * 0.2)
    assert t.snapshot(5.0).consecutive_failures == 0 and t.snapshot(5.0).last_failure is None
    assert t.snapshot(5.0).last_failure_age_s is None


def test_failures_must_be_consecutive():
    t = CostTracker(failures_to_unreachable=2)
    t.observe(0.1, now=0.0)
    t.record_failure(now=1.0)
    t.observe(0.1, now=2.0)
    t.record_failure(now=3.0)
    assert t.reachable and t.estimate(now=3.0) == pytest.approx(0.1)


def test_default_is_unreachable_after_one_failure_even_before_any_sample():
    t = CostTracker(prior=0.05)
    t.record_failure(now=0.0)
    assert t.estimate(now=0.0) == math.inf


def test_snapshot_is_json_serializable():
    t = CostTracker(mode="quantile", window=4, max_age=1.0)
    empty = t.snapshot(now=0.0).to_dict()
    assert json.loads(json.dumps(empty, allow_nan=False)) == {
        "c_slow": None, "mode": "quantile", "n_samples": 0, "age_s": None, "stale": True, "reachable": True,
        "consecutive_failures": 0, "last_failure": None, "last_failure_age_s": None,
    }
    t.observe(0.25, now=10.0)
    snap = t.snapshot(now=10.5)
    assert isinstance(snap, CostSnapshot)
    d = json.loads(json.dumps(snap.to_dict(), allow_nan=False))
    assert d["c_slow"] == 0.25 and d["age_s"] == 0.5 and d["stale"] is False and d["n_samples"] == 1
    t.record_failure(now=11.0, reason="5xx")
    d = json.loads(json.dumps(t.snapshot(now=12.0).to_dict(), allow_nan=False))
    assert d["c_slow"] is None and d["reachable"] is False and d["last_failure"] == "5xx" and d["stale"] is True
    assert d["last_failure_age_s"] == 1.0


@pytest.mark.parametrize(
    "kwargs",
    [
        {"mode": "median"},
        {"ewma_weight": 0.0},
        {"ewma_weight": 1.5},
        {"ewma_weight": math.nan},
        {"window": 0},
        {"quantile": -0.1},
        {"quantile": 1.1},
        {"max_age": 0.0},
        {"max_age": -1.0},
        {"failures_to_unreachable": 0},
        {"prior": -1.0},
        {"prior": math.nan},
    ],
)
def test_bad_parameters(kwargs):
    with pytest.raises(ConfigError):
        CostTracker(**kwargs)


@pytest.mark.parametrize("latency", [-0.1, math.nan, math.inf])
def test_bad_latency(latency):
    t = CostTracker()
    with pytest.raises(ConfigError, match="latency must be finite"):
        t.observe(latency, now=0.0)
    assert t.n_samples == 0


def test_ewma_matches_closed_form_on_a_long_series():
    rng = np.random.default_rng(0)
    xs = rng.uniform(0.01, 0.1, size=200)
    w = 0.2
    t = CostTracker(ewma_weight=w)
    for i, x in enumerate(xs):
        t.observe(float(x), now=float(i))
    # e_n = (1-w)^(n-1) x_1 + sum_{k>=2} w (1-w)^(n-k) x_k
    n = xs.size
    weights = w * (1 - w) ** (n - 1 - np.arange(n))
    weights[0] = (1 - w) ** (n - 1)
    assert t.estimate(now=float(n)) == pytest.approx(float(weights @ xs), rel=1e-12)


def test_congestion_scales_the_measured_cost_by_the_calls_sharing_the_cloud():
    from selector.cost import Congestion

    c = Congestion(weight=0.5)
    assert c.expected(0.04, 0) == pytest.approx(0.04)  # nothing measured with others in flight yet
    c.observe(0)
    c.observe(2)  # the last measured call shared the cloud with two others
    assert c.k_mean == pytest.approx(1.0)
    assert c.expected(0.04, 1) == pytest.approx(0.04)  # as loaded as the measurements were
    assert c.expected(0.04, 3) == pytest.approx(0.08)  # twice as many calls sharing: twice as long
    assert c.expected(math.inf, 3) == math.inf
    with pytest.raises(ConfigError):
        Congestion(weight=0.0)
