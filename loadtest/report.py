"""Cost against loss on the live system: the arithmetic of a load-test report, from the request records.

For every answered request ``i`` of a run (frame ``k``, answer ``y_i``, the edge's own time ``t_i``):

* loss against the ground truth ``L_i = ||y_i - y_true(k)||^2`` (Theorem 1's scoring; the offline DNN
  scenario scores the same way) and the gap to the slow model ``||y_i - y_slow(k)||^2`` (Lemma 1's),
  with ``y_slow(k)`` from the reference pass;
* cost ``c_i = t_i`` in seconds: the edge's measured time for the request (decode, fast model, decision,
  and the cloud round trip when it called the cloud). This is Eq. 1's ``cost(a)`` with the real
  ``c_fast`` and ``c_slow`` of that request, failures included (a failed cloud call costs what it took);
* reward ``R_i = -alpha * L_i - beta * c_i`` (Eq. 1).

A run's totals are over the requests it answered; since runs may answer different numbers of requests
(time-bounded runs, failures), policies are compared by the mean reward per request, reported also as
``total_reward = mean * frames`` (the total over one pass of the stream).

**Oracle by replay.** For each frame of the stream, the better of its fast answer (from any run: the
int8 model is deterministic) and its slow answer (the reference pass), with that frame's measured costs:
``c_fast(k)`` from the ``fast`` run and ``c_fast + c_slow(k)`` from the ``slow`` run (each frame's own
figure when that run answered it, else the run's median).

**The lambda sweep** is a set of selector runs with ``lam`` overridden per request. Each gives a point
(slow-call share, mean loss); with Fast at (0, L_fast) and Slow at (1, L_slow), its performance gap
recovered is ``PGR = (L_fast - L) / (L_fast - L_slow)``, and ``APGR`` is the area under PGR against the
slow-call share on [0, 1] (trapezoids through the end points (0, 0) and (1, 1)), as RouteLLM reports it:
0.5 is what random routing gets on average, 1 is a router that recovers all of the gap at no calls.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from loadtest.generator import Record
from selector import RewardWeights
from selector.benchmark import REALIZABLE_BASELINES, headline
from selector.ranking import sweep_apgr

__all__ = ["PolicyStats", "analyze", "apgr", "na", "oracle_replay", "per_request", "policy_stats"]


def na(x: Any, spec: str) -> str:
    """``x`` formatted with ``spec``, or ``n/a`` where there is no figure (``None``).

    >>> na(3.14159, ".2f"), na(None, ".2f")
    ('3.14', 'n/a')
    """
    return "n/a" if x is None else format(x, spec)


def _finite(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


@dataclass(frozen=True)
class PerRequest:
    """Arrays over the answered requests of one run, in sequence order."""

    frame: NDArray[np.int64]
    loss: NDArray[np.float64]
    gap: NDArray[np.float64]
    cost: NDArray[np.float64]
    reward: NDArray[np.float64]
    slow: NDArray[np.bool_]
    latency: NDArray[np.float64]


def per_request(records: Sequence[Record], truth: NDArray[np.float64], y_slow: NDArray[np.float64],
                weights: RewardWeights) -> PerRequest:
    ok = [r for r in records if r.ok]
    frame = np.array([r.frame for r in ok], dtype=np.int64)
    y = np.array([r.y for r in ok], dtype=np.float64).reshape(-1, 2)
    loss = ((y - truth[frame]) ** 2).sum(axis=1)
    gap = ((y - y_slow[frame]) ** 2).sum(axis=1)
    cost = np.array([(r.edge_total_ms or 0.0) / 1e3 for r in ok], dtype=np.float64)
    reward = -weights.alpha * loss - weights.beta * cost
    slow = np.array([r.model == "slow" for r in ok], dtype=bool)
    latency = np.array([r.latency_s for r in ok], dtype=np.float64)
    return PerRequest(frame, loss, gap, cost, reward, slow, latency)


@dataclass(frozen=True)
class PolicyStats:
    run: str
    sent: int
    answered: int
    failed: int
    dropped: int  # Zenoh mode: frames the edge replaced by newer ones (never answered, by design)
    degraded: int
    slow_share: float
    mean_loss: float
    step_loss_std: float
    step_loss_p25: float
    step_loss_p75: float
    mean_gap_to_slow: float
    mean_cost: float
    step_cost_std: float
    step_cost_p25: float
    step_cost_p75: float
    mean_reward: float
    total_reward: float
    latency_ms_p50: float | None
    latency_ms_p90: float | None
    latency_ms_p99: float | None
    mean_c_slow_ms: float | None
    lam: float | None

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


def _q(x: NDArray[np.float64], q: float) -> float | None:
    return float(1e3 * np.quantile(x, q)) if x.size else None


def policy_stats(run: str, records: Sequence[Record], pr: PerRequest, n_frames: int) -> PolicyStats:
    n = pr.loss.size
    c = [r.c_slow for r in records if r.ok and r.c_slow is not None]
    lams = {r.lam for r in records if r.ok and r.lam is not None}

    def mean(a: NDArray[np.float64]) -> float:
        return float(a.mean()) if a.size else math.nan

    def quant(a: NDArray[np.float64], q: float) -> float:
        return float(np.quantile(a, q)) if a.size else math.nan

    from loadtest.zenoh_load import UNANSWERED

    dropped = sum(1 for r in records if r.error == UNANSWERED)
    return PolicyStats(
        run=run, sent=len(records), answered=n, failed=len(records) - n - dropped, dropped=dropped,
        degraded=sum(1 for r in records if r.ok and r.degraded),
        slow_share=float(pr.slow.mean()) if n else math.nan,
        mean_loss=mean(pr.loss), step_loss_std=float(pr.loss.std()) if n else math.nan,
        step_loss_p25=quant(pr.loss, 0.25), step_loss_p75=quant(pr.loss, 0.75),
        mean_gap_to_slow=mean(pr.gap), mean_cost=mean(pr.cost), step_cost_std=float(pr.cost.std()) if n else math.nan,
        step_cost_p25=quant(pr.cost, 0.25), step_cost_p75=quant(pr.cost, 0.75),
        mean_reward=mean(pr.reward), total_reward=mean(pr.reward) * n_frames,
        latency_ms_p50=_q(pr.latency, 0.5), latency_ms_p90=_q(pr.latency, 0.9), latency_ms_p99=_q(pr.latency, 0.99),
        mean_c_slow_ms=1e3 * float(np.mean(c)) if c else None, lam=lams.pop() if len(lams) == 1 else None,
    )


def _per_frame(n: int, frames: NDArray[np.int64], values: NDArray[np.float64]) -> NDArray[np.float64]:
    """Mean of ``values`` per frame index; frames never seen get the median of all values."""
    out = np.full(n, np.nan)
    if values.size:
        sums = np.bincount(frames, weights=values, minlength=n)
        counts = np.bincount(frames, minlength=n)
        seen = counts > 0
        out[seen] = sums[seen] / counts[seen]
        out[~seen] = float(np.median(values))
    return out


@dataclass(frozen=True)
class OracleReplay:
    actions: NDArray[np.int8]
    loss: NDArray[np.float64]
    cost: NDArray[np.float64]
    reward: NDArray[np.float64]

    def summary(self) -> dict[str, float]:
        lq, cq = np.quantile(self.loss, [0.25, 0.75]), np.quantile(self.cost, [0.25, 0.75])
        return {"slow_share": float(self.actions.mean()), "mean_loss": float(self.loss.mean()),
                "step_loss_std": float(self.loss.std()), "step_loss_p25": float(lq[0]), "step_loss_p75": float(lq[1]),
                "mean_cost": float(self.cost.mean()), "step_cost_std": float(self.cost.std()),
                "step_cost_p25": float(cq[0]), "step_cost_p75": float(cq[1]), "mean_reward": float(self.reward.mean())}


def oracle_replay(runs: Mapping[str, Sequence[Record]], truth: NDArray[np.float64], y_slow: NDArray[np.float64],
                  weights: RewardWeights, *, fast_run: str = "fast", slow_run: str = "slow") -> OracleReplay:
    """Per frame, the better of the fast and the slow answer under Eq. 1 with the frame's measured costs."""
    n = truth.shape[0]
    y_fast = np.full((n, 2), np.nan)
    for recs in runs.values():
        for r in recs:
            if r.ok and r.y_fast is not None and np.isnan(y_fast[r.frame, 0]):
                y_fast[r.frame] = r.y_fast
    if np.isnan(y_fast).any():
        raise ValueError(f"{int(np.isnan(y_fast[:, 0]).sum())} frames have no fast answer in any run")

    def costs(run: str, model: str) -> NDArray[np.float64]:
        recs = [r for r in runs.get(run, ()) if r.ok and r.model == model and not r.degraded]
        if not recs:  # the run is missing: every answer of that model in any run
            recs = [r for rs in runs.values() for r in rs if r.ok and r.model == model and not r.degraded]
        f = np.array([r.frame for r in recs], dtype=np.int64)
        c = np.array([(r.edge_total_ms or 0.0) / 1e3 for r in recs], dtype=np.float64)
        return _per_frame(n, f, c)

    c_fast, c_both = costs(fast_run, "fast"), costs(slow_run, "slow")
    l_fast = ((y_fast - truth) ** 2).sum(axis=1)
    l_slow = ((y_slow - truth) ** 2).sum(axis=1)
    r_fast = -weights.alpha * l_fast - weights.beta * c_fast
    r_slow = -weights.alpha * l_slow - weights.beta * c_both
    if np.isnan(c_both).all():  # the cloud never answered: the oracle cannot call it
        a = np.zeros(n, dtype=np.int8)
    else:
        a = (r_slow > r_fast).astype(np.int8)
    pick = a.astype(bool)
    return OracleReplay(a, np.where(pick, l_slow, l_fast), np.where(pick, c_both, c_fast),
                        np.where(pick, r_slow, r_fast))


