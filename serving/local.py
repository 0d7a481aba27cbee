"""The cloud and the edge as local processes: what the demo, the load tests and the testbed start.

Each service runs as ``python -m cloud_server`` / ``python -m edge_client`` (uvicorn inside), configured only
through its environment, exactly as in the containers. (The two-host testbed of :mod:`loadtest.testbed`
starts them inside network namespaces itself.)

    with local_deployment(logs="runs/x", edge_env={"EDGECLOUD_EDGE_POLICY": "slow"}) as dep:
        httpx.post(f"{dep.edge_url}/v1/infer", content=png, headers={"content-type": "image/png"})

With ``certs`` (what :func:`serving.certs.make_certs` made) both serve HTTPS with their ``cloud-https`` and
``edge-https`` certificates and the edge checks the cloud's against the CA; clients pass ``verify=dep.verify``.
With ``robot_token`` the edge takes only that robot's token (``dep.robot_headers``).
"""

from __future__ import annotations

import contextlib
import os
import secrets
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from serving.certs import SiteCerts

__all__ = ["Deployment", "free_port", "https_env", "local_deployment", "service", "stop_process", "wait_ready"]


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free a moment ago (the usual race applies; fine for tests and demos)."""
    with socket.socket() as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def wait_ready(url: str, timeout: float, proc: subprocess.Popen[bytes] | None = None, *,
               verify: Any = True) -> None:
    """Poll ``url`` until it answers 200; fail early if ``proc`` exits. ``verify`` is httpx's (an
    ``ssl.SSLContext`` for an HTTPS service of the site's CA: :func:`serving.http.ca_context`)."""
    import httpx

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc is not None and proc.poll() is not None:
            raise RuntimeError(f"{url}: the process exited with code {proc.returncode}")
        with contextlib.suppress(httpx.HTTPError):
            if httpx.get(url, timeout=1.0, verify=verify).status_code == 200:
                return
        time.sleep(0.2)
    raise TimeoutError(f"{url} not ready after {timeout:.0f} s")


def stop_process(proc: subprocess.Popen[bytes], timeout: float = 15.0) -> int:
    """SIGTERM, then SIGKILL after ``timeout``. uvicorn re-raises SIGTERM after a graceful stop, so a clean
    exit is 0 or ``-SIGTERM``."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return int(proc.returncode)


@contextlib.contextmanager
def service(module: str, env: Mapping[str, str], log_path: str | Path) -> Iterator[subprocess.Popen[bytes]]:
    """A service as a child process, its output in ``log_path``; stopped when the block ends."""
    log = open(log_path, "wb")  # noqa: SIM115 - closed below, after the child
    proc = subprocess.Popen([sys.executable, "-m", module], env={**os.environ, **env}, stdout=log,
                            stderr=subprocess.STDOUT)
    try:
        yield proc
    finally:
        stop_process(proc)
        log.close()


@dataclass(frozen=True)
class Deployment:
    cloud_url: str
    edge_url: str
    token: str
    logs: Path
    cloud: subprocess.Popen[bytes]
    edge: subprocess.Popen[bytes]
    #: the CA of both services' HTTPS certificates (None: plain HTTP)
    ca: Path | None = None
    #: the one robot token the edge takes (None: the edge is open)
    robot_token: str | None = None

    @property
    def verify(self) -> Any:
        """httpx's ``verify`` for clients of this deployment."""
        from serving.http import ca_context

        return ca_context(self.ca)

    @property
    def robot_headers(self) -> dict[str, str]:
        """The edge's ``Authorization`` header, if it needs one."""
        return {} if self.robot_token is None else {"authorization": f"Bearer {self.robot_token}"}


