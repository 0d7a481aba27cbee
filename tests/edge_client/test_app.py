from __future__ import annotations

import asyncio
import math
import time

import httpx
import pytest

from selector import CalibrationError
from tests.service_helpers import (
    calibration,
    cloud_app,
    edge_app,
    fast_tier_predictor,
    png,
    running,
    scored_calibration,
)

pytestmark = pytest.mark.anyio
PNG = {"content-type": "image/png"}


class FlakyCloud(httpx.AsyncBaseTransport):
    """A cloud that fails in a chosen way, or forwards to the real cloud app."""

    def __init__(self, real: httpx.AsyncBaseTransport) -> None:
        self.real = real
        self.mode = "ok"
        self.calls = 0

    async def handle_async_request(self, request: httpx.Request) -> httpx.Response:
        self.calls += 1
        if self.mode == "refused":
            raise httpx.ConnectError("connection refused", request=request)
        if self.mode == "timeout":
            raise httpx.ReadTimeout("read timed out", request=request)
        if self.mode == "500":
            return httpx.Response(500, json={"error": "boom"})
        if self.mode == "garbage":
            return httpx.Response(200, content=b"<html>not json</html>")
        return await self.real.handle_async_request(request)


async def test_edge_calls_the_real_cloud_when_the_policy_says_so():
    cloud = cloud_app()
    async with running(cloud):
        flaky = FlakyCloud(httpx.ASGITransport(app=cloud))
        async with running(edge_app(flaky)) as c:
            r = await c.post("/v1/infer?policy=slow", content=png(), headers=PNG)
            j = r.json()
            assert r.status_code == 200 and j["model"] == "slow" and j["slow"] is not None
            assert j["prediction"]["d_m"] == j["slow"]["d_m"] and j["fast"]["d_m"] != j["slow"]["d_m"]
            assert j["decision"]["policy"] == "slow" and j["latency_ms"]["cloud_ms"] > 0
            assert j["slow"]["server_timings"]["inference_ms"] > 0
            calls = flaky.calls
            r = await c.post("/v1/infer?policy=fast", content=png(), headers=PNG)
            j = r.json()
            assert j["model"] == "fast" and j["slow"] is None and flaky.calls == calls
            assert j["decision"]["c_slow"] > 0  # measured from the slow call


async def test_selector_compares_the_estimated_gap_with_lambda_times_measured_c_slow():
    cloud = cloud_app()
    async with running(cloud):
        async with running(edge_app(httpx.ASGITransport(app=cloud))) as c:
            await c.post("/v1/infer?policy=slow", content=png(), headers=PNG)  # a first measurement of c_slow
            lo = (await c.post("/v1/infer?lam=1e-9", content=png(), headers=PNG)).json()
            hi = (await c.post("/v1/infer?lam=1000", content=png(), headers=PNG)).json()
            for j, lam in ((lo, 1e-9), (hi, 1000.0)):
                d = j["decision"]
                assert d["policy"] == "selector:empirical" and d["estimator"] == "empirical"
                assert d["lam"] == lam and d["threshold"] == pytest.approx(lam * d["c_slow"])
            assert lo["model"] == "slow" and lo["decision"]["loss_gap"] > lo["decision"]["threshold"]
            assert hi["model"] == "fast" and hi["decision"]["loss_gap"] <= hi["decision"]["threshold"]
            dnn = (await c.post("/v1/infer?estimator=dnn_bound&lam=1e-9", content=png(), headers=PNG)).json()
            assert dnn["decision"]["estimator"] == "dnn_bound"


@pytest.mark.parametrize("mode, reason", [("refused", "refused"), ("timeout", "timeout"), ("500", "http_5xx"),
                                          ("garbage", "bad_body")])
async def test_cloud_failures_fall_back_to_the_fast_answer(mode, reason):
    cloud = cloud_app()
    async with running(cloud):
        flaky = FlakyCloud(httpx.ASGITransport(app=cloud))
        async with running(edge_app(flaky)) as c:
            flaky.mode = mode
            r = await c.post("/v1/infer?policy=slow", content=png(), headers=PNG)
            j = r.json()
            assert r.status_code == 200
            assert j["model"] == "fast" and j["degraded"] is True and j["slow"] is None
            assert j["degraded_reason"].startswith(f"cloud {reason}")
            assert j["prediction"] == {k: j["fast"][k] for k in ("d_m", "theta_deg", "normalized")}
            m = (await c.get("/metrics")).text
            assert f'edgecloud_edge_fallbacks_total{{reason="{reason}"}} 1.0' in m


