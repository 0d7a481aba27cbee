"""Named one-dimensional features of the fast tier's output, for the empirical loss-gap table.

A feature maps a batch of fast outputs to one number per input. Two kinds:

* features of the answer ``y_fast`` (shape ``(..., m)``): the paper's bounds depend on ``||y_fast||^2`` only,
  so ``sq_norm`` is the default and a table on it is directly comparable with them; ``abs:<k>`` is
  ``|y_fast[k]|`` for one output coordinate;
* ``score:<name>``: a scalar the fast tier emits beside its answer (for the perception models, the gap head's
  ``score:gap_head``), passed in ``scores={"<name>": value or array}``. A table keyed on a score refuses an
  input that does not carry that score, rather than guess.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

import numpy as np
from numpy.typing import ArrayLike, NDArray

from selector.errors import ConfigError, UnknownNameError

__all__ = ["FEATURES", "SCORE_PREFIX", "Scores", "compute_feature", "feature_names", "score_name"]

Feature = Callable[[NDArray[np.float64]], NDArray[np.float64]]
#: Scalar scores the fast tier emits, by name: one float per input, or one array for a batch.
Scores = Mapping[str, ArrayLike]
SCORE_PREFIX = "score:"

FEATURES: dict[str, Feature] = {
    "sq_norm": lambda y: np.square(y).sum(axis=-1),
    "norm": lambda y: np.sqrt(np.square(y).sum(axis=-1)),
    "max_abs": lambda y: np.abs(y).max(axis=-1),
    "l1": lambda y: np.abs(y).sum(axis=-1),
}


def feature_names() -> list[str]:
    return sorted(FEATURES) + ["abs:<k>", f"{SCORE_PREFIX}<name>"]


def score_name(feature: str) -> str | None:
    """``"gap_head"`` for ``"score:gap_head"``; ``None`` for a feature of ``y_fast``."""
    return feature[len(SCORE_PREFIX):] if feature.startswith(SCORE_PREFIX) else None


def compute_feature(name: str, y_fast: ArrayLike, scores: Scores | None = None) -> NDArray[np.float64]:
    """The feature ``name`` of every row of ``y_fast`` (shape ``(..., m)``, or ``(m,)`` for one input).

    Raises:
        ConfigError: a ``score:`` feature whose score is missing from ``scores``, or not finite.
        UnknownNameError: an unknown feature name.
    """
    score = score_name(name)
    if score is not None:
        if not score:
            raise UnknownNameError("feature", name, feature_names())
        if scores is None or score not in scores:
            have = ", ".join(sorted(scores)) if scores else "none"
            raise ConfigError(f"this table is keyed on the fast tier's score {score!r}, which the input does not "
                              f"carry (scores given: {have})")
        s = np.asarray(scores[score], dtype=float)
        if not np.isfinite(s).all():
            raise ConfigError(f"score {score!r} is not finite")
        return s
    y = np.asarray(y_fast, dtype=float)
    if y.ndim == 0:
        y = y.reshape(1)
    if name in FEATURES:
        return FEATURES[name](y)
    if name.startswith("abs:"):
        try:
            k = int(name[4:])
        except ValueError:
            raise UnknownNameError("feature", name, feature_names()) from None
        if not -y.shape[-1] <= k < y.shape[-1]:
            raise UnknownNameError("feature", name, [f"abs:{i}" for i in range(y.shape[-1])])
        return np.abs(y[..., k])
    raise UnknownNameError("feature", name, feature_names())
