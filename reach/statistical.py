"""Statistical reachable sets: sample dynamics from the interval matrix, propagate, enclose.

**The number of samples.** A reachable tube computed from ``K`` sample dynamics comes with the guarantee
``G``: for a dynamics ``A`` drawn from ``Lambda``, ``P(RS(A, x, t) in RS(Lambda, x, t)) >= p``, with a type I
error of at most ``delta``. ``K`` is set by Jeffreys' Bayes-factor test as Zuliani, Platzer and Clarke use
it for Bayesian statistical model checking (HSCC 2010), the test behind the statistical reachable sets of
Ghosh and Duggirala: with ``q`` the unknown probability that a sampled trajectory lies in the set, test
``H0: q >= p`` against ``H1: q < p`` under a uniform prior ``Beta(1, 1)``. After ``K`` samples that all lie
in the set (true by construction: the set is their enclosure, and a fresh set of samples is drawn for each
computation), the posterior is ``Beta(K + 1, 1)`` and the Bayes factor is

    B(K, p) = [P(H0 | data) / P(H1 | data)] / [P(H0) / P(H1)]
            = [(1 - p^(K+1)) / p^(K+1)] * [p / (1 - p)].

``H0`` is accepted when ``B >= T``. Zuliani et al. (Theorem 1) bound the probability of a type I error
(accepting ``H0`` when ``H1`` holds) by ``pi1 / (pi1 + T * pi0)``, with the prior probabilities
``pi0 = P(q >= p) = 1 - p`` and ``pi1 = p`` of the uniform prior. Asking for that bound to be ``delta``
sets the threshold ``T(p, delta) = p (1 - delta) / (delta (1 - p))``, and the smallest ``K`` with
``B(K, p) >= T`` is then

    K(p, delta) = ceil( ln(delta) / ln(p) ) - 1,

which is also where the posterior probability of ``H0``, ``1 - p^(K+1)``, reaches ``1 - delta``. For
example ``K(0.95, 0.05) = 58`` and ``K(0.999, 0.001) = 6904``: ten times less room for error costs over a
hundred times the samples. (The same first author's code for a related paper uses this test with
``K = ceil(log(T + 1) / -log(p))``; we could not check which form 2109.07638 prints, so the form here is
derived from the theorem above, and tested against the Bayes factor.)

**The algorithm** (:func:`statistical_reach`). The test needs samples independent of the set it checks,
so a candidate tube is built first, then checked: (1) enclose the trajectories of ``K`` sampled dynamics;
(2) draw ``K`` fresh dynamics; if every trajectory stays in the tube at every step, accept it (``H0``);
(3) otherwise enlarge the tube to enclose the counterexamples too and go back to (2) with fresh samples.
A computation therefore costs at least ``2K`` propagations, and more when the first candidate is too
small; both the samples used and the rounds are reported.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from reach.sets import BoxTube

__all__ = ["NotConverged", "ReachModel", "ReachResult", "SampledDynamics", "bayes_factor", "bayes_threshold",
           "samples_for", "statistical_reach", "type_one_error_bound"]


def bayes_factor(k: int, p: float) -> float:
    """Jeffreys' Bayes factor of ``H0: q >= p`` after ``k`` successes in ``k`` trials, uniform prior.

    >>> round(bayes_factor(58, 0.95), 1)
    372.8
    """
    if not 0 < p < 1:
        raise ValueError("p must lie in (0, 1)")
    tail = p ** (k + 1)
    return (1 - tail) / tail * p / (1 - p)


def bayes_threshold(p: float, delta: float) -> float:
    """``T`` such that Zuliani et al.'s type I error bound ``pi1 / (pi1 + T pi0)`` equals ``delta``."""
    return p * (1 - delta) / (delta * (1 - p))


def type_one_error_bound(p: float, threshold: float) -> float:
    """Zuliani et al.'s bound on the type I error of Jeffreys' test with threshold ``T``, uniform prior."""
    return p / (p + threshold * (1 - p))


