from __future__ import annotations

import math

import numpy as np
import pytest

from perception.runway import CONDITIONS, D_NORM, THETA_NORM, Camera, Poses, RunwayRenderer, rmse_m_deg


@pytest.fixture(scope="module")
def renderer() -> RunwayRenderer:
    return RunwayRenderer()


def _pose(d: float, theta: float, s: float = 10.0, condition: str = "afternoon", occluder: bool = False) -> Poses:
    return Poses(np.array([d]), np.array([theta]), np.array([s]), np.array([condition]), np.array([occluder]))


def _paint_columns(img: np.ndarray, row: int) -> np.ndarray:
    """Columns of the white paint (centerline or edge lines) on one image row."""
    lum = img[row].astype(float).mean(axis=1)
    return np.flatnonzero(lum > 200)


def test_camera_geometry_vanishing_point_and_horizon():
    cam = Camera()
    assert cam.focal_px == pytest.approx(180 / math.tan(math.radians(30)))
    # a point far down the centerline projects onto the horizon, at the vanishing column
    for theta in (-15.0, 0.0, 12.0):
        u, v = cam.project(d=3.0, theta_deg=theta, s=0.0, X=1e7, Y=0.0)
        assert v == pytest.approx(cam.horizon_row, abs=1e-3)
        assert u == pytest.approx(cam.vanishing_column(theta), abs=1e-2)
    # the vanishing point moves right when the nose turns left (theta > 0), and does not depend on d
    assert cam.vanishing_column(10) > cam.vanishing_column(0) > cam.vanishing_column(-10)
    assert cam.vanishing_column(0) == pytest.approx(cam.cx)
    far_left, far_right = cam.project(-5.0, 10.0, 0.0, 1e7, 0.0), cam.project(5.0, 10.0, 0.0, 1e7, 0.0)
    assert far_left[0] == pytest.approx(far_right[0], abs=0.01)
    # a point behind the camera has no image
    assert cam.project(0.0, 0.0, 100.0, 50.0, 0.0) is None


def test_horizon_separates_sky_and_ground(renderer):
    img = renderer.render(_pose(0.0, 0.0), np.random.default_rng(0), noise=False)[0]
    h = renderer.camera.horizon_row
    sky = img[: int(h) - 2].astype(float)
    assert (sky[..., 2] > sky[..., 0]).mean() > 0.95  # blue sky above the horizon
    ground = img[int(h) + 5:].astype(float)
    assert (np.abs(ground[..., 2] - ground[..., 0]) < 40).mean() > 0.5  # grey runway or green grass below


@pytest.mark.parametrize("d", [-2.0, 0.0, 2.5])  # the near rows see about +-3 m of ground
def test_centerline_position_matches_the_projection(renderer, d):
    cam = renderer.camera
    img = renderer.render(_pose(d, 0.0, s=10.0), np.random.default_rng(0), noise=False)[0]
    row = cam.height_px - 10
    cols = _paint_columns(img, row)
    # predicted column of the centerline (Y = 0) on that row: invert the projection numerically
    Xs = np.linspace(10.0, 40.0, 3001)
    uv = np.array([cam.project(d, 0.0, 10.0, X, 0.0) for X in Xs])
    u_pred = uv[np.argmin(np.abs(uv[:, 1] - row)), 0]
    near = cols[np.abs(cols - u_pred) < 25]
    assert near.size > 0, f"no centerline paint near column {u_pred:.1f}"
    assert abs(near.mean() - u_pred) < 2.0


def test_centerline_moves_the_right_way_with_d_and_theta(renderer):
    cam = renderer.camera
    row = cam.height_px - 10

    def centroid(d: float, theta: float) -> float:
        img = renderer.render(_pose(d, theta, s=10.0), np.random.default_rng(0), noise=False)[0]
        cols = _paint_columns(img, row)
        cols = cols[np.abs(cols - cam.cx) < 120]
        return float(cols.mean())

    # right of the line (d > 0): the line appears left of center, and further left for larger d
    assert centroid(2.0, 0.0) < centroid(0.0, 0.0) < centroid(-2.0, 0.0)
    assert centroid(0.0, 0.0) == pytest.approx(cam.cx, abs=2.0)

    # nose left (theta > 0): the far centerline moves right, towards the vanishing column
    far_rows = range(int(cam.horizon_row) + 6, int(cam.horizon_row) + 16)  # about 50 to 150 m ahead

    def far_centroid(theta: float) -> float:
        img = renderer.render(_pose(0.0, theta, s=25.0), np.random.default_rng(0), noise=False)[0]
        vc = cam.vanishing_column(theta)
        cols = np.concatenate([c[np.abs(c - vc) < 30] for c in (_paint_columns(img, r) for r in far_rows)])
        assert cols.size > 0, "no centerline paint near the vanishing column"
        return float(cols.mean())

    assert far_centroid(10.0) > far_centroid(0.0) > far_centroid(-10.0)


