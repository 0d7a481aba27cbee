"""The DNN perception scenario of Sections 4.2 and 5.2, offline, on the generated TaxiNet-style test split.

Given paired outputs ``(y_fast, y_slow, y_true)`` of the two tiers on the test split (normalized units
``d / 10``, ``theta / 30``) and the fast tier's gap score, every policy is scored by Eq. 1 in two
accountings, always named in the output:

* **Lemma 1** (``lemma1``): the slow output is the reference, ``L(y, y_slow)``; the oracle knows the slow
  output (the paper's oracle);
* **Theorem 1** (``theorem1``): ground truth is the reference, ``L(y, y_true)``; the oracle knows the truth.

Policies: Fast, Slow, Random (``p = 0.5``, spread over ``seeds``), Oracle, and the selectors: the empirical
table of the shipped calibration (``E[L(y_fast, y_slow) | s]`` keyed on the gap score; the default of the
edge), a table fitted the same way on Theorem 1's gain of the calibration pairs, and Eq. offPolDNN with the
calibrated epsilon and ``M`` physical or observed.

:func:`lambda_sweep` scores them over a range of ``lambda = beta / alpha``: total reward per policy, each
policy's point in the cost-loss plane (the paper's Fig. 3 as curves), the APGR of the selector's and the
oracle's curves, and, at every lambda, the selector against the best fixed policy with a bootstrap spread.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from selector import (
    Calibration,
    Costs,
    DNNBound,
    OraclePolicy,
    RandomPolicy,
    RewardWeights,
    SelectorPolicy,
    calibrate,
    headline,
    make_policy,
    score_actions,
    stream_losses,
)
from selector.benchmark import Summary
from selector.ranking import best_threshold, sweep_apgr

__all__ = ["ACCOUNTINGS", "PAPER", "TaxiNetResult", "evaluate_offline", "lambda_sweep", "selectors"]

#: What the paper reports for this scenario (Sections 4.2 and 5.2).
PAPER = {"improvement_over_benchmarks": 0.2222, "gap_to_oracle": 0.1018, "slow_share": 0.686,
         "fast_faster_by": 0.4721, "fast_loss_increase": 0.64, "test_images": 18_372}

Accounting = Literal["lemma1", "theorem1"]
#: The reference each accounting scores against, and how the tables name it.
ACCOUNTINGS: dict[str, tuple[Literal["slow", "true"], str]] = {
    "lemma1": ("slow", "Lemma 1: loss against the slow output; the oracle knows the slow output"),
    "theorem1": ("true", "Theorem 1: loss against ground truth; the oracle knows the truth"),
}


def _scores(pairs: dict[str, NDArray[Any]]) -> dict[str, NDArray[np.float64]]:
    return {k[len("score:"):]: v for k, v in pairs.items() if k.startswith("score:")}


@dataclass
class TaxiNetResult:
    setting: str
    accounting: str
    costs: Costs
    weights: RewardWeights
    summaries: dict[str, dict[str, Any]]
    headlines: dict[str, dict[str, Any]]
    curves: dict[str, dict[str, list[float]]]
    steps: list[int]

    def to_dict(self) -> dict[str, Any]:
        return {"setting": self.setting, "accounting": self.accounting,
                "accounting_means": ACCOUNTINGS[self.accounting][1], "costs": self.costs.to_dict(),
                "weights": self.weights.to_dict(), "policies": self.summaries, "headline": self.headlines,
                "paper": PAPER}


def selectors(cal: Calibration, cal_pairs: dict[str, NDArray[Any]] | None) -> list[tuple[str, Any]]:
    """The selectors to score: ``(name, estimator)``."""
    out: list[tuple[str, Any]] = [("selector:empirical", cal.estimator("empirical"))]
    if cal_pairs is not None and cal.table is not None:
        th = calibrate(cal_pairs["y_fast"], cal_pairs["y_slow"], cal_pairs["y_true"], delta=cal.delta, M=cal.M,
                       table_target="theorem1", feature=cal.table.feature, scores=_scores(cal_pairs),
                       n_bins=len(cal.table.values), min_count=50)
        out.append(("selector:empirical(theorem1)", th.estimator("empirical")))
    if cal.epsilon < 1:
        out.append(("selector:dnn_bound", cal.estimator("dnn_bound")))
        m_obs = cal.metadata.get("M_observed_max")
        if m_obs is not None:
            out.append(("selector:dnn_bound(M=observed)", DNNBound(cal.epsilon, cal.delta, float(m_obs))))
    return out


def evaluate_offline(
    pairs: dict[str, NDArray[Any]],
    cal: Calibration,
    costs: Costs,
    *,
    setting: str,
    accounting: Accounting = "theorem1",
    weights: RewardWeights | None = None,
    cal_pairs: dict[str, NDArray[Any]] | None = None,
    seeds: int = 20,
    checkpoints: int = 200,
) -> TaxiNetResult:
    """Score every policy on the test pairs; Random is averaged over ``seeds`` coin sequences."""
    w = weights or RewardWeights(alpha=1.0, beta=3e-4)
    reference = ACCOUNTINGS[accounting][0]
    yf, ys, yt = pairs["y_fast"], pairs["y_slow"], pairs["y_true"]
    scores = _scores(pairs)
    n = yf.shape[0]
    lf, ls = stream_losses(yf, ys, y_true=yt, reference=reference)
    ticks = np.unique(np.linspace(1, n, min(checkpoints, n)).astype(int)) - 1
    rows: dict[str, list[tuple[float, float, float, float]]] = {}
    spread: dict[str, dict[str, float]] = {}
    curves: dict[str, list[NDArray[np.float64]]] = {}

    def add(name: str, actions: NDArray[np.int8]) -> None:
        r = score_actions(name, actions, yf, ys, costs, w, loss_fast=lf, loss_slow=ls)
        rows.setdefault(name, []).append((float(r.reward.sum()), float(r.loss.mean()), float(r.cost.mean()),
                                          float(r.actions.mean())))
        spread[name] = {"step_loss_p25": float(np.quantile(r.loss, 0.25)),
                        "step_loss_p75": float(np.quantile(r.loss, 0.75)),
                        "step_cost_p25": float(np.quantile(r.cost, 0.25)),
                        "step_cost_p75": float(np.quantile(r.cost, 0.75))}
        curves.setdefault(name, []).append(r.cumulative_reward[ticks])

    add("fast", make_policy("fast").actions(yf, costs.c_slow, w))
    add("slow", make_policy("slow").actions(yf, costs.c_slow, w))
    for s in range(seeds):
        add("random", RandomPolicy(p=0.5, seed=s).actions(yf, costs.c_slow, w))
    for name, est in selectors(cal, cal_pairs):
        add(name, SelectorPolicy(est, name=name).actions(yf, costs.c_slow, w, scores=scores))
    add("oracle", OraclePolicy(reference=reference).actions(yf, costs.c_slow, w, y_slow=ys, y_true=yt))

    summaries = {}
    for name, rs in rows.items():
        summaries[name] = Summary.from_trials(name, n, *zip(*rs, strict=True)).to_dict() | spread[name]
    totals = {k: v["total_reward_mean"] for k, v in summaries.items()}
    heads = {k: headline(totals, k, slow_share=summaries[k]["slow_share"]).to_dict()
             for k in summaries if k.startswith("selector")}
    curve_stats = {k: {"mean": np.mean(c, axis=0).tolist(), "p05": np.quantile(c, 0.05, axis=0).tolist(),
                       "p95": np.quantile(c, 0.95, axis=0).tolist()} for k, c in curves.items()}
    return TaxiNetResult(setting, accounting, costs, w, summaries, heads, curve_stats, (ticks + 1).tolist())


def _bootstrap_std(diff: NDArray[np.float64], reps: int, rng: np.random.Generator) -> float:
    """Std of the total of ``diff`` (per-frame reward differences) over bootstrap resamples of the frames."""
    n = diff.size
    totals = [diff[rng.integers(0, n, n)].sum() for _ in range(reps)]
    return float(np.std(totals))


def lambda_sweep(
    pairs: dict[str, NDArray[Any]], cal: Calibration, costs: Costs, lams: NDArray[np.float64], *,
    accounting: Accounting = "theorem1", cal_pairs: dict[str, NDArray[Any]] | None = None,
    bootstrap: int = 200, seed: int = 0,
) -> dict[str, Any]:
    """Every policy over ``lams``; the selector (``selector:empirical``) against the best fixed policy.

    Returns ``points`` (one row per lambda: per policy its total reward, mean loss, mean cost and slow share,
    and the selector's improvement over the best of Fast, Slow and Random with the bootstrap std of that
    difference; ``ceiling``: the best cut in the order of the selectors' score, chosen in hindsight, which
    bounds what any table keyed on that score earns; in Theorem 1's accounting also ``ceiling_knows_slow``,
    the best cut in the order of the realized gap ``L(y_fast, y_slow)``: what the perfect Lemma 1 ranking, a
    score that knew the slow answer before calling, earns against the truth), ``apgr`` of the selector's and
    the oracle's curves, and the fixed policies' losses.
    """
    reference = ACCOUNTINGS[accounting][0]
    yf, ys, yt = pairs["y_fast"], pairs["y_slow"], pairs["y_true"]
    scores = _scores(pairs)
    lf, ls = stream_losses(yf, ys, y_true=yt, reference=reference)
    gap_l1 = lf if reference == "slow" else stream_losses(yf, ys, reference="slow")[0]  # Lemma 1's realized gap
    sel = dict(selectors(cal, cal_pairs))
    names = [k for k in ("selector:empirical", "selector:empirical(theorem1)") if k in sel]
    oracle = OraclePolicy(reference=reference)
    feature = cal.table.feature.removeprefix("score:") if cal.table is not None else ""
    rng = np.random.default_rng(seed)
    boot = rng.integers(0, yf.shape[0], size=(100, yf.shape[0]))  # one set of resamples for every point
    rows = []
    for lam in np.asarray(lams, dtype=float):
        w = RewardWeights.from_lambda(float(lam))
        runs = {"fast": make_policy("fast").actions(yf, costs.c_slow, w),
                "slow": make_policy("slow").actions(yf, costs.c_slow, w),
                "random": RandomPolicy(p=0.5, seed=seed).actions(yf, costs.c_slow, w),
                "oracle": oracle.actions(yf, costs.c_slow, w, y_slow=ys, y_true=yt)}
        for k in names:
            runs[k] = SelectorPolicy(sel[k], name=k).actions(yf, costs.c_slow, w, scores=scores)
        scored = {k: score_actions(k, a, yf, ys, costs, w, loss_fast=lf, loss_slow=ls) for k, a in runs.items()}
        row: dict[str, Any] = {"lam": float(lam), "policies": {
            k: {"total_reward": float(r.reward.sum()), "mean_loss": float(r.loss.mean()),
                "mean_cost": float(r.cost.mean()), "slow_share": float(r.actions.mean()),
                "loss_ci": [float(q) for q in np.quantile(r.loss[boot].mean(axis=1), [0.05, 0.95])]}
            for k, r in scored.items()}}
        best = max(("fast", "slow", "random"), key=lambda k: row["policies"][k]["total_reward"])
        r_best = row["policies"][best]["total_reward"]
        r_oracle = row["policies"]["oracle"]["total_reward"]
        # hindsight cuts: the best that any table keyed on the selectors' score could do here, and (against the
        # truth) the best that the realized gap to the slow answer, known only after the call, could do
        orders = {"ceiling": (feature, scores.get(feature))}
        if reference == "true":
            orders["ceiling_knows_slow"] = ("L(y_fast, y_slow)", gap_l1)
        delta = scored["slow"].reward - scored["fast"].reward
        for key, (label, order) in orders.items():
            if order is None:
                continue
            cut = score_actions(key, best_threshold(order, delta).astype(np.int8), yf, ys, costs, w,
                                loss_fast=lf, loss_slow=ls)
            r_cut = float(cut.reward.sum())
            row[key] = {"score": label, "total_reward": r_cut, "slow_share": float(cut.actions.mean()),
                        "best_fixed": best, "improvement": (r_cut - r_best) / abs(r_best) if r_best else 0.0,
                        "gap_to_oracle": (r_oracle - r_cut) / abs(r_oracle)}
        for k in names:
            r_sel = row["policies"][k]["total_reward"]
            diff = scored[k].reward - scored[best].reward
            row.setdefault("vs_best_fixed", {})[k] = {
                "best_fixed": best, "improvement": (r_sel - r_best) / abs(r_best) if r_best else 0.0,
                "difference": r_sel - r_best, "difference_std": _bootstrap_std(diff, bootstrap, rng),
                "gap_to_oracle": (r_oracle - r_sel) / abs(r_oracle)}
        rows.append(row)
    loss_fast, loss_slow = float(lf.mean()), float(ls.mean())
    apgr = {k: sweep_apgr([(r["policies"][k]["slow_share"], r["policies"][k]["mean_loss"]) for r in rows],
                          loss_fast, loss_slow)["apgr"] for k in (*names, "oracle")}
    return {"accounting": accounting, "accounting_means": ACCOUNTINGS[accounting][1], "costs": costs.to_dict(),
            "loss_fast": loss_fast, "loss_slow": loss_slow, "points": rows, "apgr": apgr}


def sweep_checks(sweep: dict[str, Any], selector: str = "selector:empirical", *, noise_sigmas: float = 2.0,
                 oracle_band: tuple[float, float] = (0.35, 0.50)) -> dict[str, Any]:
    """The sweep read against its targets: APGR, the worst lambda against the best fixed policy (in units of
    the bootstrap std), and the figures at the lambdas where the oracle offloads a share in ``oracle_band``."""
    rows = sweep["points"]
    worst = min(rows, key=lambda r: r["vs_best_fixed"][selector]["difference"]
                / max(r["vs_best_fixed"][selector]["difference_std"], 1e-300))
    v = worst["vs_best_fixed"][selector]
    band = [r for r in rows if oracle_band[0] <= r["policies"]["oracle"]["slow_share"] <= oracle_band[1]]
    at_band = [{"lam": r["lam"], "oracle_slow_share": r["policies"]["oracle"]["slow_share"],
                "selector_slow_share": r["policies"][selector]["slow_share"],
                **r["vs_best_fixed"][selector], "ceiling": r.get("ceiling"),
                "ceiling_knows_slow": r.get("ceiling_knows_slow")} for r in band]
    return {"selector": selector, "apgr": sweep["apgr"][selector], "apgr_oracle": sweep["apgr"]["oracle"],
            "worst_lam": worst["lam"], "worst_difference": v["difference"],
            "worst_difference_in_std": v["difference"] / max(v["difference_std"], 1e-300),
            "worse_beyond_noise": v["difference"] < -noise_sigmas * v["difference_std"],
            "oracle_band": list(oracle_band), "at_oracle_band": at_band}
