"""Secure Zenoh links with real sessions on loopback: user/password authentication, the generated access
control, TLS and mutual TLS (certificates made here with openssl), and the command lines that set them up.

Each negative assertion has a barrier: a legitimate sample sent after the forbidden one on the same links. Zenoh
keeps the order of one session's samples through the router, so once the later one arrived the forbidden one
was dropped, not late."""

from __future__ import annotations

import contextlib
import subprocess
import sys
import time
from pathlib import Path

import pytest
from pydantic import SecretStr

from edge_client.fleet import Membership
from edge_client.robot import main as robot_main
from serving.certs import SiteCerts
from serving.router import main as router_main
from serving.zenoh_acl import site_acl, write_acl
from serving.zenoh_util import (
    CLOUD_TELEMETRY,
    PASSWORD_ENV,
    ZenohSettings,
    fleet_key,
    frames_key,
    results_key,
    telemetry_key,
)
from tests.zenoh_helpers import (
    PASSWORDS,
    Sink,
    certs_in,
    client,
    needs_openssl,
    refused,
    session,
    tcp_endpoint,
    tls_endpoint,
    until_delivered,
    write_site,
)

pytestmark = pytest.mark.zenoh

ROUNDS = 10


@pytest.fixture(scope="module")
def site_files(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    return write_site(tmp_path_factory.mktemp("site"))


@pytest.fixture(scope="module")
def acl_router(site_files: tuple[Path, Path]):
    """A router that takes only the site's users, with the ACL of ``edgecloud-zenoh-acl``; its endpoint."""
    dictionary, acl = site_files
    endpoint = tcp_endpoint()
    with session(ZenohSettings("router", listen=(endpoint,), auth_dictionary=dictionary, acl=acl)):
        yield endpoint


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> SiteCerts:
    return certs_in(tmp_path_factory.mktemp("certs"))


@pytest.fixture(scope="module")
def foreign(tmp_path_factory: pytest.TempPathFactory) -> SiteCerts:
    """Another site's CA and certificates: valid, but not signed by this site's CA."""
    return certs_in(tmp_path_factory.mktemp("foreign"))


def _wait(cond, timeout: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.02)
    return True


# (a) authentication


def test_only_the_sites_users_with_their_passwords_connect(site_files):
    dictionary, _ = site_files
    endpoint = tcp_endpoint()
    with session(ZenohSettings("router", listen=(endpoint,), auth_dictionary=dictionary)):
        assert refused(ZenohSettings("client", connect=(endpoint,)))  # no credentials
        assert refused(client(endpoint, "robot1", password="not-robot1s-password"))
        assert refused(client(endpoint, "robot1", password=PASSWORDS["robot2"]))  # another user's password
        assert refused(client(endpoint, "intruder", password="anything"))
        frames = Sink()
        with (session(ZenohSettings("peer", connect=(endpoint,))) as intruder,
              session(client(endpoint, "edge")) as edge, session(client(endpoint, "robot1")) as robot):
            edge.declare_subscriber(frames_key("*"), frames)

            def put() -> None:
                intruder.put(frames_key("robot9"), b"intruder")  # a peer opens without a router...
                robot.put(frames_key("robot1"), b"frame")

            assert until_delivered(put, frames, b"frame")  # ...and never gets its frames through
            assert list(intruder.info.routers_zid()) == []
        assert b"intruder" not in frames.payloads


# (b) access control from the generator


def test_robots_reach_only_their_own_keys_while_the_legitimate_streams_flow(acl_router):
    ep = acl_router
    with contextlib.ExitStack() as stack:
        edge, r1, r2, cloud, ops, r1_spy = (stack.enter_context(session(client(ep, u)))
                                            for u in ("edge", "robot1", "robot2", "cloud", "ops", "robot1"))
        frames, answers1, answers2, telemetry, spied, spy_answers = Sink(), Sink(), Sink(), Sink(), Sink(), Sink()
        edge.declare_subscriber(frames_key("*"), frames)
        r1.declare_subscriber(results_key("robot1"), answers1)
        r2.declare_subscriber(results_key("robot2"), answers2)
        ops.declare_subscriber(telemetry_key("*"), telemetry)
        # a second session of robot1 (its own puts would reach its own subscribers in-process) reads robot2's keys
        for key in (results_key("robot2"), telemetry_key("robot2"), frames_key("robot2"), frames_key("*")):
            r1_spy.declare_subscriber(key, spied)
        r1_spy.declare_subscriber(results_key("robot1"), spy_answers)
        # The legitimate streams use declared publishers, as the robots, the edge and the cloud do (a publisher
        # sends only once it knows of a subscriber it may reach); the forgeries use session.put, which always
        # sends, so that only the router stands in their way.
        pubs = {name: s.declare_publisher(key) for name, s, key in (
            ("robot1", r1, frames_key("robot1")), ("robot2", r2, frames_key("robot2")),
            ("answer1", edge, results_key("robot1")), ("answer2", edge, results_key("robot2")),
            ("telemetry2", edge, telemetry_key("robot2")), ("cloud", cloud, CLOUD_TELEMETRY))}
        for name, sinks in (("robot1", [frames]), ("robot2", [frames]), ("answer1", [answers1, spy_answers]),
                            ("answer2", [answers2]), ("telemetry2", [telemetry]), ("cloud", [telemetry])):
            warm = f"warm-up {name}".encode()
            for sink in sinks:
                assert until_delivered(lambda name=name, warm=warm: pubs[name].put(warm), sink, warm), name

        for k in range(ROUNDS):
            r1.put(frames_key("robot2"), f"forged frame {k}".encode())  # robot1 posing as robot2
            r1.put(results_key("robot2"), f"forged answer {k}".encode())  # robot1 answering for the edge
            pubs["robot1"].put(f"robot1 {k}".encode())
            pubs["robot2"].put(f"robot2 {k}".encode())
            pubs["answer2"].put(f"answer2 {k}".encode())
            edge.put(CLOUD_TELEMETRY, f"forged cloud {k}".encode())  # the edge posing as the cloud
            pubs["telemetry2"].put(f"telemetry2 {k}".encode())
            pubs["answer1"].put(f"answer1 {k}".encode())
            pubs["cloud"].put(f"cloud {k}".encode())

        def every(prefix: str):
            return lambda ps: all(f"{prefix} {k}".encode() in ps for k in range(ROUNDS))

        assert frames.wait_for(lambda ps: every("robot1")(ps) and every("robot2")(ps)), frames.payloads
        assert answers1.wait_for(every("answer1")) and answers2.wait_for(every("answer2"))
        assert telemetry.wait_for(lambda ps: every("cloud")(ps) and every("telemetry2")(ps))
        # the edge got every robot's last frame, so the router had handled all the robots sent; what it routes
        # to them from now on comes after anything it forwarded to them before
        pubs["answer1"].put(b"barrier")
        pubs["answer2"].put(b"barrier")
        for sink in (answers1, answers2, spy_answers):
            assert sink.wait_payload(b"barrier")

    assert [p for p in frames.payloads if p.startswith(b"forged")] == []
    assert [p for p in answers2.payloads if p.startswith(b"forged")] == []
    assert spied.payloads == []
    assert [p for p in telemetry.payloads if p.startswith(b"forged")] == []
    assert len([p for p in frames.payloads if p.startswith(b"robot")]) == 2 * ROUNDS  # each once


def test_edges_of_a_fleet_see_each_other_and_a_robot_cannot_join(acl_router):
    ep = acl_router
    with (session(client(ep, "edge")) as a, session(client(ep, "edge")) as b,
          session(client(ep, "robot1")) as robot):
        frames = Sink()
        a.declare_subscriber(frames_key("*"), frames)
        ma, mb = Membership(a, "site", "edge-a"), Membership(b, "site", "edge-b")
        ma.start()
        mb.start()
        try:
            assert _wait(lambda: ma.members == mb.members == ["edge-a", "edge-b"]), (ma.members, mb.members)
            token = robot.liveliness().declare_token(fleet_key("site", "robot1-as-edge"))
            # a frame sent after the token reached edge a: the token, had it passed, came first
            assert until_delivered(lambda: robot.put(frames_key("robot1"), b"after the token"), frames,
                                   b"after the token")
            assert ma.members == ["edge-a", "edge-b"]
            token.undeclare()
            mb.stop()
            assert _wait(lambda: ma.members == ["edge-a"]), ma.members  # a leaving edge is seen leaving
        finally:
            mb.stop()
            ma.stop()


def test_a_linked_router_of_another_site_carries_the_streams_both_ways(site_files, tmp_path):
    dictionary, _ = site_files
    acl = tmp_path / "acl.json5"
    write_acl(acl, site_acl(["robot1"], routers=["site-b"]))
    users_a = tmp_path / "users-a.txt"
    users_a.write_text(dictionary.read_text() + "site-b:pw-site-b\n")
    a, b = tcp_endpoint(), tcp_endpoint()
    router_b = ZenohSettings("router", listen=(b,), connect=(a,), user="site-b", password=SecretStr("pw-site-b"),
                             auth_dictionary=dictionary)
    with (session(ZenohSettings("router", listen=(a,), auth_dictionary=users_a, acl=acl)),
          session(router_b), session(client(b, "edge")) as edge, session(client(a, "robot1")) as robot):
        frames, answers = Sink(), Sink()
        edge.declare_subscriber(frames_key("*"), frames)
        robot.declare_subscriber(results_key("robot1"), answers)
        to_edge, to_robot = robot.declare_publisher(frames_key("robot1")), edge.declare_publisher(results_key("robot1"))
        assert until_delivered(lambda: to_edge.put(b"frame"), frames, b"frame")
        assert until_delivered(lambda: to_robot.put(b"answer"), answers, b"answer")
        robot.put(frames_key("robot2"), b"forged")  # router A's rules still hold for its robots
        to_edge.put(b"after")
        assert frames.wait_payload(b"after") and b"forged" not in frames.payloads


# (c) TLS


@needs_openssl
def test_tls_carries_the_stream_and_refuses_plain_tcp_and_a_foreign_ca(certs, foreign):
    ep = tls_endpoint()
    port = ep.rsplit(":", 1)[1]
    with session(ZenohSettings("router", listen=(ep,), tls_cert=certs.router_cert, tls_key=certs.router_key)):
        frames = Sink()
        with (session(ZenohSettings("client", connect=(ep,), tls_root_ca=certs.ca)) as edge,
              session(ZenohSettings("client", connect=(f"tls/127.0.0.1:{port}",), tls_root_ca=certs.ca)) as robot):
            edge.declare_subscriber(frames_key("*"), frames)
            assert until_delivered(lambda: robot.put(frames_key("robot1"), b"over tls"), frames, b"over tls")
        assert refused(ZenohSettings("client", connect=(f"tcp/127.0.0.1:{port}",)))
        assert refused(ZenohSettings("client", connect=(ep,), tls_root_ca=foreign.ca))


@needs_openssl
def test_mutual_tls_takes_only_certificates_of_the_sites_ca(certs, foreign):
    ep = tls_endpoint()
    router = ZenohSettings("router", listen=(ep,), tls_cert=certs.router_cert, tls_key=certs.router_key,
                           tls_root_ca=certs.ca, tls_mtls=True)

    def mtls(who: SiteCerts, name: str) -> ZenohSettings:
        return ZenohSettings("client", connect=(ep,), tls_root_ca=certs.ca, tls_mtls=True,
                             tls_cert=who.client_cert(name), tls_key=who.client_key(name))

    with session(router):
        frames = Sink()
        with session(mtls(certs, "edge")) as edge, session(mtls(certs, "robot1")) as robot:
            edge.declare_subscriber(frames_key("*"), frames)
            assert until_delivered(lambda: robot.put(frames_key("robot1"), b"mtls"), frames, b"mtls")
        assert refused(ZenohSettings("client", connect=(ep,), tls_root_ca=certs.ca))  # no certificate
        assert refused(mtls(foreign, "robot1"))  # a certificate another CA signed


@needs_openssl
def test_rules_can_name_the_certificates_of_mutual_tls_instead_of_users(certs, tmp_path):
    acl = tmp_path / "acl-by-cert.json5"
    write_acl(acl, site_acl(["robot1", "robot2"], match="cert"))
    ep = tls_endpoint()

    def mtls(name: str) -> ZenohSettings:
        return ZenohSettings("client", connect=(ep,), tls_root_ca=certs.ca, tls_mtls=True,
                             tls_cert=certs.client_cert(name), tls_key=certs.client_key(name))

    with (session(ZenohSettings("router", listen=(ep,), tls_cert=certs.router_cert, tls_key=certs.router_key,
                                tls_root_ca=certs.ca, tls_mtls=True, acl=acl)),
          session(mtls("edge")) as edge, session(mtls("robot1")) as robot):
        frames = Sink()
        edge.declare_subscriber(frames_key("*"), frames)
        pub = robot.declare_publisher(frames_key("robot1"))
        assert until_delivered(lambda: pub.put(b"frame"), frames, b"frame")
        robot.put(frames_key("robot2"), b"forged")
        pub.put(b"after")
        assert frames.wait_payload(b"after") and b"forged" not in frames.payloads


# the command lines


@needs_openssl
def test_the_router_command_line_runs_a_secured_site(certs, site_files, tmp_path):
    dictionary, acl = site_files
    ep = tls_endpoint()
    proc = subprocess.Popen([sys.executable, "-m", "serving.router", "--listen", ep, "--tls-cert",
                             str(certs.router_cert), "--tls-key", str(certs.router_key), "--auth-dictionary",
                             str(dictionary), "--acl", str(acl)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()  # printed once the router listens
        assert f"listening on {ep}; TLS, users of {dictionary}, access control {acl}" in line, line
        assert not any(p in line for p in PASSWORDS.values())
        tls = {"tls_root_ca": certs.ca}
        assert refused(client(ep, "robot1", password="wrong", **tls))
        frames, answers = Sink(), Sink()
        with session(client(ep, "edge", **tls)) as edge, session(client(ep, "robot1", **tls)) as robot:
            edge.declare_subscriber(frames_key("*"), frames)
            robot.declare_subscriber(results_key("robot1"), answers)
            assert until_delivered(lambda: robot.put(frames_key("robot1"), b"frame"), frames, b"frame")
            assert until_delivered(lambda: edge.put(results_key("robot1"), b"answer"), answers, b"answer")
    finally:
        proc.terminate()
        out, err = proc.communicate(timeout=20)
    assert proc.returncode == 0, err
    assert not any(p in out + err for p in PASSWORDS.values())


@needs_openssl
def test_the_router_runs_make_certs_site_as_compose_runs_it(tmp_path):
    """zenohd's command line of docker-compose.yml (``-c`` the access control, the users' dictionary by
    ``--cfg``) over the files of ``make certs``: only the site's users connect, each with its password file,
    and robot2 can put neither robot1's frames nor read robot1's answers."""
    from serving.certs import make_certs
    from serving.zenoh_util import read_password_file

    site = make_certs(tmp_path, robots=["robot1", "robot2"])
    ep = tls_endpoint()
    proc = subprocess.Popen([sys.executable, "-m", "serving.router", "-c", str(site.zenoh_acl), "--listen", ep,
                             "--no-multicast-scouting",
                             "--cfg", f'transport/link/tls/listen_certificate:"{site.router_cert}"',
                             "--cfg", f'transport/link/tls/listen_private_key:"{site.router_key}"',
                             "--cfg", f'transport/auth/usrpwd/dictionary_file:"{site.zenoh_users}"'],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    def user(name: str) -> ZenohSettings:
        return ZenohSettings("client", connect=(ep,), tls_root_ca=site.ca, user=name,
                             password=read_password_file(site.zenoh_password(name)))

    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        assert f"users of {site.zenoh_users}, access control {site.zenoh_acl}" in line, line
        assert refused(ZenohSettings("client", connect=(ep,), tls_root_ca=site.ca))
        assert refused(ZenohSettings("client", connect=(ep,), tls_root_ca=site.ca, user="robot1",
                                     password=read_password_file(site.zenoh_password("robot2"))))
        frames, answers1, answers2 = Sink(), Sink(), Sink()
        with session(user("edge")) as edge, session(user("robot1")) as robot1, session(user("robot2")) as robot2:
            edge.declare_subscriber(frames_key("*"), frames)
            robot1.declare_subscriber(results_key("robot1"), answers1)
            robot2.declare_subscriber(results_key("robot1"), answers2)  # another robot's answers: not granted
            pub1 = robot1.declare_publisher(frames_key("robot1"))
            assert until_delivered(lambda: pub1.put(b"frame"), frames, b"frame")
            robot2.put(frames_key("robot1"), b"forged")
            pub1.put(b"after")
            assert frames.wait_payload(b"after") and b"forged" not in frames.payloads
            assert until_delivered(lambda: edge.put(results_key("robot1"), b"answer"), answers1, b"answer")
            edge.put(results_key("robot1"), b"barrier")
            assert answers1.wait_payload(b"barrier") and not answers2.payloads
            pub1.undeclare()
    finally:
        proc.terminate()
        out, err = proc.communicate(timeout=20)
    assert proc.returncode == 0, err
    passwords = [line.partition(":")[2] for line in site.zenoh_users.read_text().splitlines()]
    assert len(passwords) == 4 and not any(pw in out + err for pw in passwords)


def test_the_router_command_line_names_the_flag_of_a_bad_setting(tmp_path, capsys):
    ep = tcp_endpoint()
    assert router_main(["--listen", ep, "--acl", str(tmp_path / "missing.json5")]) == 2
    assert f"--acl: no file at {tmp_path / 'missing.json5'}" in capsys.readouterr().err
    bad = tmp_path / "users.txt"
    bad.write_text("edge:pw-edge\nrobot1 pw-robot1-secret\n")
    assert router_main(["--listen", ep, "--auth-dictionary", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "--auth-dictionary: non-empty line 2" in err and "secret" not in err
    assert router_main(["--listen", tls_endpoint()]) == 2
    assert "--tls-cert: a tls/ listen endpoint needs" in capsys.readouterr().err
    broken = tmp_path / "acl.json5"
    broken.write_text('{access_control: {enabled: true, rules: [{id: "r", messages: ["publish"], flows: ["ingress"], '
                      'permission: "allow", key_exprs: ["a"]}]}}')
    assert router_main(["--listen", ep, "--acl", str(broken)]) == 2
    assert "--acl: " in (err := capsys.readouterr().err) and "publish" in err
    assert router_main(["--listen", ep, "-c", str(tmp_path / "none.json5")]) == 2
    assert f"--config: no file at {tmp_path / 'none.json5'}" in capsys.readouterr().err
    plain = tmp_path / "zenoh_acl"  # a secret mounted without its extension
    plain.write_text(broken.read_text())
    assert router_main(["--listen", ep, "-c", str(plain)]) == 2
    assert "--config: " in (err := capsys.readouterr().err) and "extension" in err
    assert router_main(["--listen", ep, "-c", str(broken)]) == 2  # zenoh's schema check names the rule's fault
    assert "--config: " in (err := capsys.readouterr().err) and "publish" in err


def test_the_robot_reads_its_password_from_a_file_or_the_environment(tmp_path, capsys, monkeypatch):
    ep = tcp_endpoint()
    base = ["--mode", "client", "--connect", ep, "--user", "robot1", "--frames", "1"]
    assert robot_main([*base, "--password-file", str(tmp_path / "nope")]) == 2
    assert f"--password-file (or {PASSWORD_ENV}): no file at" in capsys.readouterr().err
    monkeypatch.delenv(PASSWORD_ENV, raising=False)
    assert robot_main(base) == 2  # --user without a password
    assert "--password-file (or EDGECLOUD_ZENOH_PASSWORD): user and password go together" in capsys.readouterr().err
    assert robot_main(["--connect", tls_endpoint(), "--frames", "1"]) == 2
    assert "--tls-root-ca: a tls/ connect endpoint needs the CA" in capsys.readouterr().err
    assert robot_main(["--connect", ep, "--user", "robot1", "--frames", "1"]) == 2  # a peer, with credentials
    assert "--mode: peer with TLS, authentication or access control" in capsys.readouterr().err
    # no router listens at ep: with the password from the environment the session is tried and fails clearly
    monkeypatch.setenv(PASSWORD_ENV, PASSWORDS["robot1"])
    assert robot_main(base) == 1
    err = capsys.readouterr().err
    assert "cannot open the zenoh session" in err and PASSWORDS["robot1"] not in err
