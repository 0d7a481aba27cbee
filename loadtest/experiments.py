"""Experiments on the two-host testbed: the measured-cost loop against link bandwidth and against offered
load, and faults.

``bandwidth_sweep`` shapes the edge's uplink to each rate in turn (generous to tight) and runs the same
held-out stream through the edge once per policy, so that each setting has its own Fast, Slow and Selector
figures with the cost the link really imposed. ``congestion`` keeps one shaped uplink and raises the offered
load past what that link can carry to the cloud: the selector's congestion-aware ``c_slow`` should rise with
the calls in flight, its slow share fall, and no frame be refused. ``faults`` runs a steady open-loop load
through the edge and, during it, cuts the link, kills the cloud, and floods the cloud with other clients,
recording what every request got and when the edge changed its mind.
"""

from __future__ import annotations

import asyncio
import math
import sys
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from loadtest.generator import Load, Record, run_load
from loadtest.report import analyze, na
from loadtest.stream import FrameSet
from loadtest.testbed import Testbed, parse_rate, rates_in_order
from selector import RewardWeights

__all__ = ["bandwidth_sweep", "congestion", "faults"]


def bandwidth_sweep(tb: Testbed, token: str, frames: FrameSet, rates: Sequence[str], *,
                    policies: dict[str, dict[str, str]], lam: float, load: Load, warmup: int = 5,
                    timeout: float = 30.0, quiet: bool = True) -> dict[str, Any]:
    """Per rate (``None`` is the unshaped link): every policy's report figures and the edge's ``c_slow``."""
    from loadtest.live import live_runs

    weights = RewardWeights.from_lambda(lam)
    settings = []
    y_slow = None
    for rate in rates:
        tb.shape(rate)
        t = time.perf_counter()
        # a few slow calls first, so that the edge's c_slow reflects this link before the runs
        asyncio.run(run_load(f"{tb.edge_url}/v1/infer", frames.frames, Load.closed(1, count=warmup),
                             params={"policy": "slow"}, timeout=timeout))
        runs, ys, _ = live_runs(tb.edge_url, tb.cloud_url, token, frames.frames, load, policies, warmup=warmup,
                                timeout=timeout, quiet=quiet)
        y_slow = ys if y_slow is None else y_slow
        rep = analyze(runs, frames.truth, y_slow, weights)
        fixed = {k: rep["policies"][k]["mean_reward"] for k in ("fast", "slow") if k in rep["policies"]}
        best = max(fixed, key=lambda k: fixed[k]) if fixed else None
        row = {"rate": rate or "unshaped", "rate_bps": parse_rate(rate) if rate else None,
               "qdisc": tb.qdisc(), "seconds": time.perf_counter() - t, "best_fixed": best,
               "policies": rep["policies"], "headline": rep["headline"]}
        settings.append(row)
        sel = {k: v for k, v in rep["policies"].items() if k.startswith("selector")}
        print(f"{row['rate']:>9}: " + ", ".join(
            f"{k} {100 * v['slow_share']:.0f}% slow, c_slow {_ms(v['mean_c_slow_ms'])}" for k, v in sel.items())
            + f"; best fixed {best}", file=sys.stderr)
    tb.shape(None)
    return {"lam": lam, "weights": weights.to_dict(), "frames": frames.describe(), "load": load.describe(),
            "settings": settings}


def _ms(x: float | None) -> str:
    return "inf" if x is None else f"{x:.0f} ms"


def format_sweep(res: dict[str, Any]) -> str:
    lines = [f"lambda = {res['lam']:g}; {res['frames']['frames']} frames of {res['frames']['mean_bytes'] / 1e3:.0f} kB "
             "per policy and setting; reward per frame (Eq. 1, loss against ground truth)",
             f"{'uplink':>9} {'policy':<22} {'slow share':>10} {'c_slow ms':>9} {'cost ms':>8} {'mean loss':>10} "
             f"{'reward/frame':>13} {'degraded':>8}"]
    for s in res["settings"]:
        for k, v in s["policies"].items():
            c = "n/a" if k == "oracle" else _ms(v["mean_c_slow_ms"])
            lines.append(f"{s['rate']:>9} {k:<22} {100 * v['slow_share']:>9.1f}% {c:>9} "
                         f"{1e3 * v['mean_cost']:>8.1f} {v['mean_loss']:>10.6f} {v['mean_reward']:>13.4e} "
                         f"{v['degraded']:>8}")
        sel = [k for k in s["policies"] if k.startswith("selector")]
        if s["best_fixed"]:
            b = s["policies"][s["best_fixed"]]["mean_reward"]
            for k in sel:
                r = s["policies"][k]["mean_reward"]
                lines.append(f"{'':>9} {k} vs best fixed ({s['best_fixed']}): {100 * (r - b) / abs(b):+.2f}%")
    return "\n".join(lines)


