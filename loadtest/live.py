"""Live runs of the load test: the slow reference pass, then one run per policy through the edge (HTTP or
Zenoh). Used by ``edgecloud-loadtest run`` and by the testbed's experiments."""

from __future__ import annotations

import asyncio
import sys
import time
from collections.abc import Sequence
from typing import Any

__all__ = ["live_runs", "progress", "unservable"]


def progress(total: int | None, desc: str, quiet: bool) -> Any:
    from tqdm import tqdm

    # disable=None: tqdm turns itself off when stderr is not a terminal (logs, CI)
    return tqdm(total=total, desc=desc, unit="req", disable=True if quiet else None, file=sys.stderr, leave=False)


def live_runs(edge: str, cloud: str, token: str, frames: Sequence[Any], load: Any, runs: dict[str, dict[str, str]],
              *, warmup: int = 5, timeout: float = 30.0, quiet: bool = False,
              session: Any = None, headers: dict[str, str] | None = None) -> tuple[dict[str, list[Any]], Any, Any]:
    """The slow reference pass against ``cloud``, then one run of ``frames`` through ``edge`` per entry of
    ``runs`` (name -> query parameters), each after ``warmup`` unrecorded requests of the same policy.
    With a Zenoh ``session``, the runs go through the edge's frame stream instead of HTTP (one robot name
    per run). ``headers`` go with every HTTP request to the edge (a robot's token)."""
    from loadtest.generator import Load, run_load
    from loadtest.reference import slow_reference

    y_slow, server_ms = asyncio.run(slow_reference(cloud, token, frames, timeout=timeout))
    out: dict[str, list[Any]] = {}
    for name, params in runs.items():
        if warmup > 0:  # the same policy, unrecorded: connections open, c_slow fresh
            asyncio.run(run_load(f"{edge}/v1/infer", frames, Load.closed(1, count=warmup), params=params,
                                 timeout=timeout, headers=headers))
        bar = progress(load.count, name, quiet)
        t = time.perf_counter()
        if session is not None:
            from loadtest.zenoh_load import run_zenoh_load

            robot = f"loadtest{len(out)}"
            out[name] = asyncio.run(run_zenoh_load(session, robot, frames, load, run=name, params=params,
                                                   answer_timeout=timeout))
        else:
            out[name] = asyncio.run(run_load(f"{edge}/v1/infer", frames, load, run=name, params=params,
                                             timeout=timeout, on_done=lambda _r: bar.update(),  # noqa: B023
                                             headers=headers))
        bar.close()
        ok = sum(r.ok for r in out[name])
        print(f"{name}: {ok}/{len(out[name])} answered in {time.perf_counter() - t:.1f} s", file=sys.stderr)
    return out, y_slow, server_ms


def unservable(edge: str, runs: dict[str, dict[str, str]], *, timeout: float = 10.0) -> dict[str, str]:
    """The runs whose selector estimator the edge's calibration cannot serve (name -> the edge's reason), read
    from its ``/readyz`` (open, on the inference port, whatever the admin port); empty for an edge that does
    not report its estimators."""
    import httpx

    r = httpx.get(f"{edge}/readyz", timeout=timeout)
    r.raise_for_status()
    served = r.json().get("estimators") or {}
    out: dict[str, str] = {}
    for name, params in runs.items():
        est = served.get(params.get("estimator", "")) if params.get("policy") == "selector" else None
        if est is not None and not est.get("available", True):
            out[name] = str(est.get("reason"))
    return out
