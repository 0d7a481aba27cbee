"""Tracking the *measured* cost of the slow tier, ``c_slow``.

The paper treats ``c_slow`` as a constant; on a robot it is the latency of a call over a radio link,
which moves with load and signal. :class:`CostTracker` is fed the duration of every slow call (and of
light probes) and answers the current estimate. It is pure: the caller passes the clock reading ``now``
(seconds on any monotonic clock) with every call, so tests and replays control time.

Estimate:
    ``mode="ewma"``: exponentially weighted moving average with weight ``ewma_weight`` on the newest
    sample. ``mode="quantile"``: the ``quantile`` of the last ``window`` samples (p90 by default, a
    pessimistic price that a single fast call does not pull down).

Freshness and reachability:
    ``age(now)`` is the time since the last sample, ``is_stale(now)`` is true past ``max_age`` (the cue to
    send a probe). After ``failures_to_unreachable`` consecutive failures the tier is *unreachable* and
    the estimate is ``inf`` (so Lemma 1's threshold is infinite and nothing is offloaded) until the next
    successful sample. Before any sample the estimate is ``prior`` (``inf`` by default: do not offload
    to a tier never seen to answer).

Example::

    >>> t = CostTracker(mode="ewma", ewma_weight=0.5)
    >>> t.observe(0.020, now=1.0); t.observe(0.040, now=2.0)
    >>> t.estimate(now=2.5)
    0.03
    >>> t.record_failure(now=3.0, reason="connect timeout"); t.estimate(now=3.0)
    inf
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from selector.errors import ConfigError

__all__ = ["Congestion", "CostSnapshot", "CostTracker"]


@dataclass(frozen=True, slots=True)
class CostSnapshot:
    """The tracker's state at one instant, for telemetry and decision records."""

    c_slow: float
    mode: str
    n_samples: int
    age_s: float | None
    stale: bool
    reachable: bool
    consecutive_failures: int
    last_failure: str | None
    #: seconds since the last failure (``None`` when there has been none since the last success)
    last_failure_age_s: float | None = None

    def to_dict(self) -> dict[str, Any]:
        return {
            "c_slow": self.c_slow if math.isfinite(self.c_slow) else None,
            "mode": self.mode,
            "n_samples": self.n_samples,
            "age_s": self.age_s,
            "stale": self.stale,
            "reachable": self.reachable,
            "consecutive_failures": self.consecutive_failures,
            "last_failure": self.last_failure,
            "last_failure_age_s": self.last_failure_age_s,
        }


