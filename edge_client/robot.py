"""``edgecloud-robot``: stream frames over Zenoh as a robot would, and print what comes back.

Publishes a generated taxiing run (or the PNG/JPEG files of a folder, in name order) on
``edgecloud/<robot>/frames`` at a given frame rate, with a frame header (id, capture time) as attachment,
and listens on ``edgecloud/<robot>/results``. The first frame waits (up to ``--timeout`` seconds) until an
edge's subscription has reached the robot: a frame published before would be dropped. Prints one line per
answer and a summary; exits when every frame was answered or ``--timeout`` seconds after the last frame.

    edgecloud-robot --connect tcp/127.0.0.1:7447 --frames 100 --fps 10
    edgecloud-robot --mode client --connect tls/zenoh:7447 --tls-root-ca certs/ca.pem \
        --user robot1 --password-file certs/zenoh-robot1.password --robot robot1
"""

from __future__ import annotations

import argparse
import io
import json
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from selector.help_format import HelpFormatter
from serving.zenoh_util import (
    FrameHeader,
    ZenohSettingError,
    ZenohSettings,
    add_security_args,
    frames_key,
    make_config,
    results_key,
    security_from_args,
    setting_flag,
    wait_matched,
)

__all__ = ["RobotStream", "main", "run_stream"]


def generated_frames(n: int, *, seed: int = 0, fps: float = 10.0, condition: str = "afternoon",
                     fmt: str = "PNG") -> Iterator[tuple[bytes, dict[str, float]]]:
    """Encoded frames of a taxiing run, rendered one by one, with their ground truth."""
    from PIL import Image

    from perception.runway import D_NORM, THETA_NORM
    from perception.scenes import make_renderer

    r = make_renderer()
    poses, _ = r.trajectory(np.random.default_rng(seed), n, fps=fps, condition=condition)  # type: ignore[arg-type]
    rng = np.random.default_rng([seed, 1])
    for k in range(n):
        img = r.render(poses[k:k + 1], rng)[0]
        buf = io.BytesIO()
        Image.fromarray(img).save(buf, fmt, **({"quality": 90} if fmt == "JPEG" else {"compress_level": 1}))
        yield buf.getvalue(), {"d": float(poses.d[k] / D_NORM), "theta": float(poses.theta[k] / THETA_NORM)}


def folder_frames(folder: Path) -> Iterator[tuple[bytes, dict[str, float] | None]]:
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in (".png", ".jpg", ".jpeg"))
    if not files:
        raise FileNotFoundError(f"no PNG or JPEG files in {folder}")
    for p in files:
        yield p.read_bytes(), None


@dataclass
class RobotStream:
    """What came back for a stream: answers by frame id, and the frames' ground truth."""

    sent: dict[int, float] = field(default_factory=dict)
    truth: dict[int, dict[str, float] | None] = field(default_factory=dict)
    answers: dict[int, dict[str, Any]] = field(default_factory=dict)
    received_at: dict[int, float] = field(default_factory=dict)
    lock: threading.Lock = field(default_factory=threading.Lock)
    all_answered: threading.Event = field(default_factory=threading.Event)
    expected: int | None = None

    def on_result(self, sample: Any) -> None:  # zenoh thread
        try:
            body = json.loads(sample.payload.to_bytes())
        except ValueError:
            return
        frame = body.get("frame") or {}
        fid = frame.get("frame_id")
        if fid is None:
            return
        with self.lock:
            self.answers[int(fid)] = body
            self.received_at[int(fid)] = time.time()
            if self.expected is not None and len(self.answers) >= self.expected:
                self.all_answered.set()

    def summary(self) -> dict[str, Any]:
        with self.lock:
            answers = dict(self.answers)
        lat = [1e3 * (self.received_at[f] - self.sent[f]) for f in answers if f in self.sent]
        models = [a.get("model") for a in answers.values()]
        losses = []
        for f, a in answers.items():
            t = self.truth.get(f)
            if t and "prediction" in a:
                n = a["prediction"]["normalized"]
                losses.append((n["d"] - t["d"]) ** 2 + (n["theta"] - t["theta"]) ** 2)
        n_ans = len(answers)
        return {
            "frames_sent": len(self.sent), "answered": n_ans,
            "unanswered": len(self.sent) - n_ans,
            "slow_share": models.count("slow") / n_ans if n_ans else 0.0,
            "degraded": sum(1 for a in answers.values() if a.get("degraded")),
            "errors": sum(1 for a in answers.values() if "error" in a),
            "mean_loss_vs_truth": float(np.mean(losses)) if losses else None,
            "latency_ms_p50": float(np.quantile(lat, 0.5)) if lat else None,
            "latency_ms_p90": float(np.quantile(lat, 0.9)) if lat else None,
            "latency_ms_p99": float(np.quantile(lat, 0.99)) if lat else None,
        }