async def test_c_slow_goes_infinite_while_unreachable_and_recovers_by_probing():
    cloud = cloud_app()
    async with running(cloud):
        flaky = FlakyCloud(httpx.ASGITransport(app=cloud))
        app = edge_app(flaky, probe_interval_s=0.05, cost_max_age_s=0.2, breaker_reset_s=0.1, breaker_failures=1)
        async with running(app) as c:
            ok = (await c.post("/v1/infer?lam=1e-9", content=png(), headers=PNG)).json()
            assert ok["model"] == "slow" and math.isfinite(ok["decision"]["c_slow"])
            flaky.mode = "refused"
            failed = (await c.post("/v1/infer?lam=1e-9", content=png(), headers=PNG)).json()
            assert failed["degraded"] is True
            tel = (await c.get("/v1/telemetry")).json()
            assert tel["c_slow_s"] is None and tel["c_slow"]["reachable"] is False
            cut = (await c.post("/v1/infer?lam=1e-9", content=png(), headers=PNG)).json()
            # unreachable: the selector stops offloading by itself, no degraded answer needed
            assert cut["model"] == "fast" and not cut["degraded"] and cut["decision"]["c_slow"] is None
            assert "unreachable" in cut["decision"]["reason"]
            flaky.mode = "ok"
            for _ in range(100):  # the prober brings c_slow back
                await asyncio.sleep(0.05)
                if (await c.get("/v1/telemetry")).json()["c_slow_s"] is not None:
                    break
            tel = (await c.get("/v1/telemetry")).json()
            assert tel["c_slow_s"] is not None and tel["probes_ok"] >= 1
            back = (await c.post("/v1/infer?lam=1e-9", content=png(), headers=PNG)).json()
            assert back["model"] == "slow"


async def test_circuit_opens_after_repeated_failures_and_stops_calling():
    cloud = cloud_app()
    async with running(cloud):
        flaky = FlakyCloud(httpx.ASGITransport(app=cloud))
        app = edge_app(flaky, breaker_failures=2, breaker_reset_s=60, probe_interval_s=60)
        async with running(app) as c:
            flaky.mode = "500"
            base = flaky.calls
            for _ in range(2):
                await c.post("/v1/infer?policy=slow", content=png(), headers=PNG)
            assert flaky.calls == base + 2
            # open circuit = unreachable tier: c_slow is infinite and even 'slow' keeps the fast answer
            j = (await c.post("/v1/infer?policy=slow", content=png(), headers=PNG)).json()
            assert j["model"] == "fast" and not j["degraded"] and "unreachable" in j["decision"]["reason"]
            assert flaky.calls == base + 2
            assert (await c.get("/readyz")).json()["cloud"] == "open"


async def test_the_selector_reads_the_fast_tiers_gap_score_and_says_so():
    cloud = cloud_app()
    cal = scored_calibration()
    async with running(cloud):
        async with running(edge_app(httpx.ASGITransport(app=cloud), fast=fast_tier_predictor(), cal=cal)) as c:
            await c.post("/v1/infer?policy=slow", content=png(), headers=PNG)
            j = (await c.post("/v1/infer?lam=1e-3", content=png(), headers=PNG)).json()
            d, s = j["decision"], j["fast"]["scores"]["gap_head"]
            assert d["score"] == "score:gap_head" and d["score_value"] == pytest.approx(s)
            assert d["loss_gap"] == pytest.approx(cal.table.estimate([0, 0], scores={"gap_head": s}))
            assert f"from score:gap_head = {s:.4g}" in d["reason"]
            ready = (await c.get("/readyz")).json()
            assert ready["model"] == "fast_tier_int8.pt@sha256:test0000test0000" and ready["quant_engine"] == "x86"
            # a target share instead of lambda: all or nothing at the ends, and recorded
            for share, model in ((1.0, "slow"), (0.0, "fast")):
                j = (await c.post(f"/v1/infer?target_share={share}", content=png(), headers=PNG)).json()
                assert j["model"] == model and j["decision"]["target_share"] == share
                assert j["decision"]["score_threshold"] == pytest.approx(cal.table.feature_at_share(share))
            assert (await c.post("/v1/infer?target_share=1.5", content=png(), headers=PNG)).status_code == 422


