"""Calibration of the estimators from paired samples ``(y_fast, y_slow[, y_true])``.

``calibrate`` fits, in one pass over a calibration split:

* ``epsilon`` for a chosen ``delta``: the smallest eps for which the coreset relation holds on at least a
  ``1 - delta`` share of the samples. The relation is Eq. coresetDNN, ``y_fast in [(1-eps) y_slow,
  (1+eps) y_slow]`` per coordinate (``relation="two_sided"``, the default), or Eq. coresetLR,
  ``y_fast in [y_slow, (1+eps) y_slow]`` (``relation="one_sided"``). Each sample has its own smallest
  eps (the largest relative deviation over its coordinates, ``inf`` where no eps works). With
  ``finite_sample=True`` (the default) the fitted eps is their ``ceil((1 - delta)(n + 1))``-th smallest:
  for a new sample exchangeable with the calibration set, the relation then holds with probability at
  least ``1 - delta`` (the split-conformal argument). With ``finite_sample=False`` it is the
  ``ceil((1 - delta) n)``-th smallest, the empirical quantile, which carries no such guarantee.
* ``M``, an upper bound on ``L(y_fast, y_slow)``: the *physical* bound when the caller gives one
  (:func:`physical_loss_bound` from output ranges), otherwise the *observed maximum* on the samples;
  ``M_source`` records which.
* the empirical gap table of :class:`selector.estimators.EmpiricalGap`.

A :class:`Calibration` saves to and loads from JSON with a format name and a schema version.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from selector.errors import CalibrationError, ConfigError, SchemaError, UnknownNameError
from selector.estimators import (
    DNNBound,
    EmpiricalGap,
    FitMethod,
    GapTable,
    LinearRegressionBound,
    fit_gap_table,
)
from selector.features import Scores, compute_feature, score_name
from selector.reward import squared_l2

__all__ = [
    "CALIBRATION_FORMAT",
    "SCHEMA_VERSION",
    "Calibration",
    "calibrate",
    "check_pairs",
    "fit_epsilon",
    "per_sample_epsilon",
    "physical_loss_bound",
]

CALIBRATION_FORMAT = "edgecloud.selector.calibration"
#: 2 added the table's ``score_quantiles`` and ``source`` (tables keyed on a score of the fast tier); files of
#: version 1 still load, without them.
SCHEMA_VERSION = 2
READABLE_SCHEMA_VERSIONS = (1, 2)

Relation = Literal["two_sided", "one_sided"]


def _as_2d(name: str, y: ArrayLike) -> NDArray[np.float64]:
    try:
        a = np.asarray(y, dtype=float)
    except (TypeError, ValueError) as exc:
        raise CalibrationError(f"{name} is not numeric: {exc}") from exc
    if a.ndim == 1:
        a = a[:, None]
    if a.ndim != 2:
        raise CalibrationError(f"{name} must have shape (n, m), got {a.shape}")
    if a.shape[0] == 0 or a.shape[1] == 0:
        raise CalibrationError(f"{name} is empty (shape {a.shape})")
    if not np.isfinite(a).all():
        bad = int((~np.isfinite(a)).any(axis=1).sum())
        raise CalibrationError(f"{name} has {bad} row(s) with NaN or inf")
    return a


def check_pairs(
    y_fast: ArrayLike, y_slow: ArrayLike, y_true: ArrayLike | None = None
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64] | None]:
    """Validate paired outputs: same shape ``(n, m)`` (1-D means ``m = 1``), finite, non-empty."""
    yf = _as_2d("y_fast", y_fast)
    ys = _as_2d("y_slow", y_slow)
    if yf.shape != ys.shape:
        raise CalibrationError(f"y_fast has shape {yf.shape} but y_slow has shape {ys.shape}")
    yt = None
    if y_true is not None:
        yt = _as_2d("y_true", y_true)
        if yt.shape != yf.shape:
            raise CalibrationError(f"y_true has shape {yt.shape} but y_fast has shape {yf.shape}")
    return yf, ys, yt


def per_sample_epsilon(y_fast: ArrayLike, y_slow: ArrayLike, relation: Relation = "two_sided") -> NDArray[np.float64]:
    """For each sample, the smallest eps for which the coreset relation holds on all its coordinates.

    ``two_sided`` (Eq. coresetDNN): ``max_j |y_fast_j - y_slow_j| / |y_slow_j|``.
    ``one_sided`` (Eq. coresetLR): ``max_j (y_fast_j - y_slow_j) / y_slow_j`` when every ratio is
    ``>= 0`` (``y_fast`` lies on the far side of ``y_slow`` from 0), else ``inf``.
    A coordinate with ``y_slow_j = 0`` needs ``y_fast_j = 0`` too, or no eps works.
    """
    yf, ys, _ = check_pairs(y_fast, y_slow)
    diff = yf - ys
    zero = ys == 0.0
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(zero, np.where(diff == 0.0, 0.0, np.inf), diff / np.where(zero, 1.0, ys))
    if relation == "two_sided":
        return np.abs(ratio).max(axis=1)
    if relation == "one_sided":
        return np.where((ratio >= 0).all(axis=1), ratio.max(axis=1), np.inf)
    raise ConfigError(f"relation must be 'two_sided' or 'one_sided', got {relation!r}")


def fit_epsilon(
    y_fast: ArrayLike,
    y_slow: ArrayLike,
    delta: float,
    *,
    relation: Relation = "two_sided",
    finite_sample: bool = True,
) -> float:
    """The smallest eps for which the relation holds on a ``1 - delta`` share of the samples.

    Returns ``inf`` when no finite eps does (for instance ``relation="one_sided"`` on outputs whose
    errors take both signs). See the module docstring for ``finite_sample``.
    """
    if not 0 <= delta < 1:
        raise ConfigError(f"delta must lie in [0, 1), got {delta!r}")
    eps_i = np.sort(per_sample_epsilon(y_fast, y_slow, relation))
    n = eps_i.size
    # the tolerance keeps float noise (0.59 * 100 = 59.000000000000007) from skipping an order statistic
    k = math.ceil((1 - delta) * (n + 1 if finite_sample else n) - 1e-9)
    if k > n:
        return math.inf
    return float(eps_i[max(k, 1) - 1])


def physical_loss_bound(low: ArrayLike, high: ArrayLike) -> float:
    """``M`` for outputs known to lie in a box ``[low, high]``: the largest squared L2 distance in it."""
    lo = np.asarray(low, dtype=float)
    hi = np.asarray(high, dtype=float)
    if lo.shape != hi.shape or not (np.isfinite(lo).all() and np.isfinite(hi).all()) or (hi < lo).any():
        raise ConfigError("output bounds must be finite with low <= high")
    return float(np.square(hi - lo).sum())


@dataclass(frozen=True)
class Calibration:
    """What the selector's estimators need, fitted on a calibration split.

    Example::

        >>> rng = np.random.default_rng(0)
        >>> y_slow = rng.uniform(0.2, 1.0, size=(1000, 4))
        >>> y_fast = y_slow * rng.uniform(0.95, 1.05, size=(1000, 4))
        >>> cal = calibrate(y_fast, y_slow, delta=0.05)
        >>> round(cal.epsilon, 2)
        0.05
        >>> cal.estimator("dnn_bound").name
        'dnn_bound'
    """

    epsilon: float
    delta: float
    M: float
    M_source: Literal["physical", "observed_max"]
    relation: Relation
    n_samples: int
    output_dim: int
    share_within_epsilon: float
    finite_sample: bool = False
    table: GapTable | None = None
    loss: str = "squared_l2"
    metadata: dict[str, Any] = field(default_factory=dict)

    def estimator(self, name: str) -> LinearRegressionBound | DNNBound | EmpiricalGap:
        """Build the estimator ``name`` (``lr_bound``, ``dnn_bound`` or ``empirical``) from this calibration.

        ``lr_bound`` (Eq. offPolLR) is a bound only under its premise, Property 1: the one-sided relation of
        Eq. coresetLR holding on every input (``delta = 0``). Any other calibration refuses it with a
        :class:`CalibrationError`; ``dnn_bound`` (Eq. offPolDNN) is the bound for a two-sided relation or a
        ``delta > 0``.
        """
        if name == LinearRegressionBound.name:
            if self.relation != "one_sided" or self.delta > 0:
                raise CalibrationError(
                    "lr_bound (Eq. offPolLR) bounds the gap only when the one-sided relation of Eq. coresetLR "
                    f"holds on every input; this calibration's epsilon is for the {self.relation.replace('_', '-')} "
                    f"relation with delta = {self.delta:g}: use dnn_bound (Eq. offPolDNN), which matches it, "
                    "or empirical")
            return LinearRegressionBound(self.epsilon)
        if name == DNNBound.name:
            return DNNBound(self.epsilon, self.delta, self.M)
        if name == EmpiricalGap.name:
            if self.table is None:
                raise CalibrationError("this calibration has no empirical table")
            return EmpiricalGap(self.table)
        raise UnknownNameError("estimator", name, ["dnn_bound", "empirical", "lr_bound"])

    def summary(self) -> str:
        """A short human-readable description, with the table when there is one."""
        lines = [
            f"epsilon = {self.epsilon:.6g} ({self.relation} relation, holds on "
            f"{100 * self.share_within_epsilon:.2f}% of {self.n_samples} samples; delta = {self.delta:g})",
            f"M = {self.M:.6g} ({self.M_source.replace('_', ' ')})",
        ]
        if self.table is not None:
            lines.append(self.table.render())
        return "\n".join(lines)

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": CALIBRATION_FORMAT,
            "schema_version": SCHEMA_VERSION,
            "epsilon": self.epsilon if math.isfinite(self.epsilon) else None,
            "delta": self.delta,
            "M": self.M,
            "M_source": self.M_source,
            "relation": self.relation,
            "finite_sample": self.finite_sample,
            "n_samples": self.n_samples,
            "output_dim": self.output_dim,
            "share_within_epsilon": self.share_within_epsilon,
            "loss": self.loss,
            "table": None if self.table is None else self.table.to_dict(),
            "metadata": self.metadata,
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Calibration:
        if not isinstance(data, dict) or data.get("format") != CALIBRATION_FORMAT:
            raise SchemaError(f"not a selector calibration (format should be {CALIBRATION_FORMAT!r})")
        version = data.get("schema_version")
        if version not in READABLE_SCHEMA_VERSIONS:
            raise SchemaError(f"calibration schema_version {version!r} is not supported (this version reads "
                              f"{', '.join(map(str, READABLE_SCHEMA_VERSIONS))})")
        try:
            table = data.get("table")
            eps = data["epsilon"]
            return cls(
                epsilon=math.inf if eps is None else float(eps),
                delta=float(data["delta"]),
                M=float(data["M"]),
                M_source=data["M_source"],
                relation=data["relation"],
                n_samples=int(data["n_samples"]),
                output_dim=int(data["output_dim"]),
                share_within_epsilon=float(data["share_within_epsilon"]),
                finite_sample=bool(data.get("finite_sample", False)),
                table=None if table is None else GapTable.from_dict(table),
                loss=str(data.get("loss", "squared_l2")),
                metadata=dict(data.get("metadata") or {}),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise CalibrationError(f"malformed calibration: {exc!r}") from exc

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, allow_nan=False)

    def save(self, path: str | os.PathLike[str]) -> Path:
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        tmp = p.with_suffix(p.suffix + ".tmp")
        tmp.write_text(self.to_json() + "\n")
        tmp.replace(p)  # atomic: a reader never sees half a file
        return p

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> Calibration:
        p = Path(path)
        try:
            data = json.loads(p.read_text())
        except FileNotFoundError:
            raise CalibrationError(f"calibration file not found: {p}") from None
        except json.JSONDecodeError as exc:
            raise CalibrationError(f"{p} is not valid JSON: {exc}") from exc
        return cls.from_dict(data)


def calibrate(
    y_fast: ArrayLike,
    y_slow: ArrayLike,
    y_true: ArrayLike | None = None,
    *,
    delta: float = 0.05,
    relation: Relation = "two_sided",
    finite_sample: bool = True,
    M: float | None = None,
    feature: str = "sq_norm",
    center: Literal["mean"] | ArrayLike | None = None,
    method: FitMethod = "isotonic",
    n_bins: int = 16,
    min_count: int = 20,
    table_target: Literal["lemma1", "theorem1"] = "lemma1",
    metadata: dict[str, Any] | None = None,
    scores: Scores | None = None,
    source: str | None = None,
) -> Calibration:
    """Fit epsilon, M and the empirical gap table on paired calibration samples.

    Args:
        y_fast, y_slow: outputs of the two models on the same inputs, shape ``(n, m)``.
        y_true: ground truth, needed only for ``table_target="theorem1"``.
        delta: the share of samples allowed outside the coreset relation.
        M: a physical bound on the loss (``M_source="physical"``); ``None`` uses the observed maximum.
        feature, method, n_bins, min_count: the empirical table (see :func:`fit_gap_table`).
        center: compute the table's feature on ``y_fast - center``; ``"mean"`` uses the mean fast
            output of the calibration samples.
        table_target: ``"lemma1"`` fits ``E[L(y_fast, y_slow)]``; ``"theorem1"`` fits
            ``E[L(y_fast, y_true) - L(y_slow, y_true)]``.
        scores, source: for ``feature="score:<name>"``, the fast tier's scores on the same inputs (one array
            of length ``n`` per name) and the identity of the model that emitted them.

    Raises:
        CalibrationError: on empty, non-finite or mismatched data.
    """
    yf, ys, yt = check_pairs(y_fast, y_slow, y_true)
    eps = fit_epsilon(yf, ys, delta, relation=relation, finite_sample=finite_sample)
    eps_i = per_sample_epsilon(yf, ys, relation)
    lemma_gap = squared_l2(yf, ys)
    if M is None:
        m_value, m_source = float(lemma_gap.max()), "observed_max"
    else:
        if not (math.isfinite(M) and M >= 0):
            raise ConfigError(f"M must be finite and >= 0, got {M!r}")
        m_value, m_source = float(M), "physical"
    if table_target == "theorem1":
        if yt is None:
            raise CalibrationError("table_target='theorem1' needs y_true")
        gaps = squared_l2(yf, yt) - squared_l2(ys, yt)
        increasing = None
    elif table_target == "lemma1":
        gaps, increasing = lemma_gap, True
    else:
        raise ConfigError(f"table_target must be 'lemma1' or 'theorem1', got {table_target!r}")
    if score_name(feature) is not None and center is not None:
        raise ConfigError("a table keyed on a score takes no center")
    if isinstance(center, str):
        if center != "mean":
            raise ConfigError(f"center must be 'mean', a vector or None, got {center!r}")
        ctr: NDArray[np.float64] | None = yf.mean(axis=0)
    else:
        ctr = None if center is None else np.asarray(center, dtype=float).reshape(-1)
        if ctr is not None and ctr.shape != (yf.shape[1],):
            raise ConfigError(f"center has {ctr.size} entries for outputs of dimension {yf.shape[1]}")
    values = compute_feature(feature, yf if ctr is None else yf - ctr, scores)
    if values.shape != (yf.shape[0],):
        raise CalibrationError(f"feature {feature!r} has shape {values.shape} for {yf.shape[0]} samples")
    table = fit_gap_table(
        values, gaps, feature=feature, method=method, increasing=increasing, n_bins=n_bins,
        min_count=min(min_count, yf.shape[0]), target=table_target, center=ctr, source=source,
    )
    return Calibration(
        epsilon=eps,
        delta=float(delta),
        M=m_value,
        M_source=m_source,  # type: ignore[arg-type]
        relation=relation,
        n_samples=int(yf.shape[0]),
        output_dim=int(yf.shape[1]),
        share_within_epsilon=float(np.mean(eps_i <= eps)),
        finite_sample=finite_sample,
        table=table,
        metadata=dict(metadata or {}),
    )
