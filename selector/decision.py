"""The decision rule of Theorem 1 and Lemma 1, and the decision record that crosses every boundary.

Theorem 1: with an oracle, call the slow model iff

    (beta / alpha) * c_slow < E[ L(y_fast, y_oracle) - L(y_slow, y_oracle) ]

Lemma 1: when the slow model is the oracle (``L(y_slow, y_oracle) = 0``), iff

    (beta / alpha) * c_slow < E[ L(y_fast, y_slow) ]

Both compare an *estimated loss gap* (a score, from :mod:`selector.estimators`) with a *threshold*
``lambda * c_slow``; :func:`decide` keeps the two apart, and :class:`Decision` records both so a person can
read why a frame was or was not offloaded. The inequality is strict, as in the paper: at equality the
fast answer is kept.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, fields
from typing import Any, Literal

from selector.errors import ConfigError
from selector.reward import RewardWeights

__all__ = ["Decision", "Model", "decide", "threshold"]

Model = Literal["fast", "slow"]


def threshold(c_slow: float, weights: RewardWeights) -> float:
    """``(beta / alpha) * c_slow``: the loss gap above which the slow call pays for itself."""
    c_slow = float(c_slow)
    if math.isnan(c_slow) or c_slow < 0:
        raise ConfigError(f"c_slow must lie in [0, inf], got {c_slow!r}")
    return weights.lam * c_slow


def _json_float(x: float | None) -> float | None:
    # JSON has no infinity; an unreachable slow tier (c_slow = inf) is written as null.
    if x is None or not math.isfinite(x):
        return None
    return x


@dataclass(frozen=True, slots=True)
class Decision:
    """Why one input was (or was not) sent to the slow model.

    Attributes:
        model: ``"slow"`` when the slow model is also called, else ``"fast"``.
        loss_gap: the estimated ``E[L(y_fast, y_slow)]`` (or Theorem 1's gap), ``None`` for policies
            that do not estimate one (fast, slow, random).
        threshold: ``lambda * c_slow``; ``inf`` when the slow tier is unreachable.
        c_slow: the slow tier's cost used for this decision (measured, in the caller's unit).
        lam: ``beta / alpha`` used for this decision.
        policy: the policy's registry name.
        estimator: the loss-gap estimator's name, ``None`` when there is none.
        reason: one human-readable sentence.
        score: what the estimate was read from (``"score:gap_head"``, ``"sq_norm"``, ...), ``None`` when
            there is no estimate.
        score_value: that quantity's value for this input.
        target_share: set when the policy offloads a target share of frames instead of comparing the gap
            with ``lambda * c_slow``; the cut on the score is then ``score_threshold``.
        score_threshold: the cut on ``score`` that a target share set (calibration quantile).

    ``to_dict()`` writes non-finite floats as ``null`` (JSON has no infinity) and ``from_dict`` reads a
    ``null`` threshold or c_slow back as ``inf``.

    Example::

        >>> d = decide(0.02, c_slow=2.5, weights=RewardWeights(1.0, 0.003), estimator="lr_bound")
        >>> d.model, round(d.threshold, 4)
        ('slow', 0.0075)
    """

    model: Model
    loss_gap: float | None
    threshold: float
    c_slow: float
    lam: float
    policy: str = "selector"
    estimator: str | None = None
    reason: str = ""
    score: str | None = None
    score_value: float | None = None
    target_share: float | None = None
    score_threshold: float | None = None

    @property
    def use_slow(self) -> bool:
        return self.model == "slow"

    @property
    def action(self) -> int:
        """The paper's ``a``: 1 for the slow model, 0 for the fast one."""
        return int(self.use_slow)

    def to_dict(self) -> dict[str, Any]:
        return {
            "model": self.model,
            "loss_gap": _json_float(self.loss_gap),
            "threshold": _json_float(self.threshold),
            "c_slow": _json_float(self.c_slow),
            "lam": self.lam,
            "policy": self.policy,
            "estimator": self.estimator,
            "reason": self.reason,
            "score": self.score,
            "score_value": _json_float(self.score_value),
            "target_share": self.target_share,
            "score_threshold": _json_float(self.score_threshold),
        }

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), allow_nan=False)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Decision:
        known = {f.name for f in fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ConfigError(f"unknown decision fields: {sorted(unknown)}")
        d = dict(data)
        for key in ("threshold", "c_slow"):
            if d.get(key) is None:
                d[key] = math.inf
        if d.get("model") not in ("fast", "slow"):
            raise ConfigError(f"model must be 'fast' or 'slow', got {d.get('model')!r}")
        return cls(**d)


def decide(
    loss_gap: float,
    c_slow: float,
    weights: RewardWeights,
    *,
    estimator: str | None = None,
    policy: str = "selector",
    score: str | None = None,
    score_value: float | None = None,
) -> Decision:
    """Lemma 1 (or Theorem 1, given Theorem 1's gap): slow iff ``lambda * c_slow < loss_gap``.

    Args:
        loss_gap: the estimated expected loss gap for this input.
        c_slow: the slow tier's current cost; ``inf`` means unreachable, and never offloads.
        weights: alpha and beta of Eq. 1.
        score, score_value: what the estimate was read from, recorded in the decision.
    """
    gap = float(loss_gap)
    if math.isnan(gap):
        raise ConfigError("loss_gap is NaN")
    thr = threshold(c_slow, weights)
    if math.isinf(thr):
        return Decision("fast", gap, thr, float(c_slow), weights.lam, policy, estimator,
                        "slow tier unreachable (c_slow = inf): fast answer kept", score, score_value)
    read = "" if score is None or score_value is None else f" (from {score} = {score_value:.4g})"
    if thr < gap:
        model: Model = "slow"
        reason = (f"estimated loss gap {gap:.4g}{read} > threshold {thr:.4g} = lambda {weights.lam:.4g} x "
                  f"c_slow {c_slow:.4g}")
    else:
        model = "fast"
        reason = (f"estimated loss gap {gap:.4g}{read} <= threshold {thr:.4g} = lambda {weights.lam:.4g} x "
                  f"c_slow {c_slow:.4g}")
    return Decision(model, gap, thr, float(c_slow), weights.lam, policy, estimator, reason, score, score_value)
