"""The load generator: frames to the edge's REST endpoint, open loop or closed loop, one record per request.

* **Open loop** (``Load.open(rate)``): Poisson arrivals at ``rate`` requests per second, independent of how
  fast the edge answers (exponential gaps from a seeded generator, so two runs offer the same schedule).
  This is how cameras behave; when the edge falls behind, latency grows and the report shows it.
* **Closed loop** (``Load.closed(concurrency)``): ``concurrency`` clients, each sending its next frame when
  its last answer arrived. This finds throughput.

Both stop by themselves at ``count`` requests or ``duration`` seconds, whichever comes first (requests in
flight at the deadline are awaited, bounded by the client's timeout). Frame ``k`` of the run is frame
``k % len(frames)`` of the stream. A request that fails (transport error or non-200) is recorded, never
retried, and never stops the run.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Callable, Coroutine, Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from loadtest.stream import Frame
from serving.http import client_limits, post_retrying_stale

__all__ = ["Load", "Record", "drive", "poisson_arrivals", "run_load", "write_records_csv"]


@dataclass(frozen=True)
class Load:
    mode: Literal["open", "closed"]
    rate: float | None = None
    concurrency: int | None = None
    count: int | None = None
    duration: float | None = None
    seed: int = 0

    def __post_init__(self) -> None:
        if self.mode == "open":
            if self.rate is None or not (self.rate > 0 and math.isfinite(self.rate)):
                raise ValueError("an open-loop load needs a finite rate > 0")
        elif self.mode == "closed":
            if self.concurrency is None or self.concurrency < 1:
                raise ValueError("a closed-loop load needs a concurrency >= 1")
        else:
            raise ValueError(f"mode must be 'open' or 'closed', not {self.mode!r}")
        if self.count is None and self.duration is None:
            raise ValueError("bound the load by a count, a duration or both")
        if self.count is not None and self.count < 1:
            raise ValueError("count must be >= 1")
        if self.duration is not None and not self.duration > 0:
            raise ValueError("duration must be > 0")

    @classmethod
    def open(cls, rate: float, *, count: int | None = None, duration: float | None = None, seed: int = 0) -> Load:
        return cls("open", rate=rate, count=count, duration=duration, seed=seed)

    @classmethod
    def closed(cls, concurrency: int, *, count: int | None = None, duration: float | None = None) -> Load:
        return cls("closed", concurrency=concurrency, count=count, duration=duration)

    def describe(self) -> dict[str, Any]:
        return {k: v for k, v in asdict(self).items() if v is not None}


def poisson_arrivals(rate: float, *, count: int | None = None, duration: float | None = None,
                     seed: int = 0) -> NDArray[np.float64]:
    """Arrival offsets (seconds from the start) of a Poisson process: the first ``count`` of them, or those
    before ``duration``, or the first ``count`` before ``duration``.

    >>> a = poisson_arrivals(100.0, count=20_000, seed=1)
    >>> bool(abs(len(a) / a[-1] - 100.0) < 3.0)
    True
    """
    if not rate > 0:
        raise ValueError("rate must be > 0")
    if count is None and duration is None:
        raise ValueError("bound the arrivals by a count, a duration or both")
    rng = np.random.default_rng(seed)
    if count is not None:
        t = np.cumsum(rng.exponential(1.0 / rate, size=count))
        return t[t < duration] if duration is not None else t
    assert duration is not None
    chunks, last = [], 0.0
    while last < duration:  # draw in chunks until past the deadline
        c = last + np.cumsum(rng.exponential(1.0 / rate, size=max(16, int(rate * duration * 1.2) + 16)))
        chunks.append(c)
        last = float(c[-1])
    t = np.concatenate(chunks)
    return t[t < duration]


@dataclass
class Record:
    """What one request did, as the client saw it and as the edge reported it."""

    run: str
    seq: int
    frame: int
    scheduled_s: float
    sent_s: float
    latency_s: float
    status: int  # HTTP status; 0 when no response arrived
    error: str | None = None
    model: str | None = None
    degraded: bool = False
    degraded_reason: str | None = None
    policy: str | None = None
    c_slow: float | None = None  # the edge's measured c_slow at decision time (None: infinite)
    loss_gap: float | None = None  # the selector's estimate
    threshold: float | None = None
    lam: float | None = None
    reason: str | None = None  # the decision's reason (e.g. the slow tier unreachable)
    y: tuple[float, float] | None = None  # the answer, normalized
    y_fast: tuple[float, float] | None = None
    y_slow: tuple[float, float] | None = None  # the cloud's answer, when it was called and answered
    edge_total_ms: float | None = None
    fast_ms: float | None = None
    cloud_ms: float | None = None
    resent: int = 0  # sent again after the pooled connection closed under it (serving.http)
    edge: str | None = None  # the edge that answered (Zenoh frames of a fleet)
    replica: str | None = None  # the cloud replica that answered, when the cloud was called

    @property
    def ok(self) -> bool:
        return self.status == 200 and self.y is not None

    def to_row(self) -> dict[str, Any]:
        row = asdict(self)
        for k in ("y", "y_fast", "y_slow"):
            v = row.pop(k)
            row[f"{k}_d"], row[f"{k}_theta"] = (None, None) if v is None else v
        return row

    @classmethod
    def from_row(cls, row: Mapping[str, Any]) -> Record:
        r = dict(row)
        for k in ("y", "y_fast", "y_slow"):
            d, t = r.pop(f"{k}_d", None), r.pop(f"{k}_theta", None)
            r[k] = None if d is None or t is None else (float(d), float(t))
        return cls(**r)


def write_records_csv(path: str | Path, records: Iterable[Record]) -> None:
    """One row per record (:meth:`Record.to_row`), the columns of the first row."""
    import csv

    rows = [r.to_row() for r in records]
    with Path(path).open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]) if rows else ["run"])
        w.writeheader()
        w.writerows(rows)


def _norm(p: Mapping[str, Any] | None) -> tuple[float, float] | None:
    if not p:
        return None
    n = p.get("normalized", p)
    return float(n["d"]), float(n["theta"])


def parse_answer(rec: Record, body: Mapping[str, Any]) -> None:
    """Fill ``rec`` from the edge's JSON answer."""
    dec = body.get("decision") or {}
    lat = body.get("latency_ms") or {}
    rec.model = body.get("model")
    rec.degraded = bool(body.get("degraded"))
    rec.degraded_reason = body.get("degraded_reason")
    rec.policy = dec.get("policy")
    c = dec.get("c_slow")
    rec.c_slow = float(c) if c is not None and math.isfinite(float(c)) else None
    rec.loss_gap = None if dec.get("loss_gap") is None else float(dec["loss_gap"])
    rec.threshold = None if dec.get("threshold") is None else float(dec["threshold"])
    rec.lam = None if dec.get("lam") is None else float(dec["lam"])
    rec.reason = dec.get("reason")
    rec.y = _norm(body.get("prediction"))
    rec.y_fast = _norm(body.get("fast"))
    rec.y_slow = _norm(body.get("slow"))
    rec.edge_total_ms = lat.get("total_ms")
    rec.fast_ms = lat.get("fast_ms")
    rec.cloud_ms = lat.get("cloud_ms")
    rec.edge = (body.get("frame") or {}).get("edge")
    rec.replica = (body.get("slow") or {}).get("replica")


