"""The frame header carried as a Zenoh attachment, and the settings of a session (its links' security)."""

from __future__ import annotations

import json

import pytest
from pydantic import SecretStr, ValidationError

from serving.zenoh_util import (
    PASSWORD_ENV,
    FrameHeader,
    ZenohSettingError,
    ZenohSettings,
    add_security_args,
    fleet_key,
    frames_key,
    load_acl,
    make_config,
    results_key,
    robot_from_key,
    security_from_args,
    setting_flag,
)


def test_the_header_round_trips_with_and_without_overrides():
    h = FrameHeader(3, 1700000000.25)
    assert FrameHeader.decode(h.encode()) == h
    assert json.loads(h.encode()) == {"frame_id": 3, "capture_ts": 1700000000.25}  # no nulls on the wire
    o = FrameHeader(4, 1.5, policy="selector", estimator="dnn_bound", lam=0.01)
    assert FrameHeader.decode(o.encode()) == o


@pytest.mark.parametrize("raw", [b"", b"not json", b"[]", b'{"frame_id": "x", "capture_ts": 1}',
                                 b'{"capture_ts": 1}', b'{"frame_id": 1, "capture_ts": 1, "policy": 5}',
                                 b'{"frame_id": 1, "capture_ts": 1, "lam": "big"}'])
def test_a_malformed_header_decodes_to_none(raw):
    assert FrameHeader.decode(raw) is None


def test_keys():
    assert frames_key("r1") == "edgecloud/r1/frames" and results_key("r1") == "edgecloud/r1/results"
    assert robot_from_key("edgecloud/r1/frames") == "r1"
    assert fleet_key("site") == "edgecloud/fleet/site/*" and fleet_key("site", "e1") == "edgecloud/fleet/site/e1"
    with pytest.raises(ValueError):
        robot_from_key("other/r1/frames")


# the links' security: ZenohSettings' checks and the config it makes


@pytest.fixture
def pem(tmp_path):
    """Files that look like a CA, a certificate and a key (the checks read PEM headers, not the crypto)."""
    cert = "-----BEGIN CERTIFICATE-----\nMIIB\n-----END CERTIFICATE-----\n"
    files = {"ca": tmp_path / "ca.pem", "cert": tmp_path / "me.pem", "key": tmp_path / "me.key"}
    files["ca"].write_text(cert)
    files["cert"].write_text(cert)
    files["key"].write_text("-----BEGIN PRIVATE KEY-----\nMIGH\n-----END PRIVATE KEY-----\n")
    return files


TLS_CONNECT = ("tls/localhost:7447",)


@pytest.mark.parametrize("kwargs, setting, words", [
    ({"mode": "client", "connect": TLS_CONNECT}, "tls_root_ca", "a tls/ connect endpoint needs the CA"),
    ({"mode": "router", "listen": TLS_CONNECT}, "tls_cert", "a tls/ listen endpoint needs"),
    ({"mode": "client", "connect": ("tcp/127.0.0.1:7447",), "tls_root_ca": "ca"}, "tls_root_ca",
     "no connect or listen endpoint is tls/"),
    ({"mode": "client", "connect": TLS_CONNECT, "tls_root_ca": "ca", "tls_mtls": True}, "tls_cert",
     "mutual TLS (tls_mtls) needs this side's certificate"),
    ({"mode": "router", "listen": TLS_CONNECT, "tls_cert": "cert", "tls_key": "key", "tls_mtls": True},
     "tls_root_ca", "mutual TLS (tls_mtls) needs the CA"),
    ({"mode": "router", "listen": TLS_CONNECT, "tls_cert": "cert"}, "tls_key", "tls_cert and tls_key go together"),
    ({"mode": "client", "connect": TLS_CONNECT, "tls_root_ca": "ca", "tls_cert": "cert", "tls_key": "key"},
     "tls_cert", "serves only mutual TLS"),
    ({"mode": "peer", "connect": ("tcp/127.0.0.1:7447",), "user": "robot1", "password": "pw"}, "mode",
     "peers open links to one another"),
    ({"mode": "client", "user": "robot1"}, "password", "user and password go together"),
    ({"mode": "client", "password": "pw"}, "user", "user and password go together"),
    ({"mode": "client", "user": "ro:bot", "password": "pw"}, "user", "without ':'"),
    ({"mode": "client", "user": "robot1", "password": ""}, "password", "must not be empty"),
    ({"mode": "client", "acl": "ca"}, "acl", "is for a router"),
    ({"mode": "client", "auth_dictionary": "ca"}, "auth_dictionary", "is for a router"),
    ({"mode": "router", "user": "site-b", "password": "pw"}, "auth_dictionary", "refuses every link made to it"),
    ({"mode": "mesh"}, "mode", "must be peer, client or router"),
])
def test_settings_that_cannot_work_name_their_field(pem, kwargs, setting, words):
    kw = {k: (pem[v] if k in ("tls_root_ca", "tls_cert", "tls_key", "acl", "auth_dictionary") else v)
          for k, v in kwargs.items()}
    if "password" in kw:
        kw["password"] = SecretStr(kw["password"])
    with pytest.raises(ZenohSettingError) as e:
        ZenohSettings(**kw)
    assert e.value.setting == setting and words in str(e.value), str(e.value)
    assert str(e.value).startswith(f"{setting}: ")


