"""``edgecloud-loadtest``: cost against loss per policy on the live system, and the edge's throughput.

    edgecloud-loadtest run                           # starts cloud + edge here, 200 frames per policy
    edgecloud-loadtest run --edge http://edge:8000 --cloud http://cloud:8001 --token "$TOKEN" \\
        --mode open --rate 20 --frames 1000 --out runs/lt
    edgecloud-loadtest throughput --rates 10 20 40 80
    edgecloud-loadtest drift --new night             # static vs online vs fresh selectors across a change
    edgecloud-loadtest fleet                         # 20 robots, 2 routers, 2 edges, 2 Ray replicas, faults

``run`` renders a held-out stream with ground truth, sends every frame once to the cloud (the slow
reference, for Lemma 1's loss and the oracle's replay), then replays the same stream through the edge once
per policy (``policy``, ``estimator`` and ``lam`` as query parameters) and once per lambda of the sweep,
and writes ``report.json``, ``requests.csv`` and the figures. Without ``--edge`` it starts the cloud and the
edge as local processes (the embedded default) and stops them at the end.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import functools
import math
import os
import sys
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from edge_client.settings import DEFAULT_LAM
from perception.scenes import SCENES
from selector.help_format import HelpFormatter

__all__ = ["main"]

POLICIES = ("fast", "slow", "random", "selector:empirical", "selector:dnn_bound")
#: where a run against an edge that takes robot tokens finds its token (not a flag: ps shows flags)
ROBOT_TOKEN_ENV = "EDGECLOUD_ROBOT_TOKEN"


def _policy_params(spec: str, lam: float) -> dict[str, str]:
    from pydantic import ValidationError

    from edge_client.schema import Overrides
    from selector import SERVING_ESTIMATORS, SERVING_POLICIES

    policy, _, estimator = spec.partition(":")
    if policy not in SERVING_POLICIES:
        raise ValueError(f"unknown policy {spec!r}; use {', '.join(p for p in SERVING_POLICIES if p != 'selector')} "
                         "or selector:<estimator>")
    if estimator and policy != "selector":
        raise ValueError(f"{spec!r}: only the selector takes an estimator")
    if policy == "selector" and estimator not in SERVING_ESTIMATORS:
        raise ValueError(f"{spec!r}: the estimator must be one of {', '.join(SERVING_ESTIMATORS)}")
    try:  # the edge's own model of a request's overrides: what it would refuse is refused here
        o = Overrides.model_validate({"policy": policy, "estimator": estimator or None, "lam": lam})
    except ValidationError as exc:
        raise ValueError(f"{spec!r}: {exc.errors()[0]['msg']}") from None
    return {k: repr(v) if isinstance(v, float) else str(v)
            for k, v in o.model_dump(exclude_none=True).items()}


def _positive(kind: type) -> Any:
    def parse(s: str) -> Any:
        v = kind(s)
        if not (v > 0 and math.isfinite(v)):
            raise argparse.ArgumentTypeError(f"must be a finite number > 0, not {s}")
        return v
    return parse


def _target_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--edge", help="the edge's base URL (default: start cloud and edge here)")
    p.add_argument("--cloud", help="the cloud's base URL, for the slow reference pass")
    p.add_argument("--token", help="the cloud's bearer token (or EDGECLOUD_CLOUD_TOKEN)")
    p.add_argument("--logs", default=None, help="folder for the services' logs when started here (default: OUT/logs)")
    p.add_argument("--timeout", type=_positive(float), default=30.0, help="seconds per request")
    p.add_argument("--ca", type=Path, default=None, help="CA bundle (PEM) of services that serve HTTPS (make "
                   "certs: certs/ca.pem); sets SSL_CERT_FILE, which every HTTP client of the run trusts. An edge "
                   "that takes robot tokens gets the one in the environment variable " + ROBOT_TOKEN_ENV)
    p.add_argument("--robot-token-file", type=Path, default=None, metavar="PATH",
                   help="a file of id:token lines (make certs: certs/robot-tokens.txt): the run presents the "
                   f"first robot's token to the edge (instead of {ROBOT_TOKEN_ENV})")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="edgecloud-loadtest", description=__doc__.split("\n\n")[0],
                                formatter_class=HelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)

    r = sub.add_parser("run", help="cost vs loss per policy, with the lambda sweep",
                       formatter_class=HelpFormatter)
    _target_args(r)
    r.add_argument("--frames", type=_positive(int), default=200, help="frames in the held-out stream")
    r.add_argument("--source", default="test", help="test, trajectory, or a TaxiNet-format folder")
    r.add_argument("--format", choices=["PNG", "JPEG"], default="PNG", help="encoding of generated frames")
    r.add_argument("--seed", type=int, default=7, help="seed of the stream and of the arrivals")
    r.add_argument("--transport", choices=["http", "zenoh"], default="http",
                   help="the edge's REST endpoint, or its Zenoh frame stream (per-frame overrides in the header)")
    r.add_argument("--zenoh-connect", action="append", default=[],
                   help="with --edge and --transport zenoh: a Zenoh endpoint of the edge's network (repeatable)")
    r.add_argument("--mode", choices=["open", "closed"], default="closed", help="open loop (Poisson) or closed loop")
    r.add_argument("--rate", type=_positive(float), default=20.0, help="open loop: requests per second")
    r.add_argument("--concurrency", type=_positive(int), default=1, help="closed loop: clients")
    r.add_argument("--duration", type=_positive(float), default=None, help="stop each run after this many seconds")
    r.add_argument("--policies", default=None,
                   help=f"comma-separated policies (default: {','.join(POLICIES)}, less any estimator that the "
                        "edge's calibration cannot serve)")
    r.add_argument("--warmup", type=int, default=5, help="unrecorded requests before each run")
    r.add_argument("--lam", type=_positive(float), default=DEFAULT_LAM,
                   help="lambda = beta / alpha of the main runs (the edge's default)")
    r.add_argument("--alpha", type=_positive(float), default=1.0, help="weight on loss in Eq. 1")
    r.add_argument("--sweep", default="0.02,0.03,0.05,0.07,0.1,0.15,0.2,0.3,0.5,1",
                   help="lambdas of the selector sweep (comma-separated; 'none' to skip)")
    r.add_argument("--sweep-estimator", default="empirical", help="the estimator of the sweep's selector")
    r.add_argument("--out", type=Path, default=Path("runs/loadtest"), help="folder for the report")
    r.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    r.add_argument("--quiet", action="store_true", help="no progress bars")

    t = sub.add_parser("throughput", help="the edge's saturation throughput against the raw model's",
                       formatter_class=HelpFormatter)
    _target_args(t)
    t.add_argument("--rates", type=_positive(float), nargs="+", default=[10.0, 20.0, 40.0, 80.0, 160.0],
                   help="offered rates (req/s), open loop")
    t.add_argument("--seconds", type=_positive(float), default=10.0, help="length of each step")
    t.add_argument("--policy", default="fast", help="policy of the edge during the steps")
    t.add_argument("--frames", type=_positive(int), default=64, help="distinct frames cycled through")
    t.add_argument("--threads", type=_positive(int), default=2, help="torch threads of the raw-model measurement")
    t.add_argument("--out", type=Path, default=Path("runs/throughput"), help="folder for the results")
    t.add_argument("--no-plots", action="store_true", help="skip the PNG figure")
    t.add_argument("--client", choices=("python", "hey"), default="python",
                   help="python: our open-loop generator; hey: the Debian package, closed loop at each of "
                        "--connections, against local deployments it starts")
    t.add_argument("--connections", type=_positive(int), nargs="+", default=[8, 16, 32, 64],
                   help="with --client hey: concurrent connections per step")
    t.add_argument("--requests", type=_positive(int), default=2000, help="with --client hey: requests per step")
    t.add_argument("--policies", default="fast,selector:empirical", help="with --client hey: policies measured")
    t.add_argument("--side-by-side", action="store_true",
                   help="with --client hey: also the configuration before micro-batching and uvicorn[standard] "
                        "(loadtest.throughput.BEFORE), in the same run")
    t.add_argument("--variant", action="append", default=[], metavar="NAME:KEY=VALUE[,KEY=VALUE]",
                   help="with --client hey: one more configuration, the current one with these settings "
                        "(EDGECLOUD_EDGE_* or EDGECLOUD_CLOUD_*); repeatable")
    t.add_argument("--rounds", type=_positive(int), default=1,
                   help="with --client hey: sweeps over --connections, the configurations taking turns; each "
                        "step's median is reported")
    t.add_argument("--soak-requests", type=int, default=0,
                   help="with --client hey: after the steps, this many requests at the most connections, and the "
                        "edge's RSS before and after")
    m = sub.add_parser("malformed", help="the corpus of malformed images, at scale, against edge and cloud",
                       formatter_class=HelpFormatter)
    _target_args(m)
    m.add_argument("--repeats", type=_positive(int), default=20, help="times each item is sent")
    m.add_argument("--concurrency", type=_positive(int), default=8, help="clients")
    m.add_argument("--max-body-bytes", type=_positive(int), default=8 * 1024 * 1024,
                   help="the services' body cap (the corpus holds one body just over it)")
    m.add_argument("--out", type=Path, default=Path("runs/malformed"), help="folder for the results")

    b = sub.add_parser("testbed", help="edge and cloud in two network namespaces over a shaped link (root)",
                       formatter_class=HelpFormatter)
    bs = b.add_subparsers(dest="action", required=True)
    sw = bs.add_parser("sweep", help="slow-call share, c_slow and reward against uplink bandwidth",
                       formatter_class=HelpFormatter)
    sw.add_argument("--bandwidths", nargs="+", default=["100mbit", "20mbit", "8mbit", "4mbit", "2mbit", "1mbit"],
                    help="uplink rates in tc syntax, run from generous to tight")
    sw.add_argument("--frames", type=_positive(int), default=60, help="frames per policy and setting")
    sw.add_argument("--policies", default="fast,slow,selector:empirical", help="comma-separated policies")
    sw.add_argument("--lam", type=_positive(float), default=1e-3,
                    help="lambda = beta / alpha (1e-3 puts the break-even c_slow, about 0.3 s, inside the sweep)")
    sw.add_argument("--out", type=Path, default=Path("runs/testbed"), help="folder for the results")
    sw.add_argument("--no-plots", action="store_true")
    co = bs.add_parser("congestion", help="slow-call share, c_slow, refusals and reward against offered load, "
                       "over an uplink narrower than the load", formatter_class=HelpFormatter)
    co.add_argument("--bandwidth", default="8mbit", help="uplink rate in tc syntax (8mbit: about 7 frames/s)")
    co.add_argument("--rates", type=_positive(float), nargs="+", default=[2.0, 4.0, 8.0, 16.0, 32.0],
                    help="offered requests per second, open loop, from light to heavy")
    co.add_argument("--seconds", type=_positive(float), default=15.0, help="length of each rate's run per policy")
    co.add_argument("--policies", default="fast,slow,selector:empirical", help="comma-separated policies")
    co.add_argument("--lam", type=_positive(float), default=0.01,
                    help="lambda = beta / alpha (0.01: about half the frames offloaded on the idle link)")
    co.add_argument("--out", type=Path, default=Path("runs/congestion"), help="folder for the results")
    co.add_argument("--no-plots", action="store_true")
    fa = bs.add_parser("faults", help="link cut, cloud killed, cloud flooded, during an open-loop load",
                       formatter_class=HelpFormatter)
    fa.add_argument("--rate", type=_positive(float), default=8.0, help="offered requests per second")
    fa.add_argument("--phase", type=_positive(float), default=15.0, help="seconds of each fault and each recovery")
    fa.add_argument("--soak", type=float, default=0.0, help="seconds of a final steady phase (memory soak)")
    fa.add_argument("--bandwidth", default=None, help="uplink rate during the run (default: unshaped)")
    fa.add_argument("--policy", default="selector:empirical", help="the edge's policy for the run")
    fa.add_argument("--lam", type=_positive(float), default=DEFAULT_LAM, help="lambda = beta / alpha")
    fa.add_argument("--flood", type=_positive(int), default=16, help="clients flooding the cloud")
    fa.add_argument("--out", type=Path, default=Path("runs/faults"), help="folder for the results")
    bs.add_parser("cleanup", help="remove namespaces and links a killed run left behind")

    d = sub.add_parser("drift", help="static, online and freshly calibrated selectors across a change of "
                       "conditions (offline replay of the shipped models)",
                       formatter_class=HelpFormatter)
    d.add_argument("--new", choices=("night", "overcast", "morning", "afternoon"), default="night",
                   help="the condition the stream switches to")
    d.add_argument("--new-scene", choices=SCENES, default=None,
                   help="render the frames after the switch (and the fresh calibration's) with this scene: a "
                        "change of domain, as real frames are for models trained on another renderer")
    d.add_argument("--day", default="morning,afternoon", help="the conditions of the calibration and of the "
                   "stream before the switch (comma-separated)")
    d.add_argument("--cal-frames", type=_positive(int), default=6000,
                   help="calibration-split frames rendered for both tables (each keeps its conditions)")
    d.add_argument("--stream-frames", type=_positive(int), default=6000,
                   help="test-split frames rendered for the stream (day ones, then new ones)")
    d.add_argument("--lam", type=_positive(float), default=DEFAULT_LAM, help="lambda = beta / alpha")
    d.add_argument("--explore", type=float, default=0.02, help="shadow-call share of the frames kept local")
    d.add_argument("--half-life", type=_positive(float), default=2000.0, help="the online table's half-life")
    d.add_argument("--prior-weight", type=_positive(float), default=30.0, help="the shipped values' weight")
    d.add_argument("--refit-every", type=_positive(int), default=20, help="frames between refits")
    d.add_argument("--anchor-weight", type=_positive(float), default=5.0,
                   help="on the drift alarm the online table re-anchors: evidence from before the change is "
                        "dropped and each row falls back on at least the gaps seen since, worth this many samples")
    d.add_argument("--no-reanchor", action="store_true", help="keep learning across the alarm as before it")
    d.add_argument("--window", type=_positive(int), default=100, help="frames per reported window")
    d.add_argument("--repeats", type=_positive(int), default=20, help="stationary streams for the false alarms")
    d.add_argument("--drift-threshold", type=_positive(float), default=10.0, help="the CUSUM threshold h")
    d.add_argument("--seed", type=int, default=0, help="seed of the frames and of the exploration coin")
    d.add_argument("--costs-ms", default=None, metavar="C_FAST,C_SLOW",
                   help="the replay's costs of the two tiers in ms (default: their batch-1 median latencies, "
                        "measured here first, which a busy machine inflates)")
    d.add_argument("--out", type=Path, default=Path("runs/drift"), help="folder for the JSON")
    d.add_argument("--live", action="store_true",
                   help="run the three selectors as live edges (each with its cloud, started here) on the same "
                        "PNG frames over HTTP, instead of the offline replay")
    d.add_argument("--live-frames", type=_positive(int), default=1500,
                   help="with --live: day frames, then as many of the new condition")
    d.add_argument("--poll-every", type=_positive(int), default=10,
                   help="with --live: frames between two reads of the online edge's telemetry")

    rs = sub.add_parser("ray-scaling", help="the cloud on Ray Serve: 1 and 2 replicas side by side under hey, "
                        "and the autoscaler under a load step (needs the ray extra and hey)")
    rs.add_argument("--replicas", type=_positive(int), nargs="+", default=[1, 2], help="fixed replica counts")
    rs.add_argument("--rounds", type=_positive(int), default=2, help="alternating rounds per replica count")
    rs.add_argument("--requests", type=_positive(int), default=300, help="POSTs per round")
    rs.add_argument("--concurrency", type=_positive(int), default=32,
                    help="hey's connections (32: enough in flight to keep two replicas' batches of 8 full)")
    rs.add_argument("--max-replicas", type=_positive(int), default=2, help="the autoscaler's most replicas")
    rs.add_argument("--target-ongoing", type=_positive(float), default=2.0,
                    help="the autoscaler's ongoing requests per replica")
    rs.add_argument("--step-s", type=_positive(float), default=40.0, help="length of the load step")
    rs.add_argument("--idle-s", type=_positive(float), default=30.0, help="idle time after the step")
    rs.add_argument("--num-cpus", type=_positive(int), default=2, help="CPUs of the local Ray cluster")
    rs.add_argument("--pinning", choices=("off", "on", "both"), default="both",
                    help="fixed replicas free on every core (off), each pinned to one CPU as a CPU limit of 1 "
                         "would hold it (on), or both side by side")
    rs.add_argument("--out", type=Path, default=Path("runs/ray-scaling"), help="folder for the JSON and the plot")

    fl = sub.add_parser("fleet", help="robots and edges on two linked Zenoh routers, the cloud on Ray Serve; a "
                        "replica killed, the router link cut, an edge restarted (needs the ray extra)",
                        description="Robots stream over Zenoh through two linked routers to a fleet group of "
                        "edges calling a replicated cloud; prints the per-robot table. Exit status 1 if a frame "
                        "was answered with an error.")
    fl.add_argument("--robots", type=_positive(int), default=20, help="simulated robots, one Zenoh session each")
    fl.add_argument("--rate", type=_positive(float), default=1.0, help="frames/s per robot (Poisson)")
    fl.add_argument("--duration", type=_positive(float), default=60.0,
                    help="seconds of streaming (longer when the last fault recovers less than 15 s before the end)")
    fl.add_argument("--edges", type=_positive(int), default=2, help="edges in the fleet group")
    fl.add_argument("--replicas", type=_positive(int), default=2, help="cloud replicas on Ray Serve")
    fl.add_argument("--slow-every", type=int, default=2,
                    help="every n-th robot asks for the slow model on every frame (0: none)")
    fl.add_argument("--no-faults", dest="faults", action="store_false", help="stream without the three faults")
    fl.add_argument("--out", type=Path, default=Path("runs/fleet"), help="folder for the report, CSV and logs")

    tc = sub.add_parser("tls-cost", help="what TLS adds to the edge's cloud call and to the Zenoh frame stream, "
                        "side by side with it off")
    tc.add_argument("--requests", type=_positive(int), default=200, help="frames per side over HTTP (policy=slow)")
    tc.add_argument("--messages", type=_positive(int), default=300, help="frames per side over Zenoh")
    tc.add_argument("--block", type=_positive(int), default=20, help="requests per side before switching sides")
    tc.add_argument("--skip", choices=("http", "zenoh"), help="leave one part out")
    tc.add_argument("--out", type=Path, default=Path("runs/tls-cost"), help="folder for the JSON, certificates "
                    "and logs")
    return p


def cmd_tls_cost(args: argparse.Namespace) -> int:
    from loadtest.stream import generated_stream
    from loadtest.tls_cost import format_tls_cost, http_tls_cost, zenoh_tls_cost
    from scenarios.report import write_json

    args.out.mkdir(parents=True, exist_ok=True)
    frame = generated_stream(1, seed=5).frames[0].data
    res: dict[str, Any] = {}
    if args.skip != "http":
        res["http"] = http_tls_cost(frame, logs=args.out / "logs", requests=args.requests, block=args.block)
    if args.skip != "zenoh":
        res["zenoh"] = zenoh_tls_cost(frame, certs_dir=args.out / "logs" / "certs", messages=args.messages,
                                      block=args.block)
    write_json(res, args.out / "tls_cost.json")
    print(format_tls_cost(res))
    print(f"\nwrote {args.out}/tls_cost.json")
    return 0


def cmd_fleet(args: argparse.Namespace) -> int:
    from loadtest.fleet import FleetConfig, format_fleet, run_fleet
    from loadtest.stream import generated_stream

    cfg = FleetConfig(robots=args.robots, rate=args.rate, duration_s=args.duration, edges=args.edges,
                      replicas=args.replicas, slow_every=args.slow_every, faults=args.faults)
    try:
        import ray  # noqa: F401
    except ImportError as exc:
        raise RuntimeError(f"fleet needs the ray extra (pip install 'edgecloud[ray]'): {exc}") from exc
    report = run_fleet(cfg, args.out, generated_stream(cfg.frames, source="trajectory", seed=3).frames)
    print(format_fleet(report))
    print(f"\nwrote {args.out}/report.json, requests.csv and logs/")
    return 0 if report["totals"]["failed"] == 0 else 1


def cmd_ray_scaling(args: argparse.Namespace) -> int:
    import secrets

    from loadtest.foreign import HeyMissing, hey_available
    from scenarios.report import write_json
    from serving.local import free_port

    if not hey_available():
        raise HeyMissing("hey is not installed (apt-get install hey)")
    if max(args.replicas) > args.num_cpus or args.max_replicas > args.num_cpus:
        raise ValueError(f"each replica takes one of the cluster's {args.num_cpus} CPUs: at most {args.num_cpus}")
    try:
        from loadtest.ray_scaling import format_scaling, plot_autoscale, ray_scaling
    except ImportError as exc:
        raise RuntimeError(f"ray-scaling needs the ray extra (pip install 'edgecloud[ray]'): {exc}") from exc
    from loadtest.stream import generated_stream

    args.out.mkdir(parents=True, exist_ok=True)
    frame = args.out / "frame.png"
    frame.write_bytes(generated_stream(1, seed=5).frames[0].data)
    res = ray_scaling(frame=frame, token=secrets.token_hex(16), port=free_port(), replicas=tuple(args.replicas),
                      rounds=args.rounds, requests=args.requests, concurrency=args.concurrency,
                      max_replicas=args.max_replicas, step_concurrency=args.concurrency, step_s=args.step_s,
                      idle_s=args.idle_s, num_cpus=args.num_cpus, target_ongoing=args.target_ongoing,
                      pinning={"off": (False,), "on": (True,), "both": (False, True)}[args.pinning])
    print(format_scaling(res))
    write_json(res, args.out / "ray_scaling.json")
    print(f"wrote {args.out / 'ray_scaling.json'} and {plot_autoscale(res, args.out / 'autoscale.png')}")
    return 0


def cmd_drift(args: argparse.Namespace) -> int:
    import numpy as np

    from loadtest.drift import Pairs, cached_pairs, describe, measured_costs, model_pairs, replay
    from perception.predictor import Predictor
    from scenarios.report import write_json

    if not 0 <= args.explore < 1:
        raise ValueError("--explore must lie in [0, 1)")
    day = tuple(c.strip() for c in args.day.split(",") if c.strip())
    if args.new in day:
        raise ValueError(f"--new {args.new} is one of the day conditions {day}")
    costs = None
    if args.costs_ms is not None:
        try:
            costs = tuple(float(x) / 1e3 for x in args.costs_ms.split(","))
        except ValueError:
            costs = ()
        if len(costs) != 2 or not all(math.isfinite(c) and c > 0 for c in costs):
            raise ValueError(f"--costs-ms: two positive numbers, C_FAST,C_SLOW, got {args.costs_ms!r}")
        if args.live:
            raise ValueError("--costs-ms is for the offline replay: live edges measure their own costs")
    from perception.scenes import default_scene, scene_env

    fast, slow = Predictor.load("fast"), Predictor.load("slow")
    shipped = default_scene()
    new_scene = args.new_scene or shipped
    if args.live:
        return _drift_live(args, fast, slow, day, (shipped, new_scene))
    c_fast, c_slow = costs if costs is not None else measured_costs(fast, slow)
    cal: dict[str, Pairs] = {}
    stream: dict[str, Pairs] = {}
    for name, conds, scene in (("day", day, shipped), ("new", (args.new,), new_scene)):
        key = {"conditions": list(conds), "scene": scene, "seed": args.seed, "fast": fast.identity,
               "slow": slow.identity}
        with scene_env(scene):
            for dest, split, frames in ((cal, "calibration", args.cal_frames), (stream, "test", args.stream_frames)):
                dest[name] = cached_pairs(args.out / f"pairs_{name}_{split}.npz", key | {"frames": frames},
                                         functools.partial(model_pairs, fast, slow, split, 0, frames, conds,
                                                           seed=args.seed))
    n = min(len(stream["day"]), len(stream["new"]))
    res = replay(cal["day"], cal["new"], stream["day"].take(np.arange(n)), stream["new"].take(np.arange(n)),
                 lam=args.lam, c_fast=c_fast, c_slow=c_slow, explore=args.explore, half_life=args.half_life,
                 prior_weight=args.prior_weight, refit_every=args.refit_every, window=args.window,
                 repeats=args.repeats, h=args.drift_threshold, seed=args.seed,
                 anchor_weight=None if args.no_reanchor else args.anchor_weight)
    res["day_conditions"], res["new_condition"] = list(day), args.new
    res["costs_source"] = "--costs-ms" if costs is not None else "measured here (batch-1 median latency)"
    res["scenes"] = {"day": shipped, "new": new_scene}
    print(describe(res))
    args.out.mkdir(parents=True, exist_ok=True)
    write_json(res, args.out / "drift.json")
    print(f"wrote {args.out / 'drift.json'}")
    return 0


def _drift_live(args: argparse.Namespace, fast: Any, slow: Any, day: tuple[str, ...],
                scenes: tuple[str, str]) -> int:
    import json

    from loadtest.drift import describe
    from loadtest.drift_live import calibration_for, live_drift, render_stream, run_edge
    from scenarios.report import write_json

    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    cal_day = calibration_for(fast, slow, day, args.cal_frames, out / "calibration_day.json", seed=args.seed,
                              scene=scenes[0])
    cal_new = calibration_for(fast, slow, (args.new,), args.cal_frames, out / f"calibration_{args.new}.json",
                              seed=args.seed, scene=scenes[1])
    stream = render_stream(slow, day, args.new, args.live_frames, seed=args.seed, scenes=scenes)
    print(f"calibrations and {len(stream)} frames ready in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    runs = []
    for name, cal, online in (("static", cal_day, False), ("online", cal_day, True), ("fresh", cal_new, False)):
        t = time.perf_counter()
        runs.append(run_edge(name, stream, calibration=cal, online=online, lam=args.lam, explore=args.explore,
                             h=args.drift_threshold, logs=out / "logs", poll_every=args.poll_every))
        print(f"{name}: {len(stream)} frames through a live edge in {time.perf_counter() - t:.0f} s", file=sys.stderr)
    res = live_drift(runs, stream, lam=args.lam, window=args.window)
    res |= {"explore": args.explore, "day_conditions": list(day), "new_condition": args.new,
            "scenes": {"day": scenes[0], "new": scenes[1]}, "poll_every": args.poll_every,
            "policy_note": "three edges in turn, ONLINE_LEARNING false / true / false",
            "day_mean_gap": json.loads(cal_day.read_text())["metadata"]["mean_loss_gap"],
            "new_mean_gap": json.loads(cal_new.read_text())["metadata"]["mean_loss_gap"]}
    print(describe(res))
    print(f"(the alarm's frame is known to {args.poll_every} frames: the telemetry is read that often)")
    write_json(res, out / "drift_live.json")
    print(f"wrote {out / 'drift_live.json'}")
    return 0


@contextmanager
def _target(args: argparse.Namespace, out: Path, *, zenoh: bool = False) -> Iterator[tuple[str, str, str]]:
    """(edge URL, cloud URL, token): the given ones, or a local deployment started for the run. With
    ``zenoh``, also a Zenoh session in ``args.session``: connected to ``--zenoh-connect``, or a router here
    that the local services join."""
    import os

    with contextlib.ExitStack() as stack:
        router: tuple[str, ...] = ()
        if zenoh:
            import zenoh as z

            from serving.local import free_port
            from serving.zenoh_util import ZenohSettings, make_config

            if args.edge:
                if not args.zenoh_connect:
                    raise ValueError("with --edge and --transport zenoh, give --zenoh-connect")
                zs = ZenohSettings("peer", tuple(args.zenoh_connect))
            else:
                router = (f"tcp/127.0.0.1:{free_port()}",)
                zs = ZenohSettings("router", listen=router)
            args.session = stack.enter_context(z.open(make_config(zs)))
        if args.edge:
            token = args.token or os.environ.get("EDGECLOUD_CLOUD_TOKEN")
            if not args.cloud or not token:
                raise ValueError("with --edge, give --cloud and --token (or EDGECLOUD_CLOUD_TOKEN) for the "
                                 "reference pass")
            yield args.edge.rstrip("/"), args.cloud.rstrip("/"), token
            return
        from serving.local import local_deployment

        logs = Path(args.logs) if args.logs else out / "logs"
        t0 = time.perf_counter()
        dep = stack.enter_context(local_deployment(logs=logs, zenoh_connect=router))
        print(f"started cloud {dep.cloud_url} and edge {dep.edge_url} in {time.perf_counter() - t0:.1f} s "
              f"(logs in {logs}/)", file=sys.stderr)
        if zenoh:
            time.sleep(1.0)  # let the edge's subscription reach the router
        yield dep.edge_url, dep.cloud_url, dep.token


def _stream(args: argparse.Namespace) -> Any:
    from loadtest.stream import folder_stream, generated_stream

    if args.source in ("test", "trajectory"):
        return generated_stream(args.frames, source=args.source, seed=args.seed, fmt=args.format)
    folder = Path(args.source)
    if not folder.is_dir():
        raise ValueError(f"--source: {args.source} is neither 'test', 'trajectory' nor a folder")
    return folder_stream(folder, args.frames)


def cmd_run(args: argparse.Namespace) -> int:
    import numpy as np

    from loadtest.generator import Load
    from loadtest.live import live_runs, unservable
    from loadtest.report import analyze
    from selector import RewardWeights

    policies = [s.strip() for s in (args.policies or ",".join(POLICIES)).split(",") if s.strip()]
    main_params = {spec: _policy_params(spec, args.lam) for spec in policies}
    lams = [] if args.sweep.strip().lower() == "none" else [float(x) for x in args.sweep.split(",") if x.strip()]
    if any(not (x > 0 and math.isfinite(x)) for x in lams):
        raise ValueError("--sweep: every lambda must be a finite number > 0")
    est = f"selector:{args.sweep_estimator}"
    sweep_params = {f"{est}@lam={lam:g}": _policy_params(est, lam) for lam in lams}
    if args.warmup < 0:
        raise ValueError("--warmup must be >= 0")
    if lams and not {"fast", "slow"} <= set(policies):
        raise ValueError("the lambda sweep is normalized between Fast and Slow: keep both in --policies")
    load = (Load.open(args.rate, count=args.frames, duration=args.duration, seed=args.seed) if args.mode == "open"
            else Load.closed(args.concurrency, count=args.frames, duration=args.duration))
    t0 = time.perf_counter()
    frames = _stream(args)
    print(f"stream: {len(frames)} frames ({frames.source}, {frames.describe()['mean_bytes'] / 1e3:.0f} kB each) "
          f"in {time.perf_counter() - t0:.1f} s; load {load.describe()}", file=sys.stderr)
    args.out.mkdir(parents=True, exist_ok=True)
    with _target(args, args.out, zenoh=args.transport == "zenoh") as (edge, cloud, token):
        for name, reason in unservable(edge, {**main_params, **sweep_params}).items():
            if args.policies is not None or name in sweep_params:
                raise ValueError(f"the edge cannot serve {name}: {reason}")
            print(f"{name} left out: {reason}", file=sys.stderr)
            del main_params[name]
        robot = os.environ.get(ROBOT_TOKEN_ENV)
        runs, y_slow, server_ms = live_runs(edge, cloud, token, frames.frames, load, {**main_params, **sweep_params},
                                            warmup=args.warmup, timeout=args.timeout, quiet=args.quiet,
                                            session=getattr(args, "session", None),
                                            headers={"authorization": f"Bearer {robot}"} if robot else None)
    weights = RewardWeights(alpha=args.alpha, beta=args.lam * args.alpha)
    lam_of = {k: float(p["lam"]) for k, p in sweep_params.items()}
    # Theorem 1: scored against ground truth (the oracle knows it); Lemma 1: against the slow reference pass
    # (the oracle knows the slow output, the paper's oracle)
    report = analyze(runs, frames.truth, y_slow, weights, sweep=lam_of)
    report["accounting"] = "theorem1"
    report["lemma1"] = analyze(runs, y_slow, y_slow, weights, sweep=lam_of) | {"accounting": "lemma1"}
    report.update(stream=frames.describe(), load=load.describe(), edge=edge, cloud=cloud,
                  reference={"cloud_server_ms_p50": float(np.median(server_ms))})
    _write(args.out, report, runs)
    print(format_report(report))
    if not args.no_plots:
        from loadtest.plots import plot_report

        plot_report(report, args.out, title=f"live system, {len(frames)} frames, {args.mode} loop")
    print(f"\nwrote {args.out}/report.json, requests.csv" + ("" if args.no_plots else " and the figures"))
    failed = sum(v["failed"] for v in report["policies"].values())
    dropped = sum(v["dropped"] for v in report["policies"].values())
    if dropped:
        print(f"{dropped} frames were replaced by newer ones in the edge's one-frame slot (by design)")
    return 0 if failed == 0 else 1


def _write(out: Path, report: dict[str, Any], runs: dict[str, list[Any]]) -> None:
    from loadtest.generator import write_records_csv
    from scenarios.report import write_json

    write_json(report, out / "report.json")
    write_records_csv(out / "requests.csv", (r for recs in runs.values() for r in recs))


def _f(x: Any, spec: str, scale: float = 1.0) -> str:
    return "n/a" if x is None else format(scale * x, spec)


ACCOUNTING_NAMES = {"theorem1": "Theorem 1: loss against ground truth; the oracle knows the truth",
                    "lemma1": "Lemma 1: loss against the slow reference output; the oracle knows the slow output"}


def format_report(report: dict[str, Any]) -> str:
    """Both accountings, Theorem 1 first (the report's top level), then Lemma 1 (``report["lemma1"]``)."""
    parts = [_format_one(report)]
    if "lemma1" in report:
        parts.append(_format_one(report["lemma1"]))
    return "\n\n".join(parts)


def _format_one(report: dict[str, Any]) -> str:
    from scenarios.report import format_headlines

    acc = report.get("accounting", "theorem1")
    head = (f"{'policy':<28} {'sent':>5} {'ok':>5} {'fail':>4} {'drop':>4} {'degr':>4} {'slow':>7} {'mean loss':>10} "
            f"{'gap to slow':>11} {'cost ms':>8} {'reward/frame':>13} {'p50 ms':>7} {'p99 ms':>7} {'c_slow ms':>9}")
    lines = [f"== {ACCOUNTING_NAMES[acc]} ==",
             f"alpha = {report['weights']['alpha']:g}, beta = {report['weights']['beta']:g}; "
             f"{report['frames']} frames; cost = the edge's time per request", head, "-" * len(head)]
    for name, s in report["policies"].items():
        lines.append(
            f"{name:<28} {s['sent']:>5} {s['answered']:>5} {s['failed']:>4} {s['dropped']:>4} {s['degraded']:>4} "
            f"{_f(s['slow_share'], '.1f', 100):>6}% {_f(s['mean_loss'], '.6f'):>10} "
            f"{_f(s['mean_gap_to_slow'], '.6f'):>11} {_f(s['mean_cost'], '.1f', 1e3):>8} "
            f"{_f(s['mean_reward'], '.3e'):>13} {_f(s['latency_ms_p50'], '.1f'):>7} "
            f"{_f(s['latency_ms_p99'], '.1f'):>7} {_f(s['mean_c_slow_ms'], '.1f'):>9}")
    if report["headline"]:
        lines += ["", format_headlines(report["headline"])]
    sw = report.get("lambda_sweep")
    if sw:
        lines += ["", f"lambda sweep ({len(sw['points'])} runs): "
                  f"APGR selector {_f(sw['selector']['apgr'], '.3f')}, oracle replay {_f(sw['oracle']['apgr'], '.3f')} "
                  "(random routing: 0.5)",
                  f"{'lambda':>9} {'slow share':>10} {'mean loss':>10} {'cost ms':>8} {'c_slow ms':>9} "
                  f"{'oracle slow':>11} {'oracle loss':>11}"]
        for p in sw["points"]:
            lines.append(f"{p['lam']:>9.1e} {_f(p['slow_share'], '.1f', 100):>9}% {_f(p['mean_loss'], '.6f'):>10} "
                         f"{_f(p['mean_cost'], '.1f', 1e3):>8} {_f(p['mean_c_slow_ms'], '.1f'):>9} "
                         f"{_f(p['oracle_slow_share'], '.1f', 100):>10}% {_f(p['oracle_mean_loss'], '.6f'):>11}")
    return "\n".join(lines)


def cmd_throughput(args: argparse.Namespace) -> int:
    from loadtest.stream import generated_stream
    from loadtest.throughput import format_throughput, measure_throughput

    frames = generated_stream(args.frames, seed=11)
    args.out.mkdir(parents=True, exist_ok=True)
    policy = _policy_params(args.policy, DEFAULT_LAM)
    if args.client == "hey":
        return _throughput_hey(args, frames.frames)
    with _target(args, args.out) as (edge, _cloud, _token):
        result = measure_throughput(edge, frames.frames, args.rates, seconds=args.seconds, params=policy,
                                    threads=args.threads, timeout=args.timeout, local=not args.edge)
    from scenarios.report import write_json

    write_json(result, args.out / "throughput.json")
    print(format_throughput(result))
    if not args.no_plots:
        from loadtest.plots import plot_throughput

        plot_throughput(result, args.out / "throughput.png", title=f"edge throughput, policy {args.policy}")
    print(f"\nwrote {args.out}/throughput.json" + ("" if args.no_plots else " and throughput.png"))
    return 0


def _throughput_hey(args: argparse.Namespace, frames: Any) -> int:
    from loadtest.foreign import HeyMissing, hey_available
    from loadtest.throughput import BEFORE, capacity_benchmark, format_capacity, parse_variant
    from scenarios.report import write_json

    if not hey_available():
        raise HeyMissing("--client hey: hey is not installed (apt-get install hey), or use --client python")
    if args.edge:
        raise ValueError("--client hey starts its own deployments (one per configuration): drop --edge")
    if args.soak_requests < 0:
        raise ValueError("--soak-requests must be >= 0")
    policies = [_policy_params(p.strip(), DEFAULT_LAM) for p in args.policies.split(",") if p.strip()]
    configs: dict[str, dict[str, str]] = {"before": BEFORE, "now": {}} if args.side_by_side else {"now": {}}
    for text in args.variant:
        name, env = parse_variant(text)
        if name in configs:
            raise ValueError(f"--variant {text!r}: the name {name!r} is taken")
        configs[name] = env
    res = capacity_benchmark(frames, configs=configs, policies=policies, concurrencies=args.connections,
                             requests=args.requests, logs=args.out / "logs", soak_requests=args.soak_requests,
                             threads=args.threads, rounds=args.rounds)
    write_json(res, args.out / "capacity.json")
    print(format_capacity(res))
    print(f"\nwrote {args.out}/capacity.json")
    return 0


def cmd_malformed(args: argparse.Namespace) -> int:
    from loadtest.malformed import corpus, malformed_pass
    from scenarios.report import write_json

    items = corpus(args.max_body_bytes)
    args.out.mkdir(parents=True, exist_ok=True)
    results = {}
    with _target(args, args.out) as (edge, cloud, token):
        for name, url, headers in (("edge", edge, {}), ("cloud", cloud, {"authorization": f"Bearer {token}"})):
            r = asyncio.run(malformed_pass(url, items, repeats=args.repeats, concurrency=args.concurrency,
                                           headers=headers, timeout=args.timeout))
            results[name] = r
            print(f"{name}: {r['requests']} malformed requests ({len(items)} kinds x {args.repeats}), statuses "
                  f"{r['statuses']}, server errors {r['server_errors']}, unexpected {r['unexpected_count']}; "
                  f"afterwards /healthz {r['healthz_after']}, a good frame {r['good_frame_after']}")
            for u in r["unexpected"]:
                print(f"  unexpected: {u}")
    write_json({"kinds": [{"name": i.name, "bytes": len(i.data), "content_type": i.content_type,
                           "expect": list(i.expect)} for i in items], **results}, args.out / "malformed.json")
    bad = any(r["server_errors"] or r["unexpected_count"] or r["good_frame_after"] != 200 for r in results.values())
    return 1 if bad else 0


def _policy_specs(specs: str, lam: float) -> dict[str, dict[str, str]]:
    """``--policies``: each comma-separated policy spec and the query parameters it stands for."""
    return {spec: _policy_params(spec, lam) for spec in specs.split(",") if spec.strip()}


def cmd_testbed(args: argparse.Namespace) -> int:
    from loadtest import experiments
    from loadtest.generator import Load
    from loadtest.stream import generated_stream
    from loadtest.testbed import cleanup, parse_rate, rates_in_order, testbed
    from scenarios.report import write_json

    if args.action == "cleanup":
        found = cleanup()
        print(f"removed {len(found['namespaces'])} namespaces and {len(found['links'])} links")
        return 0
    if args.action == "sweep":
        rates = rates_in_order(args.bandwidths)  # validates them
        policies = _policy_specs(args.policies, args.lam)
        if not {"fast", "slow"} <= set(policies):
            raise ValueError("keep fast and slow in --policies: each setting is compared with the best of them")
        frames = generated_stream(args.frames, seed=13)
    elif args.action == "congestion":
        parse_rate(args.bandwidth)
        if args.rates != sorted(args.rates):
            raise ValueError("--rates: give the offered rates from light to heavy")
        policies = _policy_specs(args.policies, args.lam)
        if "fast" not in policies or not any(k.startswith("selector") for k in policies):
            raise ValueError("keep fast and a selector in --policies: the selector is compared with Fast")
        frames = generated_stream(64, seed=19)
    else:
        if args.bandwidth:
            parse_rate(args.bandwidth)
        if args.soak < 0:
            raise ValueError("--soak must be >= 0")
        frames = generated_stream(64, seed=17)
    args.out.mkdir(parents=True, exist_ok=True)
    with testbed() as tb:
        t0 = time.perf_counter()
        token = tb.start(logs=args.out / "logs")
        print(f"testbed {tb.n}: cloud {tb.cloud_wan_url} (wan) / {tb.cloud_url} (mgmt), edge {tb.edge_url}; "
              f"ready in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
        if args.action == "sweep":
            res = experiments.bandwidth_sweep(tb, token, frames, rates, policies=policies, lam=args.lam,
                                              load=Load.closed(1, count=args.frames))
            write_json(res, args.out / "sweep.json")
            print(experiments.format_sweep(res))
            if not args.no_plots:
                experiments.plot_sweep(res, args.out / "bandwidth_sweep.png")
            print(f"\nwrote {args.out}/sweep.json" + ("" if args.no_plots else " and bandwidth_sweep.png"))
            return 0
        if args.action == "congestion":
            res = experiments.congestion(tb, token, frames, args.rates, bandwidth=args.bandwidth, policies=policies,
                                         lam=args.lam, seconds=args.seconds)
            write_json(res, args.out / "congestion.json")
            print(experiments.format_congestion(res))
            if not args.no_plots:
                experiments.plot_congestion(res, args.out / "congestion.png")
            print(f"\nwrote {args.out}/congestion.json" + ("" if args.no_plots else " and congestion.png"))
            ch = res["checks"]
            return 0 if ch["refused"] == 0 and ch["failed"] == 0 else 1
        if args.bandwidth:
            tb.shape(args.bandwidth)
        res = experiments.faults(tb, token, frames, rate=args.rate, phase_s=args.phase, soak_s=args.soak,
                                 params=_policy_params(args.policy, args.lam), flood_clients=args.flood)
        write_json(res, args.out / "faults.json")
        print(experiments.format_faults(res))
        print(f"\nwrote {args.out}/faults.json")
        return 0 if res["failed"] == 0 else 1


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if getattr(args, "ca", None) is not None:
        if not args.ca.is_file():
            print(f"edgecloud-loadtest: error: --ca {args.ca}: no such file", file=sys.stderr)
            return 2
        os.environ["SSL_CERT_FILE"] = str(args.ca)  # httpx's default verify reads it (and so do the services here)
    if getattr(args, "robot_token_file", None) is not None:
        from serving.auth import TokenFileError, read_token_file

        try:
            token = next(iter(read_token_file(args.robot_token_file).values()))
        except TokenFileError as exc:
            print(f"edgecloud-loadtest: error: --robot-token-file {exc}", file=sys.stderr)
            return 2
        os.environ[ROBOT_TOKEN_ENV] = token.get_secret_value()  # what the run presents
    try:
        if args.command == "testbed":
            return cmd_testbed(args)
        if args.command == "malformed":
            return cmd_malformed(args)
        if args.command == "drift":
            return cmd_drift(args)
        if args.command == "ray-scaling":
            return cmd_ray_scaling(args)
        if args.command == "fleet":
            return cmd_fleet(args)
        if args.command == "tls-cost":
            return cmd_tls_cost(args)
        return cmd_run(args) if args.command == "run" else cmd_throughput(args)
    except (ValueError, RuntimeError, TimeoutError, OSError) as exc:  # TestbedError is a RuntimeError
        print(f"edgecloud-loadtest: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("edgecloud-loadtest: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())

