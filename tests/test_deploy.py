"""What can be checked of the Docker deployment without a Docker engine."""

from __future__ import annotations

import importlib
import json
import re
import tomllib
from pathlib import Path

import pytest
import yaml

from cloud_server.settings import CloudSettings
from edge_client.robot import build_parser as robot_parser
from edge_client.settings import EdgeSettings
from serving.auth import read_token_file

ROOT = Path(__file__).resolve().parents[1]
COMPOSE = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
DOCKERFILE = (ROOT / "deploy" / "Dockerfile").read_text()
SCRIPTS = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
SETTINGS = {"cloud": (CloudSettings, "EDGECLOUD_CLOUD_"), "edge": (EdgeSettings, "EDGECLOUD_EDGE_")}


def test_services_and_profiles():
    services = COMPOSE["services"]
    assert {"zenoh", "cloud", "edge", "robot", "loadtest"} <= set(services)
    assert services["robot"]["profiles"] == ["robot"] and services["loadtest"]["profiles"] == ["loadtest"]
    assert services["loadtest"]["depends_on"]["edge"]["condition"] == "service_healthy"
    assert services["edge"]["depends_on"]["cloud"]["condition"] == "service_healthy"
    assert services["robot"]["depends_on"]["edge"]["condition"] == "service_healthy"
    assert services["cloud-ray"]["profiles"] == ["ray"]


def test_the_ray_profile_runs_the_cloud_on_ray_serve_with_the_plain_clouds_settings(monkeypatch):
    from cloud_server.__main__ import main

    svc, plain = COMPOSE["services"]["cloud-ray"], COMPOSE["services"]["cloud"]
    assert svc["build"]["target"] == "cloud-ray" and svc["image"].endswith("-cloud-ray:${EDGECLOUD_IMAGE_TAG:-latest}")
    assert svc["environment"]["EDGECLOUD_CLOUD_TOKEN"] == plain["environment"]["EDGECLOUD_CLOUD_TOKEN"]
    assert svc["healthcheck"]["test"] == plain["healthcheck"]["test"]  # the same port inside the container
    assert svc["ports"] == ["8002:8001"] and "shm_size" in svc
    argv = [re.sub(r"\$\{\w+:-(.*)\}", r"\1", word) for word in svc["command"]]
    assert argv[:5] == ["edgecloud-cloud", "--engine", "ray", "--replicas", "2"]
    # the command line parses (--help exits 0 after parsing the rest), and every variable is a settings field
    with pytest.raises(SystemExit) as exc:
        main([*argv[1:], "--help"])
    assert exc.value.code == 0
    for key in svc["environment"]:
        assert key[len("EDGECLOUD_CLOUD_"):].lower() in CloudSettings.model_fields, key
    edge_url = COMPOSE["services"]["edge"]["environment"]["EDGECLOUD_EDGE_CLOUD_URL"]
    assert edge_url == "${EDGECLOUD_EDGE_CLOUD_URL:-https://cloud:8001}"  # set it to https://cloud-ray:8001
    assert svc["environment"]["EDGECLOUD_CLOUD_TLS_CERT"] == plain["environment"]["EDGECLOUD_CLOUD_TLS_CERT"]


@pytest.mark.parametrize("name", ["cloud", "edge"])
def test_environment_names_are_settings_fields(name):
    cls, prefix = SETTINGS[name]
    env = COMPOSE["services"][name]["environment"]
    for key in env:
        assert key.startswith(prefix), key
        assert key[len(prefix):].lower() in cls.model_fields, f"{key} is not a {cls.__name__} field"


@pytest.mark.parametrize("name", ["cloud", "edge"])
def test_healthcheck_and_published_port_match_the_settings(name):
    """The healthcheck reads the service's own settings (port, TLS), in compose and in the image."""
    _, prefix = SETTINGS[name]
    svc = COMPOSE["services"][name]
    port = svc["environment"][f"{prefix}PORT"]
    assert svc["healthcheck"]["test"] == ["CMD", "python", "-m", "serving.healthcheck", "--service", name]
    assert f"{port}:{port}" in svc["ports"]
    assert f'"serving.healthcheck", "--service", "{name}"' in DOCKERFILE
    assert f"EDGECLOUD_{name.upper()}_PORT={port}" in DOCKERFILE


