"""The edge's robot tokens, the admin surface on its own port (edge and cloud), and no secret in any output."""

from __future__ import annotations

import asyncio
import json
import logging

import httpx
import pytest

from cloud_server.app import create_app as create_cloud
from cloud_server.settings import CloudSettings
from edge_client.app import create_app as create_edge
from edge_client.cloud import CloudClient
from edge_client.settings import EdgeSettings
from serving.auth import TokenFile
from tests.service_helpers import calibration, png, predictor, running

pytestmark = pytest.mark.anyio
PNG = {"content-type": "image/png"}
ROBOT_TOKEN = "robot-token-5d1e77a0c3"
OTHER_ROBOT_TOKEN = "robot-token-2b9f0e41aa"
WRONG_TOKEN = "wrong-token-77c1d0e9f4"
CLOUD_TOKEN = "cloud-token-a8e3f6b219"
WRONG_CLOUD_TOKEN = "cloud-token-0000bad111"
ADMIN_TOKEN = "admin-token-c44d09e7b5"
SECRETS = (ROBOT_TOKEN, OTHER_ROBOT_TOKEN, WRONG_TOKEN, CLOUD_TOKEN, WRONG_CLOUD_TOKEN, ADMIN_TOKEN)


class Cloud(httpx.AsyncBaseTransport):
    """The real cloud app in process, or a failure on demand."""

    def __init__(self, real: httpx.AsyncBaseTransport) -> None:
        self.real, self.mode = real, "ok"

    async def handle_async_request(self, request: httpx.Request) -> httpx.Response:
        if self.mode == "refused":
            raise httpx.ConnectError("connection refused", request=request)
        if self.mode == "500":
            return httpx.Response(500, json={"error": "boom"})
        return await self.real.handle_async_request(request)


@pytest.fixture
def tokens_file(tmp_path):
    f = tmp_path / "robot_tokens.txt"
    f.write_text(f"# robots of this edge\nrobot1:{ROBOT_TOKEN}\nrobot2:{OTHER_ROBOT_TOKEN}\n")
    return f


def cloud_app(**settings):
    return create_cloud(CloudSettings(token=CLOUD_TOKEN, **settings), predictor=predictor("slow"))


def edge_app(cloud: httpx.AsyncBaseTransport, *, cloud_token: str = CLOUD_TOKEN, **settings):
    s = EdgeSettings(cloud_token=cloud_token, **settings)
    client = CloudClient("http://cloud", cloud_token, transport=cloud)
    return create_edge(s, fast=predictor("fast", seed=1), cloud_client=client, calibration=calibration())


def bearer(token: str) -> dict[str, str]:
    return {**PNG, "authorization": f"Bearer {token}"}


async def test_without_a_robot_token_401_with_the_json_body_and_with_one_200(tokens_file):
    cloud = cloud_app()
    async with running(cloud), running(edge_app(httpx.ASGITransport(app=cloud),
                                                robot_tokens_file=tokens_file)) as c:
        for headers in (PNG, bearer(WRONG_TOKEN), {**PNG, "authorization": f"Basic {ROBOT_TOKEN}"}):
            r = await c.post("/v1/infer?policy=fast", content=png(), headers=headers)
            assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"
            assert r.json() == {"error": {"status": 401, "code": "unauthorized",
                                          "message": "missing or invalid bearer token"}}
        for token in (ROBOT_TOKEN, OTHER_ROBOT_TOKEN):
            r = await c.post("/v1/infer?policy=slow", content=png(), headers=bearer(token))
            assert r.status_code == 200 and r.json()["model"] == "slow"
        assert (await c.get("/healthz")).status_code == 200 and (await c.get("/readyz")).status_code == 200
        assert (await c.get("/v1/telemetry")).json()["http"]["unauthorized"] == 3
        assert "edgecloud_edge_unauthorized_total 3.0" in (await c.get("/metrics")).text
        schema = (await c.get("/openapi.json")).json()
        assert schema["paths"]["/v1/infer"]["post"]["security"] == [{"HTTPBearer": []}]


