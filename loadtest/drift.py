"""``edgecloud-loadtest drift``: does learning on the job follow a change of conditions? An offline replay.

The edge starts from a calibration fitted on one condition only (day frames), and its stream switches to
another (night). Three selectors answer the same stream, frame by frame, with the same measured costs:

* **static**: the day table, as shipped;
* **online**: the day table learned on the job (:class:`selector.online.OnlineGapTable`, as the edge's
  ``ONLINE_LEARNING`` does): each offloaded frame's realized gap is a sample of weight 1, each shadow call
  (a share ``explore`` of the frames kept local, charged its cloud cost) one of weight ``1 / explore``, and
  the table is refitted every ``refit_every`` frames; when the drift alarm fires, the table re-anchors
  (the evidence from before the change is dropped and no row falls back below what the samples since the
  change showed, :meth:`selector.online.OnlineGapTable.reanchor`), unless ``anchor_weight`` is ``None``;
* **fresh**: a table fitted on calibration frames of the new condition (what recalibrating offline gives).

The replay uses the models' outputs on rendered frames (``y_fast``, the gap score, ``y_slow``), so that every
policy sees the same frames and the Lemma 1 reward of each decision is known:
``-(L(y_answer, y_slow) + lambda * (c_fast + calls * c_slow))``. It prints the reward per window after the
switch, the frames the online selector needs to come within 5% of the fresh one, the frames the drift alarm
(a CUSUM on the log ratio of realized to shipped-table gaps, standardized by the quantiles of the day
calibration pairs' residuals that the table carries, as on the edge) needs to fire, and the false-alarm
rate of the same alarm over repeated stationary streams (day frames only, resampled) of the same length.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from selector import GapTable, fit_gap_table
from selector.estimators import log_ratio_residuals
from selector.online import CusumDetector, OnlineGapTable

__all__ = ["Pairs", "cached_pairs", "decision_time", "describe", "measured_costs", "model_pairs", "replay",
           "run_policy", "within"]


@dataclass(frozen=True)
class Pairs:
    """Per frame: the fast tier's gap score and the realized gap ``L(y_fast, y_slow)``."""

    score: NDArray[np.float64]
    gap: NDArray[np.float64]

    def __post_init__(self) -> None:
        if self.score.shape != self.gap.shape or self.score.ndim != 1:
            raise ValueError("score and gap must be 1-D arrays of one length")

    def __len__(self) -> int:
        return int(self.score.size)

    def take(self, idx: NDArray[np.int64]) -> Pairs:
        return Pairs(self.score[idx], self.gap[idx])

    @staticmethod
    def concat(*parts: Pairs) -> Pairs:
        return Pairs(np.concatenate([p.score for p in parts]), np.concatenate([p.gap for p in parts]))


def fit_table(p: Pairs, *, n_bins: int = 24, min_count: int = 50) -> GapTable:
    return fit_gap_table(p.score, p.gap, feature="score:gap_head", method="isotonic", n_bins=n_bins,
                         min_count=min_count)


def residual_reference(table: GapTable, p: Pairs) -> tuple[NDArray[np.float64], int | None]:
    """The alarm's reference, as the edge takes it: the quantiles of the calibration pairs' residuals that
    the table carries and how many pairs they summarize; else the residuals of ``p`` against it."""
    if table.residual_quantiles is not None:
        return np.asarray(table.residual_quantiles, dtype=float), sum(table.counts)
    return log_ratio_residuals(p.gap, np.asarray(table.lookup(p.score), dtype=float)), None