def samples_for(p: float, delta: float) -> int:
    """The smallest ``K`` with ``bayes_factor(K, p) >= bayes_threshold(p, delta)`` (module docstring).

    >>> samples_for(0.95, 0.05), samples_for(0.99, 0.01), samples_for(0.999, 0.001)
    (58, 458, 6904)
    """
    if not 0 < p < 1:
        raise ValueError("the confidence p must lie in (0, 1)")
    if not 0 < delta < 1:
        raise ValueError("the type I error delta must lie in (0, 1)")
    t = bayes_threshold(p, delta)
    k = max(math.ceil(math.log(delta) / math.log(p)) - 1, 1)
    while bayes_factor(k, p) < t * (1 - 1e-12):  # guard the float rounding of the closed form
        k += 1
    while k > 1 and bayes_factor(k - 1, p) >= t * (1 + 1e-12):
        k -= 1
    return k


class SampledDynamics(Protocol):
    """What a statistical tube needs of a system: draw ``k`` sample dynamics, and the trajectories
    ``(k, T+1, n)`` of each from ``x0``. :class:`reach.intervals.UncertainLinearSystem` (a sample is a
    matrix) and :class:`reach.rover.PerturbedBicycle` (a sample is a perturbation of the nonlinear bicycle)
    are two."""

    def sample(self, rng: np.random.Generator, k: int) -> NDArray[np.float64]: ...

    def propagate(self, samples: NDArray[np.float64], x0: ArrayLike, controls: ArrayLike | None = None,
                  steps: int | None = None) -> NDArray[np.float64]: ...


@dataclass(frozen=True)
class ReachResult:
    tube: BoxTube
    samples: int  # dynamics sampled in all, candidate and tests
    rounds: int  # tests run until one passed
    seconds: float
    states: NDArray[np.float64] | None = None  # every sampled trajectory, when kept


class NotConverged(RuntimeError):
    """No test passed within ``max_rounds`` (the dynamics spread more than the samples can pin down)."""


def statistical_reach(system: SampledDynamics, x0: ArrayLike, *, samples: int, rng: np.random.Generator,
                      controls: ArrayLike | None = None, steps: int | None = None, keep_states: bool = False,
                      max_rounds: int = 100) -> ReachResult:
    """A box tube that passed Jeffreys' test with ``samples`` fresh sampled dynamics (see the module
    docstring), and its compute time."""
    if samples < 1:
        raise ValueError("samples must be >= 1")
    t = time.perf_counter()

    def run() -> NDArray[np.float64]:
        return system.propagate(system.sample(rng, samples), x0, controls, steps)

    first = run()
    tube = BoxTube.enclosing(first)
    kept = [first] if keep_states else []
    for rounds in range(1, max_rounds + 1):
        fresh = run()
        if keep_states:
            kept.append(fresh)
        if tube.contains_states(fresh).all():
            states = np.concatenate(kept) if keep_states else None
            return ReachResult(tube, samples * (rounds + 1), rounds, time.perf_counter() - t, states)
        both = BoxTube.enclosing(fresh)
        tube = BoxTube(np.minimum(tube.lo, both.lo), np.maximum(tube.hi, both.hi))
    raise NotConverged(f"no test of {samples} samples passed in {max_rounds} rounds")


@dataclass(frozen=True)
class ReachModel:
    """A compute model of the paper: a confidence ``p`` and type I error ``delta``, hence ``K`` samples."""

    name: str
    p: float
    delta: float

    @property
    def samples(self) -> int:
        return samples_for(self.p, self.delta)

    def __call__(self, system: SampledDynamics, x0: ArrayLike, *, rng: np.random.Generator,
                 controls: ArrayLike | None = None, steps: int | None = None,
                 keep_states: bool = False) -> ReachResult:
        return statistical_reach(system, x0, samples=self.samples, rng=rng, controls=controls, steps=steps,
                                 keep_states=keep_states)