async def test_lr_bound_on_a_two_sided_calibration_is_a_422_not_a_wrong_bound():
    cloud = cloud_app()
    async with running(cloud):
        async with running(edge_app(httpx.ASGITransport(app=cloud))) as c:
            r = await c.post("/v1/infer?estimator=lr_bound", content=png(), headers=PNG)
            assert r.status_code == 422
            err = r.json()["error"]
            assert err["code"] == "invalid_parameter" and "lr_bound" in err["message"] and "dnn_bound" in err["message"]
            assert (await c.post("/v1/infer?estimator=dnn_bound", content=png(), headers=PNG)).status_code == 200
    # as the configured default it stops the edge at start instead
    with pytest.raises(CalibrationError, match="one-sided"):
        async with running(edge_app(httpx.MockTransport(lambda r: httpx.Response(503)), estimator="lr_bound")):
            pass


@pytest.mark.parametrize("fast, cal, match", [
    (None, "scored", "does not emit"),  # a table keyed on a score this fast model lacks
    ("tier", "other", "recalibrate"),  # a table fitted on another model's scores
])
async def test_the_edge_refuses_a_calibration_that_does_not_fit_its_fast_tier(fast, cal, match):
    c = scored_calibration() if cal == "scored" else scored_calibration(source="another-model@sha256:1")
    app = edge_app(httpx.MockTransport(lambda r: httpx.Response(503)), fast=fast_tier_predictor() if fast else None,
                   cal=c)
    with pytest.raises(CalibrationError, match=match):
        async with running(app):
            pass
    # and the same edge starts with a calibration that fits
    async with running(edge_app(httpx.MockTransport(lambda r: httpx.Response(503)), cal=calibration())):
        pass


@pytest.mark.parametrize("query, field", [("policy=bogus", "policy"), ("estimator=nope", "estimator"),
                                          ("lam=0", "lam"), ("lam=-1", "lam"), ("lam=abc", "lam"),
                                          ("lam=inf", "lam"), ("target_share=-0.1", "target_share")])
async def test_bad_overrides_get_a_422_with_a_json_body(query, field):
    cloud = cloud_app()
    async with running(cloud):
        async with running(edge_app(httpx.ASGITransport(app=cloud))) as c:
            r = await c.post(f"/v1/infer?{query}", content=png(), headers=PNG)
            assert r.status_code == 422
            err = r.json()["error"]
            assert err["code"] == "invalid_parameter" and field in err["message"]


async def test_bad_images_are_4xx_and_the_edge_keeps_serving():
    cloud = cloud_app()
    async with running(cloud):
        async with running(edge_app(httpx.ASGITransport(app=cloud), max_body_bytes=20_000)) as c:
            assert (await c.post("/v1/infer", content=b"junk", headers=PNG)).status_code == 422
            assert (await c.post("/v1/infer", content=b"x" * 30_000, headers=PNG)).status_code == 413
            assert (await c.post("/v1/infer", content=b"x", headers={"content-type": "text/csv"})).status_code == 415
            r = await c.post("/v1/infer", files={"file": ("a.jpg", png(fmt="JPEG"), "image/jpeg")})
            assert r.status_code == 200


async def test_healthz_answers_while_inferences_run():
    cloud = cloud_app()
    async with running(cloud):
        async with running(edge_app(httpx.ASGITransport(app=cloud))) as c:
            jobs = [asyncio.create_task(c.post("/v1/infer?policy=slow", content=png(), headers=PNG))
                    for _ in range(6)]
            await asyncio.sleep(0.01)
            r = await c.get("/healthz")
            pending = sum(not j.done() for j in jobs)
            assert r.status_code == 200 and pending > 0  # the loop was free while forward passes ran
            assert all(x.status_code == 200 for x in await asyncio.gather(*jobs))


