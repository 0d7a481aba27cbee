"""The offline DNN scenario's scoring, on constructed pairs where the right answer is known."""

from __future__ import annotations

import numpy as np
import pytest

from scenarios.taxinet import evaluate_offline, lambda_sweep, sweep_checks
from selector import Costs, RewardWeights, calibrate


def _pairs(rng, n):
    y_true = rng.uniform(-0.8, 0.8, size=(n, 2))
    y_slow = y_true + rng.normal(0, 0.02, size=(n, 2))
    # the fast model errs more for large outputs: its error grows with ||y||
    y_fast = y_slow * (1 + rng.normal(0, 0.15, size=(n, 2)))
    return {"y_fast": y_fast, "y_slow": y_slow, "y_true": y_true}


def test_offline_scoring_orders_the_policies():
    rng = np.random.default_rng(0)
    cal_pairs, test = _pairs(rng, 4000), _pairs(rng, 6000)
    cal = calibrate(cal_pairs["y_fast"], cal_pairs["y_slow"], cal_pairs["y_true"], delta=0.05, M=6.8,
                    min_count=50, metadata={"M_observed_max": 0.2})
    costs = Costs(c_fast=0.0, c_slow=0.017)
    res = evaluate_offline(test, cal, costs, setting="t", weights=RewardWeights(1.0, 0.2), cal_pairs=cal_pairs,
                           seeds=5)
    s = res.summaries
    assert {"fast", "slow", "random", "oracle", "selector:dnn_bound", "selector:dnn_bound(M=observed)",
            "selector:empirical", "selector:empirical(theorem1)"} == set(s)
    tot = {k: v["total_reward_mean"] for k, v in s.items()}
    assert all(tot["oracle"] >= v - 1e-9 for v in tot.values())
    best = max(tot["fast"], tot["slow"], tot["random"])
    assert tot["selector:empirical"] > best
    # delta * M = 0.34 >> lambda * c_slow: the physical-M bound always offloads
    assert s["selector:dnn_bound"]["slow_share"] == 1.0
    assert s["random"]["trials"] == 5 and 0.45 < s["random"]["slow_share"] < 0.55
    h = res.headlines["selector:empirical"]
    assert h["improvement_over_best_baseline"] > 0 and h["gap_to_oracle"] >= 0
    # the cost of every step is c_fast + a * c_slow
    assert s["slow"]["mean_cost"] == pytest.approx(0.017) and s["fast"]["mean_cost"] == 0.0
    assert len(res.curves["oracle"]["mean"]) == len(res.steps)


def _scored_pairs(rng, n):
    """A fast tier that knows its error: the error scale is exp(v / 2) and the tier reports v, noisily."""
    y_true = rng.uniform(-0.8, 0.8, size=(n, 2))
    y_slow = y_true + rng.normal(0, 0.005, size=(n, 2))
    v = rng.normal(-7.5, 1.2, n)
    y_fast = y_slow + rng.normal(size=(n, 2)) * np.exp(v / 2)[:, None]
    return {"y_fast": y_fast, "y_slow": y_slow, "y_true": y_true, "score:gap_head": v + rng.normal(0, 0.4, n)}


@pytest.fixture(scope="module")
def scored():
    rng = np.random.default_rng(1)
    cal_pairs, test = _scored_pairs(rng, 4000), _scored_pairs(rng, 8000)
    cal = calibrate(cal_pairs["y_fast"], cal_pairs["y_slow"], cal_pairs["y_true"], delta=0.05, M=6.8,
                    feature="score:gap_head", scores={"gap_head": cal_pairs["score:gap_head"]}, n_bins=24,
                    min_count=50)
    return cal, cal_pairs, test