class CostTracker:
    """Estimate of ``c_slow`` from observed slow-call latencies; see the module docstring."""

    def __init__(
        self,
        *,
        mode: Literal["ewma", "quantile"] = "ewma",
        ewma_weight: float = 0.2,
        window: int = 64,
        quantile: float = 0.9,
        max_age: float = 10.0,
        failures_to_unreachable: int = 1,
        prior: float = math.inf,
    ) -> None:
        if mode not in ("ewma", "quantile"):
            raise ConfigError(f"mode must be 'ewma' or 'quantile', got {mode!r}")
        if not 0 < ewma_weight <= 1:
            raise ConfigError(f"ewma_weight must lie in (0, 1], got {ewma_weight!r}")
        if window < 1:
            raise ConfigError(f"window must be >= 1, got {window!r}")
        if not 0 <= quantile <= 1:
            raise ConfigError(f"quantile must lie in [0, 1], got {quantile!r}")
        if not max_age > 0:
            raise ConfigError(f"max_age must be > 0, got {max_age!r}")
        if failures_to_unreachable < 1:
            raise ConfigError("failures_to_unreachable must be >= 1")
        if math.isnan(prior) or prior < 0:
            raise ConfigError(f"prior must lie in [0, inf], got {prior!r}")
        self.mode = mode
        self.ewma_weight = ewma_weight
        self.quantile = quantile
        self.max_age = max_age
        self.failures_to_unreachable = failures_to_unreachable
        self.prior = prior
        self._window: deque[float] = deque(maxlen=window)
        self._ewma: float | None = None
        self._n = 0
        self._last_sample_at: float | None = None
        self._failures = 0
        self._last_failure: str | None = None
        self._last_failure_at: float | None = None

    def observe(self, latency: float, *, now: float) -> None:
        """Feed the measured duration of one successful slow call (or probe)."""
        latency = float(latency)
        if not math.isfinite(latency) or latency < 0:
            raise ConfigError(f"latency must be finite and >= 0, got {latency!r}")
        self._window.append(latency)
        w = self.ewma_weight
        self._ewma = latency if self._ewma is None else w * latency + (1 - w) * self._ewma
        self._n += 1
        self._last_sample_at = float(now)
        self._failures = 0
        self._last_failure = None
        self._last_failure_at = None

    def record_failure(self, *, now: float, reason: str = "") -> None:
        """A slow call or probe failed (refused, timed out, 5xx, bad body) at ``now``."""
        self._failures += 1
        self._last_failure = reason or "failure"
        self._last_failure_at = float(now)

    @property
    def reachable(self) -> bool:
        return self._failures < self.failures_to_unreachable

    @property
    def n_samples(self) -> int:
        return self._n

    def age(self, now: float) -> float | None:
        """Seconds since the last successful sample, ``None`` before the first."""
        return None if self._last_sample_at is None else max(0.0, float(now) - self._last_sample_at)

    def is_stale(self, now: float) -> bool:
        age = self.age(now)
        return age is None or age > self.max_age

    def estimate(self, now: float) -> float:
        """The current ``c_slow``: ``inf`` while unreachable, ``prior`` before any sample."""
        if not self.reachable:
            return math.inf
        if self._ewma is None:
            return self.prior
        if self.mode == "ewma":
            return float(self._ewma)
        return float(np.quantile(np.fromiter(self._window, dtype=float), self.quantile))

    def snapshot(self, now: float) -> CostSnapshot:
        return CostSnapshot(
            c_slow=self.estimate(now),
            mode=self.mode,
            n_samples=self._n,
            age_s=self.age(now),
            stale=self.is_stale(now),
            reachable=self.reachable,
            consecutive_failures=self._failures,
            last_failure=self._last_failure,
            last_failure_age_s=None if self._last_failure_at is None else max(0.0, float(now) - self._last_failure_at),
        )


class Congestion:
    """The expected latency of a slow call made *now*: the measured ``c_slow`` scaled by the calls in flight.

    The cloud is modelled as processor sharing: a call that shares it with ``k`` others takes ``1 + k`` times
    its own service time. The measured latencies were taken with ``k_mean`` calls in flight on average (an
    EWMA of the count at each measured call's start, with the cost tracker's weight), so a call made while
    ``k`` are in flight is expected to take ``c_slow * (1 + k) / (1 + k_mean)``. When load rises, the
    threshold ``lambda * c_slow`` rises with it and the selector keeps the frames of lowest expected gap
    local first: it sheds load by the same rule it offloads by. (A cloud that batches serves concurrent calls
    better than processor sharing, so this errs towards answering locally.)

    Example::

        >>> c = Congestion()
        >>> c.observe(0)  # measured calls started with no other in flight
        >>> round(c.expected(0.04, 3), 3)  # three in flight now: four calls share the cloud
        0.16
    """

    def __init__(self, weight: float = 0.2) -> None:
        if not 0 < weight <= 1:
            raise ConfigError(f"weight must lie in (0, 1], got {weight!r}")
        self.weight = weight
        self.k_mean = 0.0
        self._seen = False

    def observe(self, k_at_start: int) -> None:
        """A measured call started while ``k_at_start`` other calls were in flight."""
        k = float(max(0, k_at_start))
        self.k_mean = k if not self._seen else (1 - self.weight) * self.k_mean + self.weight * k
        self._seen = True

    def expected(self, c_slow: float, k_now: int) -> float:
        if not math.isfinite(c_slow):
            return c_slow
        return c_slow * (1.0 + max(0, k_now)) / (1.0 + self.k_mean)