async def test_past_max_in_flight_requests_get_a_503_with_retry_after_and_nothing_is_lost():
    cloud = cloud_app()
    async with running(cloud):
        app = edge_app(httpx.ASGITransport(app=cloud), max_in_flight=2, admission_wait_s=0)
        async with running(app) as c:
            fast = app.state.state["service"].fast
            fast._lock.acquire()  # hold the forward pass: the first two requests stay in flight
            try:
                held = [asyncio.create_task(c.post("/v1/infer?policy=fast", content=png(), headers=PNG))
                        for _ in range(2)]
                for _ in range(200):
                    if app.state.state["in_flight"] == 2:
                        break
                    await asyncio.sleep(0.01)
                r = await c.post("/v1/infer?policy=fast", content=png(), headers=PNG)
                assert r.status_code == 503 and r.headers["retry-after"] == "1"
                assert "connection" not in r.headers  # the server drops its unread body and keeps the link
                assert r.json()["error"]["code"] == "overloaded"
            finally:
                fast._lock.release()
            assert [x.status_code for x in await asyncio.gather(*held)] == [200, 200]  # the admitted ones finish
            assert app.state.state["in_flight"] == 0
            tel = (await c.get("/v1/telemetry")).json()["http"]
            assert tel == {"in_flight": 0, "waiting": 0, "rejected": 1, "unauthorized": 0, "max_in_flight": 2,
                           "max_waiting": 1024, "admission_wait_s": 0}
            assert "edgecloud_edge_rejected_total 1.0" in (await c.get("/metrics")).text
            assert (await c.post("/v1/infer?policy=fast", content=png(), headers=PNG)).status_code == 200


class HeldCloud(httpx.AsyncBaseTransport):
    """Forwards to the real cloud once ``release`` is set: calls pile up in flight meanwhile."""

    def __init__(self, real: httpx.AsyncBaseTransport) -> None:
        self.real = real
        self.release = asyncio.Event()
        self.release.set()
        self.waiting = 0

    async def handle_async_request(self, request: httpx.Request) -> httpx.Response:
        self.waiting += 1
        try:
            await self.release.wait()
        finally:
            self.waiting -= 1
        return await self.real.handle_async_request(request)


async def test_a_full_cloud_path_is_shed_to_the_fast_tier_and_c_slow_counts_the_calls_in_flight():
    cloud = cloud_app()
    async with running(cloud):
        held = HeldCloud(httpx.ASGITransport(app=cloud))
        app = edge_app(held, cloud_max_in_flight=2)
        async with running(app) as c:
            svc = app.state.state["service"]
            r = await c.post("/v1/infer?policy=slow", content=png(), headers=PNG)
            assert r.json()["model"] == "slow"
            idle = svc.c_slow()
            held.release.clear()
            calls = [asyncio.create_task(c.post("/v1/infer?policy=slow", content=png(), headers=PNG))
                     for _ in range(2)]
            for _ in range(300):
                if svc.cloud_in_flight == 2:
                    break
                await asyncio.sleep(0.01)
            assert svc.cloud_in_flight == 2
            # two calls in flight: a call made now shares the cloud with them (processor sharing)
            assert svc.c_slow() == pytest.approx(3 * idle)
            # the policy says slow, the cloud path is full: the fast tier answers, and the record says why
            r = await c.post("/v1/infer?policy=slow", content=png(), headers=PNG)
            j = r.json()
            assert r.status_code == 200 and j["model"] == "fast" and not j["degraded"]
            assert j["decision"]["model"] == "fast" and j["decision"]["reason"].startswith("shed: 2 cloud calls")
            held.release.set()
            assert [x.json()["model"] for x in await asyncio.gather(*calls)] == ["slow", "slow"]
            tel = (await c.get("/v1/telemetry")).json()
            assert tel["shed"] == 1 and tel["cloud_in_flight"] == 0
            # back to idle: the expected latency is the measured one again (the calls started with others
            # in flight raised the mean count a little: the measured ones already include that much sharing)
            assert svc.c_slow() <= svc.tracker.estimate(time.monotonic())


