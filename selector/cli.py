"""``edgecloud-selector``: fit, inspect and apply a selector calibration from the command line.

    edgecloud-selector calibrate pairs.npz --delta 0.05 -o calibration.json
    edgecloud-selector show calibration.json
    edgecloud-selector decide calibration.json --y-fast 0.3 -0.1 --c-slow 0.02 --lam 3e-4

``pairs.npz`` holds arrays ``y_fast`` and ``y_slow`` of shape ``(n, m)`` and optionally ``y_true``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from selector.calibration import Calibration, calibrate
from selector.decision import decide
from selector.errors import SelectorError
from selector.help_format import HelpFormatter
from selector.reward import RewardWeights


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="edgecloud-selector", description=__doc__.split("\n\n")[0],
                                formatter_class=HelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)

    c = sub.add_parser("calibrate", help="fit epsilon, M and the empirical gap table from paired outputs",
                       formatter_class=HelpFormatter)
    c.add_argument("pairs", type=Path, help=".npz file with arrays y_fast, y_slow and optionally y_true, shape (n, m)")
    c.add_argument("-o", "--output", type=Path, required=True, help="calibration JSON to write")
    c.add_argument("--delta", type=float, default=0.05, help="share of pairs allowed outside the coreset relation")
    c.add_argument("--relation", choices=["two_sided", "one_sided"], default="two_sided",
                   help="Eq. coresetDNN (two_sided) or Eq. coresetLR (one_sided)")
    c.add_argument("--finite-sample", action=argparse.BooleanOptionalAction, default=True,
                   help="epsilon as the conformal order statistic ceil((1-delta)(n+1)), which holds for a new "
                   "exchangeable pair with probability >= 1-delta; --no-finite-sample: the empirical quantile")
    c.add_argument("--M", type=float, default=None,
                   help="physical bound on the loss; default: the observed maximum of L(y_fast, y_slow)")
    c.add_argument("--feature", default="sq_norm", help="feature of y_fast for the table (sq_norm, norm, max_abs, "
                   "l1, abs:<k>)")
    c.add_argument("--center", choices=["none", "mean"], default="none",
                   help="compute the feature on y_fast minus the mean fast output")
    c.add_argument("--method", choices=["isotonic", "binned"], default="isotonic", help="shape of the table")
    c.add_argument("--bins", type=int, default=16, help="largest number of table rows")
    c.add_argument("--min-count", type=int, default=20, help="fewest samples per table row")
    c.add_argument("--target", choices=["lemma1", "theorem1"], default="lemma1",
                   help="gap to tabulate: L(y_fast, y_slow), or L(y_fast, y_true) - L(y_slow, y_true)")

    s = sub.add_parser("show", help="print a calibration file in readable form")
    s.add_argument("calibration", type=Path, help="calibration JSON")

    d = sub.add_parser("decide", help="the Lemma 1 decision for one fast output",
                       formatter_class=HelpFormatter)
    d.add_argument("calibration", type=Path, help="calibration JSON")
    d.add_argument("--y-fast", type=float, nargs="+", required=True, help="the fast model's output")
    d.add_argument("--c-slow", type=float, required=True, help="the slow tier's extra cost")
    d.add_argument("--lam", type=float, required=True, help="lambda = beta / alpha")
    d.add_argument("--estimator", choices=["lr_bound", "dnn_bound", "empirical"], default="empirical",
                   help="loss-gap estimator")
    return p


def _load_pairs(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in ("y_fast", "y_slow") if k not in z.files]
            if missing:
                raise SelectorError(f"{path} has no array(s) {', '.join(missing)} (found: {', '.join(z.files)})")
            return z["y_fast"], z["y_slow"], z["y_true"] if "y_true" in z.files else None
    except FileNotFoundError:
        raise SelectorError(f"file not found: {path}") from None
    except (OSError, ValueError) as exc:
        raise SelectorError(f"cannot read {path} as .npz: {exc}") from exc


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if args.command == "calibrate":
            y_fast, y_slow, y_true = _load_pairs(args.pairs)
            cal = calibrate(
                y_fast, y_slow, y_true, delta=args.delta, relation=args.relation, finite_sample=args.finite_sample,
                M=args.M, feature=args.feature, center=None if args.center == "none" else "mean",
                method=args.method, n_bins=args.bins, min_count=args.min_count, table_target=args.target,
                metadata={"source": str(args.pairs)},
            )
            cal.save(args.output)
            print(cal.summary())
            print(f"wrote {args.output}")
        elif args.command == "show":
            print(Calibration.load(args.calibration).summary())
        else:
            cal = Calibration.load(args.calibration)
            if not (math.isfinite(args.lam) and args.lam > 0):
                raise SelectorError(f"--lam must be a finite number > 0, got {args.lam}")
            if len(args.y_fast) != cal.output_dim:
                raise SelectorError(f"--y-fast has {len(args.y_fast)} values; this calibration is for outputs of "
                                    f"dimension {cal.output_dim}")
            est = cal.estimator(args.estimator)
            gap = float(est.estimate(np.asarray(args.y_fast)))
            print(json.dumps(decide(gap, args.c_slow, RewardWeights.from_lambda(args.lam),
                                    estimator=est.name).to_dict(), indent=2))
    except SelectorError as exc:
        print(f"edgecloud-selector: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