def plot_sweep(res: dict[str, Any], path: str | Path) -> Path:
    from scenarios.plots import policy_colours, pyplot, save_figure

    plt = pyplot()
    rows = [s for s in res["settings"] if s["rate_bps"]]
    x = [s["rate_bps"] / 1e6 for s in rows]
    names = list(rows[0]["policies"]) if rows else []
    colours = policy_colours(names)
    fig, (a1, a2, a3) = plt.subplots(1, 3, figsize=(15, 4.2), dpi=120)
    for k in names:
        if k == "oracle":
            continue
        a1.plot(x, [100 * s["policies"][k]["slow_share"] for s in rows], "o-", color=colours[k], label=k)
        a2.plot(x, [s["policies"][k]["mean_c_slow_ms"] or math.nan for s in rows], "o-", color=colours[k], label=k)
    for k in names:
        a3.plot(x, [s["policies"][k]["mean_reward"] for s in rows], "o--" if k == "oracle" else "o-",
                color=colours[k], label=k)
    for a, label in ((a1, "slow-call share (%)"), (a2, "edge's measured c_slow (ms)"), (a3, "reward per frame")):
        a.set_xscale("log")
        a.set_xlabel("uplink bandwidth (Mbit/s, tbf)")
        a.set_ylabel(label)
        a.grid(alpha=0.3, which="both")
        a.legend(fontsize=7)
    a2.set_yscale("log")
    fig.suptitle(f"the measured-cost loop on a shaped link, lambda = {res['lam']:g}")
    return save_figure(fig, path)


# -- congestion -----------------------------------------------------------------------------------------------


def congestion(tb: Testbed, token: str, frames: FrameSet, rates: Sequence[float], *, bandwidth: str,
               policies: dict[str, dict[str, str]], lam: float, seconds: float, warmup: int = 5,
               timeout: float = 30.0) -> dict[str, Any]:
    """The uplink shaped to ``bandwidth``; per offered rate (open loop, Poisson, ``seconds`` long but at least
    one pass over the frames, the same arrivals for every policy), each policy's figures, with its refusals,
    failures and frames shed to the fast tier counted from what every request got."""
    from loadtest.reference import slow_reference

    weights = RewardWeights.from_lambda(lam)
    url = f"{tb.edge_url}/v1/infer"
    tb.shape(bandwidth)
    y_slow, _ = asyncio.run(slow_reference(tb.cloud_url, token, frames.frames, timeout=timeout))
    steps = []
    for k, rate in enumerate(rates):
        n = max(len(frames.frames), round(rate * seconds))  # every frame at least once (the report's oracle)
        runs: dict[str, list[Record]] = {}
        for name, params in policies.items():
            asyncio.run(run_load(url, frames.frames, Load.closed(1, count=warmup), params=params, timeout=timeout))
            runs[name] = asyncio.run(run_load(url, frames.frames, Load.open(rate, count=n, seed=100 + k), run=name,
                                              params=params, timeout=timeout))
        rep = analyze(runs, frames.truth, y_slow, weights)
        row: dict[str, Any] = {"rate": rate, "requests": n, "policies": {}}
        for name, recs in runs.items():
            p = rep["policies"][name]
            row["policies"][name] = {
                **{f: p[f] for f in ("sent", "answered", "degraded", "slow_share", "mean_c_slow_ms", "mean_cost",
                                     "mean_loss", "mean_reward", "latency_ms_p50", "latency_ms_p99")},
                "refused": sum(r.status == 503 for r in recs), "failed": sum(r.status == 0 for r in recs),
                "other_status": sum(r.status not in (0, 200, 503) for r in recs),
                "shed": sum((r.reason or "").startswith("shed") for r in recs)}
        steps.append(row)
        print(f"{rate:>6g} req/s: " + ", ".join(
            f"{name} {100 * v['slow_share']:.0f}% slow, c_slow {_ms(v['mean_c_slow_ms'])}, {v['refused']} refused"
            for name, v in row["policies"].items()), file=sys.stderr)
    tb.shape(None)
    res = {"lam": lam, "weights": weights.to_dict(), "bandwidth": bandwidth, "bandwidth_bps": parse_rate(bandwidth),
           "seconds": seconds, "frames": frames.describe(), "policies": {k: dict(v) for k, v in policies.items()},
           "steps": steps}
    return res | {"checks": congestion_checks(res)}


