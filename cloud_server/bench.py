"""``edgecloud-bench-cloud``: the cloud's throughput and latency with and without dynamic batching.

Starts the cloud as a real process (uvicorn, the shipped fp32 model) once with ``batch_max_size = 1`` and
once with dynamic batching, and drives each with a closed loop of concurrent HTTP clients at each
concurrency level. Prints, side by side in one run, requests/s and p50/p99 latency, and the ratio.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import secrets
import sys
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from selector.help_format import HelpFormatter
from serving.local import free_port, service, wait_ready

__all__ = ["main"]


async def _drive(url: str, token: str, body: bytes, concurrency: int, requests: int) -> dict[str, float]:
    import httpx

    lat: list[float] = []
    sizes: list[int] = []
    left = requests

    async def worker(client: httpx.AsyncClient) -> None:
        nonlocal left
        while left > 0:
            left -= 1
            t = time.perf_counter()
            r = await client.post(url, content=body, headers={"content-type": "image/png",
                                                              "authorization": f"Bearer {token}"})
            r.raise_for_status()
            lat.append(1e3 * (time.perf_counter() - t))
            sizes.append(r.json()["timings"]["batch_size"])

    limits = httpx.Limits(max_connections=concurrency, max_keepalive_connections=concurrency)
    async with httpx.AsyncClient(timeout=30.0, limits=limits) as client:
        for _ in range(3):  # warm the connections
            await client.post(url, content=body, headers={"content-type": "image/png",
                                                          "authorization": f"Bearer {token}"})
        t0 = time.perf_counter()
        await asyncio.gather(*[worker(client) for _ in range(concurrency)])
        dt = time.perf_counter() - t0
    a = np.array(lat)
    return {"concurrency": concurrency, "requests": len(a), "throughput_rps": len(a) / dt,
            "p50_ms": float(np.quantile(a, 0.5)), "p99_ms": float(np.quantile(a, 0.99)),
            "mean_batch": float(np.mean(sizes))}


def _frame() -> bytes:
    import io

    from PIL import Image

    from perception.runway import RunwayRenderer

    r = RunwayRenderer()
    img = r.render(r.sample_poses(np.random.default_rng(0), 1), np.random.default_rng(0))[0]
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, "PNG")
    return buf.getvalue()


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="edgecloud-bench-cloud", description=__doc__.split("\n\n")[0],
                                formatter_class=HelpFormatter)
    p.add_argument("--concurrency", type=int, nargs="+", default=[1, 4, 8], help="closed-loop client counts")
    p.add_argument("--requests", type=int, default=200, help="requests per measurement")
    p.add_argument("--batch-size", type=int, default=8, help="batch_max_size of the batching server")
    p.add_argument("--batch-wait-ms", type=float, default=2.0, help="batch_max_wait_ms of the batching server")
    p.add_argument("--threads", type=int, default=2, help="torch threads of the server")
    p.add_argument("--logs", default="runs/bench-cloud", help="folder for the servers' logs")
    p.add_argument("--json", help="write the figures to this file")
    args = p.parse_args(argv)
    if args.requests < 10 or min(args.concurrency) < 1 or args.batch_size < 1:
        print("edgecloud-bench-cloud: error: --requests >= 10, --concurrency >= 1, --batch-size >= 1",
              file=sys.stderr)
        return 2
    os.makedirs(args.logs, exist_ok=True)
    body = _frame()
    results: dict[str, Any] = {"frame_bytes": len(body), "threads": args.threads, "runs": {}}
    for label, size in (("no batching", 1), (f"batching <= {args.batch_size}", args.batch_size)):
        token, port = secrets.token_urlsafe(16), free_port()
        env = {"EDGECLOUD_CLOUD_TOKEN": token, "EDGECLOUD_CLOUD_PORT": str(port),
               "EDGECLOUD_CLOUD_BATCH_MAX_SIZE": str(size),
               "EDGECLOUD_CLOUD_BATCH_MAX_WAIT_MS": str(args.batch_wait_ms),
               "EDGECLOUD_CLOUD_THREADS": str(args.threads), "EDGECLOUD_CLOUD_LOG_LEVEL": "warning",
               "EDGECLOUD_CLOUD_QUEUE_LIMIT": "4096"}
        with service("cloud_server", env, f"{args.logs}/cloud-{size}.log") as proc:
            wait_ready(f"http://127.0.0.1:{port}/readyz", 120, proc)
            url = f"http://127.0.0.1:{port}/v1/infer"
            results["runs"][label] = [asyncio.run(_drive(url, token, body, c, args.requests))
                                      for c in args.concurrency]
    labels = list(results["runs"])
    print(f"cloud /v1/infer, {len(body)} B PNG frames, {args.threads} torch threads, {args.requests} requests each")
    print(f"{'concurrency':>11} | " + " | ".join(f"{lbl:^30}" for lbl in labels) + " | batching / none")
    print(f"{'':>11} | " + " | ".join(f"{'req/s':>8} {'p50 ms':>8} {'p99 ms':>8} {'batch':>5}" for _ in labels)
          + " | throughput")
    for i, c in enumerate(args.concurrency):
        rows = [results["runs"][lbl][i] for lbl in labels]
        cells = " | ".join(f"{r['throughput_rps']:>8.1f} {r['p50_ms']:>8.1f} {r['p99_ms']:>8.1f} "
                           f"{r['mean_batch']:>5.2f}" for r in rows)
        print(f"{c:>11} | {cells} | x{rows[1]['throughput_rps'] / rows[0]['throughput_rps']:.2f}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(results, fh, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
