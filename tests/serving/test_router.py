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


@pytest.mark.zenoh
def test_cfg_pairs_as_zenohd_takes_them_configure_a_tls_listener(tmp_path):
    """The compose file's router command: TLS given by ``--cfg`` paths (zenohd's flag), so that either image
    runs it. A client that trusts the site's CA talks through it; a plain tcp/ client cannot."""
    import zenoh

    from serving.certs import make_certs

    certs = make_certs(tmp_path, clients=(), servers=())
    port = _port()
    proc = subprocess.Popen([str(EXE), "--listen", f"tls/localhost:{port}", "--no-multicast-scouting",
                             "--cfg", f'transport/link/tls/listen_certificate:"{certs.router_cert}"',
                             "--cfg", f'transport/link/tls/listen_private_key:"{certs.router_key}"',
                             "--cfg", "transport/unicast/max_links:1"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        assert f"listening on tls/localhost:{port}; TLS" in line, line + (proc.stderr.read() if proc.stderr else "")
        tls = ZenohSettings("client", connect=(f"tls/localhost:{port}",), tls_root_ca=certs.ca)
        got = threading.Event()
        with zenoh.open(make_config(tls)) as a, zenoh.open(make_config(tls)) as b:
            sub = a.declare_subscriber("edgecloud/r1/frames", lambda s: got.set())
            deadline = time.monotonic() + 10
            while not got.is_set() and time.monotonic() < deadline:
                b.put("edgecloud/r1/frames", b"frame")
                got.wait(0.2)
            sub.undeclare()
        assert got.is_set()
        with pytest.raises(zenoh.ZError):  # a plain client of the tls listener
            zenoh.open(make_config(ZenohSettings("client", connect=(f"tcp/localhost:{port}",))))
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.communicate(timeout=20)


@pytest.mark.parametrize(("cfg", "message"), [
    ("transport/link/tls/listen_certificate", "is not KEY:VALUE"),
    ("transport/link/tls/listen_certificate:/certs/router.pem", "is not a JSON str"),
    ("transport/link/tls/enable_mtls:\"yes\"", "is not a JSON bool"),
    ("no/such/key:1", "--cfg no/such/key:1"),
])
def test_a_bad_cfg_pair_exits_2_with_its_reason(cfg, message):
    r = subprocess.run([str(EXE), "--listen", f"tcp/127.0.0.1:{_port()}", "--cfg", cfg], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 2 and message in r.stderr, r.stderr


def test_a_tls_listener_without_its_certificate_is_refused_before_it_opens():
    r = subprocess.run([str(EXE), "--listen", f"tls/127.0.0.1:{_port()}"], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2 and "--tls-cert" in r.stderr, r.stderr
