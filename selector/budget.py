"""Budget mode: keep the slow-call rate, or the spend per second, under a user budget.

The paper's reward prices cost through ``beta``; a user often has a hard budget instead ("at most 20% of
frames to the cloud", "at most 0.05 s of cloud time per second"). :class:`BudgetedPolicy` wraps a
score-based policy (the selector) and raises its threshold online.

The rule (online primal-dual for ``max E[R]`` subject to ``E[spend] <= budget``):

* every offload consumes a resource ``r_t``: 1 call (``kind="rate"``) or ``c_slow`` cost units
  (``kind="spend"``); at every step the budget accrues an allowance ``b_t``: ``limit`` calls per input
  for ``rate``, ``limit * dt`` for ``spend`` (``dt`` is the time since the previous input);
* with a price ``nu_t >= 0`` on the resource, the Lagrangian of Eq. 1 is maximised per step by
  offloading iff ``loss_gap > lambda * c_slow + nu_t * r_t / alpha``. This is Lemma 1 with the
  threshold shifted by the price of the budget;
* after each step the price follows the constraint's violation (projected dual subgradient):
  ``nu_{t+1} = max(0, nu_t + eta * scale_t * (w_t * r_t - b_t) / unit^2)``, where ``w_t`` is 1 when the
  input *wanted* the slow model at the current price (its gap exceeds the shifted threshold), whether or
  not the hard cap below then let it through; ``scale_t`` is a running mean of the estimated gaps and
  ``unit`` is ``1`` for ``rate`` and the running mean of ``c_slow`` for ``spend``, so ``eta`` is free of
  units (the price is in loss per resource unit);
* with ``strict=True`` (the default) a token bucket of ``burst`` resource units, refilled by ``b_t``,
  must also cover ``r_t``: the spend up to any step then never exceeds ``sum(b_t) + burst``. The price
  picks *which* inputs get the budget (the ones with the largest gaps); the bucket makes the limit hard.

Example::

    >>> from selector import LinearRegressionBound, RewardWeights, SelectorPolicy
    >>> base = SelectorPolicy(LinearRegressionBound(0.1))
    >>> policy = BudgetedPolicy(base, Budget(kind="rate", limit=0.1))
    >>> y = np.random.default_rng(0).uniform(0, 1, size=(20_000, 4))
    >>> a = policy.actions(y, c_slow=0.0, weights=RewardWeights(1.0, 0.003))
    >>> bool(a.mean() <= 0.1 + policy.budget.burst / len(a))
    True
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from selector.decision import Decision, threshold
from selector.errors import ConfigError
from selector.features import Scores
from selector.policies import SelectorPolicy
from selector.reward import RewardWeights

__all__ = ["Budget", "BudgetedPolicy"]


@dataclass(frozen=True, slots=True)
class Budget:
    """A budget on slow calls.

    ``kind="rate"``: ``limit`` is the largest share of inputs sent to the slow model (0..1).
    ``kind="spend"``: ``limit`` is the largest slow-tier cost per second of wall time (for ``c_slow`` in
    seconds of latency, the share of time spent waiting on the cloud).
    ``burst``: how far ahead of the budget the hard cap lets spending run, in resource units
    (calls, or cost units).
    """

    kind: Literal["rate", "spend"] = "rate"
    limit: float = 0.2
    eta: float = 0.05
    burst: float = 5.0
    strict: bool = True

    def __post_init__(self) -> None:
        if self.kind not in ("rate", "spend"):
            raise ConfigError(f"budget kind must be 'rate' or 'spend', got {self.kind!r}")
        if not (math.isfinite(self.limit) and self.limit >= 0):
            raise ConfigError(f"budget limit must be finite and >= 0, got {self.limit!r}")
        if self.kind == "rate" and self.limit > 1:
            raise ConfigError(f"a rate budget is a share of inputs in [0, 1], got {self.limit!r}")
        if not (self.eta > 0 and math.isfinite(self.eta)):
            raise ConfigError(f"eta must be finite and > 0, got {self.eta!r}")
        if not (self.burst >= 0 and math.isfinite(self.burst)):
            raise ConfigError(f"burst must be finite and >= 0, got {self.burst!r}")


class BudgetedPolicy:
    """A :class:`SelectorPolicy` whose threshold is raised online to respect a :class:`Budget`.

    State (the price ``nu``, the token bucket, the running scales) lives in the instance: one instance per
    stream. ``now`` (seconds) is needed for ``kind="spend"``; ``actions`` takes per-step timestamps.
    """

    privileged = False

    def __init__(self, base: SelectorPolicy, budget: Budget, *, name: str | None = None) -> None:
        if not isinstance(base, SelectorPolicy):
            raise ConfigError("BudgetedPolicy wraps a SelectorPolicy (it needs the estimated loss gap)")
        self.base = base
        self.budget = budget
        self.name = name or f"{base.name}+budget:{budget.kind}={budget.limit:g}"
        self.reset()

    def reset(self) -> None:
        self.price = 0.0
        self.tokens = self.budget.burst
        self._gap_scale: float | None = None
        self._cost_scale: float | None = None
        self._last_now: float | None = None
        self.spent = 0.0
        self.allowed = 0.0

    def _step(self, gap: float, c_slow: float, lam: float, alpha: float, now: float | None) -> tuple[bool, float, str]:
        """One decision and the state update; returns (offload, effective threshold, outcome)."""
        b = self.budget
        if b.kind == "rate":
            allowance, resource = b.limit, 1.0
        else:
            if now is None:
                raise ConfigError("a spend budget needs the time of each input (now=...)")
            dt = 0.0 if self._last_now is None else max(0.0, now - self._last_now)
            # a clock that steps back must not credit the same interval twice
            self._last_now = now if self._last_now is None else max(self._last_now, now)
            allowance, resource = b.limit * dt, c_slow
        self.allowed += allowance
        if b.strict:
            # Capping the bucket only limits saving up; it can always hold one offload's worth.
            cap = max(b.burst, resource) if resource != math.inf else b.burst
            self.tokens = min(cap, self.tokens + allowance)
        base_thr = lam * c_slow
        eff_thr = math.inf if base_thr == math.inf else base_thr + self.price * resource / alpha
        wanted = gap > eff_thr
        if base_thr == math.inf:
            use, outcome = False, "unreachable"
        elif not wanted:
            use, outcome = False, "below"
        elif b.strict and self.tokens < resource:
            use, outcome = False, "exhausted"
        else:
            use, outcome = True, "above"
        used = resource if use else 0.0
        # the price follows demand at the current price, not what the bucket let through: otherwise the
        # bucket alone would ration the budget, first come first served
        demand = resource if wanted and base_thr != math.inf else 0.0
        if use and b.strict:
            self.tokens -= resource
        self.spent += used
        # Running scales make eta unit-free: the price moves in units of a typical gap per typical resource.
        g = abs(gap) if gap != math.inf else 0.0
        self._gap_scale = g if self._gap_scale is None else 0.99 * self._gap_scale + 0.01 * g
        unit = 1.0
        if b.kind == "spend" and c_slow != math.inf:
            self._cost_scale = c_slow if self._cost_scale is None else 0.99 * self._cost_scale + 0.01 * c_slow
            unit = self._cost_scale or 1.0
        scale = self._gap_scale or 1.0
        price = self.price + b.eta * scale * (demand - allowance) / (unit * unit)
        self.price = price if price > 0.0 else 0.0
        return use, eff_thr, outcome

    def decide(self, y_fast: ArrayLike, c_slow: float, weights: RewardWeights, *,
               y_slow: ArrayLike | None = None, y_true: ArrayLike | None = None,
               scores: Scores | None = None, now: float | None = None) -> Decision:
        one = None if scores is None else {k: np.atleast_1d(np.asarray(v, dtype=float)) for k, v in scores.items()}
        gap = float(self.base.loss_gaps(np.asarray(y_fast, dtype=float)[None, ...], one)[0])
        c_slow = float(c_slow)
        base_thr = threshold(c_slow, weights)
        use, eff_thr, outcome = self._step(gap, c_slow, weights.lam, weights.alpha, now)
        b = self.budget
        if outcome == "unreachable":
            why = "slow tier unreachable (c_slow = inf): fast answer kept"
        elif outcome == "exhausted":
            why = f"budget exhausted ({b.kind} <= {b.limit:g}): fast answer kept"
        else:
            rel = ">" if use else "<="
            why = (f"estimated loss gap {gap:.4g} {rel} budgeted threshold {eff_thr:.4g} "
                   f"(Lemma 1 {base_thr:.4g} + budget price {eff_thr - base_thr:.4g})")
        return Decision("slow" if use else "fast", gap, eff_thr, c_slow, weights.lam, self.name,
                        self.base.estimator.name, why)

    def actions(self, y_fast: ArrayLike, c_slow: ArrayLike, weights: RewardWeights, *,
                y_slow: ArrayLike | None = None, y_true: ArrayLike | None = None,
                scores: Scores | None = None, times: ArrayLike | None = None) -> NDArray[np.int8]:
        """Sequential decisions over a stream; ``times`` (seconds per input) for a spend budget."""
        gaps = self.base.loss_gaps(y_fast, scores)
        n = gaps.size
        cs = np.broadcast_to(np.asarray(c_slow, dtype=float), (n,))
        if np.isnan(cs).any() or (cs < 0).any():
            raise ConfigError("c_slow must lie in [0, inf]")
        ts = [None] * n if times is None else np.broadcast_to(np.asarray(times, dtype=float), (n,)).tolist()
        lam, alpha, step = weights.lam, weights.alpha, self._step
        out = np.zeros(n, dtype=np.int8)
        for i, (g, c, t) in enumerate(zip(gaps.tolist(), cs.tolist(), ts, strict=True)):
            if step(g, c, lam, alpha, t)[0]:
                out[i] = 1
        return out

    def state(self) -> dict[str, Any]:
        return {"price": self.price, "tokens": self.tokens, "spent": self.spent, "allowed": self.allowed}
