"""``edgecloud-demo``: the whole system on one machine, without Docker.

Opens a Zenoh router (a session in router mode, listening on a loopback port), starts the cloud and the edge
as real processes (uvicorn) connected to it, streams a generated taxiing run through Zenoh as a robot would
and sends more frames over HTTP, then prints a summary (frames, slow-call share, mean loss against ground
truth, latency percentiles, the edge's measured ``c_slow``) and stops everything.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from selector import SERVING_POLICIES
from selector.help_format import HelpFormatter
from serving.local import free_port, local_deployment

__all__ = ["main"]


def stream_rewards(answers: Sequence[dict[str, Any]], y_true: NDArray[np.float64], y_slow: NDArray[np.float64],
                   lam: float) -> dict[str, Any]:
    """Eq. 1 on the frames the edge answered, for the answers it gave (the selector's) and for what Fast and
    Slow would have given on the same frames, in both accountings.

    Costs are the edge's own measurements for each frame: ``c_fast`` its fast-tier time, ``c_slow`` the
    measured cost it decided with; ``alpha = 1``, ``beta = lambda``. Lemma 1 scores against the slow output
    (the cloud's answer for every frame, from a reference pass), Theorem 1 against ground truth.
    """
    from selector import stream_losses

    keep = [i for i, a in enumerate(answers) if a.get("decision", {}).get("c_slow") is not None]
    if not keep:
        return {}
    yf = np.array([[answers[i]["fast"]["normalized"]["d"], answers[i]["fast"]["normalized"]["theta"]] for i in keep])
    c_fast = np.array([answers[i]["latency_ms"]["fast_ms"] / 1e3 for i in keep])
    c_slow = np.array([answers[i]["decision"]["c_slow"] for i in keep])
    sel = np.array([answers[i]["model"] == "slow" for i in keep])
    out: dict[str, Any] = {"frames": len(keep), "lam": lam, "selector_slow_share": float(sel.mean()),
                           "mean_c_fast_s": float(c_fast.mean()), "mean_c_slow_s": float(c_slow.mean())}
    for acc, ref in (("lemma1", "slow"), ("theorem1", "true")):
        lf, ls = stream_losses(yf, y_slow[keep], y_true=y_true[keep], reference=ref)  # type: ignore[arg-type]
        out[acc] = {name: float(np.sum(-np.where(a, ls, lf) - lam * (c_fast + a * c_slow)))
                    for name, a in (("fast", np.zeros_like(sel)), ("slow", np.ones_like(sel)), ("selector", sel))}
    return out


def _slow_reference(client: Any, cloud_url: str, token: str, frames: Sequence[bytes]) -> NDArray[np.float64]:
    """The cloud's answer (normalized) for every frame, asked directly."""
    auth = {"authorization": f"Bearer {token}", "content-type": "image/png"}
    out = []
    for f in frames:
        r = client.post(f"{cloud_url}/v1/infer", content=f, headers=auth)
        r.raise_for_status()
        n = r.json()["normalized"]
        out.append((n["d"], n["theta"]))
    return np.array(out, dtype=np.float64)


def http_frames(client: Any, url: str, frames: Iterator[tuple[bytes, dict[str, float]]]) -> dict[str, Any]:
    lat, losses, models, degraded, failed = [], [], [], 0, 0
    answers: list[dict[str, Any]] = []
    for data, truth in frames:
        t = time.perf_counter()
        r = client.post(url, content=data, headers={"content-type": "image/png"})
        lat.append(1e3 * (time.perf_counter() - t))
        if r.status_code != 200:
            failed += 1
            continue
        a = r.json()
        answers.append(a)
        models.append(a["model"])
        degraded += bool(a["degraded"])
        n = a["prediction"]["normalized"]
        losses.append((n["d"] - truth["d"]) ** 2 + (n["theta"] - truth["theta"]) ** 2)
    n = len(lat)
    return {"answers": answers, "frames_sent": n, "answered": n - failed, "failed": failed,
            "slow_share": models.count("slow") / len(models) if models else 0.0, "degraded": degraded,
            "mean_loss_vs_truth": float(np.mean(losses)) if losses else None,
            "latency_ms_p50": float(np.quantile(lat, 0.5)) if lat else None,
            "latency_ms_p90": float(np.quantile(lat, 0.9)) if lat else None,
            "latency_ms_p99": float(np.quantile(lat, 0.99)) if lat else None}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="edgecloud-demo", description=__doc__.split("\n\n")[0],
                                formatter_class=HelpFormatter)
    p.add_argument("--zenoh-frames", type=int, default=100, help="frames streamed over Zenoh")
    p.add_argument("--http-frames", type=int, default=50, help="frames sent over HTTP")
    p.add_argument("--fps", type=float, default=10.0, help="frame rate of the Zenoh stream")
    p.add_argument("--lam", type=float, default=None, help="lambda = beta / alpha for the edge (default: its own)")
    p.add_argument("--target-share", type=float, default=None,
                   help="instead of lambda: the share of frames the edge offloads (its selector's calibrated cut)")
    p.add_argument("--zenoh-condition", choices=["morning", "afternoon", "overcast", "night"], default="afternoon",
                   help="lighting of the run streamed over Zenoh")
    p.add_argument("--http-condition", choices=["morning", "afternoon", "overcast", "night"], default="night",
                   help="lighting of the run sent over HTTP")
    p.add_argument("--policy", choices=SERVING_POLICIES, default="selector")
    p.add_argument("--startup-timeout", type=float, default=180.0, help="seconds to wait for the services")
    p.add_argument("--logs", default="runs/demo", help="folder for the services' logs")
    p.add_argument("--json", help="also write the summary to this file")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.zenoh_frames < 0 or args.http_frames < 0 or args.fps <= 0:
        print("edgecloud-demo: error: frame counts must be >= 0 and --fps > 0", file=sys.stderr)
        return 2
    import httpx
    import zenoh

    from edge_client.robot import generated_frames, run_stream
    from serving.zenoh_util import CLOUD_TELEMETRY, ZenohSettings, make_config

    zport = free_port()
    router = f"tcp/127.0.0.1:{zport}"
    edge_env = {"EDGECLOUD_EDGE_POLICY": args.policy}
    if args.lam is not None:
        edge_env["EDGECLOUD_EDGE_LAM"] = str(args.lam)
    if args.target_share is not None:
        if not 0 <= args.target_share <= 1:
            print("edgecloud-demo: error: --target-share must lie in [0, 1]", file=sys.stderr)
            return 2
        edge_env["EDGECLOUD_EDGE_TARGET_SLOW_SHARE"] = str(args.target_share)
    summary: dict[str, Any] = {}
    t0 = time.perf_counter()
    try:
        with zenoh.open(make_config(ZenohSettings("router", listen=(router,)))) as session:
            cloud_tel: list[dict[str, Any]] = []
            tel_sub = session.declare_subscriber(CLOUD_TELEMETRY,
                                                 lambda s: cloud_tel.append(json.loads(s.payload.to_bytes())))
            with local_deployment(logs=args.logs, edge_env=edge_env, zenoh_connect=(router,),
                                  startup_timeout=args.startup_timeout) as dep:
                print(f"cloud {dep.cloud_url} and edge {dep.edge_url} ready in {time.perf_counter() - t0:.1f} s; "
                      f"zenoh router {router}", file=sys.stderr)
                time.sleep(1.0)  # let the edge's subscription propagate through the router
                scored: list[tuple[bytes, dict[str, float], dict[str, Any]]] = []  # frame, truth, answer
                if args.zenoh_frames:
                    zf = list(generated_frames(args.zenoh_frames, seed=1, fps=args.fps, condition=args.zenoh_condition))
                    stream = run_stream(session, "robot1", iter(zf), fps=args.fps, timeout=15.0)
                    summary["zenoh"] = stream.summary()
                    scored += [(zf[k][0], zf[k][1], a) for k, a in sorted(stream.answers.items()) if "decision" in a]
                with httpx.Client(timeout=10.0) as client:
                    if args.http_frames:
                        hf = list(generated_frames(args.http_frames, seed=2, condition=args.http_condition))
                        summary["http"] = http_frames(client, f"{dep.edge_url}/v1/infer", iter(hf))
                        scored += [(f, t, a) for (f, t), a in zip(hf, summary["http"].pop("answers"), strict=False)]
                        summary["edge"] = client.get(f"{dep.edge_url}/v1/telemetry").json()
                    if scored:  # the slow answer of every frame, for scoring Slow (and Lemma 1) on this stream
                        y_slow = _slow_reference(client, dep.cloud_url, dep.token, [f for f, _, _ in scored])
                        y_true = np.array([[t["d"], t["theta"]] for _, t, _ in scored])
                        lam = float(scored[0][2]["decision"]["lam"])
                        summary["reward"] = stream_rewards([a for _, _, a in scored], y_true, y_slow, lam)
                summary["cloud_telemetry"] = cloud_tel[-1] if cloud_tel else None
            tel_sub.undeclare()
    except (RuntimeError, TimeoutError, httpx.HTTPError) as exc:
        print(f"edgecloud-demo: error: {exc} (logs in {args.logs}/)", file=sys.stderr)
        return 1
    _print(summary)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        with open(args.json, "w") as fh:
            json.dump(summary, fh, indent=2)
    return 0


def _print(s: dict[str, Any]) -> None:
    def fmt(x: Any, spec: str) -> str:
        return "n/a" if x is None else format(x, spec)

    print(f"{'path':<6} {'sent':>5} {'answered':>8} {'slow share':>10} {'degraded':>8} {'mean loss':>10} "
          f"{'p50 ms':>8} {'p90 ms':>8} {'p99 ms':>8}")
    for path in ("zenoh", "http"):
        if path in s:
            r = s[path]
            print(f"{path:<6} {r['frames_sent']:>5} {r['answered']:>8} {100 * r['slow_share']:>9.1f}% "
                  f"{r['degraded']:>8} {fmt(r['mean_loss_vs_truth'], '.5f'):>10} {fmt(r['latency_ms_p50'], '.1f'):>8} "
                  f"{fmt(r['latency_ms_p90'], '.1f'):>8} {fmt(r['latency_ms_p99'], '.1f'):>8}")
    if "zenoh" in s:
        print(f"zenoh frames not answered (the edge keeps only the newest frame): {s['zenoh']['unanswered']}")
    e = s.get("edge")
    if e:
        c = e.get("c_slow_s")
        print(f"edge: {e['requests']} frames, {e['slow_ok']} answered by the cloud, {e['fallbacks']} fallbacks; "
              f"measured c_slow = {fmt(None if c is None else 1e3 * c, '.1f')} ms")
    rw = s.get("reward")
    if rw:
        print(f"reward on these {rw['frames']} frames (Eq. 1, alpha = 1, beta = lambda = {rw['lam']:g}; the edge's "
              f"measured c_fast {1e3 * rw['mean_c_fast_s']:.1f} ms and c_slow {1e3 * rw['mean_c_slow_s']:.1f} ms):")
        print(f"{'accounting':<44} {'fast':>10} {'slow':>10} {'selector':>10}")
        for acc, label in (("lemma1", "Lemma 1 (loss against the slow output)"),
                           ("theorem1", "Theorem 1 (loss against ground truth)")):
            r = rw[acc]
            print(f"{label:<44} {r['fast']:>10.4f} {r['slow']:>10.4f} {r['selector']:>10.4f}")
        print(f"the selector sent {100 * rw['selector_slow_share']:.1f}% of these frames to the cloud")
    ct = s.get("cloud_telemetry")
    if ct:
        print(f"cloud: {ct['requests']} inferences in {ct['batches']} batches, p50 {ct['latency_ms_p50']:.1f} ms")


if __name__ == "__main__":
    raise SystemExit(main())