@dataclass
class _Run:
    run: str
    url: str
    frames: Sequence[Frame]
    params: Mapping[str, str]
    headers: Mapping[str, str] = field(default_factory=dict)
    records: list[Record] = field(default_factory=list)
    t0: float = 0.0

    async def one(self, client: Any, seq: int, scheduled: float) -> Record:
        f = self.frames[seq % len(self.frames)]
        sent = time.perf_counter() - self.t0
        rec = Record(self.run, seq, f.index, scheduled, sent, 0.0, 0)
        t = time.perf_counter()
        try:
            r, rec.resent = await post_retrying_stale(client, self.url, content=f.data, params=self.params,
                                                      headers={"content-type": f.content_type, **self.headers})
            rec.latency_s = time.perf_counter() - t
            rec.status = r.status_code
            if r.status_code == 200:
                parse_answer(rec, r.json())
            else:
                rec.error = r.text[:300]
        except Exception as exc:  # noqa: BLE001 - every failure is a record, none stops the run
            rec.latency_s = time.perf_counter() - t
            rec.error = f"{type(exc).__name__}: {exc}"[:300]
        self.records.append(rec)
        return rec


async def drive(load: Load, t0: float, one: Callable[[int, float], Coroutine[Any, Any, None]], *,
                stop: Callable[[], bool] | None = None) -> None:
    """Call ``one(seq, scheduled_s)`` for every request of ``load``, times counted from ``t0``: open loop
    starts each call as a task at its Poisson arrival time and waits for all; closed loop runs
    ``concurrency`` workers that each await their call before taking the next ``seq``, until the count or
    the duration is reached, or until ``stop()`` (asked before each request) says so. Both transports (HTTP
    here, Zenoh in :mod:`loadtest.zenoh_load`) use it."""
    def stopped() -> bool:
        return stop is not None and stop()

    if load.mode == "open":
        assert load.rate is not None
        arrivals = poisson_arrivals(load.rate, count=load.count, duration=load.duration, seed=load.seed)
        tasks: list[asyncio.Task[None]] = []
        for seq, at in enumerate(arrivals.tolist()):
            # always yield, even when behind schedule: the calls already started run up to their first await
            # before the next one is made, so stop() sees them (and a late loop does not starve them)
            await asyncio.sleep(max(0.0, at - (time.perf_counter() - t0)))
            if stopped():
                break
            tasks.append(asyncio.create_task(one(seq, at)))
        await asyncio.gather(*tasks)
        return
    assert load.concurrency is not None
    counter = iter(range(load.count if load.count is not None else 2**62))
    deadline = math.inf if load.duration is None else t0 + load.duration

    async def worker() -> None:
        for seq in counter:
            now = time.perf_counter()
            if now >= deadline or stopped():
                return
            await one(seq, now - t0)

    await asyncio.gather(*(worker() for _ in range(load.concurrency)))


