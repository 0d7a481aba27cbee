"""The paper's Figures 2 and 3 for any scenario: cumulative reward over time, and cost against loss.

Matplotlib is imported lazily with the non-interactive Agg backend, so the scenarios' numerical code does
not need it and nothing here opens a window.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

__all__ = ["plot_cost_vs_loss", "plot_cumulative_reward", "plot_sweep_cost_vs_loss", "policy_colours", "pyplot",
           "save_figure"]

# One colour per benchmark, the same in every figure; selectors and budget variants cycle through the rest.
_FIXED = {"fast": "tab:blue", "slow": "tab:red", "random": "tab:gray", "oracle": "black"}
_OTHERS = ["tab:green", "tab:orange", "tab:purple", "tab:brown", "tab:pink", "tab:olive", "tab:cyan"]


def pyplot() -> Any:
    """matplotlib's pyplot on the Agg backend (files only, no display)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig: Any, path: str | Path) -> Path:
    """Lay out, write (creating the folder) and close a figure: how every figure of the project is saved."""
    plt = pyplot()
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def policy_colours(names: Sequence[str]) -> dict[str, str]:
    """One colour per policy name: the benchmarks' fixed ones, the others cycling through the rest."""
    out, k = {}, 0
    for n in names:
        if n in _FIXED:
            out[n] = _FIXED[n]
        else:
            out[n] = _OTHERS[k % len(_OTHERS)]
            k += 1
    return out


def plot_cumulative_reward(
    steps: Sequence[int],
    curves: Mapping[str, Mapping[str, Sequence[float]]],
    path: str | Path,
    *,
    title: str,
) -> Path:
    """Figure 2: mean cumulative reward per policy over time, with the 5-95% band across trials."""
    plt = pyplot()
    colours = policy_colours(list(curves))
    fig, ax = plt.subplots(figsize=(7.5, 4.5), dpi=120)
    for name, c in curves.items():
        style = "--" if name == "oracle" else "-"
        ax.plot(steps, c["mean"], style, color=colours[name], label=name, lw=1.6)
        if "p05" in c and "p95" in c:
            ax.fill_between(steps, c["p05"], c["p95"], color=colours[name], alpha=0.15, lw=0)
    ax.set_xlabel("time step t")
    ax.set_ylabel("cumulative reward  (sum of Eq. 1)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower left")
    return save_figure(fig, path)


def plot_cost_vs_loss(
    summaries: Mapping[str, Mapping[str, float]],
    path: str | Path,
    *,
    title: str,
    cost_unit: str = "s",
    loss_key: str = "mean_loss",
    cost_key: str = "mean_cost",
) -> Path:
    """Figure 3 for fixed operating points: mean cost per step against mean loss per step, one marker per
    policy, with bars from the 25th to the 75th percentile of the per-step loss (and cost) where the summary
    has them (``step_loss_p25``/``p75``, ``step_cost_p25``/``p75``): quantiles, so a bar never claims a
    negative loss."""
    plt = pyplot()
    colours = policy_colours(list(summaries))
    fig, ax = plt.subplots(figsize=(6.5, 4.5), dpi=120)
    for name, s in summaries.items():
        x, y = s[cost_key], s[loss_key]
        c = colours[name]
        if "step_loss_p25" in s and "step_loss_p75" in s:
            ax.vlines(x, s["step_loss_p25"], s["step_loss_p75"], color=c, alpha=0.6, lw=2)
        if "step_cost_p25" in s and "step_cost_p75" in s:
            ax.hlines(y, s["step_cost_p25"], s["step_cost_p75"], color=c, alpha=0.6, lw=2)
        ax.plot([x], [y], "o", color=c, label=name)
    ax.set_xlabel(f"mean cost per step ({cost_unit})")
    ax.set_ylabel("mean loss per step")
    ax.set_ylim(bottom=0)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, title="bars: 25-75% of the per-step values", title_fontsize=7)
    return save_figure(fig, path)


def plot_sweep_cost_vs_loss(sweep: Mapping[str, Any], path: str | Path, *, title: str, cost_unit: str = "s") -> Path:
    """Figure 3 over a lambda sweep: every policy's (mean cost, mean loss) at every lambda, as curves.

    Fast and Slow do not depend on lambda (two points); Random routing at every probability is the straight
    line between them; the selector and the oracle trace curves as lambda moves, with bars for the 5-95%
    bootstrap interval of the mean loss where the sweep has them (``loss_ci``)."""
    plt = pyplot()
    rows = sweep["points"]
    names = [k for k in rows[0]["policies"] if k not in ("fast", "slow", "random")]
    colours = policy_colours(["fast", "slow", "random", *names])
    fig, ax = plt.subplots(figsize=(7.0, 4.8), dpi=120)
    f, sl = rows[0]["policies"]["fast"], rows[0]["policies"]["slow"]
    ax.plot([f["mean_cost"], sl["mean_cost"]], [f["mean_loss"], sl["mean_loss"]], "--", color=colours["random"],
            lw=1.2, label="random (every p)")
    ax.plot([f["mean_cost"]], [f["mean_loss"]], "s", color=colours["fast"], ms=8, label="fast")
    ax.plot([sl["mean_cost"]], [sl["mean_loss"]], "s", color=colours["slow"], ms=8, label="slow")
    for k in names:
        xs = [r["policies"][k]["mean_cost"] for r in rows]
        ys = [r["policies"][k]["mean_loss"] for r in rows]
        style = "--" if k == "oracle" else "-"
        ax.plot(xs, ys, style + "o", color=colours[k], ms=3, lw=1.4, label=k)
        for r, x in zip(rows, xs, strict=True):
            ci = r["policies"][k].get("loss_ci")
            if ci is not None:
                ax.vlines(x, ci[0], ci[1], color=colours[k], alpha=0.5, lw=1)
    ax.set_xlabel(f"mean cost per step ({cost_unit})")
    ax.set_ylabel("mean loss per step")
    ax.set_ylim(bottom=0)
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return save_figure(fig, path)
