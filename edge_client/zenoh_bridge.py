"""Frames in and results out over Zenoh, for every robot that publishes on ``edgecloud/<robot>/frames``.

Zenoh runs its callbacks on its own threads: the subscriber callback only copies the payload and hands it to
the event loop with ``call_soon_threadsafe``. Each robot has a one-frame slot: a frame that arrives while the
previous one still waits replaces it and counts as a drop, so a slow edge answers the newest frame rather
than a growing queue. One worker per robot takes the slot, runs the same :class:`EdgeService` as HTTP does
and publishes the same JSON on ``edgecloud/<robot>/results`` (with the frame's header as attachment);
telemetry goes out every ``telemetry_period_s`` on ``edgecloud/<robot>/telemetry`` and
``edgecloud/edge/telemetry``.

With ``fleet_group`` set, the edge shares the robots with the other live edges of its group
(:mod:`edge_client.fleet`): it answers only the robots it owns, and drops the others' frames unread. Every
answer names the edge that made it (``frame.edge``).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import time
from dataclasses import dataclass, field
from typing import Any

from edge_client.fleet import Membership
from edge_client.schema import Overrides
from edge_client.service import EdgeService
from edge_client.settings import EdgeSettings
from serving.errors import PayloadTooLarge, classify, error_body
from serving.zenoh_util import (
    EDGE_TELEMETRY,
    FrameHeader,
    frames_key,
    make_config,
    results_key,
    robot_from_key,
    telemetry_key,
)

__all__ = ["ZenohBridge"]

log = logging.getLogger(__name__)


@dataclass
class _Slot:
    event: asyncio.Event = field(default_factory=asyncio.Event)
    pending: tuple[bytes, FrameHeader | None, float] | None = None
    received: int = 0
    processed: int = 0
    dropped: int = 0
    errors: int = 0
    worker: asyncio.Task[None] | None = None


def _content_type(data: bytes) -> str:
    return "image/png" if data[:4] == b"\x89PNG" else "image/jpeg"


class ZenohBridge:
    def __init__(self, settings: EdgeSettings, service: EdgeService, metrics: Any = None) -> None:
        self.settings = settings
        self.service = service
        self.metrics = metrics
        self._slots: dict[str, _Slot] = {}
        self._session: Any = None
        self._subscriber: Any = None
        self._publishers: dict[str, Any] = {}
        self._loop: asyncio.AbstractEventLoop | None = None
        self._telemetry: asyncio.Task[None] | None = None
        self.membership: Membership | None = None
        self.name = settings.edge_name
        #: frames of robots that another edge of the fleet group owns (dropped unread)
        self.not_owned = 0

    async def start(self) -> None:
        import zenoh

        self._loop = asyncio.get_running_loop()
        self._session = await asyncio.to_thread(zenoh.open, make_config(self.settings.zenoh))
        self._subscriber = self._session.declare_subscriber(frames_key("*"), self._on_sample)
        if self.settings.fleet_group:  # subscribed first: the robots handed over on joining are answered at once
            self.membership = Membership(self._session, self.settings.fleet_group, self.name)
            self.membership.start()
        self._telemetry = asyncio.create_task(self._telemetry_loop(), name="zenoh-telemetry")
        log.info("zenoh bridge subscribed to %s", frames_key("*"))

    async def stop(self) -> None:
        if self.membership is not None:  # leave first: the group takes this edge's robots while it drains
            self.membership.stop()
        tasks = [t for t in [self._telemetry, *(s.worker for s in self._slots.values())] if t is not None]
        for t in tasks:
            t.cancel()
        for t in tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await t
        if self._subscriber is not None:
            self._subscriber.undeclare()
        for pub in self._publishers.values():
            pub.undeclare()
        if self._session is not None:
            await asyncio.to_thread(self._session.close)
        self._session = None

    # called on a zenoh thread
    def _on_sample(self, sample: Any) -> None:
        try:
            robot = robot_from_key(str(sample.key_expr))
            membership = self.membership
            if membership is not None and not membership.owns(robot):
                self.not_owned += 1
                return
            payload = sample.payload.to_bytes()
            att = sample.attachment
            header = FrameHeader.decode(att.to_bytes() if att is not None else None)
        except Exception:  # never let a malformed sample kill zenoh's thread
            log.exception("dropping a malformed zenoh sample")
            return
        loop = self._loop
        if loop is not None and not loop.is_closed():
            loop.call_soon_threadsafe(self._offer, robot, payload, header, time.time())

    def _offer(self, robot: str, payload: bytes, header: FrameHeader | None, received_ts: float) -> None:
        slot = self._slots.get(robot)
        if slot is None:
            slot = self._slots[robot] = _Slot()
            slot.worker = asyncio.create_task(self._work(robot, slot), name=f"zenoh-worker-{robot}")
        slot.received += 1
        if slot.pending is not None:
            slot.dropped += 1
            if self.metrics is not None:
                self.metrics.drops.labels(robot).inc()
        slot.pending = (payload, header, received_ts)
        slot.event.set()

    def _publisher(self, key: str) -> Any:
        if key not in self._publishers:
            self._publishers[key] = self._session.declare_publisher(key)
        return self._publishers[key]

    async def _work(self, robot: str, slot: _Slot) -> None:
        while True:
            await slot.event.wait()
            slot.event.clear()
            item, slot.pending = slot.pending, None
            if item is None:
                continue
            payload, header, received_ts = item
            frame: dict[str, Any] = {"robot": robot, "edge": self.name, "received_ts": received_ts,
                                     "frame_id": header.frame_id if header else None,
                                     "capture_ts": header.capture_ts if header else None}
            try:
                if len(payload) > self.settings.max_body_bytes:
                    raise PayloadTooLarge(f"frame of {len(payload)} bytes exceeds the limit of "
                                          f"{self.settings.max_body_bytes} bytes")
                overrides = _overrides(header)
                result = await self.service.infer(payload, _content_type(payload), overrides, frame=frame)
                body = result.model_dump(mode="json")
                if self.metrics is not None:
                    self.metrics.record(self.service, result, "zenoh")
            except Exception as exc:  # answer every frame, as HTTP would (one mapping), and keep the worker alive
                status, code, message, _ = classify(exc)
                if status >= 500:
                    log.exception("frame from %s failed", robot)
                slot.errors += 1
                body = error_body(status, code, message) | {"frame": frame}
            slot.processed += 1
            body["frame"]["answered_ts"] = time.time()
            self._publisher(results_key(robot)).put(
                json.dumps(body, allow_nan=False), attachment=header.encode() if header else None)

    def telemetry(self) -> dict[str, Any]:
        """Per robot: frames received, processed, dropped (replaced in the slot) and answered with an error."""
        return {r: {"received": s.received, "processed": s.processed, "dropped": s.dropped, "errors": s.errors}
                for r, s in self._slots.items()}

    def fleet(self) -> dict[str, Any] | None:
        """The fleet group as this edge sees it, and the frames it left to the others (``None``: no group)."""
        if self.membership is None:
            return None
        return self.membership.telemetry() | {"not_owned": self.not_owned}

    async def _telemetry_loop(self) -> None:
        while True:
            await asyncio.sleep(self.settings.telemetry_period_s)
            base = self.service.telemetry()
            per_robot = self.telemetry()
            for robot, stats in per_robot.items():
                self._publisher(telemetry_key(robot)).put(json.dumps(base | {"robot": robot, "frames": stats}))
            edge = base | {"edge": self.name, "robots": per_robot}
            if (fleet := self.fleet()) is not None:
                edge["fleet"] = fleet
            self._publisher(EDGE_TELEMETRY).put(json.dumps(edge))


def _overrides(header: FrameHeader | None) -> Overrides:
    """The per-frame overrides of a header, validated by the model the HTTP endpoint's query uses (raises
    :class:`pydantic.ValidationError`, an ``invalid_parameter`` like HTTP's)."""
    if header is None:
        return Overrides()
    return Overrides.model_validate({"policy": header.policy, "estimator": header.estimator, "lam": header.lam,
                                     "target_share": header.target_share})
