"""``edgecloud-cloud --engine ray``: the cloud tier's replicas on a Ray cluster, until SIGINT or SIGTERM."""

from __future__ import annotations

import logging
import os
import signal
import threading
import time
from typing import Any

__all__ = ["APP_NAME", "HA_PROXY_ENV", "RayTLSError", "run_on_ray", "start_ray"]

log = logging.getLogger(__name__)

#: the Serve application's name
APP_NAME = "cloud"


#: the object store of a local cluster (Ray's floor is 75 MB; compose gives the container 1 GB of /dev/shm)
LOCAL_OBJECT_STORE_BYTES = 256 * 1024 * 1024


#: Ray Serve's HAProxy ingress (``RAY_SERVE_ENABLE_HA_PROXY``; the binary comes with ray[serve]) instead of
#: its Python proxy: HAProxy forwards each request to a replica's own HTTP port. Measured here (README):
#: the Python proxy capped the cloud at about 44 requests/s whatever the replicas, HAProxy let two pinned
#: replicas serve 1.7 times one.
HA_PROXY_ENV = "RAY_SERVE_ENABLE_HA_PROXY"


class RayTLSError(ValueError):
    """HTTPS asked of a Ray Serve ingress that cannot serve it."""


def start_ray(*, num_cpus: int | None = None, address: str | None = None, tls: bool = False) -> None:
    """Join the cluster at ``address``, or start a local one whose processes talk over loopback only. A local
    cluster's object store is kept small (``LOCAL_OBJECT_STORE_BYTES``): frames and answers travel in the
    requests, not as objects, and a container's /dev/shm is small. A local cluster uses Serve's HAProxy
    ingress unless ``RAY_SERVE_ENABLE_HA_PROXY`` is set (to 0 for the Python proxy); a cluster joined at
    ``address`` uses whatever its nodes were started with (``deploy/k8s`` sets it).

    ``tls``: the ingress must serve HTTPS. Ray 2.61's HAProxy ingress has no TLS (its configuration binds
    plain HTTP whatever the ssl options), so a local cluster then uses the Python proxy, which takes them;
    asking for HAProxy too, or joining a cluster (whose ingress is its nodes' choice), raises
    :class:`RayTLSError` rather than serving plain HTTP where HTTPS was asked for."""

    if tls and address:
        raise RayTLSError("HTTPS on a Ray cluster joined by address is its nodes' ingress, not this process's: "
                          "terminate TLS in front of it (deploy/k8s: the Service's TLS) or run a local cluster")
    if tls:
        if os.environ.get(HA_PROXY_ENV, "0") not in ("0", "", "false", "False"):
            raise RayTLSError(f"{HA_PROXY_ENV}={os.environ[HA_PROXY_ENV]}: Ray Serve's HAProxy ingress serves no "
                              "HTTPS; unset it to serve HTTPS through Serve's Python proxy")
        os.environ[HA_PROXY_ENV] = "0"
    elif not address:  # read by the Serve controller and proxies, processes that ray.init starts from here
        os.environ.setdefault(HA_PROXY_ENV, "1")
    import ray

    if address:
        ray.init(address=address, include_dashboard=False, log_to_driver=False)
    else:
        ray.init(num_cpus=num_cpus, include_dashboard=False, log_to_driver=False, _node_ip_address="127.0.0.1",
                 object_store_memory=LOCAL_OBJECT_STORE_BYTES)


def run_on_ray(settings: Any, *, replicas: int | None, min_replicas: int = 1, max_replicas: int = 4,
               target_ongoing: float = 4.0, threads: int = 1, num_cpus: int | None = None,
               address: str | None = None) -> int:
    """Serve the cloud app on ``settings.host:settings.port`` through Ray Serve's proxy, over HTTPS when
    ``settings.tls_cert`` is set (Serve's Python proxy; see :func:`start_ray`). The replicas read their
    settings from the ``EDGECLOUD_CLOUD_*`` environment (a local cluster inherits this process's; on an
    existing cluster, the nodes' own, as the Kubernetes manifests set them)."""
    import ray
    from ray import serve

    from cloud_server.ray_app import build_app

    t0 = time.perf_counter()
    tls = settings.tls_cert is not None
    start_ray(num_cpus=num_cpus, address=address, tls=tls)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):  # after ray.init, which installs handlers of its own
        signal.signal(sig, lambda *_: stop.set())
    try:
        http: dict[str, Any] = {"host": settings.host, "port": settings.port}
        if tls:
            http.update(ssl_certfile=str(settings.tls_cert), ssl_keyfile=str(settings.tls_key))
        serve.start(http_options=http)
        serve.run(build_app(replicas=replicas, min_replicas=min_replicas, max_replicas=max_replicas,
                            target_ongoing=target_ongoing, threads=threads),
                  name=APP_NAME, route_prefix="/")
        what = f"{replicas} replicas" if replicas is not None else f"{min_replicas}-{max_replicas} replicas (auto)"
        log.info("cloud on Ray Serve at %s://%s:%d (%s ingress), %s, ready in %.0f s", "https" if tls else "http",
                 settings.host, settings.port,
                 "HAProxy" if os.environ.get(HA_PROXY_ENV) == "1" else "its own", what, time.perf_counter() - t0)
        stop.wait()
        log.info("stopping: Serve drains its replicas")
    finally:
        serve.shutdown()
        ray.shutdown()
    return 0
