"""How well a score ranks inputs by their loss gap: the headroom of a selector before it is built.

A selector can only grade frame by frame if its score orders frames by the gap it estimates. Given a score
per frame and the realized gap per frame (``gain``: what offloading that frame earns in loss), these
functions measure that order:

* :func:`offload_curve`: offload the frames with the highest scores first; at each slow-call share, the
  performance gap recovered ``PGR = (gain of the offloaded frames) / (gain of all frames)``, the curve
  RouteLLM plots (with Lemma 1's gain ``L(y_fast, y_slow)`` it is the share of the total loss gap removed);
* :func:`apgr`: the area under that curve (0.5 for a random order, the ideal order's area at most);
* :func:`headroom_recovered`: ``(APGR_score - 0.5) / (APGR_ideal - 0.5)``, the share of the ideal order's
  advantage over random that the score keeps;
* :func:`spearman`: the rank correlation of score and gain (ties get their mean rank);
* :func:`sparsification` and :func:`ause`: the sparsification error curve of uncertainty estimation (Ilg et
  al., 2018): the mean gain of the frames *kept* after removing the top share by score, normalized by the
  mean over all frames, and the area between it and the same curve in the ideal order (0 is perfect);
* :func:`best_threshold`: the most that offloading the top of the score's order can earn in hindsight (the
  best cut, chosen knowing every frame's reward), the ceiling of any selector that keys a monotone table on
  the score;
* :func:`sweep_apgr`: the same area for a policy swept over its operating points (a lambda sweep), from
  the mean loss and slow-call share at each point.

Everything is NumPy and vectorized; ``n`` frames cost ``O(n log n)``.

Example::

    >>> gain = np.array([4.0, 3.0, 2.0, 1.0])
    >>> round(apgr(np.array([4.0, 3.0, 2.0, 1.0]), gain), 3), round(apgr(-gain, gain), 3)
    (0.625, 0.375)
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from selector.errors import ConfigError

__all__ = [
    "RankingReport",
    "apgr",
    "ause",
    "best_threshold",
    "headroom_recovered",
    "offload_curve",
    "rank_report",
    "rankdata",
    "sparsification",
    "spearman",
    "sweep_apgr",
]


def _pair(score: ArrayLike, gain: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    s = np.asarray(score, dtype=float).reshape(-1)
    g = np.asarray(gain, dtype=float).reshape(-1)
    if s.shape != g.shape:
        raise ConfigError(f"{s.size} scores for {g.size} gains")
    if s.size < 2:
        raise ConfigError("ranking needs at least 2 frames")
    if not (np.isfinite(s).all() and np.isfinite(g).all()):
        raise ConfigError("scores and gains must be finite")
    return s, g


def rankdata(x: ArrayLike) -> NDArray[np.float64]:
    """Ranks 1..n with ties given their mean rank (as ``scipy.stats.rankdata``)."""
    a = np.asarray(x, dtype=float).reshape(-1)
    order = np.argsort(a, kind="mergesort")
    sa = a[order]
    # boundaries of runs of equal values
    new = np.concatenate([[True], sa[1:] != sa[:-1]])
    run = np.cumsum(new) - 1
    starts = np.flatnonzero(new)
    ends = np.concatenate([starts[1:], [a.size]])
    mean_rank = (starts + ends - 1) / 2.0 + 1.0
    ranks = np.empty(a.size)
    ranks[order] = mean_rank[run]
    return ranks


def spearman(score: ArrayLike, gain: ArrayLike) -> float:
    """Spearman's rank correlation; 0 when either side is constant."""
    s, g = _pair(score, gain)
    rs, rg = rankdata(s), rankdata(g)
    rs -= rs.mean()
    rg -= rg.mean()
    den = float(np.sqrt(np.dot(rs, rs) * np.dot(rg, rg)))
    return float(np.dot(rs, rg) / den) if den > 0 else 0.0


def _order(score: NDArray[np.float64], rng_seed: int = 0) -> NDArray[np.int64]:
    # descending score; ties broken at random (seeded), so a constant score is the random order
    tie = np.random.default_rng(rng_seed).random(score.size)
    return np.lexsort((tie, -score))


