"""Loss-gap estimators: the *score* half of the policy, ``E[L(y_fast, y_slow)]`` from the fast output alone.

Three estimators, each a small frozen value with a vectorized ``estimate(y_fast)``:

* :class:`LinearRegressionBound`, Eq. offPolLR (coreset relation Eq. coresetLR),
* :class:`DNNBound`, Eq. offPolDNN (coreset relation Eq. coresetDNN with delta and M),
* :class:`EmpiricalGap`, our own: a table of ``E[gap | feature(y_fast)]`` fitted on calibration pairs,
  monotone (isotonic regression) or binned. Unlike the bounds it estimates the expectation itself rather
  than an upper bound on it, and a person can print it (:meth:`GapTable.render`) and read every row.

The estimators never see the slow output at decision time; the decision itself lives in
:mod:`selector.decision`.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass, replace
from typing import Any, ClassVar, Literal, Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from selector.errors import CalibrationError, ConfigError
from selector.features import Scores, compute_feature, score_name

__all__ = [
    "DNNBound",
    "EmpiricalGap",
    "GapTable",
    "LinearRegressionBound",
    "LossGapEstimator",
    "RESIDUAL_FLOOR",
    "fit_gap_table",
    "log_ratio_residuals",
]


def _sq_norm(y_fast: ArrayLike) -> NDArray[np.float64]:
    y = np.asarray(y_fast, dtype=float)
    return np.square(y).sum(axis=-1) if y.ndim else np.square(y)


def _scalar_or_array(x: NDArray[np.float64]) -> Any:
    return float(x) if np.ndim(x) == 0 else x


@runtime_checkable
class LossGapEstimator(Protocol):
    """What a selector needs from an estimator: a name and a vectorized estimate."""

    @property
    def name(self) -> str: ...

    def estimate(self, y_fast: ArrayLike, scores: Scores | None = None) -> Any:
        """Estimated loss gap for one output (shape ``(m,)``) or a batch (shape ``(N, m)``); ``scores`` are
        the scalars the fast tier emits beside its answer (ignored by estimators that do not use them)."""
        ...

    def score(self, y_fast: ArrayLike, scores: Scores | None = None) -> tuple[str, Any]:
        """The quantity the estimate is a function of: its name and its value(s), for the decision record."""
        ...

    def to_dict(self) -> dict[str, Any]: ...


@dataclass(frozen=True, slots=True)
class LinearRegressionBound:
    """Eq. offPolLR: ``E[L] <= eps^2 * ||y_fast||^2 / (1 + eps)^2``.

    Valid when the fast and slow regressions satisfy Property 1 (Eq. coresetLR),
    ``y_fast in [y_slow, (1 + eps) y_slow]``, so that ``y_slow in [y_fast / (1 + eps), y_fast]``
    (Eq. pacLR) and ``|y_fast - y_slow| <= eps |y_fast| / (1 + eps)`` per coordinate (Eq. lossLR).

    Example::

        >>> round(LinearRegressionBound(epsilon=0.1).estimate([1.0, 0.0, 0.0, 0.0]), 6)   # 0.01 / 1.21
        0.008264
    """

    epsilon: float
    name: ClassVar[str] = "lr_bound"

    def __post_init__(self) -> None:
        if not (math.isfinite(self.epsilon) and self.epsilon >= 0):
            raise ConfigError(f"epsilon must be finite and >= 0, got {self.epsilon!r}")

    def estimate(self, y_fast: ArrayLike, scores: Scores | None = None) -> Any:
        e = self.epsilon
        return _scalar_or_array(e * e * _sq_norm(y_fast) / (1.0 + e) ** 2)

    def score(self, y_fast: ArrayLike, scores: Scores | None = None) -> tuple[str, Any]:
        return "sq_norm", _scalar_or_array(_sq_norm(y_fast))

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "epsilon": self.epsilon}


@dataclass(frozen=True, slots=True)
class DNNBound:
    """Eq. offPolDNN: ``E[L] <= delta * M + (1 - delta) * eps^2 * ||y_fast||^2 / (1 - eps)^2``.

    From Property 2: with probability at least ``1 - delta`` the outputs satisfy Eq. coresetDNN,
    ``y_fast in [(1 - eps) y_slow, (1 + eps) y_slow]``, so ``y_slow in [y_fast/(1+eps), y_fast/(1-eps)]``
    (Eq. pacDNN) and the loss is at most ``eps^2 ||y_fast||^2 / (1 - eps)^2`` (Eq. lossDNN); otherwise it
    is at most ``M``. Needs ``0 <= eps < 1``.

    Example::

        >>> round(DNNBound(epsilon=0.1, delta=0.05, M=4.0).estimate([1.0, 0.0]), 6)   # 0.2 + 0.95 * 0.01 / 0.81
        0.211728
    """

    epsilon: float
    delta: float
    M: float
    name: ClassVar[str] = "dnn_bound"

    def __post_init__(self) -> None:
        if not (math.isfinite(self.epsilon) and 0 <= self.epsilon < 1):
            raise ConfigError(
                f"Eq. offPolDNN needs 0 <= epsilon < 1, got {self.epsilon!r}; "
                "calibrate with a larger delta or a closer fast model"
            )
        if not 0 <= self.delta <= 1:
            raise ConfigError(f"delta must lie in [0, 1], got {self.delta!r}")
        if not (math.isfinite(self.M) and self.M >= 0):
            raise ConfigError(f"M must be finite and >= 0, got {self.M!r}")

    def estimate(self, y_fast: ArrayLike, scores: Scores | None = None) -> Any:
        e, d = self.epsilon, self.delta
        return _scalar_or_array(d * self.M + (1.0 - d) * e * e * _sq_norm(y_fast) / (1.0 - e) ** 2)

    def score(self, y_fast: ArrayLike, scores: Scores | None = None) -> tuple[str, Any]:
        return "sq_norm", _scalar_or_array(_sq_norm(y_fast))

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "epsilon": self.epsilon, "delta": self.delta, "M": self.M}


GapTarget = Literal["lemma1", "theorem1"]
FitMethod = Literal["isotonic", "binned"]


@dataclass(frozen=True)
class GapTable:
    """A piecewise-constant table ``feature(y_fast) -> E[loss gap]``.

    Row ``k`` covers ``cuts[k-1] <= feature < cuts[k]`` (the first row is open below, the last open
    above) and predicts ``values[k]``, the mean gap of the ``counts[k]`` calibration samples in it.
    ``target`` says which gap: ``"lemma1"`` is ``L(y_fast, y_slow)``, ``"theorem1"`` is
    ``L(y_fast, y_true) - L(y_slow, y_true)``. With a ``center`` ``c`` the feature is computed on
    ``y_fast - c`` (for instance ``sq_norm`` becomes ``||y_fast - c||^2``, the distance of the fast
    output from its typical value on the calibration split).

    A table keyed on a score the fast tier emits (``feature="score:<name>"``) reads it from ``scores`` and
    records ``source``, the identity of the model that emitted the calibration scores, so that a service can
    refuse a table fitted on another model (:meth:`check_source`). ``score_quantiles`` are quantiles of the
    feature on the calibration samples, at evenly spaced levels from 0 to 1: they turn a target slow-call
    share into a cut on the feature (:meth:`feature_at_share`). ``residual_quantiles`` are quantiles of the
    calibration samples' log-ratio residuals ``log((gap + floor) / (value + floor))`` against the table
    (:func:`log_ratio_residuals`): the reference of a drift alarm on the table's traffic
    (:class:`selector.online.CusumDetector`), so that it does not have to assume that the first frames it
    sees are of the calibration's conditions.
    """

    feature: str
    cuts: tuple[float, ...]
    values: tuple[float, ...]
    counts: tuple[int, ...]
    method: FitMethod
    target: GapTarget = "lemma1"
    increasing: bool | None = True
    center: tuple[float, ...] | None = None
    score_quantiles: tuple[float, ...] | None = None
    source: str | None = None
    residual_quantiles: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        if self.method not in ("isotonic", "binned"):
            raise CalibrationError(f"gap table method must be 'isotonic' or 'binned', got {self.method!r}")
        if self.target not in ("lemma1", "theorem1"):
            raise CalibrationError(f"gap table target must be 'lemma1' or 'theorem1', got {self.target!r}")
        if self.center is not None and not all(math.isfinite(c) for c in self.center):
            raise CalibrationError("gap table center must be finite")
        if len(self.values) != len(self.cuts) + 1 or len(self.counts) != len(self.values):
            raise CalibrationError("a gap table needs len(values) == len(counts) == len(cuts) + 1")
        if any(b <= a for a, b in zip(self.cuts, self.cuts[1:], strict=False)):
            raise CalibrationError("gap table cuts must be strictly increasing")
        if not all(math.isfinite(v) for v in (*self.cuts, *self.values)):
            raise CalibrationError("gap table cuts and values must be finite")
        q = self.score_quantiles
        if q is not None and (len(q) < 2 or not all(math.isfinite(v) for v in q)
                              or any(b < a for a, b in zip(q, q[1:], strict=False))):
            raise CalibrationError("gap table score_quantiles must be >= 2 finite, non-decreasing values")
        r = self.residual_quantiles
        if r is not None and (len(r) < 2 or not all(math.isfinite(v) for v in r)
                              or any(b < a for a, b in zip(r, r[1:], strict=False))):
            raise CalibrationError("gap table residual_quantiles must be >= 2 finite, non-decreasing values")
        if self.center is not None and score_name(self.feature) is not None:
            raise CalibrationError("a table keyed on a score has no center")

    def lookup(self, feature_values: ArrayLike) -> Any:
        idx = np.searchsorted(np.asarray(self.cuts), np.asarray(feature_values, dtype=float), side="right")
        return _scalar_or_array(np.asarray(self.values)[idx])

    def features(self, y_fast: ArrayLike, scores: Scores | None = None) -> Any:
        """The table's feature of one fast output or a batch (a score's value, for a score-keyed table)."""
        y = np.asarray(y_fast, dtype=float)
        if self.center is not None:
            if y.shape[-1:] != (len(self.center),):
                raise ConfigError(f"fast output of shape {y.shape} does not match the table's center "
                                  f"of length {len(self.center)}")
            y = y - np.asarray(self.center)
        return _scalar_or_array(compute_feature(self.feature, y, scores))

    def estimate(self, y_fast: ArrayLike, scores: Scores | None = None) -> Any:
        return self.lookup(self.features(y_fast, scores))

    def feature_at_share(self, share: float) -> float:
        """The cut ``tau`` on the feature above which a ``share`` of the calibration samples lie."""
        if self.score_quantiles is None:
            raise CalibrationError("this table has no score quantiles (refit it to use a target slow-call share)")
        if not 0 <= share <= 1:
            raise ConfigError(f"share must lie in [0, 1], got {share!r}")
        q = np.asarray(self.score_quantiles)
        levels = np.linspace(0.0, 1.0, q.size)
        return float(np.interp(1.0 - share, levels, q))

    def check_source(self, source: str | None) -> None:
        """Refuse to serve a score-keyed table with a model other than the one it was fitted on."""
        if score_name(self.feature) is None or self.source is None:
            return
        if source != self.source:
            raise CalibrationError(f"this table was fitted on the scores of {self.source}, not of {source}: "
                                   "recalibrate the selector for this fast model")

    @property
    def feature_label(self) -> str:
        return self.feature if self.center is None else f"{self.feature}(y - c)"

    def rows(self) -> list[tuple[float, float, int, float]]:
        """``(low, high, count, value)`` per row, with -inf and inf at the open ends."""
        edges = (-math.inf, *self.cuts, math.inf)
        return [(edges[k], edges[k + 1], self.counts[k], self.values[k]) for k in range(len(self.values))]

    def render(self) -> str:
        """The table as text, one row per bin."""
        head = f"E[{'L(y_fast, y_slow)' if self.target == 'lemma1' else 'L_fast - L_slow'} | {self.feature_label}]"
        lines = [f"{head}  ({self.method}, {sum(self.counts)} samples)"]
        if self.center is not None:
            lines.append("c = [" + ", ".join(f"{c:.4g}" for c in self.center) + "]")
        if self.source is not None:
            lines.append(f"scores of {self.source}")
        lines += [
                 f"{'from':>12} {'to':>12} {'n':>7} {'mean gap':>12}"]
        for low, high, n, v in self.rows():
            lines.append(f"{low:>12.5g} {high:>12.5g} {n:>7d} {v:>12.5g}")
        return "\n".join(lines)

    def to_dict(self) -> dict[str, Any]:
        return {
            "feature": self.feature,
            "cuts": list(self.cuts),
            "values": list(self.values),
            "counts": list(self.counts),
            "method": self.method,
            "target": self.target,
            "increasing": self.increasing,
            "center": None if self.center is None else list(self.center),
            "score_quantiles": None if self.score_quantiles is None else list(self.score_quantiles),
            "source": self.source,
            "residual_quantiles": None if self.residual_quantiles is None else list(self.residual_quantiles),
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> GapTable:
        try:
            return cls(
                feature=str(data["feature"]),
                cuts=tuple(float(c) for c in data["cuts"]),
                values=tuple(float(v) for v in data["values"]),
                counts=tuple(int(n) for n in data["counts"]),
                method=data["method"],
                target=data.get("target", "lemma1"),
                increasing=data.get("increasing"),
                center=None if data.get("center") is None else tuple(float(c) for c in data["center"]),
                score_quantiles=(None if data.get("score_quantiles") is None
                                 else tuple(float(q) for q in data["score_quantiles"])),
                source=None if data.get("source") is None else str(data["source"]),
                residual_quantiles=(None if data.get("residual_quantiles") is None
                                    else tuple(float(q) for q in data["residual_quantiles"])),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise CalibrationError(f"malformed gap table: {exc}") from exc


@dataclass(frozen=True, slots=True)
class EmpiricalGap:
    """Our estimator: ``E[gap | feature(y_fast)]`` read off a fitted :class:`GapTable`.

    Example::

        >>> t = GapTable("sq_norm", cuts=(1.0,), values=(0.001, 0.02), counts=(50, 50), method="binned")
        >>> EmpiricalGap(t).estimate([[0.5, 0.5], [1.0, 1.0]])
        array([0.001, 0.02 ])
    """

    table: GapTable
    name: ClassVar[str] = "empirical"

    def estimate(self, y_fast: ArrayLike, scores: Scores | None = None) -> Any:
        return self.table.estimate(y_fast, scores)

    def score(self, y_fast: ArrayLike, scores: Scores | None = None) -> tuple[str, Any]:
        return self.table.feature_label, self.table.features(y_fast, scores)

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "table": self.table.to_dict()}


def _pava(y: NDArray[np.float64], w: NDArray[np.float64]) -> tuple[list[float], list[float], list[int]]:
    """Weighted pool-adjacent-violators for a non-decreasing fit; returns blocks (value, weight, size).

    Written here because the selector depends on NumPy alone (scikit-learn and SciPy both have one).
    """
    vals: list[float] = []
    wts: list[float] = []
    sizes: list[int] = []
    for yi, wi in zip(y.tolist(), w.tolist(), strict=True):
        vals.append(yi)
        wts.append(wi)
        sizes.append(1)
        while len(vals) > 1 and vals[-2] > vals[-1]:
            v2, w2, s2 = vals.pop(), wts.pop(), sizes.pop()
            v1, w1, s1 = vals.pop(), wts.pop(), sizes.pop()
            wt = w1 + w2
            vals.append((v1 * w1 + v2 * w2) / wt)
            wts.append(wt)
            sizes.append(s1 + s2)
    return vals, wts, sizes


def _merge_adjacent(vals: list[float], wts: list[float], sizes: list[int], i: int) -> None:
    wt = wts[i] + wts[i + 1]
    vals[i] = (vals[i] * wts[i] + vals[i + 1] * wts[i + 1]) / wt if wt > 0 else 0.0
    wts[i] = wt
    sizes[i] += sizes[i + 1]
    del vals[i + 1], wts[i + 1], sizes[i + 1]


def _merge_blocks(vals: list[float], wts: list[float], sizes: list[int], min_count: int,
                  n_bins: int) -> tuple[list[float], list[float], list[int]]:
    """Merge adjacent blocks of an isotonic fit until each holds ``min_count`` and there are ``n_bins`` at most.

    First, from the left, every under-filled block is merged with the neighbour whose value is closer (again
    until it is filled); then, while there are too many blocks, the adjacent pair with the closest values
    (the leftmost such pair on ties). Merging adjacent blocks keeps the fit monotone. ``O(B log B)`` for
    ``B`` blocks: one pass with a stack, then a heap of adjacent differences over a linked list.
    """
    n = len(vals)
    # pass 1: the leftmost under-filled block is always the one being built; everything on the stack is full
    sv: list[float] = []
    sw: list[float] = []
    ss: list[int] = []
    j = 0
    while j < n:
        v, w, z = vals[j], wts[j], sizes[j]
        j += 1
        while w < min_count and (sv or j < n):
            if j >= n or (sv and abs(v - sv[-1]) <= abs(vals[j] - v)):
                v2, w2, z2 = sv.pop(), sw.pop(), ss.pop()
                wt = w2 + w
                v, w, z = (v2 * w2 + v * w) / wt if wt > 0 else 0.0, wt, z2 + z
            else:
                wt = w + wts[j]
                v, w, z = (v * w + vals[j] * wts[j]) / wt if wt > 0 else 0.0, wt, z + sizes[j]
                j += 1
        sv.append(v)
        sw.append(w)
        ss.append(z)
    m = len(sv)
    if m <= n_bins:
        return sv, sw, ss
    # pass 2: closest adjacent values first; entries of the heap go stale when a neighbour merges
    nxt = list(range(1, m)) + [-1]
    prv = list(range(-1, m - 1))
    alive = [True] * m
    version = [0] * m
    heap = [(abs(sv[i + 1] - sv[i]), i, 0, 0) for i in range(m - 1)]
    heapq.heapify(heap)
    count = m
    while count > n_bins and heap:
        _, i, vi, vk = heapq.heappop(heap)
        k = nxt[i] if alive[i] else -1
        if k < 0 or version[i] != vi or version[k] != vk:
            continue
        wt = sw[i] + sw[k]
        sv[i] = (sv[i] * sw[i] + sv[k] * sw[k]) / wt if wt > 0 else 0.0
        sw[i], ss[i] = wt, ss[i] + ss[k]
        alive[k] = False
        version[i] += 1
        nxt[i] = nxt[k]
        if nxt[k] >= 0:
            prv[nxt[k]] = i
        count -= 1
        for a in (prv[i], i):
            b = nxt[a] if a >= 0 else -1
            if a >= 0 and b >= 0:
                heapq.heappush(heap, (abs(sv[b] - sv[a]), a, version[a], version[b]))
    keep = [i for i in range(m) if alive[i]]
    return [sv[i] for i in keep], [sw[i] for i in keep], [ss[i] for i in keep]


def fit_gap_table(
    feature_values: ArrayLike,
    gaps: ArrayLike,
    *,
    feature: str = "sq_norm",
    method: FitMethod = "isotonic",
    increasing: bool | None = True,
    n_bins: int = 16,
    min_count: int = 20,
    target: GapTarget = "lemma1",
    center: ArrayLike | None = None,
    source: str | None = None,
    n_quantiles: int = 201,
) -> GapTable:
    """Fit ``E[gap | feature]`` on calibration samples.

    Args:
        feature_values: one feature value per sample (see :mod:`selector.features`).
        gaps: the observed gap per sample.
        method: ``"isotonic"``, a monotone step function by pool-adjacent-violators, then adjacent
            blocks merged until each holds ``min_count`` samples and there are at most ``n_bins`` rows
            (merging adjacent blocks keeps the fit monotone); or ``"binned"``, ``n_bins`` quantile bins
            of the feature with the mean gap in each (no shape constraint).
        increasing: the isotonic direction; ``None`` picks the sign of the feature-gap correlation.
        center: recorded in the table (the caller computed ``feature_values`` on ``y_fast - center``).
        min_count: the fewest samples a row may hold.
        source: the identity of the model whose scores these are (see :meth:`GapTable.check_source`).
        n_quantiles: how many evenly spaced quantiles of the feature to keep (for a target slow-call share).

    Raises:
        CalibrationError: on empty, non-finite or mismatched inputs, or fewer samples than ``min_count``.
    """
    x = np.asarray(feature_values, dtype=float).reshape(-1)
    g = np.asarray(gaps, dtype=float).reshape(-1)
    if x.shape != g.shape:
        raise CalibrationError(f"{x.size} feature values but {g.size} gaps")
    if x.size == 0:
        raise CalibrationError("no calibration samples")
    if not (np.isfinite(x).all() and np.isfinite(g).all()):
        raise CalibrationError("feature values and gaps must be finite (found NaN or inf)")
    if n_bins < 1 or min_count < 1:
        raise ConfigError("n_bins and min_count must be >= 1")
    if x.size < min_count:
        raise CalibrationError(f"{x.size} samples is fewer than min_count={min_count}")

    ctr = None if center is None else tuple(float(c) for c in np.asarray(center, dtype=float).reshape(-1))
    quantiles = tuple(float(q) for q in np.quantile(x, np.linspace(0.0, 1.0, max(n_quantiles, 2))))

    order = np.argsort(x, kind="stable")
    x, g = x[order], g[order]
    # Equal feature values must get one prediction: pool them before fitting.
    ux, start, counts = np.unique(x, return_index=True, return_counts=True)
    sums = np.add.reduceat(g, start)

    if method == "binned":
        probs = np.linspace(0.0, 1.0, n_bins + 1)[1:-1]
        cuts = np.unique(np.quantile(x, probs)) if n_bins > 1 else np.array([])
        cuts = cuts[(cuts > x[0])]  # a cut at the minimum would leave an empty first row
        idx = np.searchsorted(cuts, x, side="right")
        vals = [float(v) for v in np.bincount(idx, weights=g, minlength=cuts.size + 1)]
        wts = [float(c) for c in np.bincount(idx, minlength=cuts.size + 1)]
        sizes = [1] * len(vals)
        # Merge under-filled bins into a neighbour (a quantile bin is short only where ties pile up).
        vals = [v / w if w else 0.0 for v, w in zip(vals, wts, strict=True)]
        edges = list(cuts)
        i = 0
        while len(vals) > 1 and i < len(vals):
            if wts[i] < min_count:
                j = i if i + 1 < len(vals) else i - 1
                _merge_adjacent(vals, wts, sizes, j)
                del edges[j]
                i = max(j - 1, 0)
            else:
                i += 1
        table = GapTable(feature, tuple(float(c) for c in edges), tuple(vals),
                         tuple(int(w) for w in wts), "binned", target, None, ctr, quantiles, source)
        return _with_residuals(table, x, g, n_quantiles)

    if method != "isotonic":
        raise ConfigError(f"method must be 'isotonic' or 'binned', got {method!r}")
    if increasing is None:
        increasing = bool(np.corrcoef(x, g)[0, 1] >= 0) if x.std() > 0 and g.std() > 0 else True
    y = sums / counts
    vals, wts, sizes = _pava(y if increasing else -y, counts.astype(float))
    if not increasing:
        vals = [-v for v in vals]
    # sizes count unique feature values per block; block k starts at unique value sum(sizes[:k]).
    vals, wts, sizes = _merge_blocks(vals, wts, sizes, min_count, n_bins)
    bounds = np.cumsum(sizes)[:-1]  # index of the first unique value of each block after the first
    iso_cuts = [float(0.5 * (ux[b - 1] + ux[b])) for b in bounds]
    table = GapTable(feature, tuple(iso_cuts), tuple(float(v) for v in vals),
                     tuple(int(w) for w in wts), "isotonic", target, increasing, ctr, quantiles, source)
    return _with_residuals(table, x, g, n_quantiles)


#: what keeps a log-ratio residual finite where a gap or a prediction is 0
RESIDUAL_FLOOR = 1e-6


def log_ratio_residuals(gaps: ArrayLike, predicted: ArrayLike, floor: float = RESIDUAL_FLOOR) -> NDArray[np.float64]:
    """``log((gap + floor) / (predicted + floor))``, per sample (gaps and predictions below 0 count as 0)."""
    g = np.maximum(np.asarray(gaps, dtype=float), 0.0)
    p = np.maximum(np.asarray(predicted, dtype=float), 0.0)
    return np.asarray(np.log((g + floor) / (p + floor)), dtype=float)


def _with_residuals(table: GapTable, x: NDArray[np.float64], g: NDArray[np.float64], n_quantiles: int) -> GapTable:
    """The table with the quantiles of its calibration samples' residuals (for a Lemma 1 gap, which is >= 0)."""
    if table.target != "lemma1" or (g < 0).any():
        return table
    r = log_ratio_residuals(g, np.asarray(table.lookup(x), dtype=float).reshape(-1))
    q = tuple(float(v) for v in np.quantile(r, np.linspace(0.0, 1.0, max(n_quantiles, 2))))
    return replace(table, residual_quantiles=q)
