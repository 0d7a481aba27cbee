"""``edgecloud-rover``: the paper's reachable-set scenario, with the same policies and benchmarks.

    edgecloud-rover                                     # the default cratered terrain, five routes
    edgecloud-rover --dem mars.tif --routes routes.json # a real DEM (GeoTIFF or .npy) and your routes

Prints, per route and in total, for Fast, Slow, Random, Selector (Eq. offPolRS), Oracle and the unbloated
fast tube: collisions (against the slow tube and against a dense ground-truth sampling), false alarms,
slow calls and share, total reachability compute time, and the reward of Eq. 1; writes the JSON and the
Figure 4-style pictures (terrain with its unsafe slopes, the path, fast tubes, bloated tubes, and slow
tubes where the selector computed them).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from selector.help_format import HelpFormatter

__all__ = ["main"]

DYNAMICS_TEXT = {
    "nonlinear": "the tubes sample the nonlinear bicycle under sampled perturbations",
    "linearized": "the tubes sample the step linearized about the current state, an interval system",
}
POLICY_ORDER = ("fast", "slow", "random", "selector", "oracle", "fast (unbloated)")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="edgecloud-rover", description=__doc__.split("\n\n")[0],
                                formatter_class=HelpFormatter)
    p.add_argument("--dem", type=Path, help="a DEM: GeoTIFF (.tif) or NumPy (.npy) heightmap, meters")
    p.add_argument("--dem-resolution", type=float, help="meters per DEM cell (required for .npy)")
    p.add_argument("--routes", type=Path, help="JSON {name: [[x, y], ...]} of evaluation routes (meters)")
    p.add_argument("--calibration-routes", type=Path, help="JSON of the routes that calibrate eps")
    p.add_argument("--seed", type=int, default=0, help="seed of the sampling and of the Random policy")
    p.add_argument("--gt-samples", type=int, default=20_000, help="trajectories of the dense ground truth per step")
    p.add_argument("--horizon", type=int, default=15, help="steps of 0.2 s certified before each maneuver")
    p.add_argument("--dynamics", choices=("nonlinear", "linearized"), default="nonlinear",
                   help="what the tubes sample: the nonlinear bicycle under its perturbations, or the paper's "
                        "uncertain linear system (the step linearized about the current state, held over the horizon)")
    p.add_argument("--out", type=Path, default=Path("runs/rover"), help="folder for the JSON and the figures")
    p.add_argument("--no-plots", action="store_true", help="skip the figures")
    return p


def _routes(path: Path | None) -> dict[str, Any] | None:
    if path is None:
        return None
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise ValueError(f"{path}: {exc}") from exc
    if not isinstance(data, dict) or not data:
        raise ValueError(f"{path}: expected a JSON object of name -> [[x, y], ...]")
    for name, wp in data.items():
        if not (isinstance(wp, list) and len(wp) >= 2 and all(isinstance(p, list) and len(p) == 2 for p in wp)):
            raise ValueError(f"{path}: route {name!r} needs at least two [x, y] waypoints")
    return {k: [tuple(map(float, p)) for p in v] for k, v in data.items()}


def _fmt_reward(x: float) -> str:
    return "-inf" if math.isinf(x) else f"{x:.3f}"


def format_table(rows: dict[str, dict[str, Any]], title: str) -> str:
    head = (f"{'policy':<18} {'collisions (slow / truth)':>26} {'false alarms':>12} {'slow calls':>10} "
            f"{'share':>7} {'compute (s)':>11} {'reward':>9}")
    lines = [title, head, "-" * len(head)]
    for name in POLICY_ORDER:
        s = rows.get(name)
        if s is None:
            continue
        coll = f"{int(s['collisions_vs_slow'])} / {int(s['collisions_vs_ground_truth'])}"
        lines.append(f"{name:<18} {coll:>26} {int(s['false_alarms']):>12} {int(s['slow_calls']):>10} "
                     f"{100 * s['slow_share']:>6.1f}% {s['compute_s']:>11.2f} {_fmt_reward(s['reward']):>9}")
    return "\n".join(lines)


def plot_route(res: Any, sc: Any, eps: float, path: Path, *, every: int = 4) -> Path:
    """Figure 4 style: slope map with unsafe cells, the path, fast tubes (blue), bloated (cyan), slow (green)."""
    import numpy as np
    from matplotlib.colors import ListedColormap
    from matplotlib.patches import Rectangle

    from scenarios.plots import pyplot, save_figure

    plt = pyplot()
    tr, terrain = res.track, sc.terrain
    mu = 1.0 / (1.0 - eps)
    pts = tr.states[:, :2]
    pad = 12.0
    x0, x1 = pts[:, 0].min() - pad, pts[:, 0].max() + pad
    y0, y1 = pts[:, 1].min() - pad, pts[:, 1].max() + pad
    fig, ax = plt.subplots(figsize=(7.5, 6.5), dpi=130)
    ex = terrain.extent
    ax.imshow(terrain.slope_deg(), origin="lower", extent=ex, cmap="Greys", vmin=0, vmax=45, alpha=0.8)
    mask = np.ma.masked_where(~sc.unsafe.mask, sc.unsafe.mask.astype(float))
    ax.imshow(mask, origin="lower", extent=ex, cmap=ListedColormap(["orangered"]), alpha=0.7, vmin=0, vmax=1)
    ax.plot(pts[:, 0], pts[:, 1], "-", color="black", lw=1.2, label="rover path")
    sel = res.actions.get("selector")
    for t, rec in enumerate(res.steps):
        if t % every and not (sel is not None and sel[t]):
            continue
        f, b = rec.fast.project([0, 1]), rec.fast.bloat(mu).project([0, 1])
        for k in range(0, f.steps, 3):
            ax.add_patch(Rectangle(b.lo[k], *(b.hi[k] - b.lo[k]), fill=False, ec="tab:cyan", lw=0.5))
            ax.add_patch(Rectangle(f.lo[k], *(f.hi[k] - f.lo[k]), fill=False, ec="tab:blue", lw=0.6))
        if sel is not None and sel[t]:
            s = rec.slow.project([0, 1])
            for k in range(0, s.steps, 3):
                ax.add_patch(Rectangle(s.lo[k], *(s.hi[k] - s.lo[k]), fill=False, ec="tab:green", lw=0.9))
    for c, lab in (("tab:blue", "fast tube"), ("tab:cyan", "bloated fast tube"), ("tab:green", "slow tube (called)")):
        ax.plot([], [], color=c, label=lab)
    ax.plot([], [], "s", color="orangered", label="unsafe (> 20 deg, grown by the rover)")
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    n = int(sel.sum()) if sel is not None else 0
    ax.set_title(f"{res.name}: selector called the slow model at {n} of {len(res.steps)} steps")
    ax.legend(fontsize=7, loc="upper right")
    return save_figure(fig, path)


def plot_overview(results: Sequence[Any], sc: Any, path: Path) -> Path:
    import numpy as np
    from matplotlib.colors import ListedColormap

    from scenarios.plots import pyplot, save_figure

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(9, 7), dpi=120)
    ex = sc.terrain.extent
    im = ax.imshow(sc.terrain.height, origin="lower", extent=ex, cmap="copper")
    fig.colorbar(im, ax=ax, label="elevation (m)", shrink=0.8)
    mask = np.ma.masked_where(~sc.unsafe.mask, sc.unsafe.mask.astype(float))
    ax.imshow(mask, origin="lower", extent=ex, cmap=ListedColormap(["orangered"]), alpha=0.6, vmin=0, vmax=1)
    for res in results:
        p = res.track.states[:, :2]
        ax.plot(p[:, 0], p[:, 1], lw=1.5, label=res.name)
        sel = res.actions.get("selector")
        if sel is not None and sel.any():
            k = np.nonzero(sel)[0]
            ax.plot(p[k, 0], p[k, 1], "o", ms=3, color="lime")
    ax.plot([], [], "o", color="lime", label="slow model called")
    ax.set_title("routes on the terrain (red: slopes over 20 degrees)")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(fontsize=7, loc="upper left")
    return save_figure(fig, path)


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.gt_samples < 1 or args.horizon < 1:
        print("edgecloud-rover: error: --gt-samples and --horizon must be >= 1", file=sys.stderr)
        return 2
    try:
        from reach.terrain import load_dem
        from scenarios.report import write_json
        from scenarios.rover import run_scenario

        terrain = load_dem(args.dem, resolution=args.dem_resolution) if args.dem else None
        routes, cal_routes = _routes(args.routes), _routes(args.calibration_routes)
        if args.dem and routes is None:
            raise ValueError("with --dem, give --routes (the default routes are laid out for the default terrain)")
        if routes is not None and cal_routes is None:
            print("edgecloud-rover: note: no --calibration-routes, so eps is calibrated on the evaluation routes "
                  "themselves (in-sample)", file=sys.stderr)
        t0 = time.perf_counter()
        rep = run_scenario(terrain, routes=routes, calibration_routes=cal_routes or (routes and routes),
                           seed=args.seed, gt_samples=args.gt_samples, horizon=args.horizon,
                           dynamics=args.dynamics)
    except (ValueError, FileNotFoundError, RuntimeError) as exc:
        print(f"edgecloud-rover: error: {exc}", file=sys.stderr)
        return 2
    results, sc = rep.pop("_results"), rep.pop("_scenario")
    cal = rep["calibration"]
    print(f"terrain: {rep['terrain']}; unsafe cells {100 * float(sc.unsafe.mask.mean()):.1f}%")
    print(f"dynamics: {rep['dynamics']} ({DYNAMICS_TEXT[rep['dynamics']]})")
    print(f"models: fast p = {rep['models']['fast']['p']}, delta = {rep['models']['fast']['delta']} "
          f"({rep['models']['fast']['samples_per_test']} samples per test); slow p = {rep['models']['slow']['p']}, "
          f"delta = {rep['models']['slow']['delta']} ({rep['models']['slow']['samples_per_test']} samples per test)")
    print(f"eps = {rep['eps']:.4f} (bloating x{cal['mu']:.3f}) from {cal['runs']} calibration routes "
          f"({cal['steps']} steps); a new route exchangeable with them needs more bloating, at any of its steps, "
          f"with probability <= 1/{cal['runs'] + 1} = {cal['exceed_probability_bound']:.3f} (steps within a route "
          "are dependent: the guarantee counts routes)")
    for name, rows in rep["routes"].items():
        r = rows["route"]
        title = (f"\n== {name}: {r['length_m']:.0f} m, closest approach to an unsafe cell "
                 f"{r['min_clearance_m']:.1f} m, "
                 f"max cross-track error {r['max_cross_track_m']:.3f} m; unsafe steps: {r['unsafe_steps_slow']} "
                 f"by the slow tube, {r['unsafe_steps_truth']} by the truth ==")
        print(format_table(rows, title))
    print(format_table(rep["totals"], f"\n== all routes ({time.perf_counter() - t0:.0f} s) =="))
    print("Oracle: per step, the better of the two actions (bloated fast tube, slow tube) knowing both; it bounds "
          "Fast, Slow, Random and the Selector. 'fast (unbloated)' relies on the raw fast tube, outside that "
          "action space and outside Property 3, so the oracle does not bound it; its collisions against the "
          "truth are what the bloating (and the selector) protect against.")
    args.out.mkdir(parents=True, exist_ok=True)
    write_json(_finite(rep), args.out / "rover.json")
    if not args.no_plots:
        plot_overview(results, sc, args.out / "routes.png")
        for res in results:
            plot_route(res, sc, rep["eps"], args.out / f"fig4_{res.name}.png")
    print(f"\nwrote {args.out}/rover.json" + ("" if args.no_plots else " and the figures"))
    bad = rep["totals"].get("selector", {}).get("collisions_vs_slow", 0)
    return 0 if bad == 0 else 1


def _finite(x: Any) -> Any:
    """-inf rewards as the string '-inf', so the JSON stays strict."""
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_finite(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return "-inf" if x < 0 else "inf"
    return x


if __name__ == "__main__":
    raise SystemExit(main())
