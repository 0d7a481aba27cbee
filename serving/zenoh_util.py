"""Zenoh: the key expressions of the system and one way to build a session configuration.

Keys (defined here once)::

    edgecloud/<robot>/frames       robot -> edge   payload: encoded image; attachment: JSON frame header
    edgecloud/<robot>/results      edge  -> robot  payload: the JSON answer (as over HTTP)
    edgecloud/<robot>/telemetry    edge  -> all    payload: JSON telemetry of that robot's stream
    edgecloud/edge/telemetry       edge  -> all    payload: JSON telemetry of the edge as a whole
    edgecloud/cloud/telemetry      cloud -> all    payload: JSON telemetry of the cloud

The frame header attachment is ``{"frame_id": int, "capture_ts": float (unix seconds)}``.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

__all__ = [
    "CLOUD_TELEMETRY",
    "EDGE_TELEMETRY",
    "FrameHeader",
    "ZenohSettings",
    "frames_key",
    "make_config",
    "results_key",
    "robot_from_key",
    "telemetry_key",
]

PREFIX = "edgecloud"
CLOUD_TELEMETRY = f"{PREFIX}/cloud/telemetry"
EDGE_TELEMETRY = f"{PREFIX}/edge/telemetry"


def frames_key(robot: str = "*") -> str:
    return f"{PREFIX}/{robot}/frames"


def results_key(robot: str) -> str:
    return f"{PREFIX}/{robot}/results"


def telemetry_key(robot: str) -> str:
    return f"{PREFIX}/{robot}/telemetry"


def robot_from_key(key: str) -> str:
    parts = str(key).split("/")
    if len(parts) != 3 or parts[0] != PREFIX:
        raise ValueError(f"not an edgecloud key: {key!r}")
    return parts[1]


@dataclass(frozen=True)
class FrameHeader:
    """The attachment of a frame: its id and capture time, and optional per-frame overrides of the edge's
    policy, estimator, lambda and target slow-call share (as the HTTP endpoint's query parameters; validated
    by the edge)."""

    frame_id: int
    capture_ts: float
    policy: str | None = None
    estimator: str | None = None
    lam: float | None = None
    target_share: float | None = None

    def encode(self) -> bytes:
        obj: dict[str, object] = {"frame_id": self.frame_id, "capture_ts": self.capture_ts}
        obj.update({k: v for k, v in (("policy", self.policy), ("estimator", self.estimator), ("lam", self.lam),
                                      ("target_share", self.target_share)) if v is not None})
        return json.dumps(obj).encode()

    @classmethod
    def decode(cls, data: bytes | None) -> FrameHeader | None:
        """The header, or ``None`` when absent or malformed (the frame is still answered, without an id)."""
        if not data:
            return None
        try:
            obj = json.loads(data)
            lam, share = obj.get("lam"), obj.get("target_share")
            policy, estimator = obj.get("policy"), obj.get("estimator")
            if not all(v is None or isinstance(v, str) for v in (policy, estimator)):
                return None
            return cls(int(obj["frame_id"]), float(obj["capture_ts"]), policy, estimator,
                       None if lam is None else float(lam), None if share is None else float(share))
        except (ValueError, KeyError, TypeError, AttributeError):
            return None


@dataclass(frozen=True)
class ZenohSettings:
    """``mode`` peer, client or router; ``connect`` and ``listen`` endpoints such as ``tcp/127.0.0.1:7447``."""

    mode: str = "peer"
    connect: Sequence[str] = ()
    listen: Sequence[str] = ()
    multicast_scouting: bool = False


def make_config(s: ZenohSettings) -> Any:
    """A ``zenoh.Config`` from the settings (multicast scouting off unless asked for)."""
    import zenoh

    if s.mode not in ("peer", "client", "router"):
        raise ValueError(f"zenoh mode must be peer, client or router, got {s.mode!r}")
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(s.mode))
    if s.connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(s.connect)))
    if s.listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(s.listen)))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(s.multicast_scouting)))
    return conf
