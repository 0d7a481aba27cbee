"""The cloud tier as a Ray Serve application: the same FastAPI app, replicated and autoscaled by Ray.

Each replica builds the app of :func:`cloud_server.app.create_app` from its own ``EDGECLOUD_CLOUD_*``
environment (the token, the batch bounds, ``THREADS``), so the API is the plain service's to the byte:
the bearer token, the error bodies, ``/readyz``, ``/metrics`` (per replica: Ray's proxy sends a scrape to
one of them; Ray exports its own ``ray_serve_*`` metrics for the deployment as a whole). Inside a replica
the batching stays ours (:class:`serving.batcher.DynamicBatcher`, the same one as the plain service), and
Ray places, restarts and autoscales the replicas on the ongoing requests.

Run it with ``edgecloud-cloud --engine ray`` (a local Ray cluster, started and stopped by the command), or
on an existing cluster with ``serve run cloud_server.ray_app:build_app replicas=2`` or with the config
file ``deploy/ray/serve.yaml`` (``serve deploy``; KubeRay's ``RayService`` embeds the same file).
"""

from __future__ import annotations

from typing import Any

from ray import serve
from ray.serve import Application

__all__ = ["DEPLOYMENT", "PIN_ENV", "app", "build_app", "deployment_options", "pin_to_cpu"]

#: the deployment's name (in Ray's dashboard, metrics and logs)
DEPLOYMENT = "CloudReplica"


#: set to 1 in a replica's environment: pin the replica to one CPU of its node (:func:`pin_to_cpu`)
PIN_ENV = "EDGECLOUD_CLOUD_PIN_CPU"


def pin_to_cpu(local_rank: int) -> int:
    """Pin every thread of this process to one CPU of those it may use, chosen by the replica's rank on its
    node (``local_rank`` modulo their count); returns the CPU. Ray's ``num_cpus`` only books CPUs for
    placement, it does not confine a replica: its decoding and inference threads spread over the node's
    cores, so on a small node one replica takes more than the one CPU it booked, as a Kubernetes pod with a
    CPU limit of 1 would not. Threads started later inherit the affinity."""
    import os

    cpus = sorted(os.sched_getaffinity(0))
    cpu = cpus[local_rank % len(cpus)]
    for tid in os.listdir("/proc/self/task"):
        try:
            os.sched_setaffinity(int(tid), {cpu})
        except OSError:  # a thread that just ended
            pass
    return cpu


def _build() -> Any:
    """The replica's ASGI app, built on the replica (Ray calls this in the replica's process)."""
    import logging
    import os

    from cloud_server.app import create_app
    from cloud_server.settings import CloudSettings

    if os.environ.get(PIN_ENV) == "1":
        rank = serve.get_replica_context().rank.local_rank
        logging.getLogger(__name__).info("replica of local rank %d pinned to CPU %d", rank, pin_to_cpu(rank))
    return create_app(CloudSettings())


def deployment_options(*, replicas: int | None = 1, min_replicas: int = 1, max_replicas: int = 4,
                       target_ongoing: float = 4.0, max_ongoing: int = 32, num_cpus: float = 1.0,
                       threads: int = 1, pin_cpus: bool = False) -> dict[str, Any]:
    """The deployment's options: a fixed number of ``replicas``, or (``replicas=None``) autoscaling between
    ``min_replicas`` and ``max_replicas`` on ``target_ongoing`` requests per replica. Each replica takes
    ``num_cpus`` of Ray's CPUs and runs torch on ``threads`` threads; with ``pin_cpus`` each replica is pinned
    to one CPU of its node (:func:`pin_to_cpu`), as a CPU limit would confine it."""
    if replicas is not None and replicas < 1:
        raise ValueError("replicas must be >= 1 (or None to autoscale)")
    if not 1 <= min_replicas <= max_replicas:
        raise ValueError("autoscaling needs 1 <= min_replicas <= max_replicas")
    env = {"EDGECLOUD_CLOUD_THREADS": str(threads)}
    if pin_cpus:
        env[PIN_ENV] = "1"
    opts: dict[str, Any] = {"name": DEPLOYMENT, "max_ongoing_requests": max_ongoing,
                            "ray_actor_options": {"num_cpus": num_cpus, "runtime_env": {"env_vars": env}},
                            "health_check_period_s": 2, "health_check_timeout_s": 10,
                            "graceful_shutdown_timeout_s": 10}
    if replicas is None:
        opts["autoscaling_config"] = {"min_replicas": min_replicas, "max_replicas": max_replicas,
                                      "target_ongoing_requests": target_ongoing,
                                      "upscale_delay_s": 2.0, "downscale_delay_s": 20.0,
                                      "metrics_interval_s": 0.5, "look_back_period_s": 2.0}
    else:
        opts["num_replicas"] = replicas
    return opts


def build_app(args: dict[str, str] | None = None, **overrides: Any) -> Application:
    """The application, for ``serve run cloud_server.ray_app:build_app replicas=2`` (``replicas=auto``
    autoscales between ``min_replicas`` and ``max_replicas``) or from Python with keyword options."""
    opts: dict[str, Any] = {}
    for k, v in (args or {}).items():
        if k == "replicas":
            opts[k] = None if v == "auto" else int(v)
        elif k in ("min_replicas", "max_replicas", "max_ongoing", "threads"):
            opts[k] = int(v)
        elif k in ("target_ongoing", "num_cpus"):
            opts[k] = float(v)
        elif k == "pin_cpus":
            opts[k] = v.lower() in ("1", "true", "yes")
        else:
            raise ValueError(f"unknown argument {k!r} (replicas, min_replicas, max_replicas, target_ongoing, "
                             "max_ongoing, num_cpus, threads, pin_cpus)")
    opts |= overrides
    return serve.deployment(serve.ingress(_build)(), **deployment_options(**opts)).bind()


#: the application with one replica and Ray's defaults, for ``serve run cloud_server.ray_app:app``
app = build_app()
