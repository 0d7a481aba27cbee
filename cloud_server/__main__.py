"""``edgecloud-cloud`` / ``python -m cloud_server``: run the cloud service with uvicorn, or on Ray Serve.

``--engine ray`` starts a local Ray cluster (``--num-cpus``; or joins one at ``--ray-address``) and runs the
same app as a Ray Serve application (:mod:`cloud_server.ray_app`) on ``--host``/``--port``, with
``--replicas N`` or ``--replicas auto`` (autoscaling between ``--min-replicas`` and ``--max-replicas``). It
needs the ``ray`` extra (``pip install 'edgecloud[ray]'``).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from typing import Any


def _replicas(v: str) -> int | None:
    if v == "auto":
        return None
    try:
        n = int(v)
    except ValueError:
        raise argparse.ArgumentTypeError(f"a number of replicas or 'auto', not {v!r}") from None
    if n < 1:
        raise argparse.ArgumentTypeError("at least 1 replica")
    return n


def _engine_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("engine")
    g.add_argument("--engine", choices=("uvicorn", "ray"), default="uvicorn",
                   help="uvicorn: one process (the default); ray: replicas on Ray Serve")
    g.add_argument("--replicas", type=_replicas, default=1, help="with --engine ray: replicas, or 'auto'")
    g.add_argument("--min-replicas", type=int, default=1, help="with --replicas auto: the fewest replicas")
    g.add_argument("--max-replicas", type=int, default=4, help="with --replicas auto: the most replicas")
    g.add_argument("--target-ongoing", type=float, default=4.0,
                   help="with --replicas auto: ongoing requests per replica the autoscaler aims at")
    g.add_argument("--replica-threads", type=int, default=1, help="with --engine ray: torch threads per replica")
    g.add_argument("--num-cpus", type=int, default=None, help="with --engine ray: CPUs of the local Ray cluster "
                   "(default: all)")
    g.add_argument("--ray-address", default=None, help="with --engine ray: join this Ray cluster instead of "
                   "starting one")


def main(argv: Sequence[str] | None = None) -> int:
    from cloud_server.settings import CloudSettings
    from serving.service_main import serve

    def create(settings: Any) -> Any:
        from cloud_server.app import create_app

        return create_app(settings)

    def run(settings: Any, args: argparse.Namespace) -> int | None:
        if args.engine != "ray":
            return None  # uvicorn, by serve()
        if settings.admin_port is not None:
            print("edgecloud-cloud: --engine ray serves on one port: EDGECLOUD_CLOUD_ADMIN_PORT is for --engine "
                  "uvicorn", file=sys.stderr)
            return 2
        try:
            from cloud_server.ray_main import RayTLSError, run_on_ray
        except ImportError as exc:
            print(f"edgecloud-cloud: --engine ray needs the ray extra (pip install 'edgecloud[ray]'): {exc}",
                  file=sys.stderr)
            return 2
        try:
            return run_on_ray(settings, replicas=args.replicas, min_replicas=args.min_replicas,
                              max_replicas=args.max_replicas, target_ongoing=args.target_ongoing,
                              threads=args.replica_threads, num_cpus=args.num_cpus, address=args.ray_address)
        except RayTLSError as exc:
            print(f"edgecloud-cloud: {exc}", file=sys.stderr)
            return 2

    return serve("edgecloud-cloud", "Run the cloud service (full ResNet-18).", CloudSettings, create, argv,
                 extra_args=_engine_args, runner=run)


if __name__ == "__main__":
    raise SystemExit(main())