def run_policy(table: GapTable, stream: Pairs, *, threshold: float, online: bool = False, explore: float = 0.0,
               half_life: float = 2000.0, prior_weight: float = 30.0, refit_every: int = 20,
               seed: int = 0, detector: CusumDetector | None = None,
               anchor_weight: float | None = 5.0) -> dict[str, Any]:
    """One selector on the stream: per frame, the action (offload or not), the shadow calls, the Lemma 1
    loss of the answer, and (with ``detector``) the index of the first alarm. With ``anchor_weight`` the
    online table re-anchors on the alarm (:meth:`~selector.online.OnlineGapTable.reanchor`), as the edge
    does; ``None`` keeps learning as before the alarm."""
    n = len(stream)
    learner = OnlineGapTable(table, half_life=half_life, prior_weight=prior_weight) if online else None
    rng = np.random.default_rng(seed)
    act = np.zeros(n, dtype=bool)
    shadow = np.zeros(n, dtype=bool)
    cuts = np.asarray(table.cuts)
    current = np.asarray(table.values)
    static_values = np.asarray(table.values)
    alarm_at: int | None = None
    for t in range(n):
        s, g = float(stream.score[t]), float(stream.gap[t])
        k = int(np.searchsorted(cuts, s, side="right"))
        act[t] = current[k] > threshold
        seen, weight = act[t], 1.0
        if not act[t] and online and explore > 0 and rng.random() < explore:
            shadow[t], seen, weight = True, True, 1.0 / explore
        if seen and learner is not None:
            learner.update(s, g, weight)
        if seen and detector is not None and detector.observe(g, float(static_values[k])) and alarm_at is None:
            alarm_at = t
            if learner is not None and anchor_weight is not None:
                assert detector.alarm is not None
                learner.reanchor(int(detector.alarm["since_onset"]), weight=anchor_weight)
                current = np.asarray(learner.refit().values)
        if learner is not None and (t + 1) % refit_every == 0:
            current = np.asarray(learner.refit().values)
    loss = np.where(act, 0.0, stream.gap)
    return {"act": act, "shadow": shadow, "loss": loss, "alarm_at": alarm_at,
            "version": None if learner is None else learner.version}


def rewards(run: dict[str, Any], *, lam: float, c_fast: float, c_slow: float) -> NDArray[np.float64]:
    calls = run["act"].astype(float) + run["shadow"].astype(float)
    return -(run["loss"] + lam * (c_fast + calls * c_slow))


def within(a: NDArray[np.float64], b: NDArray[np.float64], *, tol: float = 0.05, window: int = 100) -> int | None:
    """The first frame from which the trailing-``window`` mean reward of ``a`` stays within ``tol`` of
    ``b``'s or above it (``mean_a >= mean_b - tol * |mean_b|``) to the end; ``None`` if never. One-sided: a
    selector that does better than the fresh one has caught up with it."""
    if a.size < window:
        return None
    k = np.ones(window) / window
    ma, mb = np.convolve(a, k, mode="valid"), np.convolve(b, k, mode="valid")
    ok = ma >= mb - tol * np.abs(mb)
    bad = np.nonzero(~ok)[0]
    first = 0 if bad.size == 0 else int(bad[-1]) + 1
    return None if first >= ok.size else first + window - 1


