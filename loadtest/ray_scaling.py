"""``edgecloud-loadtest ray-scaling``: the cloud tier on Ray Serve with 1 and 2 replicas, and its autoscaler.

One local Ray cluster (started here, on loopback) serves the cloud app (:mod:`cloud_server.ray_app`), and
``hey`` (a client we did not write) drives it with POSTs of one rendered frame:

* **fixed replicas**: the same application redeployed with each number of replicas (1 torch thread
  each), free to use every core or each pinned to one CPU (``pin_cpus``, as a CPU limit of 1 would hold a
  pod), measured in alternating rounds so that drift in the machine's load hits every setting alike;
  goodput, p50 and p99 per setting, and the ratio of each to 1 replica with the same pinning;
* **a load step**: the application with autoscaling (1 to ``max_replicas``), idle, then ``hey`` at
  ``step_concurrency`` connections for ``step_s`` seconds, then idle again; the running replicas are read
  from ``serve.status()`` every ``poll_s`` seconds, and the answered requests per second from hey's CSV.

Printed as tables; with ``--out`` also the JSON and a plot of replicas and throughput over time.
"""

from __future__ import annotations

import csv
import io
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["format_scaling", "plot_autoscale", "ray_scaling", "running_replicas", "setting_key"]

APP = "cloud"


def running_replicas() -> tuple[int, int]:
    """(running, starting or stopping) replicas of the cloud deployment, from ``serve.status()``."""
    from ray import serve

    from cloud_server.ray_app import DEPLOYMENT

    app = serve.status().applications.get(APP)
    if app is None or DEPLOYMENT not in app.deployments:
        return 0, 0
    states = {str(k).split(".")[-1]: int(v) for k, v in app.deployments[DEPLOYMENT].replica_states.items()}
    running = states.get("RUNNING", 0)
    return running, sum(states.values()) - running