def congestion_checks(res: dict[str, Any]) -> dict[str, Any]:
    """What the run shows, per selector: its slow share against the rate (non-increasing, within one frame's
    share of noise), its mean c_slow against the rate (rising), reward above Fast's at every rate; and, for
    every policy, no request refused or lost."""
    steps = res["steps"]
    every = [v for s in steps for v in s["policies"].values()]
    out: dict[str, Any] = {"refused": sum(v["refused"] for v in every),
                           "failed": sum(v["failed"] + v["other_status"] for v in every), "selectors": {}}
    for name in (k for k in steps[0]["policies"] if k.startswith("selector")):
        share = [s["policies"][name]["slow_share"] for s in steps]
        c = [s["policies"][name]["mean_c_slow_ms"] for s in steps]
        noise = [1.0 / max(1, s["policies"][name]["answered"]) for s in steps]
        above = [s["policies"][name]["mean_reward"] > s["policies"]["fast"]["mean_reward"]
                 for s in steps if "fast" in s["policies"]]
        out["selectors"][name] = {
            "slow_share": share, "mean_c_slow_ms": c,
            "share_falls": all(b <= a + 2 * e for a, b, e in zip(share, share[1:], noise[1:], strict=False))
            and share[-1] < share[0],
            "c_slow_rises": all(x is not None for x in c) and c[-1] > c[0],
            "reward_above_fast_at_every_rate": bool(above) and all(above)}
    return out


def format_congestion(res: dict[str, Any]) -> str:
    lines = [f"uplink {res['bandwidth']} (tbf), lambda = {res['lam']:g}; {res['frames']['frames']} frames of "
             f"{res['frames']['mean_bytes'] / 1e3:.0f} kB cycled, open loop, {res['seconds']:g} s per rate and policy",
             f"{'req/s':>6} {'policy':<20} {'answered':>9} {'503':>4} {'failed':>6} {'slow share':>10} {'shed':>5} "
             f"{'c_slow ms':>9} {'cost ms':>8} {'p99 ms':>7} {'mean loss':>10} {'reward/frame':>13}"]
    for s in res["steps"]:
        for k, v in s["policies"].items():
            lines.append(f"{s['rate']:>6g} {k:<20} {v['answered']:>4}/{v['sent']:<4} {v['refused']:>4} "
                         f"{v['failed'] + v['other_status']:>6} {100 * v['slow_share']:>9.1f}% {v['shed']:>5} "
                         f"{_ms(v['mean_c_slow_ms']).replace(' ms', ''):>9} {1e3 * v['mean_cost']:>8.1f} "
                         f"{na(v['latency_ms_p99'], '.0f'):>7} {v['mean_loss']:>10.6f} {v['mean_reward']:>13.4e}")
    ch = res["checks"]
    lines.append(f"refused (503) in all runs: {ch['refused']}; failed or other status: {ch['failed']}")
    for k, c in ch["selectors"].items():
        lines.append(f"{k}: slow share {' -> '.join(f'{100 * x:.0f}%' for x in c['slow_share'])} "
                     f"({'falls' if c['share_falls'] else 'does NOT fall'} as the load rises); mean c_slow "
                     f"{' -> '.join(na(x, '.0f') for x in c['mean_c_slow_ms'])} ms "
                     f"({'rises' if c['c_slow_rises'] else 'does NOT rise'}); reward above Fast's at every rate: "
                     f"{'yes' if c['reward_above_fast_at_every_rate'] else 'NO'}")
    return "\n".join(lines)


def plot_congestion(res: dict[str, Any], path: str | Path) -> Path:
    from scenarios.plots import policy_colours, pyplot, save_figure

    plt = pyplot()
    steps = res["steps"]
    x = [s["rate"] for s in steps]
    names = list(steps[0]["policies"]) if steps else []
    colours = policy_colours(names)
    fig, (a1, a2, a3) = plt.subplots(1, 3, figsize=(15, 4.2), dpi=120)
    for k in names:
        a1.plot(x, [100 * s["policies"][k]["slow_share"] for s in steps], "o-", color=colours[k], label=k)
        a2.plot(x, [s["policies"][k]["mean_c_slow_ms"] or math.nan for s in steps], "o-", color=colours[k], label=k)
        a3.plot(x, [s["policies"][k]["mean_reward"] for s in steps], "o-", color=colours[k], label=k)
    for a, label in ((a1, "slow-call share (%)"), (a2, "edge's c_slow at decision (ms)"), (a3, "reward per frame")):
        a.set_xscale("log")
        a.set_xticks(x, [f"{v:g}" for v in x], minor=False)
        a.set_xticks([], minor=True)
        a.set_xlabel("offered load (requests/s, open loop)")
        a.set_ylabel(label)
        a.grid(alpha=0.3)
        a.legend(fontsize=7)
    fig.suptitle(f"the selector as the load shedder: uplink {res['bandwidth']}, lambda = {res['lam']:g}")
    return save_figure(fig, path)