async def test_a_robot_added_to_the_token_file_is_admitted_without_a_restart(tokens_file):
    cloud = cloud_app()
    async with running(cloud), running(edge_app(httpx.ASGITransport(app=cloud),
                                                robot_tokens_file=tokens_file)) as c:
        new_token = "robot-token-9a7c55e0d2"
        r = await c.post("/v1/infer?policy=fast", content=png(), headers=bearer(new_token))
        assert r.status_code == 401
        with tokens_file.open("a") as fh:  # appended in place, as make certs CERT_ARGS="--robot robot3" does
            fh.write(f"robot3:{new_token}\n")
        deadline = asyncio.get_running_loop().time() + 10
        while (r := await c.post("/v1/infer?policy=fast", content=png(), headers=bearer(new_token))).status_code == 401:
            assert asyncio.get_running_loop().time() < deadline, "the new token was never admitted"
            await asyncio.sleep(0.2)
        assert r.status_code == 200
        assert (await c.post("/v1/infer?policy=fast", content=png(), headers=bearer(ROBOT_TOKEN))).status_code == 200


async def test_without_robot_tokens_the_edge_stays_open_and_says_so_at_start(caplog):
    caplog.set_level(logging.WARNING, logger="edge_client.app")
    cloud = cloud_app()
    async with running(cloud), running(edge_app(httpx.ASGITransport(app=cloud))) as c:
        assert (await c.post("/v1/infer?policy=fast", content=png(), headers=PNG)).status_code == 200
    warned = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert any("no robot tokens (EDGECLOUD_EDGE_ROBOT_TOKENS_FILE unset)" in m for m in warned), warned


async def test_robot_tokens_without_an_admin_port_warn_that_telemetry_is_open(tokens_file, caplog):
    caplog.set_level(logging.WARNING, logger="edge_client.app")
    async with running(edge_app(httpx.MockTransport(lambda r: httpx.Response(500)),
                                robot_tokens_file=tokens_file)):
        pass
    assert any("EDGECLOUD_EDGE_ADMIN_PORT moves them" in r.getMessage() for r in caplog.records)


def test_a_bad_token_file_fails_the_settings_naming_the_line_and_not_the_token(tmp_path):
    f = tmp_path / "robot_tokens.txt"
    f.write_text(f"robot1:{ROBOT_TOKEN}\nrobot2 {OTHER_ROBOT_TOKEN}\n")
    with pytest.raises(ValueError) as err:
        EdgeSettings(cloud_token=CLOUD_TOKEN, robot_tokens_file=f)
    assert "EDGECLOUD_EDGE_ROBOT_TOKENS_FILE" in str(err.value) and "line 2" in str(err.value)
    assert not any(s in str(err.value) for s in SECRETS)
    with pytest.raises(ValueError, match="path_not_file|does not point to a file"):
        EdgeSettings(cloud_token=CLOUD_TOKEN, robot_tokens_file=tmp_path / "missing.txt")


async def test_the_admin_surface_answers_on_the_admin_port_only(tokens_file):
    cloud = cloud_app()
    edge = edge_app(httpx.ASGITransport(app=cloud), robot_tokens_file=tokens_file, port=8000, admin_port=9100,
                    admin_token=ADMIN_TOKEN)
    async with running(cloud), running(edge):
        # the in-process transport puts the URL's port in the request's scope, as uvicorn puts its socket's
        main = httpx.AsyncClient(transport=httpx.ASGITransport(app=edge), base_url="http://edge:8000")
        admin = httpx.AsyncClient(transport=httpx.ASGITransport(app=edge), base_url="http://edge:9100")
        async with main, admin:
            assert (await main.post("/v1/infer?policy=fast", content=png(), headers=bearer(ROBOT_TOKEN))).status_code \
                == 200
            for path in ("/metrics", "/v1/telemetry", "/v1/selector/table"):
                r = await main.get(path)
                assert r.status_code == 404 and r.json()["error"]["code"] == "not_found", path
            r = await main.post("/v1/selector/reset", headers={"authorization": f"Bearer {ADMIN_TOKEN}"})
            assert r.status_code == 404
            assert "edgecloud_edge_answers_total" in (await admin.get("/metrics")).text
            assert (await admin.get("/v1/telemetry")).json()["requests"] == 1
            assert (await admin.get("/v1/selector/table")).status_code == 404  # learning is off: the app's own 404
            assert (await admin.get("/v1/selector/table")).json()["error"]["message"].startswith("online learning")
            assert (await admin.post("/v1/selector/reset")).status_code == 401  # still needs the admin token
            r = await admin.post("/v1/infer?policy=fast", content=png(), headers=bearer(ROBOT_TOKEN))
            assert r.status_code == 404  # no inference on the admin port
            for client in (main, admin):
                assert (await client.get("/healthz")).status_code == 200
                assert (await client.get("/readyz")).json()["status"] == "ready"
            # what a client needs to pick its policies stays on the open port: the estimators served
            served = (await main.get("/readyz")).json()["estimators"]
            assert served == (await admin.get("/v1/telemetry")).json()["estimators"] and "empirical" in served


