"""Headroom first: can anything the edge sees rank frames by the loss gap between the two tiers?

For a fast/slow pair on a split, :func:`analyze` reports:

* the distribution of the gap, in both accountings: Lemma 1's ``L(y_fast, y_slow)`` (the slow output is the
  reference) and Theorem 1's ``L(y_fast, y_true) - L(y_slow, y_true)`` (ground truth is);
* the ideal curve (frames offloaded in the order of their true gap) and its APGR: the most any score could
  recover;
* for every score available at the edge: its curve, APGR, the share of the ideal's headroom over random it
  recovers, Spearman's correlation with the realized gap and AUSE (:mod:`selector.ranking`);
* the mean gap per condition.

Scores: ``gap_head`` (the fast tier's own head; free), ``mirror`` (the disagreement between the answer and
the flipped answer on the mirrored frame; one more fast pass), the paper's ``sq_norm`` (``||y_fast||^2``,
the only input of Eq. offPolDNN), ``abs_d``, ``abs_theta`` and ``darkness`` (255 minus the mean pixel).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from selector import squared_l2
from selector.ranking import offload_curve, rank_report, spearman

__all__ = ["SHARES", "analyze", "candidate_scores", "format_analysis"]

#: Slow-call shares at which the curves are printed.
SHARES = (0.1, 0.2, 0.3, 0.5, 0.7)
QUANTILES = (0.1, 0.25, 0.5, 0.75, 0.9, 0.99)


def candidate_scores(pairs: dict[str, NDArray[Any]]) -> dict[str, tuple[NDArray[np.float64], str]]:
    """Every score the edge could compute without the slow model: ``name -> (values, what it costs)``."""
    yf = pairs["y_fast"]
    out: dict[str, tuple[NDArray[np.float64], str]] = {}
    for k, v in pairs.items():
        if k.startswith("score:"):
            out[k[len("score:"):]] = (np.asarray(v, dtype=float), "fast tier's own output")
    if "y_fast_mirror" in pairs:
        out["mirror"] = (squared_l2(yf, pairs["y_fast_mirror"]), "one more fast pass")
    out["sq_norm"] = (np.square(yf).sum(axis=1), "the paper's feature (Eq. offPolDNN)")
    out["abs_d"] = (np.abs(yf[:, 0]), "free")
    out["abs_theta"] = (np.abs(yf[:, 1]), "free")
    if "brightness" in pairs:
        out["darkness"] = (255.0 - np.asarray(pairs["brightness"], dtype=float), "free")
    return out


def _curve_at(score: NDArray[np.float64], gain: NDArray[np.float64]) -> list[float]:
    share, pgr = offload_curve(score, gain)
    return [float(np.interp(s, share, pgr)) for s in SHARES]


def analyze(pairs: dict[str, NDArray[Any]]) -> dict[str, Any]:
    """The headroom figures of one fast/slow pair (see the module docstring); JSON-ready."""
    yf, ys, yt = pairs["y_fast"], pairs["y_slow"], pairs["y_true"]
    gains = {"lemma1": np.asarray(squared_l2(yf, ys), dtype=float),
             "theorem1": np.asarray(squared_l2(yf, yt), dtype=float) - np.asarray(squared_l2(ys, yt), dtype=float)}
    scores = candidate_scores(pairs)
    res: dict[str, Any] = {"n": int(yf.shape[0]), "shares": list(SHARES), "quantile_levels": list(QUANTILES),
                           "accountings": {}, "scores": {k: c for k, (_, c) in scores.items()}}
    for acc, g in gains.items():
        ideal = rank_report("ideal", g, g).to_dict()
        ideal["pgr_at"] = _curve_at(g, g)
        rows = {}
        for name, (s, _) in scores.items():
            r = rank_report(name, s, g).to_dict()
            r["pgr_at"] = _curve_at(s, g)
            rows[name] = r
        res["accountings"][acc] = {
            "mean": float(g.mean()), "quantiles": [float(q) for q in np.quantile(g, QUANTILES)],
            "max": float(g.max()), "share_negative": float(np.mean(g < 0)), "ideal": ideal, "scores": rows}
    cond = np.asarray(pairs["condition"]).astype(str)
    per = {}
    for c in sorted(set(cond.tolist())):
        m = cond == c
        per[c] = {"n": int(m.sum()), "lemma1_mean": float(gains["lemma1"][m].mean()),
                  "theorem1_mean": float(gains["theorem1"][m].mean()),
                  "loss_fast": float(np.mean(squared_l2(yf[m], yt[m]))),
                  "loss_slow": float(np.mean(squared_l2(ys[m], yt[m])))}
        if "score:gap_head" in pairs:
            per[c]["gap_head_mean"] = float(np.mean(pairs["score:gap_head"][m]))
            if m.sum() >= 2:  # does the score still rank within one condition?
                per[c]["gap_head_spearman"] = spearman(pairs["score:gap_head"][m], gains["lemma1"][m])
    res["per_condition"] = per
    return res


def format_analysis(res: dict[str, Any], *, title: str) -> str:
    """The analysis as the tables the command prints."""
    lines = [title]
    names = {"lemma1": "Lemma 1: gap L(y_fast, y_slow)", "theorem1": "Theorem 1: gain L(y_fast, y_true) - "
             "L(y_slow, y_true)"}
    qh = " ".join(f"{'p' + format(100 * q, 'g'):>9}" for q in res["quantile_levels"])
    lines.append(f"\n{'gap distribution':<44} {'mean':>9} {qh} {'max':>9} {'< 0':>6}")
    for acc, a in res["accountings"].items():
        qs = " ".join(f"{q:>9.2e}" for q in a["quantiles"])
        lines.append(f"{names[acc]:<44} {a['mean']:>9.2e} {qs} {a['max']:>9.2e} {100 * a['share_negative']:>5.1f}%")
    sh = " ".join(f"{'PGR@' + format(100 * s, 'g') + '%':>9}" for s in res["shares"])
    for acc, a in res["accountings"].items():
        lines.append(f"\n{names[acc]} ({res['n']} frames): offloading the highest scores first")
        lines.append(f"{'score':<12} {'Spearman':>9} {'APGR':>7} {'headroom':>9} {'AUSE':>7} {sh}  cost")
        rows = [("ideal", a["ideal"], "knows the gap")] + [(k, r, res["scores"][k]) for k, r in a["scores"].items()]
        for name, r, cost in rows:
            pg = " ".join(f"{p:>9.3f}" for p in r["pgr_at"])
            lines.append(f"{name:<12} {r['spearman']:>9.3f} {r['apgr']:>7.3f} {r['headroom_recovered']:>9.3f} "
                         f"{r['ause']:>7.3f} {pg}  {cost}")
    lines.append(f"\n{'condition':<11} {'n':>6} {'mean gap (L1)':>14} {'mean gain (T1)':>15} {'loss fast':>10} "
                 f"{'loss slow':>10} {'gap head Spearman (L1) within':>30}")
    for c, r in res["per_condition"].items():
        sp = f"{r['gap_head_spearman']:>30.3f}" if "gap_head_spearman" in r else f"{'':>30}"
        lines.append(f"{c:<11} {r['n']:>6} {r['lemma1_mean']:>14.3e} {r['theorem1_mean']:>15.3e} "
                     f"{r['loss_fast']:>10.3e} {r['loss_slow']:>10.3e} {sp}")
    lines.append("\nheadroom = (APGR_score - 0.5) / (APGR_ideal - 0.5); AUSE 0 is the ideal order; PGR@x: share of "
                 "the total gap removed by offloading that share of frames")
    return "\n".join(lines)