async def test_the_admission_gate_refuses_without_reading_the_request():
    from edge_client.app import AdmissionGate

    async def app(scope, receive, send):  # pragma: no cover - never reached when refusing
        raise AssertionError("the app ran")

    async def receive():
        raise AssertionError("the body was read")

    state = {"in_flight": 4, "rejected": 0}
    gate = AdmissionGate(app, state=state, limit=4, drain_limit=1000)  # no waiting: refused at once
    closes = []
    for headers in ([(b"content-length", b"1000")], [(b"content-length", b"1001")], [], [(b"content-length", b"x")]):
        sent: list[dict] = []

        async def send(message, sent=sent):
            sent.append(message)

        await gate({"type": "http", "path": "/v1/infer", "method": "POST", "headers": headers}, receive, send)
        assert sent[0]["status"] == 503 and (b"retry-after", b"1") in sent[0]["headers"]
        assert b'"overloaded"' in sent[1]["body"]
        closes.append((b"connection", b"close") in sent[0]["headers"])
    # a body the server can drop keeps the connection; a larger one, or one of unknown length, closes it
    assert closes == [False, True, True, True] and state == {"in_flight": 4, "waiting": 0, "rejected": 4}


def _gate_harness(**kw):
    """An admission gate in front of an app whose requests finish when told to, and a way to send requests."""
    from edge_client.app import AdmissionGate

    release: dict[int, asyncio.Event] = {}
    order: list[int] = []

    async def app(scope, receive, send):
        k = scope["k"]
        order.append(k)
        await release.setdefault(k, asyncio.Event()).wait()
        await send({"type": "http.response.start", "status": 200, "headers": []})
        await send({"type": "http.response.body", "body": b"ok"})

    state = {"in_flight": 0, "rejected": 0}
    gate = AdmissionGate(app, state=state, **kw)

    async def request(k):
        sent = []

        async def send(message):
            sent.append(message)

        scope = {"type": "http", "path": "/v1/infer", "method": "POST", "k": k,
                 "headers": [(b"content-length", b"10")]}
        await gate(scope, None, send)
        return sent[0]["status"]

    def finish(k):
        release.setdefault(k, asyncio.Event()).set()

    return gate, state, order, request, finish


async def _until(cond, timeout=5.0):
    for _ in range(int(timeout / 0.005)):
        if cond():
            return
        await asyncio.sleep(0.005)
    raise AssertionError("condition not reached")


async def test_requests_past_the_limit_wait_unread_for_a_slot_first_come_first_served():
    gate, state, order, request, finish = _gate_harness(limit=2, wait_s=5.0, max_waiting=2, drain_limit=100)
    tasks = {k: asyncio.create_task(request(k)) for k in (1, 2)}
    await _until(lambda: order == [1, 2])
    tasks |= {k: asyncio.create_task(request(k)) for k in (3, 4)}
    await _until(lambda: state["waiting"] == 2)
    assert await request(5) == 503  # the queue is full: refused at once
    finish(2)
    await _until(lambda: order == [1, 2, 3])  # the freed slot went to the oldest waiter
    assert state == {**state, "in_flight": 2, "waiting": 1, "rejected": 1}
    for k in (1, 3, 4):
        finish(k)
    assert [await tasks[k] for k in (1, 2, 3, 4)] == [200, 200, 200, 200]
    assert order == [1, 2, 3, 4] and state["in_flight"] == 0 and state["waiting"] == 0


async def test_a_request_that_waited_too_long_is_refused_and_a_cancelled_one_leaks_no_slot():
    gate, state, order, request, finish = _gate_harness(limit=1, wait_s=0.05, max_waiting=8, drain_limit=100)
    first = asyncio.create_task(request(1))
    await _until(lambda: order == [1])
    assert await request(2) == 503 and state["rejected"] == 1 and state["waiting"] == 0  # after 50 ms
    gate.wait_s = 5.0
    waiter = asyncio.create_task(request(3))
    await _until(lambda: state["waiting"] == 1)
    waiter.cancel()  # its client went away while it waited
    with pytest.raises(asyncio.CancelledError):
        await waiter
    assert state["waiting"] == 0 and state["in_flight"] == 1
    finish(1)
    assert await first == 200 and state["in_flight"] == 0
    finish(4)
    assert await request(4) == 200 and state == {**state, "in_flight": 0, "waiting": 0}


