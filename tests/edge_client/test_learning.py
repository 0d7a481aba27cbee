"""The edge learning on the job: shadow calls that leave answers alone, a table that refits and survives a
restart, a refused state file, the admin reset, and no exploration while the cloud is down."""

from __future__ import annotations

import asyncio
import json
import logging

import httpx
import pytest

from tests.edge_client.test_app import FlakyCloud
from tests.service_helpers import cloud_app, edge_app, png, running

pytestmark = pytest.mark.anyio
PNG = {"content-type": "image/png"}
LOCAL = "/v1/infer?lam=1000000"  # a lambda so large that the selector keeps every frame local


async def _until(cond, timeout=10.0):
    t = 0.0
    while not cond():
        await asyncio.sleep(0.02)
        t += 0.02
        assert t < timeout, "condition not met in time"


async def test_shadow_calls_teach_the_table_without_touching_the_answers(tmp_path):
    cloud = cloud_app()
    async with running(cloud):
        flaky = FlakyCloud(httpx.ASGITransport(app=cloud))
        app = edge_app(flaky, online_learning=True, explore_share=1.0, online_refit_s=0.05, state_dir=tmp_path)
        async with running(app) as c:
            before = (await c.get("/v1/selector/table")).json()
            assert before["version"] == 0 and before["table"]["values"] == before["table"]["shipped_values"]
            answers = []
            for k in range(12):
                answers.append((await c.post(LOCAL, content=png(colour=(20 * k, 90, 90)), headers=PNG)).json())
                await asyncio.sleep(0.02)
            assert all(a["model"] == "fast" and not a["degraded"] and a["slow"] is None for a in answers)
            assert answers[0]["decision"]["estimator"] == "online"
            svc = app.state.state["service"]
            await _until(lambda: svc.learner.explored >= 6 and svc.learner.online.version >= 1)
            table = (await c.get("/v1/selector/table")).json()
            assert table["samples"] == table["explored"] >= 6 and sum(table["table"]["evidence"]) > 0
            later = (await c.post(LOCAL, content=png(), headers=PNG)).json()
            assert later["decision"]["table_version"] == svc.learner.online.version >= 1
            metrics = (await c.get("/metrics")).text
            assert "edgecloud_edge_selector_table_version" in metrics
            assert "edgecloud_edge_selector_drift_alarm" in metrics
            tele = (await c.get("/v1/telemetry")).json()
            assert tele["online"]["explore_share"] == 1.0 and tele["online"]["drift"]["alarm"] is None
            shipped = table["table"]["shipped_values"]
        saved = json.loads((tmp_path / "online_table.json").read_text())  # written at stop
        assert saved["updates"] == svc.learner.online.updates
        # a restart loads the same table, under the same version
        again = edge_app(flaky, online_learning=True, explore_share=0.0, state_dir=tmp_path)
        async with running(again) as c:
            back = (await c.get("/v1/selector/table")).json()
            assert back["version"] == svc.learner.online.version
            assert back["table"]["values"] == list(svc.learner.online.table.values)
            assert back["table"]["values"] != shipped


async def test_a_corrupt_state_file_is_refused_with_a_log_line_and_the_shipped_table_serves(tmp_path, caplog):
    (tmp_path / "online_table.json").write_text("{corrupt")
    cloud = cloud_app()
    async with running(cloud):
        with caplog.at_level(logging.ERROR, logger="edge_client.learning"):
            async with running(edge_app(httpx.ASGITransport(app=cloud), online_learning=True,
                                        state_dir=tmp_path)) as c:
                table = (await c.get("/v1/selector/table")).json()
                assert table["version"] == 0 and table["table"]["values"] == table["table"]["shipped_values"]
                assert (await c.post(LOCAL, content=png(), headers=PNG)).status_code == 200
    assert any("refusing the learned selector table" in r.message for r in caplog.records)


