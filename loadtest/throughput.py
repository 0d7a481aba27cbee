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

__all__ = ["BEFORE", "KNEE", "capacity_benchmark", "capacity_summary", "format_capacity", "format_throughput",
           "measure_throughput", "parse_variant", "raw_model_rates", "raw_pipeline_rates", "rss_mb"]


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
#: asyncio loop and h11, one frame per forward pass on two torch threads, one decoding thread, and a request
#: past ``MAX_IN_FLIGHT`` refused at once rather than held for a slot. (The admission gate in front of FastAPI
#: and the congestion-aware c_slow are code, not settings: both configurations have them.)
BEFORE = {"EDGECLOUD_EDGE_HTTP_STACK": "asyncio", "EDGECLOUD_EDGE_THREADS": "2",
          "EDGECLOUD_EDGE_BATCH_MAX_SIZE": "1", "EDGECLOUD_EDGE_DECODE_WORKERS": "1",
          "EDGECLOUD_CLOUD_HTTP_STACK": "asyncio", "EDGECLOUD_EDGE_ADMISSION_WAIT_S": "0",
          "EDGECLOUD_EDGE_PNG_DECODER": "pil", "EDGECLOUD_CLOUD_PNG_DECODER": "pil"}


def parse_variant(text: str) -> tuple[str, dict[str, str]]:
    """``NAME:KEY=VALUE[,KEY=VALUE...]`` (``--variant``): a configuration of the services' settings.

    Example::

        >>> parse_variant("threads2:EDGECLOUD_EDGE_THREADS=2")
        ('threads2', {'EDGECLOUD_EDGE_THREADS': '2'})
    """
    name, sep, rest = text.partition(":")
    if not sep or not name.strip() or not rest.strip():
        raise ValueError(f"--variant {text!r}: expected NAME:KEY=VALUE[,KEY=VALUE...]")
    env = {}
    for item in rest.split(","):
        key, eq, value = item.strip().partition("=")
        if not eq or not key.startswith(("EDGECLOUD_EDGE_", "EDGECLOUD_CLOUD_")):
            raise ValueError(f"--variant {text!r}: {item.strip()!r} is not EDGECLOUD_EDGE_*=VALUE or "
                             "EDGECLOUD_CLOUD_*=VALUE")
        env[key] = value
    return name.strip(), env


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
                       logs: Any, soak_requests: int = 0, threads: int = 2, rounds: int = 1) -> dict[str, Any]:
    """Every configuration (a local cloud and edge started with its environment) under ``hey`` at each
    concurrency and policy; then the raw pipeline at the edge's batch sizes on the same machine.

    All the configurations' deployments run at once (idle but for the one under load), and the sweep is
    repeated ``rounds`` times, the configurations taking turns within each round: a machine whose speed
    drifts (a shared host) then shifts every configuration alike, and the report takes each step's median
    over the rounds. The soaks come last, one configuration after the other."""
    import contextlib
    from pathlib import Path

    from loadtest.foreign import hey_step
    from serving.local import local_deployment

    if rounds < 1:
        raise ValueError("rounds must be >= 1")
    Path(logs).mkdir(parents=True, exist_ok=True)
    body = Path(logs) / "frame.png"  # the body every request sends, kept with the run's logs
    body.write_bytes(frames[0].data)
    results: dict[str, Any] = {"frame_bytes": len(frames[0].data), "requests_per_step": requests, "rounds": rounds,
                               "configs": {name: {"env": dict(env), "steps": [], "soak": None}
                                           for name, env in configs.items()}}
    with contextlib.ExitStack() as stack:
        deps = {}
        for name, env in configs.items():
            edge_env = {k: v for k, v in env.items() if k.startswith("EDGECLOUD_EDGE_")}
            cloud_env = {k: v for k, v in env.items() if k.startswith("EDGECLOUD_CLOUD_")}
            deps[name] = stack.enter_context(local_deployment(logs=Path(logs) / name, edge_env=edge_env,
                                                              cloud_env=cloud_env))
        urls = {name: f"{dep.edge_url}/v1/infer" for name, dep in deps.items()}
        for url in urls.values():
            hey_step(url, body, content_type="image/png", requests=100, concurrency=4, params={"policy": "fast"})
        for r in range(rounds):
            for name, dep in deps.items():
                for params in policies:
                    for c in concurrencies:
                        row = hey_step(urls[name], body, content_type="image/png", requests=requests,
                                       concurrency=c, params=params)
                        results["configs"][name]["steps"].append(
                            {"round": r, "policy": dict(params), **row, "edge_rss_mb": rss_mb(dep.edge.pid)})
        if soak_requests:
            for name, dep in deps.items():
                before = rss_mb(dep.edge.pid)
                s = hey_step(urls[name], body, content_type="image/png", requests=soak_requests,
                             concurrency=max(concurrencies), params=policies[0])
                results["configs"][name]["soak"] = {
                    "requests": soak_requests, "concurrency": max(concurrencies), "policy": dict(policies[0]),
                    "rss_mb_before": before, "rss_mb_after": rss_mb(dep.edge.pid),
                    **{k: s[k] for k in ("answered", "refused", "failed", "seconds", "goodput_rps",
                                         "latency_ms_p50", "latency_ms_p99")}}
    results["raw_pipeline_per_s"] = raw_pipeline_rates(frames, threads=threads)
    return results


