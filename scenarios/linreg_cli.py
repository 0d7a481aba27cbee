"""``edgecloud-linreg``: reproduce the paper's linear-regression scenario (Sections 4.1 and 5.1).

Prints, per setting, the table of Fast, Slow, Random, every Selector estimator, the budgeted selector and
Oracle, the headline comparisons and how our figure relates to the paper's 245.4%; writes the results as
JSON and the paper's Figures 2 and 3 as PNG.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from scenarios.linreg import PAPER_IMPROVEMENT, LinRegConfig, LinRegResult, Setting, run
from scenarios.report import format_headlines, format_policy_table, write_json
from selector.errors import SelectorError
from selector.help_format import HelpFormatter

_SETTINGS: dict[str, tuple[Setting, ...]] = {"paper": ("paper",), "coreset": ("coreset",),
                                              "both": ("paper", "coreset")}


def build_parser() -> argparse.ArgumentParser:
    d = LinRegConfig()
    p = argparse.ArgumentParser(
        prog="edgecloud-linreg",
        description="Reproduce the linear-regression scenario of the paper: Fast, Slow, Random, Selector "
        "(Eq. offPolLR, Eq. offPolDNN, empirical table) and Oracle on Gaussian input streams.",
        formatter_class=HelpFormatter,
    )
    p.add_argument("--setting", choices=sorted(_SETTINGS), default="both",
                   help="'paper': fast outputs inside Eq. coresetLR's interval with a known eps; 'coreset': a real "
                   "leverage-score coreset regression with its eps measured; 'both' runs one after the other")
    p.add_argument("--placement", default=d.placement,
                   help="paper setting: where y_fast falls in [y_slow, (1+eps) y_slow]: uniform, far (the far end, "
                   "where the bound is exact) or beta:A,B")
    p.add_argument("--epsilon", type=float, default=d.epsilon, help="paper setting: the eps of Eq. coresetLR")
    p.add_argument("--trials", type=int, default=d.trials, help="independent streams")
    p.add_argument("--steps", type=int, default=d.steps, help="inputs per stream (N)")
    p.add_argument("--n-train", type=int, default=d.n_train, help="training set of the slow model")
    p.add_argument("--coreset-size", type=int, default=d.coreset_size, help="coreset rows for the fast model")
    p.add_argument("--n-calibration", type=int, default=d.n_calibration, help="calibration pairs")
    p.add_argument("--delta", type=float, default=None,
                   help="share of calibration pairs allowed outside the coreset relation (default: 0 for paper, "
                   "0.05 for coreset)")
    p.add_argument("--c-fast", type=float, default=d.c_fast, help="cost of the fast model (s)")
    p.add_argument("--c-slow", type=float, default=d.c_slow, help="extra cost of the slow model (s)")
    p.add_argument("--alpha", type=float, default=d.alpha, help="weight on loss in Eq. 1")
    p.add_argument("--beta", type=float, default=d.beta, help="weight on cost in Eq. 1")
    p.add_argument("--budget-rate", type=float, default=d.budget_rate,
                   help="also run the empirical selector under a slow-call rate budget (0 disables)")
    p.add_argument("--seed", type=int, default=d.seed, help="seed of data, models and streams")
    p.add_argument("--out", type=Path, default=Path("runs/linreg"), help="folder for the JSON and PNG files")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def _progress(label: str, quiet: bool) -> Any:
    if quiet:
        return None
    from tqdm import tqdm

    # disable=None: no bar when stderr is not a terminal (CI logs)
    return lambda it: tqdm(it, desc=label, unit="trial", file=sys.stderr, leave=False, disable=None)


def _pct(v: float) -> str:
    return f"{round(100 * v, 1) + 0.0:+.1f}%"


def _ceiling(v: float | None) -> str:
    return "no ceiling" if v is None else f"ceiling {100 * v:.1f}%"


def _explain(res: LinRegResult) -> str:
    pc = res.paper_comparison
    std, rel, ceil = pc["standard"], pc["selector_relative"], pc["selector_relative_ceiling"]
    each = ", ".join(f"{_pct(v)} vs {k}" for k, v in std.items())
    rel_each = ", ".join(f"{_pct(v)} vs {k} ({_ceiling(ceil[k])})" for k, v in rel.items())
    return "\n".join([
        f"paper: the selector earns {100 * PAPER_IMPROVEMENT:.1f}% higher reward than the benchmarks.",
        f"ours ({pc['selector']}), standard reading (R_sel - R_B)/|R_B|: "
        f"{_pct(pc['improvement_over_best_baseline'])} vs the best baseline, "
        f"{_pct(pc['improvement_over_mean_of_baselines'])} vs the mean of Fast/Slow/Random, {each}.",
        "  Every step's reward is at most -beta*c_fast < 0, so R_sel/R_B > 0 and this reading is below 100% for "
        "any policy against any baseline: 245.4% is not a figure of this reading.",
        f"selector-relative reading (R_sel - R_B)/|R_sel|: {rel_each}.",
        f"  Against Slow (loss 0 when scored against the slow output) it cannot exceed (c_fast + c_slow)/c_fast - 1 "
        f"= {100 * ceil['slow']:.1f}%: 245.4% would need a selector that answers almost every input locally "
        "at almost no loss. Against Fast or Random it grows with their loss without bound.",
    ])


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        configs = [
            LinRegConfig(
                setting=s, placement=args.placement, epsilon=args.epsilon, trials=args.trials, steps=args.steps,
                n_train=args.n_train, coreset_size=args.coreset_size, n_calibration=args.n_calibration,
                delta=args.delta, c_fast=args.c_fast, c_slow=args.c_slow, alpha=args.alpha, beta=args.beta,
                budget_rate=args.budget_rate or None, seed=args.seed,
            )
            for s in _SETTINGS[args.setting]
        ]
    except (ValueError, SelectorError) as exc:
        print(f"edgecloud-linreg: error: {exc}", file=sys.stderr)
        return 2
    report: dict[str, Any] = {}
    for cfg in configs:
        t0 = time.perf_counter()
        try:
            res = run(cfg, progress=_progress(cfg.setting, args.quiet))
        except (ValueError, SelectorError) as exc:
            print(f"edgecloud-linreg: error: {exc}", file=sys.stderr)
            return 2
        elapsed = time.perf_counter() - t0
        m = res.measured
        tag = cfg.setting if cfg.setting == "coreset" else f"paper-{cfg.placement.replace(':', '-').replace(',', '-')}"
        print(f"\n== linear regression, {tag} setting: {cfg.trials} trials x {cfg.steps} steps "
              f"({elapsed:.1f} s) ==")
        print(f"fast model: {m['fast_model']}; threshold lambda*c_slow = {m['threshold']:.4g}")
        print(f"eps fitted = {m['epsilon_fitted']:.4g} ({m['relation']} relation, delta = {m['delta']:g}); "
              f"Eq. coresetLR (one-sided) holds on {100 * m['share_one_sided_relation_holds']:.1f}% of pairs; "
              f"two-sided eps: median {m['epsilon_two_sided_median']:.4g}, at 1-delta "
              f"{m['epsilon_two_sided_at_delta']:.4g}")
        print(format_policy_table(res.summaries))
        print(format_headlines(res.headlines))
        print(_explain(res))
        data = res.to_dict(with_curves=True)
        data["elapsed_s"] = elapsed
        write_json(data, args.out / f"linreg_{tag}.json")
        report[tag] = res.to_dict()
        if not args.no_plots:
            from scenarios.plots import plot_cost_vs_loss, plot_cumulative_reward

            title = f"Linear regression ({tag}), {cfg.trials} trials"
            plot_cumulative_reward(res.checkpoints, res.curves, args.out / f"fig2_cumulative_reward_{tag}.png",
                                   title=title)
            plot_cost_vs_loss(res.summaries, args.out / f"fig3_cost_vs_loss_{tag}.png", title=title)
    write_json(report, args.out / "linreg_summary.json")
    print(f"\nwrote {args.out}/linreg_summary.json" + ("" if args.no_plots else " and the figures"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
