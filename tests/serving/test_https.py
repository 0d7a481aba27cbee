"""HTTPS for real: the cloud served by uvicorn with a certificate of the site's CA (through
``serving.service_main.uvicorn_server``, as ``edgecloud-cloud`` serves it, in a thread), an edge that trusts
that CA, an edge that trusts another, the healthcheck, and the admin port's second listener; then both services
as processes (``serving.local``) over HTTPS with a robot token."""

from __future__ import annotations

import contextlib
import json
import logging
import threading
import time
from collections.abc import Iterator
from typing import Any

import httpx
import pytest

from cloud_server.app import create_app as create_cloud
from cloud_server.settings import CloudSettings
from edge_client.app import create_app as create_edge
from edge_client.settings import EdgeSettings
from serving.certs import SiteCerts, make_certs
from serving.healthcheck import main as healthcheck
from serving.http import ca_context
from serving.local import free_port, local_deployment
from serving.service_main import uvicorn_server
from serving.settings import ServiceSettings
from tests.service_helpers import calibration, png, predictor, running
from tests.zenoh_helpers import needs_openssl

pytestmark = [needs_openssl, pytest.mark.anyio]
TOKEN = "https-test-token-3e8a5c"
PNG = {"content-type": "image/png"}


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> SiteCerts:
    return make_certs(tmp_path_factory.mktemp("site"), clients=(), servers=("cloud", "edge"))


@pytest.fixture(scope="module")
def foreign(tmp_path_factory: pytest.TempPathFactory) -> SiteCerts:
    """Another site: its CA signed none of the first site's certificates."""
    return make_certs(tmp_path_factory.mktemp("foreign"), clients=(), servers=("cloud",))


@contextlib.contextmanager
def serving(settings: ServiceSettings, app: Any) -> Iterator[None]:
    """``app`` served as the command line serves it, in a thread; stopped when the block ends."""
    server, sockets = uvicorn_server(settings, app)
    thread = threading.Thread(target=server.run, kwargs={"sockets": sockets}, daemon=True)
    thread.start()
    deadline = time.monotonic() + 60
    while not server.started:
        assert thread.is_alive() and time.monotonic() < deadline, "the server did not start"
        time.sleep(0.05)
    try:
        yield
    finally:
        server.should_exit = True
        thread.join(30)


@pytest.fixture(scope="module")
def cloud(certs: SiteCerts) -> Iterator[CloudSettings]:
    """The cloud over HTTPS on 127.0.0.1, its metrics on an admin port (HTTPS too)."""
    s = CloudSettings(token=TOKEN, port=free_port(), admin_port=free_port(), tls_cert=certs.server_cert("cloud"),
                      tls_key=certs.server_key("cloud"), http_stack="asyncio", log_level="warning")
    with serving(s, create_cloud(s, predictor=predictor("slow"))):
        yield s


def edge(cloud: CloudSettings, ca: Any) -> Any:
    s = EdgeSettings(cloud_token=TOKEN, cloud_url=f"https://127.0.0.1:{cloud.port}", cloud_ca=ca,
                     probe_interval_s=60)  # no probes but the one at start: the request below calls the cloud
    return create_edge(s, fast=predictor("fast", seed=1), calibration=calibration())


async def test_an_edge_that_trusts_the_sites_ca_calls_the_cloud_over_https(cloud, certs, caplog):
    caplog.set_level(logging.DEBUG)
    async with running(edge(cloud, certs.ca)) as c:
        r = await c.post("/v1/infer?policy=slow", content=png(), headers=PNG)
        j = r.json()
        assert r.status_code == 200 and j["model"] == "slow" and not j["degraded"]
        assert j["slow"]["server_timings"]["inference_ms"] > 0
        tel = (await c.get("/v1/telemetry")).json()
    assert tel["probes_ok"] >= 1 and tel["fallbacks"] == 0
    assert "https://127.0.0.1" in caplog.text  # httpx logged its requests, and never the token
    assert TOKEN not in caplog.text and TOKEN not in r.text and TOKEN not in json.dumps(tel)


async def test_an_edge_that_trusts_another_ca_refuses_the_cloud_and_answers_alone(cloud, foreign):
    app = edge(cloud, foreign.ca)
    async with running(app) as c:
        r = await c.post("/v1/infer?policy=slow", content=png(), headers=PNG)
        j = r.json()
        # its probe at start failed the handshake: no c_slow, so the cloud counts as unreachable, and the
        # decision record says why
        assert r.status_code == 200 and j["model"] == "fast" and j["slow"] is None and not j["degraded"]
        assert j["decision"]["reason"].endswith("unreachable (c_slow = inf): fast answer kept; the last cloud "
                                                "call failed: tls"), j["decision"]["reason"]
        tel = (await c.get("/v1/telemetry")).json()
        assert tel["probes_ok"] == 0 and tel["c_slow"]["last_failure"] == "tls"
        # an edge that had measured the cloud before its certificate changed: the call fails, the frame not
        app.state.state["service"].tracker.observe(0.02, now=time.monotonic())
        r = await c.post("/v1/infer?policy=slow", content=png(), headers=PNG)
        j = r.json()
        assert r.status_code == 200 and j["model"] == "fast" and j["degraded"] is True and j["slow"] is None
        assert j["degraded_reason"].startswith("cloud tls: certificate verify failed"), j["degraded_reason"]
        assert j["prediction"] == {k: j["fast"][k] for k in ("d_m", "theta_deg", "normalized")}
        assert (await c.get("/v1/telemetry")).json()["fallback_reasons"] == {"tls": 1}
        assert 'edgecloud_edge_fallbacks_total{reason="tls"} 1.0' in (await c.get("/metrics")).text


