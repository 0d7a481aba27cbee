"""The fleet: robots sharing edges by rendezvous hashing, and the whole fleet on this machine (20 robots, two
linked Zenoh routers, two edges, a Ray Serve cloud of two replicas) through a replica kill, a router-link cut
and an edge restart."""

from __future__ import annotations

import contextlib
import socket
import threading
from collections import Counter

import pytest

from edge_client.fleet import Membership, owner_of
from edge_client.settings import EdgeSettings
from loadtest.fleet import FleetConfig, TcpRelay, edge_names, format_fleet, robot_names, run_fleet, summarize
from loadtest.generator import Record


def test_robots_are_spread_over_the_edges_and_only_a_leaving_edges_robots_move():
    robots = [f"robot{i}" for i in range(2000)]
    three = ["edge-a", "edge-b", "edge-c"]
    owners = {r: owner_of(r, three) for r in robots}
    counts = Counter(owners.values())
    assert set(counts) == set(three) and min(counts.values()) > 550  # about a third each
    two = {r: owner_of(r, ["edge-a", "edge-c"]) for r in robots}
    moved = [r for r in robots if two[r] != owners[r]]
    assert moved and all(owners[r] == "edge-b" for r in moved)  # only edge-b's robots changed hands
    assert owner_of("robot1", []) is None
    assert owner_of("robot1", ["edge-b", "edge-a"]) == owner_of("robot1", ["edge-a", "edge-b"])


def test_membership_follows_the_tokens_and_never_drops_itself():
    m = Membership(session=None, group="site", name="edge-a")
    assert m.members == ["edge-a"] and all(m.owns(f"r{i}") for i in range(50))
    m.update("edge-b", True)
    assert m.members == ["edge-a", "edge-b"] and m.changes == 1
    mine = [f"r{i}" for i in range(200) if m.owns(f"r{i}")]
    assert 60 < len(mine) < 140 and all(m.owner(r) == "edge-a" for r in mine)
    m.update("edge-a", False)  # its own token's news changes nothing
    m.update("edge-b", True)
    assert m.changes == 1
    m.update("edge-b", False)
    assert m.members == ["edge-a"] and all(m.owns(f"r{i}") for i in range(200)) and m.changes == 2
    with pytest.raises(ValueError, match="key chunk"):
        Membership(session=None, group="a/b", name="edge-a")


def test_edge_names_and_groups_must_be_key_chunks():
    base = {"cloud_token": "t"}
    assert EdgeSettings(**base).edge_name.endswith(f"-{__import__('os').getpid()}")
    assert EdgeSettings(**base, name="edge-a", fleet_group="site").edge_name == "edge-a"
    for bad in ("a/b", "*", "", "x y"):
        with pytest.raises(ValueError):
            EdgeSettings(**base, fleet_group=bad)


def test_the_relay_forwards_and_a_cut_resets_every_connection():
    server = socket.create_server(("127.0.0.1", 0))

    def serve(conn: socket.socket) -> None:
        with contextlib.suppress(OSError), conn:  # the relay's cut resets this side too
            while data := conn.recv(1024):
                conn.sendall(data)

    def echo() -> None:
        while True:
            try:
                conn, _ = server.accept()
            except OSError:
                return
            threading.Thread(target=serve, args=(conn,), daemon=True).start()

    threading.Thread(target=echo, daemon=True).start()
    relay = TcpRelay(server.getsockname()).start()
    try:
        c = socket.create_connection(("127.0.0.1", relay.port), timeout=5)
        c.sendall(b"hello")
        assert c.recv(5) == b"hello"
        assert relay.cut() == 1
        with pytest.raises(OSError):  # reset, or closed: the link is gone
            c.sendall(b"again")
            if not c.recv(5):
                raise ConnectionResetError
        c2 = socket.create_connection(("127.0.0.1", relay.port), timeout=5)
        c2.sendall(b"back")
        assert c2.recv(4) == b"back" and relay.accepted == 2
    finally:
        relay.close()
        server.close()


def _rec(robot: str, seq: int, sent: float, status: int = 200, edge: str = "edge-a", model: str = "fast",
         degraded: bool = False) -> Record:
    return Record(robot, seq, seq, sent, sent, 0.05, status, model=model, degraded=degraded, edge=edge,
                  y=(0.0, 0.0) if status == 200 else None)