async def test_the_reset_needs_the_admin_token_and_the_table_needs_learning_on(tmp_path):
    cloud = cloud_app()
    async with running(cloud):
        t = httpx.ASGITransport(app=cloud)
        async with running(edge_app(t, online_learning=True)) as c:
            r = await c.post("/v1/selector/reset")
            assert r.status_code == 401 and "ADMIN_TOKEN" in r.json()["error"]["message"]
        async with running(edge_app(t, online_learning=True, admin_token="s3cret")) as c:
            assert (await c.post("/v1/selector/reset", headers={"authorization": "Bearer nope"})).status_code == 401
            r = await c.post("/v1/selector/reset", headers={"authorization": "Bearer s3cret"})
            assert r.status_code == 200 and r.json() == {"status": "reset", "version": 1}
        async with running(edge_app(t)) as c:
            r = await c.get("/v1/selector/table")
            assert r.status_code == 404 and r.json()["error"]["code"] == "not_found"


async def test_no_shadow_call_while_the_cloud_is_unreachable():
    cloud = cloud_app()
    async with running(cloud):
        flaky = FlakyCloud(httpx.ASGITransport(app=cloud))
        app = edge_app(flaky, online_learning=True, explore_share=1.0, breaker_reset_s=60.0, probe_interval_s=60.0)
        async with running(app) as c:
            flaky.mode = "refused"
            for _ in range(6):  # the shadow calls fail until the breaker opens and c_slow is infinite
                assert (await c.post(LOCAL, content=png(), headers=PNG)).status_code == 200
                await asyncio.sleep(0.05)
            learner = app.state.state["service"].learner
            await _until(lambda: learner.explore_in_flight == 0)
            calls, failed = flaky.calls, learner.explore_failed
            for _ in range(10):
                r = (await c.post(LOCAL, content=png(), headers=PNG)).json()
                assert r["model"] == "fast" and not r["degraded"]
            await asyncio.sleep(0.1)
            assert flaky.calls == calls and learner.explore_failed == failed >= 1 and learner.explored == 0


@pytest.mark.parametrize("reanchor", [True, False])
def test_the_drift_alarm_reanchors_the_learned_table_unless_told_not_to(tmp_path, reanchor):
    import numpy as np

    from edge_client.learning import Learner
    from edge_client.settings import EdgeSettings
    from tests.service_helpers import scored_calibration

    cal = scored_calibration()
    table = cal.table
    assert table is not None
    learner = Learner(cal, EdgeSettings(cloud_token="t", online_learning=True, drift_warmup=100,
                                        drift_reanchor=reanchor,
                                        drift_anchor_weight=5.0, state_dir=tmp_path))
    # the alarm's reference is the calibration's own residuals, not the first frames of the traffic
    assert table.residual_quantiles is not None and learner.detector.reference_size == 201
    rng = np.random.default_rng(0)
    low = float(table.cuts[0]) - 1.0  # the lowest row: the one a policy keeps local
    for _ in range(300):  # the shipped condition
        f = float(rng.uniform(table.cuts[0] - 1, table.cuts[-1] + 1))
        learner.observe(f, float(table.lookup(f)) * float(rng.exponential()))
    assert learner.detector.alarm is None and learner.online.anchored is None
    high = float(table.cuts[-1]) + 1.0
    big = 20 * max(table.values)
    for _ in range(60):  # the offloaded (high-score) frames' gaps jump
        learner.observe(high, big * float(rng.exponential()))
    alarm = learner.detector.alarm
    assert alarm is not None and alarm["since_onset"] >= 1
    snap = learner.snapshot()
    if reanchor:
        assert snap["anchored"]["kept"] == alarm["since_onset"]
        # the row nothing has reached since the change no longer says "cheap"
        assert float(learner.online.table.lookup(low)) > 5 * max(table.values)
        learner.refit_and_save()
        back = Learner(cal, EdgeSettings(cloud_token="t", online_learning=True, state_dir=tmp_path))
        assert back.online.table.values == learner.online.table.values and back.online.anchored is not None
    else:
        assert snap["anchored"] is None
        assert float(learner.online.table.lookup(low)) < 2 * float(table.lookup(low))
