"""``edgecloud-zenoh-router``: the zenoh library's router in a process of its own, as the router image runs it."""

from __future__ import annotations

import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from serving.zenoh_util import ZenohSettings, make_config

EXE = Path(sys.executable).parent / "edgecloud-zenoh-router"


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _client(endpoint: str):
    import zenoh

    return zenoh.open(make_config(ZenohSettings("client", connect=(endpoint,))))


def test_two_clients_talk_through_the_router_and_it_stops_on_sigterm():
    endpoint = f"tcp/127.0.0.1:{_port()}"
    proc = subprocess.Popen([str(EXE), "--listen", endpoint, "--no-multicast-scouting"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()  # printed once the router listens
        assert "listening on " + endpoint in line, line + proc.stderr.read() if proc.stderr else ""
        got: list[bytes] = []
        seen = threading.Event()
        with _client(endpoint) as sub_session, _client(endpoint) as pub_session:
            sub = sub_session.declare_subscriber("edgecloud/r1/frames",
                                                 lambda s: (got.append(s.payload.to_bytes()), seen.set()))
            deadline = time.monotonic() + 10
            while not seen.is_set() and time.monotonic() < deadline:  # until the route is in place
                pub_session.put("edgecloud/r1/frames", b"frame")
                seen.wait(0.2)
            sub.undeclare()
        assert got and got[0] == b"frame"
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=20)
        assert proc.returncode == 0, err
        assert "zenoh router stopped" in out
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


@pytest.mark.parametrize("argv", [["--listen", "7447"], ["--connect", "localhost"]])
def test_an_endpoint_without_a_protocol_exits_2(argv):
    r = subprocess.run([str(EXE), *argv], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "is not an endpoint" in r.stderr


def test_a_port_in_use_is_a_clear_error():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        r = subprocess.run([str(EXE), "--listen", f"tcp/127.0.0.1:{s.getsockname()[1]}"], capture_output=True,
                           text=True, timeout=60)
    assert r.returncode == 1 and "cannot open the router" in r.stderr