async def test_the_clouds_metrics_answer_on_its_admin_port_only():
    cloud = cloud_app(port=8001, admin_port=9101)
    async with running(cloud):
        main = httpx.AsyncClient(transport=httpx.ASGITransport(app=cloud), base_url="http://cloud:8001")
        admin = httpx.AsyncClient(transport=httpx.ASGITransport(app=cloud), base_url="http://cloud:9101")
        async with main, admin:
            assert (await main.get("/metrics")).status_code == 404
            assert "edgecloud_cloud_requests_total" in (await admin.get("/metrics")).text
            r = await main.post("/v1/infer", content=png(), headers=bearer(CLOUD_TOKEN))
            assert r.status_code == 200
            assert (await admin.post("/v1/infer", content=png(), headers=bearer(CLOUD_TOKEN))).status_code == 404
            assert (await main.get("/readyz")).status_code == 200 and (await admin.get("/readyz")).status_code == 200


def test_the_admin_port_must_differ_from_the_port():
    with pytest.raises(ValueError, match="admin_port must differ from port"):
        CloudSettings(token=CLOUD_TOKEN, port=8001, admin_port=8001)


async def test_no_token_or_key_appears_in_logs_bodies_telemetry_or_decisions(tokens_file, caplog):
    """Requests with a token, without, with a wrong one, a failing cloud, a cloud that refuses the edge's
    token, the admin endpoint: the tokens appear nowhere in what the services say."""
    caplog.set_level(logging.DEBUG)
    seen: list[str] = []
    cloud = cloud_app()
    transport = Cloud(httpx.ASGITransport(app=cloud))
    settings = {"robot_tokens_file": tokens_file, "admin_token": ADMIN_TOKEN}
    async with running(cloud), running(edge_app(transport, **settings)) as c, \
            running(edge_app(httpx.ASGITransport(app=cloud), cloud_token=WRONG_CLOUD_TOKEN, **settings)) as wrong:
        for mode, policy in (("ok", "slow"), ("ok", "fast"), ("500", "slow"), ("refused", "slow")):
            transport.mode = mode
            r = await c.post(f"/v1/infer?policy={policy}", content=png(), headers=bearer(ROBOT_TOKEN))
            assert r.status_code == 200 and r.json()["degraded"] is (mode != "ok")
            seen.append(r.text)
        for headers in (bearer(WRONG_TOKEN), PNG, bearer(CLOUD_TOKEN)):
            r = await c.post("/v1/infer?policy=slow", content=png(), headers=headers)
            assert r.status_code == 401
            seen.append(r.text)
        r = await wrong.post("/v1/infer?policy=slow", content=png(), headers=bearer(ROBOT_TOKEN))
        assert r.status_code == 200 and r.json()["model"] == "fast"  # its probe's 401 made the cloud unreachable
        seen.append(r.text)
        assert "http_4xx" in json.dumps((await wrong.get("/v1/telemetry")).json())
        for client, token in ((c, WRONG_TOKEN), (c, ADMIN_TOKEN), (wrong, ROBOT_TOKEN)):
            r = await client.post("/v1/selector/reset", headers={"authorization": f"Bearer {token}"})
            assert r.status_code in (401, 404)
            seen.append(r.text)
        r = await cloud_client_call(cloud, WRONG_CLOUD_TOKEN)
        assert r.status_code == 401
        seen.append(r.text)
        for client in (c, wrong):
            seen.append(json.dumps((await client.get("/v1/telemetry")).json()))
            seen.append((await client.get("/metrics")).text)
    seen += [caplog.text, *(str(r.args) for r in caplog.records)]
    settings_obj = EdgeSettings(cloud_token=CLOUD_TOKEN, **settings)
    seen += [repr(settings_obj), str(settings_obj), settings_obj.model_dump_json(), repr(TokenFile(tokens_file))]
    assert "degraded_reason" in "".join(seen) and "cloud http_5xx" in "".join(seen)  # the failures were recorded
    assert len(caplog.records) > 0
    for secret in SECRETS:
        leaks = [s for s in seen if secret in s]
        assert not leaks, (secret, leaks[:1])


async def cloud_client_call(cloud, token: str) -> httpx.Response:
    async with httpx.AsyncClient(transport=httpx.ASGITransport(app=cloud), base_url="http://cloud") as c:
        return await c.post("/v1/infer", content=png(), headers=bearer(token))
