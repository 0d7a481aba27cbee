"""The reachable-set scenario of Sections 4.3 and 5.3: a rover on cratered terrain, fast and slow reachability.

For each route the rover tracks a cubic-spline reference with MPC on the nonlinear bicycle (its yaw-rate
gain off nominal, as the uncertainty allows). At every step, before applying the plan, it must certify the
next ``horizon`` steps under the planned controls, and the two compute models give statistical tubes of
the uncertain dynamics: fast (confidence ``p = 0.95``, type I error 0.05, 58 samples per test) and slow
(``p = 0.999``, 0.001, 6,904 samples). The dynamics they sample are, by default (``dynamics="nonlinear"``),
the nonlinear bicycle under sampled perturbations (:class:`reach.rover.PerturbedBicycle`: gain and yaw-rate
disturbance per trajectory); with ``dynamics="linearized"``, the paper's local approximation: the step
linearized about the current state and input into an uncertain linear system (the yaw row's entries in
``[1 - w, 1 + w]`` times nominal, the planned controls appended). Both are computed at every step, with
their times measured, so that every policy can be scored on the same steps; each policy is charged only
for what it would have computed.

A policy's verdict for a step is safe when the set it relies on misses the unsafe set (cells steeper than
20 degrees, grown by the rover's half-width: the configuration-space obstacle): the bloated fast tube
``B_{1/(1-eps)}(y_fast)`` when it answers fast (Eq. loss_nav's ``Theta_fast``), the slow tube when it calls
the slow model; "Fast, unbloated" relies on the raw fast tube, to show what the bloating buys. A
**collision** is a safe verdict while the slow tube meets ``U`` (against the slow set) or while any of
``gt_samples`` trajectories of the nonlinear bicycle under the perturbations (gain and yaw-rate
disturbance sampled, the planned controls applied; :meth:`reach.rover.Bicycle.rollouts`) enters ``U``
(against the ground truth: a dense sampling that a fast tube of 58-sample tests covers only with
``p = 0.95``, and that the linearized tubes approximate). A **false alarm** is
an unsafe verdict while the slow tube is clear (the rover would stop for nothing). The reward is Eq. 1
with ``alpha = 0.7``, ``beta = 0.3`` (the paper's), the measured compute time as the cost, and the loss of
Eq. loss_nav measured against the slow tube's verdict (:func:`reach.policy.verdict_loss`): infinite for a
false alarm and for a safe verdict at a step whose slow tube meets ``U``, 0 otherwise (Eq. loss_nav
itself where the slow tube is clear; a stop at an unsafe step is the right answer, not an infinite loss).

``eps`` is calibrated first on separate calibration routes, one run per route (Property 3,
:mod:`reach.calibration`). The **Oracle** knows both tubes and chooses, per step, the better of the paper's
two actions (the bloated fast tube or the slow tube) under that loss, so it bounds every policy that
chooses between those two; "Fast, unbloated" is not such a policy (it relies on a set that Property 3 does
not cover), so the oracle does not bound it: its row shows what the bloating buys against the truth.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from reach.calibration import EpsCalibration, calibrate_epsilon
from reach.policy import TubeCodec, nav_loss, reach_policies, verdict_loss
from reach.rover import MPC, Bicycle, PerturbedBicycle, Track, reference_path, track
from reach.sets import BoxTube
from reach.statistical import ReachModel, SampledDynamics
from reach.terrain import Crater, Terrain, generate_terrain
from reach.unsafe import GridUnsafe
from selector import Costs, RewardWeights, score_actions

__all__ = ["CALIBRATION_ROUTES", "CRATERS", "DYNAMICS", "ROUTES", "RoverScenario", "RouteResult", "run_scenario"]

#: The default terrain's craters (x, y, radius, depth in meters) on a 160 m x 120 m map.
CRATERS = (Crater(45.0, 60.0, 12.0, 5.0), Crater(105.0, 35.0, 10.0, 4.5), Crater(115.0, 90.0, 14.0, 6.0))

#: What the tubes sample: the nonlinear bicycle under its perturbations, or the paper's linearization of it.
DYNAMICS = ("nonlinear", "linearized")

#: Route specifications on the default terrain: fixed waypoints far from every crater; arcs that skirt a
#: crater's unsafe rim at a clearance (``("skirt", crater, from_deg, to_deg, clearance_m)``); and approaches
#: that drive toward a crater along the ray at ``deg`` and turn away ``clearance_m`` before its unsafe rim
#: (``("approach", crater, deg, clearance_m[, out_m])``, leaving over ``out_m`` meters, 14 by default: a
#: shorter exit is a sharper turn), the "tricky turns close to an obstacle" of the paper.
#: :func:`resolve_routes` turns them into waypoints against the terrain.
ROUTES: dict[str, Any] = {
    "far-south": [(8.0, 6.0), (40.0, 9.0), (80.0, 7.0)],
    "far-north": [(10.0, 112.0), (40.0, 108.0), (80.0, 112.0)],
    "turn-west": ("approach", 0, 180.0, 2.0),
    "turn-south": ("approach", 0, 270.0, 3.5),
    "turn-middle": ("approach", 1, 200.0, 1.5),
    "skirt-east": ("skirt", 2, 190.0, 320.0, 0.5),
    "graze-west": ("skirt", 0, 200.0, 300.0, 0.1),
}

#: Routes for calibrating eps (Property 3), disjoint from the evaluation routes.
CALIBRATION_ROUTES: dict[str, Any] = {
    "cal-straight": [(130.0, 8.0), (150.0, 20.0), (152.0, 45.0)],
    "cal-skirt": ("skirt", 0, 20.0, 120.0, 3.0),
    "cal-turn-1": ("approach", 1, 300.0, 4.0),
    "cal-turn-2": ("approach", 2, 330.0, 4.0),
    "cal-turn-3": ("approach", 0, 90.0, 4.0),
    "cal-hairpin": ("approach", 1, 120.0, 3.0, 3.0),
    "cal-skirt-2": ("skirt", 1, 60.0, 150.0, 3.0),
}


def approach(unsafe: GridUnsafe, center: tuple[float, float], deg: float, clearance: float, *,
             lead: float = 14.0, out: float = 14.0) -> list[tuple[float, float]]:
    """Come in along the ray at ``deg`` toward ``center``, turn left ``clearance`` meters before the outermost
    unsafe cell on that ray, and leave tangentially."""
    (px, py), = skirt(unsafe, center, deg, deg, clearance, points=1)
    ux, uy = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    tx, ty = -uy, ux
    return [(px + ux * lead, py + uy * lead), (px + ux * lead / 2, py + uy * lead / 2), (px, py),
            (px + tx * out / 2, py + ty * out / 2), (px + tx * out, py + ty * out)]


def skirt(unsafe: GridUnsafe, center: tuple[float, float], from_deg: float, to_deg: float, clearance: float,
          *, points: int = 7, reach: float = 30.0, window_deg: float = 20.0) -> list[tuple[float, float]]:
    """Waypoints on an arc around ``center`` that keep ``clearance`` meters outside the outermost unsafe cell
    in each direction (within ``reach`` meters of the center)."""
    m = unsafe
    ux, uy = m.cell_centers()
    cx, cy = ux - center[0], uy - center[1]
    d = np.hypot(cx, cy)
    ang = np.degrees(np.arctan2(cy, cx)) % 360
    out = []
    for th in np.linspace(from_deg, to_deg, points):
        diff = np.abs((ang - th % 360 + 180) % 360 - 180)
        sel = (diff < window_deg) & (d < reach)
        rho = float(d[sel].max()) if sel.any() else 0.0
        r = rho + clearance + m.resolution
        out.append((center[0] + r * math.cos(math.radians(th)), center[1] + r * math.sin(math.radians(th))))
    return out


def resolve_routes(sc: RoverScenario, specs: dict[str, Any]) -> dict[str, list[tuple[float, float]]]:
    out = {}
    for name, spec in specs.items():
        if isinstance(spec, tuple) and spec and spec[0] == "skirt":
            _, k, a0, a1, clearance = spec
            c = CRATERS[k]
            out[name] = skirt(sc.unsafe, (c.x, c.y), a0, a1, clearance)
        elif isinstance(spec, tuple) and spec and spec[0] == "approach":
            _, k, deg, clearance, *exit_m = spec
            c = CRATERS[k]
            out[name] = approach(sc.unsafe, (c.x, c.y), deg, clearance, **({"out": exit_m[0]} if exit_m else {}))
        else:
            out[name] = [(float(p[0]), float(p[1])) for p in spec]
    return out


@dataclass
class RoverScenario:
    terrain: Terrain
    fast: ReachModel = field(default_factory=lambda: ReachModel("fast", 0.95, 0.05))
    slow: ReachModel = field(default_factory=lambda: ReachModel("slow", 0.999, 0.001))
    bicycle: Bicycle = field(default_factory=Bicycle)
    speed: float = 1.5
    horizon: int = 15
    body_radius: float = 0.6
    max_slope: float = 20.0
    gt_samples: int = 20_000
    seed: int = 0
    dynamics: str = "nonlinear"
    unsafe: GridUnsafe = field(init=False)

    def __post_init__(self) -> None:
        if self.dynamics not in DYNAMICS:
            raise ValueError(f"dynamics must be one of {', '.join(DYNAMICS)}, not {self.dynamics!r}")
        base = self.terrain.unsafe(self.max_slope)
        self.unsafe = GridUnsafe(_dilate(base.mask, self.body_radius / self.terrain.resolution),
                                 base.resolution, base.origin)

    @property
    def codec(self) -> TubeCodec:
        return TubeCodec(steps=self.horizon + 1, dim=4, position=(0, 1))


def _dilate(mask: NDArray[np.bool_], cells: float) -> NDArray[np.bool_]:
    from scipy.ndimage import binary_dilation

    r = int(math.ceil(cells))
    if r <= 0:
        return mask
    yy, xx = np.mgrid[-r:r + 1, -r:r + 1]
    return np.asarray(binary_dilation(mask, structure=(xx ** 2 + yy ** 2) <= cells ** 2 + 1e-9), dtype=bool)


@dataclass
class StepRecord:
    fast: BoxTube
    slow: BoxTube
    fast_s: float
    slow_s: float
    gt_unsafe: bool
    fast_samples: int
    slow_samples: int


@dataclass
class RouteResult:
    name: str
    track: Track
    steps: list[StepRecord]
    summary: dict[str, dict[str, Any]] = field(default_factory=dict)
    actions: dict[str, NDArray[np.int8]] = field(default_factory=dict)


def route_steps(sc: RoverScenario, tr: Track, rng: np.random.Generator, *,
                ground_truth: bool = True) -> list[StepRecord]:
    """Fast and slow tubes (and the dense ground truth) for every step of a tracked route."""
    out = []
    H = sc.horizon
    for t in range(len(tr.controls)):
        x = tr.states[t]
        plan = tr.plans[t][:H]
        if len(plan) < H:
            plan = np.vstack([plan, np.repeat(plan[-1:], H - len(plan), axis=0)])
        sys: SampledDynamics
        if sc.dynamics == "nonlinear":
            sys, u = PerturbedBicycle(sc.bicycle), plan
        else:  # the affine column of the linearization rides as input 1
            sys, u = sc.bicycle.uncertain_system(x, tr.controls[t]), np.column_stack([plan, np.ones(H)])
        f = sc.fast(sys, x, rng=rng, controls=u)
        s = sc.slow(sys, x, rng=rng, controls=u)
        gt = False
        if ground_truth:  # the nonlinear bicycle under the perturbations, not the frozen linearization
            states = sc.bicycle.rollouts(x, plan, rng, sc.gt_samples)
            gt = bool(sc.unsafe.contains_points(states[:, :, :2].reshape(-1, 2)).any())
        out.append(StepRecord(f.tube, s.tube, f.seconds, s.seconds, gt, f.samples, s.samples))
    return out


def calibrate(sc: RoverScenario, routes: dict[str, list[tuple[float, float]]], rng: np.random.Generator,
              gain_range: tuple[float, float] = (0.9, 1.1)) -> EpsCalibration:
    """eps from the fast and slow tubes of the calibration routes, one run per route (the guarantee's unit)."""
    mpc = MPC(sc.bicycle, speed=sc.speed)
    runs = []
    for wp in routes.values():
        tr = track(reference_path(wp), mpc, gain=float(rng.uniform(*gain_range)))
        runs.append([(r.fast, r.slow) for r in route_steps(sc, tr, rng, ground_truth=False)])
    return calibrate_epsilon(runs, dims=[0, 1])


def score_route(sc: RoverScenario, res: RouteResult, eps: float, weights: RewardWeights, *, index: int = 0) -> None:
    """Every policy on the steps of one route; ``index`` seeds Random per route (its own coins on each)."""
    codec = sc.codec
    mu = 1.0 / (1.0 - eps)
    fast_rows = codec.rows([r.fast for r in res.steps])
    slow_rows = codec.rows([r.slow for r in res.steps])
    c_fast = np.array([r.fast_s for r in res.steps])
    c_slow = np.array([r.slow_s for r in res.steps])
    gt = np.array([r.gt_unsafe for r in res.steps])
    slow_meets = np.isinf(nav_loss(slow_rows, sc.unsafe, codec))
    bloated_meets = np.isinf(nav_loss(fast_rows, sc.unsafe, codec, mu=mu))
    raw_meets = np.isinf(nav_loss(fast_rows, sc.unsafe, codec))
    loss_fast = verdict_loss(bloated_meets, slow_meets)
    loss_slow = np.zeros(len(res.steps))
    w = weights
    pols = reach_policies(eps, sc.unsafe, codec, seed=sc.seed * 1_000_003 + index)
    acts: dict[str, NDArray[np.int8]] = {}
    for name, pol in pols.items():
        kw = {"y_slow": slow_rows} if name == "oracle" else {}
        acts[name] = np.asarray(pol.actions(fast_rows, c_slow, w, **kw), dtype=np.int8)
    acts["fast (unbloated)"] = np.zeros(len(res.steps), dtype=np.int8)
    for name, a in acts.items():
        use_slow = a == 1
        if name == "fast (unbloated)":
            meets, lf = raw_meets, verdict_loss(raw_meets, slow_meets)
        else:
            meets, lf = np.where(use_slow, slow_meets, bloated_meets), loss_fast
        run = score_actions(name, a, fast_rows, slow_rows, Costs(float(c_fast.mean()), float(c_slow.mean())), w,
                            c_slow=c_slow, loss_fast=lf, loss_slow=loss_slow)
        safe = ~meets
        compute = float(np.where(use_slow, c_fast + c_slow, c_fast).sum())
        res.summary[name] = {
            "steps": len(a), "slow_calls": int(a.sum()), "slow_share": float(a.mean()) if len(a) else 0.0,
            "collisions_vs_slow": int((safe & slow_meets).sum()), "collisions_vs_ground_truth": int((safe & gt).sum()),
            "false_alarms": int((~safe & ~slow_meets).sum()), "compute_s": compute,
            "reward": float(run.reward.sum()),
        }
    res.actions = acts
    res.summary["route"] = {"unsafe_steps_slow": int(slow_meets.sum()), "unsafe_steps_truth": int(gt.sum())}


def run_scenario(terrain: Terrain | None = None, *, routes: dict[str, Any] | None = None,
                 calibration_routes: dict[str, Any] | None = None, seed: int = 0,
                 gt_samples: int = 20_000, horizon: int = 15, dynamics: str = "nonlinear",
                 weights: RewardWeights | None = None) -> dict[str, Any]:
    """Calibrate eps, run every route, score every policy; returns the report and the per-route results."""
    terrain = terrain or generate_terrain(craters=CRATERS, seed=3, beta=4.0, relief=2.0)
    sc = RoverScenario(terrain, gt_samples=gt_samples, horizon=horizon, seed=seed, dynamics=dynamics)
    rng = np.random.default_rng(seed)
    w = weights or RewardWeights(alpha=0.7, beta=0.3)
    t0 = time.perf_counter()
    cal = calibrate(sc, resolve_routes(sc, calibration_routes or CALIBRATION_ROUTES), rng)
    t_cal = time.perf_counter() - t0
    mpc = MPC(sc.bicycle, speed=sc.speed)
    results = []
    for i, (name, wp) in enumerate(resolve_routes(sc, routes or ROUTES).items()):
        path = reference_path(wp)
        tr = track(path, mpc, gain=float(rng.uniform(0.9, 1.1)))
        res = RouteResult(name, tr, route_steps(sc, tr, rng))
        score_route(sc, res, cal.eps, w, index=i)
        res.summary["route"].update({"min_clearance_m": _clearance(sc, tr), "length_m": float(path.s[-1]),
                                     "max_cross_track_m": float(tr.cross_track.max())})
        results.append(res)
    totals: dict[str, dict[str, float]] = {}
    for res in results:
        for name, s in res.summary.items():
            if name == "route":
                continue
            t = totals.setdefault(name, {k: 0.0 for k in s})
            for k, v in s.items():
                if k != "slow_share":
                    t[k] += v
    for t in totals.values():
        t["slow_share"] = t["slow_calls"] / t["steps"] if t["steps"] else 0.0
    return {"calibration": cal.to_dict() | {"seconds": t_cal}, "eps": cal.eps, "terrain": terrain.source,
            "models": {m.name: {"p": m.p, "delta": m.delta, "samples_per_test": m.samples} for m in (sc.fast, sc.slow)},
            "weights": w.to_dict(), "horizon": horizon, "gt_samples": gt_samples, "dynamics": dynamics,
            "routes": {r.name: r.summary for r in results}, "totals": totals, "_results": results, "_scenario": sc}


def _clearance(sc: RoverScenario, tr: Track) -> float:
    """The smallest distance from the rover's path (every fifth state) to an unsafe (grown) cell."""
    cx, cy = sc.unsafe.cell_centers()
    if cx.size == 0:
        return math.inf
    return min(float(np.hypot(cx - x, cy - y).min()) for x, y in tr.states[::5, :2])
