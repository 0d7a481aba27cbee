"""``edgecloud-loadtest drift --live``: the drift experiment on the running services, not a replay.

The same three selectors as :mod:`loadtest.drift`, each a real edge (started here, with a cloud, by
:func:`serving.local.local_deployment`) that receives the same PNG frames over HTTP, one at a time:

* **static**: the edge with a calibration fitted on day frames only, ``ONLINE_LEARNING=false``;
* **online**: the same calibration, ``ONLINE_LEARNING=true`` (its table learns from the cloud's answers and
  its shadow calls; its CUSUM alarm watches the residuals);
* **fresh**: a calibration fitted on frames of the new condition, ``ONLINE_LEARNING=false``.

The stream is day frames of the test split, then frames of the new condition. Each answer is scored as in
the replay, ``-(L(y_answer, y_slow) + lambda * (c_fast + calls * c_slow))``, where ``y_slow`` is the slow
model's answer on the frame (computed here, on the same pixels), ``calls`` counts the policy's cloud call
and the shadow calls of the window, and ``c_fast`` and ``c_slow`` are the medians of the latencies the edges
measured and reported in their decisions, one pair of constants for all three so that only the decisions
differ. The edge's telemetry is read every ``poll_every`` frames: the alarm's frame is known to that
resolution.
"""

from __future__ import annotations

import io
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["LiveStream", "calibration_for", "live_drift", "render_stream", "run_edge", "spread"]


@dataclass(frozen=True)
class LiveStream:
    """PNG frames, the slow model's answer on each (normalized) and where the new condition starts."""

    frames: list[bytes]
    y_slow: NDArray[np.float64]
    switch: int

    def __len__(self) -> int:
        return len(self.frames)


def _frames_of(split: str, conds: tuple[str, ...], n: int, seed: int, slow: Any,
               start: int = 0) -> tuple[list[bytes], NDArray[np.float64]]:
    from PIL import Image

    from perception.dataset import iter_generate

    pngs: list[bytes] = []
    ys = []
    k = start
    while len(pngs) < n:
        for images, poses in iter_generate(split, 256, seed=seed, start=k):
            keep = np.flatnonzero(np.isin(poses.condition.astype(str), conds))[: n - len(pngs)]
            if keep.size:
                y, _ = slow.outputs(slow.preprocessor.batch(images[keep]))
                ys.append(y)
                for i in keep:
                    buf = io.BytesIO()
                    Image.fromarray(images[i]).save(buf, format="PNG", compress_level=1)
                    pngs.append(buf.getvalue())
        k += 256
    return pngs, np.concatenate(ys)


def render_stream(slow: Any, day: tuple[str, ...], new: str, n: int, *, seed: int = 0,
                  scenes: tuple[str, str] | None = None) -> LiveStream:
    """``n`` day frames then ``n`` frames of ``new`` from the test split (each part drawn with its scene)."""
    from perception.scenes import scene_env

    parts = []
    for conds, scene in ((day, None if scenes is None else scenes[0]), ((new,), None if scenes is None else scenes[1])):
        with scene_env(scene):
            parts.append(_frames_of("test", conds, n, seed, slow))
    return LiveStream(parts[0][0] + parts[1][0], np.concatenate([parts[0][1], parts[1][1]]), n)


def calibration_for(fast: Any, slow: Any, conds: tuple[str, ...], n: int, path: Path, *, seed: int = 0,
                    scene: str | None = None) -> Path:
    """A selector calibration fitted on calibration-split frames of ``conds`` only, written to ``path``."""
    from perception.scenes import scene_env
    from perception.selector_calibration import calibrate_on_pairs, paired_outputs

    with scene_env(scene):
        p = paired_outputs(fast, slow, "calibration", 0, n, seed=seed)
    keep = np.isin(np.asarray(p["condition"]).astype(str), conds)
    if keep.sum() < 100:
        raise ValueError(f"only {int(keep.sum())} of {n} calibration frames are {'/'.join(conds)}: render more")
    pairs = {k: v[keep] for k, v in p.items()}
    cal = calibrate_on_pairs(pairs, fast, slow, metadata={"split": "calibration", "n": int(keep.sum()),
                                                          "conditions": list(conds), "seed": seed,
                                                          "scene": scene})
    cal.save(path)
    return path


