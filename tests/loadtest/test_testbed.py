"""The two-host testbed: set-up, shaping, link cuts, and a teardown that happens whatever ends the run."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest

from loadtest.testbed import Testbed as _Testbed
from loadtest.testbed import cleanup, leftovers, parse_rate, rates_in_order
from loadtest.testbed import testbed as make_testbed

root = pytest.mark.skipif(os.geteuid() != 0, reason="the testbed needs root (ip netns, veth, tc)")
pytestmark = [pytest.mark.netns]


def test_rates_parse_in_tc_syntax_and_sort_generous_first():
    assert parse_rate("2mbit") == 2e6 and parse_rate("500kbit") == 5e5 and parse_rate("1.5gbit") == 1.5e9
    assert rates_in_order(["1mbit", "100mbit", "500kbit"]) == ["100mbit", "1mbit", "500kbit"]
    with pytest.raises(ValueError, match="tc's syntax"):
        parse_rate("fast")


def _in_ns(ns: str, *cmd: str) -> str:
    return subprocess.run(["ip", "netns", "exec", ns, *cmd], capture_output=True, text=True, check=True).stdout


def _tcp_ok(ns: str, host: str, port: int) -> bool:
    code = f"import socket; s=socket.socket(); s.settimeout(1); s.connect(('{host}', {port})); print('ok')"
    p = subprocess.run(["ip", "netns", "exec", ns, sys.executable, "-c", code], capture_output=True, text=True)
    return p.stdout.strip() == "ok"


@root
def test_the_links_connect_the_hosts_and_shaping_and_cuts_apply():
    with make_testbed() as tb:
        assert set(leftovers(tb.n)["namespaces"]) == {tb.cloud_ns, tb.edge_ns}
        # something listening in the cloud namespace, reached from the edge over the wan
        server = subprocess.Popen(["ip", "netns", "exec", tb.cloud_ns, sys.executable, "-c", textwrap.dedent("""
            import socket
            s = socket.socket(); s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            s.bind(('0.0.0.0', 8001)); s.listen(8)
            while True:
                c, _ = s.accept(); c.close()
            """)])
        try:
            deadline = time.monotonic() + 10
            while not _tcp_ok(tb.edge_ns, tb.ip("wan", 1), 8001) and time.monotonic() < deadline:
                time.sleep(0.1)
            assert _tcp_ok(tb.edge_ns, tb.ip("wan", 1), 8001)
            tb.shape("2mbit")
            assert "tbf" in tb.qdisc() and "rate 2Mbit" in tb.qdisc()
            tb.shape("500kbit")
            assert "rate 500Kbit" in tb.qdisc()
            tb.shape(None)
            assert "tbf" not in tb.qdisc()
            tb.set_link(False)
            assert "state DOWN" in _in_ns(tb.edge_ns, "ip", "link", "show", tb.wan_edge)
            assert not _tcp_ok(tb.edge_ns, tb.ip("wan", 1), 8001)
            tb.set_link(True)
            deadline = time.monotonic() + 10
            while not _tcp_ok(tb.edge_ns, tb.ip("wan", 1), 8001) and time.monotonic() < deadline:
                time.sleep(0.1)
            assert _tcp_ok(tb.edge_ns, tb.ip("wan", 1), 8001)
        finally:
            server.kill()
            server.wait()
    assert leftovers(tb.n) == {"namespaces": [], "links": []}


@root
def test_an_exception_inside_still_tears_everything_down():
    n = None
    with pytest.raises(RuntimeError, match="boom"), make_testbed() as tb:
        n = tb.n
        assert leftovers(n)["namespaces"]
        raise RuntimeError("boom")
    assert n is not None and leftovers(n) == {"namespaces": [], "links": []}


SCRIPT = """
import sys, time
from loadtest.testbed import testbed
with testbed() as tb:
    print(tb.n, flush=True)
    if sys.argv[1] == "kill-self":
        import os, signal
        os.kill(os.getpid(), signal.SIGKILL)
    time.sleep(60)
