"""The cloud service: the full-precision ResNet-18 behind ``POST /v1/infer``, with dynamic batching.

``create_app(settings, predictor=None)`` builds the app; its lifespan loads and warms the shipped fp32 model
(unless a predictor is passed in), starts the batcher and, when enabled, opens a Zenoh session that
publishes the cloud's telemetry. Every request to ``/v1/infer`` needs ``Authorization: Bearer <token>``. With
``admin_port`` set, ``/metrics`` answers on that port only (:mod:`serving.admin`).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import os
import socket
import time
from collections import deque
from collections.abc import AsyncIterator
from typing import Any

import numpy as np
from fastapi import Depends, FastAPI, Request
from fastapi.responses import Response
from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, Counter, Gauge, Histogram, generate_latest
from pydantic import BaseModel, Field

from cloud_server.settings import CloudSettings
from perception.preprocess import decode_image
from perception.runway import D_NORM, THETA_NORM
from serving.admin import AdminSurface
from serving.auth import BearerTokens, bearer_dependency
from serving.batcher import DynamicBatcher
from serving.body import IMAGE_BODY_OPENAPI, read_image
from serving.errors import NotReady, error_body, install_error_handlers

__all__ = ["ADMIN_PATHS", "CloudInferResponse", "create_app"]

#: The cloud's admin surface: what moves to ``admin_port`` when it is set.
ADMIN_PATHS = ("/metrics",)

log = logging.getLogger(__name__)

_ERROR_RESPONSES: dict[int | str, dict[str, Any]] = {
    s: {"description": d, "content": {"application/json": {"example": error_body(s, c, d)}}}
    for s, c, d in [(401, "unauthorized", "missing or invalid bearer token"),
                    (413, "payload_too_large", "body or image too large"),
                    (415, "unsupported_media_type", "not PNG or JPEG"),
                    (422, "invalid_image", "undecodable image"),
                    (503, "not_ready", "model not loaded or queue full")]
}


class Normalized(BaseModel):
    d: float
    theta: float


class CloudTimings(BaseModel):
    decode_ms: float
    queue_ms: float
    inference_ms: float
    total_ms: float
    batch_size: int


class CloudInferResponse(BaseModel):
    model: str = "slow"
    d_m: float
    theta_deg: float
    normalized: Normalized
    timings: CloudTimings
    replica: str = Field(description="the process that answered (host-pid; one per Ray Serve replica)")


class _Metrics:
    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        r = self.registry
        self.requests = Counter("edgecloud_cloud_requests", "inference requests by HTTP status", ["status"],
                                registry=r)
        self.latency = Histogram("edgecloud_cloud_request_seconds", "time in /v1/infer", registry=r,
                                 buckets=(0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1, 2, 5))
        self.queue = Histogram("edgecloud_cloud_queue_seconds", "time waiting for a batch", registry=r,
                               buckets=(0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.5))
        self.inference = Histogram("edgecloud_cloud_inference_seconds", "forward pass per batch", registry=r,
                                   buckets=(0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5))
        self.batch = Histogram("edgecloud_cloud_batch_size", "requests per forward pass", registry=r,
                               buckets=(1, 2, 3, 4, 6, 8, 12, 16, 32, 64))
        self.depth = Gauge("edgecloud_cloud_queue_depth", "requests waiting", registry=r)


def create_app(settings: CloudSettings, *, predictor: Any = None) -> FastAPI:
    """The cloud app. ``predictor`` (a :class:`perception.predictor.Predictor`) replaces the shipped model."""
    metrics = _Metrics()
    replica = f"{socket.gethostname()}-{os.getpid()}"
    state: dict[str, Any] = {"ready": False, "latencies": deque(maxlen=2048)}

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        pred = predictor
        if pred is None:
            from perception.predictor import Predictor

            pred = await asyncio.to_thread(Predictor.load, "slow", assets=settings.assets, threads=settings.threads)
        await asyncio.to_thread(pred.warmup)
        batcher = DynamicBatcher(pred.infer_tensor, max_size=settings.batch_max_size,
                                 max_wait=settings.batch_max_wait_ms / 1e3, queue_limit=settings.queue_limit)
        batcher.start()
        state.update(predictor=pred, batcher=batcher, ready=True)
        session, telemetry = None, None
        if settings.zenoh_enabled:
            session = await asyncio.to_thread(_open_zenoh, settings)
            telemetry = asyncio.create_task(_publish_telemetry(session, settings, batcher, state))
        log.info("cloud ready: batch <= %d, wait <= %.1f ms", settings.batch_max_size, settings.batch_max_wait_ms)
        try:
            yield
        finally:
            state["ready"] = False
            if telemetry is not None:
                telemetry.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await telemetry
            await batcher.stop()
            if session is not None:
                await asyncio.to_thread(session.close)
            log.info("cloud stopped: batcher drained%s", ", zenoh session closed" if session is not None else "")

    app = FastAPI(title="edgecloud cloud", version="0.1.0", lifespan=lifespan,
                  description="The slow, accurate tier: full ResNet-18 runway perception.")
    install_error_handlers(app)
    app.state.settings = settings
    app.state.metrics = metrics
    auth = bearer_dependency(BearerTokens({"edge": settings.token}), "the cloud's token (EDGECLOUD_CLOUD_TOKEN)")
    if settings.admin_port is not None:
        app.add_middleware(AdminSurface, admin_port=settings.admin_port, admin_paths=ADMIN_PATHS)

    @app.middleware("http")
    async def count(request: Request, call_next: Any) -> Response:
        start = time.perf_counter()
        response = await call_next(request)
        if request.url.path == "/v1/infer":
            metrics.requests.labels(str(response.status_code)).inc()
            metrics.latency.observe(time.perf_counter() - start)
        return response

    @app.post("/v1/infer", response_model=CloudInferResponse, responses=_ERROR_RESPONSES,
              dependencies=[Depends(auth)], openapi_extra=IMAGE_BODY_OPENAPI)
    async def infer(request: Request) -> CloudInferResponse:
        """Predict cross-track and heading error from one image (PNG/JPEG body or multipart upload)."""
        if not state["ready"]:
            raise NotReady("model not loaded")
        t0 = time.perf_counter()
        data = await read_image(request, settings.max_body_bytes)
        pred = state["predictor"]
        x = await asyncio.to_thread(lambda: pred.preprocessor(decode_image(data, max_pixels=settings.max_pixels,
                                                                                 png_decoder=settings.png_decoder)))
        t1 = time.perf_counter()
        batcher: DynamicBatcher = state["batcher"]
        metrics.depth.set(batcher.depth)
        res = await batcher.submit(x)
        metrics.queue.observe(res.queue_ms / 1e3)
        metrics.inference.observe(res.inference_ms / 1e3)
        metrics.batch.observe(res.batch_size)
        total = 1e3 * (time.perf_counter() - t0)
        state["latencies"].append(total)
        d, th = float(res.output[0]), float(res.output[1])
        return CloudInferResponse(
            d_m=d * D_NORM, theta_deg=th * THETA_NORM, normalized=Normalized(d=d, theta=th),
            timings=CloudTimings(decode_ms=1e3 * (t1 - t0), queue_ms=res.queue_ms, inference_ms=res.inference_ms,
                                 total_ms=total, batch_size=res.batch_size), replica=replica)

    @app.get("/healthz")
    async def healthz() -> dict[str, str]:
        """Alive."""
        return {"status": "ok"}

    @app.get("/readyz", responses={503: _ERROR_RESPONSES[503]})
    async def readyz() -> dict[str, Any]:
        """Model loaded and warm."""
        if not state["ready"]:
            raise NotReady("model not loaded")
        return {"status": "ready", "model": "resnet18-fp32", "batch_max_size": settings.batch_max_size}

    @app.get("/metrics")
    async def prometheus() -> Response:
        """Prometheus metrics."""
        if state.get("batcher") is not None:
            metrics.depth.set(state["batcher"].depth)
        return Response(generate_latest(metrics.registry), media_type=CONTENT_TYPE_LATEST)

    return app


def _open_zenoh(settings: CloudSettings) -> Any:
    import zenoh

    from serving.zenoh_util import make_config

    return zenoh.open(make_config(settings.zenoh))


async def _publish_telemetry(session: Any, settings: CloudSettings, batcher: DynamicBatcher,
                             state: dict[str, Any]) -> None:
    from serving.zenoh_util import CLOUD_TELEMETRY

    pub = session.declare_publisher(CLOUD_TELEMETRY)
    try:
        while True:
            await asyncio.sleep(settings.telemetry_period_s)
            lat = np.array(state["latencies"]) if state["latencies"] else np.zeros(1)
            sizes = batcher.last_batch_sizes or [0]
            msg = {"ts": time.time(), "queue_depth": batcher.depth, "batches": batcher.batches,
                   "requests": batcher.items, "batch_size_mean": float(np.mean(sizes)),
                   "batch_size_max": int(max(sizes)), "latency_ms_p50": float(np.quantile(lat, 0.5)),
                   "latency_ms_p99": float(np.quantile(lat, 0.99))}
            pub.put(json.dumps(msg))
    finally:
        pub.undeclare()