def https_env(certs: SiteCerts | None) -> tuple[dict[str, str], dict[str, str]]:
    """The cloud's and the edge's settings that serve both over HTTPS with the site's ``cloud-https`` and
    ``edge-https`` certificates, the edge verifying the cloud against the site's CA (empty without ``certs``)."""
    if certs is None:
        return {}, {}
    return ({"EDGECLOUD_CLOUD_TLS_CERT": str(certs.server_cert("cloud")),
             "EDGECLOUD_CLOUD_TLS_KEY": str(certs.server_key("cloud"))},
            {"EDGECLOUD_EDGE_TLS_CERT": str(certs.server_cert("edge")),
             "EDGECLOUD_EDGE_TLS_KEY": str(certs.server_key("edge")), "EDGECLOUD_EDGE_CLOUD_CA": str(certs.ca)})


@contextlib.contextmanager
def local_deployment(
    *,
    logs: str | Path,
    edge_env: Mapping[str, str] | None = None,
    cloud_env: Mapping[str, str] | None = None,
    zenoh_connect: Sequence[str] = (),
    cloud_host: str = "127.0.0.1",
    edge_host: str = "127.0.0.1",
    startup_timeout: float = 180.0,
    log_level: str = "warning",
    certs: SiteCerts | None = None,
    robot_token: bool = False,
) -> Iterator[Deployment]:
    """Start the cloud, then the edge pointed at it (a fresh random token), and wait until both are ready.

    ``zenoh_connect`` (endpoints of a router) turns Zenoh on for both. ``certs`` serves both over HTTPS (their
    certificates must name ``cloud_host`` and ``edge_host``: make_certs' name 127.0.0.1 and localhost).
    ``robot_token`` gives the edge one robot (``robot1``, a fresh random token in a file of ``logs``). Extra
    ``*_env`` entries override the defaults set here (ports, URL, token, certificates, log level).
    """
    logs = Path(logs)
    logs.mkdir(parents=True, exist_ok=True)
    token = secrets.token_urlsafe(24)
    cport, eport = free_port(), free_port()
    scheme = "http" if certs is None else "https"
    cloud_url, edge_url = f"{scheme}://{cloud_host}:{cport}", f"{scheme}://{edge_host}:{eport}"
    cloud_sec, edge_sec = https_env(certs)
    robot = None
    if robot_token:
        robot = secrets.token_urlsafe(24)
        tokens = logs / "robot_tokens.txt"
        fd = os.open(tokens, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as fh:
            fh.write(f"robot1:{robot}\n")
        edge_sec["EDGECLOUD_EDGE_ROBOT_TOKENS_FILE"] = str(tokens)
    zenoh: dict[str, str] = {}
    if zenoh_connect:
        import json

        zenoh = {"ZENOH_ENABLED": "true", "ZENOH_CONNECT": json.dumps(list(zenoh_connect))}
    cenv = {"EDGECLOUD_CLOUD_TOKEN": token, "EDGECLOUD_CLOUD_HOST": cloud_host, "EDGECLOUD_CLOUD_PORT": str(cport),
            "EDGECLOUD_CLOUD_LOG_LEVEL": log_level, **{f"EDGECLOUD_CLOUD_{k}": v for k, v in zenoh.items()},
            **cloud_sec, **(cloud_env or {})}
    eenv = {"EDGECLOUD_EDGE_CLOUD_URL": cloud_url, "EDGECLOUD_EDGE_CLOUD_TOKEN": token,
            "EDGECLOUD_EDGE_HOST": edge_host, "EDGECLOUD_EDGE_PORT": str(eport), "EDGECLOUD_EDGE_LOG_LEVEL": log_level,
            **{f"EDGECLOUD_EDGE_{k}": v for k, v in zenoh.items()}, **edge_sec, **(edge_env or {})}
    from serving.http import ca_context

    verify = ca_context(None if certs is None else certs.ca)
    with service("cloud_server", cenv, logs / "cloud.log") as cloud:
        wait_ready(f"{cloud_url}/readyz", startup_timeout, cloud, verify=verify)
        with service("edge_client", eenv, logs / "edge.log") as edge:
            wait_ready(f"{edge_url}/readyz", startup_timeout, edge, verify=verify)
            yield Deployment(cloud_url, edge_url, token, logs, cloud, edge, None if certs is None else certs.ca,
                             robot)
