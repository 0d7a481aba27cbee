"""The rover: the bicycle's linearization, MPC tracking a straight and a curved path, terrain and DEM loading,
and a short scenario run whose selector must be collision-free."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from reach.rover import MPC, Bicycle, PerturbedBicycle, reference_path, track
from reach.statistical import ReachModel
from reach.terrain import Crater, Terrain, generate_terrain, load_dem


def test_the_linearization_matches_the_nonlinear_step_and_brackets_the_uncertainty():
    m = Bicycle()
    xb, ub = np.array([1.0, 2.0, 0.4, 1.5]), np.array([0.2, 0.1])
    A, B, c = m.jacobians(xb, ub)
    np.testing.assert_allclose(A @ xb + B @ ub + c, m.step(xb, ub), atol=1e-12)
    dx, du = np.array([0.01, -0.02, 0.005, 0.01]), np.array([0.01, -0.005])
    np.testing.assert_allclose(A @ (xb + dx) + B @ (ub + du) + c, m.step(xb + dx, ub + du), atol=1e-4)
    sys = m.uncertain_system(xb, ub)
    aug = sys.augmented()
    # the nominal step lies inside the interval system; every gain in [1 - w, 1 + w] does too
    for gain in (1 - m.yaw_uncertainty, 1.0, 1 + m.yaw_uncertainty):
        nxt = m.step(xb, ub, gain=gain)
        lo = sys.propagate(aug.lo[None], xb, np.r_[ub, 1.0][None])[0, 1]
        hi = sys.propagate(aug.hi[None], xb, np.r_[ub, 1.0][None])[0, 1]
        assert lo[2] - 1e-9 <= nxt[2] <= hi[2] + 1e-9 or hi[2] - 1e-9 <= nxt[2] <= lo[2] + 1e-9
    assert aug.is_uncertain[2].any() and not aug.is_uncertain[[0, 1, 3]].any()  # only the yaw row is uncertain


def test_the_ground_truth_rollouts_are_the_nonlinear_bicycle_under_the_perturbations():
    x0, plan = np.array([0.0, 0.0, 0.3, 1.5]), np.tile([0.1, 0.4], (15, 1))  # a hard left turn for 3 s
    exact = Bicycle(yaw_uncertainty=0.0, yaw_drift=0.0)
    roll = exact.rollouts(x0, plan, np.random.default_rng(0), 3)
    x = x0
    for t, u in enumerate(plan):  # without perturbations every rollout is the nominal nonlinear trajectory
        np.testing.assert_allclose(roll[:, t], np.tile(x, (3, 1)), atol=1e-12)
        x = exact.step(x, u)
    m = Bicycle()
    many = m.rollouts(x0, plan, np.random.default_rng(1), 20_000)
    # the heading after 3 s spans the gain range [1 - w, 1 + w] plus the drift held over the 15 steps
    yaw_end = many[:, -1, 2] - x0[2]
    nominal = exact.rollouts(x0, plan, np.random.default_rng(0), 1)[0, -1, 2] - x0[2]
    assert yaw_end.min() < nominal * (1 - 0.15) and yaw_end.max() > nominal * (1 + 0.15)
    assert yaw_end.min() > nominal * (1 - m.yaw_uncertainty) - 15 * m.dt * m.yaw_drift - 1e-9
    # a frozen linearization about the start cannot follow a 3 s turn: the truth leaves its nominal line
    A, B, c = m.jacobians(x0, plan[0])
    xl = x0.copy()
    for u in plan:
        xl = A @ xl + B @ u + c
    assert np.hypot(*(xl[:2] - many[:, -1, :2].mean(axis=0))) > 0.5


def test_a_perturbation_is_the_nonlinear_step_with_that_gain_and_that_disturbance_held_over_the_horizon():
    m = Bicycle()
    model = PerturbedBicycle(m)
    x0, plan = np.array([2.0, -1.0, 0.3, 1.2]), np.tile([0.2, -0.3], (6, 1))
    runs = model.propagate(np.array([[1.0, 0.0], [1.15, 0.0], [1.15, 0.04]]), x0, plan)
    for row, gain in ((0, 1.0), (1, 1.15)):
        x = x0
        for t, u in enumerate(plan):
            np.testing.assert_allclose(runs[row, t], x, atol=1e-12)
            x = m.step(x, u, gain=gain)
    # the disturbance adds dt * b to the heading at every step, the same b each time
    yaw_gap = runs[2, 1:, 2] - runs[1, 1:, 2]
    np.testing.assert_allclose(yaw_gap[0], m.dt * 0.04, atol=1e-12)
    assert np.all(np.diff(yaw_gap) > 0)
    p = model.sample(np.random.default_rng(0), 50_000)
    assert p[:, 0].min() >= 1 - m.yaw_uncertainty and p[:, 0].max() <= 1 + m.yaw_uncertainty
    assert abs(p[:, 1]).max() <= m.yaw_drift and abs(p[:, 1]).max() > 0.99 * m.yaw_drift
    with pytest.raises(ValueError, match="control"):
        model.propagate(p[:2], x0)


def test_tubes_of_the_nonlinear_bicycle_cover_the_truth_as_their_confidence_says_and_no_more():
    """The fast tube (p = 0.95) leaves some of the true spread outside, the slow one (p = 0.999) almost
    none; the tube of the paper's linearized interval system, frozen over a 3 s turn, misses most of it."""
    m, rng = Bicycle(), np.random.default_rng(4)
    x0, plan = np.array([0.0, 0.0, 0.3, 1.5]), np.tile([0.0, 0.35], (15, 1))  # a 3 s left turn
    model = PerturbedBicycle(m)
    truth = m.rollouts(x0, plan, rng, 4000)

    def outside(tube):  # the share of true trajectories that leave the tube's position boxes somewhere
        t, p = tube.project([0, 1]), truth[:, :, :2]
        return float(1 - ((p >= t.lo) & (p <= t.hi)).all(axis=(1, 2)).mean())

    fast = [outside(ReachModel("fast", 0.95, 0.05)(model, x0, rng=rng, controls=plan).tube) for _ in range(20)]
    slow = outside(ReachModel("slow", 0.999, 0.001)(model, x0, rng=rng, controls=plan).tube)
    assert 0 < np.mean(fast) <= 0.05 and max(fast) > 0.005
    assert slow <= 0.002
    lin = m.uncertain_system(x0, plan[0])
    wide = ReachModel("fast", 0.95, 0.05)(lin, x0, rng=rng, controls=np.column_stack([plan, np.ones(15)])).tube
    assert outside(wide) > 0.5  # the frozen linearization turns less than the bicycle does


