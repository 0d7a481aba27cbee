"""The edge's throughput under increasing offered load, beside the raw model's on the same cores.

Each step offers Poisson arrivals at one rate for a fixed time and reports what the edge answered per
second and the latency percentiles; a closed-loop step at concurrency 4 gives the saturation throughput.
Then, with the edge idle, this process runs the int8 model itself, batch 1, on the same frames: once the
forward pass alone and once decode + preprocessing + forward. The ratio of the edge's saturation throughput
to the latter is what HTTP, the event loop and the selector cost. (Against a remote edge the raw figures are
this machine's, not the edge's: the report says so.)
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from loadtest.generator import Load, Record, run_load
from loadtest.report import na
from loadtest.stream import Frame

__all__ = ["BEFORE", "capacity_benchmark", "format_capacity", "format_throughput", "measure_throughput",
           "raw_model_rates", "raw_pipeline_rates", "rss_mb"]


def _step(records: Sequence[Record]) -> dict[str, Any]:
    ok = [r for r in records if r.ok]
    if not records:
        return {"sent": 0, "answered": 0, "refused": 0, "failed": 0, "achieved_rps": 0.0, "latency_ms_p50": None,
                "latency_ms_p99": None}
    start = min(r.sent_s for r in records)
    end = max(r.sent_s + r.latency_s for r in records)
    lat = np.array([r.latency_s for r in ok]) * 1e3
    refused = sum(1 for r in records if r.status == 503)  # the edge's admission control: retry later
    return {"sent": len(records), "answered": len(ok), "refused": refused, "failed": len(records) - len(ok) - refused,
            "achieved_rps": len(ok) / (end - start) if end > start else 0.0,
            "latency_ms_p50": float(np.quantile(lat, 0.5)) if lat.size else None,
            "latency_ms_p99": float(np.quantile(lat, 0.99)) if lat.size else None}


def raw_model_rates(frames: Sequence[Frame], *, threads: int = 2, seconds: float = 3.0) -> dict[str, float]:
    """Images per second of the int8 model in this process, batch 1: forward only, and with decoding."""
    from perception.predictor import Predictor

    p = Predictor.load("fast", threads=threads)
    p.warmup()
    xs = [p.preprocessor(f.data)[None] for f in frames]
    out = {}
    for name, fn in (("forward", lambda k: p.infer_tensor(xs[k % len(xs)])),
                     ("decode_preprocess_forward", lambda k: p.predict([frames[k % len(frames)].data]))):
        n, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            fn(n)
            n += 1
        out[name] = n / (time.perf_counter() - t0)
    return out


def measure_throughput(edge: str, frames: Sequence[Frame], rates: Sequence[float], *, seconds: float = 10.0,
                       params: Mapping[str, str] | None = None, threads: int = 2, timeout: float = 30.0,
                       local: bool = True) -> dict[str, Any]:
    url = f"{edge.rstrip('/')}/v1/infer"
    rows = []
    for rate in rates:
        recs = asyncio.run(run_load(url, frames, Load.open(rate, duration=seconds, seed=int(rate)), run=f"{rate:g}/s",
                                    params=params, timeout=timeout))
        rows.append({"offered_rps": float(rate), **_step(recs)})
    closed = _step(asyncio.run(run_load(url, frames, Load.closed(4, duration=seconds), run="closed-4",
                                        params=params, timeout=timeout)))
    saturation = max([closed["achieved_rps"], *(r["achieved_rps"] for r in rows)])
    raw = raw_model_rates(frames, threads=threads)
    return {"policy": dict(params or {}), "seconds_per_step": seconds, "rates": rows, "closed_loop_4": closed,
            "saturation_rps": saturation, "raw_model_images_per_s": raw["forward"],
            "raw_decode_preprocess_forward_per_s": raw["decode_preprocess_forward"],
            "edge_over_raw": saturation / raw["decode_preprocess_forward"],
            "edge_over_forward": saturation / raw["forward"], "raw_measured_on": "this machine" if local else
            "the load generator's machine (not the edge's)"}


def format_throughput(res: Mapping[str, Any]) -> str:
    lines = [f"{'offered req/s':>13} {'sent':>6} {'answered':>8} {'refused (503)':>13} {'failed':>6} "
             f"{'achieved req/s':>14} {'p50 ms':>8} {'p99 ms':>8}"]
    for r in [*res["rates"], {"offered_rps": None, **res["closed_loop_4"]}]:
        off = "closed, 4" if r["offered_rps"] is None else f"{r['offered_rps']:.0f}"
        lines.append(f"{off:>13} {r['sent']:>6} {r['answered']:>8} {r['refused']:>13} {r['failed']:>6} "
                     f"{r['achieved_rps']:>14.1f} "
                     f"{na(r['latency_ms_p50'], '.1f'):>8} {na(r['latency_ms_p99'], '.1f'):>8}")
    lines.append(f"edge saturation {res['saturation_rps']:.1f} req/s; int8 model alone, batch 1, on "
                 f"{res['raw_measured_on']}: {res['raw_model_images_per_s']:.0f} forward/s, "
                 f"{res['raw_decode_preprocess_forward_per_s']:.0f}/s with PNG decoding and preprocessing; "
                 f"edge / raw = {res['edge_over_raw']:.2f} (forward only: {res['edge_over_forward']:.2f})")
    return "\n".join(lines)


#: The edge as it was configured before micro-batching and uvicorn's standard stack: the pure-Python
#: asyncio loop and h11, one frame per forward pass, one decoding thread, and a request past
#: ``MAX_IN_FLIGHT`` refused at once rather than held for a slot. (The admission gate in front of FastAPI and
#: the congestion-aware c_slow are code, not settings: both configurations have them.)
BEFORE = {"EDGECLOUD_EDGE_HTTP_STACK": "asyncio", "EDGECLOUD_EDGE_BATCH_MAX_SIZE": "1",
          "EDGECLOUD_EDGE_DECODE_WORKERS": "1", "EDGECLOUD_CLOUD_HTTP_STACK": "asyncio",
          "EDGECLOUD_EDGE_ADMISSION_WAIT_S": "0"}


def rss_mb(pid: int) -> float | None:
    """Resident set size of a process, from ``/proc`` (``None`` where there is none)."""
    try:
        with open(f"/proc/{pid}/status") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def raw_pipeline_rates(frames: Sequence[Frame], *, batch_sizes: Sequence[int] = (1, 8), threads: int = 2,
                       seconds: float = 3.0) -> dict[str, float]:
    """Frames per second of decode + preprocess + int8 forward in this process, per batch size."""
    from perception.predictor import Predictor

    p = Predictor.load("fast", threads=threads)
    p.warmup()
    out = {}
    for b in batch_sizes:
        n, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            p.predict([frames[(n + i) % len(frames)].data for i in range(b)])
            n += b
        out[str(b)] = n / (time.perf_counter() - t0)
    return out


def capacity_benchmark(frames: Sequence[Frame], *, configs: Mapping[str, Mapping[str, str]],
                       policies: Sequence[Mapping[str, str]], concurrencies: Sequence[int], requests: int,
                       logs: Any, soak_requests: int = 0, threads: int = 2) -> dict[str, Any]:
    """Every configuration (a local cloud and edge started with its environment) under ``hey`` at each
    concurrency and policy; then the raw pipeline at the edge's batch sizes on the same machine."""
    from pathlib import Path

    from loadtest.foreign import hey_step
    from serving.local import local_deployment

    Path(logs).mkdir(parents=True, exist_ok=True)
    body = Path(logs) / "frame.png"  # the body every request sends, kept with the run's logs
    body.write_bytes(frames[0].data)
    results: dict[str, Any] = {"frame_bytes": len(frames[0].data), "requests_per_step": requests, "configs": {}}
    for name, env in configs.items():
        edge_env = {k: v for k, v in env.items() if k.startswith("EDGECLOUD_EDGE_")}
        cloud_env = {k: v for k, v in env.items() if k.startswith("EDGECLOUD_CLOUD_")}
        with local_deployment(logs=Path(logs) / name, edge_env=edge_env, cloud_env=cloud_env) as dep:
            url = f"{dep.edge_url}/v1/infer"
            hey_step(url, body, content_type="image/png", requests=100, concurrency=4, params={"policy": "fast"})
            rows = []
            for params in policies:
                for c in concurrencies:
                    row = hey_step(url, body, content_type="image/png", requests=requests, concurrency=c,
                                   params=params)
                    rows.append({"policy": dict(params), **row, "edge_rss_mb": rss_mb(dep.edge.pid)})
            soak = None
            if soak_requests:
                before = rss_mb(dep.edge.pid)
                s = hey_step(url, body, content_type="image/png", requests=soak_requests,
                             concurrency=max(concurrencies), params=policies[0])
                soak = {"requests": soak_requests, "concurrency": max(concurrencies), "policy": dict(policies[0]),
                        "rss_mb_before": before, "rss_mb_after": rss_mb(dep.edge.pid),
                        **{k: s[k] for k in ("answered", "refused", "failed", "seconds", "goodput_rps",
                                             "latency_ms_p50", "latency_ms_p99")}}
        results["configs"][name] = {"env": dict(env), "steps": rows, "soak": soak}
    results["raw_pipeline_per_s"] = raw_pipeline_rates(frames, threads=threads)
    return results


