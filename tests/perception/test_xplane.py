"""The X-Plane-like scene: its camera matches the published mount, its labels TaxiNet's signs, its frames
the look the real ones have in the measurable ways (sky, darkness at night, the cowling at the left)."""

from __future__ import annotations

import csv
import math

import numpy as np
import pytest

from perception.dataset import read_folder, write_folder
from perception.errors import DatasetError
from perception.runway import Poses, RunwayRenderer
from perception.scenes import SCENES, TAXINET_D_SIGN, default_scene, make_renderer, scene_of_card
from perception.xplane import XPlaneCamera, XPlaneRenderer

R = XPlaneRenderer()


def _poses(d, theta, s, condition="afternoon", cloud=0):
    return Poses(np.array([d]), np.array([theta]), np.array([s]), np.array([condition]), np.array([True]),
                 np.array([cloud]))


@pytest.mark.parametrize("theta", [-20.0, -5.0, 0.0, 12.0, 23.0])
def test_the_runway_vanishes_at_f_tan_theta_minus_the_mount_yaw_on_the_horizon_row(theta):
    c = XPlaneCamera()
    u, v = R.project(2.0, theta, 500.0, 500.0 + 1e7, 2.0)  # a point far down the runway's direction
    pitch = math.atan((0.5 - c.horizon_frac) * c.height_px / c.focal_px)
    expected = (c.width - 1) / 2 + c.focal_px * math.tan(math.radians(theta - c.mount_yaw_deg)) / math.cos(pitch)
    assert u == pytest.approx(expected, abs=0.05)
    assert v == pytest.approx(c.horizon_frac * c.height_px - 0.5, abs=0.05)
    # the frames' field of view: 72 degrees across the captured width (a crop of X-Camera's 80)
    assert 70 < c.hfov_deg < 75


def test_labels_follow_taxinet_a_positive_d_is_left_of_the_line_and_the_camera_sits_right_of_the_aircraft():
    # theta = 5 deg (the mount's yaw): the camera looks straight down the runway. 4 m left of the line, the
    # camera (2.17 m right of the aircraft) is still left of it: the line is right of the image center
    u_left, _ = R.project(4.0, 5.0, 300.0, 330.0, 0.0)
    u_right, _ = R.project(-4.0, 5.0, 300.0, 330.0, 0.0)
    cx = (R.xcam.width - 1) / 2
    assert u_left > cx > u_right
    # the camera's own offset: with the aircraft on the line, the line is left of the camera
    u0, _ = R.project(0.0, 5.0, 300.0, 330.0, 0.0)  # theta = mount yaw: the camera looks down the runway
    assert u0 < cx
    # a nose turned left (theta > 0) takes a TaxiNet run toward positive d: d' = speed * sin(theta)
    poses, _ = R.trajectory(np.random.default_rng(0), 200, speed=5.0)
    step = np.diff(poses.d)
    th = np.radians(poses.theta[1:])
    moving = np.abs(step) < 9.9  # leave out the steps clipped at the box
    np.testing.assert_allclose(step[moving], 0.5 * np.sin(th[moving]), atol=1e-9)
    v1, _ = RunwayRenderer().trajectory(np.random.default_rng(0), 50, speed=5.0)
    np.testing.assert_allclose(np.diff(v1.d), -0.5 * np.sin(np.radians(v1.theta[1:])), atol=1e-9)
    assert TAXINET_D_SIGN == {"taxinet-v1": -1.0, "xplane": 1.0}


def test_day_and_night_frames_look_as_the_real_ones_do_in_the_measurable_ways():
    rng = np.random.default_rng(3)
    c = R.xcam
    day = R.render(_poses(1.0, 3.0, 800.0, "morning"), rng, noise=False)[0].astype(float)
    night = R.render(_poses(1.0, 3.0, 800.0, "night"), rng, noise=False)[0].astype(float)
    assert day.shape == (c.height_px, c.width, 3)
    horizon = int(c.horizon_frac * c.height_px)
    sky = day[: horizon - 8, c.width // 3:]
    assert sky.mean() > 150 and (sky[..., 2] >= sky[..., 0]).mean() > 0.9  # a bright, bluish sky
    cowling = day[int(0.35 * c.height_px): int(0.55 * c.height_px), : int(0.06 * c.width)]
    assert cowling.mean() > 170  # the white engine cowling at the left edge
    assert night.mean() < 0.25 * day.mean()
    lights = night[horizon - 3: horizon + 25]
    assert lights.max() > 120  # the runway lights stand out of the dark


def test_cloud_types_and_sign_reach_labels_csv(tmp_path):
    rng = np.random.default_rng(0)
    poses = R.sample_poses(rng, 60, s_range=(0, 2000))
    assert set(np.unique(poses.cloud[poses.condition == "overcast"]).tolist()) <= {4}
    assert set(np.unique(poses.cloud[poses.condition != "overcast"]).tolist()) <= {0, 1, 2, 3, 4}
    images = R.render(poses[:4], rng)
    write_folder(tmp_path, images, poses[:4], d_sign=R.D_SIGN)
    with (tmp_path / "labels.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert [int(r["cloud_type"]) for r in rows] == poses.cloud[:4].tolist()
    np.testing.assert_allclose(read_folder(tmp_path).d, poses.d[:4], atol=1e-6)


def test_the_default_scene_is_the_shipped_cards_unless_the_environment_names_one(tmp_path, monkeypatch):
    monkeypatch.delenv("EDGECLOUD_SCENE", raising=False)
    from perception.models import MODEL_CARD

    assert default_scene() == scene_of_card(MODEL_CARD) in SCENES
    assert scene_of_card(tmp_path / "missing.json") == "taxinet-v1"  # cards before scenes were recorded
    monkeypatch.setenv("EDGECLOUD_SCENE", "xplane")
    assert isinstance(make_renderer(), XPlaneRenderer)
    monkeypatch.setenv("EDGECLOUD_SCENE", "moon")
    with pytest.raises(DatasetError, match="not a scene"):
        default_scene()
    with pytest.raises(DatasetError, match="unknown scene"):
        make_renderer("moon")