async def _read_response(reader: asyncio.StreamReader) -> tuple[int, dict[str, str], bytes]:
    head = await reader.readuntil(b"\r\n\r\n")
    lines = head.decode().split("\r\n")
    headers = dict(line.split(": ", 1) for line in lines[1:] if line)
    headers = {k.lower(): v for k, v in headers.items()}
    return int(lines[0].split()[1]), headers, await reader.readexactly(int(headers["content-length"]))


@pytest.mark.parametrize("http", ["httptools", "h11"])
async def test_refused_requests_bodies_are_dropped_by_the_server_and_the_connection_serves_the_next(http):
    """On a real server: two refused requests with 200 kB bodies, pipelined on one connection, get their 503s
    in order and the connection stays usable; a request declaring a body past the drain limit gets its 503 and
    the close."""
    import socket

    import uvicorn

    from edge_client.app import AdmissionGate

    async def app(scope, receive, send):  # pragma: no cover - the gate refuses everything here
        raise AssertionError("the app ran")

    gate = AdmissionGate(app, state={"in_flight": 1, "rejected": 0}, limit=1, drain_limit=300_000)
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    server = uvicorn.Server(uvicorn.Config(gate, http=http, lifespan="off", log_level="warning"))
    task = asyncio.create_task(server.serve(sockets=[sock]))
    try:
        while not server.started:
            await asyncio.sleep(0.01)
        reader, writer = await asyncio.open_connection("127.0.0.1", port)
        body = bytes(200_000)

        def request(n: int) -> bytes:
            return (f"POST /v1/infer HTTP/1.1\r\nhost: x\r\ncontent-type: image/png\r\n"
                    f"content-length: {n}\r\n\r\n").encode() + bytes(n)

        writer.write(request(len(body)) + request(len(body)))
        await writer.drain()
        for _ in range(2):
            status, headers, answer = await asyncio.wait_for(_read_response(reader), 10)
            assert status == 503 and "connection" not in headers and b"overloaded" in answer
        # past the drain limit: only the head is sent (the refusal's close would reset the link under an
        # unread body, the connection error that made this design)
        writer.write(request(400_000)[:-400_000])
        await writer.drain()
        status, headers, _ = await asyncio.wait_for(_read_response(reader), 10)
        assert status == 503 and headers["connection"] == "close"
        assert await asyncio.wait_for(reader.read(), 10) == b""  # and the server closed the link
        writer.close()
    finally:
        server.should_exit = True
        await task


@pytest.mark.parametrize("max_size", [1, 8])
async def test_concurrent_frames_share_the_fast_tiers_forward_passes(max_size):
    cloud = cloud_app()
    async with running(cloud):
        app = edge_app(httpx.ASGITransport(app=cloud), batch_max_size=max_size)
        async with running(app) as c:
            svc = app.state.state["service"]
            assert (await c.post("/v1/infer?policy=fast", content=png(), headers=PNG)).status_code == 200
            svc.fast._lock.acquire()  # hold the forward pass while five more frames arrive
            try:
                calls = [asyncio.create_task(c.post("/v1/infer?policy=fast", content=png(colour=(k, 0, 0)),
                                                    headers=PNG)) for k in range(5)]
                for _ in range(300):  # one is in the held forward pass, four wait for the next
                    if svc.batcher.depth >= 4:
                        break
                    await asyncio.sleep(0.01)
            finally:
                svc.fast._lock.release()
            answers = [r.json() for r in await asyncio.gather(*calls)]
            assert all(a["model"] == "fast" for a in answers)
            sizes = svc.batcher.last_batch_sizes
            assert sum(sizes) == 6
            assert max(sizes) == 1 if max_size == 1 else max(sizes) >= 3
            # one frame's answer does not depend on the others of its batch
            alone = (await c.post("/v1/infer?policy=fast", content=png(colour=(3, 0, 0)), headers=PNG)).json()
            assert alone["prediction"]["d_m"] == pytest.approx(answers[3]["prediction"]["d_m"], abs=1e-4)
