"""The edge service: the int8 ResNet-18 and the selector beside the robot, calling the cloud when it pays.

``create_app(settings, fast=None, cloud_client=None, calibration=None)`` builds the app. The lifespan loads
and warms the int8 model, opens one ``httpx.AsyncClient`` to the cloud (explicit timeouts; over HTTPS it checks
the cloud's certificate against ``cloud_ca``), starts the ``c_slow`` prober and, when enabled, the Zenoh bridge
(frames in, results and telemetry out); shutdown closes all of them.

With ``robot_tokens_file`` set, ``POST /v1/infer`` needs a robot's bearer token; with ``admin_port`` set, the
admin surface (``/metrics``, ``/v1/telemetry``, ``/v1/selector/*``) answers on that port only
(:mod:`serving.admin`). ``/healthz`` and ``/readyz`` stay open.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import io
import json
import logging
import time
import urllib.parse
from collections.abc import AsyncIterator
from typing import Annotated, Any

from fastapi import Depends, FastAPI, Query, Request
from fastapi.responses import Response
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, Counter, Gauge, Histogram, generate_latest

from edge_client.cloud import CloudClient
from edge_client.schema import EdgeResult, Overrides
from edge_client.service import EdgeService
from edge_client.settings import EdgeSettings
from serving.admin import AdminSurface
from serving.auth import BearerTokens, TokenFile, bearer_dependency
from serving.body import IMAGE_BODY_OPENAPI, read_image
from serving.errors import (
    NotFound,
    NotReady,
    Unauthorized,
    error_body,
    install_error_handlers,
)
from serving.http import ca_context

__all__ = ["ADMIN_PATHS", "create_app"]

#: The edge's admin surface: what moves to ``admin_port`` when it is set.
ADMIN_PATHS = ("/metrics", "/v1/telemetry", "/v1/selector/")

log = logging.getLogger(__name__)

_ERRORS: dict[int | str, dict[str, Any]] = {
    s: {"description": d, "content": {"application/json": {"example": error_body(s, c, d)}}}
    for s, c, d in [(401, "unauthorized", "missing or invalid bearer token (a robot's; the admin token to reset)"),
                    (404, "not_found", "online learning is off"),
                    (413, "payload_too_large", "body or image too large"),
                    (415, "unsupported_media_type", "not PNG or JPEG"),
                    (422, "invalid_parameter", "bad image or override"),
                    (503, "not_ready", "model not loaded, or too many requests in flight (Retry-After)")]
}


class _Metrics:
    def __init__(self) -> None:
        r = self.registry = CollectorRegistry()
        self.requests = Counter("edgecloud_edge_requests", "frames answered, by source and HTTP status",
                                ["source", "status"], registry=r)
        self.answers = Counter("edgecloud_edge_answers", "frames answered, by model", ["model"], registry=r)
        self.slow_calls = Counter("edgecloud_edge_slow_calls", "cloud calls the policy chose", registry=r)
        self.rejected = Counter("edgecloud_edge_rejected", "HTTP requests refused with 503: too many in flight",
                                registry=r)
        self.unauthorized = Counter("edgecloud_edge_unauthorized", "HTTP requests refused with 401: no valid "
                                    "bearer token", registry=r)
        self.in_flight = Gauge("edgecloud_edge_http_in_flight", "HTTP frame requests admitted", registry=r)
        self.waiting = Gauge("edgecloud_edge_http_waiting", "HTTP frame requests waiting for a slot", registry=r)
        self.fallbacks = Counter("edgecloud_edge_fallbacks", "cloud failures answered with the fast model",
                                 ["reason"], registry=r)
        self.c_slow = Gauge("edgecloud_edge_c_slow_seconds", "measured cost of the slow tier (inf: unreachable)",
                            registry=r)
        self.slow_share = Gauge("edgecloud_edge_slow_share", "share of frames answered by the cloud", registry=r)
        buckets = (0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1, 2, 5)
        self.latency = Histogram("edgecloud_edge_request_seconds", "end-to-end time per frame", registry=r,
                                 buckets=buckets)
        self.cloud_latency = Histogram("edgecloud_edge_cloud_seconds", "cloud round trips", registry=r,
                                       buckets=buckets)
        self.drops = Counter("edgecloud_edge_frames_dropped", "Zenoh frames replaced by a newer one", ["robot"],
                             registry=r)
        self.table_version = Gauge("edgecloud_edge_selector_table_version", "version of the learned gap table",
                                   registry=r)
        self.online_samples = Gauge("edgecloud_edge_selector_samples", "gap samples learned from (cloud answers "
                                    "and shadow calls)", registry=r)
        self.explored = Gauge("edgecloud_edge_selector_explore_calls", "shadow calls answered", registry=r)
        self.drift_alarm = Gauge("edgecloud_edge_selector_drift_alarm", "1 once the drift alarm has fired", registry=r)
        self.drift_alarm_time = Gauge("edgecloud_edge_selector_drift_alarm_timestamp_seconds",
                                      "when the drift alarm fired (0: not fired)", registry=r)

    def record(self, service: EdgeService, result: EdgeResult, source: str) -> None:
        self.requests.labels(source, "200").inc()
        self.answers.labels(result.model).inc()
        if result.decision.use_slow:
            self.slow_calls.inc()
        if result.degraded:
            self.fallbacks.labels((result.degraded_reason or "unknown").split(":")[0].removeprefix("cloud ")).inc()
        else:
            if result.model == "slow":
                self.cloud_latency.observe(result.latency_ms.cloud_ms / 1e3)
        self.latency.observe(result.latency_ms.total_ms / 1e3)
        self.c_slow.set(service.c_slow())
        st = service.stats
        self.slow_share.set(st.slow_ok / st.requests if st.requests else 0.0)


def _sample_frame() -> tuple[bytes, str]:
    """A typical frame (a rendered runway image as PNG), for probing the cloud before any traffic."""
    import numpy as np
    from PIL import Image

    from perception.scenes import make_renderer

    r = make_renderer()
    img = r.render(r.sample_poses(np.random.default_rng(0), 1), np.random.default_rng(0))[0]
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, "PNG")
    return buf.getvalue(), "image/png"


class AdmissionGate:
    """Admits at most ``limit`` ``POST /v1/infer`` requests at once: a pure ASGI layer in front of FastAPI, so
    that a request it holds or refuses costs no routing, no body, no validation and no serialization.

    A request past the limit waits, its body unread (it stays in the socket's buffers), for a slot: up to
    ``wait_s`` seconds, first come first served, at most ``max_waiting`` requests at once. A slot that frees
    goes straight to the oldest waiter. A request that finds the queue full, or that waited ``wait_s``, is
    refused: a 503 ``overloaded`` with ``Retry-After: 1``, built once. Waiting instead of refusing at once is
    what keeps the goodput up under overload: a client that retries at once (as load generators and naive
    clients do) would otherwise turn each answer into dozens of refusals, each of which costs the server
    receiving a whole body.

    The refused request's body is still on its way. Closing the connection with it unread makes the kernel
    answer with a reset, which can destroy the 503 before the client reads it (the client sees a connection
    error, not a refusal). So a body of a declared length up to ``drain_limit`` is left to the server, whose
    HTTP parser discards what follows a completed response (uvicorn's httptools and h11 protocols both do, in
    their parser, without waking the app) and keeps the connection for the client's next request; a body
    larger than that, or of unknown length, gets ``Connection: close``."""

    def __init__(self, app: Any, *, state: dict[str, Any], limit: int, on_refusal: Any = None,
                 drain_limit: int = 0, wait_s: float = 0.0, max_waiting: int = 0) -> None:
        self.app, self.state, self.limit, self.on_refusal = app, state, limit, on_refusal
        self.drain_limit, self.wait_s, self.max_waiting = drain_limit, wait_s, max_waiting
        self._waiters: collections.deque[asyncio.Future[bool]] = collections.deque()
        state.setdefault("waiting", 0)
        body = json.dumps(error_body(503, "overloaded", f"{limit} requests already in flight; retry shortly")).encode()
        headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
                   (b"retry-after", b"1")]
        self._start_keep = {"type": "http.response.start", "status": 503, "headers": headers}
        self._start_close = {"type": "http.response.start", "status": 503,
                             "headers": [*headers, (b"connection", b"close")]}
        self._body = {"type": "http.response.body", "body": body}

    def _drains(self, scope: Any) -> bool:
        for name, value in scope.get("headers", ()):
            if name == b"content-length":
                return value.isdigit() and int(value) <= self.drain_limit
        return False

    async def _slot(self) -> bool:
        """Wait for a slot; ``True`` once this request holds one (handed over by :meth:`_release`)."""
        if self.wait_s <= 0 or len(self._waiters) >= self.max_waiting:
            return False
        loop = asyncio.get_running_loop()
        fut: asyncio.Future[bool] = loop.create_future()
        self._waiters.append(fut)
        self.state["waiting"] = len(self._waiters)
        def expire() -> None:
            if not fut.done():
                fut.set_result(False)

        timer = loop.call_later(self.wait_s, expire)
        try:
            return await fut
        except asyncio.CancelledError:
            if fut.done() and not fut.cancelled() and fut.result():
                self._release()  # handed a slot, then cancelled before it could use it: pass it on
            raise
        finally:
            timer.cancel()
            with contextlib.suppress(ValueError):
                self._waiters.remove(fut)  # timed out or cancelled (a handed-over one is gone already)
            self.state["waiting"] = len(self._waiters)

    def _release(self) -> None:
        while self._waiters:
            fut = self._waiters.popleft()
            if not fut.done():
                fut.set_result(True)  # the slot passes to the oldest waiter: in_flight stays
                self.state["waiting"] = len(self._waiters)
                return
        self.state["waiting"] = 0
        self.state["in_flight"] -= 1

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        if scope["type"] != "http" or scope["path"] != "/v1/infer" or scope["method"] != "POST":
            await self.app(scope, receive, send)
            return
        st = self.state
        if st["in_flight"] < self.limit:
            st["in_flight"] += 1
        elif not await self._slot():  # a slot handed over is already counted in in_flight
            st["rejected"] += 1
            if self.on_refusal is not None:
                self.on_refusal()
            await send(self._start_keep if self._drains(scope) else self._start_close)
            await send(self._body)
            return
        try:
            await self.app(scope, receive, send)
        finally:
            self._release()


def create_app(settings: EdgeSettings, *, fast: Any = None, cloud_client: CloudClient | None = None,
               calibration: Any = None) -> FastAPI:
    metrics = _Metrics()
    state: dict[str, Any] = {"ready": False, "in_flight": 0, "waiting": 0, "rejected": 0, "unauthorized": 0}
    # read again when the file changes: robots are added and tokens rotated without a restart
    robots = None if settings.robot_tokens_file is None else TokenFile(settings.robot_tokens_file)

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        from perception.models import ASSETS
        from selector import Calibration

        pred = fast
        if pred is None:
            from perception.predictor import Predictor

            pred = await asyncio.to_thread(Predictor.load, "fast", assets=settings.assets, threads=settings.threads,
                                           engine=settings.quant_engine)
        from perception.engines import QUANT_ENGINE

        engine = getattr(pred, "engine", None)
        if engine is not None and engine != QUANT_ENGINE:
            log.warning("the fast tier runs with the %s quantized engine: the model card's figures and the "
                        "selector's table were measured with %s, whose answers differ from these in the last digits",
                        engine, QUANT_ENGINE)
        await asyncio.to_thread(pred.warmup)
        cal = calibration or Calibration.load(settings.calibration or (settings.assets or ASSETS)
                                              / "selector_calibration.json")
        _warn_open_surfaces(settings, robots)
        client = cloud_client or CloudClient(settings.cloud_url, settings.cloud_token.get_secret_value(),
                                             connect_timeout=settings.connect_timeout_s,
                                             read_timeout=settings.read_timeout_s,
                                             verify=ca_context(settings.cloud_ca))
        service = EdgeService(settings, pred, client, cal)
        await service.start(await asyncio.to_thread(_sample_frame))
        state.update(service=service, ready=True)
        bridge = None
        if settings.zenoh_enabled:
            from edge_client.zenoh_bridge import ZenohBridge

            bridge = ZenohBridge(settings, service, metrics)
            await bridge.start()
        state["bridge"] = bridge
        log.info("edge ready: policy %s, estimator %s, lambda %g, cloud %s, %s robot tokens, admin surface on %s",
                 settings.policy, settings.estimator, settings.lam, settings.cloud_url,
                 "no" if robots is None else len(robots),
                 "the main port" if settings.admin_port is None else f"port {settings.admin_port}")
        try:
            yield
        finally:
            state["ready"] = False
            if bridge is not None:
                await bridge.stop()
            await service.stop()
            await client.aclose()
            log.info("edge stopped: cloud client closed%s", ", zenoh session closed" if bridge is not None else "")

    app = FastAPI(title="edgecloud edge", version="0.1.0", lifespan=lifespan,
                  description="The fast tier and the selector: int8 ResNet-18, offloading when it pays.")
    install_error_handlers(app)
    app.add_middleware(AdmissionGate, state=state, limit=settings.max_in_flight, on_refusal=metrics.rejected.inc,
                       drain_limit=settings.max_body_bytes, wait_s=settings.admission_wait_s,
                       max_waiting=settings.max_waiting)
    if settings.admin_port is not None:  # outermost: a path on the wrong port costs nothing more
        app.add_middleware(AdminSurface, admin_port=settings.admin_port, admin_paths=ADMIN_PATHS)
    app.state.metrics = metrics
    app.state.state = state

    def service() -> EdgeService:
        if not state["ready"]:
            raise NotReady("model not loaded")
        return state["service"]

    def refused() -> None:
        state["unauthorized"] += 1
        metrics.unauthorized.inc()

    robot_auth = [] if robots is None else [Depends(bearer_dependency(
        robots, "a robot's token (EDGECLOUD_EDGE_ROBOT_TOKENS_FILE)", on_refusal=refused))]

    @app.post("/v1/infer", response_model=EdgeResult, responses=_ERRORS, openapi_extra=IMAGE_BODY_OPENAPI,
              dependencies=robot_auth)
    async def infer(
        request: Request,
        overrides: Annotated[Overrides, Query()],
    ) -> EdgeResult:
        """Answer one frame (PNG/JPEG body or multipart upload) with the fast model and, if it pays, the cloud."""
        svc = service()
        # admission (max_in_flight) happened before the body was read: AdmissionGate
        data = await read_image(request, settings.max_body_bytes)
        ctype = request.headers.get("content-type", "image/png").split(";")[0].strip().lower()
        if ctype == "multipart/form-data":
            ctype = "image/png" if data[:4] == b"\x89PNG" else "image/jpeg"
        result = await svc.infer(data, ctype, overrides)
        metrics.record(svc, result, "http")
        return result

    @app.get("/healthz")
    async def healthz() -> dict[str, str]:
        """Alive."""
        return {"status": "ok"}

    @app.get("/readyz", responses={503: _ERRORS[503]})
    async def readyz() -> dict[str, Any]:
        """Model loaded and warm; which selector estimators this calibration serves (a client picks its
        policies from them: the telemetry that says so too may be on the admin port)."""
        svc = service()
        return {"status": "ready", "model": getattr(svc.fast, "identity", None) or "fast",
                "quant_engine": getattr(svc.fast, "engine", None),
                "cloud": svc.breaker.state(time.monotonic()),
                "c_slow_s": svc.c_slow() if svc.tracker.reachable else None,
                "estimators": svc.estimators()}

    @app.get("/v1/telemetry")
    async def telemetry() -> dict[str, Any]:
        """The edge's telemetry (the same JSON as on Zenoh)."""
        out = service().telemetry()
        out["http"] = {"in_flight": state["in_flight"], "waiting": state["waiting"], "rejected": state["rejected"],
                       "unauthorized": state["unauthorized"], "max_in_flight": settings.max_in_flight,
                       "max_waiting": settings.max_waiting,
                       "admission_wait_s": settings.admission_wait_s}
        if state.get("bridge") is not None:
            out["zenoh"] = state["bridge"].telemetry()
            if (fleet := state["bridge"].fleet()) is not None:
                out["fleet"] = fleet
        return out

    @app.get("/metrics")
    async def prometheus() -> Response:
        """Prometheus metrics."""
        metrics.in_flight.set(state["in_flight"])
        metrics.waiting.set(state["waiting"])
        if state["ready"]:
            svc = state["service"]
            metrics.c_slow.set(svc.c_slow())
            if svc.learner is not None:
                ln = svc.learner
                alarm = ln.detector.alarm
                metrics.table_version.set(ln.online.version)
                metrics.online_samples.set(ln.samples)
                metrics.explored.set(ln.explored)
                metrics.drift_alarm.set(1 if alarm else 0)
                metrics.drift_alarm_time.set(alarm["time"] if alarm else 0)
        return Response(generate_latest(metrics.registry), media_type=CONTENT_TYPE_LATEST)

    admin_scheme = HTTPBearer(auto_error=False, description="the edge's admin token (EDGECLOUD_EDGE_ADMIN_TOKEN)")

    async def no_admin_token(creds: HTTPAuthorizationCredentials | None = Depends(admin_scheme)) -> str:  # noqa: B008
        # declared like the token check, so the schema says this endpoint takes a bearer token either way
        raise Unauthorized("the admin endpoints need EDGECLOUD_EDGE_ADMIN_TOKEN to be set")

    admin = no_admin_token if settings.admin_token is None else bearer_dependency(
        BearerTokens({"admin": settings.admin_token}), "the edge's admin token (EDGECLOUD_EDGE_ADMIN_TOKEN)",
        on_refusal=refused)

    def learner() -> Any:
        svc = service()
        if svc.learner is None:
            raise NotFound("online learning is off (EDGECLOUD_EDGE_ONLINE_LEARNING=true turns it on)")
        return svc.learner

    @app.get("/v1/selector/table", responses={404: _ERRORS[404]})
    async def selector_table() -> dict[str, Any]:
        """The learned gap table: its version, rows, evidence per row, the shipped values and the drift alarm."""
        out: dict[str, Any] = learner().snapshot()
        return out

    @app.post("/v1/selector/reset", responses={401: _ERRORS[401], 404: _ERRORS[404]})
    async def selector_reset(_: str = Depends(admin)) -> dict[str, Any]:  # noqa: B008
        """Forget what was learned (back to the shipped table) and clear the drift alarm. Needs the admin token."""
        ln = learner()
        ln.reset()
        return {"status": "reset", "version": ln.online.version}

    return app


def _warn_open_surfaces(settings: EdgeSettings, robots: TokenFile | None) -> None:
    """Say at start what anyone who reaches the edge may do, and where a token travels in clear."""
    if robots is None:
        log.warning("no robot tokens (EDGECLOUD_EDGE_ROBOT_TOKENS_FILE unset): POST /v1/infer answers anyone who "
                    "reaches %s:%d, and spends the cloud's budget for them", settings.host, settings.port)
    elif settings.admin_port is None:
        log.warning("/metrics, /v1/telemetry and /v1/selector/table answer anyone on port %d; "
                    "EDGECLOUD_EDGE_ADMIN_PORT moves them to a port of their own", settings.port)
    url = urllib.parse.urlsplit(settings.cloud_url)
    if url.scheme == "http":
        if url.hostname not in ("127.0.0.1", "localhost", "::1"):
            log.warning("the cloud token travels in clear HTTP to %s: serve the cloud over HTTPS "
                        "(EDGECLOUD_CLOUD_TLS_CERT) and give the edge its CA (EDGECLOUD_EDGE_CLOUD_CA)", url.hostname)
        if settings.cloud_ca is not None:
            log.warning("EDGECLOUD_EDGE_CLOUD_CA is set but the cloud URL is plain HTTP: nothing is verified")
