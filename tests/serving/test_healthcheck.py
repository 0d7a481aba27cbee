"""``python -m serving.healthcheck``: the containers' healthcheck."""

from __future__ import annotations

import http.server
import threading

import pytest

from serving.healthcheck import main


@pytest.fixture
def server():
    class Handler(http.server.BaseHTTPRequestHandler):
        def do_GET(self):  # noqa: N802 - the stdlib's name
            self.send_response(200 if self.path == "/readyz" else 503)
            self.end_headers()

        def log_message(self, *args):
            pass

    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    yield f"http://127.0.0.1:{srv.server_address[1]}"
    srv.shutdown()
    srv.server_close()


def test_ready_is_0_not_ready_or_unreachable_is_1(server, capsys):
    assert main([f"{server}/readyz"]) == 0
    assert main([f"{server}/other"]) == 1
    assert main(["http://127.0.0.1:1/readyz"]) == 1  # nothing listens on port 1
    assert main([]) == 2 and "usage" in capsys.readouterr().err


def test_the_service_mode_reads_the_port_of_its_settings(server, monkeypatch):
    port = server.rsplit(":", 1)[1]
    monkeypatch.delenv("EDGECLOUD_EDGE_TLS_CERT", raising=False)
    monkeypatch.setenv("EDGECLOUD_EDGE_PORT", port)
    assert main(["--service", "edge"]) == 0
    monkeypatch.setenv("EDGECLOUD_EDGE_PORT", "1")
    assert main(["--service", "edge"]) == 1
