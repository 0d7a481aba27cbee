"""``edgecloud-zenoh-acl``: the access_control block of a site, as zenoh reads it."""

from __future__ import annotations

import json

import pytest

from serving.zenoh_acl import main, site_acl
from serving.zenoh_util import load_acl


def _grants(block: dict, user: str) -> set[tuple[str, str, str, str]]:
    """(permission, flow, message, key) of every rule that applies to ``user``."""
    subjects = {s["id"] for s in block["subjects"] if user in s["usernames"]}
    rule_ids = {r for p in block["policies"] if subjects & set(p["subjects"]) for r in p["rules"]}
    return {(r["permission"], f, m, k) for r in block["rules"] if r["id"] in rule_ids
            for f in r["flows"] for m in r["messages"] for k in r["key_exprs"]}


def test_each_participant_gets_exactly_its_grants():
    block = site_acl(["robot1", "robot2"])["access_control"]
    assert block["enabled"] is True and block["default_permission"] == "deny"
    assert _grants(block, "robot1") == {
        ("allow", "ingress", "put", "edgecloud/robot1/frames"),
        ("allow", "egress", "declare_subscriber", "edgecloud/*/frames"),  # its publisher learns of the edges
        ("allow", "ingress", "declare_subscriber", "edgecloud/robot1/results"),
        ("allow", "ingress", "declare_subscriber", "edgecloud/robot1/telemetry"),
        ("allow", "egress", "put", "edgecloud/robot1/results"),
        ("allow", "egress", "put", "edgecloud/robot1/telemetry"),
    }
    assert {k for *_, k in _grants(block, "robot2")} == {"edgecloud/*/frames"} | {
        f"edgecloud/robot2/{t}" for t in ("frames", "results", "telemetry")}
    edge = _grants(block, "edge")
    assert ("allow", "ingress", "declare_subscriber", "edgecloud/*/frames") in edge
    assert ("allow", "egress", "put", "edgecloud/*/frames") in edge
    assert {("allow", "ingress", "put", k) for k in ("edgecloud/*/results", "edgecloud/*/telemetry",
                                                     "edgecloud/edge/telemetry")} <= edge
    assert {("allow", "egress", "declare_subscriber", k)
            for k in ("edgecloud/*/results", "edgecloud/*/telemetry")} <= edge
    assert ("deny", "ingress", "put", "edgecloud/cloud/telemetry") in edge
    assert {(f, m) for p, f, m, k in edge if k == "edgecloud/fleet/**"} == {
        ("ingress", "liveliness_token"), ("ingress", "declare_liveliness_subscriber"), ("egress", "liveliness_token")}
    assert _grants(block, "cloud") == {("allow", "ingress", "put", "edgecloud/cloud/telemetry"),
                                       ("allow", "egress", "declare_subscriber", "edgecloud/*/telemetry")}
    assert _grants(block, "anyone-else") == set()


def test_observers_and_linked_routers_are_optional():
    block = site_acl(["r1"], observers=["ops"], routers=["site-b"])["access_control"]
    assert _grants(block, "ops") == {("allow", "ingress", "declare_subscriber", "edgecloud/*/telemetry"),
                                     ("allow", "egress", "put", "edgecloud/*/telemetry")}
    link = _grants(block, "site-b")
    assert {k for *_, k in link} == {"edgecloud/**"} and len(link) == 2 * 9  # every message type, both ways


def test_subjects_can_be_certificate_names():
    block = site_acl(["robot1"], match="cert")["access_control"]
    assert all(set(s) == {"id", "cert_common_names"} for s in block["subjects"])
    assert block["rules"] == site_acl(["robot1"])["access_control"]["rules"]


@pytest.mark.parametrize("robots, kwargs, words", [
    ([], {}, "no robot"),
    (["edge"], {}, "reserved"),
    (["fleet"], {}, "reserved"),
    (["r/1"], {}, "key chunk"),
    (["r*"], {}, "key chunk"),
    (["a:b"], {}, "key chunk"),
    (["r1", "r1"], {}, "used twice: r1"),
    (["r1"], {"edge_user": "r1"}, "used twice: r1"),
    (["r1"], {"observers": ["cloud"]}, "used twice: cloud"),
    (["r1"], {"match": "zid"}, "match must be one of"),
])
def test_bad_names_are_refused(robots, kwargs, words):
    with pytest.raises(ValueError, match=words):
        site_acl(robots, **kwargs)


def test_the_command_writes_what_zenoh_reads(tmp_path, capsys):
    robots = tmp_path / "robots.txt"
    robots.write_text("# site A\nrobot2\n\nrobot3  # the spare\n")
    out = tmp_path / "site" / "acl.json5"
    assert main(["--robot", "robot1", "--robots-file", str(robots), "--observer", "ops", "--out", str(out)]) == 0
    assert "wrote" in capsys.readouterr().err
    text = out.read_text()
    assert text.startswith("// edgecloud-zenoh-acl --robot robot1")
    block = load_acl(out)  # zenoh's own parser and schema
    assert block["default_permission"] == "deny"
    want = site_acl(["robot1", "robot2", "robot3"], observers=["ops"])["access_control"]
    assert [r["id"] for r in block["rules"]] == [r["id"] for r in want["rules"]]
    def users(b: dict) -> list:
        return [(s["id"], s["usernames"]) for s in b["subjects"]]

    assert users(block) == users(want)
    assert main(["--robot", "robot1"]) == 0  # standard output: plain JSON
    assert json.loads(capsys.readouterr().out) == site_acl(["robot1"])
    assert main(["--robot", "cloud"]) == 2 and "reserved" in capsys.readouterr().err
    assert main(["--robots-file", str(tmp_path / "missing.txt")]) == 2