def offload_curve(score: ArrayLike, gain: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``(slow share, PGR)`` at every share ``k / n`` when the ``k`` highest-scored frames are offloaded."""
    s, g = _pair(score, gain)
    total = g.sum()
    if total == 0:
        raise ConfigError("the gains sum to 0: there is no gap to recover")
    cum = np.concatenate([[0.0], np.cumsum(g[_order(s)])])
    share = np.arange(s.size + 1) / s.size
    return share, cum / total


def apgr(score: ArrayLike, gain: ArrayLike) -> float:
    """Area under the PGR curve of :func:`offload_curve` (trapezoids; 0.5 for a random order)."""
    x, y = offload_curve(score, gain)
    return float(np.sum((y[1:] + y[:-1]) * np.diff(x)) / 2)


def headroom_recovered(score: ArrayLike, gain: ArrayLike) -> float:
    """``(APGR_score - 0.5) / (APGR_ideal - 0.5)``; ``nan`` when the ideal order has no headroom."""
    _, g = _pair(score, gain)
    ideal = apgr(g, g)
    return (apgr(score, gain) - 0.5) / (ideal - 0.5) if ideal > 0.5 else float("nan")


def sparsification(
    score: ArrayLike, gain: ArrayLike, *, points: int = 100
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``(removed share, mean gain of the rest / mean gain of all)`` at ``points`` shares in ``[0, 1)``."""
    s, g = _pair(score, gain)
    mean_all = g.mean()
    if mean_all == 0:
        raise ConfigError("the gains average 0: nothing to sparsify")
    kept = g[_order(s)][::-1]  # ascending score: the frames kept longest come first
    csum = np.cumsum(kept)
    n = s.size
    shares = np.arange(points) / points
    n_keep = np.maximum(n - np.floor(shares * n).astype(int), 1)
    return shares, (csum[n_keep - 1] / n_keep) / mean_all


def ause(score: ArrayLike, gain: ArrayLike, *, points: int = 100) -> float:
    """Area between the score's sparsification curve and the ideal one (0: the score orders like the gain)."""
    _, y = sparsification(score, gain, points=points)
    _, y_ideal = sparsification(gain, gain, points=points)
    # the shares are evenly spaced over [0, 1): the mean difference is the area
    return float(np.mean(y - y_ideal))


def best_threshold(score: ArrayLike, delta: ArrayLike) -> NDArray[np.bool_]:
    """The offloading mask of the best cut in the score's order, chosen in hindsight.

    ``delta`` is what offloading each frame changes in reward (the slow answer's reward minus the fast
    one's, costs included). Offloading the ``k`` highest-scored frames earns the sum of their ``delta``; the
    mask is that of the best ``k`` (0 when no cut earns anything). A selector whose expected-gap table is
    monotone in the score offloads the frames above some cut at every lambda, so no calibration of the score
    earns more than this: what a selector loses to the oracle beyond it is the score's ranking, not its table.

    >>> best_threshold(np.array([3.0, 2.0, 1.0]), np.array([1.0, -0.5, 2.0])).tolist()
    [True, True, True]
    >>> best_threshold(np.array([3.0, 2.0, 1.0]), np.array([1.0, -2.0, 0.5])).tolist()
    [True, False, False]
    """
    s, d = _pair(score, delta)
    order = _order(s)
    cum = np.concatenate([[0.0], np.cumsum(d[order])])
    k = int(np.argmax(cum))  # the first of equal maxima: the fewest calls
    mask = np.zeros(s.size, dtype=bool)
    mask[order[:k]] = True
    return mask


@dataclass(frozen=True)
class RankingReport:
    """All ranking figures of one score against one gain."""

    name: str
    spearman: float
    apgr: float
    apgr_ideal: float
    headroom_recovered: float
    ause: float

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


def rank_report(name: str, score: ArrayLike, gain: ArrayLike) -> RankingReport:
    """Spearman, APGR (and the ideal's), headroom recovered and AUSE of ``score`` against ``gain``."""
    s, g = _pair(score, gain)
    a, ideal = apgr(s, g), apgr(g, g)
    return RankingReport(name, spearman(s, g), a, ideal, (a - 0.5) / (ideal - 0.5) if ideal > 0.5 else float("nan"),
                         ause(s, g))


def sweep_apgr(points: Sequence[tuple[float, float]], loss_fast: float, loss_slow: float) -> dict[str, Any]:
    """APGR of operating points ``(slow share, mean loss)``, with the end points ``(0, 0)`` and ``(1, 1)``
    added and ``PGR = (loss_fast - loss) / (loss_fast - loss_slow)``; the curve is linear between points.

    >>> sweep_apgr([(0.5, 0.5)], loss_fast=1.0, loss_slow=0.0)["apgr"]   # on the random-routing line
    0.5
    >>> sweep_apgr([(0.2, 0.2)], loss_fast=1.0, loss_slow=0.0)["apgr"]   # 80% of the gap at 20% of the calls
    0.8
    """
    if not loss_fast > loss_slow:
        return {"apgr": None, "curve": [], "reason": "the slow model is not better than the fast one here"}
    pts = sorted((float(s), (loss_fast - float(loss)) / (loss_fast - loss_slow)) for s, loss in points)
    curve = [(0.0, 0.0), *pts, (1.0, 1.0)]
    x = np.array([c[0] for c in curve])
    y = np.array([c[1] for c in curve])
    area = float(np.sum(np.diff(x) * (y[1:] + y[:-1]) / 2))
    return {"apgr": round(area, 12), "curve": [{"slow_share": a, "pgr": b} for a, b in curve]}
