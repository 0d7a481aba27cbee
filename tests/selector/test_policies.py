"""Policies by name: the registry, each benchmark policy, decide() vs actions(), and the oracle's optimality."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from selector import (
    ConfigError,
    Costs,
    Decision,
    DNNBound,
    EmpiricalGap,
    FastPolicy,
    GapTable,
    LinearRegressionBound,
    OraclePolicy,
    Policy,
    RandomPolicy,
    RewardWeights,
    SelectorPolicy,
    SlowPolicy,
    UnknownNameError,
    available_policies,
    make_policy,
    register_policy,
    score_actions,
)
from selector import policies as policies_module

HYP = settings(max_examples=60, deadline=None, database=None)

W = RewardWeights(alpha=1.0, beta=0.003)
LR = LinearRegressionBound(0.1)


def _stream(n: int = 200, m: int = 4, seed: int = 0):
    rng = np.random.default_rng(seed)
    y_true = rng.uniform(0.0, 1.0, size=(n, m))
    y_slow = y_true + rng.normal(0.0, 0.01, size=(n, m))
    y_fast = y_slow * (1.0 + rng.uniform(0.0, 0.1, size=(n, m)))
    return y_fast, y_slow, y_true


def _all_policies(seed: int = 7) -> list[Policy]:
    table = GapTable("sq_norm", cuts=(0.5, 1.5), values=(0.001, 0.004, 0.02), counts=(1, 1, 1), method="isotonic")
    return [
        FastPolicy(),
        SlowPolicy(),
        RandomPolicy(p=0.4, seed=seed),
        OraclePolicy("slow"),
        OraclePolicy("true"),
        SelectorPolicy(LR),
        SelectorPolicy(DNNBound(0.1, 0.05, 0.05)),
        SelectorPolicy(EmpiricalGap(table)),
    ]


# ------------------------------------------------------------------------------------------------ registry


def test_registry_names():
    assert available_policies() == ["fast", "oracle", "random", "selector", "slow"]
    assert isinstance(make_policy("fast"), FastPolicy)
    assert isinstance(make_policy("slow"), SlowPolicy)
    r = make_policy("random", p=0.25, seed=3)
    assert isinstance(r, RandomPolicy) and r.p == 0.25 and r.seed == 3
    o = make_policy("oracle", reference="true")
    assert isinstance(o, OraclePolicy) and o.reference == "true" and o.privileged
    s = make_policy("selector", estimator=LR)
    assert isinstance(s, SelectorPolicy) and s.name == "selector:lr_bound" and not s.privileged
    for p in _all_policies():
        assert isinstance(p, Policy)


def test_make_policy_passes_a_custom_name():
    assert make_policy("selector", estimator=LR, name="mine").name == "mine"


def test_unknown_policy_lists_known_names():
    with pytest.raises(UnknownNameError) as info:
        make_policy("greedy")
    msg = str(info.value)
    assert "unknown policy 'greedy'" in msg
    assert "known: fast, oracle, random, selector, slow" in msg
    assert info.value.known == ["fast", "oracle", "random", "selector", "slow"]


@pytest.mark.parametrize(
    ("name", "kwargs", "match"),
    [
        ("fast", {"colour": "red"}, "bad arguments for policy 'fast'"),
        ("selector", {}, "bad arguments for policy 'selector'"),
        ("random", {"q": 0.5}, "bad arguments for policy 'random'"),
        ("random", {"p": 1.5}, "p must lie in"),
        ("random", {"p": -0.1}, "p must lie in"),
        ("oracle", {"reference": "human"}, "reference must be"),
    ],
)
def test_bad_policy_arguments_are_config_errors(name, kwargs, match):
    with pytest.raises(ConfigError, match=match):
        make_policy(name, **kwargs)


def test_register_policy(monkeypatch):
    monkeypatch.setattr(policies_module, "_REGISTRY", dict(policies_module._REGISTRY))
    register_policy("always_slow", SlowPolicy)
    assert "always_slow" in available_policies()
    assert isinstance(make_policy("always_slow"), SlowPolicy)
    with pytest.raises(ConfigError, match="already registered"):
        register_policy("always_slow", FastPolicy)
    register_policy("always_slow", FastPolicy, replace=True)
    assert isinstance(make_policy("always_slow"), FastPolicy)


# ------------------------------------------------------------------------------------------- fixed policies


def test_fast_and_slow():
    y = np.ones((5, 2))
    f = FastPolicy().decide(y[0], 2.5, W)
    assert f.model == "fast" and f.loss_gap is None and f.policy == "fast" and f.estimator is None
    assert f.threshold == pytest.approx(0.0075) and "always uses the fast model" in f.reason
    s = SlowPolicy().decide(y[0], 2.5, W)
    assert s.model == "slow" and s.policy == "slow"
    np.testing.assert_array_equal(FastPolicy().actions(y, 2.5, W), np.zeros(5))
    np.testing.assert_array_equal(SlowPolicy().actions(y, 2.5, W), np.ones(5))
    assert SlowPolicy().actions(y, 2.5, W).dtype == np.int8
    np.testing.assert_array_equal(SlowPolicy().actions(y, [1.0, math.inf, 0.0, math.inf, 3.0], W), [1, 0, 1, 0, 1])
    json.loads(s.to_json())


def test_negative_or_nan_c_slow_is_rejected():
    y = np.ones((3, 2))
    for p in _all_policies():
        with pytest.raises(ConfigError):
            p.actions(y, [1.0, -1.0, 1.0], W, y_slow=y, y_true=y)
        with pytest.raises(ConfigError):
            p.actions(y, math.nan, W, y_slow=y, y_true=y)
        with pytest.raises(ConfigError):
            p.decide(y[0], -1.0, W, y_slow=y[0], y_true=y[0])


# ------------------------------------------------------------------------------------------------ random


def test_random_is_seeded_and_reproducible():
    y = np.ones((1000, 2))
    a = RandomPolicy(p=0.5, seed=42).actions(y, 1.0, W)
    b = RandomPolicy(p=0.5, seed=42).actions(y, 1.0, W)
    c = RandomPolicy(p=0.5, seed=43).actions(y, 1.0, W)
    np.testing.assert_array_equal(a, b)
    assert (a != c).any()
    d1 = [RandomPolicy(p=0.5, seed=42).decide(y[0], 1.0, W).model for _ in range(3)]
    assert len(set(d1)) == 1  # a fresh instance always starts from the same draw


@pytest.mark.parametrize("p", [0.0, 0.1, 0.5, 0.9, 1.0])
def test_random_respects_p(p):
    y = np.ones((20_000, 2))
    share = RandomPolicy(p=p, seed=123).actions(y, 1.0, W).mean()
    assert abs(share - p) < 0.015  # binomial sd <= 0.0036
    if p in (0.0, 1.0):
        assert share == p


def test_random_decision_record():
    d = RandomPolicy(p=1.0, seed=0).decide([1.0], 2.0, W)
    assert d.model == "slow" and d.loss_gap is None and d.reason == "coin flip with p = 1"
    assert RandomPolicy(p=1.0).decide([1.0], math.inf, W).model == "fast"


def test_random_decide_matches_actions_with_unreachable_steps():
    y = np.ones((30, 2))
    cs = np.tile([1.0, math.inf, 1.0], 10)
    a = RandomPolicy(p=0.5, seed=3).actions(y, cs, W)
    one = RandomPolicy(p=0.5, seed=3)
    b = [one.decide(y[i], cs[i], W).action for i in range(30)]
    np.testing.assert_array_equal(a, b)


# ------------------------------------------------------------------------------------------------ oracle


def test_oracle_reference_slow_hand_computed():
    y_fast = np.array([[1.0, 1.0], [1.0, 1.0], [0.0, 0.0]])
    y_slow = np.array([[1.0, 1.25], [1.0, 1.5], [0.0, 0.0]])  # gaps 0.0625, 0.25, 0 (exact in binary)
    w = RewardWeights(alpha=1.0, beta=0.0625)  # threshold at c_slow = 2: 0.125
    o = OraclePolicy("slow")
    np.testing.assert_array_equal(o.gaps(y_fast, y_slow, None), [0.0625, 0.25, 0.0])
    np.testing.assert_array_equal(o.actions(y_fast, 2.0, w, y_slow=y_slow), [0, 1, 0])
    d = o.decide(y_fast[1], 2.0, w, y_slow=y_slow[1])
    assert d.model == "slow" and d.loss_gap == 0.25 and d.estimator == "true_gap:slow"
    assert d.policy == "oracle" and d.threshold == 0.125
    # at c_slow = 1 the threshold is 0.0625 = the first gap: equality keeps fast
    np.testing.assert_array_equal(o.actions(y_fast, [0.5, 1.0, 0.0], w, y_slow=y_slow), [1, 1, 0])
    np.testing.assert_array_equal(o.actions(y_fast, [1.0, 1.0, 0.0], w, y_slow=y_slow), [0, 1, 0])
    assert o.decide(y_fast[0], 1.0, w, y_slow=y_slow[0]).model == "fast"
    assert o.decide(y_fast[0], 0.5, w, y_slow=y_slow[0]).model == "slow"


def test_oracle_reference_true_hand_computed():
    y_true = np.array([[0.0], [0.0], [0.0]])
    y_fast = np.array([[0.5], [0.1], [0.0]])  # L_fast = 0.25, 0.01, 0
    y_slow = np.array([[0.1], [0.0], [0.3]])  # L_slow = 0.01, 0,    0.09
    o = OraclePolicy("true")
    np.testing.assert_allclose(o.gaps(y_fast, y_slow, y_true), [0.24, 0.01, -0.09])
    w = RewardWeights(alpha=1.0, beta=0.1)  # c_slow = 1 -> threshold 0.1
    np.testing.assert_array_equal(o.actions(y_fast, 1.0, w, y_slow=y_slow, y_true=y_true), [1, 0, 0])
    # with a free slow call, only the inputs where the slow model is strictly better are sent
    np.testing.assert_array_equal(o.actions(y_fast, 0.0, w, y_slow=y_slow, y_true=y_true), [1, 1, 0])
    d = o.decide(y_fast[2], 0.0, w, y_slow=y_slow[2], y_true=y_true[2])
    assert d.model == "fast" and d.loss_gap == pytest.approx(-0.09) and d.estimator == "true_gap:true"


def test_oracle_needs_its_reference():
    y = np.ones((2, 2))
    with pytest.raises(ConfigError, match="needs y_slow"):
        OraclePolicy("slow").actions(y, 1.0, W)
    with pytest.raises(ConfigError, match="needs y_slow"):
        OraclePolicy("slow").decide(y[0], 1.0, W)
    with pytest.raises(ConfigError, match="needs y_true"):
        OraclePolicy("true").actions(y, 1.0, W, y_slow=y)
    with pytest.raises(ConfigError, match="reference must be"):
        OraclePolicy("ground")  # type: ignore[arg-type]


# ---------------------------------------------------------------------------------------------- selector


def test_selector_uses_its_estimator():
    y_fast, _, _ = _stream(50)
    p = SelectorPolicy(LR)
    gaps = p.loss_gaps(y_fast)
    np.testing.assert_allclose(gaps, 0.01 * np.square(y_fast).sum(axis=1) / 1.21)
    for c in (0.0, 1.0, 2.5, 10.0):
        np.testing.assert_array_equal(p.actions(y_fast, c, W), (gaps > W.lam * c).astype(int))
    d = p.decide(y_fast[0], 2.5, W)
    assert d.loss_gap == pytest.approx(gaps[0]) and d.estimator == "lr_bound" and d.policy == "selector:lr_bound"
    assert Decision.from_dict(json.loads(d.to_json())) == d
    # the paper's example: ||y||^2 = 4 gives 0.04/1.21 = 0.0331 > 0.0075
    assert p.decide([1.0, 1.0, 1.0, 1.0], 2.5, W).model == "slow"
    assert p.decide([0.1, 0.1, 0.1, 0.1], 2.5, W).model == "fast"


def test_selector_on_scalar_outputs():
    p = SelectorPolicy(LinearRegressionBound(1.0))  # gap = y^2 / 4
    w = RewardWeights.from_lambda(1.0)
    np.testing.assert_array_equal(p.actions(np.array([1.0, 2.0, 3.0]), 1.0, w), [0, 0, 1])
    assert p.decide(3.0, 1.0, w).model == "slow" and p.decide(2.0, 1.0, w).model == "fast"


# ----------------------------------------------------------------------------------- decide() == actions()


# RandomPolicy (index 2) on unreachable steps is test_random_decide_matches_actions_with_unreachable_steps
@pytest.mark.parametrize(
    ("index", "c_slow"),
    [(i, c) for i in range(8) for c in ("const", "varying", "with_inf") if (i, c) != (2, "with_inf")],
)
def test_decide_and_actions_agree(index, c_slow):
    y_fast, y_slow, y_true = _stream(300, seed=index)
    n = y_fast.shape[0]
    rng = np.random.default_rng(100 + index)
    cs = {
        "const": np.full(n, 2.5),
        "varying": rng.uniform(0.0, 10.0, size=n),
        "with_inf": np.where(rng.random(n) < 0.3, math.inf, rng.uniform(0.0, 10.0, size=n)),
    }[c_slow]
    batch = _all_policies()[index]
    single = _all_policies()[index]  # a fresh instance: the random policy's stream starts over
    a = batch.actions(y_fast, cs, W, y_slow=y_slow, y_true=y_true)
    assert a.dtype == np.int8 and a.shape == (n,)
    b = [single.decide(y_fast[i], cs[i], W, y_slow=y_slow[i], y_true=y_true[i]).action for i in range(n)]
    np.testing.assert_array_equal(a, b)
    # the inputs are not trivial: every score-based policy sends some but not all of them
    if isinstance(batch, FastPolicy):
        assert a.sum() == 0
    elif isinstance(batch, SlowPolicy) and c_slow != "with_inf":
        assert a.all()
    else:
        assert 0 < a.sum() < n


@pytest.mark.parametrize("index", range(8))
def test_every_policy_keeps_fast_when_unreachable(index):
    y_fast, y_slow, y_true = _stream(100)
    p = _all_policies()[index]
    np.testing.assert_array_equal(p.actions(y_fast, math.inf, W, y_slow=y_slow, y_true=y_true), np.zeros(100))
    huge = RewardWeights(alpha=1.0, beta=1e-12)  # even when the slow call is all but free
    for i in range(5):
        d = p.decide(y_fast[i] * 100, math.inf, huge, y_slow=y_slow[i], y_true=y_true[i])
        assert d.model == "fast" and d.threshold == math.inf and d.c_slow == math.inf
        assert "unreachable" in d.reason
        data = json.loads(d.to_json())
        assert data["threshold"] is None and data["c_slow"] is None


# ------------------------------------------------------------------------------------- oracle is optimal


@st.composite
def streams(draw):
    n = draw(st.integers(1, 25))
    m = draw(st.integers(1, 3))
    el = st.floats(-5.0, 5.0, allow_subnormal=False)
    y_fast = draw(hnp.arrays(np.float64, (n, m), elements=el))
    y_slow = draw(hnp.arrays(np.float64, (n, m), elements=el))
    y_true = draw(hnp.arrays(np.float64, (n, m), elements=el))
    c_slow = draw(hnp.arrays(np.float64, n, elements=st.floats(0.0, 10.0, allow_subnormal=False)))
    return y_fast, y_slow, y_true, c_slow


@HYP
@given(
    stream=streams(),
    alpha=st.floats(0.1, 10.0),
    beta=st.floats(1e-4, 10.0),
    eps=st.floats(0.0, 0.9),
    delta=st.floats(0.0, 1.0),
    M=st.floats(0.0, 50.0),
    p=st.floats(0.0, 1.0),
    seed=st.integers(0, 2**16),
    reference=st.sampled_from(["slow", "true"]),
    data=st.data(),
)
def test_oracle_is_never_beaten(stream, alpha, beta, eps, delta, M, p, seed, reference, data):
    y_fast, y_slow, y_true, c_slow = stream
    n = y_fast.shape[0]
    w = RewardWeights(alpha=alpha, beta=beta)
    costs = Costs(c_fast=0.5, c_slow=1.0)
    table = GapTable("norm", cuts=(1.0, 3.0), values=(0.0, 0.5, 2.0), counts=(1, 1, 1), method="isotonic")
    others: list[Policy] = [
        FastPolicy(), SlowPolicy(), RandomPolicy(p=p, seed=seed), SelectorPolicy(LinearRegressionBound(eps)),
        SelectorPolicy(DNNBound(eps, delta, M)), SelectorPolicy(EmpiricalGap(table)),
        OraclePolicy("true" if reference == "slow" else "slow"),  # the oracle of the other reference
    ]
    kw = {"y_slow": y_slow, "y_true": y_true}

    def run(policy: Policy, actions=None):
        a = policy.actions(y_fast, c_slow, w, **kw) if actions is None else actions
        return score_actions("p", a, y_fast, y_slow, costs, w, y_true=y_true, reference=reference, c_slow=c_slow)

    oracle = run(OraclePolicy(reference))
    arbitrary = data.draw(hnp.arrays(np.int8, n, elements=st.integers(0, 1)))
    for other in [run(q) for q in others] + [run(None, arbitrary)]:
        tol = 1e-9 * (1.0 + np.abs(oracle.reward).max() + np.abs(other.reward).max())
        assert np.all(oracle.reward >= other.reward - tol)  # step by step, hence in total
        assert oracle.reward.sum() >= other.reward.sum() - n * tol


def test_oracle_gaps_hand_computed_for_both_references():
    y_fast = np.array([[1.0, 2.0], [0.5, 0.0]])
    y_slow = np.array([[0.0, 0.0], [0.5, 1.0]])
    y_true = np.array([[1.0, 1.0], [0.5, 0.0]])
    # Lemma 1: ||y_fast - y_slow||^2
    np.testing.assert_allclose(OraclePolicy("slow").gaps(y_fast, y_slow, None), [5.0, 1.0])
    # Theorem 1: ||y_fast - y_true||^2 - ||y_slow - y_true||^2 (negative where the slow answer is worse)
    np.testing.assert_allclose(OraclePolicy("true").gaps(y_fast, y_slow, y_true), [1.0 - 2.0, 0.0 - 1.0])
