"""HTTP keep-alive rules of every link, and the retry of a request that a closing connection never carried.

A pooled HTTP/1.1 connection that the server closes for idleness at the moment a client sends on it loses
that request: the client sees ``RemoteProtocolError`` ("server disconnected without sending a response") or
a ``ReadError``/``WriteError`` (reset by peer), although the server never read it. Both ends defaulted to
5 s (uvicorn's ``timeout_keep_alive``, httpx's ``keepalive_expiry``), which makes that race a matter of
milliseconds on any link idle for about 5 s. The rules here remove it:

* the services keep idle connections for :data:`SERVER_KEEP_ALIVE_S` (``keep_alive_s`` in their settings);
* our clients drop idle pooled connections after :data:`CLIENT_KEEPALIVE_EXPIRY_S`, well before;
* and a request that failed with one of :data:`STALE_CONNECTION_ERRORS` is sent once more on a new
  connection (:func:`post_retrying_stale`): ``POST /v1/infer`` is idempotent (an inference, no state), so a
  request that did reach the server is only computed twice.
"""

from __future__ import annotations

import os
import ssl
from typing import Any

import httpx

__all__ = ["CLIENT_KEEPALIVE_EXPIRY_S", "SERVER_KEEP_ALIVE_S", "STALE_CONNECTION_ERRORS", "ca_context",
           "client_limits", "post_retrying_stale"]

SERVER_KEEP_ALIVE_S = 75.0
CLIENT_KEEPALIVE_EXPIRY_S = 30.0
STALE_CONNECTION_ERRORS: tuple[type[Exception], ...] = (httpx.RemoteProtocolError, httpx.ReadError,
                                                        httpx.WriteError)


def ca_context(ca: str | os.PathLike[str] | None) -> ssl.SSLContext | bool:
    """httpx's ``verify`` for a client of our HTTPS services: a context that trusts the CA bundle ``ca`` (PEM; it
    checks the server's name too), or ``True`` (the system's CAs, or ``SSL_CERT_FILE``) when ``ca`` is None."""
    return True if ca is None else ssl.create_default_context(cafile=os.fspath(ca))


def client_limits(max_connections: int, max_keepalive: int | None = None) -> httpx.Limits:
    """Pool limits with the keep-alive expiry of these rules."""
    return httpx.Limits(max_connections=max_connections,
                        max_keepalive_connections=max_connections if max_keepalive is None else max_keepalive,
                        keepalive_expiry=CLIENT_KEEPALIVE_EXPIRY_S)


async def post_retrying_stale(client: httpx.AsyncClient, url: str, *, retries: int = 1,
                              **kwargs: Any) -> tuple[httpx.Response, int]:
    """``client.post(url, **kwargs)``, sent again (at most ``retries`` times) after an error of a connection
    that the server closed; returns the response and how many times it was resent. Other errors propagate."""
    for attempt in range(retries + 1):
        try:
            return await client.post(url, **kwargs), attempt
        except STALE_CONNECTION_ERRORS:
            if attempt == retries:
                raise
    raise AssertionError("unreachable")