def test_same_seed_same_image_and_different_seed_differs(renderer):
    poses = renderer.sample_poses(np.random.default_rng(1), 6)
    a = renderer.render(poses, np.random.default_rng(5))
    b = renderer.render(poses, np.random.default_rng(5))
    c = renderer.render(poses, np.random.default_rng(6))
    assert a.shape == (6, 200, 360, 3) and a.dtype == np.uint8
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)


def test_conditions_differ_in_brightness(renderer):
    rng = np.random.default_rng(0)
    means = {}
    for cond in CONDITIONS:
        img = renderer.render(_pose(0.0, 0.0, condition=cond), rng, noise=False)[0]
        means[cond] = img.mean()
    assert means["night"] < 0.5 * min(means["morning"], means["afternoon"], means["overcast"])


def test_occluder_darkens_the_lower_right_corner(renderer):
    a = renderer.render(_pose(0.0, 0.0, occluder=False), np.random.default_rng(0), noise=False)[0]
    b = renderer.render(_pose(0.0, 0.0, occluder=True), np.random.default_rng(0), noise=False)[0]
    corner = (slice(180, 200), slice(300, 330))
    assert b[corner].mean() < 0.6 * a[corner].mean()
    assert np.array_equal(a[:100, :150], b[:100, :150])  # elsewhere untouched


def test_poses_validation():
    with pytest.raises(ValueError, match="unknown condition"):
        Poses(np.zeros(1), np.zeros(1), np.zeros(1), np.array(["dusk"]))
    with pytest.raises(ValueError):
        Poses(np.zeros(2), np.zeros(1), np.zeros(2), np.array(["night", "night"]))
    p = Poses(np.array([5.0]), np.array([-15.0]), np.zeros(1), np.array(["night"]))
    np.testing.assert_allclose(p.targets, [[0.5, -0.5]])


def test_sample_poses_ranges(renderer):
    p = renderer.sample_poses(np.random.default_rng(0), 2000, s_range=(100.0, 200.0), d_max=8.0, theta_max=20.0)
    assert np.abs(p.d).max() <= 8.0 and np.abs(p.theta).max() <= 20.0
    assert p.s.min() >= 100.0 and p.s.max() <= 200.0
    assert set(p.condition) == set(CONDITIONS)
    assert 0.4 < p.occluder.mean() < 0.6


def test_trajectory_is_smooth_and_physical(renderer):
    poses, t = renderer.trajectory(np.random.default_rng(3), 600, fps=10.0, speed=5.0)
    assert len(poses) == 600 and t[1] == pytest.approx(0.1)
    np.testing.assert_allclose(np.diff(poses.s), 0.5)
    # cross-track changes no faster than the ground speed allows
    assert np.abs(np.diff(poses.d)).max() <= 5.0 * 0.1 + 1e-9
    assert np.abs(np.diff(poses.theta)).max() < 3.0  # degrees per frame: smooth
    assert np.abs(poses.d).max() <= 10.0 and np.abs(poses.theta).max() <= 25.0
    assert poses.d.std() > 0.3 and poses.theta.std() > 1.0  # it weaves
    with pytest.raises(ValueError, match="leaves the runway"):
        renderer.trajectory(np.random.default_rng(0), 10_000, speed=50.0)


def test_camera_validation():
    with pytest.raises(ValueError):
        Camera(width=4)
    with pytest.raises(ValueError):
        Camera(pitch_deg=0)
    small = RunwayRenderer(Camera(width=64, height_px=36))
    images = small.render(small.sample_poses(np.random.default_rng(0), 2), np.random.default_rng(0))
    assert images.shape == (2, 36, 64, 3)


def test_rmse_is_reported_in_meters_and_degrees():
    y_true = np.zeros((4, 2), dtype=np.float32)
    y = np.array([[0.1, 0.0], [-0.1, 0.0], [0.1, 1 / 30], [-0.1, -1 / 30]], dtype=np.float32)
    d, th = rmse_m_deg(y, y_true)
    assert d == pytest.approx(0.1 * D_NORM) and th == pytest.approx(math.sqrt(0.5) / 30 * THETA_NORM)
    assert rmse_m_deg(y_true, y_true) == (0.0, 0.0)