def format_capacity(res: Mapping[str, Any]) -> str:
    lines = [f"hey (pinned to one CPU), {res['requests_per_step']} POSTs of a {res['frame_bytes'] / 1e3:.0f} kB "
             "PNG per step",
             f"{'config':<8} {'policy':<9} {'conns':>5} {'goodput/s':>9} {'answered':>8} {'503':>6} {'other':>5} "
             f"{'failed':>6} {'p50 ms':>7} {'p99 ms':>7} {'503 p50 ms':>10} {'RSS MB':>7}"]
    for name, c in res["configs"].items():
        for r in c["steps"]:
            other = sum(r["other_status"].values())
            lines.append(f"{name:<8} {r['policy'].get('policy', ''):<9} {r['concurrency']:>5} "
                         f"{r['goodput_rps']:>9.1f} {r['answered']:>8} {r['refused']:>6} {other:>5} {r['failed']:>6} "
                         f"{na(r['latency_ms_p50'], '.1f'):>7} {na(r['latency_ms_p99'], '.1f'):>7} "
                         f"{na(r['refusal_ms_p50'], '.1f'):>10} {na(r['edge_rss_mb'], '.0f'):>7}")
        s = c.get("soak")
        if s:
            lines.append(f"{name:<8} soak: {s['requests']} requests at {s['concurrency']} connections, RSS "
                         f"{na(s['rss_mb_before'], '.0f')} -> {na(s['rss_mb_after'], '.0f')} MB; answered "
                         f"{s['answered']}, 503 {s['refused']}, failed {s['failed']}; goodput "
                         f"{na(s.get('goodput_rps'), '.1f')}/s over {na(s.get('seconds'), '.0f')} s, p50 / p99 "
                         f"{na(s.get('latency_ms_p50'), '.0f')} / {na(s.get('latency_ms_p99'), '.0f')} ms")
    raw = res["raw_pipeline_per_s"]
    lines.append("raw pipeline in one process (decode + preprocess + int8): "
                 + ", ".join(f"batch {b}: {v:.0f} frames/s" for b, v in raw.items()))
    for name, c in res["configs"].items():
        for pol in sorted({r["policy"].get("policy", "") for r in c["steps"]}):
            steps = [r for r in c["steps"] if r["policy"].get("policy", "") == pol]
            cap = max(steps, key=lambda r: r["goodput_rps"])
            top = max(steps, key=lambda r: r["concurrency"])
            b = max(raw, key=int)
            lines.append(f"{name} {pol}: capacity {cap['goodput_rps']:.1f}/s (at {cap['concurrency']} connections); "
                         f"at {top['concurrency']} connections {top['goodput_rps']:.1f}/s = "
                         f"{100 * top['goodput_rps'] / max(cap['goodput_rps'], 1e-9):.0f}% of it; vs the raw "
                         f"pipeline at batch {b}: {100 * cap['goodput_rps'] / raw[b]:.0f}%")
            soak = c.get("soak")
            if soak and soak.get("goodput_rps") and soak["policy"].get("policy", "") == pol:
                lines.append(f"{name} {pol}: soak at {soak['concurrency']} connections {soak['goodput_rps']:.1f}/s = "
                             f"{100 * soak['goodput_rps'] / max(cap['goodput_rps'], 1e-9):.0f}% of capacity")
    names = list(res["configs"])
    if len(names) == 2:
        old_c, new_c = (res["configs"][k]["steps"] for k in names)
        for pol in sorted({r["policy"].get("policy", "") for r in new_c}):
            a = max((r["goodput_rps"] for r in old_c if r["policy"].get("policy", "") == pol), default=0.0)
            n = max((r["goodput_rps"] for r in new_c if r["policy"].get("policy", "") == pol), default=0.0)
            if a > 0:
                lines.append(f"{pol}: capacity {names[1]} / {names[0]} = {n / a:.2f}")
    return "\n".join(lines)
