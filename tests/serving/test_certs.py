"""``make certs`` (``serving.certs``): a CA, the router's, the clients' and the HTTPS servers' certificates, made
once."""

from __future__ import annotations

import shutil
import stat
import subprocess

import pytest

from serving.certs import ROUTER_SANS, SERVER_SANS, main, make_certs

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl is not installed")


def _openssl(*args: str) -> str:
    return subprocess.run(["openssl", *args], capture_output=True, text=True, check=True).stdout


def test_the_certificates_carry_the_names_and_uses_and_the_keys_are_private(tmp_path):
    certs = make_certs(tmp_path, clients=["edge", "robot1"], servers=["cloud"], server_names=["cloud.site-a"])
    assert set(certs.made) == {"ca.pem", "router.pem", "edge.pem", "robot1.pem", "cloud-https.pem"}
    for cert in (certs.router_cert, certs.client_cert("edge"), certs.client_cert("robot1"), certs.server_cert("cloud")):
        _openssl("verify", "-CAfile", str(certs.ca), str(cert))  # check=True: signed by the CA
    router = _openssl("x509", "-in", str(certs.router_cert), "-noout", "-text")
    for name in ROUTER_SANS:
        assert (f"IP Address:{name}" if name[0].isdigit() else f"DNS:{name}") in router
    assert "TLS Web Server Authentication" in router and "CA:FALSE" in router
    robot = _openssl("x509", "-in", str(certs.client_cert("robot1")), "-noout", "-subject", "-ext", "extendedKeyUsage")
    assert "CN = robot1" in robot and "TLS Web Client Authentication" in robot
    https = _openssl("x509", "-in", str(certs.server_cert("cloud")), "-noout", "-text")
    for name in ("cloud", *SERVER_SANS, "cloud.site-a"):
        assert (f"IP Address:{name}" if name[0].isdigit() else f"DNS:{name}") in https
    assert "DNS:zenoh" not in https  # a server certificate names its own service only
    assert "TLS Web Server Authentication" in https and "TLS Web Client Authentication" not in https
    assert "CA:TRUE" in _openssl("x509", "-in", str(certs.ca), "-noout", "-ext", "basicConstraints")
    for key in tmp_path.glob("*.key"):
        assert stat.S_IMODE(key.stat().st_mode) == 0o600, key


def test_it_is_idempotent_and_remakes_only_what_is_missing_or_wrong(tmp_path):
    first = make_certs(tmp_path, clients=["edge"], servers=())
    ca = first.ca.read_bytes()
    router = first.router_cert.read_bytes()
    assert make_certs(tmp_path, clients=["edge"], servers=()).made == ()
    assert make_certs(tmp_path, clients=["edge", "robot2"], servers=()).made == ("robot2.pem",)
    first.client_key("edge").unlink()
    assert make_certs(tmp_path, clients=["edge"], servers=()).made == ("edge.pem",)  # a new key: a new certificate
    assert make_certs(tmp_path, clients=["edge"], servers=["edge"]).made == ("edge-https.pem",)
    assert make_certs(tmp_path, clients=["edge"], servers=["edge"], server_names=["10.0.0.3"]).made == (
        "edge-https.pem",)  # another name, so a new certificate
    assert make_certs(tmp_path, clients=["edge"], servers=(),
                      router_names=(*ROUTER_SANS, "zenoh.site-a")).made == ("router.pem",)
    assert first.ca.read_bytes() == ca and first.router_cert.read_bytes() != router