@pytest.mark.parametrize("accounting", ["lemma1", "theorem1"])
def test_both_accountings_score_against_their_reference(scored, accounting):
    cal, cal_pairs, test = scored
    costs = Costs(c_fast=0.0, c_slow=0.017)
    res = evaluate_offline(test, cal, costs, setting="t", accounting=accounting, weights=RewardWeights(1.0, 0.05),
                           cal_pairs=cal_pairs, seeds=3)
    s = res.summaries
    if accounting == "lemma1":
        # against the slow output, Slow has no loss and the oracle offloads every frame with a gap above the cut
        assert s["slow"]["mean_loss"] == 0.0
        gap = ((test["y_fast"] - test["y_slow"]) ** 2).sum(axis=1)
        assert s["oracle"]["slow_share"] == pytest.approx(np.mean(gap > 0.05 * 0.017))
    else:
        assert s["slow"]["mean_loss"] > 0
    tot = {k: v["total_reward_mean"] for k, v in s.items()}
    assert tot["oracle"] >= max(tot.values()) - 1e-12
    assert tot["selector:empirical"] > max(tot["fast"], tot["slow"], tot["random"])
    assert res.to_dict()["accounting"] == accounting
    assert s["fast"]["step_loss_p25"] <= s["fast"]["step_loss_p75"]


def test_the_lambda_sweep_grades_and_its_checks_read_it(scored):
    cal, cal_pairs, test = scored
    sweep = lambda_sweep(test, cal, Costs(c_fast=0.0, c_slow=0.017), np.logspace(-3, 1, 17), accounting="lemma1",
                         cal_pairs=cal_pairs, bootstrap=50)
    shares = [r["policies"]["selector:empirical"]["slow_share"] for r in sweep["points"]]
    assert shares[0] > 0.95 and shares[-1] < 0.05 and all(b <= a for a, b in zip(shares, shares[1:], strict=False))
    # a score that knows the error: well above random routing, below the oracle
    assert 0.6 < sweep["apgr"]["selector:empirical"] < sweep["apgr"]["oracle"]
    c = sweep_checks(sweep)  # the Lemma 1 table, scored in its own accounting
    assert c["apgr"] == sweep["apgr"]["selector:empirical"] and not c["worse_beyond_noise"]
    for r in c["at_oracle_band"]:
        assert 0.35 <= r["oracle_slow_share"] <= 0.5 and r["improvement"] > 0 and r["gap_to_oracle"] >= 0
    for r in sweep["points"]:  # the hindsight cut on the score bounds the selector and is bounded by the oracle
        p = r["policies"]
        assert p["selector:empirical"]["total_reward"] <= r["ceiling"]["total_reward"] + 1e-9
        assert r["ceiling"]["total_reward"] <= p["oracle"]["total_reward"] + 1e-9
        assert r["ceiling"]["total_reward"] >= max(p["fast"]["total_reward"], p["slow"]["total_reward"]) - 1e-9
        assert r["ceiling"]["score"] == "gap_head"
    for r in sweep["points"]:
        lo, hi = r["policies"]["selector:empirical"]["loss_ci"]
        assert 0 <= lo <= r["policies"]["selector:empirical"]["mean_loss"] <= hi


def test_theorem1_sweep_reports_what_knowing_the_slow_answer_would_earn(scored):
    cal, cal_pairs, test = scored
    costs = Costs(c_fast=0.0, c_slow=0.017)
    lams = np.logspace(-3, 1, 9)
    t1 = lambda_sweep(test, cal, costs, lams, accounting="theorem1", cal_pairs=cal_pairs, bootstrap=20)
    l1 = lambda_sweep(test, cal, costs, lams, accounting="lemma1", cal_pairs=cal_pairs, bootstrap=20)
    assert all("ceiling_knows_slow" not in r for r in l1["points"])  # in Lemma 1 it is the oracle itself
    for r in t1["points"]:
        p, k = r["policies"], r["ceiling_knows_slow"]
        assert max(p["fast"]["total_reward"], p["slow"]["total_reward"]) - 1e-9 <= k["total_reward"]
        assert k["total_reward"] <= p["oracle"]["total_reward"] + 1e-9
        # the slow model errs 5x less than the fast one here: its answer ranks the true gain better than the
        # tier's noisy score does
        assert k["total_reward"] >= r["ceiling"]["total_reward"] - 1e-9
    band = sweep_checks(t1, "selector:empirical(theorem1)")["at_oracle_band"]
    assert all(b["ceiling_knows_slow"] is not None for b in band)
