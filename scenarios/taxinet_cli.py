"""``edgecloud-taxinet``: the paper's DNN scenario offline, with the shipped fast tier and slow model.

Renders the test split, runs both tiers on it, measures their latencies on this machine, and scores Fast,
Slow, Random, the selectors and Oracle by Eq. 1 in both accountings (Lemma 1: against the slow output;
Theorem 1: against ground truth), with measured costs and with the paper's (``c_fast = 0``,
``c_slow = 0.017``); then sweeps lambda. Prints our figures beside the paper's, writes JSON and Figures 2
and 3.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from scenarios.report import format_headlines, format_policy_table, write_json
from scenarios.taxinet import ACCOUNTINGS, PAPER, TaxiNetResult, evaluate_offline, lambda_sweep, sweep_checks
from selector.help_format import HelpFormatter


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="edgecloud-taxinet", description=__doc__.split("\n\n")[0],
                                formatter_class=HelpFormatter)
    p.add_argument("--n", type=int, default=PAPER["test_images"], help="test-split images (the paper used 18,372)")
    p.add_argument("--seed", type=int, default=0, help="dataset seed")
    p.add_argument("--beta", type=float, default=3e-4, help="weight on cost (alpha = 1) for the policy tables")
    p.add_argument("--lam-min", type=float, default=1e-3, help="smallest lambda of the sweep")
    p.add_argument("--lam-max", type=float, default=3.0, help="largest lambda of the sweep")
    p.add_argument("--lam-points", type=int, default=36, help="lambdas in the sweep (log-spaced)")
    p.add_argument("--threads", type=int, default=2, help="torch threads")
    p.add_argument("--repeats", type=int, default=50, help="latency measurement repeats")
    p.add_argument("--assets", help="folder of the shipped models and calibration")
    p.add_argument("--out", type=Path, default=Path("runs/taxinet"), help="folder for the JSON and PNG files")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    return p


def _paper_line(res: TaxiNetResult) -> str:
    h = res.headlines
    best = max(h, key=lambda k: h[k]["improvement_over_best_baseline"])
    b = h[best]
    return (f"best selector here: {best}: {100 * b['improvement_over_best_baseline']:+.2f}% over the best baseline "
            f"({b['best_baseline']}), {100 * b['gap_to_oracle']:.2f}% from the oracle, {100 * b['slow_share']:.1f}% "
            f"slow calls | paper: +22.22%, 10.18% from the oracle, 68.6% slow calls")


#: The selector whose table estimates the gap of each accounting: Lemma 1's L(y_fast, y_slow), or Theorem 1's
#: L(y_fast, y_true) - L(y_slow, y_true) (fitted on the calibration pairs' ground truth; both read the score).
MATCHING_SELECTOR = {"lemma1": "selector:empirical", "theorem1": "selector:empirical(theorem1)"}


def _format_sweep(sweep: dict[str, Any], sel: str) -> str:
    cols = [k for k in ("fast", "slow", "random", "selector:empirical", "selector:empirical(theorem1)", "oracle")
            if k in sweep["points"][0]["policies"]]
    names = {"selector:empirical": "sel. L1", "selector:empirical(theorem1)": "sel. T1"}
    lines = [f"{'lambda':>9} " + " ".join(f"{names.get(k, k):>9}" for k in cols)
             + f"  {'share':>7} {'oracle':>7}  {'vs best fixed':>14} {'(std)':>7} {'to oracle':>9}"]
    for r in sweep["points"]:
        p = r["policies"]
        v = r["vs_best_fixed"][sel]
        lines.append(f"{r['lam']:>9.2e} " + " ".join(f"{p[k]['total_reward']:>9.3f}" for k in cols)
                     + f"  {100 * p[sel]['slow_share']:>6.1f}% {100 * p['oracle']['slow_share']:>6.1f}%  "
                       f"{100 * v['improvement']:>+13.2f}% {v['difference_std']:>7.3f} "
                       f"{100 * v['gap_to_oracle']:>8.2f}%")
    return "\n".join(lines)


def _format_checks(c: dict[str, Any]) -> str:
    lines = [f"APGR over the sweep: {c['selector']} {c['apgr']:.3f}, oracle {c['apgr_oracle']:.3f} "
             "(random routing: 0.500)",
             f"worst lambda against the best fixed policy: {c['worst_lam']:.2e}, difference "
             f"{c['worst_difference']:+.4f} ({c['worst_difference_in_std']:+.1f} bootstrap std; "
             f"{'worse beyond noise' if c['worse_beyond_noise'] else 'not worse beyond noise'})"]
    for r in c["at_oracle_band"]:
        lines.append(f"at lambda {r['lam']:.2e} (oracle offloads {100 * r['oracle_slow_share']:.1f}%): selector "
                     f"{100 * r['improvement']:+.2f}% over {r['best_fixed']}, {100 * r['gap_to_oracle']:.2f}% from "
                     f"the oracle, {100 * r['selector_slow_share']:.1f}% slow calls")
        for key, what in (("ceiling", "(no table keyed on it does better)"),
                          ("ceiling_knows_slow", "(a score that knew the slow answer)")):
            if (cut := r.get(key)) is not None:
                name = cut["score"] if key == "ceiling" else f"the realized {cut['score']}"
                lines.append(f"    the best cut on {name} in hindsight {what}: "
                             f"{100 * cut['improvement']:+.2f}% over {cut['best_fixed']}, "
                             f"{100 * cut['gap_to_oracle']:.2f}% from the oracle, "
                             f"{100 * cut['slow_share']:.1f}% slow calls")
    if not c["at_oracle_band"]:
        lines.append(f"no lambda of the sweep has the oracle offloading {100 * c['oracle_band'][0]:.0f}-"
                     f"{100 * c['oracle_band'][1]:.0f}%: widen or refine the sweep")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.n < 10 or not (0 < args.lam_min < args.lam_max) or args.lam_points < 2:
        print("edgecloud-taxinet: error: --n must be >= 10, 0 < --lam-min < --lam-max and --lam-points >= 2",
              file=sys.stderr)
        return 2
    try:
        from perception.cli import _assets, bench_models
        from perception.errors import PerceptionError
        from perception.predictor import Predictor
        from perception.selector_calibration import CALIBRATION_IMAGES, paired_outputs
        from selector import Calibration, Costs, RewardWeights
        from selector.errors import SelectorError

        assets = _assets(args.assets)
        cal = Calibration.load(assets / "selector_calibration.json")
        fast = Predictor.load("fast", assets=assets, threads=args.threads)
        slow = Predictor.load("slow", assets=assets, threads=args.threads)
        if cal.table is not None:
            cal.table.check_source(fast.identity)
        print(f"rendering and running both tiers on {args.n} test images ...", file=sys.stderr)
        pairs = paired_outputs(fast, slow, "test", 0, args.n, seed=args.seed)
        split, start, n_cal = CALIBRATION_IMAGES
        cal_pairs = paired_outputs(fast, slow, split, start, n_cal, seed=args.seed)
        bench = bench_models(assets, args.threads, args.repeats)
    except (PerceptionError, SelectorError, OSError) as exc:
        print(f"edgecloud-taxinet: error: {exc}", file=sys.stderr)
        return 2
    f_ms, s_ms = bench["models"]["fast"]["batch1_latency_ms_p50"], bench["models"]["slow"]["batch1_latency_ms_p50"]
    settings = {"measured": Costs(c_fast=f_ms / 1e3, c_slow=s_ms / 1e3), "paper": Costs(c_fast=0.0, c_slow=0.017)}
    weights = RewardWeights(alpha=1.0, beta=args.beta)
    report: dict[str, Any] = {"bench": bench, "n_test": args.n, "calibration": cal.to_dict()}
    print(f"fast tier batch-1 {f_ms:.2f} ms, slow {s_ms:.2f} ms (fast {100 * bench['fast_faster_by']:.1f}% faster; "
          f"paper 47.21%)")
    for name, costs in settings.items():
        for acc, (_, means) in ACCOUNTINGS.items():
            res = evaluate_offline(pairs, cal, costs, setting=name, accounting=acc, weights=weights,  # type: ignore[arg-type]
                                   cal_pairs=cal_pairs)
            print(f"\n== {means} | {name} costs: c_fast = {costs.c_fast:.4g} s, c_slow = {costs.c_slow:.4g} s, "
                  f"alpha = 1, beta = {args.beta:g}; {args.n} test images ==")
            print(format_policy_table(res.summaries))
            print(format_headlines(res.headlines))
            print(_paper_line(res))
            report[f"{name}_{acc}"] = res.to_dict()
            write_json(res.to_dict() | {"cumulative_reward": {"steps": res.steps, **res.curves}},
                       args.out / f"taxinet_{name}_{acc}.json")
            if not args.no_plots:
                from scenarios.plots import plot_cumulative_reward

                plot_cumulative_reward(res.steps, res.curves, args.out / f"fig2_cumulative_reward_{name}_{acc}.png",
                                       title=f"TaxiNet-style DNN ({name} costs, {acc}), {args.n} test images")
    lams = np.logspace(np.log10(args.lam_min), np.log10(args.lam_max), args.lam_points)
    report["lambda_sweep"] = {}
    for acc, (_, means) in ACCOUNTINGS.items():
        sweep = lambda_sweep(pairs, cal, settings["paper"], lams, accounting=acc, cal_pairs=cal_pairs)  # type: ignore[arg-type]
        sel = MATCHING_SELECTOR[acc] if MATCHING_SELECTOR[acc] in sweep["apgr"] else "selector:empirical"
        checks = sweep_checks(sweep, sel)
        report["lambda_sweep"][acc] = sweep | {"checks": checks}
        print(f"\n== lambda sweep, paper costs | {means} ==")
        print(f"total reward over the test images; share, vs best fixed and to oracle are those of {sel}")
        print(_format_sweep(sweep, sel))
        print(_format_checks(checks))
        if not args.no_plots:
            from scenarios.plots import plot_sweep_cost_vs_loss

            plot_sweep_cost_vs_loss(sweep, args.out / f"fig3_cost_vs_loss_{acc}.png",
                                    title=f"TaxiNet-style DNN, paper costs, lambda sweep ({acc})")
    write_json(report, args.out / "taxinet_summary.json")
    print(f"\nwrote {args.out}/taxinet_summary.json" + ("" if args.no_plots else " and the figures"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