# -- faults ---------------------------------------------------------------------------------------------------


def _edge_rss_kb(tb: Testbed) -> int | None:
    edge = tb.procs[-1]
    try:
        for line in Path(f"/proc/{edge.pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def faults(tb: Testbed, token: str, frames: FrameSet, *, rate: float = 10.0, phase_s: float = 15.0,
           params: dict[str, str] | None = None, flood_clients: int = 16, timeout: float = 10.0,
           soak_s: float = 0.0) -> dict[str, Any]:
    """An open-loop run at ``rate`` with, in turn: the link cut, the cloud killed (then restarted), the cloud
    flooded by ``flood_clients`` other clients; ``phase_s`` seconds of fault and of recovery each. With
    ``soak_s`` > 0, a final steady phase of that length during which the edge's memory is sampled."""
    import httpx

    params = params or {"policy": "selector"}
    flood_stop = threading.Event()

    def flood() -> None:
        async def one_client() -> None:
            async with httpx.AsyncClient(timeout=30) as c:
                k = 0
                while not flood_stop.is_set():
                    f = frames.frames[k % len(frames.frames)]
                    k += 1
                    try:
                        await c.post(f"{tb.cloud_url}/v1/infer", content=f.data,
                                     headers={"content-type": f.content_type, "authorization": f"Bearer {token}"})
                    except httpx.HTTPError:
                        await asyncio.sleep(0.05)

        async def all_clients() -> None:
            await asyncio.gather(*(one_client() for _ in range(flood_clients)))

        asyncio.run(all_clients())

    flooder: list[threading.Thread] = []

    def flood_on() -> None:
        flood_stop.clear()
        th = threading.Thread(target=flood, name="cloud-flood", daemon=True)
        th.start()
        flooder.append(th)

    def flood_off() -> None:
        flood_stop.set()
        for th in flooder:
            th.join(timeout=60)

    def cloud_back() -> None:
        from serving.local import wait_ready

        wait_ready(f"{tb.cloud_url}/readyz", 180, tb.start_cloud())

    plan: list[tuple[str, Callable[[], None], Callable[[], None]]] = [
        ("link cut", lambda: tb.set_link(False), lambda: tb.set_link(True)),
        ("cloud killed", tb.kill_cloud, cloud_back),
        ("cloud flooded", flood_on, flood_off)]
    total = phase_s * (1 + 2 * len(plan)) + soak_s
    events: list[dict[str, Any]] = []
    rss: list[tuple[float, int]] = []
    t0 = [0.0]

    def control() -> None:
        time.sleep(phase_s)  # steady state first
        for name, start, stop in plan:
            events.append({"fault": name, "kind": "start", "t": time.perf_counter() - t0[0]})
            start()
            time.sleep(phase_s)
            events.append({"fault": name, "kind": "stop", "t": time.perf_counter() - t0[0]})
            stop()
            events.append({"fault": name, "kind": "recovered_infra", "t": time.perf_counter() - t0[0]})
            time.sleep(phase_s)

    def sample_rss() -> None:
        while time.perf_counter() - t0[0] < total:
            v = _edge_rss_kb(tb)
            if v is not None:
                rss.append((time.perf_counter() - t0[0], v))
            time.sleep(1.0)

    async def drive() -> list[Record]:
        return await run_load(f"{tb.edge_url}/v1/infer", frames.frames, Load.open(rate, duration=total, seed=5),
                              run="faults", params=params, timeout=timeout, origin=t0[0])

    t0[0] = time.perf_counter()
    ctl = threading.Thread(target=control, name="faults", daemon=True)
    mem = threading.Thread(target=sample_rss, name="rss", daemon=True)
    ctl.start()
    mem.start()
    try:
        records = asyncio.run(drive())
    finally:
        ctl.join(timeout=total + 240)
        flood_off()
    return fault_figures(records, events, rss, soak_s=soak_s, total_s=total)


