"""How each tier's error grows when the camera's picture shifts: both models on the same perturbed frames.

A real camera differs from the renderer first in exposure, contrast, colour and sensor artefacts, none of
which moves the pose. :data:`PERTURBATIONS` are fixed, deterministic versions of such shifts, applied to the
full frame (before each model's own resizing, as a camera's would be); :func:`robustness` scores both tiers
on the same perturbed frames against the labels, so the fast tier's ratio to the slow model under each shift
says where the student is more fragile than its teacher. ``edgecloud-perception robustness`` prints it.
"""

from __future__ import annotations

import io
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray
from PIL import Image, ImageEnhance, ImageFilter

__all__ = ["PERTURBATIONS", "check_names", "format_robustness", "robustness"]

_Frame = NDArray[np.uint8]


def _pil(fn: Callable[[Image.Image], Image.Image]) -> Callable[[_Frame], _Frame]:
    return lambda a: np.asarray(fn(Image.fromarray(a)).convert("RGB"))


def _jpeg(quality: int) -> Callable[[_Frame], _Frame]:
    def f(a: _Frame) -> _Frame:
        buf = io.BytesIO()
        Image.fromarray(a).save(buf, "JPEG", quality=quality)
        return np.asarray(Image.open(buf).convert("RGB"))
    return f


def _noise(sigma: float) -> Callable[[_Frame], _Frame]:
    def f(a: _Frame) -> _Frame:
        # seeded by the frame itself: the same frame always gets the same noise
        rng = np.random.default_rng(int(a[::7, ::11].sum()))
        return np.clip(a + rng.normal(0.0, sigma, a.shape), 0, 255).astype(np.uint8)
    return f


def _gains(r: float, g: float, b: float) -> Callable[[_Frame], _Frame]:
    return lambda a: np.clip(a * np.array([r, g, b]), 0, 255).astype(np.uint8)


def _down_up(k: int) -> Callable[[_Frame], _Frame]:
    def f(a: _Frame) -> _Frame:
        im = Image.fromarray(a)
        w, h = im.size
        small = im.resize((max(w // k, 1), max(h // k, 1)), Image.Resampling.BOX)
        return np.asarray(small.resize((w, h), Image.Resampling.BILINEAR))
    return f


#: Name -> a function of a ``uint8`` ``(H, W, 3)`` frame. ``clean`` is the reference row.
PERTURBATIONS: dict[str, Callable[[_Frame], _Frame]] = {
    "clean": lambda a: a,
    "dark x0.6": _pil(lambda i: ImageEnhance.Brightness(i).enhance(0.6)),
    "bright x1.4": _pil(lambda i: ImageEnhance.Brightness(i).enhance(1.4)),
    "contrast x0.6": _pil(lambda i: ImageEnhance.Contrast(i).enhance(0.6)),
    "saturation x0.3": _pil(lambda i: ImageEnhance.Color(i).enhance(0.3)),
    "saturation x1.8": _pil(lambda i: ImageEnhance.Color(i).enhance(1.8)),
    "warm (1.15, 1, 0.85)": _gains(1.15, 1.0, 0.85),
    "blur 1 px": _pil(lambda i: i.filter(ImageFilter.GaussianBlur(1.0))),
    "blur 2 px": _pil(lambda i: i.filter(ImageFilter.GaussianBlur(2.0))),
    "sharpen x2.5": _pil(lambda i: ImageEnhance.Sharpness(i).enhance(2.5)),
    "JPEG q20": _jpeg(20),
    "noise 12/255": _noise(12.0),
    "1/3 resolution": _down_up(3),
}


def check_names(names: list[str]) -> list[str]:
    """``names`` if every one is a key of :data:`PERTURBATIONS`; else ``ValueError`` naming the unknown ones."""
    unknown = sorted(set(names) - set(PERTURBATIONS))
    if unknown:
        raise ValueError(f"unknown perturbation(s) {unknown}; known: {', '.join(PERTURBATIONS)}")
    return names


def robustness(fast: Any, slow: Any, images: _Frame, y_true: NDArray[np.floating[Any]],
               names: list[str] | None = None) -> dict[str, Any]:
    """RMSE (m, deg) of both tiers (:class:`perception.predictor.Predictor`) on ``images`` under each
    perturbation of ``names`` (default: all), and the fast tier's ratio to the slow model's."""
    from perception.runway import rmse_m_deg

    names = list(PERTURBATIONS) if names is None else check_names(names)
    rows: dict[str, Any] = {}
    for name in names:
        x = np.stack([PERTURBATIONS[name](a) for a in images])
        row: dict[str, float] = {}
        for kind, model in (("slow", slow), ("fast", fast)):
            y, _ = model.outputs(model.preprocessor.batch(x))
            row[f"{kind}_rmse_d_m"], row[f"{kind}_rmse_theta_deg"] = rmse_m_deg(y, y_true)
        row["ratio_d"] = row["fast_rmse_d_m"] / row["slow_rmse_d_m"]
        row["ratio_theta"] = row["fast_rmse_theta_deg"] / row["slow_rmse_theta_deg"]
        rows[name] = row
    return {"n": int(len(images)), "perturbations": rows}


def format_robustness(res: dict[str, Any], title: str) -> str:
    lines = [title, f"{'perturbation':<22} {'slow d (m)':>10} {'slow th (deg)':>13} {'fast d (m)':>10} "
                    f"{'fast th (deg)':>13} {'fast/slow d':>11} {'fast/slow th':>12}"]
    for name, r in res["perturbations"].items():
        lines.append(f"{name:<22} {r['slow_rmse_d_m']:>10.3f} {r['slow_rmse_theta_deg']:>13.3f} "
                     f"{r['fast_rmse_d_m']:>10.3f} {r['fast_rmse_theta_deg']:>13.3f} {r['ratio_d']:>11.2f} "
                     f"{r['ratio_theta']:>12.2f}")
    return "\n".join(lines)
