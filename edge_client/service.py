"""The edge's work for one frame, independent of how the frame arrived (HTTP or Zenoh).

For every frame: the int8 model answers; the selector decides, with the *measured* ``c_slow``, whether the
expected loss gap pays for the cloud; when it does and the circuit allows, the cloud answers too. Any cloud
failure falls back to the fast answer with ``degraded: true`` and a reason: a frame never fails because the
cloud did.

The measured cost: every cloud call's round trip feeds :class:`selector.CostTracker`; while nothing is
offloaded a prober sends the last frame (a typical payload) when the estimate is older than
``cost_max_age_s``; failures make the tier unreachable (``c_slow = inf``) until a call or probe succeeds.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from edge_client.breaker import CircuitBreaker
from edge_client.cloud import CloudClient, CloudError, CloudPrediction
from edge_client.learning import Learner
from edge_client.schema import (
    DecisionRecord,
    EdgeResult,
    FastPrediction,
    Latency,
    Normalized,
    Overrides,
    Prediction,
    SlowPrediction,
)
from edge_client.settings import EdgeSettings
from perception.predictor import StageTimings
from perception.preprocess import decode_image
from selector import (
    SERVING_ESTIMATORS,
    Calibration,
    CalibrationError,
    CostTracker,
    Policy,
    RandomPolicy,
    RewardWeights,
    SelectorError,
    make_policy,
    squared_l2,
)
from selector.cost import Congestion
from selector.features import score_name
from serving.batcher import DynamicBatcher
from serving.errors import InvalidParameter

__all__ = ["EdgeService", "check_calibration"]

log = logging.getLogger(__name__)


def _normalized(v: Any) -> Normalized:
    return Normalized(d=float(v[0]), theta=float(v[1]))


def check_calibration(calibration: Calibration, fast: Any) -> None:
    """Refuse a calibration whose table reads a score this fast tier does not emit, or was fitted on another
    model's scores: its gap estimates would be meaningless (raises :class:`selector.CalibrationError`)."""
    table = calibration.table
    if table is None:
        return
    name = score_name(table.feature)
    if name is None:
        return
    emitted = tuple(getattr(fast, "score_names", ()))
    if name not in emitted:
        raise CalibrationError(f"the selector calibration is keyed on the fast tier's score {name!r}, which this "
                               f"fast model does not emit (it emits: {', '.join(emitted) or 'none'})")
    table.check_source(getattr(fast, "identity", None))


@dataclass
class _Stats:
    requests: int = 0
    slow_calls: int = 0
    slow_ok: int = 0
    fallbacks: int = 0
    fallback_reasons: dict[str, int] = field(default_factory=dict)
    latencies: deque[float] = field(default_factory=lambda: deque(maxlen=4096))
    probes_ok: int = 0
    probes_failed: int = 0
    shed: int = 0  # frames the policy would have sent, answered locally: the cloud path was full


