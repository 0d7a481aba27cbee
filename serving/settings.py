"""What the two services' settings share: the listener, the HTTP server's keep-alive, the model assets, the
input limits, Zenoh and the log level. Each service adds its own fields and its environment prefix."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings

from serving.http import SERVER_KEEP_ALIVE_S
from serving.zenoh_util import ZenohSettings

__all__ = ["ServiceSettings"]


class ServiceSettings(BaseSettings):
    host: str = "127.0.0.1"
    port: int = Field(8000, ge=1, le=65535)
    keep_alive_s: float = Field(SERVER_KEEP_ALIVE_S, gt=0, le=3600,
                                description="how long an idle HTTP connection stays open; longer than every "
                                "client pool's expiry, so that no client sends on a connection being closed")
    http_stack: Literal["standard", "asyncio"] = Field(
        "standard", description="standard: uvicorn's uvloop event loop and httptools parser; asyncio: the "
        "pure-Python asyncio loop and h11 (what uvicorn runs without its standard extra)")
    assets: Path | None = Field(None, description="folder of the shipped models (default: the package's)")
    threads: int = Field(2, ge=1, le=64, description="torch intra-op threads")
    max_body_bytes: int = Field(8 * 1024 * 1024, ge=1024)
    max_pixels: int = Field(40_000_000, ge=64)
    zenoh_enabled: bool = False
    zenoh_mode: str = "peer"
    zenoh_connect: list[str] = Field(default_factory=list)
    zenoh_listen: list[str] = Field(default_factory=list)
    telemetry_period_s: float = Field(1.0, gt=0)
    log_level: str = "info"

    @field_validator("zenoh_mode")
    @classmethod
    def _mode(cls, v: str) -> str:
        if v not in ("peer", "client", "router"):
            raise ValueError("zenoh_mode must be peer, client or router")
        return v

    @property
    def zenoh(self) -> ZenohSettings:
        return ZenohSettings(self.zenoh_mode, tuple(self.zenoh_connect), tuple(self.zenoh_listen))
