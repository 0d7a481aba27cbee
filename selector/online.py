"""The selector learning on the job: the gap table updated from traffic, and a drift alarm.

Every frame the edge offloads gives a free, exact sample of what the table estimates: the fast tier's
score and the realized gap to the slow answer. :class:`OnlineGapTable` keeps, for each row (bin) of the
shipped :class:`~selector.estimators.GapTable`, an exponentially forgetting weighted mean of the gaps seen
in it, starts from the shipped value as a prior worth ``prior_weight`` samples, and refits a monotone
table from the rows by weighted pool-adjacent-violators. The bins stay the shipped ones, so a refit costs
``O(bins)`` and the lookup is the static table's; a refit makes a new immutable table with a new
``version``, swapped in whole (a decision reads one version, and its record says which).

**Importance weights.** The samples are a biased draw: a frame is offloaded when its bin's estimate is
above the threshold, or, when exploring, at random with a small probability ``p``. Give each sample the
weight ``1 / P(this frame got a cloud answer)`` (1 for the policy's own calls, ``1 / p`` for exploration
calls): each row's weighted mean is then unbiased for the row's mean gap even when the decision cuts a row
in two (a target slow-call share does), and a row that only exploration reaches still learns at the rate
of its traffic.

**Forgetting.** Every update multiplies the evidence already held by ``2^(-1 / half_life)``: after
``half_life`` updates old samples count half, so the table follows drift; the prior is not forgotten
(it is the fallback of a row that stops receiving samples).

**After an alarm** (:meth:`OnlineGapTable.reanchor`) the evidence from before the change is dropped and
the rows' fallback rises to what the samples since the change showed, so that a row that only
exploration reaches does not keep the old, too low value for thousands of frames.

:class:`CusumDetector` is a two-sided CUSUM on log-ratio residuals ``log((gap + floor) / (predicted +
floor))``, standardized through the empirical distribution of reference residuals: the alarm says that
the calibration the edge started with no longer predicts its
traffic, with the sample index and time at which it fired.

NumPy only, as the rest of the library.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
import threading
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from statistics import NormalDist
from typing import Any, ClassVar

import numpy as np
from numpy.typing import ArrayLike

from selector.errors import CalibrationError, ConfigError
from selector.estimators import RESIDUAL_FLOOR, GapTable, _pava, log_ratio_residuals
from selector.features import Scores

__all__ = ["CusumDetector", "OnlineGap", "OnlineGapTable"]

SCHEMA = "edgecloud.online-gap-table/1"


def _identity(t: GapTable) -> dict[str, Any]:
    """What a learned state must share with the table it was learned from."""
    return {"feature": t.feature, "cuts": list(t.cuts), "target": t.target, "source": t.source,
            "center": None if t.center is None else list(t.center)}


class OnlineGapTable:
    """A gap table that learns from ``(feature, gap, weight)`` samples (module docstring).

    >>> prior = GapTable("score:g", cuts=(0.0,), values=(0.001, 0.01), counts=(100, 100), method="isotonic")
    >>> t = OnlineGapTable(prior, half_life=1e9, prior_weight=10)
    >>> for _ in range(90):
    ...     t.update(-1.0, 0.02)             # low scores now mean large gaps
    >>> new = t.refit()                      # row 0: (90 x 0.02 + 10 x 0.001) / 100, pooled with row 1
    >>> t.version, [round(v, 4) for v in new.values]
    (1, [0.0174, 0.0174])
    """

    def __init__(self, prior: GapTable, *, half_life: float = 2000.0, prior_weight: float = 30.0,
                 recent: int = 1024) -> None:
        if not (half_life > 0 and math.isfinite(prior_weight) and prior_weight > 0):
            raise ConfigError("half_life and prior_weight must be > 0")
        if recent < 1:
            raise ConfigError("recent must be >= 1")
        self.prior = prior
        self.half_life = float(half_life)
        self.prior_weight = float(prior_weight)
        self._decay = 2.0 ** (-1.0 / self.half_life)
        self._cuts = np.asarray(prior.cuts, dtype=float)
        self._prior_values = np.asarray(prior.values, dtype=float)
        # evidence held as stored * scale, so that forgetting is O(1) per update
        self._w = np.zeros(len(prior.values))
        self._s = np.zeros(len(prior.values))
        self._scale = 1.0
        # what the rows fall back on: the shipped values until an alarm re-anchors them (:meth:`reanchor`)
        self._anchor = self._prior_values.copy()
        self._anchor_weight = self.prior_weight
        self.anchored: dict[str, Any] | None = None
        self._recent: deque[tuple[int, float, float]] = deque(maxlen=int(recent))
        self.updates = 0
        self.version = 0
        self.refitted_at: float | None = None
        self._table = prior
        self._lock = threading.Lock()

    # -- learning -------------------------------------------------------------------------------------

    def update(self, feature: float, gap: float, weight: float = 1.0) -> None:
        """One sample: the feature (score) of a frame, its realized gap, its importance weight."""
        f, g, w = float(feature), float(gap), float(weight)
        if not (math.isfinite(f) and math.isfinite(g) and math.isfinite(w)) or w <= 0 or g < 0:
            raise ConfigError(f"a sample needs a finite feature, a gap >= 0 and a weight > 0 (got {f}, {g}, {w})")
        k = int(np.searchsorted(self._cuts, f, side="right"))
        with self._lock:
            self._add(k, g, w)
            self._recent.append((k, g, w))
            self.updates += 1

    def _add(self, k: int, g: float, w: float) -> None:
        self._scale *= self._decay
        if self._scale < 1e-200:  # renormalize long before the float runs out
            self._w *= self._scale
            self._s *= self._scale
            self._scale = 1.0
        self._w[k] += w / self._scale
        self._s[k] += w * g / self._scale

    def reanchor(self, since: int, *, weight: float = 5.0) -> dict[str, Any]:
        """After a drift alarm: trust only the evidence since the change, and no row below what it showed.

        The evidence is dropped except for the last ``since`` samples (the alarm's ``since_onset``; at most
        the ``recent`` held), which are learned again; every row's fallback becomes the larger of its
        shipped value and the weighted mean gap of those samples, worth ``weight`` samples. The rows whose
        fallback is now above the decision threshold are offloaded, so they learn from every frame (weight
        1) instead of from exploration's few, until their own samples say they are cheap again: after an
        alarm the selector errs on the side of the slow tier, which is the safe side. Refit to apply.

        >>> prior = GapTable("score:g", cuts=(0.0,), values=(0.001, 0.01), counts=(100, 100), method="isotonic")
        >>> t = OnlineGapTable(prior, half_life=1e9, prior_weight=30)
        >>> for _ in range(10):
        ...     t.update(1.0, 0.05)              # the offloaded frames' gaps jump
        >>> t.reanchor(5)["level"], [round(v, 3) for v in t.refit().values]   # row 0 has no samples: 0.05
        (0.05, [0.05, 0.05])
        """
        if not (math.isfinite(weight) and weight > 0) or since < 0:
            raise ConfigError("reanchor needs since >= 0 and a weight > 0")
        with self._lock:
            keep = list(self._recent)[len(self._recent) - min(int(since), len(self._recent)):]
            wsum = sum(w for _, _, w in keep)
            level = (sum(w * g for _, g, w in keep) / wsum) if wsum > 0 else float(self._prior_values.max())
            self._w[:] = 0.0
            self._s[:] = 0.0
            self._scale = 1.0
            for k, g, w in keep:
                self._add(k, g, w)
            self._anchor = np.maximum(self._prior_values, level)
            self._anchor_weight = float(weight)
            self.anchored = {"at_update": self.updates, "kept": len(keep), "level": level, "weight": float(weight),
                             "time": time.time()}
            return dict(self.anchored)

    def evidence(self) -> np.ndarray:
        """The (forgotten) sample weight each row holds now, the prior left out."""
        with self._lock:
            return self._w * self._scale

    def refit(self) -> GapTable:
        """A new table from the rows' posterior means, made monotone as the prior is; becomes :attr:`table`."""
        with self._lock:
            w, s = self._w * self._scale, self._s * self._scale
            n0, anchor = self._anchor_weight, self._anchor
        wt = w + n0
        means = (s + n0 * anchor) / wt
        inc = self.prior.increasing
        if inc is None:
            values = means
        else:
            y, ww = (means, wt) if inc else (means[::-1], wt[::-1])
            vals, _, sizes = _pava(y, ww)
            values = np.repeat(np.asarray(vals), sizes)
            if not inc:
                values = values[::-1]
        p = self.prior
        table = GapTable(p.feature, p.cuts, tuple(float(v) for v in values),
                         tuple(max(1, int(round(c))) for c in wt), p.method, p.target, p.increasing, p.center,
                         p.score_quantiles, p.source, p.residual_quantiles)
        with self._lock:
            self.version += 1
            self.refitted_at = time.time()
            self._table = table
        return table

    @property
    def table(self) -> GapTable:
        """The table of the last refit (the prior before the first)."""
        return self._table

    def reset(self) -> None:
        """Forget everything learned: back to the prior, with a new version."""
        with self._lock:
            self._w[:] = 0.0
            self._s[:] = 0.0
            self._scale = 1.0
            self._anchor = self._prior_values.copy()
            self._anchor_weight = self.prior_weight
            self.anchored = None
            self._recent.clear()
            self.updates = 0
            self.version += 1
            self._table = self.prior

    # -- persistence ----------------------------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        with self._lock:
            w, s = (self._w * self._scale).tolist(), (self._s * self._scale).tolist()
            return {"schema": SCHEMA, "prior": _identity(self.prior), "half_life": self.half_life,
                    "prior_weight": self.prior_weight, "weights": w, "sums": s, "updates": self.updates,
                    "version": self.version, "refitted_at": self.refitted_at, "saved_at": time.time(),
                    "anchor": None if self.anchored is None else {"values": self._anchor.tolist(),
                                                                  "weight": self._anchor_weight, **self.anchored}}

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write the state atomically (a temporary file beside it, then a rename)."""
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=p.parent, prefix=f".{p.name}.", suffix=".tmp")
        try:
            with os.fdopen(fd, "w") as fh:
                json.dump(self.to_dict(), fh, allow_nan=False)
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(tmp, p)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        return p

    @classmethod
    def load(cls, path: str | os.PathLike[str], prior: GapTable) -> OnlineGapTable:
        """The state saved at ``path`` on top of ``prior``; a corrupt file, or one learned on another table
        (other rows, feature, target or model), raises :class:`CalibrationError` saying which."""
        p = Path(path)
        try:
            data = json.loads(p.read_text())
        except (OSError, ValueError) as exc:
            raise CalibrationError(f"{p}: not a readable online table ({exc})") from exc
        if not isinstance(data, dict) or data.get("schema") != SCHEMA:
            raise CalibrationError(f"{p}: not an online gap table (schema {SCHEMA})")
        if data.get("prior") != _identity(prior):
            raise CalibrationError(f"{p}: learned on another table than the shipped one (its rows, feature, "
                                   "target or model differ): starting from the shipped calibration")
        try:
            t = cls(prior, half_life=float(data["half_life"]), prior_weight=float(data["prior_weight"]))
            w = np.asarray(data["weights"], dtype=float)
            s = np.asarray(data["sums"], dtype=float)
            if w.shape != t._w.shape or s.shape != t._s.shape or not (np.isfinite(w).all() and np.isfinite(s).all()):
                raise ValueError("weights and sums must be finite, one per row")
            if (w < 0).any() or (s < 0).any():
                raise ValueError("weights and sums must be >= 0")
            t._w, t._s = w, s
            anchor = data.get("anchor")
            if anchor is not None:
                a = np.asarray(anchor["values"], dtype=float)
                aw = float(anchor["weight"])
                if a.shape != t._w.shape or not np.isfinite(a).all() or (a < 0).any() or not (aw > 0):
                    raise ValueError("the anchor needs finite values >= 0, one per row, and a weight > 0")
                t._anchor, t._anchor_weight = a, aw
                t.anchored = {k: anchor[k] for k in ("at_update", "kept", "level", "weight", "time")}
            t.updates = int(data["updates"])
            t.version = int(data["version"])
        except (KeyError, TypeError, ValueError, ConfigError) as exc:
            raise CalibrationError(f"{p}: malformed online table ({exc})") from exc
        t.refit()
        t.version = int(data["version"])  # the same table as before the restart, under the same version
        return t


@dataclass(frozen=True)
class OnlineGap:
    """The empirical estimator read off an :class:`OnlineGapTable`'s current version."""

    online: OnlineGapTable
    name: ClassVar[str] = "online"

    @property
    def version(self) -> int:
        return self.online.version

    def estimate(self, y_fast: ArrayLike, scores: Scores | None = None) -> Any:
        return self.online.table.estimate(y_fast, scores)

    def score(self, y_fast: ArrayLike, scores: Scores | None = None) -> tuple[str, Any]:
        t = self.online.table
        return t.feature_label, t.features(y_fast, scores)

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "version": self.version, "table": self.online.table.to_dict()}


