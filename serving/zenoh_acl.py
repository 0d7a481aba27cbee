"""``edgecloud-zenoh-acl``: the access-control rules of a site's Zenoh router, from its robots' names.

    edgecloud-zenoh-acl --robot robot1 --robot robot2 --out acl.json5
    edgecloud-zenoh-router --listen tls/0.0.0.0:7447 --acl acl.json5 --auth-dictionary users.txt ...

Nothing is allowed that a rule does not allow (``default_permission: deny``). Subjects are the usernames of
user/password authentication (``ZENOH_USER``; the router also needs ``--auth-dictionary``), or with
``--match cert`` the common names of mutual-TLS certificates (``make certs`` names each after its participant):

    robot <id>   puts edgecloud/<id>/frames; subscribes to edgecloud/<id>/results and edgecloud/<id>/telemetry
    edge         subscribes to edgecloud/*/frames; puts edgecloud/*/results and edgecloud/*/telemetry (not
                 edgecloud/cloud/telemetry); declares and watches the fleet's liveliness tokens edgecloud/fleet/**
    cloud        puts edgecloud/cloud/telemetry
    observer     (--observer, optional) subscribes to every edgecloud/*/telemetry
    router       (--router, optional) another router linked to this one: everything under edgecloud/**

A robot can thus neither forge another robot's frames nor read its answers. Each grant names its flow at the
router: *ingress* for what the participant sends (its puts and its declarations), *egress* for what the
router forwards to it: the samples it may read, and the declarations of the subscribers it may reach (in
zenoh 1.10 a declared publisher sends only once it knows of a matching subscriber, and an ACL matches a
declaration only with a rule key that includes the declared one: the robots learn of ``edgecloud/*/frames``,
the edge of ``edgecloud/*/results`` and ``edgecloud/*/telemetry``). The fleet needs ``liveliness_token``
both ways and ``declare_liveliness_subscriber`` inward; its subscriber's history comes with the declaration,
so no ``liveliness_query`` is granted. An explicit deny outranks any allow in zenoh, which keeps the edge's
``edgecloud/*/telemetry`` off the cloud's key.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from selector.help_format import HelpFormatter
from serving.zenoh_util import (
    CLOUD_TELEMETRY,
    EDGE_TELEMETRY,
    FLEET_PREFIX,
    PREFIX,
    frames_key,
    results_key,
    telemetry_key,
)

__all__ = ["RESERVED", "SUBJECT_FIELDS", "format_acl", "main", "site_acl", "write_acl"]

#: Second chunks of keys that are not robots (edgecloud/edge/telemetry, edgecloud/cloud/telemetry, the fleet).
RESERVED = frozenset({"edge", "cloud", "fleet"})

#: How a subject is recognised: its username (user/password authentication) or its certificate (mutual TLS).
SUBJECT_FIELDS = {"user": "usernames", "cert": "cert_common_names"}

EVERY_MESSAGE = ["put", "delete", "declare_subscriber", "query", "declare_queryable", "reply", "liveliness_token",
                 "declare_liveliness_subscriber", "liveliness_query"]


def _check_name(kind: str, name: str) -> None:
    if not name or any(c in name for c in "/*$?#: \t\n") or name.startswith("@"):
        raise ValueError(f"{kind} {name!r} must be a non-empty key chunk (no / * $ ? # : or spaces)")


def site_acl(robots: Sequence[str], *, edge_user: str = "edge", cloud_user: str = "cloud",
             observers: Sequence[str] = (), routers: Sequence[str] = (), match: str = "user") -> dict[str, Any]:
    """The ``{"access_control": ...}`` block of a site (see the module's docstring for what each may do);
    ``match`` ``user`` names subjects by username, ``cert`` by certificate common name.

    Example::

        >>> acl = site_acl(["robot1", "robot2"])["access_control"]
        >>> acl["default_permission"], [s["usernames"] for s in acl["subjects"]][:2]
        ('deny', [['robot1'], ['robot2']])
    """
    for r in robots:
        _check_name("robot id", r)
        if r in RESERVED:
            raise ValueError(f"robot id {r!r} is reserved: edgecloud/{r}/... keys are not a robot's")
    for kind, names in (("edge user", [edge_user]), ("cloud user", [cloud_user]), ("observer", observers),
                        ("router user", routers)):
        for n in names:
            _check_name(kind, n)
    users = [*robots, edge_user, cloud_user, *observers, *routers]
    dup = sorted({u for u in users if users.count(u) > 1})
    if dup:
        raise ValueError(f"every robot and user needs a name of its own; used twice: {', '.join(dup)}")
    if not robots:
        raise ValueError("no robot: give at least one robot id")
    if match not in SUBJECT_FIELDS:
        raise ValueError(f"match must be one of {', '.join(SUBJECT_FIELDS)}, got {match!r}")

    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []

    def rule(rid: str, flow: str, messages: list[str], keys: list[str], permission: str = "allow") -> str:
        rules.append({"id": rid, "messages": messages, "flows": [flow], "permission": permission, "key_exprs": keys})
        return rid

    def grant(sid: str, user: str, rule_ids: list[str]) -> None:
        subjects.append({"id": sid, SUBJECT_FIELDS[match]: [user]})
        policies.append({"id": sid, "rules": rule_ids, "subjects": [sid]})

    # A declared publisher sends only where it knows of a subscriber: each publisher learns of the subscribers
    # it may reach (egress declare_subscriber, matched on keys that include theirs).
    frames_subscribers = rule("robots learn of the edges' subscriptions", "egress", ["declare_subscriber"],
                              [frames_key("*")])
    for r in robots:
        own = [results_key(r), telemetry_key(r)]
        grant(f"robot {r}", r, [rule(f"robot {r} puts its frames", "ingress", ["put"], [frames_key(r)]),
                                frames_subscribers,
                                rule(f"robot {r} subscribes to its answers", "ingress", ["declare_subscriber"], own),
                                rule(f"robot {r} receives its answers", "egress", ["put"], own)])
    fleet = [f"{FLEET_PREFIX}/**"]
    answers = [results_key("*"), telemetry_key("*")]
    grant("edge", edge_user, [
        rule("edge subscribes to the frames", "ingress", ["declare_subscriber"], [frames_key("*")]),
        rule("edge receives the frames", "egress", ["put"], [frames_key("*")]),
        rule("edge puts answers and telemetry", "ingress", ["put"], [*answers, EDGE_TELEMETRY]),
        rule("edge learns of the robots' and observers' subscriptions", "egress", ["declare_subscriber"], answers),
        rule("edge never puts the cloud's telemetry", "ingress", ["put"], [CLOUD_TELEMETRY], "deny"),
        rule("edge joins and watches its fleet", "ingress", ["liveliness_token", "declare_liveliness_subscriber"],
             fleet),
        rule("edge hears of the fleet's edges", "egress", ["liveliness_token"], fleet),
    ])
    grant("cloud", cloud_user, [rule("cloud puts its telemetry", "ingress", ["put"], [CLOUD_TELEMETRY]),
                                rule("cloud learns of the observers' subscriptions", "egress", ["declare_subscriber"],
                                     [telemetry_key("*")])])
    if observers:
        tel = [telemetry_key("*")]
        obs = [rule("observers subscribe to telemetry", "ingress", ["declare_subscriber"], tel),
               rule("observers receive telemetry", "egress", ["put"], tel)]
        for o in observers:
            grant(f"observer {o}", o, obs)
    if routers:
        everything = [f"{PREFIX}/**"]
        link = [rule("linked routers send everything", "ingress", EVERY_MESSAGE, everything),
                rule("linked routers receive everything", "egress", EVERY_MESSAGE, everything)]
        for u in routers:
            grant(f"router {u}", u, link)
    return {"access_control": {"enabled": True, "default_permission": "deny", "rules": rules,
                               "subjects": subjects, "policies": policies}}


def format_acl(acl: dict[str, Any]) -> str:
    """The block as JSON (so JSON5 too), one rule, subject or policy a line."""
    block = acl["access_control"]
    head = [f'    "{k}": {json.dumps(v)}' for k, v in block.items() if not isinstance(v, list)]
    lists = [f'    "{k}": [\n' + ",\n".join(f"      {json.dumps(x)}" for x in v) + "\n    ]"
             for k, v in block.items() if isinstance(v, list)]
    return '{\n  "access_control": {\n' + ",\n".join(head + lists) + "\n  }\n}\n"


def write_acl(path: str | Path, acl: dict[str, Any], *, header: str = "") -> None:
    """Write :func:`format_acl`'s text; a ``.json5`` file gets ``header`` as a comment."""
    text = format_acl(acl)
    p = Path(path)
    if p.suffix == ".json5" and header:
        text = "".join(f"// {line}\n" for line in header.splitlines()) + text
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(text)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="edgecloud-zenoh-acl", description=__doc__.split("\n\n")[0],
                                formatter_class=HelpFormatter)
    p.add_argument("--robot", action="append", default=[], metavar="ID",
                   help="a robot id, also its username (repeatable)")
    p.add_argument("--robots-file", type=Path, metavar="PATH",
                   help="robot ids, one a line (# comments), beside --robot")
    p.add_argument("--edge-user", default="edge", help="the username of the site's edges")
    p.add_argument("--cloud-user", default="cloud", help="the username of the cloud tier")
    p.add_argument("--observer", action="append", default=[], metavar="USER",
                   help="a user that may read every telemetry stream (repeatable)")
    p.add_argument("--router", action="append", default=[], metavar="USER",
                   help="the username of another router linked to this one, allowed everything under edgecloud/** "
                   "(repeatable)")
    p.add_argument("--match", choices=sorted(SUBJECT_FIELDS), default="user",
                   help="recognise each participant by its username, or by its certificate's common name (mTLS)")
    p.add_argument("--out", default="-", help="file to write (.json5 or .json), - for standard output")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    robots = list(args.robot)
    try:
        if args.robots_file is not None:
            lines = args.robots_file.read_text().splitlines()
            robots += [ln.split("#", 1)[0].strip() for ln in lines if ln.split("#", 1)[0].strip()]
        acl = site_acl(robots, edge_user=args.edge_user, cloud_user=args.cloud_user, observers=args.observer,
                       routers=args.router, match=args.match)
    except (OSError, ValueError) as exc:
        print(f"edgecloud-zenoh-acl: error: {exc}", file=sys.stderr)
        return 2
    if args.out == "-":
        print(format_acl(acl), end="")
        return 0
    header = "edgecloud-zenoh-acl " + " ".join(sys.argv[1:] if argv is None else argv)
    try:
        write_acl(args.out, acl, header=header)
    except OSError as exc:
        print(f"edgecloud-zenoh-acl: error: cannot write {args.out}: {exc.strerror}", file=sys.stderr)
        return 1
    block = acl["access_control"]
    print(f"wrote {args.out}: {len(robots)} robots, {len(block['subjects'])} subjects, {len(block['rules'])} rules",
          file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
