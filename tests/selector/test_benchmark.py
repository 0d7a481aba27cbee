"""Scoring a stream: per-step rewards of Eq. 1, summaries across trials, and the paper's headline numbers."""

from __future__ import annotations

import itertools
import json
import math

import numpy as np
import pytest

from selector import (
    ConfigError,
    Costs,
    Headline,
    LinearRegressionBound,
    OraclePolicy,
    RewardWeights,
    SelectorPolicy,
    Summary,
    headline,
    score_actions,
    stream_losses,
    summarize,
)

# A 4-step log with one output: L_fast = y_fast^2 against y_slow = 0 (Lemma 1), L_slow = 0.
Y_FAST = np.array([[0.5], [0.25], [1.0], [0.0]])
Y_SLOW = np.zeros((4, 1))
COSTS = Costs(c_fast=1.0, c_slow=2.0)
W = RewardWeights(alpha=1.0, beta=0.125)  # lambda * c_slow = 0.25
# per step: a = 0 -> -L_fast - 0.125 * 1 ; a = 1 -> -0 - 0.125 * 3 = -0.375
R_FAST = np.array([-0.25 - 0.125, -0.0625 - 0.125, -1.0 - 0.125, -0.0 - 0.125])  # total -1.8125
R_SLOW = np.full(4, -0.375)  # total -1.5
ACTIONS = {
    "fast": [0, 0, 0, 0],
    "slow": [1, 1, 1, 1],
    "random": [0, 1, 0, 1],
    "oracle": [0, 0, 1, 0],  # slow iff L_fast > 0.25 (equality at step 0 keeps fast)
    "selector": [1, 0, 1, 1],
}
TOTALS = {"fast": -1.8125, "slow": -1.5, "random": -2.25, "oracle": -1.0625, "selector": -1.3125}


def _run(name):
    return score_actions(name, ACTIONS[name], Y_FAST, Y_SLOW, COSTS, W)


@pytest.mark.parametrize("name", sorted(ACTIONS))
def test_score_actions_hand_computed(name):
    run = _run(name)
    a = np.array(ACTIONS[name])
    assert run.policy == name and run.n == 4
    np.testing.assert_array_equal(run.actions, a)
    np.testing.assert_allclose(run.reward, np.where(a == 1, R_SLOW, R_FAST))
    np.testing.assert_allclose(run.loss, np.where(a == 1, 0.0, [0.25, 0.0625, 1.0, 0.0]))
    np.testing.assert_allclose(run.cost, np.where(a == 1, 3.0, 1.0))
    np.testing.assert_allclose(run.cumulative_reward, np.cumsum(run.reward))
    assert run.reward.sum() == pytest.approx(TOTALS[name])


def test_oracle_policy_reproduces_the_hand_computed_oracle():
    a = OraclePolicy("slow").actions(Y_FAST, COSTS.c_slow, W, y_slow=Y_SLOW)
    np.testing.assert_array_equal(a, ACTIONS["oracle"])
    # and no action sequence at all scores more: every one of the 2^n, scored by the benchmark's code
    best = max(score_actions("any", np.array(seq), Y_FAST, Y_SLOW, COSTS, W).reward.sum()
               for seq in itertools.product((0, 1), repeat=len(Y_FAST)))
    assert score_actions("oracle", a, Y_FAST, Y_SLOW, COSTS, W).reward.sum() == pytest.approx(best)


def test_score_actions_with_ground_truth_reference():
    y_true = np.array([[0.0], [1.0]])
    y_fast = np.array([[0.5], [0.0]])  # L_fast = 0.25, 1
    y_slow = np.array([[0.25], [0.5]])  # L_slow = 0.0625, 0.25
    lf, ls = stream_losses(y_fast, y_slow, y_true=y_true, reference="true")
    np.testing.assert_allclose(lf, [0.25, 1.0])
    np.testing.assert_allclose(ls, [0.0625, 0.25])
    w = RewardWeights(alpha=2.0, beta=0.5)
    run = score_actions("s", [1, 0], y_fast, y_slow, Costs(0.0, 1.0), w, y_true=y_true, reference="true")
    np.testing.assert_allclose(run.reward, [-2 * 0.0625 - 0.5 * 1.0, -2 * 1.0 - 0.0])
    np.testing.assert_allclose(run.loss, [0.0625, 1.0])


def test_score_actions_per_step_cost_and_precomputed_losses():
    cs = np.array([1.0, 2.0, 3.0, 4.0])
    run = score_actions("slow", [1, 1, 0, 1], Y_FAST, Y_SLOW, COSTS, W, c_slow=cs)
    np.testing.assert_allclose(run.cost, [2.0, 3.0, 1.0, 5.0])
    np.testing.assert_allclose(run.reward, [-0.25, -0.375, -1.125, -0.625])
    pre = score_actions("slow", [1, 1, 0, 1], None, None, COSTS, W, c_slow=cs,
                        loss_fast=[0.25, 0.0625, 1.0, 0.0], loss_slow=np.zeros(4))
    np.testing.assert_allclose(pre.reward, run.reward)