def run_edge(name: str, stream: LiveStream, *, calibration: Path, online: bool, lam: float, explore: float,
             h: float, logs: Path, poll_every: int = 10, timeout: float = 30.0) -> dict[str, Any]:
    """One edge (and its cloud) on the stream; per frame: the answer, whether the policy called the cloud,
    the decision's costs, and the alarm and shadow-call counts read from the telemetry."""
    import httpx

    from serving.local import local_deployment

    env = {"EDGECLOUD_EDGE_CALIBRATION": str(calibration), "EDGECLOUD_EDGE_LAM": repr(lam),
           "EDGECLOUD_EDGE_ONLINE_LEARNING": "true" if online else "false",
           "EDGECLOUD_EDGE_EXPLORE_SHARE": repr(explore), "EDGECLOUD_EDGE_DRIFT_THRESHOLD": repr(h)}
    n = len(stream)
    y = np.zeros((n, 2))
    act = np.zeros(n, dtype=bool)
    degraded = np.zeros(n, dtype=bool)
    c_slow = np.full(n, np.nan)
    c_fast = np.full(n, np.nan)
    polls: list[tuple[int, int]] = []
    alarm_at: int | None = None
    t0 = time.perf_counter()
    with local_deployment(logs=logs / name, edge_env=env) as dep, httpx.Client(timeout=timeout) as client:
        url = f"{dep.edge_url}/v1/infer"
        for k, png in enumerate(stream.frames):
            r = client.post(url, content=png, headers={"content-type": "image/png"})
            r.raise_for_status()
            body = r.json()
            p = body["prediction"]["normalized"]
            y[k] = (p["d"], p["theta"])
            dec = body["decision"]
            act[k] = dec["model"] == "slow"
            degraded[k] = bool(body["degraded"])
            if dec.get("c_slow") is not None:
                c_slow[k] = float(dec["c_slow"])
            lat = body.get("latency_ms", {})
            if "fast_ms" in lat:
                c_fast[k] = lat["fast_ms"] / 1e3
            if online and (k % poll_every == poll_every - 1 or k == n - 1):
                tel = client.get(f"{dep.edge_url}/v1/telemetry").json().get("online") or {}
                polls.append((k, int(tel.get("explored", 0)) + int(tel.get("explore_failed", 0))))
                if alarm_at is None and (tel.get("drift") or {}).get("alarm"):
                    alarm_at = k
    return {"name": name, "y": y, "act": act, "degraded": degraded, "c_slow": c_slow, "c_fast": c_fast,
            "shadow": spread(polls, n), "alarm_at": alarm_at, "seconds": time.perf_counter() - t0}


def spread(polls: list[tuple[int, int]], n: int) -> NDArray[np.float64]:
    """Per frame, the shadow calls counted by telemetry reads ``(frame, cumulative count)``, each read's
    increment spread evenly over the frames since the previous read."""
    out = np.zeros(n)
    last_k, last_v = -1, 0
    for k, v in polls:
        if k > last_k:
            out[last_k + 1:k + 1] = (v - last_v) / (k - last_k)
            last_k, last_v = k, v
    return out


def live_drift(runs: Iterable[dict[str, Any]], stream: LiveStream, *, lam: float,
               window: int = 100) -> dict[str, Any]:
    """The figures of the three edges' runs: reward per window after the switch, the online edge's catch-up
    on the fresh one, the alarm's frame, the shadow calls and their cost."""
    from loadtest.drift import within
    from selector import squared_l2

    by_name = {r["name"]: r for r in runs}
    c_fast = float(np.nanmedian(np.concatenate([r["c_fast"] for r in by_name.values()])))
    c_slow = float(np.nanmedian(np.concatenate([r["c_slow"][r["act"]] for r in by_name.values()]
                                               or [np.array([np.nan])])))
    if not np.isfinite(c_slow):
        c_slow = float(np.nanmedian(np.concatenate([r["c_slow"] for r in by_name.values()])))
    rewards = {}
    for name, r in by_name.items():
        loss = squared_l2(r["y"], stream.y_slow)
        calls = r["act"].astype(float) + r["shadow"]
        rewards[name] = -(loss + lam * (c_fast + calls * c_slow))
    s = stream.switch
    post = {name: v[s:] for name, v in rewards.items()}
    windows = [{"from": w0, **{name: float(v[w0:w0 + window].mean()) for name, v in post.items()}}
               for w0 in range(0, len(stream) - s - window + 1, window)]
    online = by_name.get("online")
    res: dict[str, Any] = {
        "live": True, "lam": lam, "c_fast_s": c_fast, "c_slow_s": c_slow, "window": window, "frames": len(stream),
        "switch_at": s, "windows": windows,
        "post_switch_mean_reward": {name: float(v.mean()) for name, v in post.items()},
        "slow_share_post_switch": {name: float(r["act"][s:].mean()) for name, r in by_name.items()},
        "degraded_answers": {name: int(r["degraded"].sum()) for name, r in by_name.items()},
        "seconds": {name: r["seconds"] for name, r in by_name.items()},
    }
    if online is not None and "fresh" in post:
        shadow = int(round(float(online["shadow"].sum())))
        res |= {"online_within_5pct_after": within(post["online"], post["fresh"], window=window),
                "alarm_after": None if online["alarm_at"] is None else online["alarm_at"] - s,
                "alarm_before_switch": online["alarm_at"] is not None and online["alarm_at"] < s,
                "shadow_calls": shadow, "shadow_share": shadow / len(stream),
                "exploration_cost_s_per_frame": shadow * c_slow / len(stream)}
    return res