def replay(day_cal: Pairs, new_cal: Pairs, day_stream: Pairs, new_stream: Pairs, *, lam: float, c_fast: float,
           c_slow: float, explore: float = 0.02, half_life: float = 2000.0, prior_weight: float = 30.0,
           refit_every: int = 20, window: int = 100, repeats: int = 20, h: float = 10.0, warmup: int = 200,
           seed: int = 0, anchor_weight: float | None = 5.0) -> dict[str, Any]:
    """The experiment of the module docstring; returns its figures (and per-window rewards)."""
    day_table, new_table = fit_table(day_cal), fit_table(new_cal)
    stream = Pairs.concat(day_stream, new_stream)
    switch = len(day_stream)
    thr = lam * c_slow
    static = run_policy(day_table, stream, threshold=thr)
    ref, ref_of = residual_reference(day_table, day_cal)
    det = CusumDetector(h=h, warmup=warmup, reference=ref, reference_of=ref_of)
    online = run_policy(day_table, stream, online=True, explore=explore, half_life=half_life,
                        prior_weight=prior_weight, refit_every=refit_every, seed=seed, detector=det, threshold=thr,
                        anchor_weight=anchor_weight)
    fresh = run_policy(new_table, stream, threshold=thr)
    r = {name: rewards(run, lam=lam, c_fast=c_fast, c_slow=c_slow)
         for name, run in (("static", static), ("online", online), ("fresh", fresh))}
    post = {name: v[switch:] for name, v in r.items()}
    catch_up = within(post["online"], post["fresh"], window=window)
    alarm = online["alarm_at"]
    # false alarms: the same learner and alarm on stationary day streams of the same length
    rng = np.random.default_rng([seed, 1])
    false_alarms = 0
    for i in range(repeats):
        idx = rng.integers(0, len(day_stream), len(stream))
        d = CusumDetector(h=h, warmup=warmup, reference=ref, reference_of=ref_of)
        run = run_policy(day_table, day_stream.take(idx), online=True, explore=explore, half_life=half_life,
                         prior_weight=prior_weight, refit_every=refit_every, seed=seed + 1 + i, detector=d,
                         threshold=thr, anchor_weight=anchor_weight)
        false_alarms += run["alarm_at"] is not None
    windows = []
    for w0 in range(0, len(new_stream) - window + 1, window):
        windows.append({"from": w0, **{name: float(post[name][w0:w0 + window].mean()) for name in post}})
    shadow_calls = int(online["shadow"].sum())
    return {
        "lam": lam, "c_fast_s": c_fast, "c_slow_s": c_slow, "explore": explore, "half_life": half_life,
        "prior_weight": prior_weight, "anchor_weight": anchor_weight, "refit_every": refit_every,
        "window": window, "frames": len(stream),
        "switch_at": switch, "windows": windows,
        "post_switch_mean_reward": {name: float(v.mean()) for name, v in post.items()},
        "slow_share_post_switch": {name: float(run["act"][switch:].mean())
                                   for name, run in (("static", static), ("online", online), ("fresh", fresh))},
        "online_within_5pct_after": catch_up, "alarm_after": None if alarm is None else alarm - switch,
        "alarm_before_switch": alarm is not None and alarm < switch,
        "false_alarm_runs": false_alarms, "stationary_runs": repeats,
        "shadow_calls": shadow_calls, "shadow_share": shadow_calls / len(stream),
        "exploration_cost_s_per_frame": shadow_calls * c_slow / len(stream),
        "tables": {"day": day_table.to_dict(), "new": new_table.to_dict()},
        "alarm_reference_residuals": int(ref_of or ref.size),
        "day_mean_gap": float(day_cal.gap.mean()), "new_mean_gap": float(new_cal.gap.mean()),
        "decision_time_us": decision_time(day_table, stream.score[:2000]),
    }


def decision_time(table: GapTable, scores: NDArray[np.float64], *, repeats: int = 5) -> dict[str, float]:
    """The selector's own work per frame, in microseconds (the best of ``repeats`` passes over ``scores``,
    as ``timeit`` reports: the slower passes measure what else the machine was doing):
    the table lookup and the whole Lemma 1 decision, with the static table and with an online one on it
    (the estimators and policy the edge builds)."""
    from selector import RewardWeights, make_policy
    from selector.estimators import EmpiricalGap
    from selector.online import OnlineGap

    online = OnlineGap(OnlineGapTable(table))
    online.online.refit()
    weights = RewardWeights.from_lambda(0.1)
    y = np.zeros(2)
    name = table.feature.split(":", 1)[1]
    frames = [{name: float(v)} for v in scores]
    out: dict[str, float] = {}
    for label, est in (("static", EmpiricalGap(table)), ("online", online)):
        policy = make_policy("selector", estimator=est)
        for what, fn in (("lookup", lambda sc, e=est: e.estimate(y, sc)),
                         ("decision", lambda sc, p=policy: p.decide(y, 0.047, weights, scores=sc))):
            best = []
            for _ in range(repeats):
                t = time.perf_counter()
                for sc in frames:
                    fn(sc)
                best.append((time.perf_counter() - t) / len(frames))
            out[f"{what}_{label}_us"] = 1e6 * min(best)
    return out