def test_stream_losses_lemma1_reference():
    lf, ls = stream_losses(Y_FAST, Y_SLOW)
    np.testing.assert_allclose(lf, [0.25, 0.0625, 1.0, 0.0])
    np.testing.assert_array_equal(ls, np.zeros(4))


def test_score_actions_errors():
    with pytest.raises(ConfigError, match="3 actions for 4 steps"):
        score_actions("x", [0, 1, 0], Y_FAST, Y_SLOW, COSTS, W)
    with pytest.raises(ConfigError, match="needs y_true"):
        score_actions("x", ACTIONS["slow"], Y_FAST, Y_SLOW, COSTS, W, reference="true")
    with pytest.raises(ConfigError, match="reference must be"):
        stream_losses(Y_FAST, Y_SLOW, reference="human")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="0 \\(fast\\) or 1 \\(slow\\)"):
        score_actions("x", [0, 2, 0, 1], Y_FAST, Y_SLOW, COSTS, W)


def test_score_actions_with_an_unreachable_stretch():
    cs = np.array([2.0, math.inf, math.inf, 2.0])
    run = score_actions("fast", ACTIONS["fast"], Y_FAST, Y_SLOW, COSTS, W, c_slow=cs)
    np.testing.assert_allclose(run.cost, 1.0)
    np.testing.assert_allclose(run.reward, R_FAST)


# -------------------------------------------------------------------------------------------------- summary


def test_summarize_hand_computed():
    r1 = _run("selector")  # total -1.3125, mean loss 0.0625/4, mean cost (3+1+3+3)/4, share 0.75
    y2 = Y_FAST * 2.0  # L_fast = 1, 0.25, 4, 0
    r2 = score_actions("selector", ACTIONS["selector"], y2, Y_SLOW, COSTS, W)
    # -0.375 - (0.25 + 0.125) - 0.375 - 0.375
    assert r2.reward.sum() == pytest.approx(-1.5)
    s = summarize([r1, r2])
    assert isinstance(s, Summary)
    assert (s.policy, s.trials, s.steps) == ("selector", 2, 4)
    assert s.total_reward_mean == pytest.approx((-1.3125 - 1.5) / 2)
    assert s.total_reward_std == pytest.approx(0.09375)
    assert s.total_reward_p05 == pytest.approx(-1.5 + 0.05 * 0.1875)
    assert s.total_reward_p95 == pytest.approx(-1.5 + 0.95 * 0.1875)
    assert s.mean_loss == pytest.approx((0.0625 / 4 + 0.25 / 4) / 2)
    assert s.mean_loss_std == pytest.approx((0.25 - 0.0625) / 4 / 2)
    assert s.mean_cost == pytest.approx(2.5) and s.mean_cost_std == 0.0
    assert s.slow_share == 0.75 and s.slow_share_std == 0.0
    assert json.loads(json.dumps(s.to_dict()))["total_reward_mean"] == pytest.approx(-1.40625)


def test_summarize_one_trial():
    s = summarize([_run("oracle")])
    assert s.trials == 1 and s.total_reward_mean == pytest.approx(-1.0625) and s.total_reward_std == 0.0
    assert s.total_reward_p05 == s.total_reward_p95 == pytest.approx(-1.0625)
    assert s.slow_share == 0.25


def test_summarize_errors():
    with pytest.raises(ConfigError, match="no runs"):
        summarize([])
    with pytest.raises(ConfigError, match="several policies"):
        summarize([_run("fast"), _run("slow")])
    with pytest.raises(ConfigError, match="equal length"):
        Summary.from_trials("p", 4, [1.0, 2.0], [0.1], [0.1, 0.2], [0.5, 0.5])
    with pytest.raises(ConfigError, match="non-empty"):
        Summary.from_trials("p", 4, [], [], [], [])


# ------------------------------------------------------------------------------------------------- headline


def test_headline_hand_computed():
    h = headline(TOTALS, "selector", slow_share=0.75)
    assert isinstance(h, Headline)
    assert h.best_baseline == "slow"  # -1.5 beats fast -1.8125 and random -2.25
    assert h.improvement_over_best_baseline == pytest.approx((-1.3125 - -1.5) / 1.5)  # 0.125
    assert h.gap_to_oracle == pytest.approx((-1.0625 - -1.3125) / 1.0625)  # 0.2353
    assert h.slow_share == 0.75 and h.selector == "selector"
    assert json.loads(json.dumps(h.to_dict()))["best_baseline"] == "slow"


