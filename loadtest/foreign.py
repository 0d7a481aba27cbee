"""Driving the edge with a load generator that is not ours: ``hey`` (the Debian package).

Each step is one ``hey -n N -c C -m POST -D frame.png`` run with CSV output (one row per response: its
latency, status and start offset). Requests that got no response at all (a reset connection, a timeout)
have no row: they are ``N`` minus the rows, reported as ``failed``. ``hey`` runs pinned to one CPU
(``taskset``) when the machine has more than one, so that it does not spread over the cores it measures.
"""

from __future__ import annotations

import csv
import io
import os
import shutil
import subprocess
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any
from urllib.parse import urlencode

import numpy as np

__all__ = ["HeyMissing", "hey_available", "hey_step", "parse_hey_csv"]


class HeyMissing(RuntimeError):
    """``hey`` is not installed: ``apt-get install hey`` (Debian), or run without ``--client hey``."""


def hey_available() -> bool:
    return shutil.which("hey") is not None


def parse_hey_csv(text: str, *, sent: int, wall_s: float) -> dict[str, Any]:
    """Goodput, refusals, other statuses, failures and the latency percentiles of the answered requests."""
    rows = list(csv.DictReader(io.StringIO(text)))
    status = np.array([int(r["status-code"]) for r in rows], dtype=int)
    lat = np.array([float(r["response-time"]) for r in rows]) * 1e3
    start = np.array([float(r["offset"]) for r in rows])
    ok = status == 200
    span = float((start + lat / 1e3).max() - start.min()) if rows else wall_s
    span = max(span, 1e-9)
    codes: dict[str, int] = {}
    for s in status.tolist():
        codes[str(s)] = codes.get(str(s), 0) + 1
    return {"sent": sent, "answered": int(ok.sum()), "refused": int((status == 503).sum()),
            "other_status": {k: v for k, v in codes.items() if k not in ("200", "503")},
            "failed": sent - len(rows), "seconds": span, "goodput_rps": float(ok.sum()) / span,
            "responses_rps": len(rows) / span,
            "latency_ms_p50": float(np.quantile(lat[ok], 0.5)) if ok.any() else None,
            "latency_ms_p99": float(np.quantile(lat[ok], 0.99)) if ok.any() else None,
            "refusal_ms_p50": float(np.quantile(lat[status == 503], 0.5)) if (status == 503).any() else None}


def hey_step(url: str, body: Path, *, content_type: str, requests: int, concurrency: int,
             params: Mapping[str, str] | None = None, timeout_s: float = 30.0,
             cpu: int | None = None, headers: Mapping[str, str] | None = None,
             duration_s: float | None = None, keep_csv: bool = False) -> dict[str, Any]:
    """One ``hey`` run of ``requests`` POSTs of ``body`` at ``concurrency`` connections (or, with
    ``duration_s``, as many as that time allows: ``failed`` is then unknown and counted 0). With
    ``keep_csv`` the result keeps hey's CSV (``csv``: a row per response, for a time series)."""
    exe = shutil.which("hey")
    if exe is None:
        raise HeyMissing("hey is not installed (apt-get install hey)")
    target = f"{url}?{urlencode(dict(params))}" if params else url
    amount = ["-z", f"{duration_s:g}s"] if duration_s is not None else ["-n", str(max(requests, concurrency))]
    extra = [a for k, v in (headers or {}).items() for a in ("-H", f"{k}: {v}")]
    cmd = [exe, *amount, "-c", str(concurrency), "-m", "POST", "-D", str(body), "-T", content_type, *extra,
           "-t", f"{timeout_s:g}", "-o", "csv", target]
    if cpu is None and (os.cpu_count() or 1) > 1:
        cpu = (os.cpu_count() or 2) - 1
    if cpu is not None and shutil.which("taskset"):
        cmd = ["taskset", "-c", str(cpu), *cmd]
    sent = (max(requests, concurrency) // concurrency) * concurrency  # hey gives each worker n // c requests
    t0 = time.perf_counter()
    limit = timeout_s * 4 + (duration_s if duration_s is not None else requests)
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False, timeout=limit)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"hey failed ({proc.returncode}): {proc.stderr.strip()[:300]}")
    if duration_s is not None:
        sent = max(len(proc.stdout.splitlines()) - 1, 0)
    out = parse_hey_csv(proc.stdout, sent=sent, wall_s=wall)
    out |= {"concurrency": concurrency, "client": "hey", "pinned_cpu": cpu}
    return out | {"csv": proc.stdout} if keep_csv else out
