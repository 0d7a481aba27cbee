"""The held-out frame streams the load tests replay: encoded images with their ground truth.

Frames are encoded once, before the run, so the generator's own cost during the run is the HTTP request and
nothing else. Three sources:

* ``test``: images of the generated test split (disjoint in downtrack position from the training and
  calibration splits, so the models never saw them);
* ``trajectory``: a taxiing run (smoothly varying pose) on the test split's stretch of runway, what a
  robot's camera would stream;
* a TaxiNet-format folder (PNG/JPEG files plus ``labels.csv``), generated or real.

Ground truth is in the models' normalized units (``d / 10``, ``theta / 30``).
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

__all__ = ["Frame", "FrameSet", "encode", "folder_stream", "generated_stream"]


@dataclass(frozen=True)
class Frame:
    index: int
    data: bytes
    content_type: str
    truth: tuple[float, float]  # (d / 10, theta / 30)
    condition: str


@dataclass(frozen=True)
class FrameSet:
    """A stream and where it came from (recorded in the report)."""

    frames: list[Frame]
    source: str
    seed: int | None

    def __len__(self) -> int:
        return len(self.frames)

    @property
    def truth(self) -> NDArray[np.float64]:
        return np.array([f.truth for f in self.frames], dtype=np.float64).reshape(-1, 2)

    def describe(self) -> dict[str, object]:
        sizes = [len(f.data) for f in self.frames]
        return {"source": self.source, "seed": self.seed, "frames": len(self.frames),
                "mean_bytes": float(np.mean(sizes)) if sizes else 0.0,
                "content_type": self.frames[0].content_type if self.frames else None}


def encode(image: NDArray[np.uint8], fmt: str = "PNG") -> tuple[bytes, str]:
    from PIL import Image

    fmt = fmt.upper()
    if fmt not in ("PNG", "JPEG"):
        raise ValueError(f"format must be PNG or JPEG, not {fmt!r}")
    buf = io.BytesIO()
    Image.fromarray(image).save(buf, fmt, **({"quality": 90} if fmt == "JPEG" else {"compress_level": 1}))
    return buf.getvalue(), f"image/{fmt.lower()}"


def generated_stream(n: int, *, source: str = "test", seed: int = 0, fmt: str = "PNG",
                     fps: float = 10.0) -> FrameSet:
    """``n`` frames of the test split or of a taxiing trajectory, rendered and encoded."""
    from perception.runway import D_NORM, THETA_NORM
    from perception.scenes import make_renderer

    if n < 1:
        raise ValueError("a stream needs at least one frame")
    if source == "test":
        from perception.dataset import generate

        images, poses = generate("test", n, seed=seed)
    elif source == "trajectory":
        from perception.dataset import SPLITS

        lo, hi = SPLITS["test"].s_range  # roll inside the test split's stretch of runway: held out
        speed = min(5.0, 0.95 * (hi - lo) * fps / n)
        r = make_renderer()
        poses, _ = r.trajectory(np.random.default_rng(seed), n, fps=fps, speed=speed, s0=lo)
        images = r.render(poses, np.random.default_rng([seed, 1]))
    else:
        raise ValueError(f"source must be 'test' or 'trajectory', not {source!r}")
    frames = []
    for k in range(n):
        data, ctype = encode(images[k], fmt)
        frames.append(Frame(k, data, ctype, (float(poses.d[k] / D_NORM), float(poses.theta[k] / THETA_NORM)),
                            str(poses.condition[k])))
    return FrameSet(frames, source, seed)


def folder_stream(folder: str | Path, n: int | None = None) -> FrameSet:
    """The frames of a TaxiNet-format folder, in the order of its ``labels.csv`` (the first ``n``), with
    their labels in the sign of ``d`` the shipped models answer in (their scene's; labels.csv has TaxiNet's)."""
    from perception.dataset import read_folder
    from perception.scenes import TAXINET_D_SIGN, default_scene

    tf = read_folder(folder)
    targets, conditions = tf.targets.copy(), tf.conditions
    targets[:, 0] *= TAXINET_D_SIGN[default_scene()]
    count = len(tf) if n is None else min(n, len(tf))
    frames = []
    for k in range(count):
        data = tf.read_bytes(k)
        ctype = "image/png" if data[:8] == b"\x89PNG\r\n\x1a\n" else "image/jpeg"
        frames.append(Frame(k, data, ctype, (float(targets[k, 0]), float(targets[k, 1])), conditions[k]))
    if not frames:
        raise ValueError(f"{folder}: no frames")
    return FrameSet(frames, str(folder), None)
