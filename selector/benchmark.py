"""Scoring policies on a stream: per-step reward (Eq. 1), cumulative reward, and the paper's comparisons.

This is the one place where the benchmarks of every scenario (linear regression, DNN perception, the
rover's reachable sets, the live load test) turn actions into rewards, so they all count alike.

Loss convention: ``reference="slow"`` scores against the slow output (Lemma 1; the paper's setting, where
``L(y_slow, y_oracle) = 0``), ``reference="true"`` against ground truth (Theorem 1).

Headline comparisons, for rewards that are negative (as Eq. 1's are):

* improvement over the best realizable baseline ``B`` (the best of Fast, Slow, Random):
  ``(R_selector - R_B) / |R_B|``;
* gap to the oracle: ``(R_oracle - R_selector) / |R_oracle|``.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from selector.errors import ConfigError
from selector.reward import Costs, RewardWeights, cost, reward, squared_l2

__all__ = [
    "REALIZABLE_BASELINES",
    "Headline",
    "PolicyRun",
    "Summary",
    "headline",
    "relative_change",
    "score_actions",
    "summarize",
]

REALIZABLE_BASELINES = ("fast", "slow", "random")


@dataclass(frozen=True)
class PolicyRun:
    """Per-step record of one policy on one stream."""

    policy: str
    actions: NDArray[np.int8]
    loss: NDArray[np.float64]
    cost: NDArray[np.float64]
    reward: NDArray[np.float64]

    @property
    def n(self) -> int:
        return int(self.actions.size)

    @property
    def cumulative_reward(self) -> NDArray[np.float64]:
        return np.cumsum(self.reward)


def score_actions(
    policy: str,
    actions: ArrayLike,
    y_fast: ArrayLike,
    y_slow: ArrayLike,
    costs: Costs,
    weights: RewardWeights,
    *,
    y_true: ArrayLike | None = None,
    reference: Literal["slow", "true"] = "slow",
    c_slow: ArrayLike | None = None,
    loss_fast: ArrayLike | None = None,
    loss_slow: ArrayLike | None = None,
) -> PolicyRun:
    """Eq. 1 per step for given actions. Precomputed ``loss_fast``/``loss_slow`` skip the loss pass."""
    raw = np.asarray(actions).reshape(-1)
    if raw.size and not np.isin(raw, (0, 1)).all():  # before the cast, which would truncate 0.7 to 0
        raise ConfigError("actions must be 0 (fast) or 1 (slow)")
    a = raw.astype(np.int8)
    if loss_fast is None or loss_slow is None:
        loss_fast, loss_slow = stream_losses(y_fast, y_slow, y_true=y_true, reference=reference)
    lf = np.asarray(loss_fast, dtype=float).reshape(-1)
    ls = np.asarray(loss_slow, dtype=float).reshape(-1)
    if not (a.size == lf.size == ls.size):
        raise ConfigError(f"{a.size} actions for {lf.size} steps")
    cs = costs.c_slow if c_slow is None else np.asarray(c_slow, dtype=float)
    loss = np.where(a == 1, ls, lf)
    step_cost = np.asarray(cost(a, costs.c_fast, cs), dtype=float)
    r = np.asarray(reward(a, lf, ls, costs, weights, c_slow=cs), dtype=float)
    return PolicyRun(policy, a, loss, np.broadcast_to(step_cost, a.shape).astype(float), r)


def stream_losses(
    y_fast: ArrayLike, y_slow: ArrayLike, *, y_true: ArrayLike | None = None,
    reference: Literal["slow", "true"] = "slow",
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``(L(y_fast, ref), L(y_slow, ref))`` per step for the chosen reference."""
    if reference == "slow":
        lf = np.asarray(squared_l2(y_fast, y_slow), dtype=float)
        return lf.reshape(-1), np.zeros(lf.size)
    if reference == "true":
        if y_true is None:
            raise ConfigError("reference='true' needs y_true")
        return (np.asarray(squared_l2(y_fast, y_true), dtype=float).reshape(-1),
                np.asarray(squared_l2(y_slow, y_true), dtype=float).reshape(-1))
    raise ConfigError(f"reference must be 'slow' or 'true', got {reference!r}")


