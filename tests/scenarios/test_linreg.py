from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from scenarios import linreg_cli
from scenarios.linreg import (
    LinRegConfig,
    SyntheticTask,
    fit_least_squares,
    leverage_coreset,
    leverage_scores,
    parse_placement,
    readings_of_an_improvement,
    run,
)
from selector import Costs, LinearRegressionBound, RewardWeights, make_policy, squared_l2
from selector.benchmark import score_actions


def test_leverage_scores_sum_to_rank_and_lie_in_unit_interval():
    x = np.random.default_rng(0).standard_normal((500, 4))
    lev = leverage_scores(x)
    assert lev.shape == (500,)
    assert lev.sum() == pytest.approx(5.0)  # rank of [x, 1]
    assert (lev > 0).all() and (lev <= 1 + 1e-12).all()
    # an outlying row has a large leverage
    x[0] = 50.0
    assert leverage_scores(x).argmax() == 0


def test_least_squares_recovers_noise_free_coefficients():
    rng = np.random.default_rng(1)
    A, b = rng.normal(size=(3, 4)) * 0.05, np.array([0.4, 0.5, 0.6])
    x = rng.standard_normal((200, 4))
    m = fit_least_squares(x, x @ A.T + b)
    np.testing.assert_allclose(m.A, A, atol=1e-10)
    np.testing.assert_allclose(m.b, b, atol=1e-10)
    # the weighted fit with any positive weights is exact too
    m_w = fit_least_squares(x, x @ A.T + b, weights=rng.uniform(0.1, 3, size=200))
    np.testing.assert_allclose(m_w.A, A, atol=1e-10)


def test_leverage_coreset_fit_approaches_the_full_fit_as_it_grows():
    rng = np.random.default_rng(2)
    task = SyntheticTask.make(0)
    x = task.inputs(rng, 50_000)
    y = task.outputs(rng, x)
    full = fit_least_squares(x, y)
    errs = []
    for k in (20, 200, 5000):
        idx, w = leverage_coreset(x, k, np.random.default_rng(3))
        assert idx.shape == (k,) and (w > 0).all()
        errs.append(np.abs(fit_least_squares(x[idx], y[idx], w).A - full.A).max())
    assert errs[2] < errs[1] < errs[0]
    assert errs[2] < 0.01


def test_paper_setting_satisfies_eq_coresetLR_and_the_bound_covers_every_gap():
    res = run(LinRegConfig(setting="paper", trials=1, steps=2000, n_train=5000, n_calibration=5000))
    assert res.measured["share_one_sided_relation_holds"] == 1.0
    assert 0.095 < res.calibration.epsilon <= 0.1 + 1e-12
    # On fresh samples of the same generator, Eq. offPolLR bounds every realized gap.
    from scenarios.linreg import _Models

    cfg = LinRegConfig(setting="paper", n_train=5000)
    _, yf, ys = _Models(cfg).outputs(np.random.default_rng(9), 5000)
    bound = LinearRegressionBound(0.1).estimate(yf)
    assert (squared_l2(yf, ys) <= bound + 1e-15).all()


def test_far_placement_makes_the_bound_exact_so_the_selector_is_the_oracle():
    res = run(LinRegConfig(setting="paper", placement="far", trials=2, steps=5000, n_train=5000,
                           n_calibration=2000, budget_rate=None))
    s = res.summaries
    assert s["selector:lr_bound"]["total_reward_mean"] == pytest.approx(s["oracle"]["total_reward_mean"], rel=1e-9)
    assert s["selector:lr_bound"]["slow_share"] == pytest.approx(s["oracle"]["slow_share"])


def test_small_coreset_run_orders_oracle_then_selector_then_best_baseline():
    res = run(LinRegConfig(setting="coreset", trials=3, steps=20_000, n_calibration=10_000))
    tot = {n: s["total_reward_mean"] for n, s in res.summaries.items()}
    best = max(tot["fast"], tot["slow"], tot["random"])
    assert tot["oracle"] >= tot["selector:empirical"] > best
    # the oracle is never beaten by anything on the same streams
    assert all(tot["oracle"] >= v - 1e-9 for v in tot.values())
    h = res.headlines["selector:empirical"]
    assert h["improvement_over_best_baseline"] > 0.03
    assert 0 <= h["gap_to_oracle"] < 0.15
    # a real coreset errs on both sides of the slow output, so Eq. coresetLR fails on most inputs
    assert res.measured["share_one_sided_relation_holds"] < 0.1
    # the shipped epsilon is the conformal rank: at or just above the empirical (1 - delta) quantile
    q = res.measured["epsilon_two_sided_at_delta"]
    assert q - 1e-12 <= res.calibration.epsilon <= q * 1.01


def test_budget_rate_holds_in_the_benchmark():
    cfg = LinRegConfig(setting="coreset", trials=2, steps=20_000, budget_rate=0.05, n_calibration=5000)
    res = run(cfg)
    name = "selector:empirical+budget:rate=0.05"
    assert res.summaries[name]["slow_share"] <= 0.05 + 5 / cfg.steps
    assert res.summaries[name]["total_reward_mean"] > res.summaries["fast"]["total_reward_mean"]


_PAPER_W = RewardWeights(alpha=1.0, beta=0.003)
_PAPER_COSTS = Costs(c_fast=1.0, c_slow=2.5)


