"""Generated runway datasets: disjoint train/calibration/test splits, and TaxiNet-format folders.

Splits are disjoint by construction: each draws its poses from its own stretch of the runway
(``SPLITS[name].s_range``) and from its own seed stream (``[seed, split index, chunk]``), so no pose, and
no piece of runway under the aircraft, is shared between them. Generation is chunked and each chunk is
seeded on its own, so the first ``n`` images of a split are the same whatever ``n`` is asked for.

A TaxiNet folder holds PNGs and a ``labels.csv`` with the columns of the NASA ULI X-Plane dataset
(:data:`LABEL_COLUMNS`); :func:`write_folder` writes one, :func:`read_folder` reads ours and real ones.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
from numpy.typing import NDArray
from PIL import Image

from perception.errors import DatasetError
from perception.runway import (
    D_NORM,
    PERIOD_OF_DAY,
    RUNWAY_LENGTH,
    THETA_NORM,
    Poses,
    RunwayRenderer,
)
from perception.scenes import make_renderer

__all__ = [
    "LABEL_COLUMNS",
    "SPLITS",
    "Split",
    "TaxiNetFolder",
    "generate",
    "iter_generate",
    "read_folder",
    "render_chunks",
    "render_resized",
    "write_folder",
]

LABEL_COLUMNS = (
    "image_filename",
    "absolute_time_GMT_seconds",
    "relative_time_seconds",
    "distance_to_centerline_meters",
    "distance_to_centerline_NORMALIZED",
    "downtrack_position_meters",
    "downtrack_position_NORMALIZED",
    "heading_error_degrees",
    "heading_error_NORMALIZED",
    "period_of_day",
    "cloud_type",
)

_CHUNK = 256


@dataclass(frozen=True)
class Split:
    name: str
    index: int
    s_range: tuple[float, float]


SPLITS = {
    "train": Split("train", 0, (0.0, 1700.0)),
    "calibration": Split("calibration", 1, (1700.0, 2050.0)),
    "test": Split("test", 2, (2050.0, 2400.0)),
}


def _split(name: str) -> Split:
    try:
        return SPLITS[name]
    except KeyError:
        raise DatasetError(f"unknown split {name!r}; known: {', '.join(SPLITS)}") from None


def iter_generate(
    split: str, n: int, *, seed: int = 0, renderer: RunwayRenderer | None = None, start: int = 0
) -> Iterator[tuple[NDArray[np.uint8], Poses]]:
    """Yield ``(images, poses)`` chunks of split ``split``: images ``start`` to ``start + n``."""
    sp = _split(split)
    if n < 0 or start < 0:
        raise DatasetError("n and start must be >= 0")
    r = renderer or make_renderer()
    end = start + n
    for chunk in range(start // _CHUNK, math.ceil(end / _CHUNK) if end else 0):
        rng = np.random.default_rng([seed, sp.index, chunk])
        poses = r.sample_poses(rng, _CHUNK, s_range=sp.s_range)
        lo, hi = max(start - chunk * _CHUNK, 0), min(end - chunk * _CHUNK, _CHUNK)
        # the appearance stream is seeded per chunk too; render the whole chunk so image k never
        # depends on where a request starts or stops
        images = r.render(poses, np.random.default_rng([seed, sp.index, chunk, 1]))
        yield images[lo:hi], poses[lo:hi]


def chunk_bounds(start: int, n: int) -> list[tuple[int, int]]:
    """``(first, count)`` of each chunk-aligned piece of images ``start .. start + n``: the jobs of
    :func:`render_resized`, each rendering one chunk."""
    bounds, k = [], start
    while k < start + n:
        step = min(_CHUNK - k % _CHUNK, start + n - k)
        bounds.append((k, step))
        k += step
    return bounds


def render_resized(
    split: str, start: int, n: int, seed: int, sizes: tuple[tuple[int, int], ...]
) -> tuple[list[NDArray[np.uint8]], NDArray[np.float32], NDArray[np.str_]]:
    """Images ``start`` to ``start + n`` of a split, resized (as the models' preprocessing does) to each of
    ``sizes`` (``(height, width)``), with their targets and conditions. A module-level function so that a
    process pool can render chunks in parallel."""
    from perception.preprocess import Preprocessor

    pres = [Preprocessor(h, w) for h, w in sizes]
    outs: list[list[NDArray[np.uint8]]] = [[] for _ in sizes]
    targets, conds = [], []
    for images, poses in iter_generate(split, n, seed=seed, start=start):
        for out, pre in zip(outs, pres, strict=True):
            out.append(np.stack([pre.resize(im) for im in images]))
        targets.append(poses.targets)
        conds.append(poses.condition)
    return [np.concatenate(o) for o in outs], np.concatenate(targets), np.concatenate(conds)


_R = TypeVar("_R")


@contextmanager
def render_chunks(fn: Callable[..., _R], jobs: Sequence[tuple[Any, ...]], workers: int) -> Iterator[Iterator[_R]]:
    """``fn(*job)`` for each of ``jobs`` (chunks for :func:`render_resized`), in order, as an iterator.

    Several jobs are rendered by ``workers`` spawned processes, so the caller works on each result (the
    teacher's pass) while they render the next. A single job is rendered in this process: a pool would only
    add its start-up, seconds per worker (each imports numpy, PIL and torch), and overlap nothing."""
    if len(jobs) <= 1:
        yield (fn(*job) for job in jobs)
        return
    from multiprocessing import get_context

    pool = get_context("spawn").Pool(workers)
    try:
        yield pool.imap(_call, [(fn, job) for job in jobs])
    except BaseException:
        # the caller stopped (an error, Ctrl-C, SIGTERM): the workers stop too, mid-chunk, instead of
        # rendering the chunks nobody will read
        pool.terminate()
        raise
    else:
        pool.close()
    finally:
        pool.join()


def _call(fn_job: tuple[Callable[..., _R], tuple[Any, ...]]) -> _R:
    fn, job = fn_job
    return fn(*job)


def generate(
    split: str, n: int, *, seed: int = 0, renderer: RunwayRenderer | None = None
) -> tuple[NDArray[np.uint8], Poses]:
    """``n`` images of a split (``uint8``, ``(n, H, W, 3)``) and their poses."""
    parts = list(iter_generate(split, n, seed=seed, renderer=renderer))
    if not parts:
        r = renderer or make_renderer()
        c = r.camera
        return np.zeros((0, c.height_px, c.width, 3), np.uint8), r.sample_poses(np.random.default_rng(0), 0)
    images = np.concatenate([p[0] for p in parts])
    poses = Poses(*(np.concatenate([getattr(p[1], f) for p in parts])
                    for f in ("d", "theta", "s", "condition", "occluder", "cloud")))
    return images, poses


def write_folder(
    folder: str | Path, images: NDArray[np.uint8], poses: Poses, *, d_sign: float,
    times: NDArray[np.float64] | None = None, prefix: str = "runway",
) -> Path:
    """Write PNGs and a TaxiNet ``labels.csv``; returns the CSV's path.

    ``d_sign`` turns the poses' ``d`` into TaxiNet's (positive left of the centerline): the renderer's
    ``D_SIGN`` (-1 for ``taxinet-v1``, whose ``d`` is positive right; 1 for ``xplane``)."""
    if d_sign not in (-1.0, 1.0):
        raise DatasetError(f"d_sign must be 1 or -1, not {d_sign}")
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    if len(images) != len(poses):
        raise DatasetError(f"{len(images)} images for {len(poses)} poses")
    t = np.zeros(len(poses)) if times is None else np.asarray(times, dtype=float)
    path = folder / "labels.csv"
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(LABEL_COLUMNS)
        for k in range(len(poses)):
            cond = str(poses.condition[k])
            name = f"{prefix}_{cond}_{k:06d}.png"
            Image.fromarray(images[k]).save(folder / name, optimize=False, compress_level=1)
            d, th, s = d_sign * float(poses.d[k]), float(poses.theta[k]), float(poses.s[k])
            w.writerow([name, f"{t[k]:.3f}", f"{t[k] - t[0]:.3f}", f"{d:.6f}", f"{d / D_NORM:.6f}", f"{s:.6f}",
                        f"{s / RUNWAY_LENGTH:.6f}", f"{th:.6f}", f"{th / THETA_NORM:.6f}",
                        PERIOD_OF_DAY[cond], int(poses.cloud[k])])
    return path


@dataclass(frozen=True)
class TaxiNetFolder:
    """A TaxiNet-format folder: file names and labels; images are read on demand."""

    folder: Path
    filenames: tuple[str, ...]
    d: NDArray[np.float64]
    theta: NDArray[np.float64]
    s: NDArray[np.float64]
    period_of_day: NDArray[np.int64]
    cloud_type: NDArray[np.int64]

    def __len__(self) -> int:
        return len(self.filenames)

    @property
    def targets(self) -> NDArray[np.float32]:
        return np.stack([self.d / D_NORM, self.theta / THETA_NORM], axis=1).astype(np.float32)

    @property
    def conditions(self) -> list[str]:
        """Our condition names from TaxiNet's codes (overcast: cloud type 4 or more by day)."""
        out = []
        for p, c in zip(self.period_of_day.tolist(), self.cloud_type.tolist(), strict=True):
            out.append("night" if p == 2 else "overcast" if c >= 4 else "morning" if p == 0 else "afternoon")
        return out

    def read_bytes(self, k: int) -> bytes:
        return (self.folder / self.filenames[k]).read_bytes()

    def read_image(self, k: int) -> Image.Image:
        return Image.open(io.BytesIO(self.read_bytes(k)))


def read_folder(folder: str | Path) -> TaxiNetFolder:
    """Read a TaxiNet-format folder (ours or the NASA ULI dataset's); labels only, images on demand."""
    folder = Path(folder)
    path = folder / "labels.csv"
    if not path.is_file():
        raise DatasetError(f"{folder} has no labels.csv")
    names: list[str] = []
    cols: dict[str, list[float]] = {k: [] for k in ("d", "theta", "s", "p", "c")}
    with path.open(newline="") as fh:
        reader = csv.DictReader(fh)
        need = {"image_filename", "distance_to_centerline_meters", "heading_error_degrees"}
        missing = need - set(reader.fieldnames or ())
        if missing:
            raise DatasetError(f"{path} lacks the column(s) {', '.join(sorted(missing))}")
        for line, row in enumerate(reader, start=2):
            try:
                names.append(row["image_filename"])
                cols["d"].append(float(row["distance_to_centerline_meters"]))
                cols["theta"].append(float(row["heading_error_degrees"]))
                cols["s"].append(float(row.get("downtrack_position_meters") or "nan"))
                cols["p"].append(int(float(row.get("period_of_day") or 1)))
                cols["c"].append(int(float(row.get("cloud_type") or 0)))
            except (TypeError, ValueError) as exc:
                raise DatasetError(f"{path}:{line}: bad value ({exc})") from None
    missing_files = [n for n in names[:50] if not (folder / n).is_file()]
    if missing_files:
        raise DatasetError(f"{folder}: image(s) listed in labels.csv not found: {', '.join(missing_files[:3])}")
    return TaxiNetFolder(folder, tuple(names), np.array(cols["d"]), np.array(cols["theta"]), np.array(cols["s"]),
                         np.array(cols["p"], dtype=np.int64), np.array(cols["c"], dtype=np.int64))