@pytest.mark.parametrize("waypoints, max_cte", [
    ([(0.0, 0.0), (10.0, 0.0), (20.0, 0.0), (30.0, 0.0)], 0.01),            # straight
    ([(0.0, 0.0), (10.0, 0.0), (18.0, 6.0), (22.0, 15.0), (22.0, 25.0)], 0.1),  # a 90-degree curve
])
@pytest.mark.parametrize("gain", [0.85, 1.0, 1.15])
def test_mpc_tracks_the_path_to_its_end(waypoints, max_cte, gain):
    path = reference_path(waypoints)
    tr = track(path, MPC(Bicycle(), speed=1.5), gain=gain)
    assert tr.cross_track.max() < max_cte
    assert math.hypot(tr.states[-1, 0] - path.x[-1], tr.states[-1, 1] - path.y[-1]) < 1.0  # reached the end
    assert abs(tr.states[-1, 3] - 1.5) < 0.1  # at the reference speed
    m = Bicycle()
    assert (np.abs(tr.controls[:, 0]) <= m.max_accel + 1e-9).all()
    assert (np.abs(tr.controls[:, 1]) <= m.max_steer + 1e-9).all()


def test_the_reference_path_is_arc_length_sampled_with_the_right_curvature():
    r = 10.0
    th = np.linspace(0, np.pi / 2, 9)
    path = reference_path(np.column_stack([r * np.cos(th), r * np.sin(th)]), ds=0.25)
    np.testing.assert_allclose(np.diff(path.s), 0.25)
    assert np.abs(path.curvature[5:-5] - 1 / r).max() < 0.01  # a quarter circle of radius 10 m
    with pytest.raises(ValueError):
        reference_path([(0.0, 0.0)])


def test_generated_terrain_has_unsafe_crater_walls_and_safe_plains():
    t = generate_terrain(size=(80.0, 60.0), craters=[Crater(40.0, 30.0, 10.0, 5.0)], seed=3, beta=4.0, relief=2.0)
    u = t.unsafe(20.0)
    assert u.contains_points([[40.0 + 8.0, 30.0]])[0]  # on the crater's wall
    assert not u.contains_points([[5.0, 5.0]])[0]  # far out on the plain
    assert 0.01 < u.mask.mean() < 0.3
    np.testing.assert_array_equal(generate_terrain(size=(20.0, 20.0), seed=1).height,
                                  generate_terrain(size=(20.0, 20.0), seed=1).height)  # deterministic


