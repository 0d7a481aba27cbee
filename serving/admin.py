"""The admin surface of a service (``/metrics``, and the edge's telemetry and selector endpoints) on a port of
its own, the inference surface on the other.

With ``admin_port`` set, a service listens on two ports (one uvicorn server, two sockets: see
:mod:`serving.service_main`) and :class:`AdminSurface`, in front of the app, tells them apart by the local port
a request came in on: the admin paths answer on the admin port only, everything else on the main port only;
``/healthz`` and ``/readyz`` answer on both (probes may use either). So Prometheus scrapes an internal port
that the robots' network need not reach, as Kubernetes deployments usually expose metrics, and the inference
port can be published alone. Without ``admin_port`` every path answers on the one port, as before.

A path served on the other port answers 404 with the project's error body, as an unknown path does.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from typing import Any

from serving.errors import error_body

__all__ = ["OPEN_PATHS", "AdminSurface"]

#: Paths that answer on both ports.
OPEN_PATHS = ("/healthz", "/readyz")


def _matches(path: str, prefixes: Sequence[str]) -> bool:
    """``path`` is one of ``prefixes``, or under one that ends with ``/``."""
    return any(path == p or (p.endswith("/") and path.startswith(p)) for p in prefixes)


class AdminSurface:
    """Pure ASGI: route ``admin_paths`` to ``admin_port`` only, the rest (but :data:`OPEN_PATHS`) away from it."""

    def __init__(self, app: Any, *, admin_port: int, admin_paths: Sequence[str]) -> None:
        self.app, self.admin_port, self.admin_paths = app, admin_port, tuple(admin_paths)
        body = json.dumps(error_body(404, "not_found", "Not Found")).encode()
        self._start = {"type": "http.response.start", "status": 404,
                       "headers": [(b"content-type", b"application/json"),
                                   (b"content-length", str(len(body)).encode())]}
        self._body = {"type": "http.response.body", "body": body}

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        if scope["type"] == "http" and not _matches(scope["path"], OPEN_PATHS):
            server = scope.get("server") or (None, None)
            on_admin_port = server[1] == self.admin_port
            if on_admin_port != _matches(scope["path"], self.admin_paths):
                await send(self._start)
                await send(self._body)
                return
        await self.app(scope, receive, send)
