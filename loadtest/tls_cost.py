"""What TLS costs, side by side with it off: on the edge's call to the cloud, and on the Zenoh frame stream.

**HTTP.** Two local deployments run at once, one over plain HTTP and one over HTTPS (certificates from
:func:`serving.certs.make_certs`, the edge verifying the cloud against the CA). One client sends the same
frames to both edges with ``policy=slow``, in alternating blocks, so that drift in the machine's load hits both
alike. Each answer gives the edge's cloud round trip (``latency_ms.cloud_ms``, TLS on the edge-to-cloud link) and
the client's own time for the request (TLS on the client-to-edge link as well). Connections are kept alive, as
the edge's pool and a robot's client keep them, so the handshake is paid once per connection; the figure is the
cost of encrypting and decrypting the bytes, plus one handshake per new connection (measured apart).

**Zenoh.** Two routers in this process, one listening on ``tcp/``, one on ``tls/``; on each, a client that
answers every frame it receives on ``edgecloud/bench/frames`` with a short reply, and a client that sends the
frames and times the round trip. Alternating blocks again.

Medians and p90 per side, and the difference; nothing here asserts a speed.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["format_tls_cost", "http_tls_cost", "summarize", "zenoh_tls_cost"]


def summarize(samples_ms: Sequence[float]) -> dict[str, float]:
    """Median, p90 and mean of a list of milliseconds (``n`` too)."""
    a = np.asarray(samples_ms, dtype=float)
    if a.size == 0:
        raise ValueError("no samples")
    return {"n": int(a.size), "p50_ms": float(np.median(a)), "p90_ms": float(np.percentile(a, 90)),
            "mean_ms": float(a.mean())}


def _compare(off: Sequence[float], on: Sequence[float]) -> dict[str, Any]:
    a, b = summarize(off), summarize(on)
    return {"off": a, "on": b, "p50_added_ms": b["p50_ms"] - a["p50_ms"],
            "p50_ratio": b["p50_ms"] / a["p50_ms"] if a["p50_ms"] > 0 else float("nan")}


def http_tls_cost(frame: bytes, *, logs: str | Path, requests: int = 200, block: int = 20,
                  handshakes: int = 30) -> dict[str, Any]:
    """Plain and HTTPS deployments side by side; ``requests`` frames to each edge with ``policy=slow``."""
    import httpx

    from serving.certs import make_certs
    from serving.local import local_deployment

    logs = Path(logs)
    certs = make_certs(logs / "certs", clients=())
    out: dict[str, list[float]] = {"cloud_off": [], "cloud_on": [], "client_off": [], "client_on": [],
                                   "connect_off": [], "connect_on": []}
    with contextlib.ExitStack() as stack:
        plain = stack.enter_context(local_deployment(logs=logs / "plain"))
        tls = stack.enter_context(local_deployment(logs=logs / "tls", certs=certs))
        sides = (("off", plain.edge_url, plain.verify), ("on", tls.edge_url, tls.verify))
        clients = {name: stack.enter_context(httpx.Client(verify=verify, timeout=30.0)) for name, _, verify in sides}
        files = {"image": ("frame.png", frame, "image/png")}
        for name, url, _ in sides:  # warm both: the models, the pools, the cost probes
            for _ in range(5):
                clients[name].post(f"{url}/v1/infer", params={"policy": "slow"}, files=files).raise_for_status()
        done = 0
        while done < requests:
            n = min(block, requests - done)
            for name, url, _ in sides:
                for _ in range(n):
                    t = time.perf_counter()
                    r = clients[name].post(f"{url}/v1/infer", params={"policy": "slow"}, files=files)
                    client_ms = 1e3 * (time.perf_counter() - t)
                    r.raise_for_status()
                    body = r.json()
                    if body["model"] != "slow":  # a fallback would time the fast path, not the link
                        raise RuntimeError(f"the {name} edge answered locally: {body['decision']['reason']}")
                    out[f"client_{name}"].append(client_ms)
                    out[f"cloud_{name}"].append(float(body["latency_ms"]["cloud_ms"]))
            done += n
        for _ in range(handshakes):  # a new connection per request: the handshake's own cost
            for name, url, verify in sides:
                with httpx.Client(verify=verify, timeout=30.0) as c:
                    t = time.perf_counter()
                    c.get(f"{url}/healthz").raise_for_status()
                    out[f"connect_{name}"].append(1e3 * (time.perf_counter() - t))
    return {"frame_bytes": len(frame), "requests_per_side": requests,
            "edge_to_cloud": _compare(out["cloud_off"], out["cloud_on"]),
            "client_to_edge_to_cloud": _compare(out["client_off"], out["client_on"]),
            "new_connection": _compare(out["connect_off"], out["connect_on"])}


def zenoh_tls_cost(payload: bytes, *, certs_dir: str | Path, messages: int = 300, block: int = 30,
                   timeout_s: float = 10.0) -> dict[str, Any]:
    """Round trips of ``payload`` through a ``tcp/`` router and a ``tls/`` router, in alternating blocks."""
    import zenoh

    from serving.certs import make_certs
    from serving.local import free_port
    from serving.zenoh_util import PREFIX, ZenohSettings, make_config

    certs = make_certs(certs_dir, clients=())
    ask, answer = f"{PREFIX}/bench/frames", f"{PREFIX}/bench/answers"
    tport, sport = free_port(), free_port()
    routers = {"off": ZenohSettings("router", listen=(f"tcp/127.0.0.1:{tport}",)),
               "on": ZenohSettings("router", listen=(f"tls/localhost:{sport}",), tls_cert=certs.router_cert,
                                   tls_key=certs.router_key)}
    clients = {"off": ZenohSettings("client", connect=(f"tcp/127.0.0.1:{tport}",)),
               "on": ZenohSettings("client", connect=(f"tls/localhost:{sport}",), tls_root_ca=certs.ca)}
    times: dict[str, list[float]] = {"off": [], "on": []}
    with contextlib.ExitStack() as stack:
        sessions = {}
        for name in ("off", "on"):
            stack.enter_context(zenoh.open(make_config(routers[name])))
            echo = stack.enter_context(zenoh.open(make_config(clients[name])))
            caller = stack.enter_context(zenoh.open(make_config(clients[name])))
            pub = echo.declare_publisher(answer)
            stack.callback(pub.undeclare)
            def echo_back(sample: zenoh.Sample, pub: Any = pub) -> None:
                pub.put(sample.payload.to_bytes()[:8])

            sub = echo.declare_subscriber(ask, echo_back)
            stack.callback(sub.undeclare)
            got = threading.Event()

            def answered(sample: zenoh.Sample, got: threading.Event = got) -> None:
                got.set()

            reply = caller.declare_subscriber(answer, answered)
            stack.callback(reply.undeclare)
            frames = caller.declare_publisher(ask)
            stack.callback(frames.undeclare)
            sessions[name] = (frames, got)

        def round_trip(name: str) -> float:
            pub, got = sessions[name]
            got.clear()
            t = time.perf_counter()
            pub.put(payload)
            if not got.wait(timeout_s):
                raise TimeoutError(f"no answer over the {name} link within {timeout_s} s")
            return 1e3 * (time.perf_counter() - t)

        for name in ("off", "on"):  # routes are declared asynchronously: wait until a round trip works
            deadline = time.monotonic() + timeout_s
            while True:
                try:
                    round_trip(name)
                    break
                except TimeoutError:
                    if time.monotonic() > deadline:
                        raise
        done = 0
        while done < messages:
            n = min(block, messages - done)
            for name in ("off", "on"):
                times[name].extend(round_trip(name) for _ in range(n))
            done += n
    return {"payload_bytes": len(payload), "messages_per_side": messages,
            "round_trip": _compare(times["off"], times["on"])}


def format_tls_cost(res: dict[str, Any]) -> str:
    """The figures as a table: p50 and p90 with TLS off and on, and what TLS adds to the median."""
    rows = []
    labels = {"edge_to_cloud": "edge -> cloud call (latency_ms.cloud_ms)",
              "client_to_edge_to_cloud": "client -> edge -> cloud request",
              "new_connection": "new connection + GET /healthz",
              "round_trip": "Zenoh frame round trip"}
    for part in ("http", "zenoh"):
        for key, c in res.get(part, {}).items():
            if key in labels:
                rows.append(f"{labels[key]:40s} {c['off']['p50_ms']:8.2f} {c['off']['p90_ms']:8.2f} "
                            f"{c['on']['p50_ms']:8.2f} {c['on']['p90_ms']:8.2f} {c['p50_added_ms']:+9.2f} "
                            f"x{c['p50_ratio']:.2f}")
    head = f"{'':40s} {'off p50':>8s} {'off p90':>8s} {'on p50':>8s} {'on p90':>8s} {'added':>9s}  ratio"
    return "\n".join([head, *rows])