def test_a_real_dem_loads_from_numpy_and_geotiff(tmp_path):
    import tifffile

    z = np.add.outer(np.arange(6.0), np.arange(8.0))  # a ramp rising 1 m per cell in x and y
    np.save(tmp_path / "dem.npy", z)
    t = load_dem(tmp_path / "dem.npy", resolution=2.0)
    assert t.height.shape == (6, 8) and t.resolution == 2.0
    np.testing.assert_allclose(t.slope_deg(), np.degrees(np.arctan(math.hypot(0.5, 0.5))))
    tifffile.imwrite(tmp_path / "dem.tif", z[::-1].astype(np.float32), extratags=[(33550, "d", 3, (2.0, 2.0, 0.0))])
    g = load_dem(tmp_path / "dem.tif")
    assert g.resolution == 2.0
    np.testing.assert_allclose(g.height, z)  # north-up GeoTIFF rows flipped to y-up
    with pytest.raises(ValueError, match="resolution"):
        load_dem(tmp_path / "dem.npy")
    with pytest.raises(FileNotFoundError):
        load_dem(tmp_path / "missing.tif")
    with pytest.raises(ValueError):
        Terrain(np.full((4, 4), np.nan), 1.0)


def test_a_short_scenario_run_the_selector_is_safe_and_cheaper(tmp_path, capsys):
    from scenarios.rover_cli import main

    terrain = generate_terrain(size=(60.0, 50.0), craters=[Crater(30.0, 25.0, 8.0, 4.0)], seed=3, beta=4.0, relief=2.0)
    np.save(tmp_path / "dem.npy", terrain.height)
    routes = {"far": [[4.0, 4.0], [20.0, 5.0], [35.0, 4.0]], "near": [[8.0, 16.0], [14.0, 8.0], [26.0, 6.0]]}
    # eps from routes of their own (out of sample), not from the routes it is evaluated on
    cal = {"cal-a": [[4.0, 46.0], [20.0, 44.0], [35.0, 46.0]], "cal-b": [[52.0, 34.0], [46.0, 42.0], [38.0, 44.0]],
           "cal-c": [[56.0, 4.0], [50.0, 12.0], [44.0, 14.0]]}
    (tmp_path / "routes.json").write_text(json.dumps(routes))
    (tmp_path / "cal.json").write_text(json.dumps(cal))
    rc = main(["--dem", str(tmp_path / "dem.npy"), "--dem-resolution", "0.5", "--routes", str(tmp_path / "routes.json"),
               "--calibration-routes", str(tmp_path / "cal.json"),
               "--gt-samples", "2000", "--horizon", "10", "--out", str(tmp_path / "out")])
    printed = capsys.readouterr()
    assert rc == 0, printed.err
    rep = json.loads((tmp_path / "out" / "rover.json").read_text())
    tot = rep["totals"]
    assert tot["selector"]["collisions_vs_slow"] == 0
    assert tot["selector"]["slow_calls"] < tot["slow"]["slow_calls"] == tot["slow"]["steps"]
    assert tot["selector"]["compute_s"] < tot["slow"]["compute_s"]
    assert tot["oracle"]["slow_calls"] <= tot["selector"]["slow_calls"]
    assert 0 <= rep["eps"] < 1
    assert rep["calibration"]["runs"] == 3 and rep["calibration"]["exceed_probability_bound"] == 0.25
    assert "calibration routes" in printed.out and "in-sample" not in printed.err
    for f in ("routes.png", "fig4_far.png", "fig4_near.png"):
        assert (tmp_path / "out" / f).stat().st_size > 20_000
    assert "collisions (slow / truth)" in printed.out


@pytest.mark.parametrize("argv, message", [
    (["--routes", "/nonexistent.json"], "No such file"),
    (["--dem", "/nonexistent.tif"], "no such DEM file"),
    (["--gt-samples", "0"], "must be >= 1"),
    (["--dynamics", "exact"], "invalid choice"),
])
def test_bad_arguments_exit_2(argv, message, capsys):
    from scenarios.rover_cli import main

    try:
        rc = main(argv)
    except SystemExit as exc:  # argparse's own errors
        rc = exc.code
    assert rc == 2
    assert message in capsys.readouterr().err
