"""The linear-regression scenario of Sections 4.1 and 5.1, reproduced.

The task: ``x ~ N(0, I_4)``, ``y = clip(0.5 + S x + noise, 0, 1)`` with a fixed random ``S`` scaled so the
outputs fill ``[0, 1]^4``. Both compute models are linear regressions ``f(x) = clip(A x + b, 0, 1)``:

* ``f_slow`` is ordinary least squares on the full training set (``n_train`` samples);
* ``f_fast`` is weighted least squares on a **leverage-score coreset** of ``coreset_size`` rows of the same
  set: rows drawn with replacement with probability proportional to their statistical leverage
  ``l_i = ||Q_i||^2`` (``Q`` from a thin QR of ``[X, 1]``) and reweighted by ``1 / (k p_i)``, the
  sampling scheme of Drineas, Mahoney and Muthukrishnan (SODA 2006), which gives the relative-error
  guarantee that coreset results such as Boutsidis et al. (2012) build on.

Two settings share the task and the slow model:

* ``paper``: the paper's premise taken literally, Property 1 with a known ``eps``: the fast output is
  drawn inside Eq. coresetLR's interval, ``y_fast = y_slow * (1 + eps * U)`` with ``U`` per coordinate
  from ``placement``: ``uniform`` (``U ~ U[0, 1]``, the default), ``far`` (``U = 1``: the fast output at
  the far end of the interval, where the bound of Eq. offPolLR is exact) or ``beta:A,B``;
* ``coreset``: the real coreset model above. Its outputs err on both sides of ``y_slow``, so Eq. coresetLR
  (one-sided) holds for no finite eps on most inputs; the eps that a ``1 - delta`` share satisfies is
  measured for the two-sided relation of Eq. coresetDNN, which Eq. offPolDNN then uses.

Both use the paper's costs (``c_fast = 1 s``, ``c_slow = 2.5 s``), ``alpha = 1``, ``beta = 0.003`` and
score against the slow model (Lemma 1).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from selector import (
    Budget,
    BudgetedPolicy,
    Calibration,
    Costs,
    OraclePolicy,
    Policy,
    RandomPolicy,
    RewardWeights,
    SelectorPolicy,
    calibrate,
    headline,
    make_policy,
    per_sample_epsilon,
    physical_loss_bound,
    score_actions,
    stream_losses,
)
from selector.benchmark import Summary, relative_change

__all__ = [
    "LinRegConfig",
    "LinRegResult",
    "LinearModel",
    "SyntheticTask",
    "fit_least_squares",
    "leverage_coreset",
    "leverage_scores",
    "readings_of_an_improvement",
    "run",
]

Setting = Literal["paper", "coreset"]
Array = NDArray[np.float64]

#: The figure the paper reports for this scenario (Section 5.1).
PAPER_IMPROVEMENT = 2.454


@dataclass(frozen=True)
class LinearModel:
    """``f(x) = clip(A x + b, 0, 1)``: a linear regression whose outputs live in ``[0, 1]^m``."""

    A: Array
    b: Array

    def predict(self, x: Array) -> Array:
        return np.clip(x @ self.A.T + self.b, 0.0, 1.0)


@dataclass(frozen=True)
class SyntheticTask:
    """The data-generating process: ``y = clip(0.5 + S x + noise, 0, 1)``."""

    S: Array
    noise_std: float
    dim: int = 4

    @classmethod
    def make(cls, seed: int, *, dim: int = 4, spread: float = 0.2, noise_std: float = 0.08) -> SyntheticTask:
        rng = np.random.default_rng(seed)
        S = rng.normal(size=(dim, dim))
        S *= spread / np.linalg.norm(S, axis=1, keepdims=True)  # each output has std ~ spread
        return cls(S, noise_std, dim)

    def inputs(self, rng: np.random.Generator, n: int) -> Array:
        return rng.standard_normal((n, self.dim))

    def outputs(self, rng: np.random.Generator, x: Array) -> Array:
        y = 0.5 + x @ self.S.T + self.noise_std * rng.standard_normal((x.shape[0], self.dim))
        return np.clip(y, 0.0, 1.0)


def _design(x: Array) -> Array:
    return np.hstack([x, np.ones((x.shape[0], 1))])


def fit_least_squares(x: Array, y: Array, weights: Array | None = None) -> LinearModel:
    """(Weighted) ordinary least squares with an intercept."""
    X = _design(x)
    if weights is not None:
        w = np.sqrt(weights)[:, None]
        X, y = X * w, y * w
    coef = np.asarray(np.linalg.lstsq(X, y, rcond=None)[0], dtype=np.float64)
    return LinearModel(A=coef[:-1].T.copy(), b=coef[-1].copy())


def leverage_scores(x: Array) -> Array:
    """Statistical leverage of every row of the design ``[x, 1]``: ``||Q_i||^2`` from a thin QR."""
    Q, _ = np.linalg.qr(_design(x), mode="reduced")
    return np.square(Q).sum(axis=1)


def leverage_coreset(x: Array, k: int, rng: np.random.Generator) -> tuple[NDArray[np.int64], Array]:
    """Leverage-score sampling: ``k`` row indices drawn with replacement and their weights ``1/(k p_i)``."""
    lev = leverage_scores(x)
    p = lev / lev.sum()
    idx = rng.choice(x.shape[0], size=k, replace=True, p=p)
    return idx, 1.0 / (k * p[idx])


Placement = Callable[[np.random.Generator, tuple[int, ...]], Array]


def parse_placement(spec: str) -> Placement:
    """``uniform``, ``far`` or ``beta:A,B``: the law of ``U`` in ``y_fast = y_slow * (1 + eps * U)``."""
    if spec == "uniform":
        return lambda rng, shape: rng.random(shape)
    if spec == "far":
        return lambda rng, shape: np.ones(shape)
    if spec.startswith("beta:"):
        try:
            a, b = (float(v) for v in spec[5:].split(","))
        except ValueError:
            raise ValueError(f"placement {spec!r}: expected beta:A,B with two numbers") from None
        if not (a > 0 and b > 0):
            raise ValueError(f"placement {spec!r}: A and B must be > 0")
        return lambda rng, shape: rng.beta(a, b, shape)
    raise ValueError(f"placement must be 'uniform', 'far' or 'beta:A,B', got {spec!r}")


@dataclass(frozen=True)
class LinRegConfig:
    """Every knob of the reproduction; the defaults are the paper's setting."""

    setting: Setting = "paper"
    epsilon: float = 0.1  # the paper's eps, used by the 'paper' setting's generator
    placement: str = "uniform"  # where y_fast falls inside Eq. coresetLR's interval ('paper' setting)
    trials: int = 100
    steps: int = 100_000
    n_train: int = 100_000
    coreset_size: int = 40
    n_calibration: int = 20_000
    #: share of calibration samples allowed outside the coreset relation; ``None``: 0 for ``paper`` (the
    #: relation holds everywhere by construction), 0.05 for ``coreset``.
    delta: float | None = None
    c_fast: float = 1.0
    c_slow: float = 2.5
    alpha: float = 1.0
    beta: float = 0.003
    random_p: float = 0.5
    budget_rate: float | None = 0.1
    seed: int = 0
    checkpoints: int = 200

    def __post_init__(self) -> None:
        if self.setting not in ("paper", "coreset"):
            raise ValueError(f"setting must be 'paper' or 'coreset', got {self.setting!r}")
        for name in ("trials", "steps", "n_train", "coreset_size", "n_calibration", "checkpoints"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1")
        if self.coreset_size < 5:
            raise ValueError("coreset_size must be >= 5 (the regression has 5 coefficients per output)")
        if not 0 <= self.epsilon < 1:
            raise ValueError("epsilon must lie in [0, 1)")
        if self.budget_rate is not None and not 0 < self.budget_rate <= 1:
            raise ValueError("budget_rate must lie in (0, 1]")
        if self.delta is not None and not 0 <= self.delta < 1:
            raise ValueError("delta must lie in [0, 1)")
        parse_placement(self.placement)

    @property
    def effective_delta(self) -> float:
        if self.delta is not None:
            return self.delta
        return 0.0 if self.setting == "paper" else 0.05

    @property
    def costs(self) -> Costs:
        return Costs(self.c_fast, self.c_slow, "s")

    @property
    def weights(self) -> RewardWeights:
        return RewardWeights(self.alpha, self.beta)


@dataclass
class LinRegResult:
    """What :func:`run` measured; ``to_dict`` is the JSON report."""

    config: LinRegConfig
    calibration: Calibration
    measured: dict[str, Any]
    summaries: dict[str, Any]
    headlines: dict[str, Any]
    paper_comparison: dict[str, Any]
    curves: dict[str, dict[str, list[float]]] = field(repr=False)
    checkpoints: list[int] = field(repr=False)

    def to_dict(self, *, with_curves: bool = False) -> dict[str, Any]:
        out = {
            "scenario": "linear_regression",
            "config": self.config.__dict__,
            "measured": self.measured,
            "calibration": self.calibration.to_dict(),
            "policies": self.summaries,
            "headline": self.headlines,
            "paper_comparison": self.paper_comparison,
        }
        if with_curves:
            out["cumulative_reward"] = {"steps": self.checkpoints, **self.curves}
        return out


class _Models:
    """The task, the slow model and a generator of fast outputs for one setting."""

    def __init__(self, cfg: LinRegConfig) -> None:
        self.cfg = cfg
        rng = np.random.default_rng([cfg.seed, 0])
        self.task = SyntheticTask.make(cfg.seed)
        x_train = self.task.inputs(rng, cfg.n_train)
        y_train = self.task.outputs(rng, x_train)
        self.slow = fit_least_squares(x_train, y_train)
        idx, w = leverage_coreset(x_train, cfg.coreset_size, rng)
        self.fast_coreset = fit_least_squares(x_train[idx], y_train[idx], w)
        self.placement = parse_placement(cfg.placement)

    def outputs(self, rng: np.random.Generator, n: int) -> tuple[Array, Array, Array]:
        """``(x, y_fast, y_slow)`` for ``n`` fresh inputs."""
        x = self.task.inputs(rng, n)
        y_slow = self.slow.predict(x)
        if self.cfg.setting == "paper":
            y_fast = y_slow * (1.0 + self.cfg.epsilon * self.placement(rng, y_slow.shape))
        else:
            y_fast = self.fast_coreset.predict(x)
        return x, y_fast, y_slow


def _policies(cfg: LinRegConfig, cal: Calibration, trial_seed: int) -> list[Policy | BudgetedPolicy]:
    # Eq. offPolLR only under its premise (the one-sided relation on every input: the paper setting);
    # Eq. offPolDNN where its epsilon < 1
    estimators: list[Any] = [cal.estimator("empirical")]
    if cal.epsilon < 1:
        estimators.insert(0, cal.estimator("dnn_bound"))
    if cal.relation == "one_sided" and cal.delta == 0:
        estimators.insert(0, cal.estimator("lr_bound"))
    out: list[Policy | BudgetedPolicy] = [
        make_policy("fast"),
        make_policy("slow"),
        RandomPolicy(p=cfg.random_p, seed=trial_seed),
        *(SelectorPolicy(e) for e in estimators),
        OraclePolicy(reference="slow"),
    ]
    if cfg.budget_rate is not None:
        out.append(BudgetedPolicy(SelectorPolicy(cal.estimator("empirical")), Budget("rate", cfg.budget_rate)))
    return out


def run(cfg: LinRegConfig, *, progress: Callable[[Iterable[int]], Iterable[int]] | None = None) -> LinRegResult:
    """Run every policy on ``cfg.trials`` independent streams of ``cfg.steps`` inputs."""
    models = _Models(cfg)
    cal_rng = np.random.default_rng([cfg.seed, 1])
    _, yf_cal, ys_cal = models.outputs(cal_rng, cfg.n_calibration)
    paper = cfg.setting == "paper"
    delta = cfg.effective_delta
    # M from the output ranges: y_slow in [0, 1]^4, y_fast in [0, 1 + eps]^4 (paper) or [0, 1]^4.
    high = (1.0 + cfg.epsilon) if paper else 1.0
    cal = calibrate(
        yf_cal, ys_cal, delta=delta,
        relation="one_sided" if paper else "two_sided",
        # paper: Property 1 holds on every input by construction (delta = 0), so epsilon is the observed max;
        # coreset: the conformal rank, which holds for a new input with probability >= 1 - delta
        finite_sample=not paper,
        M=physical_loss_bound(np.zeros(ys_cal.shape[1]), np.full(ys_cal.shape[1], high)),
        center=None if paper else "mean",
        metadata={"setting": cfg.setting, "n": cfg.n_calibration},
    )
    # What the coreset actually gives, on the calibration split, for both relations.
    eps_one = per_sample_epsilon(yf_cal, ys_cal, "one_sided")
    eps_two = per_sample_epsilon(yf_cal, ys_cal, "two_sided")
    measured = {
        "fast_model": f"Eq. coresetLR interval, eps = {cfg.epsilon:g}" if paper
        else f"leverage-score coreset of {cfg.coreset_size} / {cfg.n_train} rows",
        "epsilon_fitted": cal.epsilon,
        "relation": cal.relation,
        "delta": delta,
        "share_one_sided_relation_holds": float(np.isfinite(eps_one).mean()),
        "epsilon_one_sided_max_finite": float(eps_one[np.isfinite(eps_one)].max()) if np.isfinite(eps_one).any()
        else None,
        "epsilon_two_sided_median": float(np.median(eps_two)),
        "epsilon_two_sided_at_delta": float(np.quantile(eps_two, 1 - delta)),
        "mean_loss_gap_calibration": float(np.square(yf_cal - ys_cal).sum(axis=1).mean()),
        "threshold": cfg.weights.lam * cfg.c_slow,
    }
    ticks = np.unique(np.linspace(1, cfg.steps, cfg.checkpoints).astype(int)) - 1
    per_trial: dict[str, list[tuple[float, float, float, float]]] = {}
    per_step_spread: dict[str, list[tuple[float, ...]]] = {}
    curves: dict[str, list[Array]] = {}
    trials = range(cfg.trials)
    for t in progress(trials) if progress else trials:
        rng = np.random.default_rng([cfg.seed, 2, t])
        _, y_fast, y_slow = models.outputs(rng, cfg.steps)
        lf, ls = stream_losses(y_fast, y_slow, reference="slow")
        for policy in _policies(cfg, cal, trial_seed=cfg.seed * 100_003 + t):
            a = policy.actions(y_fast, cfg.c_slow, cfg.weights, y_slow=y_slow)
            r = score_actions(policy.name, a, y_fast, y_slow, cfg.costs, cfg.weights, loss_fast=lf, loss_slow=ls)
            # Keep per-trial figures, not per-step arrays (100 trials x 1e5 steps x 8 policies is too much).
            per_trial.setdefault(policy.name, []).append(
                (float(r.reward.sum()), float(r.loss.mean()), float(r.cost.mean()), float(r.actions.mean())))
            per_step_spread.setdefault(policy.name, []).append(
                (float(r.loss.std()), float(r.cost.std()), *(float(q) for q in np.quantile(r.loss, [0.25, 0.75])),
                 *(float(q) for q in np.quantile(r.cost, [0.25, 0.75]))))
            curves.setdefault(policy.name, []).append(r.cumulative_reward[ticks])
    summaries = {}
    for name, rows in per_trial.items():
        summaries[name] = Summary.from_trials(name, cfg.steps, *zip(*rows, strict=True)).to_dict()
        # Spread across the steps of a stream (the paper's Figure 3), averaged over trials.
        loss_sd, cost_sd, l25, l75, c25, c75 = np.mean(per_step_spread[name], axis=0)
        summaries[name].update(step_loss_std=float(loss_sd), step_cost_std=float(cost_sd),
                               step_loss_p25=float(l25), step_loss_p75=float(l75),
                               step_cost_p25=float(c25), step_cost_p75=float(c75))
    totals = {name: s["total_reward_mean"] for name, s in summaries.items()}
    heads = {
        name: headline(totals, name, slow_share=summaries[name]["slow_share"]).to_dict()
        for name in summaries if name.startswith("selector:")
    }
    curve_stats = {
        name: {"mean": np.mean(c, axis=0).tolist(), "std": np.std(c, axis=0).tolist(),
               "p05": np.quantile(c, 0.05, axis=0).tolist(), "p95": np.quantile(c, 0.95, axis=0).tolist()}
        for name, c in curves.items()
    }
    return LinRegResult(cfg, cal, measured, summaries, heads, _paper_comparison(cfg, totals, heads),
                        curve_stats, (ticks + 1).tolist())


def readings_of_an_improvement(totals: Mapping[str, float], selector: str, *, c_fast: float, c_slow: float,
                               baselines: Sequence[str] = ("fast", "slow", "random")) -> dict[str, Any]:
    """A selector's "x% higher reward than a benchmark" under both readings, with what bounds each.

    Every step's reward is ``-(alpha * L + beta * cost) <= -beta * c_fast < 0``, so every total is negative.

    * Standard reading ``(R_sel - R_B) / |R_B|``: equal to ``1 - R_sel / R_B`` with ``R_sel / R_B > 0``, so it is
      below 100% for every policy and every baseline, whatever the losses and costs.
    * Selector-relative reading ``(R_sel - R_B) / |R_sel|`` (dividing by the selector's own magnitude):
      ``|R_B| / |R_sel| - 1``. Against Slow scored against the slow output (Lemma 1: Slow's loss is 0,
      ``|R_slow| = beta * (c_fast + c_slow)`` per step) and ``|R_sel| >= beta * c_fast`` per step, so it is at
      most ``(c_fast + c_slow) / c_fast - 1``. Against a baseline with a loss (Fast, Random) ``|R_B|`` grows
      with that loss and the reading has no ceiling (``None``).
    """
    r_sel = totals[selector]
    if r_sel >= 0 or any(totals[b] >= 0 for b in baselines):
        raise ValueError("every total reward is negative when costs are positive; got a non-negative one")
    standard = {b: relative_change(r_sel, totals[b]) for b in baselines}
    # the other reading divides by the selector's magnitude: -(R_B - R_sel) / |R_sel|
    relative = {b: -relative_change(totals[b], r_sel) for b in baselines}
    # None: no ceiling (JSON has no infinity)
    ceiling = {b: ((c_fast + c_slow) / c_fast - 1 if c_fast > 0 else None) if b == "slow" else None
               for b in baselines}
    return {"standard": standard, "standard_bound": 1.0, "selector_relative": relative,
            "selector_relative_ceiling": ceiling}


def _paper_comparison(cfg: LinRegConfig, totals: dict[str, float], heads: dict[str, Any]) -> dict[str, Any]:
    """Our figures under the readings of the paper's "245.4% higher reward than benchmarks"."""
    sel = next(n for n in ("selector:lr_bound", "selector:dnn_bound", "selector:empirical") if n in totals)
    r_sel = totals[sel]
    bench = {b: totals[b] for b in ("fast", "slow", "random")}
    mean_bench = float(np.mean(list(bench.values())))
    return {
        "paper_improvement": PAPER_IMPROVEMENT,
        "selector": sel,
        "improvement_over_best_baseline": heads[sel]["improvement_over_best_baseline"],
        "improvement_over_mean_of_baselines": (r_sel - mean_bench) / abs(mean_bench),
        **readings_of_an_improvement(totals, sel, c_fast=cfg.c_fast, c_slow=cfg.c_slow),
    }