def run_stream(session: Any, robot: str, frames: Iterator[tuple[bytes, dict[str, float] | None]], *,
               fps: float, timeout: float = 10.0, on_answer: Any = None) -> RobotStream:
    """Publish ``frames`` at ``fps`` on an open session and collect the answers."""
    stream = RobotStream()
    sub = session.declare_subscriber(results_key(robot), stream.on_result)
    pub = session.declare_publisher(frames_key(robot))
    try:
        # a declared publisher drops what it puts before it knows of a matching subscriber: the first
        # frames of a run would be lost uncounted if the robot published before the edge's subscription
        # had reached it (through the router, over TLS, that takes a variable while)
        if not wait_matched(pub, timeout):
            print(f"edgecloud-robot: warning: no subscriber on {frames_key(robot)} after {timeout:g} s; "
                  "publishing anyway", file=sys.stderr)
        period = 1.0 / fps
        start = time.perf_counter()
        k = 0
        for k, (data, truth) in enumerate(frames):
            target = start + k * period
            delay = target - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            now = time.time()
            stream.sent[k] = now
            stream.truth[k] = truth
            pub.put(data, attachment=FrameHeader(k, now).encode())
            if on_answer is not None:
                on_answer(stream)
        with stream.lock:
            stream.expected = len(stream.sent)
            if len(stream.answers) >= stream.expected:
                stream.all_answered.set()
        stream.all_answered.wait(timeout)
    finally:
        pub.undeclare()
        sub.undeclare()
    return stream


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="edgecloud-robot", description=__doc__.split("\n\n")[0],
                                formatter_class=HelpFormatter)
    p.add_argument("--robot", default="robot1", help="robot name in the key expressions")
    p.add_argument("--connect", action="append", default=[], help="zenoh endpoint to connect to (repeatable)")
    p.add_argument("--listen", action="append", default=[], help="zenoh endpoint to listen on (repeatable)")
    p.add_argument("--mode", choices=["peer", "client"], default="peer",
                   help="zenoh mode (client with any link security: peers link past the router)")
    p.add_argument("--frames", type=int, default=100, help="frames of the generated run")
    p.add_argument("--folder", type=Path, help="stream these images instead of a generated run")
    p.add_argument("--fps", type=float, default=10.0, help="frame rate")
    p.add_argument("--seed", type=int, default=0, help="seed of the generated run")
    p.add_argument("--format", choices=["PNG", "JPEG"], default="PNG", help="encoding of generated frames")
    p.add_argument("--timeout", type=float, default=10.0, help="seconds to wait for answers after the last frame")
    p.add_argument("--quiet", action="store_true", help="only the summary")
    add_security_args(p)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.fps <= 0 or args.frames < 1:
        print("edgecloud-robot: error: --fps must be > 0 and --frames >= 1", file=sys.stderr)
        return 2
    import zenoh

    try:
        conf = make_config(ZenohSettings(args.mode, tuple(args.connect), tuple(args.listen),
                                         **security_from_args(args)))
    except ZenohSettingError as exc:
        print(f"edgecloud-robot: error: {exc.named(setting_flag(exc.setting))}", file=sys.stderr)
        return 2
    try:
        frames = (folder_frames(args.folder) if args.folder
                  else generated_frames(args.frames, seed=args.seed, fps=args.fps, fmt=args.format))
    except (FileNotFoundError, ValueError) as exc:
        print(f"edgecloud-robot: error: {exc}", file=sys.stderr)
        return 2
    printed: set[int] = set()

    def show(stream: RobotStream) -> None:
        if args.quiet:
            return
        with stream.lock:
            new = sorted(set(stream.answers) - printed)
            for f in new:
                a = stream.answers[f]
                printed.add(f)
                if "error" in a:
                    print(f"frame {f:5d}: error {a['error']['message']}")
                    continue
                p, d = a["prediction"], a["decision"]
                print(f"frame {f:5d}: {a['model']:4s} d = {p['d_m']:+6.2f} m, theta = {p['theta_deg']:+6.2f} deg  "
                      f"gap {d['loss_gap'] if d['loss_gap'] is not None else float('nan'):.2e} "
                      f"thr {d['threshold'] if d['threshold'] is not None else float('inf'):.2e}"
                      + ("  DEGRADED" if a.get("degraded") else ""))

    try:
        session = zenoh.open(conf)
    except Exception as exc:  # zenoh's own error type: no router reached, or the router refused the link
        print(f"edgecloud-robot: error: cannot open the zenoh session: {exc}", file=sys.stderr)
        return 1
    with session:
        stream = run_stream(session, args.robot, frames, fps=args.fps, timeout=args.timeout, on_answer=show)
        show(stream)
    print(json.dumps(stream.summary(), indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