def test_files_are_checked_without_showing_what_they_hold(tmp_path, pem):
    with pytest.raises(ZenohSettingError, match=f"tls_root_ca: no file at {tmp_path / 'nope.pem'}"):
        ZenohSettings("client", TLS_CONNECT, tls_root_ca=tmp_path / "nope.pem")
    with pytest.raises(ZenohSettingError, match="is not a file"):
        ZenohSettings("client", TLS_CONNECT, tls_root_ca=tmp_path)
    with pytest.raises(ZenohSettingError, match="tls_root_ca: .* is not PEM with BEGIN CERTIFICATE"):
        ZenohSettings("client", TLS_CONNECT, tls_root_ca=pem["key"])
    with pytest.raises(ZenohSettingError, match="tls_key: .* is not PEM with PRIVATE KEY"):
        ZenohSettings("router", listen=TLS_CONNECT, tls_cert=pem["cert"], tls_key=pem["cert"])
    users = tmp_path / "users.txt"
    users.write_text("edge:pw-edge\n\nrobot1=hunter2\n")
    with pytest.raises(ZenohSettingError) as e:
        ZenohSettings("router", auth_dictionary=users)
    assert str(e.value) == f"auth_dictionary: non-empty line 2 of {users} is not user:password"
    users.write_text("\n")
    with pytest.raises(ZenohSettingError, match="has no user:password line"):
        ZenohSettings("router", auth_dictionary=users)


def test_the_password_shows_in_no_repr():
    s = ZenohSettings("client", ("tcp/127.0.0.1:7447",), user="robot1", password=SecretStr("hunter2"))
    assert "hunter2" not in repr(s) and "password=SecretStr('**********')" in repr(s)
    raw = ZenohSettings("client", ("tcp/127.0.0.1:7447",), user="robot1", password="hunter2")  # type: ignore[arg-type]
    assert isinstance(raw.password, SecretStr) and "hunter2" not in repr(raw) and raw == s


def test_make_config_sets_zenohs_own_keys(pem, tmp_path):
    users = tmp_path / "users.txt"
    users.write_text("robot1:pw1\n")
    acl = tmp_path / "acl.json5"
    acl.write_text("// a comment, as JSON5 allows\n{access_control: {enabled: true, default_permission: 'deny', "
                   "rules: [{id: 'r', messages: ['put'], flows: ['ingress'], permission: 'allow', key_exprs: ['a/b']}],"
                   " subjects: [{id: 's', usernames: ['robot1']}], policies: [{rules: ['r'], subjects: ['s']}]}}\n")
    router = make_config(ZenohSettings("router", listen=TLS_CONNECT, connect=("tls/site-b:7447",),
                                       tls_root_ca=pem["ca"], tls_cert=pem["cert"], tls_key=pem["key"],
                                       tls_mtls=True, user="site-a", password=SecretStr("pw-a"),
                                       auth_dictionary=users, acl=acl))
    tls = json.loads(router.get_json("transport/link/tls"))
    assert (tls["root_ca_certificate"], tls["listen_certificate"], tls["listen_private_key"]) == (
        str(pem["ca"]), str(pem["cert"]), str(pem["key"]))
    assert (tls["connect_certificate"], tls["connect_private_key"]) == (str(pem["cert"]), str(pem["key"]))
    assert tls["enable_mtls"] is True and tls["verify_name_on_connect"] is True
    usrpwd = json.loads(router.get_json("transport/auth/usrpwd"))
    assert usrpwd == {"user": "site-a", "password": "pw-a", "dictionary_file": str(users)}
    block = json.loads(router.get_json("access_control"))
    assert block["enabled"] and block["rules"][0]["key_exprs"] == ["a/b"]
    assert json.loads(router.get_json("mode")) == "router"
    plain = make_config(ZenohSettings("client", ("tcp/127.0.0.1:7447",)))
    assert json.loads(plain.get_json("transport/auth/usrpwd/user")) is None
    assert json.loads(plain.get_json("access_control/enabled")) is False