def _totals(y_fast, y_slow, actions_by_policy, reference="slow", y_true=None):
    return {name: float(score_actions(name, a, y_fast, y_slow, _PAPER_COSTS, _PAPER_W, y_true=y_true,
                                      reference=reference).reward.sum())
            for name, a in actions_by_policy.items()}


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), scale=st.floats(1e-4, 10.0), p=st.floats(0.0, 1.0))
def test_no_policy_beats_a_baseline_by_100_percent_under_the_standard_reading(seed, scale, p):
    rng = np.random.default_rng(seed)
    n = 200
    y_slow = rng.uniform(0, 1, (n, 4))
    y_fast = y_slow + scale * rng.standard_normal((n, 4))
    y_true = y_slow + scale * rng.standard_normal((n, 4))
    acts = {"fast": np.zeros(n), "slow": np.ones(n), "random": (rng.random(n) < 0.5) * 1.0,
            "sel": (rng.random(n) < p) * 1.0}
    for reference in ("slow", "true"):
        tot = _totals(y_fast, y_slow, acts, reference, y_true)
        r = readings_of_an_improvement(tot, "sel", c_fast=1.0, c_slow=2.5)
        assert all(v < r["standard_bound"] for v in r["standard"].values())
        if reference == "slow":  # Slow has loss 0 against itself: the selector-relative ceiling holds
            assert r["selector_relative"]["slow"] <= r["selector_relative_ceiling"]["slow"] + 1e-12
    assert r["selector_relative_ceiling"] == {"fast": None, "slow": pytest.approx(2.5), "random": None}


def test_against_fast_the_selector_relative_reading_has_no_ceiling():
    # Property 1 at the far placement, outputs in [0.95, 1]^4: the gap (about 0.038) exceeds lambda * c_slow
    # (0.0075) on every input, so the bound-based selector calls Slow every time
    rng = np.random.default_rng(0)
    y_slow = rng.uniform(0.95, 1.0, (5000, 4))
    y_fast = y_slow * 1.1
    sel = make_policy("selector", estimator=LinearRegressionBound(0.1))
    acts = {"fast": np.zeros(len(y_fast)), "slow": np.ones(len(y_fast)), "random": rng.random(len(y_fast)) < 0.5,
            "selector:lr_bound": sel.actions(y_fast, 2.5, _PAPER_W)}
    tot = _totals(y_fast, y_slow, {k: np.asarray(v, dtype=float) for k, v in acts.items()})
    r = readings_of_an_improvement(tot, "selector:lr_bound", c_fast=1.0, c_slow=2.5)
    assert r["selector_relative"]["fast"] == pytest.approx(2.91, abs=0.02)  # past the 250% of the Slow reading
    assert r["standard"]["fast"] == pytest.approx(0.745, abs=0.01)  # the standard reading stays below 100%


def test_the_printed_explanation_states_the_readings_of_the_run(capsys):
    res = run(LinRegConfig(trials=1, steps=1000, n_train=2000, n_calibration=1000))
    text = linreg_cli._explain(res)
    pc = res.paper_comparison
    assert f"{100 * pc['standard']['slow']:+.1f}% vs slow" in text
    assert f"{100 * pc['selector_relative']['slow']:+.1f}% vs slow (ceiling 250.0%)" in text
    assert "vs fast (no ceiling)" in text
    assert "below 100%" in text and "(R_sel - R_B)/|R_sel|" in text


def test_placement_parsing():
    rng = np.random.default_rng(0)
    assert (parse_placement("far")(rng, (3,)) == 1).all()
    u = parse_placement("beta:2,1")(rng, (10_000,))
    assert 0 <= u.min() and u.max() <= 1 and u.mean() == pytest.approx(2 / 3, abs=0.02)
    for bad in ("beta:1", "beta:-1,2", "gauss"):
        with pytest.raises(ValueError):
            parse_placement(bad)


@pytest.mark.parametrize("kwargs", [{"setting": "other"}, {"trials": 0}, {"coreset_size": 3},
                                    {"budget_rate": 2.0}, {"delta": 1.0}, {"epsilon": 1.5}])
def test_config_rejects_bad_values(kwargs):
    with pytest.raises(ValueError):
        LinRegConfig(**kwargs)


def test_cli_writes_report_and_figures(tmp_path, capsys):
    rc = linreg_cli.main(["--trials", "2", "--steps", "2000", "--n-train", "3000", "--n-calibration", "2000",
                          "--out", str(tmp_path), "--quiet"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "selector:empirical" in out and "oracle" in out and "245.4%" in out
    summary = json.loads((tmp_path / "linreg_summary.json").read_text())
    assert set(summary) == {"paper-uniform", "coreset"}
    pol = summary["coreset"]["policies"]
    assert {"fast", "slow", "random", "oracle", "selector:empirical"} <= set(pol)
    # Eq. offPolLR is not a bound under the coreset's two-sided relation: it is not run there
    assert "selector:lr_bound" not in pol and "selector:lr_bound" in summary["paper-uniform"]["policies"]
    for tag in ("paper-uniform", "coreset"):
        for fig in ("fig2_cumulative_reward", "fig3_cost_vs_loss"):
            png = tmp_path / f"{fig}_{tag}.png"
            assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        full = json.loads((tmp_path / f"linreg_{tag}.json").read_text())
        assert len(full["cumulative_reward"]["steps"]) == len(full["cumulative_reward"]["oracle"]["mean"])


def test_cli_bad_input_exits_non_zero_with_a_message(tmp_path, capsys):
    assert linreg_cli.main(["--trials", "0", "--out", str(tmp_path)]) == 2
    assert "trials must be >= 1" in capsys.readouterr().err
    assert linreg_cli.main(["--placement", "nope", "--out", str(tmp_path)]) == 2
    with pytest.raises(SystemExit) as exc:
        linreg_cli.main(["--setting", "bogus"])
    assert exc.value.code == 2
