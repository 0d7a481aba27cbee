"""The selector's calibration for the perception models: paired outputs on held-out calibration images.

Both tiers run on the same frames (each with its own preprocessing); the pairs ``(y_fast, y_slow, y_true)``
are in the normalized units the models output (``d / 10``, ``theta / 30``), clipped to the label box as the
predictors serve them, and the fast tier's scores come with them. They feed :func:`selector.calibrate`:

* the empirical table of ``E[L(y_fast, y_slow) | s]``, keyed on the fast tier's gap score ``s``
  (``score:gap_head``; Lemma 1: no ground truth at run time), recording which weights emitted the scores;
* ``epsilon`` for ``delta`` from Eq. coresetDNN (two-sided, per coordinate), with the finite-sample order
  statistic;
* ``M``, the *physical* bound: every served output lies in the label box (``|d| <= 10 m``,
  ``|theta| <= 25 deg``), so no two are more than ``physical_loss_bound(LABEL_BOX)`` apart.

Which images: :data:`CALIBRATION_IMAGES`, a range of the calibration split that no other stage touches (the
model card's ``data`` section lists every stage's images, and a test checks that they are disjoint).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from perception.dataset import iter_generate
from perception.predictor import Predictor
from perception.runway import LABEL_BOX
from selector import Calibration, calibrate, physical_loss_bound, squared_l2

__all__ = ["CALIBRATION_IMAGES", "LABEL_BOX", "calibrate_on_pairs", "calibrate_selector", "card_entry",
           "flip_outputs", "paired_outputs"]

#: ``(split, first image, count)`` of the selector's calibration pairs: 12,000 frames. With 4,000 the isotonic
#: table's lowest row read 4.0e-4 where 8,000 more frames of the same range averaged 4.8e-4 (the lowest
#: block of a monotone fit is the minimum over prefixes, biased low on few samples), enough for the selector
#: to keep frames local just where every call still paid.
CALIBRATION_IMAGES = ("calibration", 4000, 12000)


def card_entry(cal: Calibration, images: tuple[str, int, int],
               file: str = "selector_calibration.json") -> dict[str, Any]:
    """The model card's ``selector_calibration`` section for ``cal``, fitted on ``images`` and saved as ``file``."""
    return {"file": file, "images": list(images), "feature": cal.table.feature if cal.table else None,
            "source": cal.table.source if cal.table else None}


def flip_outputs(y: NDArray[np.float64]) -> NDArray[np.float64]:
    """What a mirrored frame's answer says about the original: mirroring negates ``d`` and ``theta``."""
    return -y


def paired_outputs(fast: Predictor, slow: Predictor, split: str, start: int, n: int, *, seed: int = 0,
                   mirror: bool = False) -> dict[str, NDArray[Any]]:
    """Both tiers on images ``start .. start + n`` of a split.

    Returns ``y_fast``, ``y_slow``, ``y_true`` (``(n, 2)``, normalized), ``condition`` and ``brightness``
    (the mean pixel value, 0..255) per frame, one ``score:<name>`` array per fast-tier score and, with
    ``mirror``, ``y_fast_mirror``: the fast tier's answer on the mirrored frame, flipped back.
    """
    parts: dict[str, list[NDArray[Any]]] = {}

    def add(key: str, value: NDArray[Any]) -> None:
        parts.setdefault(key, []).append(value)

    for images, poses in iter_generate(split, n, seed=seed, start=start):
        yf, scores = fast.outputs(fast.preprocessor.batch(images))
        ys, _ = slow.outputs(slow.preprocessor.batch(images))
        add("y_fast", yf)
        add("y_slow", ys)
        add("y_true", poses.targets.astype(np.float64))
        add("condition", poses.condition)
        add("brightness", images.reshape(len(images), -1).mean(axis=1))
        for name, v in scores.items():
            add(f"score:{name}", v)
        if mirror:
            ym, _ = fast.outputs(fast.preprocessor.batch(images[:, :, ::-1]))
            add("y_fast_mirror", flip_outputs(ym))
    if not parts:
        raise ValueError("no images: n must be >= 1")
    return {k: np.concatenate(v) for k, v in parts.items()}


def scores_of(pairs: dict[str, NDArray[Any]]) -> dict[str, NDArray[np.float64]]:
    """The fast-tier scores in a pairs dict, by name (without the ``score:`` prefix)."""
    return {k[len("score:"):]: v for k, v in pairs.items() if k.startswith("score:")}


def calibrate_on_pairs(pairs: dict[str, NDArray[Any]], fast: Predictor, slow: Predictor, *, delta: float = 0.05,
                       score: str = "gap_head", n_bins: int = 24, min_count: int = 50,
                       metadata: dict[str, Any] | None = None) -> Calibration:
    """The selector's calibration from paired outputs (``y_fast``, ``y_slow``, ``y_true`` and the fast tier's
    ``score:<name>`` arrays, as :func:`paired_outputs` returns them) of held-out frames."""
    gap = squared_l2(pairs["y_fast"], pairs["y_slow"])
    scores = scores_of(pairs)
    feature = f"score:{score}" if score in scores else "sq_norm"
    return calibrate(
        pairs["y_fast"], pairs["y_slow"], pairs["y_true"], delta=delta, relation="two_sided", finite_sample=True,
        M=physical_loss_bound(*LABEL_BOX), feature=feature, method="isotonic", n_bins=n_bins, min_count=min_count,
        scores=scores, source=fast.identity if feature.startswith("score:") else None,
        metadata=(metadata or {}) | {
            "outputs": "normalized (d/10, theta/30), clipped to the label box", "fast": fast.identity,
            "slow": slow.identity, "M_observed_max": float(gap.max()), "mean_loss_gap": float(gap.mean())},
    )


def calibrate_selector(fast: Predictor, slow: Predictor, *, images: tuple[str, int, int] = CALIBRATION_IMAGES,
                       seed: int = 0, delta: float = 0.05, score: str = "gap_head", n_bins: int = 24,
                       min_count: int = 50) -> tuple[Calibration, dict[str, NDArray[Any]]]:
    """Fit the selector's calibration on ``images``; returns it and the pairs it was fitted on."""
    split, start, n = images
    pairs = paired_outputs(fast, slow, split, start, n, seed=seed)
    cal = calibrate_on_pairs(pairs, fast, slow, delta=delta, score=score, n_bins=n_bins, min_count=min_count,
                             metadata={"split": split, "start": start, "n": n, "seed": seed})
    return cal, pairs