async def run_load(
    url: str,
    frames: Sequence[Frame],
    load: Load,
    *,
    run: str = "run",
    params: Mapping[str, str] | None = None,
    client: Any = None,
    timeout: float = 30.0,
    on_done: Callable[[Record], None] | None = None,
    origin: float | None = None,
    headers: Mapping[str, str] | None = None,
) -> list[Record]:
    """Drive ``url`` (the edge's ``/v1/infer``) with ``frames`` under ``load``; records in sequence order.

    ``params`` are the query string (``policy``, ``estimator``, ``lam``). ``client`` is an
    ``httpx.AsyncClient`` (one is made, and closed, if not given). ``on_done`` is called per record (a
    progress bar). ``origin`` is the ``time.perf_counter()`` value the records' times count from (default:
    the start of the run). ``headers`` go with every request (a robot's ``Authorization``).
    """
    import httpx

    if not frames:
        raise ValueError("no frames to send")
    own = client is None
    if own:
        conns = load.concurrency if load.mode == "closed" and load.concurrency is not None else 512
        client = httpx.AsyncClient(timeout=httpx.Timeout(timeout, connect=min(5.0, timeout)),
                                   limits=client_limits(conns))
    state = _Run(run, url, frames, dict(params or {}), dict(headers or {}))

    async def one(seq: int, scheduled: float) -> None:
        rec = await state.one(client, seq, scheduled)
        if on_done is not None:
            on_done(rec)

    try:
        state.t0 = t0 = time.perf_counter() if origin is None else origin
        await drive(load, t0, one)
    finally:
        if own:
            await client.aclose()
    return sorted(state.records, key=lambda r: r.seq)
