"""The load generator: its arrival process, its bounds, its concurrency, and what it records."""

from __future__ import annotations

import asyncio
import json
import time

import httpx
import numpy as np
import pytest

from loadtest.generator import Load, Record, drive, parse_answer, poisson_arrivals, run_load
from loadtest.stream import Frame

FRAMES = [Frame(k, b"\x89PNG fake %d" % k, "image/png", (0.1 * k, -0.1 * k), "afternoon") for k in range(5)]


def answer(model: str = "fast", c_slow: float | None = 0.02) -> dict:
    pred = {"d_m": 1.0, "theta_deg": 3.0, "normalized": {"d": 0.1, "theta": 0.1}}
    return {"model": model, "prediction": pred, "fast": pred, "slow": pred if model == "slow" else None,
            "degraded": False, "degraded_reason": None,
            "decision": {"policy": "selector:empirical", "model": model, "loss_gap": 3e-4, "threshold": 6e-6,
                         "c_slow": c_slow, "lam": 3e-4, "estimator": "empirical", "reason": "x"},
            "latency_ms": {"fast_ms": 4.0, "fast_inference_ms": 3.0, "decision_ms": 0.1,
                           "cloud_ms": 30.0 if model == "slow" else 0.0, "total_ms": 34.1 if model == "slow" else 4.1}}


class FakeEdge:
    """An async handler that answers after ``delay`` seconds and tracks requests in flight."""

    def __init__(self, delay: float = 0.0, fail_every: int = 0) -> None:
        self.delay, self.fail_every = delay, fail_every
        self.in_flight = self.max_in_flight = self.calls = 0
        self.params: list[dict] = []

    async def __call__(self, request: httpx.Request) -> httpx.Response:
        self.calls += 1
        n = self.calls
        self.params.append(dict(request.url.params))
        self.in_flight += 1
        self.max_in_flight = max(self.max_in_flight, self.in_flight)
        try:
            await asyncio.sleep(self.delay)
        finally:
            self.in_flight -= 1
        if self.fail_every and n % self.fail_every == 0:
            return httpx.Response(503, json={"error": "busy"})
        return httpx.Response(200, json=answer("slow" if n % 2 else "fast"))


def run(edge: FakeEdge, load: Load, **kw) -> list[Record]:
    async def go() -> list[Record]:
        async with httpx.AsyncClient(transport=httpx.MockTransport(edge), base_url="http://edge") as c:
            return await run_load("http://edge/v1/infer", FRAMES, load, client=c, **kw)
    return asyncio.run(go())


def test_poisson_arrivals_have_the_asked_rate_and_exponential_gaps():
    a = poisson_arrivals(50.0, count=20_000, seed=3)
    gaps = np.diff(np.r_[0.0, a])
    assert abs(len(a) / a[-1] - 50.0) < 1.5
    assert abs(gaps.mean() - 0.02) < 0.0006 and abs(gaps.std() - 0.02) < 0.001  # exponential: std == mean
    assert np.all(gaps > 0)
    np.testing.assert_array_equal(a, poisson_arrivals(50.0, count=20_000, seed=3))  # seeded
    assert not np.array_equal(a, poisson_arrivals(50.0, count=20_000, seed=4))


def test_poisson_arrivals_respect_count_and_duration():
    assert len(poisson_arrivals(100.0, count=7, seed=0)) == 7
    d = poisson_arrivals(100.0, duration=2.0, seed=0)
    assert d[-1] < 2.0 and 160 < len(d) < 240
    both = poisson_arrivals(100.0, count=10_000, duration=0.5, seed=0)
    assert both[-1] < 0.5 and len(both) < 100
    assert len(poisson_arrivals(1.0, count=50, duration=0.001, seed=0)) <= 1


@pytest.mark.parametrize("bad", [dict(mode="open"), dict(mode="open", rate=0.0, count=1),
                                 dict(mode="closed", concurrency=0, count=1), dict(mode="closed", concurrency=1),
                                 dict(mode="closed", concurrency=1, count=0), dict(mode="sideways", count=1)])
def test_bad_loads_are_refused(bad):
    with pytest.raises(ValueError):
        Load(**bad)


def test_open_loop_sends_on_schedule_regardless_of_answers():
    edge = FakeEdge(delay=0.2)  # answers far slower than the arrivals
    t = time.perf_counter()
    recs = run(edge, Load.open(100.0, count=40, seed=1))
    elapsed = time.perf_counter() - t
    assert len(recs) == 40 and all(r.ok for r in recs)
    assert edge.max_in_flight > 10  # open loop: it did not wait for answers
    sched = poisson_arrivals(100.0, count=40, seed=1)
    np.testing.assert_allclose([r.scheduled_s for r in recs], sched)
    lateness = np.array([r.sent_s - r.scheduled_s for r in recs])
    assert lateness.min() >= -1e-3 and np.median(lateness) < 0.05
    assert elapsed < sched[-1] + 0.2 + 1.0