def test_the_report_counts_losses_takeovers_and_restoration():
    cfg = FleetConfig(robots=2, duration_s=30)
    recs = []
    for i in range(30):
        t = float(i)
        recs.append(_rec("robot00", i, t, edge="edge-a"))
        home = "edge-b" if not 20 <= t < 25 else "edge-a"
        recs.append(_rec("robot01", i, t, status=0 if t in (10.0, 11.0) else 200, edge=home))
    events = [{"fault": "link", "t_s": 9.5, "connections_cut": 1, "redial_s": 0.1},
              {"fault": "edge", "t_s": 19.5, "edge": "edge-b", "exit_code": 0, "stop_s": 0.2, "ready_again_s": 5.0}]
    rep = summarize(cfg, recs, events, {"robot00": "edge-a", "robot01": "edge-b"})
    assert rep["totals"]["lost"] == 2 and rep["totals"]["failed"] == 0
    link, edge = rep["faults"]
    assert link["lost_15s"] == 2 and link["restored_s"] == pytest.approx(0.5) and link["expected_lost_15s"] == 0
    assert edge["affected_robots"] == 1 and edge["taken_over_by"] == {"edge-a": 5}
    assert edge["restored_s"] == pytest.approx(0.5) and edge["home_again_s"] == pytest.approx(5.5)
    r1 = next(r for r in rep["robots"] if r["robot"] == "robot01")
    assert r1["answered_share"] == pytest.approx(28 / 30) and r1["edges"] == {"edge-a": 5, "edge-b": 23}
    assert "robot01" in format_fleet(rep)


@pytest.mark.fleet
@pytest.mark.zenoh
def test_a_fleet_of_20_robots_rides_through_a_replica_kill_a_link_cut_and_an_edge_restart(tmp_path, capsys):
    pytest.importorskip("ray")
    from loadtest.stream import generated_stream

    cfg = FleetConfig(robots=20, rate=1.0, duration_s=60.0, edges=2, replicas=2)
    report = run_fleet(cfg, tmp_path, generated_stream(cfg.frames, source="trajectory", seed=3).frames)
    with capsys.disabled():
        print("\n" + format_fleet(report))
    totals, faults = report["totals"], {f["fault"]: f for f in report["faults"]}
    assert totals["failed"] == 0, format_fleet(report)
    assert set(faults) == {"replica", "link", "edge"}, report["faults"]
    # no robot starved: every one answered on most of its frames, through the faults
    assert len(report["robots"]) == 20 and totals["min_answered_share"] >= 0.75, format_fleet(report)
    # the killed replica was replaced by Ray, and the replacement served robots' frames
    rep = faults["replica"]
    assert rep["replacement"] is not None and rep["replacement"] != rep["killed"]
    assert rep["replacement"] in report["replicas"] and len(report["replicas"]) >= 3
    # the router link came back, and so did the answers
    assert faults["link"]["redial_s"] is not None and faults["link"]["restored_s"] is not None
    # the restarted edge's robots went to the other edge, then came home
    edge = faults["edge"]
    assert edge["taken_over_by"] and edge["edge"] not in edge["taken_over_by"]
    assert edge["restored_s"] is not None and edge["home_again_s"] is not None
    assert set(report["edges"]) == set(edge_names(2))
    assert {r["robot"] for r in report["robots"]} == set(robot_names(20))


def test_an_edge_drops_the_frames_of_robots_it_does_not_own_unread():
    from edge_client.zenoh_bridge import ZenohBridge

    bridge = ZenohBridge(EdgeSettings(cloud_token="t", fleet_group="site", name="edge-a"), service=None)
    bridge.membership = Membership(session=None, group="site", name="edge-a")
    bridge.membership.update("edge-b", True)
    theirs = next(r for r in robot_names(50) if not bridge.membership.owns(r))
    mine = next(r for r in robot_names(50) if bridge.membership.owns(r))
    read: list[str] = []

    class Payload:
        def __init__(self, robot: str) -> None:
            self.robot = robot

        def to_bytes(self) -> bytes:
            read.append(self.robot)
            return b"frame"

    class Sample:
        def __init__(self, robot: str) -> None:
            self.key_expr, self.payload, self.attachment = f"edgecloud/{robot}/frames", Payload(robot), None

    bridge._on_sample(Sample(theirs))
    bridge._on_sample(Sample(mine))
    assert read == [mine] and bridge.not_owned == 1
    assert bridge.fleet() == {"group": "site", "name": "edge-a", "members": ["edge-a", "edge-b"], "changes": 1,
                              "not_owned": 1}
