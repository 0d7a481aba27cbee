"""Shared builders for the service tests: real apps, real models (random weights unless stated), in process."""

from __future__ import annotations

import contextlib
import io
from collections.abc import AsyncIterator
from typing import Any

import httpx
import numpy as np
from PIL import Image

from cloud_server.app import create_app as create_cloud
from cloud_server.settings import CloudSettings
from edge_client.app import create_app as create_edge
from edge_client.cloud import CloudClient
from edge_client.settings import EdgeSettings
from perception.models import build_slow
from perception.predictor import Predictor
from perception.preprocess import Preprocessor
from selector import Calibration, calibrate

TOKEN = "test-token-9f2c"


def png(size: tuple[int, int] = (360, 200), colour: tuple[int, int, int] = (90, 90, 90), fmt: str = "PNG") -> bytes:
    buf = io.BytesIO()
    Image.new("RGB", size, colour).save(buf, fmt)
    return buf.getvalue()


def predictor(kind: str = "slow", seed: int = 0) -> Predictor:
    import torch

    torch.manual_seed(seed)
    m = build_slow()
    with torch.no_grad():  # random weights answer far outside the label box; keep them inside it, as trained ones
        m.fc.weight.mul_(0.01)
        m.fc.bias.zero_()
    return Predictor(m, Preprocessor(), kind)  # type: ignore[arg-type]


FAST_TIER_ID = "fast_tier_int8.pt@sha256:test0000test0000"


def fast_tier_predictor(seed: int = 1) -> Predictor:
    """A real int8 fast tier (random weights, observers set on random inputs) that emits the gap score."""
    import torch

    from perception.fast_tier import FastTierNet, convert_fast_tier, prepare_qat

    torch.manual_seed(seed)
    m = prepare_qat(FastTierNet(hidden=16, views=2)).eval()
    with torch.no_grad():
        m(torch.randn(8, 3, 36, 64))
    return Predictor(convert_fast_tier(m), Preprocessor(36, 64), "fast", score_names=("gap_head",),
                     identity=FAST_TIER_ID, engine="x86")


def scored_calibration(source: str = FAST_TIER_ID) -> Calibration:
    """A table keyed on the gap score: the larger the score, the larger the gap."""
    rng = np.random.default_rng(0)
    ys = rng.uniform(-0.5, 0.5, (600, 2))
    s = rng.uniform(-3, 3, 600)
    yf = ys + rng.normal(size=(600, 2)) * 0.01 * np.exp(s / 2)[:, None]
    return calibrate(yf, ys, delta=0.05, M=6.78, feature="score:gap_head", scores={"gap_head": s}, source=source)


def calibration(gap_scale: float = 0.01) -> Calibration:
    rng = np.random.default_rng(0)
    ys = rng.uniform(-0.5, 0.5, (500, 2))
    yf = ys + rng.normal(0, gap_scale, (500, 2))
    return calibrate(yf, ys, delta=0.05, M=6.78)


@contextlib.asynccontextmanager
async def running(app: Any) -> AsyncIterator[httpx.AsyncClient]:
    """The app with its lifespan running, and a client that talks to it in process."""
    async with app.router.lifespan_context(app):
        async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://test") as client:
            yield client


def cloud_app(**settings: Any) -> Any:
    return create_cloud(CloudSettings(token=TOKEN, **settings), predictor=predictor("slow"))


def edge_app(cloud_transport: httpx.AsyncBaseTransport, *, fast: Any = None, cal: Calibration | None = None,
             **settings: Any) -> Any:
    s = EdgeSettings(cloud_token=TOKEN, **settings)
    client = CloudClient("http://cloud", TOKEN, connect_timeout=s.connect_timeout_s, read_timeout=s.read_timeout_s,
                         transport=cloud_transport)
    return create_edge(s, fast=fast or predictor("fast", seed=1), cloud_client=client,
                       calibration=cal or calibration())
