"""The robot's stream over real Zenoh sessions: no frame is published before the edge can receive it."""

from __future__ import annotations

import json
import threading
import time

import pytest

from edge_client.robot import run_stream
from serving.zenoh_util import FrameHeader, ZenohSettings, frames_key, results_key, wait_matched
from tests.zenoh_helpers import Sink, client, session, tcp_endpoint

pytestmark = pytest.mark.zenoh


def test_the_robot_waits_for_a_late_edge_and_loses_no_frame():
    """The edge subscribes a second after the robot is up. A publisher drops what it puts before it knows of a
    subscriber, so a robot that published at once (or after a fixed short pause) lost its first frames."""
    ep = tcp_endpoint()
    frames = [(f"frame-{k}".encode(), None) for k in range(5)]
    got = Sink()
    with session(ZenohSettings("router", listen=(ep,))), session(client(ep)) as edge, \
            session(client(ep)) as robot:
        def answer(sample) -> None:
            got(sample)
            header = FrameHeader.decode(sample.attachment.to_bytes())
            assert header is not None
            edge.put(results_key("robot1"), json.dumps({"frame": {"frame_id": header.frame_id}}).encode())

        subscribed = threading.Event()

        def late_edge() -> None:
            time.sleep(1.0)
            edge.declare_subscriber(frames_key("robot1"), answer)
            subscribed.set()

        threading.Thread(target=late_edge, daemon=True).start()
        stream = run_stream(robot, "robot1", iter(frames), fps=50, timeout=10)
        assert subscribed.is_set()
        assert got.payloads == [f for f, _ in frames]
        assert len(stream.answers) == len(frames)


def test_wait_matched_gives_up_without_a_subscriber():
    ep = tcp_endpoint()
    with session(ZenohSettings("router", listen=(ep,))), session(client(ep)) as robot:
        pub = robot.declare_publisher(frames_key("nobody"))
        t0 = time.monotonic()
        assert not wait_matched(pub, 0.3)
        assert time.monotonic() - t0 >= 0.3
        pub.undeclare()