def _fallback(r: Record) -> bool:
    return r.ok and (r.degraded or (r.reason or "").startswith("slow tier unreachable"))


def fault_figures(records: Sequence[Record], events: Sequence[dict[str, Any]], rss: Sequence[tuple[float, int]],
                  *, offset: float = 0.0, soak_s: float = 0.0, total_s: float | None = None) -> dict[str, Any]:
    """Counts, and per fault: time from its start to the edge's first fallback, and from the end of the fault
    to the first cloud answer again."""
    answered = [r for r in records if r.ok]
    out: dict[str, Any] = {
        "sent": len(records), "answered": len(answered), "failed": len(records) - len(answered),
        "answered_degraded": sum(1 for r in answered if r.degraded),
        "answered_fast_while_unreachable": sum(1 for r in answered if _fallback(r) and not r.degraded),
        "slow_answers": sum(1 for r in answered if r.model == "slow"),
        "errors": sorted({(r.error or "")[:80] for r in records if not r.ok})[:5], "faults": []}
    by_fault: dict[str, dict[str, float]] = {}
    for e in events:
        by_fault.setdefault(e["fault"], {})[e["kind"]] = e["t"] - offset
    done = sorted(answered, key=lambda r: r.sent_s + r.latency_s)
    for name, ev in by_fault.items():
        start, stop = ev.get("start"), ev.get("recovered_infra", ev.get("stop"))
        if start is None or stop is None:
            continue
        first_fb = next((r.sent_s + r.latency_s for r in done if r.sent_s >= start and _fallback(r)), None)
        first_slow = next((r.sent_s + r.latency_s for r in done if r.sent_s >= stop and r.model == "slow"), None)
        during = [r for r in answered if start <= r.sent_s < stop]
        out["faults"].append({
            "fault": name, "start_s": start, "end_s": stop,
            "requests_during": len(during), "slow_during": sum(1 for r in during if r.model == "slow"),
            "fallbacks_during": sum(1 for r in during if _fallback(r)),
            "p99_ms_during": float(np.quantile([r.latency_s for r in during], 0.99) * 1e3) if during else None,
            "time_to_first_fallback_s": None if first_fb is None else first_fb - start,
            "time_to_first_offload_after_recovery_s": None if first_slow is None else first_slow - stop})
    if rss:
        t = np.array([a for a, _ in rss])
        v = np.array([b for _, b in rss], dtype=float) / 1024
        soak = v[t >= (total_s or t[-1]) - soak_s] if soak_s else v
        slope = float(np.polyfit(t[-len(soak):], soak, 1)[0] * 60) if len(soak) > 2 else None
        out["edge_rss_mb"] = {"first": float(v[0]), "max": float(v.max()), "last": float(v[-1]),
                              "soak_first": float(soak[0]), "soak_last": float(soak[-1]),
                              "soak_slope_mb_per_min": slope, "samples": len(v)}
    return out


def format_faults(res: dict[str, Any]) -> str:
    lines = [f"requests sent {res['sent']}, answered {res['answered']}, failed {res['failed']}, answered degraded "
             f"(cloud chosen, call failed) {res['answered_degraded']}, answered fast while the cloud was marked "
             f"unreachable {res['answered_fast_while_unreachable']}, answered by the cloud {res['slow_answers']}",
             f"{'fault':<14} {'requests':>8} {'slow':>5} {'fallbacks':>9} {'p99 ms':>8} {'to 1st fallback s':>17} "
             f"{'to 1st offload after s':>22}"]
    for x in res["faults"]:
        lines.append(f"{x['fault']:<14} {x['requests_during']:>8} {x['slow_during']:>5} {x['fallbacks_during']:>9} "
                     f"{na(x['p99_ms_during'], '.0f'):>8} {na(x['time_to_first_fallback_s'], '.2f'):>17} "
                     f"{na(x['time_to_first_offload_after_recovery_s'], '.2f'):>22}")
    m = res.get("edge_rss_mb")
    if m:
        lines.append(f"edge RSS: {m['first']:.0f} MB at start, max {m['max']:.0f} MB, {m['last']:.0f} MB at the end; "
                     f"soak {m['soak_first']:.0f} -> {m['soak_last']:.0f} MB, slope "
                     f"{na(m['soak_slope_mb_per_min'], '+.2f')} MB/min")
    return "\n".join(lines)


__all__ += ["fault_figures", "format_faults", "format_sweep", "plot_sweep", "rates_in_order"]