@pytest.mark.parametrize("name", ["cloud", "edge"])
def test_the_admin_surface_is_published_on_the_hosts_loopback_only(name):
    _, prefix = SETTINGS[name]
    env, ports = COMPOSE["services"][name]["environment"], COMPOSE["services"][name]["ports"]
    admin = env[f"{prefix}ADMIN_PORT"]
    assert f"127.0.0.1:{admin}:{admin}" in ports and not any(p.endswith(f":{admin}") and p.count(":") == 1
                                                              for p in ports)


def test_the_cloud_token_is_required_and_shared():
    token = COMPOSE["services"]["cloud"]["environment"]["EDGECLOUD_CLOUD_TOKEN"]
    assert re.fullmatch(r"\$\{EDGECLOUD_CLOUD_TOKEN:\?.+\}", token)
    assert COMPOSE["services"]["edge"]["environment"]["EDGECLOUD_EDGE_CLOUD_TOKEN"] == token


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    """What ``make certs`` makes, and the compose secrets mapped to its files (/run/secrets/NAME -> file)."""
    from serving.certs import make_certs

    certs = make_certs(tmp_path_factory.mktemp("certs"), group_readable=True)
    secrets = {}
    for name, spec in COMPOSE["secrets"].items():
        m = re.fullmatch(r"\$\{EDGECLOUD_CERTS:-\./certs\}/(.+)", spec["file"])
        assert m, spec
        secrets[f"/run/secrets/{name}"] = certs.folder / m.group(1)
    return certs, secrets


def test_every_secret_is_a_file_of_make_certs_and_services_get_only_their_own(site):
    certs, secrets = site
    for path in secrets.values():
        assert path.is_file(), f"make certs does not make {path.name}"
    assert "ca.key" not in {p.name for p in secrets.values()}  # the CA's key never leaves the host
    services = COMPOSE["services"]

    def mounted(svc: dict) -> dict[str, str]:  # the path under /run/secrets -> the secret
        return {s: s for s in svc.get("secrets", []) if isinstance(s, str)} | {
            s["target"]: s["source"] for s in svc.get("secrets", []) if isinstance(s, dict)}

    for name, svc in services.items():
        used = set(re.findall(r"/run/secrets/([\w.]+)", json.dumps(svc)))
        assert used <= set(mounted(svc)), (name, used)  # every path it names is mounted
        assert set(mounted(svc)) <= used, (name, svc.get("secrets"))  # and nothing else
        if svc.get("secrets"):
            assert svc["group_add"] == [COMPOSE["services"]["cloud"]["group_add"][0]]
    keys = {n: {s for s in mounted(svc).values() if s.endswith("_key")} for n, svc in services.items()}
    assert keys["cloud"] == {"cloud_key"} and keys["edge"] == {"edge_key"} and keys["zenoh"] == {"router_key"}
    assert not keys["robot"] and not keys["loadtest"]
    assert re.fullmatch(r"\$\{EDGECLOUD_GID:\?.+\}", services["edge"]["group_add"][0])


@pytest.mark.parametrize("name", ["cloud", "edge"])
def test_the_environment_parses_as_the_container_would(name, monkeypatch, site):
    _, secrets = site
    cls, prefix = SETTINGS[name]
    for key, value in COMPOSE["services"][name]["environment"].items():
        # ${VAR:-default} takes its default; the required token gets a value; secrets are make certs' files
        m = re.fullmatch(r"\$\{\w+:-(.*)\}", str(value))
        value = m.group(1) if m else "a-secret" if "${" in str(value) else str(value)
        monkeypatch.setenv(key, str(secrets.get(value, value)))
    settings = cls()
    assert settings.zenoh.connect == ("tls/zenoh:7447",) and settings.zenoh_enabled
    assert settings.zenoh.tls_root_ca is not None and settings.zenoh.tls_root_ca.name == "ca.pem"
    assert settings.host == "0.0.0.0"
    assert settings.tls_cert is not None and settings.tls_cert.name == f"{name}-https.pem"
    assert settings.tls_key is not None and settings.tls_key.name == f"{name}-https.key"
    z = settings.zenoh  # a site user, with the password of its own secret
    assert z.user == name and z.password is not None
    assert z.password.get_secret_value() == secrets[f"/run/secrets/zenoh_{name}"].read_text().strip()
    if name == "edge":
        assert settings.cloud_url == "https://cloud:8001" and settings.cloud_ca is not None
        assert settings.robot_tokens_file is not None and set(read_token_file(settings.robot_tokens_file)) == {"robot1"}
        assert settings.admin_port is not None