def test_the_command(tmp_path, capsys):
    assert main(["--out", str(tmp_path), "--client", "robot1", "--san", "10.0.0.2"]) == 0
    assert "made ca.pem, router.pem, robot1.pem, edge-https.pem, cloud-https.pem" in capsys.readouterr().out
    assert "IP Address:10.0.0.2" in _openssl("x509", "-in", str(tmp_path / "router.pem"), "-noout", "-ext",
                                             "subjectAltName")
    assert main(["--out", str(tmp_path), "--client", "robot1", "--san", "10.0.0.2"]) == 0
    assert "every certificate still valid" in capsys.readouterr().out
    assert main(["--out", str(tmp_path), "--client", "ca"]) == 1
    assert "must be a plain word" in capsys.readouterr().err
    assert main(["--out", str(tmp_path), "--client", "robot1", "--server", "edge-https"]) == 1
    assert "server name 'edge-https'" in capsys.readouterr().err


def test_group_readable_opens_the_leaf_keys_to_the_group_only_and_can_be_taken_back(tmp_path):
    assert main(["--out", str(tmp_path), "--group-readable"]) == 0
    modes = {k.name: stat.S_IMODE(k.stat().st_mode) for k in tmp_path.glob("*.key")}
    assert modes.pop("ca.key") == 0o600 and set(modes.values()) == {0o640}, modes
    assert main(["--out", str(tmp_path)]) == 0  # kept certificates, keys private again
    assert {stat.S_IMODE(k.stat().st_mode) for k in tmp_path.glob("*.key")} == {0o600}


def test_robot_tokens_are_made_once_per_robot_and_read_by_the_edge(tmp_path, capsys):
    from serving.auth import read_token_file

    assert main(["--out", str(tmp_path), "--robot", "robot1", "--robot", "robot2"]) == 0
    assert "new robot tokens for robot1, robot2 in robot-tokens.txt" in capsys.readouterr().out
    first = read_token_file(tmp_path / "robot-tokens.txt")
    assert set(first) == {"robot1", "robot2"} and first["robot1"] != first["robot2"]
    assert len(first["robot1"].get_secret_value()) >= 40
    assert main(["--out", str(tmp_path), "--robot", "robot1", "--robot", "robot3"]) == 0
    again = read_token_file(tmp_path / "robot-tokens.txt")
    assert set(again) == {"robot1", "robot2", "robot3"} and again["robot1"] == first["robot1"]
    assert stat.S_IMODE((tmp_path / "robot-tokens.txt").stat().st_mode) == 0o600
    assert main(["--out", str(tmp_path), "--robot", "a:b"]) == 1 and "colon" in capsys.readouterr().err


def test_zenoh_users_get_a_password_once_and_the_access_control_covers_every_robot(tmp_path):
    from serving.certs import SERVICE_USERS
    from serving.zenoh_util import load_acl, read_password_file

    site = make_certs(tmp_path, clients=[], servers=(), robots=["robot1"], group_readable=True)
    users = dict(line.split(":", 1) for line in site.zenoh_users.read_text().splitlines())
    assert set(users) == {*SERVICE_USERS, "robot1"} and len(set(users.values())) == 3
    for name, pw in users.items():
        assert read_password_file(site.zenoh_password(name)).get_secret_value() == pw
        assert stat.S_IMODE(site.zenoh_password(name).stat().st_mode) == 0o640
    assert stat.S_IMODE(site.zenoh_users.stat().st_mode) == 0o640
    acl = load_acl(site.zenoh_acl)  # zenoh's own schema check
    assert [s["usernames"] for s in acl["subjects"]][:1] == [["robot1"]]
    again = make_certs(tmp_path, clients=[], servers=(), robots=["robot2"])  # a robot more; the others keep theirs
    after = dict(line.split(":", 1) for line in again.zenoh_users.read_text().splitlines())
    assert {k: after[k] for k in users} == users and set(after) == {*users, "robot2"}
    assert stat.S_IMODE(site.zenoh_users.stat().st_mode) == 0o600
    subjects = [s["usernames"] for s in load_acl(again.zenoh_acl)["subjects"]]
    assert ["robot1"] in subjects and ["robot2"] in subjects
    with pytest.raises(ValueError, match="must not hold a colon nor be one of edge, cloud"):
        make_certs(tmp_path, clients=[], servers=(), robots=["edge"])
