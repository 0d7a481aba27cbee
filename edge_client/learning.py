"""The edge learning from its own traffic: the online gap table, exploration, the drift alarm, the state file.

Every frame the cloud answers is a sample ``(score, L(y_fast, y_slow))`` of what the selector's table
estimates (:mod:`selector.online`). :class:`Learner` feeds them to an :class:`~selector.online.OnlineGapTable`
(weight 1 for the policy's own calls), refits it off the request path every ``online_refit_s`` seconds, and
saves it atomically to ``STATE_DIR/online_table.json`` (loaded at start; a corrupt file, or one learned on
another calibration, is refused with a log line, and the shipped calibration is used).

**Exploration.** The policy's calls are the frames with high estimated gaps, so a row of the table that it
keeps local would never learn that its gap has grown. A share ``explore_share`` of the frames it keeps
local is also sent to the cloud as a *shadow* call: after the answer, in the background, so that the frame's
answer (the fast one) and its latency are unchanged; the sample carries the weight ``1 / explore_share``.
Shadow calls go through the same breaker and cost tracker (they also measure ``c_slow``); none is made while
the cloud is unreachable (``c_slow`` infinite), and at most ``explore_max_in_flight`` at once.

**Drift alarm.** Each sample's realized gap is compared with the *shipped* table's estimate (a CUSUM on the
log-ratio residual, :class:`~selector.online.CusumDetector`, standardized by the calibration samples' own
residuals, which the table carries; a table without them takes the first ``drift_warmup`` samples of the
traffic as the reference): the alarm says the calibration the edge shipped with no longer predicts its
traffic, with the time it fired. On the alarm (``drift_reanchor``) the
learned table drops the evidence from before the change and no row falls back below the mean gap of the
samples since (:meth:`~selector.online.OnlineGapTable.reanchor`): the rows that the shipped table kept
local are offloaded until their own samples show them cheap, instead of waiting for exploration's few.
The alarm stays raised (and the anchor in place) until the admin reset.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from edge_client.settings import EdgeSettings
from selector import Calibration, CalibrationError, ConfigError
from selector.features import Scores
from selector.online import CusumDetector, OnlineGap, OnlineGapTable

__all__ = ["STATE_FILE", "Learner"]

log = logging.getLogger(__name__)

STATE_FILE = "online_table.json"


class Learner:
    """The online table, the exploration coin, the drift alarm and the state file of one edge."""

    def __init__(self, calibration: Calibration, settings: EdgeSettings) -> None:
        if calibration.table is None:
            raise ConfigError("online learning needs a calibration with an empirical gap table")
        self.static = calibration.table
        self.settings = settings
        self.path: Path | None = None if settings.state_dir is None else Path(settings.state_dir) / STATE_FILE
        self.online = self._load() or OnlineGapTable(self.static, half_life=settings.online_half_life,
                                                     prior_weight=settings.online_prior_weight)
        self.estimator = OnlineGap(self.online)
        ref = self.static.residual_quantiles
        self.detector = CusumDetector(h=settings.drift_threshold, warmup=settings.drift_warmup,
                                      reference=None if ref is None else np.asarray(ref),
                                      reference_of=None if ref is None else sum(self.static.counts))
        self.explore_share = float(settings.explore_share)
        self._coin = np.random.default_rng([settings.random_seed, 7])
        self.samples = 0
        self.explored = 0
        self.explore_failed = 0
        self.explore_in_flight = 0
        self.saved_version: int | None = None
        self._refitted_updates = self.online.updates
        self._task: asyncio.Task[None] | None = None

    def _load(self) -> OnlineGapTable | None:
        if self.path is None or not self.path.exists():
            return None
        try:
            t = OnlineGapTable.load(self.path, self.static)
        except CalibrationError as exc:
            log.error("refusing the learned selector table: %s", exc)
            return None
        log.info("loaded the learned selector table %s (version %d, %d samples)", self.path, t.version, t.updates)
        return t

    # -- per frame ------------------------------------------------------------------------------------

    def feature(self, y_fast: Any, scores: Scores | None) -> float:
        return float(self.static.features(y_fast, scores))

    def observe(self, feature: float, gap: float, weight: float = 1.0) -> None:
        """A realized gap: into the table and the alarm (a NaN or negative gap is ignored)."""
        if not (math.isfinite(gap) and gap >= 0 and math.isfinite(feature)):
            return
        self.online.update(feature, gap, weight)
        self.samples += 1
        if self.detector.observe(gap, float(self.static.lookup(feature))):
            alarm = self.detector.alarm
            assert alarm is not None
            log.warning("drift alarm: the shipped calibration no longer predicts the gaps (%s)", alarm)
            if self.settings.drift_reanchor:
                a = self.online.reanchor(int(alarm["since_onset"]), weight=self.settings.drift_anchor_weight)
                self.online.refit()  # O(rows), once per alarm: the next frame already decides on it
                self._refitted_updates = self.online.updates
                log.warning("the learned table re-anchored on the %d samples since the change (mean gap %.3g): "
                            "version %d", a["kept"], a["level"], self.online.version)

    def should_explore(self, c_slow: float) -> bool:
        """Toss the exploration coin for a frame the policy keeps local."""
        if self.explore_share <= 0 or not math.isfinite(c_slow):
            return False
        if self.explore_in_flight >= self.settings.explore_max_in_flight:
            return False
        return bool(self._coin.random() < self.explore_share)

    # -- in the background ----------------------------------------------------------------------------

    def refit_and_save(self) -> None:
        if self.online.updates != self._refitted_updates:
            self._refitted_updates = self.online.updates
            self.online.refit()
        if self.path is not None and self.saved_version != self.online.version:
            try:
                self.online.save(self.path)
                self.saved_version = self.online.version
            except OSError as exc:
                log.error("could not save the learned selector table to %s: %s", self.path, exc)

    async def _loop(self) -> None:
        while True:
            await asyncio.sleep(self.settings.online_refit_s)
            with contextlib.suppress(Exception):
                await asyncio.to_thread(self.refit_and_save)

    def start(self) -> None:
        self._task = asyncio.create_task(self._loop(), name="selector-learner")

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
        self.refit_and_save()

    def reset(self) -> None:
        """Back to the shipped table, the alarm cleared (the admin endpoint)."""
        self.online.reset()
        self._refitted_updates = self.online.updates
        self.detector.reset()

    def snapshot(self) -> dict[str, Any]:
        t = self.online.table
        return {"version": self.online.version, "samples": self.samples, "updates": self.online.updates,
                "explored": self.explored, "explore_failed": self.explore_failed,
                "explore_share": self.explore_share, "refitted_at": self.online.refitted_at,
                "state_file": None if self.path is None else str(self.path), "drift": self.detector.to_dict(),
                "anchored": self.online.anchored,
                "table": {"feature": t.feature, "cuts": list(t.cuts), "values": list(t.values),
                          "evidence": self.online.evidence().tolist(), "shipped_values": list(self.static.values)},
                "ts": time.time()}