class CusumDetector:
    """Two-sided CUSUM on log-ratio residuals of the gap against the calibration's prediction.

    A residual ``r = log((gap + floor) / (predicted + floor))`` is standardized through the empirical
    distribution of reference residuals (``reference``: those of the calibration pairs against their
    table, or their quantiles, :attr:`~selector.estimators.GapTable.residual_quantiles`; without one, the
    first ``warmup`` residuals of the stream): ``z = Phi^-1(F_ref(r))``, so that ``z`` is
    standard normal while nothing drifts, whatever the shape of the gaps (they are heavy-tailed: on
    exponential gaps a plain ``(r - mean) / sd`` doubles the false alarms that the theory below gives).
    Then ``S+ = max(0, S+ + z - k)``, ``S- = max(0, S- - z - k)``, and the alarm fires when either
    exceeds ``h``. The alarm records the change's onset, the last sample at which the alarming side's
    statistic was 0 (the CUSUM's maximum-likelihood change point), and ``since_onset``, the samples since.
    With the defaults (``k = 0.5``, ``h = 10``) a stationary stream raises a false alarm
    about once in 140,000 samples per side on average (Siegmund's approximation; once in 70,000 for
    either side, so about 1.4% of streams of 1,000 samples), and a shift of one standard deviation is
    caught in about 20 samples.

    >>> rng = np.random.default_rng(0)
    >>> d = CusumDetector(reference=rng.standard_normal(20_000))
    >>> any(d.update(x) for x in rng.standard_normal(500)), any(d.update(x) for x in rng.normal(3, 1, 20))
    (False, True)
    >>> d.alarm["direction"], d.alarm["index"] < 505, 0 < d.alarm["since_onset"] <= 20
    ('up', True, True)
    """

    def __init__(self, *, k: float = 0.5, h: float = 10.0, warmup: int = 200, floor: float = RESIDUAL_FLOOR,
                 reference: ArrayLike | None = None, reference_of: int | None = None) -> None:
        if not (k >= 0 and h > 0 and floor > 0 and warmup >= 2):
            raise ConfigError("k >= 0, h > 0, floor > 0 and warmup >= 2 are required")
        self.k, self.h, self.warmup, self.floor = float(k), float(h), int(warmup), float(floor)
        self._ref: np.ndarray | None = None
        self._ref_of: int | None = None
        if reference is not None:
            self.set_reference(reference, of=reference_of)
        self._warm: list[float] = []
        self.n = 0
        self.s_hi = 0.0
        self.s_lo = 0.0
        self._zero_hi = 0  # the last sample at which each side's statistic was 0: the change's onset
        self._zero_lo = 0
        self.alarm: dict[str, Any] | None = None

    def set_reference(self, residuals: ArrayLike, *, of: int | None = None) -> None:
        """The reference residuals; with ``of``, they are evenly spaced quantiles (levels 0 to 1) of that
        many residuals, as a :class:`~selector.estimators.GapTable` keeps them."""
        r = np.sort(np.asarray(residuals, dtype=float).reshape(-1))
        if r.size < 2 or not np.isfinite(r).all():
            raise ConfigError("the reference needs at least 2 finite residuals")
        if of is not None and of < 2:
            raise ConfigError("quantiles must summarize at least 2 residuals")
        self._ref, self._ref_of = r, of

    def residual(self, gap: float, predicted: float) -> float:
        return float(log_ratio_residuals(gap, predicted, self.floor))

    def observe(self, gap: float, predicted: float, *, now: float | None = None) -> bool:
        """One realized gap and its prediction; returns whether the alarm fired on this sample."""
        return self.update(self.residual(gap, predicted), now=now)

    def standardize(self, r: float) -> float:
        assert self._ref is not None
        ref = self._ref
        lo = int(np.searchsorted(ref, r, side="left"))
        hi = int(np.searchsorted(ref, r, side="right"))
        if self._ref_of is None:
            # mid-rank of r among the reference residuals, kept off 0 and 1
            u = (0.5 * (lo + hi) + 0.5) / (ref.size + 1)
        else:
            # the quantile function inverted: mid-level of a tie, linear between two quantiles, and beyond
            # the extreme ones the mid-rank that the extreme of `of` residuals would have
            m, edge = ref.size - 1, 0.5 / (self._ref_of + 1)
            if hi > lo:
                u = 0.5 * (lo + hi - 1) / m
            elif lo == 0 or lo > m:
                u = edge if lo == 0 else 1.0 - edge
            else:
                a, b = ref[lo - 1], ref[lo]
                u = (lo - 1 + (r - a) / (b - a)) / m
            u = min(max(u, edge), 1.0 - edge)
        return _NORMAL.inv_cdf(min(max(u, 1e-9), 1 - 1e-9))

    def update(self, r: float, *, now: float | None = None) -> bool:
        """One residual; returns whether the alarm fired on this sample (it fires once, until :meth:`reset`)."""
        self.n += 1
        if self._ref is None:
            self._warm.append(float(r))
            if len(self._warm) >= self.warmup:
                self.set_reference(self._warm)
            return False
        z = self.standardize(float(r))
        self.s_hi = max(0.0, self.s_hi + z - self.k)
        self.s_lo = max(0.0, self.s_lo - z - self.k)
        if self.s_hi == 0.0:
            self._zero_hi = self.n
        if self.s_lo == 0.0:
            self._zero_lo = self.n
        if self.alarm is None and max(self.s_hi, self.s_lo) > self.h:
            up = self.s_hi > self.s_lo
            onset = self._zero_hi if up else self._zero_lo
            self.alarm = {"index": self.n, "time": time.time() if now is None else now,
                          "direction": "up" if up else "down", "statistic": max(self.s_hi, self.s_lo),
                          "onset": onset, "since_onset": self.n - onset}
            return True
        return False

    def reset(self) -> None:
        """Clear the statistics and the alarm (the reference is kept)."""
        self.s_hi = self.s_lo = 0.0
        self._zero_hi = self._zero_lo = self.n
        self.alarm = None

    @property
    def reference_size(self) -> int:
        return 0 if self._ref is None else int(self._ref.size)

    def to_dict(self) -> dict[str, Any]:
        ref = self._ref
        return {"samples": self.n, "s_up": self.s_hi, "s_down": self.s_lo, "h": self.h, "k": self.k,
                "reference_residuals": self.reference_size,
                "reference_median": None if ref is None else float(np.median(ref)), "alarm": self.alarm}


_NORMAL = NormalDist()
