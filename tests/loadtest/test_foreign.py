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


def test_the_capacity_report_takes_medians_over_rounds_and_finds_the_knee_and_8x():
    from loadtest.throughput import capacity_summary, format_capacity

    def step(policy, c, goodput, rnd=0):
        return {"round": rnd, "policy": {"policy": policy}, "concurrency": c, "goodput_rps": goodput,
                "answered": 100, "refused": 0, "other_status": {}, "failed": 0, "latency_ms_p50": 10.0,
                "latency_ms_p99": 20.0, "refusal_ms_p50": None, "edge_rss_mb": 900.0}

    soak = {"requests": 1000, "concurrency": 64, "policy": {"policy": "fast"}, "rss_mb_before": 900.0,
            "rss_mb_after": 905.0, "answered": 990, "refused": 10, "failed": 0, "seconds": 10.0,
            "goodput_rps": 180.0, "latency_ms_p50": 300.0, "latency_ms_p99": 500.0}
    # now: 4 connections reach 190 of the best median 200 (95%); 32 = 8 x 4 keeps 170 (median of 3 rounds)
    now = [step("fast", 4, g, r) for r, g in enumerate((190.0, 150.0, 195.0))]
    now += [step("fast", 8, g, r) for r, g in enumerate((200.0, 201.0, 100.0))]
    now += [step("fast", 32, g, r) for r, g in enumerate((170.0, 300.0, 160.0))]
    now += [step("fast", 64, g, r) for r, g in enumerate((150.0, 150.0, 150.0))]
    before = [step("fast", 4, 90.0), step("fast", 8, 80.0), step("fast", 64, 60.0)]
    sm = capacity_summary(now)["fast"]
    assert sm["median_goodput"] == {4: 190.0, 8: 200.0, 32: 170.0, 64: 150.0}
    assert sm["capacity"] == 200.0 and sm["capacity_at"] == 8 and sm["knee"] == 4
    assert sm["at_8x"] == 170.0 / 200.0 and sm["top"] == 64 and sm["at_top"] == 0.75
    assert capacity_summary(before)["fast"]["at_8x"] is None  # 32 connections were not measured
    res = {"frame_bytes": 119_000, "requests_per_step": 100, "rounds": 3,
           "raw_pipeline_per_s": {"1": 150.0, "8": 170.0},
           "configs": {"before": {"steps": before, "soak": None}, "now": {"steps": now, "soak": soak}}}
    text = format_capacity(res)
    assert ("now fast: capacity 200.0/s (at 8 connections; reached, within 95%, at 4); at 8x (32 connections) "
            "170.0/s = 85% of capacity; at 64 connections 75%; vs the raw pipeline at batch 8: 118%") in text
    assert "before fast: capacity 90.0/s (at 4 connections; reached, within 95%, at 4); at 8x (32 connections) " \
           "not measured" in text
    assert ("now fast: median goodput by connections {4: 190 [150-195] (10 / 20 ms); 8: 200 [100-201] (10 / 20 ms); "
            "32: 170 [160-300] (10 / 20 ms); 64: 150 [150-150] (10 / 20 ms)}") in text
    assert "now fast: soak at 64 connections 180.0/s = 90% of capacity" in text
    assert "fast: capacity now / before = 2.22" in text
    assert "RSS 900 -> 905 MB; answered 990, 503 10, failed 0; goodput 180.0/s over 10 s" in text


def test_a_variant_is_a_name_and_service_settings_and_anything_else_is_refused():
    from loadtest.throughput import parse_variant

    assert parse_variant("t2:EDGECLOUD_EDGE_THREADS=2,EDGECLOUD_CLOUD_THREADS=1") == (
        "t2", {"EDGECLOUD_EDGE_THREADS": "2", "EDGECLOUD_CLOUD_THREADS": "1"})
    for bad in ("t2", ":EDGECLOUD_EDGE_THREADS=2", "t2:", "t2:PATH=/tmp", "t2:EDGECLOUD_EDGE_THREADS"):
        with pytest.raises(ValueError, match="--variant"):
            parse_variant(bad)