def test_the_healthcheck_checks_the_certificate_against_its_ca(cloud, certs, foreign, capsys):
    url = f"https://127.0.0.1:{cloud.port}/readyz"
    assert healthcheck(["--ca", str(certs.ca), url]) == 0
    assert healthcheck(["--ca", str(certs.ca), f"https://localhost:{cloud.port}/readyz"]) == 0
    assert healthcheck([url]) == 1  # the system's CAs do not know the site's
    assert healthcheck(["--ca", str(foreign.ca), url]) == 1
    assert "CERTIFICATE_VERIFY_FAILED" in capsys.readouterr().err
    assert healthcheck([f"http://127.0.0.1:{cloud.port}/readyz"]) == 1  # plain HTTP on an HTTPS port
    assert healthcheck(["--ca", str(certs.ca)]) == 2


def test_the_service_healthcheck_reads_the_settings_and_trusts_exactly_the_service_certificate(
        cloud, certs, foreign, monkeypatch, capsys):
    """``--service cloud``, what the images run: https from EDGECLOUD_CLOUD_TLS_CERT, that file the trust."""
    monkeypatch.setenv("EDGECLOUD_CLOUD_PORT", str(cloud.port))
    monkeypatch.setenv("EDGECLOUD_CLOUD_TLS_CERT", str(certs.server_cert("cloud")))
    assert healthcheck(["--service", "cloud"]) == 0
    monkeypatch.setenv("EDGECLOUD_CLOUD_TLS_CERT", str(foreign.server_cert("cloud")))  # not what it serves
    assert healthcheck(["--service", "cloud"]) == 1 and "CERTIFICATE_VERIFY_FAILED" in capsys.readouterr().err
    monkeypatch.delenv("EDGECLOUD_CLOUD_TLS_CERT")
    assert healthcheck(["--service", "cloud"]) == 1  # plain HTTP to an HTTPS port
    monkeypatch.setenv("EDGECLOUD_CLOUD_TLS_CERT", "/no/such.pem")
    assert healthcheck(["--service", "cloud"]) == 2 and "No such file" in capsys.readouterr().err
    monkeypatch.setenv("EDGECLOUD_CLOUD_PORT", "http")
    assert healthcheck(["--service", "cloud"]) == 2 and "is not a port" in capsys.readouterr().err
    assert healthcheck(["--service", "robot"]) == 2 and "unknown service" in capsys.readouterr().err


def test_metrics_answer_on_the_admin_listener_only(cloud, certs):
    with httpx.Client(verify=ca_context(certs.ca), timeout=10) as c:
        admin, main = f"https://127.0.0.1:{cloud.admin_port}", f"https://127.0.0.1:{cloud.port}"
        assert "edgecloud_cloud_requests_total" in c.get(f"{admin}/metrics").text
        assert c.get(f"{main}/metrics").status_code == 404
        assert c.get(f"{admin}/readyz").status_code == 200
        assert c.post(f"{admin}/v1/infer", content=png(), headers={**PNG, "authorization": f"Bearer {TOKEN}"}
                      ).status_code == 404
        assert c.post(f"{main}/v1/infer", content=png(), headers={**PNG, "authorization": f"Bearer {TOKEN}"}
                      ).status_code == 200


@pytest.mark.model
def test_both_services_as_processes_over_https_with_a_robot_token(certs, tmp_path):
    """The settings from the environment, as in a container: HTTPS on both, the edge's robot token."""
    with local_deployment(logs=tmp_path, certs=certs, robot_token=True, startup_timeout=240,
                          edge_env={"EDGECLOUD_EDGE_POLICY": "slow"}) as dep, \
            httpx.Client(verify=dep.verify, timeout=30) as c:
        assert dep.edge_url.startswith("https://") and dep.cloud_url.startswith("https://")
        assert c.post(f"{dep.edge_url}/v1/infer", content=png(), headers=PNG).status_code == 401
        deadline = time.monotonic() + 30  # the edge offloads once it has measured the cloud
        while (j := c.post(f"{dep.edge_url}/v1/infer", content=png(),
                           headers={**PNG, **dep.robot_headers}).json())["model"] != "slow":
            assert not j["degraded"], j["degraded_reason"]
            assert time.monotonic() < deadline, j["decision"]["reason"]
            time.sleep(0.2)
        edge_port = dep.edge_url.rsplit(":", 1)[1]
        assert healthcheck(["--ca", str(certs.ca), f"https://127.0.0.1:{edge_port}/readyz"]) == 0
    logs = (tmp_path / "edge.log").read_text() + (tmp_path / "cloud.log").read_text()
    assert dep.token not in logs and str(dep.robot_token) not in logs