"""


@root
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_sigterm_and_ctrl_c_tear_the_testbed_down(sig):
    # A job started in the background by a shell without job control inherits SIGINT ignored, and Python
    # then installs no KeyboardInterrupt handler: give the child the disposition of a terminal's foreground.
    p = subprocess.Popen([sys.executable, "-c", SCRIPT, "wait"], stdout=subprocess.PIPE, text=True,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        assert p.stdout is not None
        n = int(p.stdout.readline())
        assert leftovers(n)["namespaces"]
        p.send_signal(sig)
        p.wait(timeout=30)
        assert leftovers(n) == {"namespaces": [], "links": []}
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()


@root
def test_cleanup_removes_what_a_killed_run_left_behind():
    p = subprocess.Popen([sys.executable, "-c", SCRIPT, "kill-self"], stdout=subprocess.PIPE, text=True)
    assert p.stdout is not None
    n = int(p.stdout.readline())
    p.wait(timeout=30)
    assert p.returncode == -signal.SIGKILL
    assert leftovers(n)["namespaces"]  # SIGKILL cannot be caught: this is what cleanup is for
    removed = cleanup(n)
    assert set(removed["namespaces"]) == {f"ectb{n}-cloud", f"ectb{n}-edge"}
    _Testbed(n).down()  # waits for the kernel to finish deleting
    assert leftovers(n) == {"namespaces": [], "links": []}


@root
@pytest.mark.model
def test_the_services_run_in_their_namespaces_and_the_shaped_link_carries_the_cloud_calls(tmp_path):
    import httpx

    from loadtest.stream import generated_stream

    frame = generated_stream(1, seed=3).frames[0]
    with make_testbed() as tb:
        tb.start(logs=tmp_path, edge_env={"EDGECLOUD_EDGE_READ_TIMEOUT_S": "10"})
        tb.shape("4mbit")
        r = httpx.post(f"{tb.edge_url}/v1/infer?policy=slow", content=frame.data,
                       headers={"content-type": frame.content_type}, timeout=30)
        body = r.json()
        assert r.status_code == 200 and body["model"] == "slow", body
        # the frame had to cross a 4 Mbit/s link: that takes at least its serialization time
        assert body["latency_ms"]["cloud_ms"] >= 0.9 * 1e3 * len(frame.data) * 8 / 4e6
        tb.set_link(False)
        r = httpx.post(f"{tb.edge_url}/v1/infer?policy=slow", content=frame.data,
                       headers={"content-type": frame.content_type}, timeout=30)
        assert r.status_code == 200 and r.json()["model"] == "fast"  # the cloud is gone; the edge still answers
        procs = list(tb.procs)
    assert all(p.poll() is not None for p in procs)
    assert leftovers(tb.n) == {"namespaces": [], "links": []}


def _markers(frame: bytes, *secrets_: str) -> dict[str, bytes]:
    """What a plaintext edge-to-cloud call puts on the wire: the request line, the frame's bytes (its PNG
    signature and a run from its middle), the answer's JSON, the cloud's token in the Authorization header."""
    mid = len(frame) // 2
    found = {"request line": b"POST /v1/infer", "PNG signature": b"\x89PNG\r\n\x1a\n",
             "image bytes": frame[mid:mid + 48], "JSON answer": b'"model"', "Bearer": b"Bearer "}
    found.update({f"secret {i}": s.encode() for i, s in enumerate(secrets_)})
    return found


def _tls_records(pcap: bytes) -> int:
    """TLS application-data record headers (0x17 0x03 0x03) in a capture: the encrypted payload's frames."""
    return pcap.count(b"\x17\x03\x03")