@dataclass(frozen=True)
class Summary:
    """Totals of one policy over one or more runs (trials); spreads (std, p05, p95) are across trials."""

    policy: str
    trials: int
    steps: int
    total_reward_mean: float
    total_reward_std: float
    total_reward_p05: float
    total_reward_p95: float
    mean_loss: float
    mean_loss_std: float
    mean_cost: float
    mean_cost_std: float
    slow_share: float
    slow_share_std: float

    @classmethod
    def from_trials(cls, policy: str, steps: int, totals: ArrayLike, mean_losses: ArrayLike,
                    mean_costs: ArrayLike, slow_shares: ArrayLike) -> Summary:
        """From per-trial figures: total reward, mean loss, mean cost and slow-call share of each trial."""
        tot, loss, cost, share = (np.asarray(v, dtype=float).reshape(-1)
                                  for v in (totals, mean_losses, mean_costs, slow_shares))
        if not (tot.size == loss.size == cost.size == share.size) or tot.size == 0:
            raise ConfigError("per-trial figures must be non-empty and of equal length")
        return cls(policy, int(tot.size), int(steps), float(tot.mean()), float(tot.std()),
                   float(np.quantile(tot, 0.05)), float(np.quantile(tot, 0.95)),
                   float(loss.mean()), float(loss.std()), float(cost.mean()), float(cost.std()),
                   float(share.mean()), float(share.std()))

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


def summarize(runs: Iterable[PolicyRun]) -> Summary:
    """Aggregate runs of one policy (one per trial)."""
    runs = list(runs)
    if not runs:
        raise ConfigError("no runs to summarize")
    names = {r.policy for r in runs}
    if len(names) != 1:
        raise ConfigError(f"runs of several policies: {sorted(names)}")
    return Summary.from_trials(
        runs[0].policy, runs[0].n, [r.reward.sum() for r in runs], [r.loss.mean() for r in runs],
        [r.cost.mean() for r in runs], [r.actions.mean() for r in runs],
    )


@dataclass(frozen=True)
class Headline:
    """The paper's comparisons for one selector."""

    selector: str
    best_baseline: str
    improvement_over_best_baseline: float
    gap_to_oracle: float | None
    slow_share: float

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


def relative_change(a: float, b: float) -> float:
    """``(a - b) / |b|``: how much more ``a`` is than ``b``, relative to ``b`` (the standard reading of "x%
    higher reward than b"); ``+-inf`` when ``b`` is 0 and ``a`` is not.

    >>> relative_change(-1.0, -2.0), relative_change(-2.0, -1.0)
    (0.5, -1.0)
    """
    return (a - b) / abs(b) if b != 0 else (0.0 if a == b else math.copysign(math.inf, a - b))


def headline(
    totals: Mapping[str, float],
    selector: str,
    *,
    baselines: Iterable[str] = REALIZABLE_BASELINES,
    oracle: str | None = "oracle",
    slow_share: float = math.nan,
) -> Headline:
    """Improvement of ``selector`` over the best realizable baseline and its gap to the oracle.

    Args:
        totals: total (or mean) reward per policy name.
    """
    present = [b for b in baselines if b in totals]
    if not present:
        raise ConfigError("no realizable baseline among the totals")
    best = max(present, key=lambda b: totals[b])
    r_sel = totals[selector]
    gap = None
    if oracle is not None and oracle in totals:
        gap = -relative_change(r_sel, totals[oracle])  # (R_oracle - R_selector) / |R_oracle|
    return Headline(selector, best, relative_change(r_sel, totals[best]), gap, slow_share)
