"""Calibrating ``eps`` of Property 3: how far the fast tube must be bloated to hold the slow one.

For one pair of tubes the smallest factor is, per step and dimension, the distance from the fast box's
center to the far side of the slow box over the fast box's half-width; a step's factor is the largest of
these, a run's (a route's) the largest over its steps, and the calibration's the largest over its runs:

    mu_run = max over steps, dims of  max(|hi_slow - c_fast|, |lo_slow - c_fast|) / r_fast,
    mu* = max over runs of mu_run,      eps = 1 - 1 / mu*    (0 when mu* <= 1).

**The guarantee.** By construction ``RS_slow is in B_{1/(1-eps)}(RS_fast)`` at every step of every
calibration run. The unit of the guarantee is the *run*: the steps of one route are serially dependent
(neighbouring states, the same plan, the same gain), so they are not exchangeable, but whole runs drawn
independently from one distribution of routes are. For a new run exchangeable with the ``N`` calibration
runs, the probability that it needs a larger factor than all ``N`` (at any of its steps) is at most
``1 / (N + 1)``: each of the ``N + 1`` runs is equally likely to be the one that needs the most. So the
bound improves with more routes, not with longer ones. It is about runs like the calibration's (their
routes, speeds, horizons, the same two models); it says nothing about others, and it inherits the
statistical nature of both tubes.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from reach.sets import BoxTube

__all__ = ["EpsCalibration", "bloat_factor", "calibrate_epsilon"]


def bloat_factor(fast: BoxTube, slow: BoxTube, *, dims: list[int] | None = None, tol: float = 1e-12) -> float:
    """The smallest ``mu`` with ``slow`` inside ``B_mu(fast)`` at every step (``inf`` if none exists).

    >>> f = BoxTube(np.array([[0.0]]), np.array([[2.0]]))     # center 1, half-width 1
    >>> bloat_factor(f, BoxTube(np.array([[-0.5]]), np.array([[2.2]])))
    1.5
    """
    if dims is not None:
        fast, slow = fast.project(dims), slow.project(dims)
    if fast.lo.shape != slow.lo.shape:
        raise ValueError(f"tubes of shapes {fast.lo.shape} and {slow.lo.shape}")
    c, r = fast.center, fast.radius
    reach = np.maximum(np.abs(slow.hi - c), np.abs(slow.lo - c))
    with np.errstate(divide="ignore", invalid="ignore"):
        need = np.where(r > tol, reach / np.where(r > tol, r, 1.0), np.where(reach <= tol, 0.0, np.inf))
    return float(need.max()) if need.size else 0.0


@dataclass(frozen=True)
class EpsCalibration:
    eps: float
    mu: float
    runs: int
    steps: int = 0
    per_run_mu: list[float] = field(default_factory=list)

    @property
    def exceed_probability_bound(self) -> float:
        """``1 / (N + 1)``: the chance a new exchangeable run needs more bloating than every calibration run."""
        return 1.0 / (self.runs + 1)

    def to_dict(self) -> dict[str, Any]:
        return {"eps": self.eps, "mu": self.mu, "runs": self.runs, "steps": self.steps,
                "exceed_probability_bound": self.exceed_probability_bound, "per_run_mu": list(self.per_run_mu)}


def calibrate_epsilon(runs: Iterable[Sequence[tuple[BoxTube, BoxTube]]], *,
                      dims: list[int] | None = None) -> EpsCalibration:
    """``eps`` from the ``(fast, slow)`` tube pairs of each calibration run (see the module docstring).

    ``runs`` holds one sequence of step pairs per run: the guarantee counts runs, not steps.

    >>> f = BoxTube(np.zeros((3, 2)), np.ones((3, 2)))
    >>> s = BoxTube(np.full((3, 2), -0.25), np.full((3, 2), 1.0))
    >>> cal = calibrate_epsilon([[(f, s), (f, f)], [(f, f)]])   # two runs; mu = 0.75 / 0.5 = 1.5
    >>> round(cal.eps, 6), cal.runs, cal.steps, round(cal.exceed_probability_bound, 4)
    (0.333333, 2, 3, 0.3333)
    """
    mus: list[float] = []
    steps = 0
    for run in runs:
        run = list(run)
        if not run:
            raise ValueError("a calibration run has no steps")
        steps += len(run)
        mus.append(max(bloat_factor(f, s, dims=dims) for f, s in run))
    if not mus:
        raise ValueError("no calibration runs")
    mu = max(mus)
    if math.isinf(mu):
        raise ValueError("a fast tube has zero width where the slow one does not: no bloating can hold it")
    eps = 0.0 if mu <= 1 else 1 - 1 / mu
    return EpsCalibration(eps, max(mu, 1.0), len(mus), steps, mus)