def test_closed_loop_keeps_the_concurrency_and_the_count():
    edge = FakeEdge(delay=0.02)
    recs = run(edge, Load.closed(3, count=30))
    assert len(recs) == 30 and edge.calls == 30
    assert edge.max_in_flight == 3
    assert [r.seq for r in recs] == list(range(30))
    assert [r.frame for r in recs] == [k % len(FRAMES) for k in range(30)]  # the stream cycles


def test_a_duration_stops_the_run():
    edge = FakeEdge(delay=0.01)
    t = time.perf_counter()
    recs = run(edge, Load.closed(2, duration=0.5))
    assert time.perf_counter() - t < 1.5
    assert 20 < len(recs) < 120
    recs = run(FakeEdge(), Load.open(50.0, duration=0.4, seed=2))
    assert all(r.scheduled_s < 0.4 for r in recs)


@pytest.mark.parametrize("load", [Load.open(1000.0, count=500, seed=3), Load.closed(2, count=500)])
def test_a_stop_condition_ends_the_load_before_its_bound(load):
    started: list[int] = []

    async def one(seq: int, scheduled: float) -> None:
        started.append(seq)
        await asyncio.sleep(0)

    asyncio.run(drive(load, time.perf_counter(), one, stop=lambda: len(started) >= 7))
    # asked before every request: nothing starts once it holds (a closed-loop worker already past the
    # check when another request made it true may still start its own)
    assert 7 <= len(started) <= 8 and sorted(started) == list(range(len(started)))
    started.clear()
    asyncio.run(drive(load, time.perf_counter(), one, stop=lambda: False))
    assert len(started) == 500


def test_an_open_loop_behind_schedule_still_lets_its_calls_start_before_it_asks_stop():
    # every arrival is already due (a loop late by far more than the whole schedule): the stop condition
    # must still see the calls made before it, not a burst of calls that have not run yet
    started: list[int] = []

    async def one(seq: int, scheduled: float) -> None:
        started.append(seq)
        await asyncio.sleep(0)

    asyncio.run(drive(Load.open(1000.0, count=500, seed=3), time.perf_counter() - 3600.0, one,
                      stop=lambda: len(started) >= 7))
    assert started == list(range(7))


def test_failures_are_recorded_and_do_not_stop_the_run():
    edge = FakeEdge(fail_every=3)
    recs = run(edge, Load.closed(1, count=9), params={"policy": "selector", "lam": "0.01"})
    bad = [r for r in recs if not r.ok]
    assert len(recs) == 9 and len(bad) == 3
    assert all(r.status == 503 and "busy" in (r.error or "") for r in bad)
    assert edge.params[0] == {"policy": "selector", "lam": "0.01"}

    async def refuse(request: httpx.Request) -> httpx.Response:
        raise httpx.ConnectError("connection refused")

    recs = run(refuse, Load.closed(1, count=4))  # type: ignore[arg-type]
    assert len(recs) == 4 and all(r.status == 0 and "ConnectError" in (r.error or "") for r in recs)


def test_a_record_reads_the_edge_answer_and_round_trips_through_a_csv_row():
    r = Record("selector", 0, 2, 0.0, 0.0, 0.05, 200)
    parse_answer(r, json.loads(json.dumps(answer("slow", c_slow=0.031))))
    assert r.ok and r.model == "slow" and r.c_slow == 0.031 and r.y == (0.1, 0.1) and r.y_slow == (0.1, 0.1)
    assert r.edge_total_ms == 34.1 and r.cloud_ms == 30.0 and r.lam == 3e-4
    assert Record.from_row(r.to_row()) == r
    inf = Record("selector", 1, 0, 0.0, 0.0, 0.05, 200)
    parse_answer(inf, answer("fast", c_slow=None))  # the edge sends null for an infinite c_slow
    assert inf.c_slow is None


def test_the_headers_go_with_every_request_beside_the_content_type():
    seen: list[tuple[str | None, str | None]] = []

    def edge(request: httpx.Request) -> httpx.Response:
        seen.append((request.headers.get("authorization"), request.headers.get("content-type")))
        return httpx.Response(200, json=answer("fast"))

    async def go() -> list[Record]:
        async with httpx.AsyncClient(transport=httpx.MockTransport(edge)) as c:
            return await run_load("http://edge/v1/infer", FRAMES, Load.closed(1, count=3), client=c,
                                  headers={"authorization": "Bearer robot1-token"})

    assert all(r.ok for r in asyncio.run(go()))
    assert seen == [("Bearer robot1-token", f.content_type) for f in FRAMES[:3]]
