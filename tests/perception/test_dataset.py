from __future__ import annotations

import csv

import numpy as np
import pytest
from PIL import Image

from perception.dataset import (
    LABEL_COLUMNS,
    SPLITS,
    generate,
    iter_generate,
    read_folder,
    render_chunks,
    write_folder,
)
from perception.errors import DatasetError
from perception.runway import Camera, RunwayRenderer

SMALL = RunwayRenderer(Camera(width=90, height_px=50))


def test_splits_are_disjoint_stretches_of_runway():
    ranges = sorted(s.s_range for s in SPLITS.values())
    for (_, hi1), (lo2, _) in zip(ranges, ranges[1:], strict=False):
        assert hi1 <= lo2
    assert len({s.index for s in SPLITS.values()}) == len(SPLITS)  # separate seed streams
    for name, sp in SPLITS.items():
        _, poses = generate(name, 40, renderer=SMALL)
        assert (poses.s >= sp.s_range[0]).all() and (poses.s < sp.s_range[1]).all()


def test_generation_is_deterministic_and_prefix_stable():
    a_img, a_pose = generate("test", 300, seed=3, renderer=SMALL)
    b_img, b_pose = generate("test", 20, seed=3, renderer=SMALL)
    assert np.array_equal(a_img[:20], b_img) and np.array_equal(a_pose.d[:20], b_pose.d)
    # a window that starts mid-chunk gives the same frames
    (c_img, c_pose), = list(iter_generate("test", 30, seed=3, renderer=SMALL, start=260))
    assert np.array_equal(c_img, a_img[260:290]) and np.array_equal(c_pose.theta, a_pose.theta[260:290])
    other, _ = generate("test", 20, seed=4, renderer=SMALL)
    assert not np.array_equal(other, b_img)
    train, _ = generate("train", 20, seed=3, renderer=SMALL)
    assert not np.array_equal(train, b_img)


def test_generate_zero_and_bad_split():
    img, poses = generate("train", 0, renderer=SMALL)
    assert img.shape == (0, 50, 90, 3) and len(poses) == 0
    with pytest.raises(DatasetError, match="unknown split"):
        generate("validation", 3)


def test_folder_round_trip(tmp_path):
    images, poses = generate("calibration", 12, renderer=SMALL)
    csv_path = write_folder(tmp_path, images, poses, d_sign=1.0)
    with csv_path.open() as fh:
        header = next(csv.reader(fh))
    assert tuple(header) == LABEL_COLUMNS
    folder = read_folder(tmp_path)
    assert len(folder) == 12
    np.testing.assert_allclose(folder.d, poses.d, atol=1e-6)
    np.testing.assert_allclose(folder.theta, poses.theta, atol=1e-6)
    np.testing.assert_allclose(folder.targets, poses.targets, atol=1e-6)
    # a scene whose d is positive right writes TaxiNet's sign (positive left)
    write_folder(tmp_path / "v1", images, poses, d_sign=-1.0)
    np.testing.assert_allclose(read_folder(tmp_path / "v1").d, -poses.d, atol=1e-6)
    assert folder.conditions == list(poses.condition)
    for k in (0, 11):  # PNG is lossless
        assert np.array_equal(np.asarray(folder.read_image(k)), images[k])


def test_reads_a_real_taxinet_style_folder(tmp_path):
    # the NASA ULI X-Plane layout: grayscale 360x200 PNGs, extra columns, X-Plane condition codes
    rows = [("MWH_Runway04_morning_clear_1_0.png", 1.5, -3.0, 0, 0),
            ("MWH_Runway04_night_clear_1_1.png", -2.0, 4.5, 2, 0),
            ("MWH_Runway04_afternoon_overcast_1_2.png", 0.5, 0.0, 1, 4)]
    with (tmp_path / "labels.csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow([*LABEL_COLUMNS, "episode_num"])
        for name, d, th, p, c in rows:
            Image.fromarray(np.full((200, 360), 90, np.uint8), mode="L").save(tmp_path / name)
            w.writerow([name, 100.0, 0.5, d, d / 10, 300.0, 0.1, th, th / 30, p, c, 1])
    folder = read_folder(tmp_path)
    np.testing.assert_allclose(folder.targets, [[0.15, -0.1], [-0.2, 0.15], [0.05, 0.0]], atol=1e-7)
    assert folder.conditions == ["morning", "night", "overcast"]
    assert folder.read_image(1).mode == "L"


def test_folder_errors(tmp_path):
    with pytest.raises(DatasetError, match="no labels.csv"):
        read_folder(tmp_path)
    (tmp_path / "labels.csv").write_text("image_filename,heading_error_degrees\nx.png,1\n")
    with pytest.raises(DatasetError, match="distance_to_centerline_meters"):
        read_folder(tmp_path)
    (tmp_path / "labels.csv").write_text(
        "image_filename,distance_to_centerline_meters,heading_error_degrees\nx.png,abc,1\n")
    with pytest.raises(DatasetError, match=":2: bad value"):
        read_folder(tmp_path)
    (tmp_path / "labels.csv").write_text(
        "image_filename,distance_to_centerline_meters,heading_error_degrees\nmissing.png,1,1\n")
    with pytest.raises(DatasetError, match="not found: missing.png"):
        read_folder(tmp_path)
    images, poses = generate("test", 2, renderer=SMALL)
    with pytest.raises(DatasetError, match="2 images for 1 poses"):
        write_folder(tmp_path / "o", images, poses[:1], d_sign=1.0)


def test_a_single_chunk_is_rendered_in_this_process_and_none_starts_nothing():
    import os

    seen = []

    def job(k):  # a closure: a pool could not even pickle it
        seen.append(os.getpid())
        return k * 2

    with render_chunks(job, [(21,)], workers=2) as results:
        assert list(results) == [42]
    assert seen == [os.getpid()]
    with render_chunks(job, [], workers=2) as results:
        assert list(results) == []


def _slow_chunk(k):
    import time

    time.sleep(30)
    return k


def test_a_caller_that_stops_stops_the_render_workers():
    import multiprocessing

    with pytest.raises(RuntimeError, match="caller stopped"):
        with render_chunks(_slow_chunk, [(k,) for k in range(6)], workers=2):
            assert multiprocessing.active_children()  # the pool is up
            raise RuntimeError("caller stopped")
    assert not multiprocessing.active_children()  # terminated, not left to sleep through their chunks