def _median_of(rows: Sequence[Mapping[str, Any]], key: str) -> float | None:
    values = [r[key] for r in rows if r.get(key) is not None]
    return float(np.median(values)) if values else None


#: A closed-loop step "reaches capacity" when its goodput is within this share of the best step's.
KNEE = 0.95


def capacity_summary(steps: Sequence[Mapping[str, Any]]) -> dict[str, dict[str, Any]]:
    """Per policy: the median goodput of each concurrency over the rounds (with its range, the medians of
    the rounds' p50 and p99, and the 503s of all rounds), the capacity (the best median), the knee (the
    fewest connections whose median is within :data:`KNEE` of it), and the goodput at 8 times the knee's
    connections over the capacity (``None`` when the sweep does not reach that many)."""
    out: dict[str, dict[str, Any]] = {}
    for pol in sorted({r["policy"].get("policy", "") for r in steps}):
        by_c: dict[int, list[Mapping[str, Any]]] = {}
        for r in steps:
            if r["policy"].get("policy", "") == pol:
                by_c.setdefault(int(r["concurrency"]), []).append(r)
        med = {c: float(np.median([r["goodput_rps"] for r in rs])) for c, rs in sorted(by_c.items())}
        cap_c = max(med, key=lambda c: med[c])
        cap = med[cap_c]
        knee = min(c for c, g in med.items() if g >= KNEE * cap)
        over = med.get(8 * knee)
        top = max(med)
        out[pol] = {"median_goodput": med,
                    "spread": {c: (min(r["goodput_rps"] for r in rs), max(r["goodput_rps"] for r in rs))
                               for c, rs in by_c.items()},
                    "latency_ms": {c: tuple(_median_of(rs, k) for k in ("latency_ms_p50", "latency_ms_p99"))
                                   for c, rs in by_c.items()},
                    "refused": {c: sum(int(r["refused"]) for r in rs) for c, rs in by_c.items()},
                    "capacity": cap, "capacity_at": cap_c, "knee": knee,
                    "at_8x": None if over is None else over / max(cap, 1e-9),
                    "top": top, "at_top": med[top] / max(cap, 1e-9)}
    return out


def format_capacity(res: Mapping[str, Any]) -> str:
    rounds = int(res.get("rounds", 1))
    lines = [f"hey (pinned to one CPU), {res['requests_per_step']} POSTs of a {res['frame_bytes'] / 1e3:.0f} kB "
             f"PNG per step, {rounds} round(s) with the configurations taking turns",
             f"{'config':<8} {'policy':<9} {'conns':>5} {'round':>5} {'goodput/s':>9} {'answered':>8} {'503':>6} "
             f"{'other':>5} {'failed':>6} {'p50 ms':>7} {'p99 ms':>7} {'503 p50 ms':>10} {'RSS MB':>7}"]
    for name, c in res["configs"].items():
        for r in sorted(c["steps"], key=lambda r: (r["policy"].get("policy", ""), r["concurrency"], r.get("round", 0))):
            other = sum(r["other_status"].values())
            lines.append(f"{name:<8} {r['policy'].get('policy', ''):<9} {r['concurrency']:>5} {r.get('round', 0):>5} "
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
    b = max(raw, key=int)
    lines.append("raw pipeline in one process (decode + preprocess + int8): "
                 + ", ".join(f"batch {k}: {v:.0f} frames/s" for k, v in raw.items()))
    summaries = {name: capacity_summary(c["steps"]) for name, c in res["configs"].items()}
    for name, c in res["configs"].items():
        for pol, sm in summaries[name].items():
            med = "; ".join(
                f"{k}: {v:.0f} [{sm['spread'][k][0]:.0f}-{sm['spread'][k][1]:.0f}] "
                f"({na(sm['latency_ms'][k][0], '.0f')} / {na(sm['latency_ms'][k][1], '.0f')} ms)"
                + (f", {sm['refused'][k]:,} 503s" if sm["refused"][k] else "")
                for k, v in sm["median_goodput"].items())
            eight = ("not measured" if sm["at_8x"] is None
                     else f"{sm['median_goodput'][8 * sm['knee']]:.1f}/s = {100 * sm['at_8x']:.0f}% of capacity")
            lines.append(f"{name} {pol}: median goodput by connections {{{med}}}")
            lines.append(f"{name} {pol}: capacity {sm['capacity']:.1f}/s (at {sm['capacity_at']} connections; "
                         f"reached, within {100 * KNEE:.0f}%, at {sm['knee']}); at 8x ({8 * sm['knee']} connections) "
                         f"{eight}; at {sm['top']} connections {100 * sm['at_top']:.0f}%; vs the raw pipeline at "
                         f"batch {b}: {100 * sm['capacity'] / raw[b]:.0f}%")
            soak = c.get("soak")
            if soak and soak.get("goodput_rps") and soak["policy"].get("policy", "") == pol:
                lines.append(f"{name} {pol}: soak at {soak['concurrency']} connections {soak['goodput_rps']:.1f}/s = "
                             f"{100 * soak['goodput_rps'] / max(sm['capacity'], 1e-9):.0f}% of capacity")
    names = list(res["configs"])
    old = summaries[names[0]]
    for other in names[1:]:  # every configuration against the first
        new = summaries[other]
        for pol in sorted(set(old) & set(new)):
            if old[pol]["capacity"] > 0:
                lines.append(f"{pol}: capacity {other} / {names[0]} = "
                             f"{new[pol]['capacity'] / old[pol]['capacity']:.2f}")
    return "\n".join(lines)
