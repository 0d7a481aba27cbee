"""The cloud and the edge as real processes, talking HTTP to each other and Zenoh to a robot on loopback."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time

import httpx
import pytest
import zenoh

from serving.local import free_port, wait_ready
from serving.zenoh_util import FrameHeader, ZenohSettings, frames_key, make_config, results_key
from tests.service_helpers import png

pytestmark = [pytest.mark.zenoh, pytest.mark.model]


def _start(module: str, env: dict[str, str], log) -> subprocess.Popen[bytes]:
    return subprocess.Popen([sys.executable, "-m", module], env={**os.environ, **env}, stdout=log,
                            stderr=subprocess.STDOUT)


def _stop(proc: subprocess.Popen[bytes]) -> int:
    proc.send_signal(signal.SIGTERM)
    try:
        return proc.wait(timeout=30)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        raise AssertionError("the process did not exit within 30 s of SIGTERM") from None


def test_a_frame_over_zenoh_comes_back_on_the_results_key(tmp_path):
    cport, eport, zport = free_port(), free_port(), free_port()
    endpoint = f"tcp/127.0.0.1:{zport}"
    token = "system-test-token"
    cloud_env = {"EDGECLOUD_CLOUD_TOKEN": token, "EDGECLOUD_CLOUD_PORT": str(cport),
                 "EDGECLOUD_CLOUD_LOG_LEVEL": "info"}
    edge_env = {"EDGECLOUD_EDGE_CLOUD_URL": f"http://127.0.0.1:{cport}", "EDGECLOUD_EDGE_CLOUD_TOKEN": token,
                "EDGECLOUD_EDGE_PORT": str(eport), "EDGECLOUD_EDGE_ZENOH_ENABLED": "true",
                "EDGECLOUD_EDGE_ZENOH_LISTEN": json.dumps([endpoint]), "EDGECLOUD_EDGE_POLICY": "slow",
                "EDGECLOUD_EDGE_LOG_LEVEL": "info"}
    logs = [open(tmp_path / "cloud.log", "wb"), open(tmp_path / "edge.log", "wb")]  # noqa: SIM115
    cloud = _start("cloud_server", cloud_env, logs[0])
    edge = None
    try:
        wait_ready(f"http://127.0.0.1:{cport}/readyz", 120, cloud)  # the cloud first, as compose orders them
        edge = _start("edge_client", edge_env, logs[1])
        wait_ready(f"http://127.0.0.1:{eport}/readyz", 120, edge)
        deadline = time.monotonic() + 30  # the edge measures c_slow before it offloads anything
        while httpx.get(f"http://127.0.0.1:{eport}/v1/telemetry", timeout=5).json()["c_slow_s"] is None:
            assert time.monotonic() < deadline, "the edge never measured the cloud's latency"
            time.sleep(0.2)
        got: list[tuple[dict, FrameHeader | None]] = []
        arrived = threading.Event()

        def on_result(sample) -> None:
            got.append((json.loads(sample.payload.to_bytes()), FrameHeader.decode(sample.attachment.to_bytes())))
            arrived.set()

        with zenoh.open(make_config(ZenohSettings("peer", (endpoint,)))) as session:
            sub = session.declare_subscriber(results_key("robot7"), on_result)
            pub = session.declare_publisher(frames_key("robot7"))
            for attempt in range(20):  # until the subscription has reached the edge
                pub.put(png(), attachment=FrameHeader(attempt, time.time()).encode())
                if arrived.wait(3.0):
                    break
            assert got, "no result on the results key"
            body, header = got[0]
            assert body["model"] == "slow" and body["slow"] is not None and not body["degraded"]
            assert body["frame"]["robot"] == "robot7" and header is not None
            assert body["frame"]["frame_id"] == header.frame_id
            pub.undeclare()
            sub.undeclare()
        # the same edge over HTTP
        r = httpx.post(f"http://127.0.0.1:{eport}/v1/infer?policy=selector", content=png(),
                       headers={"content-type": "image/png"}, timeout=30)
        assert r.status_code == 200 and r.json()["decision"]["policy"] == "selector:empirical"
        tel = httpx.get(f"http://127.0.0.1:{eport}/v1/telemetry", timeout=10).json()
        assert tel["requests"] >= 2 and tel["zenoh"]["robot7"]["processed"] >= 1
    finally:
        codes = [_stop(edge) if edge is not None else 0, _stop(cloud)]
        for log in logs:
            log.close()
    # uvicorn shuts down gracefully on SIGTERM, then re-raises the signal: -SIGTERM is a clean exit
    edge_log, cloud_log = (tmp_path / "edge.log").read_text(), (tmp_path / "cloud.log").read_text()
    assert set(codes) <= {0, -signal.SIGTERM}, (codes, edge_log[-2000:])
    assert "edge stopped: cloud client closed, zenoh session closed" in edge_log, edge_log[-2000:]
    assert "cloud stopped: batcher drained" in cloud_log, cloud_log[-2000:]
    assert "Traceback" not in edge_log + cloud_log, (edge_log + cloud_log)[-3000:]


def test_the_demo_runs_the_whole_system_and_stops_it(tmp_path, capsys):
    from edge_client.demo import main

    out = tmp_path / "summary.json"
    rc = main(["--zenoh-frames", "5", "--http-frames", "4", "--fps", "5", "--policy", "slow",
               "--logs", str(tmp_path / "logs"), "--json", str(out)])
    assert rc == 0, capsys.readouterr().err
    s = json.loads(out.read_text())
    assert s["zenoh"]["frames_sent"] == 5 and s["zenoh"]["answered"] + s["zenoh"]["unanswered"] == 5
    assert s["http"]["frames_sent"] == 4 and s["http"]["answered"] == 4 and s["http"]["slow_share"] == 1.0
    assert s["http"]["mean_loss_vs_truth"] < 0.05  # slow on night frames: MSE 0.015 on average; a constant: ~0.5
    assert s["edge"]["requests"] >= 4 and s["edge"]["fallbacks"] == 0
    printed = capsys.readouterr().out
    assert "slow share" in printed and "measured c_slow" in printed
    logs = (tmp_path / "logs" / "edge.log").read_text() + (tmp_path / "logs" / "cloud.log").read_text()
    assert "Traceback" not in logs
