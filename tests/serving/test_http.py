"""The keep-alive race, reproduced on a server that closes a kept-alive connection as the next request
arrives on it (what an idle timeout firing at that moment does), and the rules that remove it."""

from __future__ import annotations

import asyncio
import socket

import httpx
import pytest

from serving.http import CLIENT_KEEPALIVE_EXPIRY_S, SERVER_KEEP_ALIVE_S, client_limits, post_retrying_stale


async def _read_request(reader: asyncio.StreamReader) -> bool:
    data = b""
    while b"\r\n\r\n" not in data:
        chunk = await reader.read(65536)
        if not chunk:
            return False
        data += chunk
    head, _, body = data.partition(b"\r\n\r\n")
    n = next(int(line.split(b":")[1]) for line in head.split(b"\r\n") if line.lower().startswith(b"content-length"))
    while len(body) < n:
        body += await reader.read(65536)
    return True


async def _closing_server() -> tuple[asyncio.Server, list[int]]:
    """Answers the first request of each connection with keep-alive; reads the second and closes unanswered."""
    answered: list[int] = []

    async def handler(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            if await _read_request(reader):
                writer.write(b"HTTP/1.1 200 OK\r\ncontent-type: application/json\r\ncontent-length: 2\r\n\r\n{}")
                await writer.drain()
                answered.append(1)
                await _read_request(reader)
        except asyncio.CancelledError:  # the server closing at the end of the test
            pass
        finally:
            writer.close()

    return await asyncio.start_server(handler, "127.0.0.1", 0), answered


def test_a_request_on_a_connection_closed_under_it_is_sent_again_and_answered():
    async def go() -> tuple[list[str], list[int]]:
        server, answered = await _closing_server()
        url = f"http://127.0.0.1:{server.sockets[0].getsockname()[1]}/v1/infer"
        plain: list[str] = []
        resent: list[int] = []
        async with httpx.AsyncClient(limits=client_limits(1)) as client:
            for _ in range(2):
                try:
                    await client.post(url, content=b"png")
                    plain.append("ok")
                except httpx.HTTPError as exc:
                    plain.append(type(exc).__name__)
            for _ in range(3):
                r, n = await post_retrying_stale(client, url, content=b"png")
                assert r.status_code == 200
                resent.append(n)
        server.close()
        await server.wait_closed()
        return plain, resent

    plain, resent = asyncio.run(go())
    assert plain == ["ok", "RemoteProtocolError"]  # the race, without the retry
    # the first goes on a new connection; every later one finds its pooled connection closing, and goes again
    assert resent == [0, 1, 1]


def test_other_errors_are_not_retried():
    async def go() -> None:
        async with httpx.AsyncClient() as client:
            await post_retrying_stale(client, "http://127.0.0.1:9/v1/infer", content=b"png")

    with pytest.raises(httpx.ConnectError):
        asyncio.run(go())


def test_servers_keep_connections_longer_than_clients_pool_them(monkeypatch):
    import uvicorn

    from edge_client.__main__ import main as edge_main

    assert CLIENT_KEEPALIVE_EXPIRY_S < SERVER_KEEP_ALIVE_S
    assert client_limits(4).keepalive_expiry == CLIENT_KEEPALIVE_EXPIRY_S
    seen: dict[str, object] = {}

    def run(self, sockets=None):  # what the server would serve, without serving it
        seen.update(loop=self.config.loop, http=self.config.http, port=self.config.port,
                    timeout_keep_alive=self.config.timeout_keep_alive, sockets=len(sockets or ()))
        self.started = True

    monkeypatch.setattr(uvicorn.Server, "run", run)
    monkeypatch.setenv("EDGECLOUD_EDGE_CLOUD_TOKEN", "t")
    monkeypatch.setattr("edge_client.app.create_app", lambda settings: object())
    with socket.socket() as s:  # a free port: the command binds it before serving
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    assert edge_main(["--port", str(port)]) == 0
    assert seen["timeout_keep_alive"] == SERVER_KEEP_ALIVE_S and seen["port"] == port and seen["sockets"] == 1
    assert (seen["loop"], seen["http"]) == ("uvloop", "httptools")  # uvicorn[standard]
    monkeypatch.setenv("EDGECLOUD_EDGE_HTTP_STACK", "asyncio")
    assert edge_main(["--port", str(port)]) == 0 and (seen["loop"], seen["http"]) == ("asyncio", "h11")
