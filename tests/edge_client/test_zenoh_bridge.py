"""The Zenoh bridge with real sessions on loopback: results on the results key, newest frame kept."""

from __future__ import annotations

import asyncio
import json
import socket
import threading
import time

import httpx
import pytest
import zenoh

from edge_client.cloud import CloudClient
from edge_client.schema import EdgeResult
from edge_client.service import EdgeService
from edge_client.settings import EdgeSettings
from edge_client.zenoh_bridge import ZenohBridge
from serving.zenoh_util import FrameHeader, ZenohSettings, frames_key, make_config, results_key, telemetry_key
from tests.service_helpers import TOKEN, calibration, cloud_app, png, predictor

pytestmark = [pytest.mark.anyio, pytest.mark.zenoh]


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


async def _wait(cond, timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            raise TimeoutError("condition not met in time")
        await asyncio.sleep(0.01)


async def test_frames_in_results_out_and_the_newest_frame_wins():
    port = _port()
    settings = EdgeSettings(cloud_token=TOKEN, zenoh_enabled=True, zenoh_listen=[f"tcp/127.0.0.1:{port}"],
                            telemetry_period_s=0.2, policy="fast")
    cloud = cloud_app()
    async with cloud.router.lifespan_context(cloud):
        client = CloudClient("http://cloud", TOKEN, transport=httpx.ASGITransport(app=cloud))
        fast = predictor("fast")
        service = EdgeService(settings, fast, client, calibration())
        bridge = ZenohBridge(settings, service)
        await bridge.start()
        results: list[dict] = []
        telemetry: list[dict] = []
        lock = threading.Lock()

        def on_result(sample):  # zenoh thread
            with lock:
                results.append({"body": json.loads(sample.payload.to_bytes()),
                                "header": FrameHeader.decode(sample.attachment.to_bytes())})

        robot = await asyncio.to_thread(zenoh.open, make_config(ZenohSettings("peer", (f"tcp/127.0.0.1:{port}",))))
        try:
            sub = robot.declare_subscriber(results_key("r1"), on_result)
            tel = robot.declare_subscriber(telemetry_key("r1"),
                                           lambda s: telemetry.append(json.loads(s.payload.to_bytes())))
            pub = robot.declare_publisher(frames_key("r1"))
            await asyncio.sleep(0.5)  # subscriptions propagate
            fast._lock.acquire()  # hold the forward pass so that frames pile up
            try:
                pub.put(png(colour=(10, 10, 10)), attachment=FrameHeader(1, time.time()).encode())
                await _wait(lambda: "r1" in bridge._slots and bridge._slots["r1"].pending is None
                            and bridge._slots["r1"].received == 1)
                for k in (2, 3, 4):
                    pub.put(png(colour=(10 * k, 0, 0)), attachment=FrameHeader(k, time.time()).encode())
                await _wait(lambda: bridge._slots["r1"].received == 4)
            finally:
                fast._lock.release()
            await _wait(lambda: len(results) == 2)
            await asyncio.sleep(0.3)
            ids = [r["body"]["frame"]["frame_id"] for r in results]
            assert ids == [1, 4]  # 2 and 3 were replaced by newer frames
            assert [r["header"].frame_id for r in results] == [1, 4]
            body = results[-1]["body"]
            assert body["model"] == "fast" and body["frame"]["robot"] == "r1"
            assert body["frame"]["answered_ts"] >= body["frame"]["received_ts"] >= body["frame"]["capture_ts"] - 1
            assert bridge.telemetry()["r1"] == {"received": 4, "processed": 2, "dropped": 2, "errors": 0}
            await _wait(lambda: any(t["frames"]["dropped"] == 2 for t in telemetry))
            t = telemetry[-1]
            assert t["robot"] == "r1" and t["requests"] == 2 and "c_slow" in t and "latency_ms_p99" in t
            # a broken frame gets an error answer, and the worker lives on
            pub.put(b"not an image", attachment=FrameHeader(5, time.time()).encode())
            pub.put(png(), attachment=FrameHeader(6, time.time()).encode())
            await _wait(lambda: {r["body"]["frame"]["frame_id"] for r in results} >= {6})
            errs = [r["body"] for r in results if "error" in r["body"]]
            assert all(e["error"]["code"] == "invalid_image" for e in errs)
            # per-frame overrides in the header, validated like the HTTP query
            await service.probe()  # a measured c_slow (this service was never started), so slow can run
            pub.put(png(), attachment=FrameHeader(7, time.time(), policy="slow").encode())
            await _wait(lambda: {r["body"]["frame"]["frame_id"] for r in results} >= {7})
            seven = next(r["body"] for r in results if r["body"]["frame"]["frame_id"] == 7)
            assert seven["model"] == "slow" and seven["decision"]["policy"] == "slow"
            # the HTTP response model is the Zenoh answer's schema too
            assert set(seven) == set(EdgeResult.model_fields)
            answer = EdgeResult.model_validate(seven)
            assert answer.slow is not None and answer.prediction.d_m == answer.slow.d_m
            for k, bad in ((8, {"lam": -1.0}), (9, {"policy": "always"}), (10, {"estimator": "psychic"})):
                pub.put(png(), attachment=FrameHeader(k, time.time(), **bad).encode())
                await _wait(lambda k=k: {r["body"]["frame"]["frame_id"] for r in results} >= {k})
                body = next(r["body"] for r in results if r["body"]["frame"]["frame_id"] == k)
                assert body["error"]["code"] == "invalid_parameter" and body["error"]["status"] == 422, body
            sub.undeclare()
            tel.undeclare()
            pub.undeclare()
        finally:
            await asyncio.to_thread(robot.close)
            await bridge.stop()
            await client.aclose()


async def test_a_bad_frame_gets_the_same_error_over_zenoh_as_over_http():
    """One error mapping for both transports: oversized, wrong-type and corrupt payloads and bad overrides."""
    from tests.service_helpers import edge_app, running

    port = _port()
    limit = 4096
    settings = EdgeSettings(cloud_token=TOKEN, zenoh_enabled=True, zenoh_listen=[f"tcp/127.0.0.1:{port}"],
                            policy="fast", max_body_bytes=limit)
    cloud = cloud_app()
    gif = png(size=(8, 8), fmt="GIF")
    noisy = bytes(range(256)) * 64  # 16 kB: over the limit
    cases = {"oversized": (noisy, {}), "gif": (gif, {}), "corrupt": (b"\x89PNG not really", {}),
             "infinite lam": (png(size=(16, 16)), {"lam": float("inf")}),
             "unknown policy": (png(size=(16, 16)), {"policy": "always"})}
    async with cloud.router.lifespan_context(cloud):
        transport = httpx.ASGITransport(app=cloud)
        http: dict[str, tuple[int, str]] = {}
        async with running(edge_app(transport, policy="fast", max_body_bytes=limit)) as c:
            for name, (data, params) in cases.items():
                r = await c.post("/v1/infer", content=data, params={k: str(v) for k, v in params.items()},
                                 headers={"content-type": "image/png"})
                http[name] = (r.status_code, r.json()["error"]["code"])
        client = CloudClient("http://cloud", TOKEN, transport=transport)
        service = EdgeService(settings, predictor("fast"), client, calibration())
        bridge = ZenohBridge(settings, service)
        await bridge.start()
        results: dict[int, dict] = {}

        def on_result(sample):  # zenoh thread
            body = json.loads(sample.payload.to_bytes())
            results[body["frame"]["frame_id"]] = body

        robot = await asyncio.to_thread(zenoh.open, make_config(ZenohSettings("peer", (f"tcp/127.0.0.1:{port}",))))
        try:
            sub = robot.declare_subscriber(results_key("r2"), on_result)
            pub = robot.declare_publisher(frames_key("r2"))
            await asyncio.sleep(0.5)
            zen: dict[str, tuple[int, str]] = {}
            for k, (name, (data, params)) in enumerate(cases.items()):
                pub.put(data, attachment=FrameHeader(k, time.time(), **params).encode())
                await _wait(lambda k=k: k in results)
                zen[name] = (results[k]["error"]["status"], results[k]["error"]["code"])
            sub.undeclare()
            pub.undeclare()
        finally:
            await asyncio.to_thread(robot.close)
            await bridge.stop()
            await client.aclose()
    assert http == zen, (http, zen)
    assert http["oversized"] == (413, "payload_too_large")
    assert http["gif"] == (415, "unsupported_image_format")
    assert http["corrupt"] == (422, "invalid_image")
    assert http["infinite lam"] == http["unknown policy"] == (422, "invalid_parameter")


async def test_behind_a_secured_router_the_edge_answers_its_robots_and_no_forged_frame(tmp_path):
    """TLS, the site's users and the generated ACL, with the edge's settings from its environment's fields."""
    from tests.zenoh_helpers import PASSWORDS, certs_in, client, session, tls_endpoint, write_site

    certs = certs_in(tmp_path / "certs")  # skips without openssl
    dictionary, acl = write_site(tmp_path / "site")
    ep = tls_endpoint()
    router = ZenohSettings("router", listen=(ep,), tls_cert=certs.router_cert, tls_key=certs.router_key,
                           auth_dictionary=dictionary, acl=acl)
    settings = EdgeSettings(cloud_token=TOKEN, zenoh_enabled=True, zenoh_mode="client", zenoh_connect=[ep],
                            zenoh_tls_root_ca=certs.ca, zenoh_user="edge", zenoh_password=PASSWORDS["edge"],
                            telemetry_period_s=0.2, policy="fast")
    cloud = cloud_app()
    async with cloud.router.lifespan_context(cloud):
        client_ = CloudClient("http://cloud", TOKEN, transport=httpx.ASGITransport(app=cloud))
        service = EdgeService(settings, predictor("fast"), client_, calibration())
        with session(router):
            bridge = ZenohBridge(settings, service)
            await bridge.start()
            answers: dict[str, list[int]] = {"robot1": [], "robot2": []}
            telemetry: list[dict] = []
            try:
                with (session(client(ep, "robot1", tls_root_ca=certs.ca)) as r1,
                      session(client(ep, "robot2", tls_root_ca=certs.ca)) as r2):
                    for robot, s in (("robot1", r1), ("robot2", r2)):
                        s.declare_subscriber(results_key(robot), lambda smp, robot=robot: answers[robot].append(
                            json.loads(smp.payload.to_bytes())["frame"]["frame_id"]))
                    r1.declare_subscriber(telemetry_key("robot1"),
                                          lambda smp: telemetry.append(json.loads(smp.payload.to_bytes())))
                    frame = png()
                    deadline = time.monotonic() + 15
                    k = 0
                    while not answers["robot1"] and time.monotonic() < deadline:  # until the routes are in place
                        k += 1
                        r1.put(frames_key("robot1"), frame, attachment=FrameHeader(k, time.time()).encode())
                        await asyncio.sleep(0.3)
                    assert answers["robot1"], "robot1 got no answer through the secured router"
                    r1.put(frames_key("robot2"), frame, attachment=FrameHeader(999, time.time()).encode())
                    r1.put(frames_key("robot1"), frame, attachment=FrameHeader(1000, time.time()).encode())
                    await _wait(lambda: 1000 in answers["robot1"])
                    await _wait(lambda: len(telemetry) > 0)
                    # the forged frame, sent first on the same links, would have reached the edge before 1000
                    assert "robot2" not in bridge.telemetry() and answers["robot2"] == []
                    assert telemetry[-1]["robot"] == "robot1"
            finally:
                await bridge.stop()
                await client_.aclose()
