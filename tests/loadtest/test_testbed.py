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
