"""Model-selection policies by name: ``fast``, ``slow``, ``random``, ``oracle`` and ``selector``.

Every policy answers two questions the same way:

* ``decide(y_fast, c_slow, weights, ...) -> Decision`` for one input (the edge service), and
* ``actions(y_fast, c_slow, weights, ...) -> ndarray`` of 0/1 for a whole stream (the benchmarks),
  vectorized where the policy allows it.

``oracle`` is the paper's unrealizable upper bound: it sees the slow output (Lemma 1) or the ground truth
(Theorem 1) and calls the slow model exactly when that earns more reward. Every policy keeps the fast
answer while the slow tier is unreachable (``c_slow = inf``): its cost, and so its reward, is unbounded.

The registry (:func:`make_policy`, :func:`register_policy`) lets the service and the benchmarks pick
a policy by name::

    >>> from selector import LinearRegressionBound, RewardWeights
    >>> p = make_policy("selector", estimator=LinearRegressionBound(0.1))
    >>> p.name, p.decide([1.0, 1.0, 1.0, 1.0], c_slow=2.5, weights=RewardWeights(1, 0.003)).model
    ('selector:lr_bound', 'slow')
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any, Literal, Protocol, get_args, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from selector.decision import Decision, decide, threshold
from selector.errors import ConfigError, UnknownNameError
from selector.estimators import EmpiricalGap, LossGapEstimator
from selector.features import Scores
from selector.reward import RewardWeights, squared_l2

__all__ = [
    "FastPolicy",
    "OraclePolicy",
    "Policy",
    "RandomPolicy",
    "SelectorPolicy",
    "SlowPolicy",
    "SERVING_ESTIMATORS",
    "SERVING_POLICIES",
    "ServingEstimator",
    "ServingPolicy",
    "available_policies",
    "make_policy",
    "register_policy",
]

#: The policies a service answers with, by name (the oracle needs every frame's slow answer: benchmarks only).
ServingPolicy = Literal["selector", "fast", "slow", "random"]
#: The loss-gap estimators a service builds for the selector from its calibration (``selector:<name>``).
ServingEstimator = Literal["empirical", "dnn_bound", "lr_bound"]
SERVING_POLICIES: tuple[str, ...] = get_args(ServingPolicy)
SERVING_ESTIMATORS: tuple[str, ...] = get_args(ServingEstimator)

Actions = NDArray[np.int8]


def _rows(y: ArrayLike) -> NDArray[np.float64]:
    a = np.asarray(y, dtype=float)
    return a[:, None] if a.ndim == 1 else a


def _thresholds(c_slow: ArrayLike, n: int, weights: RewardWeights) -> NDArray[np.float64]:
    c = np.broadcast_to(np.asarray(c_slow, dtype=float), (n,))
    if np.isnan(c).any() or (c < 0).any():
        raise ConfigError("c_slow must lie in [0, inf]")
    return weights.lam * c


def _unreachable(policy: str, c_slow: float, weights: RewardWeights, estimator: str | None = None,
                 gap: float | None = None) -> Decision:
    return Decision("fast", gap, math.inf, math.inf, weights.lam, policy, estimator,
                    "slow tier unreachable (c_slow = inf): fast answer kept")


@runtime_checkable
class Policy(Protocol):
    """The interface every registered policy implements."""

    name: str
    #: ``True`` for policies that need the slow output (or ground truth) at decision time.
    privileged: bool

    def decide(
        self, y_fast: ArrayLike, c_slow: float, weights: RewardWeights, *,
        y_slow: ArrayLike | None = None, y_true: ArrayLike | None = None, scores: Scores | None = None,
    ) -> Decision: ...

    def actions(
        self, y_fast: ArrayLike, c_slow: ArrayLike, weights: RewardWeights, *,
        y_slow: ArrayLike | None = None, y_true: ArrayLike | None = None, scores: Scores | None = None,
    ) -> Actions: ...


class _Fixed:
    privileged = False
    name: str
    model: Literal["fast", "slow"]

    def decide(self, y_fast: ArrayLike, c_slow: float, weights: RewardWeights, *,
               y_slow: ArrayLike | None = None, y_true: ArrayLike | None = None,
               scores: Scores | None = None) -> Decision:
        if math.isinf(c_slow):
            return _unreachable(self.name, c_slow, weights)
        return Decision(self.model, None, threshold(c_slow, weights), float(c_slow), weights.lam,
                        self.name, None, f"policy '{self.name}' always uses the {self.model} model")

    def actions(self, y_fast: ArrayLike, c_slow: ArrayLike, weights: RewardWeights, *,
                y_slow: ArrayLike | None = None, y_true: ArrayLike | None = None,
                scores: Scores | None = None) -> Actions:
        n = _rows(y_fast).shape[0]
        thr = _thresholds(c_slow, n, weights)
        return (np.isfinite(thr) & (self.model == "slow")).astype(np.int8)


@dataclass
class FastPolicy(_Fixed):
    """Benchmark **Fast**: never call the slow model."""

    name: str = "fast"
    model: Literal["fast", "slow"] = "fast"


@dataclass
class SlowPolicy(_Fixed):
    """Benchmark **Slow**: always call the slow model (while it is reachable)."""

    name: str = "slow"
    model: Literal["fast", "slow"] = "slow"


@dataclass
class RandomPolicy:
    """Benchmark **Random**: call the slow model with probability ``p`` (0.5 in the paper), seeded."""

    p: float = 0.5
    seed: int | None = 0
    name: str = "random"
    privileged: bool = False
    _rng: np.random.Generator = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if not 0 <= self.p <= 1:
            raise ConfigError(f"p must lie in [0, 1], got {self.p!r}")
        self._rng = np.random.default_rng(self.seed)

    def decide(self, y_fast: ArrayLike, c_slow: float, weights: RewardWeights, *,
               y_slow: ArrayLike | None = None, y_true: ArrayLike | None = None,
               scores: Scores | None = None) -> Decision:
        # flip first, as actions() does for every step, so the two stay in step while unreachable
        slow = bool(self._rng.random() < self.p)
        if math.isinf(c_slow):
            return _unreachable(self.name, c_slow, weights)
        return Decision("slow" if slow else "fast", None, threshold(c_slow, weights), float(c_slow),
                        weights.lam, self.name, None, f"coin flip with p = {self.p:g}")

    def actions(self, y_fast: ArrayLike, c_slow: ArrayLike, weights: RewardWeights, *,
                y_slow: ArrayLike | None = None, y_true: ArrayLike | None = None,
                scores: Scores | None = None) -> Actions:
        n = _rows(y_fast).shape[0]
        thr = _thresholds(c_slow, n, weights)
        return ((self._rng.random(n) < self.p) & np.isfinite(thr)).astype(np.int8)


@dataclass
class OraclePolicy:
    """Benchmark **Oracle**: knows the slow output and calls it exactly when it earns more reward.

    ``reference="slow"`` takes the slow model as the oracle (Lemma 1: the gap is ``L(y_fast, y_slow)``);
    ``reference="true"`` uses the ground truth (Theorem 1: ``L(y_fast, y_true) - L(y_slow, y_true)``).
    ``gap_fn(y_fast, y_slow, y_true)`` replaces both for a scenario whose loss is not a squared distance
    (the reachable sets' ``0 / inf`` loss of Eq. loss_nav); a NaN gap (``inf - inf``) counts as no gain.
    """

    reference: Literal["slow", "true"] = "slow"
    name: str = "oracle"
    privileged: bool = True
    gap_fn: Callable[[Any, Any, Any], Any] | None = None

    def __post_init__(self) -> None:
        if self.reference not in ("slow", "true"):
            raise ConfigError(f"reference must be 'slow' or 'true', got {self.reference!r}")

    def gaps(self, y_fast: ArrayLike, y_slow: ArrayLike | None, y_true: ArrayLike | None) -> Any:
        if self.gap_fn is not None:
            g = np.asarray(self.gap_fn(y_fast, y_slow, y_true), dtype=float)
            return np.where(np.isnan(g), 0.0, g) if g.ndim else (0.0 if np.isnan(g) else float(g))
        if y_slow is None:
            raise ConfigError("the oracle policy needs y_slow")
        if self.reference == "slow":
            return squared_l2(y_fast, y_slow)
        if y_true is None:
            raise ConfigError("the oracle policy with reference='true' needs y_true")
        return np.asarray(squared_l2(y_fast, y_true)) - np.asarray(squared_l2(y_slow, y_true))

    def decide(self, y_fast: ArrayLike, c_slow: float, weights: RewardWeights, *,
               y_slow: ArrayLike | None = None, y_true: ArrayLike | None = None,
               scores: Scores | None = None) -> Decision:
        gap = float(self.gaps(y_fast, y_slow, y_true))
        if math.isinf(c_slow):
            return _unreachable(self.name, c_slow, weights, f"true_gap:{self.reference}", gap)
        return decide(gap, c_slow, weights, estimator=f"true_gap:{self.reference}", policy=self.name)

    def actions(self, y_fast: ArrayLike, c_slow: ArrayLike, weights: RewardWeights, *,
                y_slow: ArrayLike | None = None, y_true: ArrayLike | None = None,
                scores: Scores | None = None) -> Actions:
        yf = _rows(y_fast)
        gaps = np.asarray(self.gaps(yf, _rows(y_slow) if y_slow is not None else None,
                                    _rows(y_true) if y_true is not None else None))
        thr = _thresholds(c_slow, yf.shape[0], weights)
        return (np.isfinite(thr) & (gaps > thr)).astype(np.int8)


@dataclass
class SelectorPolicy:
    """**Our Selector**: Lemma 1 with the loss gap estimated from the fast tier's output alone.

    The estimator is any :class:`selector.estimators.LossGapEstimator` (a paper bound, or the empirical table
    keyed on a feature of ``y_fast`` or on a score the fast tier emits, passed as ``scores``).
    ``loss_gaps`` exposes the estimate so wrappers (the budget) can reuse it.

    ``target_share`` replaces Lemma 1's threshold by a cut on the estimator's score: the quantile of the
    calibration scores above which that share of the calibration frames lies (as routers calibrate a
    threshold for a share of strong-model calls). It needs an empirical table with score quantiles; the
    frames it offloads are still those with the largest estimated gaps, only their number is fixed instead
    of priced. The slow tier being unreachable still keeps every answer local.
    """

    estimator: LossGapEstimator
    name: str = ""
    privileged: bool = False
    target_share: float | None = None
    _cut: float | None = field(default=None, init=False, repr=False)

    def __post_init__(self) -> None:
        if not self.name:
            self.name = f"selector:{self.estimator.name}"
        if self.target_share is not None:
            if not (isinstance(self.estimator, EmpiricalGap) and 0 <= self.target_share <= 1):
                raise ConfigError("target_share needs an empirical table and a share in [0, 1]")
            self._cut = self.estimator.table.feature_at_share(self.target_share)

    def loss_gaps(self, y_fast: ArrayLike, scores: Scores | None = None) -> NDArray[np.float64]:
        return np.asarray(self.estimator.estimate(_rows(y_fast), scores), dtype=float).reshape(-1)

    def decide(self, y_fast: ArrayLike, c_slow: float, weights: RewardWeights, *,
               y_slow: ArrayLike | None = None, y_true: ArrayLike | None = None,
               scores: Scores | None = None) -> Decision:
        y = np.asarray(y_fast, dtype=float)
        gap = float(self.estimator.estimate(y, scores))
        label, value = self.estimator.score(y, scores)
        if math.isinf(c_slow):
            d = _unreachable(self.name, c_slow, weights, self.estimator.name, gap)
            return replace(d, score=label, score_value=float(value), target_share=self.target_share,
                           score_threshold=self._cut)
        if self._cut is None or self.target_share is None:
            return decide(gap, c_slow, weights, estimator=self.estimator.name, policy=self.name, score=label,
                          score_value=float(value))
        slow = float(value) > self._cut
        cmp = ">" if slow else "<="
        reason = (f"target slow share {100 * self.target_share:.3g}%: {label} = {float(value):.4g} {cmp} "
                  f"{self._cut:.4g}, the cut above which that share of the calibration frames lies "
                  f"(estimated loss gap {gap:.4g})")
        return Decision("slow" if slow else "fast", gap, threshold(c_slow, weights), float(c_slow), weights.lam,
                        self.name, self.estimator.name, reason, label, float(value), self.target_share, self._cut)

    def actions(self, y_fast: ArrayLike, c_slow: ArrayLike, weights: RewardWeights, *,
                y_slow: ArrayLike | None = None, y_true: ArrayLike | None = None,
                scores: Scores | None = None) -> Actions:
        gaps = self.loss_gaps(y_fast, scores)
        thr = _thresholds(c_slow, gaps.size, weights)
        if self._cut is not None:
            _, value = self.estimator.score(_rows(y_fast), scores)
            return (np.isfinite(thr) & (np.asarray(value, dtype=float).reshape(-1) > self._cut)).astype(np.int8)
        return (np.isfinite(thr) & (gaps > thr)).astype(np.int8)


PolicyFactory = Callable[..., Policy]

_REGISTRY: dict[str, PolicyFactory] = {
    "fast": FastPolicy,
    "slow": SlowPolicy,
    "random": RandomPolicy,
    "oracle": OraclePolicy,
    "selector": SelectorPolicy,
}


def register_policy(name: str, factory: PolicyFactory, *, replace: bool = False) -> None:
    """Add a policy factory under ``name`` (``replace=True`` to overwrite an existing one)."""
    if name in _REGISTRY and not replace:
        raise ConfigError(f"policy {name!r} is already registered")
    _REGISTRY[name] = factory


def available_policies() -> list[str]:
    return sorted(_REGISTRY)


def make_policy(name: str, /, **kwargs: Any) -> Policy:
    """Build the policy ``name`` with its keyword arguments (for ``selector``: ``estimator=``)."""
    try:
        factory = _REGISTRY[name]
    except KeyError:
        raise UnknownNameError("policy", name, list(_REGISTRY)) from None
    try:
        return factory(**kwargs)
    except TypeError as exc:
        raise ConfigError(f"bad arguments for policy {name!r}: {exc}") from exc