@pytest.mark.parametrize("text, words", [
    ("{access_control: {enabled: false}}", "no access_control block with enabled: true"),
    ("{mode: 'router'}", "no access_control block with enabled: true"),
    ("{access_control: {enabled: true, rules: [{id: 'r', messages: ['publish'], flows: ['ingress'], "
     "permission: 'allow', key_exprs: ['a']}]}}", "unknown variant `publish`"),
    ("{access_control: ", "is not a valid zenoh access_control block"),
])
def test_an_acl_file_is_checked_against_zenohs_schema(tmp_path, text, words):
    acl = tmp_path / "acl.json5"
    acl.write_text(text)
    with pytest.raises(ZenohSettingError, match="acl: ") as e:
        load_acl(acl)
    assert words in str(e.value)


def test_service_settings_name_the_environment_variable(monkeypatch, tmp_path, pem):
    from edge_client.settings import EdgeSettings

    monkeypatch.setenv("EDGECLOUD_EDGE_CLOUD_TOKEN", "t-0123")
    monkeypatch.setenv("EDGECLOUD_EDGE_ZENOH_MODE", "client")
    monkeypatch.setenv("EDGECLOUD_EDGE_ZENOH_CONNECT", '["tls/zenoh:7447"]')
    monkeypatch.setenv("EDGECLOUD_EDGE_ZENOH_USER", "edge")
    monkeypatch.setenv("EDGECLOUD_EDGE_ZENOH_PASSWORD", "pw-edge-secret")
    EdgeSettings()  # zenoh off: its settings are not checked
    monkeypatch.setenv("EDGECLOUD_EDGE_ZENOH_ENABLED", "true")
    with pytest.raises(ValidationError) as e:
        EdgeSettings()
    assert "zenoh_tls_root_ca (EDGECLOUD_EDGE_ZENOH_TLS_ROOT_CA): a tls/ connect endpoint needs the CA" in str(e.value)
    assert "pw-edge-secret" not in str(e.value)
    monkeypatch.setenv("EDGECLOUD_EDGE_ZENOH_TLS_ROOT_CA", str(pem["ca"]))
    s = EdgeSettings()
    assert s.zenoh == ZenohSettings("client", ("tls/zenoh:7447",), tls_root_ca=pem["ca"], user="edge",
                                    password=SecretStr("pw-edge-secret"))
    assert "pw-edge-secret" not in repr(s) and "pw-edge-secret" not in repr(s.zenoh)
    monkeypatch.setenv("EDGECLOUD_EDGE_PORT", "0")  # any invalid setting: its message holds no input value
    with pytest.raises(ValidationError) as e:
        EdgeSettings()
    assert "pw-edge-secret" not in str(e.value) and "t-0123" not in str(e.value)


def test_cli_flags_read_the_password_from_a_file_or_the_environment(tmp_path):
    import argparse

    p = argparse.ArgumentParser()
    add_security_args(p, router=True)
    pw = tmp_path / "pw"
    pw.write_text("hunter2\n")
    kw = security_from_args(p.parse_args(["--user", "robot1", "--password-file", str(pw)]), {})
    assert kw["user"] == "robot1" and kw["password"].get_secret_value() == "hunter2"
    kw = security_from_args(p.parse_args(["--user", "robot1"]), {PASSWORD_ENV: "from-env"})
    assert kw["password"].get_secret_value() == "from-env"
    assert security_from_args(p.parse_args([]), {PASSWORD_ENV: "from-env"})["password"] is None  # no --user
    pw.write_text("two\nlines\n")
    with pytest.raises(ZenohSettingError, match="password: .* on one line"):
        security_from_args(p.parse_args(["--user", "robot1", "--password-file", str(pw)]), {})
    assert setting_flag("tls_root_ca") == "--tls-root-ca" and setting_flag("password").startswith("--password-file")
