"""The load-test figures, from a report (:func:`loadtest.report.analyze`)."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from scenarios.plots import plot_cost_vs_loss, policy_colours, pyplot, save_figure

__all__ = ["plot_report", "plot_throughput"]


def plot_report(report: Mapping[str, Any], out: str | Path, *, title: str) -> list[Path]:
    """Cumulative reward, cost vs loss, latency CDFs, slow-call share and, when swept, the lambda curve."""
    plt = pyplot()
    out = Path(out)
    paths = []
    names = list(report["cumulative_reward"])
    colours = policy_colours(names)

    fig, ax = plt.subplots(figsize=(7.5, 4.5), dpi=120)
    for name, cum in report["cumulative_reward"].items():
        ax.plot(range(1, len(cum) + 1), cum, "--" if name == "oracle" else "-", color=colours[name], label=name)
    ax.set_xlabel("request")
    ax.set_ylabel("cumulative reward (sum of Eq. 1)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower left")
    paths.append(save_figure(fig, out / "cumulative_reward.png"))

    summaries = {k: v for k, v in report["policies"].items() if v.get("mean_loss") is not None}
    paths.append(plot_cost_vs_loss(summaries, out / "cost_vs_loss.png", title=title))

    fig, ax = plt.subplots(figsize=(6.5, 4.5), dpi=120)
    for name, lat in report["latency_ms"].items():
        if lat:
            ax.plot(lat, [(i + 1) / len(lat) for i in range(len(lat))], color=colours[name], label=name)
    ax.set_xscale("log")
    ax.set_xlabel("end-to-end latency (ms)")
    ax.set_ylabel("share of requests")
    ax.set_title(f"latency CDF: {title}")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    paths.append(save_figure(fig, out / "latency_cdf.png"))

    fig, ax = plt.subplots(figsize=(6.5, 4.0), dpi=120)
    pol = [k for k, v in report["policies"].items() if v.get("slow_share") is not None]
    ax.bar(pol, [100 * report["policies"][k]["slow_share"] for k in pol],
           color=[colours.get(k, "tab:green") for k in pol])
    ax.set_ylabel("slow-call share (%)")
    ax.set_title(f"slow calls: {title}")
    ax.tick_params(axis="x", labelrotation=30, labelsize=8)
    ax.grid(alpha=0.3, axis="y")
    paths.append(save_figure(fig, out / "slow_share.png"))

    sw = report.get("lambda_sweep")
    if sw and sw["selector"]["curve"]:
        fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4.5), dpi=120)
        for key, colour, label in (("selector", "tab:green", "selector"), ("oracle", "black", "oracle (replay)")):
            c = sw[key]["curve"]
            ap = sw[key]["apgr"]
            a1.plot([p["slow_share"] for p in c], [p["pgr"] for p in c], "o-", color=colour,
                    label=f"{label}: APGR {ap:.3f}" if ap is not None else label)
        a1.plot([0, 1], [0, 1], ":", color="tab:gray", label="random routing (0.5)")
        a1.set_xlabel("slow-call share")
        a1.set_ylabel("performance gap recovered")
        a1.legend(fontsize=8)
        a1.grid(alpha=0.3)
        pts = sw["points"]
        a2.plot([p["mean_cost"] for p in pts], [p["mean_loss"] for p in pts], "o-", color="tab:green")
        for p in pts:
            a2.annotate(f"{p['lam']:.0e}", (p["mean_cost"], p["mean_loss"]), fontsize=7)
        a2.set_xlabel("mean cost per request (s)")
        a2.set_ylabel("mean loss")
        a2.set_title("cost-quality curve over lambda")
        a2.grid(alpha=0.3)
        fig.suptitle(title)
        paths.append(save_figure(fig, out / "lambda_sweep.png"))
    return paths


def plot_throughput(result: Mapping[str, Any], path: str | Path, *, title: str) -> Path:
    """Achieved throughput and latency percentiles against the offered rate."""
    plt = pyplot()
    rows = result["rates"]
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4.2), dpi=120)
    offered = [r["offered_rps"] for r in rows]
    a1.plot(offered, [r["achieved_rps"] for r in rows], "o-", label="edge, achieved")
    a1.plot(offered, offered, ":", color="tab:gray", label="offered")
    raw = result.get("raw_model_images_per_s")
    if raw:
        a1.axhline(raw, color="tab:red", ls="--", label=f"int8 model alone ({raw:.0f}/s)")
    a1.set_xlabel("offered rate (req/s)")
    a1.set_ylabel("answered per second")
    a1.legend(fontsize=8)
    a1.grid(alpha=0.3)
    a2.plot(offered, [r["latency_ms_p50"] for r in rows], "o-", label="p50")
    a2.plot(offered, [r["latency_ms_p99"] for r in rows], "o-", label="p99")
    a2.set_yscale("log")
    a2.set_xlabel("offered rate (req/s)")
    a2.set_ylabel("latency (ms)")
    a2.legend(fontsize=8)
    a2.grid(alpha=0.3, which="both")
    fig.suptitle(title)
    return save_figure(fig, Path(path))