def _wait_running(n: int, timeout: float = 180.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        running, other = running_replicas()
        if running == n and other == 0:
            return
        time.sleep(0.5)
    raise TimeoutError(f"{n} replicas not running after {timeout:.0f} s (running, other: {running_replicas()})")


def ray_scaling(*, frame: Path, token: str, port: int, replicas: tuple[int, ...] = (1, 2), rounds: int = 2,
                requests: int = 300, concurrency: int = 8, max_replicas: int = 2, step_concurrency: int = 8,
                step_s: float = 40.0, idle_s: float = 30.0, poll_s: float = 0.5, num_cpus: int = 2,
                target_ongoing: float = 2.0, pinning: tuple[bool, ...] = (False, True)) -> dict[str, Any]:
    """The experiment of the module docstring; the Ray cluster is started and stopped here."""
    import os

    import httpx
    import ray
    from ray import serve

    from cloud_server.ray_app import build_app
    from cloud_server.ray_main import start_ray
    from loadtest.foreign import hey_step

    os.environ["EDGECLOUD_CLOUD_TOKEN"] = token  # the replicas of a local cluster inherit it
    url = f"http://127.0.0.1:{port}/v1/infer"
    auth = {"authorization": f"Bearer {token}"}
    body = frame.read_bytes()
    t0 = time.perf_counter()
    start_ray(num_cpus=num_cpus)
    out: dict[str, Any] = {"num_cpus": num_cpus, "frame_bytes": len(body), "requests_per_step": requests,
                           "concurrency": concurrency, "threads_per_replica": 1}
    try:
        serve.start(http_options={"host": "127.0.0.1", "port": port})
        out["ray_start_s"] = time.perf_counter() - t0
        settings = [(n, pin) for pin in pinning for n in replicas]
        fixed: dict[tuple[int, bool], list[dict[str, Any]]] = {k: [] for k in settings}
        for _ in range(rounds):
            for n, pin in settings:
                serve.run(build_app(replicas=n, threads=1, pin_cpus=pin), name=APP, route_prefix="/")
                _wait_running(n)
                with httpx.Client(timeout=30) as c:  # warm every replica's connection pool and model
                    for _ in range(4 * n):
                        c.post(url, content=body, headers={"content-type": "image/png", **auth}).raise_for_status()
                fixed[(n, pin)].append(hey_step(url, frame, content_type="image/png", requests=requests,
                                                concurrency=concurrency, headers=auth))
        out["fixed"] = {setting_key(n, pin): _merge(rows) | {"replicas": n, "pinned": pin}
                        for (n, pin), rows in fixed.items()}
        for row in out["fixed"].values():  # against the first replica count with the same pinning
            base = out["fixed"][setting_key(replicas[0], row["pinned"])]["goodput_rps"]
            row["ratio_to_first"] = row["goodput_rps"] / base if base else None
        out["autoscale"] = _load_step(serve, build_app, url, frame, auth, max_replicas=max_replicas,
                                      concurrency=step_concurrency, step_s=step_s, idle_s=idle_s, poll_s=poll_s,
                                      target_ongoing=target_ongoing)
    finally:
        serve.shutdown()
        ray.shutdown()
    out["seconds"] = time.perf_counter() - t0
    return out


def setting_key(replicas: int, pinned: bool) -> str:
    return f"{replicas}{' pinned' if pinned else ''}"


def _merge(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Rounds of one setting: summed counts, goodput over the summed time, the median of the percentiles."""
    secs = sum(r["seconds"] for r in rows)
    answered = sum(r["answered"] for r in rows)
    return {"rounds": len(rows), "sent": sum(r["sent"] for r in rows), "answered": answered,
            "failed": sum(r["failed"] for r in rows), "refused": sum(r["refused"] for r in rows),
            "other_status": sum(sum(r["other_status"].values()) for r in rows),
            "goodput_rps": answered / secs if secs else 0.0,
            "goodput_rps_per_round": [r["goodput_rps"] for r in rows],
            "latency_ms_p50": float(np.median([r["latency_ms_p50"] for r in rows if r["latency_ms_p50"]])),
            "latency_ms_p99": float(np.median([r["latency_ms_p99"] for r in rows if r["latency_ms_p99"]]))}


def _load_step(serve: Any, build_app: Any, url: str, frame: Path, auth: dict[str, str], *, max_replicas: int,
               concurrency: int, step_s: float, idle_s: float, poll_s: float,
               target_ongoing: float) -> dict[str, Any]:
    from loadtest.foreign import hey_step

    serve.run(build_app(replicas=None, min_replicas=1, max_replicas=max_replicas, target_ongoing=target_ongoing,
                        threads=1), name=APP, route_prefix="/")
    _wait_running(1)
    samples: list[tuple[float, int, int]] = []
    stop = threading.Event()
    t0 = time.perf_counter()

    def poll() -> None:
        while not stop.is_set():
            running, other = running_replicas()
            samples.append((time.perf_counter() - t0, running, other))
            stop.wait(poll_s)

    th = threading.Thread(target=poll, name="replica-poll", daemon=True)
    th.start()
    time.sleep(idle_s / 3)
    step_at = time.perf_counter() - t0
    hey = hey_step(url, frame, content_type="image/png", requests=0, concurrency=concurrency, headers=auth,
                   duration_s=step_s, keep_csv=True)
    step_end = time.perf_counter() - t0
    time.sleep(idle_s)
    stop.set()
    th.join()
    # answered requests per second over the run, from hey's rows (offsets from hey's start)
    rows = list(csv.DictReader(io.StringIO(hey.pop("csv"))))
    done = np.array([step_at + float(r["offset"]) + float(r["response-time"]) for r in rows
                     if r["status-code"] == "200"])
    edges = np.arange(0.0, samples[-1][0] + 1.0, 1.0)
    per_s = np.histogram(done, bins=edges)[0].tolist() if done.size else []
    t_up = next((t for t, r, _ in samples if t >= step_at and r >= max_replicas), None)
    t_down = next((t for t, r, _ in samples if t >= step_end and r <= 1), None)
    return {"step_at_s": step_at, "step_end_s": step_end, "step_concurrency": concurrency,
            "max_replicas": max_replicas, "target_ongoing": target_ongoing, "hey": hey,
            "replicas": [{"t": t, "running": r, "other": o} for t, r, o in samples],
            "answered_per_s": per_s, "scale_up_after_s": None if t_up is None else t_up - step_at,
            "scale_down_after_s": None if t_down is None else t_down - step_end}


def format_scaling(res: dict[str, Any]) -> str:
    from loadtest.report import na

    lines = [f"Ray Serve on a local cluster of {res['num_cpus']} CPUs (started in {res['ray_start_s']:.0f} s); hey "
             f"at {res['concurrency']} connections, {res['requests_per_step']} POSTs of a "
             f"{res['frame_bytes'] / 1e3:.0f} kB PNG per round, 1 torch thread per replica",
             f"{'replicas':>8} {'pinned':>6} {'rounds':>6} {'goodput/s':>9} {'x 1st':>6} {'p50 ms':>7} "
             f"{'p99 ms':>7} {'failed':>6} {'non-200':>7}"]
    for r in res["fixed"].values():
        pinned = "yes" if r["pinned"] else "no"
        lines.append(f"{r['replicas']:>8} {pinned:>6} {r['rounds']:>6} {r['goodput_rps']:>9.1f} "
                     f"{na(r['ratio_to_first'], '.2f'):>6} "
                     f"{r['latency_ms_p50']:>7.0f} {r['latency_ms_p99']:>7.0f} {r['failed']:>6} "
                     f"{r['refused'] + r['other_status']:>7}")
    a = res["autoscale"]
    peak = max((x["running"] for x in a["replicas"]), default=0)
    lines.append(f"load step: hey at {a['step_concurrency']} connections for {a['step_end_s'] - a['step_at_s']:.0f} s "
                 f"(autoscaling 1 to {a['max_replicas']} replicas, target {a['target_ongoing']:g} ongoing "
                 f"requests each): {a['hey']['answered']} answered, {a['hey']['refused']} refused, "
                 f"{sum(a['hey']['other_status'].values())} other; peak {peak} replicas; at "
                 f"{a['max_replicas']} replicas {na(a['scale_up_after_s'], '.1f')} s after the step, back to 1 "
                 f"{na(a['scale_down_after_s'], '.1f')} s after it ended")
    return "\n".join(lines)


def plot_autoscale(res: dict[str, Any], path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    a = res["autoscale"]
    t = [x["t"] for x in a["replicas"]]
    fig, ax = plt.subplots(figsize=(7, 3.2))
    ax.step(t, [x["running"] for x in a["replicas"]], where="post", color="C0", label="running replicas")
    ax.step(t, [x["running"] + x["other"] for x in a["replicas"]], where="post", color="C0", ls=":",
            label="running + starting")
    ax.axvspan(a["step_at_s"], a["step_end_s"], color="0.9", label=f"hey, {a['step_concurrency']} connections")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("replicas")
    ax.set_ylim(0, a["max_replicas"] + 0.5)
    ax2 = ax.twinx()
    ax2.plot(np.arange(len(a["answered_per_s"])) + 0.5, a["answered_per_s"], color="C1", lw=1,
             label="answered per second")
    ax2.set_ylabel("answered / s", color="C1")
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    ax.legend(h1 + h2, l1 + l2, loc="upper right", fontsize=8)
    ax.set_title("Ray Serve autoscaling of the cloud tier under a load step")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