def apgr(points: Sequence[tuple[float, float]], loss_fast: float, loss_slow: float) -> dict[str, Any]:
    """Average performance gap recovered over the slow-call share (see the module docstring).

    >>> apgr([(0.5, 0.5)], loss_fast=1.0, loss_slow=0.0)["apgr"]   # on the random-routing line
    0.5
    """
    return sweep_apgr(points, loss_fast, loss_slow)


def analyze(
    runs: Mapping[str, Sequence[Record]],
    truth: NDArray[np.float64],
    y_slow: NDArray[np.float64],
    weights: RewardWeights,
    *,
    sweep: Mapping[str, float] | None = None,
) -> dict[str, Any]:
    """The whole report as plain data. ``runs`` maps a run's name (``fast``, ``slow``, ``random``,
    ``selector:<estimator>``, ...) to its records; ``sweep`` maps the names of the lambda-sweep runs to
    their lambda."""
    n_frames = truth.shape[0]
    sweep = dict(sweep or {})
    per = {name: per_request(recs, truth, y_slow, weights) for name, recs in runs.items()}
    stats = {name: policy_stats(name, runs[name], per[name], n_frames).to_dict() for name in runs}
    oracle = oracle_replay(runs, truth, y_slow, weights)
    o = oracle.summary()
    stats["oracle"] = {"run": "oracle (replay)", "sent": n_frames, "answered": n_frames, "failed": 0, "dropped": 0,
                       "degraded": 0,
                       **o, "mean_gap_to_slow": None, "total_reward": o["mean_reward"] * n_frames,
                       "latency_ms_p50": None, "latency_ms_p90": None, "latency_ms_p99": None,
                       "mean_c_slow_ms": None, "lam": weights.beta / weights.alpha}
    main = {k: v for k, v in stats.items() if k not in sweep}
    totals = {k: v["total_reward"] for k, v in main.items() if v["answered"]}
    heads = {}
    if any(b in totals for b in REALIZABLE_BASELINES):
        for k in totals:
            if k.startswith("selector"):
                heads[k] = headline(totals, k, slow_share=main[k]["slow_share"]).to_dict()
    report: dict[str, Any] = {"frames": n_frames, "weights": weights.to_dict(), "policies": main, "headline": heads,
                              "cumulative_reward": {k: np.cumsum(p.reward).tolist() for k, p in per.items()
                                                    if k not in sweep}}
    report["cumulative_reward"]["oracle"] = np.cumsum(oracle.reward).tolist()
    report["latency_ms"] = {k: np.sort(1e3 * p.latency).tolist() for k, p in per.items() if k not in sweep}
    if sweep and "fast" in stats and "slow" in stats:
        lf, ls = stats["fast"]["mean_loss"], stats["slow"]["mean_loss"]
        pts = [(stats[k]["slow_share"], stats[k]["mean_loss"]) for k in sweep if stats[k]["answered"]]
        rows = []
        for k, lam in sorted(sweep.items(), key=lambda kv: kv[1]):
            w = RewardWeights.from_lambda(lam)
            orc = oracle_replay(runs, truth, y_slow, w).summary()
            rows.append({"run": k, "lam": lam, **{f: stats[k][f] for f in
                                                  ("slow_share", "mean_loss", "mean_cost", "answered",
                                                   "mean_c_slow_ms")},
                         "oracle_slow_share": orc["slow_share"], "oracle_mean_loss": orc["mean_loss"]})
        opts = [(r["oracle_slow_share"], r["oracle_mean_loss"]) for r in rows]
        report["lambda_sweep"] = {"points": rows, "selector": apgr(pts, lf, ls), "oracle": apgr(opts, lf, ls),
                                  "loss_fast": lf, "loss_slow": ls}
    return _clean(report)


def _clean(x: Any) -> Any:
    """NaN and infinities become None, so the report is strict JSON."""
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_clean(v) for v in x]
    if isinstance(x, float | np.floating):
        return _finite(float(x))
    if isinstance(x, np.integer):
        return int(x)
    return x
