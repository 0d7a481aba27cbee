"""A fleet on one machine: robots and edges on two linked Zenoh routers, the cloud replicated on Ray Serve.

    robots (one Zenoh session each) -> router A ==link== router B <- edges (one fleet group) -> cloud (Ray Serve)

* **Router A** is the robots' site router, **router B** the edges'; B connects to A through a TCP relay in
  this process, the *router link*, which a fault cuts (every connection reset, as a dead radio or a crashed
  switch does); B's router redials it.
* **The edges** (``edgecloud-edge`` processes) form one fleet group (:mod:`edge_client.fleet`): each robot is
  answered by one live edge, and the robots of an edge that leaves go to the others.
* **The cloud** is ``edgecloud-cloud --engine ray`` with ``replicas`` replicas on a local Ray cluster that the
  cloud process starts and stops.
* **The robots** publish frames open-loop at ``rate`` frames/s each (Poisson); every ``slow_every``-th robot
  asks for the slow model on every frame (so the cloud is busy), the others use the edge's selector.

Faults, at fixed shares of the run: a Serve replica is killed (SIGKILL; Ray starts a new one), the router link
is cut, and an edge is restarted (SIGTERM, then started again). Each waits for the one before it to recover
(the replacement replica serving, the link redialled, the edge ready), and the robots stream until
``RECOVERY_WINDOW_S`` after the last recovery even where that runs past ``duration_s``: a slow recovery (a
loaded machine) lengthens the run rather than leaving a fault unobserved. The report gives per-robot latency
and answered share, each edge's and each replica's answers, and for each fault the time to recover.

A frame is *failed* when the edge answered it with an error; it is *lost* when no answer came (the router link
was down, the robot's edge was leaving, or the edge's one-frame slot replaced it with a newer frame): Zenoh's
frames are a stream, and a robot wants the newest one answered, not every one.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import os
import secrets
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import Counter
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from loadtest.generator import Load, Record, write_records_csv
from loadtest.stream import Frame

__all__ = ["FleetConfig", "TcpRelay", "format_fleet", "robot_names", "run_fleet"]

#: when each fault happens, as a share of the run's duration
FAULT_AT = {"replica": 0.25, "link": 0.5, "edge": 0.65}
#: seconds after a fault in which its cost to the robots is counted, and for which the robots go on streaming
#: after the last fault has recovered
RECOVERY_WINDOW_S = 15.0


@dataclass(frozen=True)
class FleetConfig:
    robots: int = 20
    rate: float = 1.0
    duration_s: float = 60.0
    replicas: int = 2
    edges: int = 2
    slow_every: int = 2
    faults: bool = True
    frames: int = 16
    group: str = "site"
    startup_timeout_s: float = 300.0

    def __post_init__(self) -> None:
        if self.robots < 1 or self.edges < 1 or self.replicas < 1:
            raise ValueError("a fleet needs at least one robot, one edge and one replica")
        if self.faults and self.edges < 2:
            raise ValueError("the edge restart needs a second edge to take over its robots")
        if not (self.rate > 0 and math.isfinite(self.rate)) or not self.duration_s > 0:
            raise ValueError("rate and duration must be > 0")
        if self.slow_every < 0:
            raise ValueError("slow_every must be >= 0 (0: no robot asks for the slow model)")


def robot_names(n: int) -> list[str]:
    return [f"robot{i:02d}" for i in range(n)]


def edge_names(n: int) -> list[str]:
    return [f"edge-{chr(ord('a') + i)}" if n <= 26 else f"edge-{i}" for i in range(n)]


class TcpRelay:
    """A TCP relay from ``127.0.0.1:port`` to ``target``, in threads; :meth:`cut` resets every connection."""

    def __init__(self, target: tuple[str, int]) -> None:
        self.target = target
        self._server = socket.create_server(("127.0.0.1", 0))
        self.port = int(self._server.getsockname()[1])
        self._conns: list[socket.socket] = []
        self._lock = threading.Lock()
        self._closed = False
        self.accepted = 0
        self._thread = threading.Thread(target=self._accept, name="router-link", daemon=True)

    def start(self) -> TcpRelay:
        self._thread.start()
        return self

    def _accept(self) -> None:
        while not self._closed:
            try:
                client, _ = self._server.accept()
            except OSError:
                return
            try:
                upstream = socket.create_connection(self.target, timeout=5)
                upstream.settimeout(None)
            except OSError:
                client.close()
                continue
            with self._lock:
                self._conns += [client, upstream]
                self.accepted += 1
            for a, b in ((client, upstream), (upstream, client)):
                threading.Thread(target=self._pump, args=(a, b), daemon=True).start()

    @staticmethod
    def _pump(src: socket.socket, dst: socket.socket) -> None:
        with contextlib.suppress(OSError):
            while data := src.recv(65536):
                dst.sendall(data)
        for s in (src, dst):
            with contextlib.suppress(OSError):
                s.shutdown(socket.SHUT_RDWR)

    def cut(self) -> int:
        """Reset every open connection (RST, as a dead link); returns how many were cut."""
        with self._lock:
            conns, self._conns = self._conns, []
        for s in conns:
            with contextlib.suppress(OSError):
                s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, b"\x01\x00\x00\x00\x00\x00\x00\x00")
                s.close()
        return len(conns) // 2

    def close(self) -> None:
        self._closed = True
        with contextlib.suppress(OSError):
            self._server.close()
        self.cut()


@dataclass
class _Procs:
    logs: Path
    procs: dict[str, subprocess.Popen[bytes]] = field(default_factory=dict)
    files: list[Any] = field(default_factory=list)

    def start(self, name: str, args: Sequence[str], env: dict[str, str]) -> subprocess.Popen[bytes]:
        log = open(self.logs / f"{name}.log", "ab")  # noqa: SIM115 - closed in stop_all
        self.files.append(log)
        proc = subprocess.Popen([sys.executable, *args], env={**os.environ, **env}, stdout=log,
                                stderr=subprocess.STDOUT)
        self.procs[name] = proc
        return proc

    def stop(self, name: str, timeout: float = 30.0) -> int | None:
        from serving.local import stop_process

        proc = self.procs.pop(name, None)
        return None if proc is None else stop_process(proc, timeout=timeout)

    def stop_all(self) -> None:
        for name in reversed(list(self.procs)):
            self.stop(name, timeout=60.0)
        for f in self.files:
            f.close()


def _zenoh_config(connect: str) -> Any:
    from serving.zenoh_util import ZenohSettings, make_config

    return make_config(ZenohSettings("client", connect=(connect,)))


def _wait_router(port: int, proc: subprocess.Popen[bytes], timeout: float = 30.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"the zenoh router on port {port} exited with code {proc.returncode}")
        with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", port), timeout=0.5):
            return
        time.sleep(0.1)
    raise TimeoutError(f"the zenoh router on port {port} did not listen within {timeout:.0f} s")


def _probe_replica(url: str, token: str, frame: Frame) -> str | None:
    import httpx

    with contextlib.suppress(httpx.HTTPError, ValueError, KeyError):
        r = httpx.post(f"{url}/v1/infer", content=frame.data, timeout=5.0,
                       headers={"content-type": frame.content_type, "authorization": f"Bearer {token}"})
        if r.status_code == 200:
            return str(r.json()["replica"])
    return None


@contextlib.contextmanager
def _fleet(cfg: FleetConfig, out: Path) -> Iterator[dict[str, Any]]:
    """Routers, relay, cloud and edges up and ready; everything stopped when the block ends."""
    from serving.local import free_port, wait_ready

    logs = out / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    procs = _Procs(logs)
    relay: TcpRelay | None = None
    token = secrets.token_urlsafe(24)
    try:
        pa, pb, pc = free_port(), free_port(), free_port()
        router = ["-m", "serving.router", "--no-multicast-scouting", "--listen"]
        ra = procs.start("router-a", [*router, f"tcp/127.0.0.1:{pa}"], {})
        _wait_router(pa, ra)
        relay = TcpRelay(("127.0.0.1", pa)).start()
        rb = procs.start("router-b", [*router, f"tcp/127.0.0.1:{pb}", "--connect", f"tcp/127.0.0.1:{relay.port}"],
                         {})
        _wait_router(pb, rb)
        cloud_url = f"http://127.0.0.1:{pc}"
        cloud = procs.start("cloud", ["-m", "cloud_server", "--engine", "ray", "--replicas", str(cfg.replicas),
                                      "--num-cpus", str(max(2, cfg.replicas))],
                            {"EDGECLOUD_CLOUD_TOKEN": token, "EDGECLOUD_CLOUD_HOST": "127.0.0.1",
                             "EDGECLOUD_CLOUD_PORT": str(pc), "EDGECLOUD_CLOUD_LOG_LEVEL": "warning"})
        wait_ready(f"{cloud_url}/readyz", cfg.startup_timeout_s, cloud)
        edges: dict[str, dict[str, str]] = {}
        for name in edge_names(cfg.edges):
            port = free_port()
            edges[name] = {
                "EDGECLOUD_EDGE_CLOUD_URL": cloud_url, "EDGECLOUD_EDGE_CLOUD_TOKEN": token,
                "EDGECLOUD_EDGE_HOST": "127.0.0.1", "EDGECLOUD_EDGE_PORT": str(port),
                "EDGECLOUD_EDGE_LOG_LEVEL": "warning", "EDGECLOUD_EDGE_THREADS": "1",
                "EDGECLOUD_EDGE_DECODE_WORKERS": "1", "EDGECLOUD_EDGE_ZENOH_ENABLED": "true",
                "EDGECLOUD_EDGE_ZENOH_MODE": "client",
                "EDGECLOUD_EDGE_ZENOH_CONNECT": json.dumps([f"tcp/127.0.0.1:{pb}"]),
                "EDGECLOUD_EDGE_FLEET_GROUP": cfg.group, "EDGECLOUD_EDGE_NAME": name}
            procs.start(name, ["-m", "edge_client"], edges[name])
        for name, env in edges.items():
            wait_ready(f"http://127.0.0.1:{env['EDGECLOUD_EDGE_PORT']}/readyz", cfg.startup_timeout_s,
                       procs.procs[name])
        yield {"procs": procs, "relay": relay, "token": token, "cloud_url": cloud_url, "edges": edges,
               "robot_router": f"tcp/127.0.0.1:{pa}"}
    finally:
        procs.stop_all()
        if relay is not None:
            relay.close()


def _until_answered(sessions: dict[str, Any], frames: Sequence[Frame], timeout: float = 120.0) -> None:
    """Each robot sends until one frame is answered: routes through both routers exist, edges own robots."""
    from loadtest.zenoh_load import run_zenoh_load

    async def one(robot: str, session: Any) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            recs = await run_zenoh_load(session, robot, frames[:1], Load.closed(1, count=1), run="warmup",
                                        answer_timeout=2.0)
            if any(r.status == 200 for r in recs):
                return
        raise TimeoutError(f"{robot}: no answer through the routers within {timeout:.0f} s")

    async def main() -> None:
        await asyncio.gather(*(one(r, s) for r, s in sessions.items()))

    asyncio.run(main())


def run_fleet(cfg: FleetConfig, out: str | Path, frames: Sequence[Frame]) -> dict[str, Any]:
    """Run the fleet experiment; writes ``report.json`` and ``requests.csv`` into ``out``, returns the report."""
    import zenoh

    from edge_client.fleet import owner_of
    from loadtest.zenoh_load import run_zenoh_load
    from scenarios.report import write_json

    if not frames:
        raise ValueError("no frames to stream")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    robots = robot_names(cfg.robots)
    t_setup = time.perf_counter()
    with _fleet(cfg, out) as fl:
        setup_s = time.perf_counter() - t_setup
        sessions: dict[str, Any] = {}
        try:  # every session opened is closed (a process with an open session hangs at exit)
            for r in robots:
                sessions[r] = zenoh.open(_zenoh_config(fl["robot_router"]))
            _until_answered(sessions, frames)
            events: list[dict[str, Any]] = []
            replicas_before: set[str] = set()
            t0 = time.perf_counter()

            def at(share: float) -> float:
                return t0 + share * cfg.duration_s

            # the streams end at t0 + duration_s, or a recovery window after the last fault's recovery if
            # that is later (set when the faults are done)
            end_at: list[float] = []

            def fault_thread() -> None:
                try:
                    _faults(cfg, fl, frames[0], t0, at, events, replicas_before)
                except Exception as exc:  # recorded: the report says which fault did not happen
                    events.append({"fault": "error", "t_s": time.perf_counter() - t0, "error": repr(exc)})
                finally:
                    last = time.perf_counter() + RECOVERY_WINDOW_S if cfg.faults else -math.inf
                    end_at.append(max(t0 + cfg.duration_s, last))

            def stop() -> bool:
                return bool(end_at) and time.perf_counter() >= end_at[0]

            # the arrivals are drawn for the longest run the faults' own timeouts allow; stop() ends it
            longest = cfg.duration_s + _FAULT_TIMEOUTS_S + cfg.startup_timeout_s + RECOVERY_WINDOW_S

            faults = threading.Thread(target=fault_thread, name="faults", daemon=True)

            async def stream() -> list[list[Record]]:
                faults.start()
                return await asyncio.gather(*(
                    run_zenoh_load(sessions[r], r, frames, Load.open(cfg.rate, duration=longest, seed=i),
                                   run=r, t0=t0, answer_timeout=10.0, stop=stop,
                                   params={"policy": "slow"} if cfg.slow_every and i % cfg.slow_every == 0 else {})
                    for i, r in enumerate(robots)))

            per_robot = asyncio.run(stream())
            faults.join(timeout=cfg.startup_timeout_s)
        finally:
            for s in sessions.values():
                s.close()
    records = [rec for recs in per_robot for rec in recs]
    owners = {r: owner_of(r, edge_names(cfg.edges)) for r in robots}
    report = summarize(cfg, records, events, owners, setup_s=setup_s)
    write_json(report, out / "report.json")
    write_records_csv(out / "requests.csv", records)
    return report


#: how long the fault thread waits for Ray's replacement replica, and for the router link's redial (the
#: edge's restart waits up to ``startup_timeout_s``)
_REPLACEMENT_TIMEOUT_S = 120.0
_REDIAL_TIMEOUT_S = 60.0
_FAULT_TIMEOUTS_S = 5.0 + _REPLACEMENT_TIMEOUT_S + _REDIAL_TIMEOUT_S


def _faults(cfg: FleetConfig, fl: dict[str, Any], frame: Frame, t0: float, at: Any,
            events: list[dict[str, Any]], replicas_before: set[str]) -> None:
    """The three faults, each at its time (runs in a thread while the robots stream)."""
    if not cfg.faults:
        return
    procs: _Procs = fl["procs"]

    def sleep_until(t: float) -> None:
        time.sleep(max(0.0, t - time.perf_counter()))

    sleep_until(at(FAULT_AT["replica"]))
    # the replicas serving now: probe until two are seen (or a few seconds)
    deadline = time.perf_counter() + 5.0
    while len(replicas_before) < cfg.replicas and time.perf_counter() < deadline:
        if (r := _probe_replica(fl["cloud_url"], fl["token"], frame)) is not None:
            replicas_before.add(r)
    victim = sorted(replicas_before)[0]
    t_kill = time.perf_counter()
    os.kill(int(victim.rsplit("-", 1)[1]), signal.SIGKILL)
    new = None
    while new is None and time.perf_counter() - t_kill < _REPLACEMENT_TIMEOUT_S:
        r = _probe_replica(fl["cloud_url"], fl["token"], frame)
        if r is not None and r not in replicas_before:
            new = r
        else:
            time.sleep(0.25)
    events.append({"fault": "replica", "t_s": t_kill - t0, "killed": victim, "replacement": new,
                   "replacement_s": None if new is None else time.perf_counter() - t_kill})

    sleep_until(at(FAULT_AT["link"]))
    t_cut = time.perf_counter()
    cut = fl["relay"].cut()
    accepted = fl["relay"].accepted
    while fl["relay"].accepted == accepted and time.perf_counter() - t_cut < _REDIAL_TIMEOUT_S:
        time.sleep(0.02)
    events.append({"fault": "link", "t_s": t_cut - t0, "connections_cut": cut,
                   "redial_s": None if fl["relay"].accepted == accepted else time.perf_counter() - t_cut})

    sleep_until(at(FAULT_AT["edge"]))
    name = edge_names(cfg.edges)[-1]
    t_stop = time.perf_counter()
    code = procs.stop(name)
    stopped = time.perf_counter()
    procs.start(name, ["-m", "edge_client"], fl["edges"][name])
    from serving.local import wait_ready

    wait_ready(f"http://127.0.0.1:{fl['edges'][name]['EDGECLOUD_EDGE_PORT']}/readyz", cfg.startup_timeout_s,
               procs.procs[name])
    events.append({"fault": "edge", "t_s": t_stop - t0, "edge": name, "exit_code": code,
                   "stop_s": stopped - t_stop, "ready_again_s": time.perf_counter() - t_stop})


def _pct(xs: Sequence[float], q: float) -> float | None:
    return float(np.percentile(xs, q)) if len(xs) else None


def summarize(cfg: FleetConfig, records: Sequence[Record], events: Sequence[dict[str, Any]],
              owners: dict[str, str | None], *, setup_s: float = math.nan) -> dict[str, Any]:
    """The fleet report: per robot, per edge, per replica, per fault."""
    by_robot: dict[str, list[Record]] = {}
    for rec in records:
        by_robot.setdefault(rec.run, []).append(rec)
    robots: list[dict[str, Any]] = []
    shares: list[float] = []
    for robot, recs in sorted(by_robot.items()):
        ok = [r for r in recs if r.status == 200]
        lat = [1e3 * r.latency_s for r in ok]
        shares.append(len(ok) / len(recs))
        robots.append({
            "robot": robot, "policy": next((r.policy for r in ok if r.policy), None), "home_edge": owners.get(robot),
            "sent": len(recs), "answered": len(ok), "answered_share": len(ok) / len(recs) if recs else 0.0,
            "failed": sum(1 for r in recs if r.status not in (0, 200)),
            "lost": sum(1 for r in recs if r.status == 0),
            "slow": sum(1 for r in ok if r.model == "slow"), "degraded": sum(1 for r in ok if r.degraded),
            "p50_ms": _pct(lat, 50), "p99_ms": _pct(lat, 99),
            "edges": dict(Counter(r.edge for r in ok if r.edge))})
    ok_all = [r for r in records if r.status == 200]
    t_end = max((r.sent_s + (r.latency_s if r.status == 200 else 0.0) for r in records), default=0.0)
    edges = {e: {"answers": n, "per_s": n / t_end if t_end else None}
             for e, n in sorted(Counter(r.edge for r in ok_all if r.edge).items())}
    replicas: dict[str, dict[str, Any]] = {}
    for rep, n in sorted(Counter(r.replica for r in ok_all if r.replica).items()):
        times = [r.sent_s for r in ok_all if r.replica == rep]
        span = max(times) - min(times) if len(times) > 1 else 0.0
        replicas[rep] = {"answers": n, "first_s": min(times), "last_s": max(times),
                         "per_s": n / span if span > 0 else None}
    first = min((float(e["t_s"]) for e in events), default=max((r.sent_s for r in records), default=0.0))
    before = sum(1 for r in records if r.status == 0 and r.sent_s < first)
    baseline = before / (first * max(1, len(by_robot))) if first > 0 else 0.0
    faults = [dict(e) | _recovery(e, records, owners, baseline) for e in events]
    lat_all = [1e3 * r.latency_s for r in ok_all]
    return {
        "config": asdict(cfg), "setup_s": setup_s, "baseline_lost_per_robot_s": baseline,
        "totals": {"sent": len(records), "answered": len(ok_all),
                   "failed": sum(1 for r in records if r.status not in (0, 200)),
                   "lost": sum(1 for r in records if r.status == 0),
                   "slow": sum(1 for r in ok_all if r.model == "slow"),
                   "degraded": sum(1 for r in ok_all if r.degraded),
                   "degraded_reasons": dict(Counter((r.degraded_reason or "").split(":")[0] for r in ok_all
                                                    if r.degraded)),
                   "p50_ms": _pct(lat_all, 50), "p99_ms": _pct(lat_all, 99),
                   "min_answered_share": min(shares, default=0.0), "max_answered_share": max(shares, default=0.0)},
        "robots": robots, "edges": edges, "replicas": replicas, "faults": faults}


def _recovery(event: dict[str, Any], records: Sequence[Record], owners: dict[str, str | None],
              baseline_lost_per_robot_s: float) -> dict[str, Any]:
    """What the fault did to the affected robots' streams: the frames lost, degraded and failed in the
    ``RECOVERY_WINDOW_S`` after it (with the loss expected in that time without a fault, from the time before
    the first fault), and the time to service restored: from the fault to the send time of the first frame
    after it that was answered (for the replica's fault: answered by the cloud; for the edge's: by another
    edge)."""
    t = float(event["t_s"])
    kind = event["fault"]
    if kind == "edge":
        affected = {r for r, o in owners.items() if o == event["edge"]}
    else:
        affected = {rec.run for rec in records}
    after = [r for r in records if r.run in affected and r.sent_s >= t]
    window = [r for r in after if r.sent_s < t + RECOVERY_WINDOW_S]
    good = [r for r in after if r.status == 200 and not r.degraded
            and (kind != "replica" or r.model == "slow") and (kind != "edge" or r.edge != event["edge"])]
    out: dict[str, Any] = {"affected_robots": len(affected), "lost_15s": sum(1 for r in window if r.status == 0),
                           "expected_lost_15s": baseline_lost_per_robot_s * RECOVERY_WINDOW_S * len(affected),
                           "degraded_15s": sum(1 for r in window if r.status == 200 and r.degraded),
                           "failed_15s": sum(1 for r in window if r.status not in (0, 200)),
                           "restored_s": min((r.sent_s - t for r in good), default=None)}
    if kind == "edge":
        back_at = t + float(event.get("ready_again_s", 0.0))
        out["taken_over_by"] = dict(Counter(r.edge for r in after if r.status == 200 and r.edge
                                            and r.edge != event["edge"]))
        rejoin = [r.sent_s for r in after if r.sent_s >= back_at and r.status == 200 and r.edge == event["edge"]]
        out["home_again_s"] = min(rejoin) - t if rejoin else None
    return out


def _num(v: float | None, fmt: str = ".0f") -> str:
    return "n/a" if v is None else format(v, fmt)


def _fault_line(f: dict[str, Any]) -> str:
    kind = f["fault"]
    if kind == "replica":
        what = f"killed {f['killed']}, replacement serving after {_num(f['replacement_s'], '.1f')} s"
    elif kind == "link":
        what = f"{f['connections_cut']} connection(s) reset, redialled after {_num(f['redial_s'], '.2f')} s"
    elif kind == "edge":
        what = (f"{f['edge']} stopped in {f['stop_s']:.1f} s, ready again after {f['ready_again_s']:.1f} s; its "
                f"robots taken over by {f.get('taken_over_by')}, home again after "
                f"{_num(f.get('home_again_s'), '.1f')} s")
    else:
        return f"fault {kind} at {f['t_s']:.1f} s: {f.get('error')}"
    return (f"fault {kind} at {f['t_s']:.1f} s: {what}; {f['affected_robots']} robots served again after "
            f"{_num(f['restored_s'], '.2f')} s; in the next {RECOVERY_WINDOW_S:g} s {f['lost_15s']} lost "
            f"(without a fault {f['expected_lost_15s']:.1f}), {f['degraded_15s']} degraded, {f['failed_15s']} failed")


def format_fleet(report: dict[str, Any]) -> str:
    """The per-robot table, then edges, replicas and faults."""
    t = report["totals"]
    lines = [f"{'robot':<9} {'policy':<18} {'home':<7} {'sent':>5} {'answered':>9} {'share':>6} {'lost':>5} "
             f"{'failed':>6} {'slow':>5} {'degr':>5} {'p50 ms':>7} {'p99 ms':>7}  answered by"]
    for r in report["robots"]:
        by = ", ".join(f"{e} {n}" for e, n in sorted(r["edges"].items()))
        lines.append(f"{r['robot']:<9} {r['policy'] or 'n/a':<18} {r['home_edge'] or 'n/a':<7} {r['sent']:>5} "
                     f"{r['answered']:>9} {r['answered_share']:>6.1%} {r['lost']:>5} {r['failed']:>6} "
                     f"{r['slow']:>5} {r['degraded']:>5} {_num(r['p50_ms']):>7} {_num(r['p99_ms']):>7}  {by}")
    lines.append(f"all: {t['sent']} sent, {t['answered']} answered ({t['answered'] / max(1, t['sent']):.1%}), "
                 f"{t['lost']} lost, {t['failed']} failed, {t['slow']} slow, {t['degraded']} degraded "
                 f"{t['degraded_reasons'] or ''}; p50 {_num(t['p50_ms'])} ms, p99 {_num(t['p99_ms'])} ms; "
                 f"answered share per robot {t['min_answered_share']:.1%} to {t['max_answered_share']:.1%}")
    lines.append("edges: " + "; ".join(f"{e} {v['answers']} answers" for e, v in report["edges"].items()))
    lines.append("replicas: " + "; ".join(
        f"{k} {v['answers']} answers ({_num(v['per_s'], '.1f')}/s, {v['first_s']:.0f}-{v['last_s']:.0f} s)"
        for k, v in report["replicas"].items()))
    lines += [_fault_line(f) for f in report["faults"]]
    return "\n".join(lines)
