"""The TLS cost benchmark runs end to end on real sessions and services, and reports both sides."""

from __future__ import annotations

import shutil

import pytest

from loadtest.tls_cost import format_tls_cost, summarize

needs_openssl = pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl is not installed")


def test_summarize_gives_the_median_and_p90():
    s = summarize([1.0, 2.0, 3.0, 4.0, 100.0])
    assert s["n"] == 5 and s["p50_ms"] == 3.0 and 4.0 < s["p90_ms"] < 100.0
    with pytest.raises(ValueError):
        summarize([])


@needs_openssl
@pytest.mark.zenoh
def test_zenoh_round_trips_over_tcp_and_tls(tmp_path):
    from loadtest.tls_cost import zenoh_tls_cost

    res = zenoh_tls_cost(b"x" * 65_000, certs_dir=tmp_path / "certs", messages=12, block=4)
    c = res["round_trip"]
    assert c["off"]["n"] == c["on"]["n"] == 12 and c["off"]["p50_ms"] > 0 and c["on"]["p50_ms"] > 0
    assert "Zenoh frame round trip" in format_tls_cost({"zenoh": res})


@needs_openssl
@pytest.mark.model
def test_http_sides_answer_from_the_cloud_over_plain_and_tls(tmp_path):
    from loadtest.stream import generated_stream
    from loadtest.tls_cost import http_tls_cost

    res = http_tls_cost(generated_stream(1, seed=5).frames[0].data, logs=tmp_path, requests=4, block=2,
                        handshakes=2)
    for key in ("edge_to_cloud", "client_to_edge_to_cloud", "new_connection"):
        assert res[key]["off"]["n"] == res[key]["on"]["n"] > 0
    assert res["edge_to_cloud"]["on"]["p50_ms"] > 0
    text = format_tls_cost({"http": res})
    assert "edge -> cloud call" in text and "new connection" in text
