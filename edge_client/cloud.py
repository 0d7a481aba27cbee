"""The edge's client of the cloud tier: one long-lived ``httpx.AsyncClient``, explicit timeouts, typed errors.

Every failure becomes a :class:`CloudError` with a short ``reason`` (``refused``, ``tls``, ``timeout``,
``http_5xx``, ``http_4xx``, ``bad_body``, ``circuit_open``) that the edge puts in its degraded answer. ``tls``
is a TLS handshake that failed: a cloud certificate that the CA bundle (``verify``) did not sign, or a name that
it does not carry, or a cloud that does not speak TLS. Messages carry no header, so never the token.
"""

from __future__ import annotations

import ssl
import time
from dataclasses import dataclass
from typing import Any

import httpx

from serving.http import client_limits, post_retrying_stale

__all__ = ["CloudClient", "CloudError", "CloudPrediction"]


class CloudError(Exception):
    def __init__(self, reason: str, message: str) -> None:
        super().__init__(f"{reason}: {message}")
        self.reason = reason
        self.message = message


@dataclass(frozen=True, slots=True)
class CloudPrediction:
    d_m: float
    theta_deg: float
    normalized: tuple[float, float]
    server_timings: dict[str, Any]
    round_trip_s: float
    replica: str | None = None


def _tls_failure(exc: BaseException) -> str | None:
    """What the TLS layer said, if an ``ssl.SSLError`` caused ``exc``."""
    seen: BaseException | None = exc
    while seen is not None:
        if isinstance(seen, ssl.SSLCertVerificationError):
            return f"certificate verify failed: {seen.verify_message}"
        if isinstance(seen, ssl.SSLError):
            return seen.reason or type(seen).__name__
        seen = seen.__cause__ or seen.__context__
    text = str(exc)
    return text if "SSL" in text or "CERTIFICATE" in text else None


class CloudClient:
    """``POST {base_url}/v1/infer`` with the bearer token; the caller owns the lifetime (``aclose``).

    ``verify`` is httpx's: an ``ssl.SSLContext`` that trusts the site's CA (:func:`serving.http.ca_context`), or
    ``True`` (the system's CAs, or ``SSL_CERT_FILE``)."""

    def __init__(self, base_url: str, token: str, *, connect_timeout: float = 0.5, read_timeout: float = 2.0,
                 transport: httpx.AsyncBaseTransport | None = None, verify: ssl.SSLContext | bool = True) -> None:
        self._client = httpx.AsyncClient(
            base_url=base_url.rstrip("/"),
            headers={"Authorization": f"Bearer {token}"},
            timeout=httpx.Timeout(read_timeout, connect=connect_timeout),
            limits=client_limits(16, 8),
            transport=transport,
            verify=verify,
        )
        #: requests sent again after their pooled connection was closed under them (serving.http)
        self.resent = 0

    async def aclose(self) -> None:
        await self._client.aclose()

    async def infer(self, image: bytes, content_type: str = "image/png") -> CloudPrediction:
        t0 = time.perf_counter()
        try:
            r, resent = await post_retrying_stale(self._client, "/v1/infer", content=image,
                                                  headers={"content-type": content_type})
        except httpx.TimeoutException as exc:
            raise CloudError("timeout", type(exc).__name__) from None
        except httpx.ConnectError as exc:
            if (tls := _tls_failure(exc)) is not None:
                raise CloudError("tls", tls) from None
            raise CloudError("refused", str(exc) or "connection failed") from None
        except httpx.HTTPError as exc:
            raise CloudError("transport", f"{type(exc).__name__}: {exc}") from None
        self.resent += resent
        rtt = time.perf_counter() - t0
        if r.status_code >= 500:
            raise CloudError("http_5xx", f"cloud answered {r.status_code}")
        if r.status_code != 200:
            raise CloudError("http_4xx", f"cloud answered {r.status_code}: {r.text[:200]}")
        try:
            body = r.json()
            n = body["normalized"]
            return CloudPrediction(float(body["d_m"]), float(body["theta_deg"]), (float(n["d"]), float(n["theta"])),
                                   dict(body.get("timings") or {}), rtt,
                                   None if body.get("replica") is None else str(body["replica"]))
        except (ValueError, KeyError, TypeError) as exc:
            raise CloudError("bad_body", f"unreadable answer ({type(exc).__name__})") from None