def describe(res: dict[str, Any]) -> str:
    where = "live services, " if res.get("live") else ""
    lines = [f"stream ({where}{res.get('policy_note', 'offline replay')}): {res['switch_at']} day frames, then "
             f"{res['frames'] - res['switch_at']} of the new condition; "
             f"lambda {res['lam']:g}, c_fast {1e3 * res['c_fast_s']:.1f} ms, c_slow {1e3 * res['c_slow_s']:.1f} ms; "
             f"mean gap on calibration frames: day {res['day_mean_gap']:.3g}, new {res['new_mean_gap']:.3g}",
             f"reward per frame after the switch, by window of {res['window']} frames (Lemma 1 accounting):",
             f"{'from':>6} {'static':>12} {'online':>12} {'fresh':>12}"]
    for w in res["windows"]:
        lines.append(f"{w['from']:>6} {w['static']:>12.4e} {w['online']:>12.4e} {w['fresh']:>12.4e}")
    m = res["post_switch_mean_reward"]
    s = res["slow_share_post_switch"]
    lines.append(f"after the switch: static {m['static']:.4e} ({100 * s['static']:.1f}% offloaded), online "
                 f"{m['online']:.4e} ({100 * s['online']:.1f}%), fresh {m['fresh']:.4e} ({100 * s['fresh']:.1f}%)")
    cu = res["online_within_5pct_after"]
    lines.append("online within 5% of fresh (trailing window) from frame "
                 + (f"{cu} after the switch" if cu is not None else "never in this stream"))
    al = res["alarm_after"]
    lines.append("drift alarm: " + ("none" if al is None else
                                    (f"{al} frames after the switch" if al >= 0 else f"{-al} frames BEFORE it")))
    if "stationary_runs" in res:
        lines.append(f"false alarms over {res['stationary_runs']} stationary day streams of {res['frames']} "
                     f"frames: {res['false_alarm_runs']}")
    lines.append(f"exploration: {res['shadow_calls']} shadow calls ({100 * res['shadow_share']:.2f}% of frames, "
                 f"setting {100 * res['explore']:.1f}% of the frames kept local), "
                 f"{1e3 * res['exploration_cost_s_per_frame']:.2f} ms of cloud time per frame, no added latency")
    if "decision_time_us" in res:
        d = res["decision_time_us"]
        lines.append(f"selector's own work per frame: table lookup {d['lookup_static_us']:.1f} us static, "
                     f"{d['lookup_online_us']:.1f} us online; whole decision {d['decision_static_us']:.1f} us "
                     f"static, {d['decision_online_us']:.1f} us online")
    return "\n".join(lines)


def model_pairs(fast: Any, slow: Any, split: str, start: int, n: int, conditions: tuple[str, ...], *,
                seed: int = 0) -> Pairs:
    """The shipped tiers on the frames ``start .. start + n`` of a split, keeping those of ``conditions``."""
    from perception.selector_calibration import paired_outputs
    from selector import squared_l2

    p = paired_outputs(fast, slow, split, start, n, seed=seed)
    keep = np.isin(np.asarray(p["condition"]).astype(str), conditions)
    if "score:gap_head" not in p:
        raise ValueError("the fast tier emits no gap_head score: the drift replay needs the shipped fast tier")
    return Pairs(np.asarray(p["score:gap_head"], dtype=float)[keep],
                 np.asarray(squared_l2(p["y_fast"], p["y_slow"]), dtype=float)[keep])


def cached_pairs(path: Path, key: dict[str, Any], make: Callable[[], Pairs]) -> Pairs:
    """The pairs saved at ``path`` if they were made with ``key`` (models, scene, conditions, frames, seed),
    else ``make()``'s, saved there: rerunning the replay with other learner settings renders nothing."""
    from perception.distill import cached_arrays

    def build() -> dict[str, NDArray[Any]]:
        p = make()
        return {"score": p.score, "gap": p.gap}

    z = cached_arrays(path, build, key)
    return Pairs(np.asarray(z["score"], dtype=float), np.asarray(z["gap"], dtype=float))


def measured_costs(fast: Any, slow: Any, repeats: int = 30) -> tuple[float, float]:
    """Median batch-1 latency of each tier on a rendered frame, in seconds (the replay's c_fast, c_slow)."""
    from perception.dataset import generate

    images, _ = generate("test", 1, seed=99)
    out = []
    for model in (fast, slow):
        model.predict([images[0]])
        ts = []
        for _ in range(repeats):
            t = time.perf_counter()
            model.predict([images[0]])
            ts.append(time.perf_counter() - t)
        out.append(float(np.median(ts)))
    return out[0], out[1]
