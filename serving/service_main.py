"""The command line of both services (``edgecloud-edge``, ``edgecloud-cloud``): settings from the
environment, ``--host`` and ``--port`` over them, logging, and uvicorn with the settings' keep-alive, HTTPS
(``tls_cert``, ``tls_key``) and, with ``admin_port``, a second listener for the admin surface
(:mod:`serving.admin`): one server, one event loop and one app on both sockets."""

from __future__ import annotations

import argparse
import logging
import socket
import sys
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

from pydantic import ValidationError

from serving.settings import ServiceSettings

if TYPE_CHECKING:
    import uvicorn

__all__ = ["serve", "uvicorn_server"]


def uvicorn_server(settings: ServiceSettings, app: Any) -> tuple[uvicorn.Server, list[socket.socket]]:
    """The uvicorn server of ``app`` under ``settings`` and its bound sockets (the main port, then the admin
    port if set); ``server.run(sockets=...)`` serves them."""
    import uvicorn

    standard = settings.http_stack == "standard"

    def config(host: str, port: int) -> uvicorn.Config:
        return uvicorn.Config(app, host=host, port=port, log_level=settings.log_level, access_log=False,
                              timeout_keep_alive=int(round(settings.keep_alive_s)),
                              loop="uvloop" if standard else "asyncio", http="httptools" if standard else "h11",
                              ssl_certfile=None if settings.tls_cert is None else str(settings.tls_cert),
                              ssl_keyfile=None if settings.tls_key is None else str(settings.tls_key))

    main = config(settings.host, settings.port)
    sockets = [main.bind_socket()]
    if settings.admin_port is not None:
        sockets.append(config(settings.admin_host or settings.host, settings.admin_port).bind_socket())
    return uvicorn.Server(main), sockets


def serve(prog: str, description: str, settings_cls: type[ServiceSettings], create_app: Callable[[Any], Any],
          argv: Sequence[str] | None = None, *,
          extra_args: Callable[[argparse.ArgumentParser], None] | None = None,
          runner: Callable[[Any, argparse.Namespace], int | None] | None = None) -> int:
    """Parse the command line, build the settings and serve. ``extra_args`` adds a service's own flags;
    ``runner(settings, args)`` may serve another way and return the exit status (``None``: uvicorn)."""
    prefix = str(settings_cls.model_config.get("env_prefix", ""))
    p = argparse.ArgumentParser(prog=prog, description=f"{description} Settings come from {prefix}* environment "
                                "variables; the flags override host and port.")
    p.add_argument("--host", help=f"bind address ({prefix}HOST)")
    p.add_argument("--port", type=int, help=f"port ({prefix}PORT)")
    if extra_args is not None:
        extra_args(p)
    args = p.parse_args(argv)
    overrides = {k: v for k, v in (("host", args.host), ("port", args.port)) if v is not None}
    try:
        settings = settings_cls(**overrides)
    except ValidationError as exc:
        print(f"{prog}: invalid settings:\n{exc}", file=sys.stderr)
        return 2
    logging.basicConfig(level=settings.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s %(message)s")
    if runner is not None:
        status = runner(settings, args)
        if status is not None:
            return status
    server, sockets = uvicorn_server(settings, create_app(settings))
    try:
        server.run(sockets=sockets)
    finally:
        for sock in sockets:
            sock.close()
    return 0 if server.started else 3  # uvicorn's STARTUP_FAILURE, as uvicorn.run exits
