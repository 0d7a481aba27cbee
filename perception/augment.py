"""Photometric jitter of the fast tier's training inputs: the student learns the teacher's clean answer under
shifts of exposure, contrast, colour and sensor noise that do not move the pose.

Why: the student distilled on clean renders is more fragile than its teacher to exactly such shifts. On
synthetic day test frames (both tiers on the same perturbed frames), darkening a frame
to 0.6 of its brightness raises the shipped tier's heading RMSE to 1.36 times the slow model's (1.03 on the
clean frames), and 1.8 times the saturation to 1.31 times; blur, JPEG and noise leave the ratio near 1. A
camera whose exposure or colour differs from the renderer's is the first thing a real frame brings.

Each jittered image gets its own factors, drawn from a generator seeded by the caller (a training step), so a
resumed run jitters exactly as an uninterrupted one. The operations are torchvision's
(:mod:`torchvision.transforms.v2.functional`), applied per image to ``[0, 1]`` float tensors; the colour
temperature (a gain per channel) is a plain product.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch
import torchvision.transforms.v2.functional as TF
from numpy.typing import NDArray

from perception.preprocess import Preprocessor

__all__ = ["PhotometricJitter", "training_batch"]


@dataclass(frozen=True)
class PhotometricJitter:
    """Per-image photometric jitter with probability ``p``; the ranges are those of the factors drawn.

    Factors are log-uniform in their range (brightness 0.5 and 2.0 are equally far from 1), applied in the
    order brightness, contrast, saturation, gamma, channel gains, noise; the result is clipped to ``[0, 1]``.
    """

    p: float = 0.5
    brightness: tuple[float, float] = (0.5, 1.5)
    contrast: tuple[float, float] = (0.6, 1.4)
    saturation: tuple[float, float] = (0.3, 1.8)
    gamma: tuple[float, float] = (0.7, 1.4)
    channel_gain: tuple[float, float] = (0.87, 1.15)
    noise_sigma: tuple[float, float] = (0.0, 0.03)

    def __post_init__(self) -> None:
        if not 0.0 <= self.p <= 1.0:
            raise ValueError(f"the jitter probability must be in [0, 1], got {self.p}")
        for name in ("brightness", "contrast", "saturation", "gamma", "channel_gain"):
            lo, hi = getattr(self, name)
            if not 0 < lo <= hi:
                raise ValueError(f"{name} must be a range 0 < low <= high, got {(lo, hi)}")
        lo, hi = self.noise_sigma
        if not 0 <= lo <= hi:
            raise ValueError(f"noise_sigma must be a range 0 <= low <= high, got {(lo, hi)}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> PhotometricJitter:
        kw: dict[str, Any] = {k: (tuple(v) if isinstance(v, list) else v) for k, v in data.items()}
        return cls(**kw)

    def __call__(self, x: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        """``x``: ``(n, 3, H, W)`` float in ``[0, 1]``; a new tensor, with about ``p * n`` images jittered."""
        if x.ndim != 4 or x.shape[1] != 3:
            raise ValueError(f"expected a batch (n, 3, H, W), got {tuple(x.shape)}")
        n = x.shape[0]
        pick = torch.rand(n, generator=generator) < self.p

        def draw(rng: tuple[float, float], size: tuple[int, ...] = ()) -> torch.Tensor:
            lo, hi = math.log(rng[0]), math.log(rng[1])
            return torch.exp(lo + (hi - lo) * torch.rand((n, *size), generator=generator))

        # every factor is drawn for every image, picked or not: the stream does not depend on the picks
        b, c, s, g = draw(self.brightness), draw(self.contrast), draw(self.saturation), draw(self.gamma)
        gains = draw(self.channel_gain, (3,))
        lo, hi = self.noise_sigma
        sigma = lo + (hi - lo) * torch.rand(n, generator=generator)
        noise = torch.randn(x.shape, generator=generator)
        out = x.clone()
        for k in torch.nonzero(pick).flatten().tolist():
            im = TF.adjust_brightness(x[k], float(b[k]))
            im = TF.adjust_contrast(im, float(c[k]))
            im = TF.adjust_saturation(im, float(s[k]))
            im = TF.adjust_gamma(im.clamp(0.0, 1.0), float(g[k]))
            im = im * gains[k][:, None, None] + sigma[k] * noise[k]
            out[k] = im.clamp(0.0, 1.0)
        return out


def training_batch(jitter: PhotometricJitter | None, images: NDArray[np.uint8], pre: Preprocessor,
                   key: Sequence[int]) -> torch.Tensor:
    """A training batch of ``images`` (``(n, H, W, 3)`` uint8) standardized as ``pre.normalize`` does,
    ``(n, 3, H, W)`` float32; with a ``jitter``, jittered first by a generator seeded by ``key`` (a run's seed
    and step: a resumed run draws the same). Both training stages build their batches here."""
    if jitter is None:
        return torch.from_numpy(pre.normalize(images))
    gen = torch.Generator().manual_seed(int(np.random.default_rng(list(key)).integers(2**62)))
    x01 = torch.from_numpy(images).permute(0, 3, 1, 2).float() / 255.0
    m = torch.tensor(pre.mean, dtype=torch.float32)[:, None, None]
    s = torch.tensor(pre.std, dtype=torch.float32)[:, None, None]
    return ((jitter(x01, gen) - m) / s).contiguous()
