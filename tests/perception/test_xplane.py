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
from perception.xplane import _SHADOW_REACH, XPlaneCamera, XPlaneRenderer, _caravan_shadow, _Weather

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
    assert TAXINET_D_SIGN == {"taxinet-v1": -1.0, "xplane": 1.0, "xplane-v2": 1.0}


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


def test_xplane_v2_is_xplane_with_weather_the_same_poses_and_the_same_frame_where_there_is_none():
    v2 = make_renderer("xplane-v2")
    assert v2.scene == "xplane-v2" and R.scene == "xplane"
    pa = R.sample_poses(np.random.default_rng(4), 24, s_range=(0, 2000))
    pb = v2.sample_poses(np.random.default_rng(4), 24, s_range=(0, 2000))
    np.testing.assert_array_equal(pa.targets, pb.targets)  # the same poses, so the same labels
    np.testing.assert_array_equal(pa.cloud, pb.cloud)
    a, b = R.render(pa, np.random.default_rng(9)), v2.render(pb, np.random.default_rng(9))
    clear_morning = (pa.condition == "morning") & (pa.cloud <= 1)
    night = pa.condition == "night"
    weather = (pa.condition == "afternoon") | (pa.condition == "overcast")
    assert clear_morning.any() and night.any() and weather.any()
    np.testing.assert_array_equal(a[clear_morning | night], b[clear_morning | night])  # no weather: xplane's frame
    assert (a[weather] != b[weather]).any()
    # and the same seed gives the same frames
    np.testing.assert_array_equal(v2.render(pb, np.random.default_rng(9)), b)


def test_a_low_afternoon_sun_behind_casts_the_aircrafts_shadow_ahead_and_rain_wets_the_overcast():
    w = XPlaneRenderer(weather=True)
    pose = _poses(1.0, 3.0, 800.0, "afternoon", cloud=0)
    plain = R.render(pose, np.random.default_rng(5), noise=False)[0].astype(float)
    sunny = w.render(pose, np.random.default_rng(5), noise=False)[0].astype(float)
    assert (sunny <= plain + 1e-6).all()  # a shadow only takes light away
    ground = slice(int(0.3 * w.xcam.height_px), None)
    darker = (sunny[ground] < 0.7 * plain[ground]).all(axis=-1)
    assert 0.01 < darker.mean() < 0.6  # a shadow on part of the ground, not everywhere
    assert (sunny[: int(0.2 * w.xcam.height_px)] == plain[: int(0.2 * w.xcam.height_px)]).all()  # the sky untouched
    # the draws by condition: the sun casts shadows only in the afternoon, rain falls only under an overcast
    rng = np.random.default_rng(0)
    draws = {c: [_Weather.draw(rng, c, 4 if c == "overcast" else 0) for _ in range(600)]
             for c in ("morning", "afternoon", "overcast", "night")}
    assert all(x.sun_shadow > 0 for x in draws["afternoon"])
    assert not any(x.sun_shadow > 0 or x.wet for c in ("morning", "night") for x in draws[c])
    assert 0.6 < np.mean([x.wet for x in draws["overcast"]]) < 0.73
    assert all(x.drops for x in draws["overcast"] if x.wet)
    pose = _poses(1.0, 3.0, 800.0, "overcast", cloud=4)
    dry = R.render(pose, np.random.default_rng(7), noise=False)[0].astype(float)
    fx = np.random.default_rng(7).spawn(1)[0]
    assert _Weather.draw(fx, "overcast", 4).wet  # this seed rains
    rain = w.render(pose, np.random.default_rng(7), noise=False)[0].astype(float)
    runway = rain[int(0.6 * w.xcam.height_px):, w.xcam.width // 3: 2 * w.xcam.width // 3]
    assert runway.std() < dry[int(0.6 * w.xcam.height_px):, w.xcam.width // 3: 2 * w.xcam.width // 3].std()


def test_the_aircrafts_shadow_stays_within_the_reach_the_renderer_looks_at():
    # the renderer tests only ground points within _SHADOW_REACH of the camera: at the lowest sun (6 deg),
    # from every azimuth it draws, no part's shadow may lie farther (the camera up to 2.47 m right of the
    # reference point, the mount's offset plus its jitter)
    a, b = np.mgrid[-80:80:0.25, -80:80:0.25]
    cot = 1 / math.tan(math.radians(6.0))
    for psi in np.radians(np.linspace(-70, 70, 29)):  # the sun's +-45 deg and the aircraft's +-25 deg heading
        hit = _caravan_shadow(a, b, cot * math.cos(psi), cot * math.sin(psi))
        assert hit.any()
        assert np.hypot(a[hit], b[hit] + 2.47).max() < _SHADOW_REACH - 5
