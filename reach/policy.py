"""The reachable-set selector of Eq. offPolRS and the loss of Eq. loss_nav, on the selector library's policies.

A step's output is a tube (one box per time step of the horizon), carried through the selector's
vectorized policies as a flat row (:meth:`reach.sets.BoxTube.to_vector`). With ``Theta_fast =
B_{1/(1-eps)}(y_fast)`` and ``Theta_slow = y_slow``, Eq. loss_nav gives ``L(Theta) = 0`` when the set
misses the unsafe set ``U`` and ``inf`` otherwise. The expected loss gap of Lemma 1 estimated from the
fast output alone is then ``inf`` when the bloated fast set meets ``U`` (the fast answer cannot certify
the maneuver; the slow one might) and ``0`` when it does not (``Theta_fast`` already certifies it, and by
Property 3 so would the slow set). So the selector's decision, ``gap > (beta/alpha) * c_slow``, is exactly
Eq. offPolRS: call the slow model iff ``B_{1/(1-eps)}(y_fast)`` meets ``U``, whatever the finite costs.

:func:`reach_policies` builds Fast, Slow, Random, Selector and Oracle from the selector library's registry,
so this scenario is scored by the same code as the other two.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from reach.sets import BoxTube
from reach.unsafe import Unsafe
from selector import make_policy
from selector.estimators import LossGapEstimator
from selector.features import Scores

__all__ = ["BloatedReachGap", "TubeCodec", "nav_loss", "reach_policies", "verdict_loss"]


@dataclass(frozen=True)
class TubeCodec:
    """How a tube of ``steps`` boxes in ``dim`` dimensions is laid out in a row, and which dimensions are
    the position that ``U`` lives in."""

    steps: int
    dim: int
    position: tuple[int, int] = (0, 1)

    def decode(self, row: ArrayLike) -> BoxTube:
        return BoxTube.from_vector(row, self.steps, self.dim)

    def rows(self, tubes: Sequence[BoxTube]) -> NDArray[np.float64]:
        return np.stack([t.to_vector() for t in tubes])


def meets(tube: BoxTube, unsafe: Unsafe, position: tuple[int, int] = (0, 1)) -> bool:
    """Does any step's box, projected on the position, meet ``U``?"""
    p = tube.project(position)
    return bool(unsafe.intersects(p.lo, p.hi).any())


def nav_loss(rows: ArrayLike, unsafe: Unsafe, codec: TubeCodec, *, mu: float = 1.0) -> NDArray[np.float64]:
    """Eq. loss_nav per row: 0 if ``B_mu(tube)`` misses ``U``, ``inf`` otherwise."""
    r = np.atleast_2d(np.asarray(rows, dtype=float))
    out = np.zeros(r.shape[0])
    for i, row in enumerate(r):
        t = codec.decode(row)
        if meets(t.bloat(mu) if mu != 1.0 else t, unsafe, codec.position):
            out[i] = np.inf
    return out


def verdict_loss(meets_unsafe: ArrayLike, slow_meets_unsafe: ArrayLike) -> NDArray[np.float64]:
    """``inf`` where a set's verdict (does it meet ``U``) differs from the slow set's, else 0 (module docstring).

    >>> verdict_loss([True, False, True, False], [False, False, True, True]).tolist()
    [inf, 0.0, 0.0, inf]
    """
    a, b = np.asarray(meets_unsafe, dtype=bool), np.asarray(slow_meets_unsafe, dtype=bool)
    return np.where(a != b, np.inf, 0.0)


@dataclass(frozen=True)
class BloatedReachGap:
    """The loss-gap estimate behind Eq. offPolRS: ``inf`` iff ``B_{1/(1-eps)}(y_fast)`` meets ``U``, else 0.

    ``eps`` comes from :func:`reach.calibration.calibrate_epsilon` (Property 3).
    """

    eps: float
    unsafe: Unsafe
    codec: TubeCodec

    def __post_init__(self) -> None:
        if not 0 <= self.eps < 1:
            raise ValueError("eps must lie in [0, 1)")

    @property
    def name(self) -> str:
        return "rs_bloat"

    @property
    def mu(self) -> float:
        return 1.0 / (1.0 - self.eps)

    def estimate(self, y_fast: ArrayLike, scores: Scores | None = None) -> Any:
        """``inf`` where the bloated fast set meets ``U``, else ``0`` (``scores`` are not used)."""
        g = nav_loss(y_fast, self.unsafe, self.codec, mu=self.mu)
        return float(g[0]) if np.ndim(y_fast) == 1 else g

    def score(self, y_fast: ArrayLike, scores: Scores | None = None) -> tuple[str, Any]:
        """1 where the bloated fast set meets ``U``, else 0: what the decision is a function of."""
        hit = np.isinf(np.asarray(self.estimate(y_fast), dtype=float)).astype(float)
        return "bloated_set_meets_unsafe", float(hit) if np.ndim(y_fast) == 1 else hit

    def to_dict(self) -> dict[str, Any]:
        return {"kind": "rs_bloat", "eps": self.eps, "mu": self.mu, "equation": "offPolRS"}


def reach_policies(eps: float, unsafe: Unsafe, codec: TubeCodec, *, seed: int = 0) -> dict[str, Any]:
    """Fast, Slow, Random, Selector (Eq. offPolRS) and Oracle, from the selector library's registry.

    The oracle knows both tubes and calls the slow model exactly when that lowers the loss
    (:func:`verdict_loss`): when the bloated fast set's verdict differs from the slow set's (a false alarm
    it would raise, or an unsafe step it would certify).
    """
    mu = 1.0 / (1.0 - eps)
    estimator: LossGapEstimator = BloatedReachGap(eps, unsafe, codec)  # typed: mypy checks the protocol

    def gap(y_fast: Any, y_slow: Any, y_true: Any) -> Any:
        fast = np.isinf(nav_loss(y_fast, unsafe, codec, mu=mu))
        return verdict_loss(fast, np.isinf(nav_loss(y_slow, unsafe, codec)))  # the slow set's own loss is 0

    return {
        "fast": make_policy("fast"),
        "slow": make_policy("slow"),
        "random": make_policy("random", p=0.5, seed=seed),
        "selector": make_policy("selector", estimator=estimator, name="selector:rs_bloat"),
        "oracle": make_policy("oracle", gap_fn=gap),
    }