@root
@pytest.mark.model
@pytest.mark.skipif(not __import__("shutil").which("tcpdump"), reason="needs tcpdump (apt-get install tcpdump)")
def test_with_tls_a_capture_of_the_wan_holds_no_image_token_or_json_and_a_foreign_cloud_is_refused(tmp_path):
    """The eavesdropper's view of the robot's radio link, plain then TLS. Plain HTTP is the control: the same
    capture finds every marker in it, so the test can see plaintext where there is some."""
    import httpx

    from loadtest.stream import generated_stream
    from serving.certs import make_certs

    frames = [f.data for f in generated_stream(3, seed=3).frames]
    ctype = {"content-type": "image/png"}

    def offload(tb: _Testbed, headers: dict[str, str]) -> list[dict]:
        with httpx.Client(verify=tb.verify, timeout=60) as c:
            out = [c.post(f"{tb.edge_url}/v1/infer", params={"policy": "slow"}, content=f,
                          headers={**ctype, **headers}) for f in frames]
        assert all(r.status_code == 200 for r in out), [r.text[:200] for r in out]
        return [r.json() for r in out]

    with make_testbed() as tb:
        token = tb.start(logs=tmp_path / "plain", log_level="debug")
        with tb.capture(tmp_path / "plain.pcap") as pcap:
            answers = offload(tb, {})
        assert all(a["model"] == "slow" for a in answers), [a["degraded_reason"] for a in answers]
        plain = pcap.read_bytes()
        for name, marker in _markers(frames[0], token).items():
            assert marker in plain, f"the plain-HTTP control capture lacks the {name}"

    with make_testbed() as tb:
        certs = make_certs(tmp_path / "certs", clients=(), servers=("edge", "cloud"), server_names=tb.addresses)
        robot = "robot1-" + __import__("secrets").token_urlsafe(18)
        tokens = tmp_path / "robot_tokens.txt"
        tokens.write_text(f"robot1:{robot}\n")
        tokens.chmod(0o600)
        token = tb.start(logs=tmp_path / "tls", certs=certs, log_level="debug",
                         edge_env={"EDGECLOUD_EDGE_ROBOT_TOKENS_FILE": str(tokens)})
        assert tb.cloud_wan_url.startswith("https://")
        with httpx.Client(verify=tb.verify, timeout=30) as c:
            r = c.post(f"{tb.edge_url}/v1/infer", content=frames[0], headers=ctype)
            assert r.status_code == 401 and r.json()["error"]["code"] == "unauthorized", r.text
        with tb.capture(tmp_path / "tls.pcap") as pcap:
            answers = offload(tb, {"authorization": f"Bearer {robot}"})
        assert all(a["model"] == "slow" and not a["degraded"] for a in answers), [a["degraded_reason"] for a in answers]
        sealed = pcap.read_bytes()
        # the frames did cross the wan, encrypted: at least a frame's worth of TLS records
        assert len(sealed) > sum(map(len, frames)) and _tls_records(sealed) >= len(frames), len(sealed)
        for name, marker in _markers(frames[0], token, robot).items():
            assert marker not in sealed, f"the TLS capture shows the {name} in plaintext"

        # a cloud whose certificate another CA signed (an impostor on the wan): the edge refuses it
        impostor = make_certs(tmp_path / "impostor", clients=(), servers=("cloud",), server_names=tb.addresses)
        tb.kill_cloud()
        tb.cloud_env.update({"EDGECLOUD_CLOUD_TLS_CERT": str(impostor.server_cert("cloud")),
                             "EDGECLOUD_CLOUD_TLS_KEY": str(impostor.server_key("cloud"))})
        from serving.http import ca_context
        from serving.local import wait_ready

        wait_ready(f"{tb.cloud_url}/readyz", 180, tb.start_cloud(), verify=ca_context(impostor.ca))
        with httpx.Client(verify=tb.verify, timeout=30) as c:  # until the edge's probe has met the impostor
            deadline = time.monotonic() + 120
            while (tel := c.get(f"{tb.edge_url}/v1/telemetry").json())["c_slow"]["last_failure"] != "tls":
                assert time.monotonic() < deadline, tel["c_slow"]
                time.sleep(0.5)
        refused = offload(tb, {"authorization": f"Bearer {robot}"})
        # every frame is answered by the fast tier: a call fails the handshake (degraded, reason tls), or the
        # edge's probe already did and the frame is decided locally, the record naming the failure
        assert all(a["model"] == "fast" and a["slow"] is None for a in refused), refused
        assert all(a["degraded_reason"].startswith("cloud tls: certificate verify failed") if a["degraded"]
                   else a["decision"]["reason"].endswith("the last cloud call failed: tls") for a in refused), \
            [(a["degraded_reason"], a["decision"]["reason"]) for a in refused]
        with httpx.Client(verify=tb.verify, timeout=30) as c:
            tel = c.get(f"{tb.edge_url}/v1/telemetry").json()
        assert tel["c_slow"]["last_failure"] == "tls", tel["c_slow"]
        assert tel["fallback_reasons"].get("tls", 0) == sum(a["degraded"] for a in refused), tel["fallback_reasons"]
    logs = "".join(p.read_text(errors="replace") for p in (tmp_path / "tls").glob("*.log"))
    assert "tls" in logs.lower() and token not in logs and robot not in logs