class EdgeService:
    """Owns the fast predictor, the policies, the cost tracker, the breaker and the cloud client."""

    def __init__(self, settings: EdgeSettings, fast: Any, cloud: CloudClient, calibration: Calibration) -> None:
        check_calibration(calibration, fast)
        self.settings = settings
        self.fast = fast
        self.cloud = cloud
        self.calibration = calibration
        self.tracker = CostTracker(mode=settings.cost_mode, ewma_weight=settings.cost_ewma_weight,
                                   window=settings.cost_window, quantile=settings.cost_quantile,
                                   max_age=settings.cost_max_age_s,
                                   # unreachable exactly when the circuit opens: one notion of "down"
                                   failures_to_unreachable=settings.breaker_failures)
        self.congestion = Congestion(settings.cost_ewma_weight)
        self.cloud_in_flight = 0
        self.breaker = CircuitBreaker(failures_to_open=settings.breaker_failures, reset_after=settings.breaker_reset_s)
        self.stats = _Stats()
        self._random = RandomPolicy(p=0.5, seed=settings.random_seed)
        self._selectors: dict[tuple[str, float | None], Policy] = {}
        self._fixed = {"fast": make_policy("fast"), "slow": make_policy("slow")}
        self._last_frame: tuple[bytes, str] | None = None
        self._prober: asyncio.Task[None] | None = None
        self._probing = asyncio.Lock()
        self.learner = Learner(calibration, settings) if settings.online_learning else None
        self._shadows: set[asyncio.Task[None]] = set()
        self._decode_pool = ThreadPoolExecutor(max_workers=settings.decode_workers, thread_name_prefix="decode")
        self.batcher: DynamicBatcher | None = None
        self._batcher_loop: asyncio.AbstractEventLoop | None = None
        # the configured default must be servable: a bad one fails at start (SelectorError), not on the
        # first frame
        if settings.policy == "selector":
            self._selector(settings.estimator, settings.target_slow_share)

    # -- policies ---------------------------------------------------------------------------------

    def _selector(self, estimator: str, target_share: float | None) -> Policy:
        """The selector with this estimator and target share, built once; raises
        :class:`selector.SelectorError` when this calibration cannot serve them."""
        key = (estimator, target_share)
        if key not in self._selectors:
            est = (self.learner.estimator if self.learner is not None and estimator == "empirical"
                   else self.calibration.estimator(estimator))
            self._selectors[key] = make_policy("selector", estimator=est, name=f"selector:{estimator}",
                                               target_share=target_share)
        return self._selectors[key]

    def estimators(self) -> dict[str, dict[str, Any]]:
        """Which of the selector's estimators this calibration serves, and why not where it does not (for
        instance ``dnn_bound`` when the calibrated epsilon is not below 1)."""
        out: dict[str, dict[str, Any]] = {}
        for name in SERVING_ESTIMATORS:
            try:
                self._selector(name, None)
            except SelectorError as exc:
                out[name] = {"available": False, "reason": str(exc)}
            else:
                out[name] = {"available": True, "reason": None}
        return out

    def policy(self, name: str, estimator: str, target_share: float | None = None) -> Policy:
        """The policy for a request. An estimator or target share that this calibration cannot serve (for
        instance ``lr_bound`` on a two-sided calibration) raises :class:`InvalidParameter`."""
        if name == "selector":
            try:
                return self._selector(estimator, target_share)
            except SelectorError as exc:
                raise InvalidParameter(str(exc)) from exc
        if name == "random":
            return self._random
        return self._fixed[name]

    # -- the fast tier: decode and preprocess in a pool, micro-batched forward passes ------------------------

    def _preprocess(self, image: bytes) -> Any:
        t = time.perf_counter()
        x = self.fast.preprocessor(decode_image(image, max_pixels=self.settings.max_pixels,
                                                png_decoder=self.settings.png_decoder))
        return x, 1e3 * (time.perf_counter() - t)

    async def _fast_predict(self, image: bytes) -> Any:
        loop = asyncio.get_running_loop()
        x, pre_ms = await loop.run_in_executor(self._decode_pool, self._preprocess, image)
        if self.batcher is None or self._batcher_loop is not loop:  # started lazily, on the loop that serves
            self.batcher = DynamicBatcher(self.fast.infer_tensor, max_size=self.settings.batch_max_size,
                                          max_wait=self.settings.batch_max_wait_ms / 1e3, queue_limit=1 << 30)
            self.batcher.start()
            self._batcher_loop = loop
        res = await self.batcher.submit(x)
        return self.fast.prediction(res.output, StageTimings(pre_ms, res.inference_ms, 0.0, res.batch_size))

    # -- the measured cost ------------------------------------------------------------------------------

    def c_slow(self) -> float:
        """The expected latency of a cloud call made now (measured; scaled by the calls in flight unless
        ``congestion_aware`` is off)."""
        measured = self.tracker.estimate(time.monotonic())
        if not self.settings.congestion_aware:
            return measured
        return self.congestion.expected(measured, self.cloud_in_flight)

    async def _call_cloud(self, image: bytes, content_type: str) -> CloudPrediction:
        now = time.monotonic()
        if not self.breaker.allow(now):
            raise CloudError("circuit_open", "the cloud failed repeatedly; waiting before the next trial")
        k = self.cloud_in_flight
        self.cloud_in_flight += 1
        try:
            res = await self.cloud.infer(image, content_type)
        except CloudError as exc:
            t = time.monotonic()
            self.breaker.failure(t)
            self.tracker.record_failure(now=t, reason=exc.reason)
            raise
        finally:
            self.cloud_in_flight -= 1
        t = time.monotonic()
        self.breaker.success(t)
        self.tracker.observe(res.round_trip_s, now=t)
        self.congestion.observe(k)
        return res

    async def probe(self) -> bool:
        """Refresh ``c_slow`` with one cloud call on the last frame seen (or do nothing without one)."""
        if self._last_frame is None:
            return False
        async with self._probing:
            if not self.tracker.is_stale(time.monotonic()) and self.tracker.reachable:
                return True
            try:
                await self._call_cloud(*self._last_frame)
            except CloudError as exc:
                self.stats.probes_failed += 1
                log.debug("probe failed: %s", exc.reason)
                return False
            self.stats.probes_ok += 1
            return True

    async def _probe_loop(self) -> None:
        while True:
            await asyncio.sleep(self.settings.probe_interval_s)
            now = time.monotonic()
            if self.tracker.is_stale(now) or not self.tracker.reachable:
                with contextlib.suppress(Exception):
                    await self.probe()

    async def start(self, sample_frame: tuple[bytes, str] | None = None) -> None:
        """Measure ``c_slow`` once (bounded by the client's timeouts), then keep it fresh in the background.

        Before any measurement the tracker's estimate is infinite, so without this first probe nothing would
        be offloaded until the prober's first round.
        """
        if sample_frame is not None:
            self._last_frame = sample_frame
        await self.probe()
        self._prober = asyncio.create_task(self._probe_loop(), name="c_slow-prober")
        if self.learner is not None:
            self.learner.start()

    async def stop(self) -> None:
        if self._prober is not None:
            self._prober.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._prober
        for task in list(self._shadows):
            task.cancel()
        if self._shadows:
            await asyncio.gather(*self._shadows, return_exceptions=True)
        if self.learner is not None:
            await self.learner.stop()
        if self.batcher is not None:
            await self.batcher.stop()
            self.batcher = None

    # -- one frame ----------------------------------------------------------------------------------------

    async def infer(self, image: bytes, content_type: str = "image/png", overrides: Overrides | None = None,
                    frame: dict[str, Any] | None = None) -> EdgeResult:
        """Answer one encoded frame. Raises :class:`perception.errors.InputError` for an unusable image."""
        o = overrides or Overrides()
        s = self.settings
        t0 = time.perf_counter()
        fp = await self._fast_predict(image)
        t1 = time.perf_counter()
        self._last_frame = (image, content_type)
        share = o.target_share if o.target_share is not None else s.target_slow_share
        policy = self.policy(o.policy or s.policy, o.estimator or s.estimator, share)
        weights = RewardWeights.from_lambda(o.lam if o.lam is not None else s.lam)
        c_slow = self.c_slow()
        decision = policy.decide(fp.vector, c_slow, weights, scores=fp.scores or None)
        if not decision.use_slow and not math.isfinite(c_slow):
            # the record says why the tier is down: refused, timeout, tls (a certificate the CA did not sign), ...
            failure = self.tracker.snapshot(time.monotonic()).last_failure
            if failure is not None:
                decision = replace(decision, reason=f"{decision.reason}; the last cloud call failed: {failure}")
        if decision.use_slow and self.cloud_in_flight >= s.cloud_max_in_flight:
            # shed the cloud path before anything is refused: the fast tier answers what the cloud cannot take
            self.stats.shed += 1
            decision = replace(decision, model="fast", reason=f"shed: {self.cloud_in_flight} cloud calls in flight "
                               f"(limit {s.cloud_max_in_flight}); answered by the fast model ({decision.reason})")
        t2 = time.perf_counter()
        fast = FastPrediction(d_m=fp.d_m, theta_deg=fp.theta_deg, normalized=_normalized(fp.normalized),
                              scores=dict(fp.scores) if fp.scores is not None else None)
        slow: SlowPrediction | None = None
        degraded, reason = False, None
        cloud_ms = 0.0
        if decision.use_slow:
            self.stats.slow_calls += 1
            try:
                cp = await self._call_cloud(image, content_type)
            except CloudError as exc:
                degraded, reason = True, f"cloud {exc.reason}: {exc.message}"
                self.stats.fallbacks += 1
                self.stats.fallback_reasons[exc.reason] = self.stats.fallback_reasons.get(exc.reason, 0) + 1
            else:
                self.stats.slow_ok += 1
                slow = SlowPrediction(d_m=cp.d_m, theta_deg=cp.theta_deg, normalized=_normalized(cp.normalized),
                                      server_timings=cp.server_timings, replica=cp.replica)
                cloud_ms = 1e3 * cp.round_trip_s
                if self.learner is not None:
                    self.learner.observe(self.learner.feature(fp.vector, fp.scores or None),
                                         squared_l2(fp.normalized, cp.normalized))
        elif self.learner is not None and self.learner.should_explore(c_slow):
            self._explore(image, content_type, self.learner.feature(fp.vector, fp.scores or None), fp.normalized)
        t3 = time.perf_counter()
        total = 1e3 * (t3 - t0)
        self.stats.requests += 1
        self.stats.latencies.append(total)
        latency = Latency(fast_ms=1e3 * (t1 - t0), fast_inference_ms=fp.timings.inference_ms,
                          decision_ms=1e3 * (t2 - t1), cloud_ms=cloud_ms, total_ms=total)
        answer = slow or fast
        version = (self.learner.online.version
                   if self.learner is not None and decision.estimator == "online" else None)
        return EdgeResult(model="fast" if slow is None else "slow",
                          prediction=Prediction(d_m=answer.d_m, theta_deg=answer.theta_deg,
                                                normalized=answer.normalized),
                          decision=DecisionRecord.of(decision, version), fast=fast, slow=slow, degraded=degraded,
                          degraded_reason=reason, latency_ms=latency, frame=frame)

    def _explore(self, image: bytes, content_type: str, feature: float, fast_normalized: Any) -> None:
        """A shadow call in the background: the frame's answer stays the fast one."""
        learner = self.learner
        assert learner is not None
        learner.explore_in_flight += 1

        async def shadow() -> None:
            try:
                cp = await self._call_cloud(image, content_type)
            except CloudError:
                learner.explore_failed += 1
            else:
                learner.explored += 1
                learner.observe(feature, squared_l2(fast_normalized, cp.normalized), 1.0 / learner.explore_share)
            finally:
                learner.explore_in_flight -= 1

        task = asyncio.create_task(shadow(), name="selector-shadow-call")
        self._shadows.add(task)
        task.add_done_callback(self._shadows.discard)

    # -- telemetry ------------------------------------------------------------------------------------------

    def telemetry(self) -> dict[str, Any]:
        st = self.stats
        lat = np.array(st.latencies) if st.latencies else np.zeros(1)
        snap = self.tracker.snapshot(time.monotonic())
        c_now = self.c_slow()
        return {
            "ts": time.time(), "requests": st.requests, "slow_calls": st.slow_calls, "slow_ok": st.slow_ok,
            "slow_share": st.slow_ok / st.requests if st.requests else 0.0,
            "fallbacks": st.fallbacks, "fallback_reasons": dict(st.fallback_reasons),
            "c_slow_s": snap.c_slow if math.isfinite(snap.c_slow) else None, "c_slow": snap.to_dict(),
            "c_slow_now_s": c_now if math.isfinite(c_now) else None,
            "cloud_in_flight": self.cloud_in_flight, "cloud_k_mean": self.congestion.k_mean, "shed": st.shed,
            "breaker": self.breaker.state(time.monotonic()),
            "latency_ms_p50": float(np.quantile(lat, 0.5)), "latency_ms_p90": float(np.quantile(lat, 0.9)),
            "latency_ms_p99": float(np.quantile(lat, 0.99)),
            "probes_ok": st.probes_ok, "probes_failed": st.probes_failed,
            "online": None if self.learner is None else self.learner.snapshot(),
            "estimators": self.estimators(),
        }
