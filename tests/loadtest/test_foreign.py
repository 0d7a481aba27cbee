"""hey's CSV read into the benchmark's figures; and one real run against a tiny local server."""

from __future__ import annotations

import http.server
import threading

import pytest

from loadtest.foreign import hey_available, hey_step, parse_hey_csv

CSV = """response-time,DNS+dialup,DNS,Request-write,Response-delay,Response-read,status-code,offset
0.0100,0.0002,0.0000,0.0013,0.0021,0.0001,200,0.0000
0.0200,0.0003,0.0000,0.0001,0.0035,0.0000,200,0.0100
0.0010,0.0003,0.0000,0.0001,0.0005,0.0000,503,0.0200
0.0300,0.0003,0.0000,0.0001,0.0035,0.0000,200,0.0700
0.0300,0.0003,0.0000,0.0001,0.0035,0.0000,500,0.0500
"""


def test_hey_csv_gives_goodput_refusals_failures_and_latencies():
    r = parse_hey_csv(CSV, sent=6, wall_s=1.0)
    assert r["answered"] == 3 and r["refused"] == 1 and r["other_status"] == {"500": 1} and r["failed"] == 1
    assert r["seconds"] == pytest.approx(0.1)  # first start to last end
    assert r["goodput_rps"] == pytest.approx(30.0)
    assert r["latency_ms_p50"] == pytest.approx(20.0) and r["refusal_ms_p50"] == pytest.approx(1.0)


@pytest.mark.skipif(not hey_available(), reason="hey is not installed (apt-get install hey)")
def test_hey_step_counts_what_a_server_answered(tmp_path):
    class Handler(http.server.BaseHTTPRequestHandler):
        def do_POST(self):  # noqa: N802 - the http.server interface
            self.rfile.read(int(self.headers["content-length"]))
            code = 503 if self.path.endswith("refuse=1") else 200
            self.send_response(code)
            self.send_header("content-length", "2")
            self.end_headers()
            self.wfile.write(b"{}")

        def log_message(self, *args):
            pass

    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    body = tmp_path / "frame.png"
    body.write_bytes(b"\x89PNG" + b"x" * 1000)
    try:
        url = f"http://127.0.0.1:{server.server_address[1]}/v1/infer"
        ok = hey_step(url, body, content_type="image/png", requests=50, concurrency=4)
        refused = hey_step(url, body, content_type="image/png", requests=20, concurrency=2, params={"refuse": "1"})
    finally:
        server.shutdown()
    assert ok["sent"] == 48 and ok["answered"] == 48 and ok["failed"] == 0 and ok["goodput_rps"] > 0
    assert refused["refused"] == 20 and refused["answered"] == 0