def test_headline_from_scored_runs():
    totals = {name: float(_run(name).reward.sum()) for name in ACTIONS}
    h = headline(totals, "selector")
    assert h.improvement_over_best_baseline == pytest.approx(0.125)
    assert h.gap_to_oracle == pytest.approx(4 / 17)
    assert math.isnan(h.slow_share)


def test_headline_variants():
    # a worse selector has a negative improvement; the oracle matched has a zero gap
    h = headline({"fast": -2.0, "slow": -4.0, "oracle": -1.0, "sel": -3.0}, "sel")
    assert h.best_baseline == "fast" and h.improvement_over_best_baseline == pytest.approx(-0.5)
    assert h.gap_to_oracle == pytest.approx(2.0)
    assert headline({"fast": -2.0, "oracle": -1.0, "sel": -1.0}, "sel").gap_to_oracle == 0.0
    # no oracle in the totals, or none asked for
    assert headline({"fast": -2.0, "sel": -1.0}, "sel").gap_to_oracle is None
    assert headline({"fast": -2.0, "oracle": -1.0, "sel": -1.0}, "sel", oracle=None).gap_to_oracle is None
    # custom baselines
    h = headline({"fast": -2.0, "mine": -1.5, "sel": -1.0}, "sel", baselines=["mine"])
    assert h.best_baseline == "mine" and h.improvement_over_best_baseline == pytest.approx(1 / 3)
    # zero rewards
    assert headline({"fast": 0.0, "sel": 0.0}, "sel").improvement_over_best_baseline == 0.0
    assert headline({"fast": 0.0, "sel": 1.0}, "sel").improvement_over_best_baseline == math.inf
    assert headline({"fast": 0.0, "sel": -1.0}, "sel").improvement_over_best_baseline == -math.inf
    with pytest.raises(ConfigError, match="no realizable baseline"):
        headline({"oracle": -1.0, "sel": -2.0}, "sel")


def _lr_setting(u_low: float):
    """Section 4.1's costs and weights (c_fast = 1, c_slow = 2.5, alpha = 1, beta = 0.003), y_fast =
    y_slow * (1 + 0.1 U) with U uniform on [u_low, 1]: the paper's Property 1 with eps = 0.1."""
    rng = np.random.default_rng(0)
    n = 20_000
    y_slow = rng.uniform(0.0, 1.0, size=(n, 4))
    y_fast = y_slow * (1.0 + 0.1 * rng.uniform(u_low, 1.0, size=(n, 4)))
    costs, w = Costs(c_fast=1.0, c_slow=2.5), RewardWeights(alpha=1.0, beta=0.003)
    lf, ls = stream_losses(y_fast, y_slow)
    actions = {
        "fast": np.zeros(n, dtype=int),
        "slow": np.ones(n, dtype=int),
        "random": (rng.random(n) < 0.5).astype(int),
        "oracle": OraclePolicy().actions(y_fast, 2.5, w, y_slow=y_slow),
        "selector": SelectorPolicy(LinearRegressionBound(0.1)).actions(y_fast, 2.5, w),
    }
    totals = {k: float(score_actions(k, a, y_fast, y_slow, costs, w, loss_fast=lf, loss_slow=ls).reward.sum())
              for k, a in actions.items()}
    return headline(totals, "selector"), {k: float(a.mean()) for k, a in actions.items()}


def test_on_the_paper_setting_the_lr_bound_is_loose_and_the_selector_loses_to_fast():
    """U uniform on [0, 1], the setting of Section 4.1: the bound is the gap at U = 1, about three times the
    expected gap, so the bound-based selector offloads most inputs where the oracle offloads a sixth, and
    loses to Fast (the README's -36% over 10^5 steps; here about -26%)."""
    h, share = _lr_setting(0.0)
    assert h.best_baseline == "fast"
    assert -0.35 < h.improvement_over_best_baseline < -0.15
    assert share["selector"] > 0.7 and 0.1 < share["oracle"] < 0.25


def test_with_fast_outputs_near_the_far_end_the_lr_bound_is_tight_and_the_selector_near_the_oracle():
    """U uniform on [0.8, 1]: the bound is nearly the realized gap, so Eq. offPolLR beats every realizable
    baseline and comes within 1% of the oracle."""
    h, share = _lr_setting(0.8)
    assert h.best_baseline == "slow"
    assert h.improvement_over_best_baseline > 0.03
    assert 0 <= h.gap_to_oracle < 0.01


@pytest.mark.parametrize("actions", [[0, 0.7, 1], [0, 2, 1], [-1, 0, 1]])
def test_score_actions_refuses_actions_other_than_0_and_1(actions):
    y = np.zeros((3, 2))
    with pytest.raises(ConfigError, match="actions must be 0"):
        score_actions("p", actions, y, y, Costs(0.0, 1.0), RewardWeights(1.0, 1.0))