def test_dockerfile_targets_and_commands_exist():
    targets = re.findall(r"^FROM \S+ AS ([\w-]+)", DOCKERFILE, flags=re.M)
    assert {"base", "cloud", "cloud-ray", "edge"} <= set(targets)
    for svc in ("cloud", "edge", "robot", "loadtest"):
        assert COMPOSE["services"][svc]["build"]["target"] in targets
    commands = re.findall(r'^CMD \["(edgecloud-[\w-]+)"', DOCKERFILE, flags=re.M)
    commands += [COMPOSE["services"][s]["command"][0] for s in ("robot", "loadtest")]
    assert commands == ["edgecloud-cloud", "edgecloud-edge", "edgecloud-cloud", "edgecloud-loadtest",
                        "edgecloud-robot", "edgecloud-loadtest"]
    ray_cmd = json.loads(re.search(r"^FROM base AS cloud-ray$.*?^CMD (\[.*?\])$", DOCKERFILE, flags=re.M | re.S)[1])
    assert ray_cmd[1:3] == ["--engine", "ray"]  # the Ray Serve image runs the same command on Ray
    for cmd in commands:
        module, func = SCRIPTS[cmd].split(":")
        assert callable(getattr(importlib.import_module(module), func))
    assert "download.pytorch.org/whl/cpu" in DOCKERFILE  # the CPU build of torch
    for folder in ("selector", "perception", "serving", "cloud_server", "edge_client"):
        assert f"COPY {folder} {folder}" in DOCKERFILE


def test_the_router_image_takes_the_compose_command_of_the_official_one():
    from serving.router import build_parser

    assert re.search(r'^ENTRYPOINT \["python", "-m", "serving.router"\]', DOCKERFILE, flags=re.M)
    cmd = json.loads(re.search(r"^FROM python AS zenoh$.*?^CMD (\[.*?\])$", DOCKERFILE, flags=re.M | re.S)[1])
    args = build_parser().parse_args(cmd)
    assert args.listen == ["tcp/0.0.0.0:7447"] and args.multicast is False
    # compose's: TLS by zenohd's --cfg, which our router takes too, with the router's secrets
    args = build_parser().parse_args(COMPOSE["services"]["zenoh"]["command"])
    assert args.listen == ["tls/0.0.0.0:7447"] and args.multicast is False
    assert dict(args.cfg) == {"transport/link/tls/listen_certificate": '"/run/secrets/router_cert"',
                              "transport/link/tls/listen_private_key": '"/run/secrets/router_key"',
                              "transport/auth/usrpwd/dictionary_file": '"/run/secrets/zenoh_users"'}
    assert str(args.config) == "/run/secrets/zenoh_acl.json5"  # the site's access control, a zenohd config file
    assert COMPOSE["services"]["zenoh"]["image"].startswith("${EDGECLOUD_ZENOH_IMAGE:-eclipse/zenoh:")


def test_healthchecks_have_no_spaces_in_their_words():
    """podman's Docker API splits exec-form healthcheck words at spaces (python -c "..." breaks)."""
    for name in ("cloud", "edge"):
        assert not any(" " in word for word in COMPOSE["services"][name]["healthcheck"]["test"])
    for line in re.findall(r"^\s*CMD (\[.*\])$", DOCKERFILE, flags=re.M):
        assert not any(" " in word for word in json.loads(line))


def test_loadtest_command_parses_and_shares_the_token():
    from loadtest.cli import build_parser

    svc = COMPOSE["services"]["loadtest"]
    args = build_parser().parse_args(svc["command"][1:])
    assert args.edge == "https://edge:8000" and args.cloud == "https://cloud:8001"
    assert str(args.ca) == "/run/secrets/ca" and str(args.robot_token_file) == "/run/secrets/robot_tokens"
    assert svc["environment"]["EDGECLOUD_CLOUD_TOKEN"] == COMPOSE["services"]["cloud"]["environment"][
        "EDGECLOUD_CLOUD_TOKEN"]  # the CLI reads the token from the environment


def test_robot_command_parses():
    args = robot_parser().parse_args(COMPOSE["services"]["robot"]["command"][1:])
    assert args.connect == ["tls/zenoh:7447"] and args.mode == "client"
    assert str(args.tls_root_ca) == "/run/secrets/ca"
