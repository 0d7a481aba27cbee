"""The load generator's second mode: frames published on the edge's Zenoh key, as a robot streams them.

Each frame goes to ``edgecloud/<robot>/frames`` with a :class:`~serving.zenoh_util.FrameHeader` carrying
its sequence number, capture time and the run's overrides (policy, estimator, lambda); the answer comes
back on ``edgecloud/<robot>/results``. Open loop publishes on the Poisson schedule whatever happens;
closed loop keeps ``concurrency`` frames outstanding. The edge keeps only the newest frame per robot, so
under overload some frames are never answered: they are recorded with status 0 and counted, which is what
the stream mode measures (a robot wants the latest frame, not a queue).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

from loadtest.generator import Load, Record, drive, parse_answer
from loadtest.stream import Frame
from serving.zenoh_util import FrameHeader, frames_key, results_key, wait_matched

__all__ = ["UNANSWERED", "run_zenoh_load"]

UNANSWERED = "no answer: replaced by a newer frame in the edge's one-frame slot, or lost"


async def run_zenoh_load(session: Any, robot: str, frames: Sequence[Frame], load: Load, *, run: str = "zenoh",
                         params: Mapping[str, str] | None = None, answer_timeout: float = 10.0,
                         t0: float | None = None, stop: Callable[[], bool] | None = None) -> list[Record]:
    """Publish ``frames`` under ``load`` on ``robot``'s frame key through ``session``; one record per frame.
    Times are counted from ``t0`` (``time.perf_counter()``; default: now), so that several robots driven
    at once share one clock; ``stop()``, if given, can end the load early (asked before each frame)."""
    if not frames:
        raise ValueError("no frames to send")
    p = dict(params or {})
    lam = float(p["lam"]) if "lam" in p else None
    loop = asyncio.get_running_loop()
    pending: dict[int, asyncio.Future[tuple[dict[str, Any], float]]] = {}
    records: dict[int, Record] = {}

    def deliver(seq: int, body: dict[str, Any], at: float) -> None:  # on the loop
        fut = pending.get(seq)
        if fut is not None and not fut.done():
            fut.set_result((body, at))

    def on_result(sample: Any) -> None:  # zenoh's thread
        at = time.perf_counter()
        try:
            body = json.loads(sample.payload.to_bytes())
            seq = int((body.get("frame") or {})["frame_id"])
        except (ValueError, KeyError, TypeError):
            return
        loop.call_soon_threadsafe(deliver, seq, body, at)

    sub = session.declare_subscriber(results_key(robot), on_result)
    pub = session.declare_publisher(frames_key(robot))
    # a frame put before the publisher knows of the edge's subscriber is dropped at the source: wait for the
    # subscriber (without one, the frames go out anyway and are counted unanswered)
    await asyncio.to_thread(wait_matched, pub, answer_timeout)
    start = time.perf_counter() if t0 is None else t0

    def send(seq: int, scheduled: float) -> asyncio.Future[tuple[dict[str, Any], float]]:
        f = frames[seq % len(frames)]
        fut: asyncio.Future[tuple[dict[str, Any], float]] = loop.create_future()
        pending[seq] = fut
        sent = time.perf_counter()
        records[seq] = Record(run, seq, f.index, scheduled, sent - start, math.nan, 0)
        header = FrameHeader(seq, time.time(), p.get("policy"), p.get("estimator"), lam)
        pub.put(f.data, attachment=header.encode())
        return fut

    def settle(seq: int, result: tuple[dict[str, Any], float] | None) -> None:
        rec = records[seq]
        if result is None:
            rec.error = UNANSWERED
            return
        body, at = result
        rec.latency_s = at - start - rec.sent_s
        if "error" in body:
            rec.status = int(body["error"].get("status", 500))
            rec.error = str(body["error"].get("message"))[:300]
        else:
            rec.status = 200
            parse_answer(rec, body)

    try:
        futures: list[tuple[int, asyncio.Future[tuple[dict[str, Any], float]]]] = []

        async def one(seq: int, scheduled: float) -> None:
            fut = send(seq, scheduled)
            futures.append((seq, fut))
            if load.mode == "closed":  # the next frame after the answer, or after the timeout if it was dropped
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(asyncio.shield(fut), answer_timeout)

        await drive(load, start, one, stop=stop)
        if futures:
            await asyncio.wait([f for _, f in futures], timeout=answer_timeout)
        for seq, fut in futures:
            settle(seq, fut.result() if fut.done() else None)
    finally:
        sub.undeclare()
        pub.undeclare()
    return [records[k] for k in sorted(records)]
