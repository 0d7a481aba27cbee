"""The cloud tier on Ray Serve: the deployment's options, the command line, and the same API served by two
replicas of a local Ray cluster that the command starts and stops."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor

import httpx
import pytest

from cloud_server.ray_app import DEPLOYMENT, build_app, deployment_options
from serving.local import free_port, stop_process, wait_ready
from tests.service_helpers import png


def test_a_fixed_or_an_autoscaled_number_of_replicas_one_cpu_and_one_thread_each():
    fixed = deployment_options(replicas=2)
    assert fixed["num_replicas"] == 2 and "autoscaling_config" not in fixed and fixed["name"] == DEPLOYMENT
    assert fixed["ray_actor_options"] == {"num_cpus": 1.0,
                                          "runtime_env": {"env_vars": {"EDGECLOUD_CLOUD_THREADS": "1"}}}
    auto = deployment_options(replicas=None, min_replicas=1, max_replicas=3, target_ongoing=2)
    assert "num_replicas" not in auto
    assert auto["autoscaling_config"]["min_replicas"] == 1 and auto["autoscaling_config"]["max_replicas"] == 3
    assert auto["autoscaling_config"]["target_ongoing_requests"] == 2
    for bad in ({"replicas": 0}, {"replicas": None, "min_replicas": 3, "max_replicas": 2}):
        with pytest.raises(ValueError):
            deployment_options(**bad)
    with pytest.raises(ValueError, match="unknown argument"):
        build_app({"replica": "2"})
    app = build_app({"replicas": "auto", "max_replicas": "2"})
    assert type(app).__name__ == "Application"


def test_the_command_refuses_a_bad_number_of_replicas(capsys):
    from cloud_server.__main__ import main

    for bad in ("0", "two"):
        with pytest.raises(SystemExit) as exc:
            main(["--engine", "ray", "--replicas", bad])
        assert exc.value.code == 2
        assert "--replicas" in capsys.readouterr().err


def test_two_replicas_on_ray_serve_answer_as_the_plain_service_does_over_https(tmp_path):
    """With a certificate (what compose's ray profile runs) Serve's own proxy serves HTTPS: the same API, the
    site's CA verifies it, plain HTTP gets nothing."""
    from serving.certs import make_certs
    from serving.http import ca_context

    certs = make_certs(tmp_path / "certs", clients=(), servers=("cloud",))
    port = free_port()
    env = {**os.environ, "EDGECLOUD_CLOUD_TOKEN": "ray-t0ken", "EDGECLOUD_CLOUD_HOST": "127.0.0.1",
           "EDGECLOUD_CLOUD_PORT": str(port), "EDGECLOUD_CLOUD_TLS_CERT": str(certs.server_cert("cloud")),
           "EDGECLOUD_CLOUD_TLS_KEY": str(certs.server_key("cloud"))}
    env.pop("RAY_SERVE_ENABLE_HA_PROXY", None)
    log = open(tmp_path / "cloud.log", "wb")  # noqa: SIM115 - closed below
    proc = subprocess.Popen([sys.executable, "-m", "cloud_server", "--engine", "ray", "--replicas", "2",
                             "--num-cpus", "2"], env=env, stdout=log, stderr=subprocess.STDOUT)
    try:
        url = f"https://127.0.0.1:{port}"
        verify = ca_context(certs.ca)
        wait_ready(f"{url}/readyz", timeout=240, proc=proc, verify=verify)
        with httpx.Client(base_url=url, timeout=30, verify=verify) as c:
            frame = png()

            def infer(_: int) -> httpx.Response:
                return c.post("/v1/infer", content=frame, headers={"content-type": "image/png",
                                                                   "authorization": "Bearer ray-t0ken"})

            # Serve's proxy learns of the second replica a few seconds after the application is ready: requests
            # four at a time until both have answered
            replicas: set[str] = set()
            deadline = time.monotonic() + 60
            with ThreadPoolExecutor(4) as pool:
                while len(replicas) < 2 and time.monotonic() < deadline:
                    answers = list(pool.map(infer, range(8)))
                    assert all(r.status_code == 200 and r.json()["model"] == "slow" for r in answers)
                    replicas |= {r.json()["replica"] for r in answers}
            r = c.post("/v1/infer", content=frame, headers={"content-type": "image/png"})
            assert r.status_code == 401 and r.json()["error"]["code"] == "unauthorized"
            r = c.post("/v1/infer", content=b"not an image", headers={"content-type": "image/png",
                                                                      "authorization": "Bearer ray-t0ken"})
            assert 400 <= r.status_code < 500 and "error" in r.json()
            assert "edgecloud_cloud_requests_total" in c.get("/metrics").text
        with pytest.raises(httpx.HTTPError):
            httpx.get(f"http://127.0.0.1:{port}/readyz", timeout=5)
        assert len(replicas) == 2, replicas
    finally:
        code = stop_process(proc, timeout=60)
        log.close()
    assert code == 0, (tmp_path / "cloud.log").read_text()[-3000:]


def test_https_is_refused_where_the_ingress_cannot_serve_it(monkeypatch, capsys, tmp_path):
    from cloud_server.__main__ import main
    from cloud_server.ray_main import HA_PROXY_ENV, RayTLSError, start_ray
    from serving.certs import make_certs

    with pytest.raises(RayTLSError, match="joined by address"):
        start_ray(address="ray://head:10001", tls=True)
    monkeypatch.setenv(HA_PROXY_ENV, "1")
    with pytest.raises(RayTLSError, match="HAProxy ingress serves no HTTPS"):
        start_ray(num_cpus=1, tls=True)
    certs = make_certs(tmp_path, clients=(), servers=("cloud",))
    monkeypatch.setenv("EDGECLOUD_CLOUD_TOKEN", "t")
    monkeypatch.setenv("EDGECLOUD_CLOUD_TLS_CERT", str(certs.server_cert("cloud")))
    monkeypatch.setenv("EDGECLOUD_CLOUD_TLS_KEY", str(certs.server_key("cloud")))
    assert main(["--engine", "ray", "--replicas", "1"]) == 2
    assert "HAProxy ingress serves no HTTPS" in capsys.readouterr().err


def test_pinning_confines_every_thread_of_the_replica_to_one_cpu_chosen_by_its_rank():
    assert deployment_options(replicas=2, pin_cpus=True)["ray_actor_options"]["runtime_env"]["env_vars"][
        "EDGECLOUD_CLOUD_PIN_CPU"] == "1"
    assert "EDGECLOUD_CLOUD_PIN_CPU" not in deployment_options(replicas=2)["ray_actor_options"]["runtime_env"][
        "env_vars"]
    # in a child process: pinning this one would confine the rest of the suite
    code = """
import os, threading, time
from cloud_server.ray_app import pin_to_cpu
ev = threading.Event()
t = threading.Thread(target=ev.wait); t.start()          # a thread that exists before the pinning
cpus = sorted(os.sched_getaffinity(0))
cpu = pin_to_cpu(len(cpus) + 1)                          # the rank wraps around the CPUs
sets = {tid: os.sched_getaffinity(int(tid)) for tid in os.listdir("/proc/self/task")}
ev.set(); t.join()
assert cpu == cpus[1 % len(cpus)], (cpu, cpus)
assert len(sets) >= 2 and all(s == {cpu} for s in sets.values()), sets
print("ok", cpu)
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.startswith("ok"), r.stderr[-2000:]


def test_a_local_cluster_serves_through_haproxy_unless_told_otherwise(monkeypatch):
    import ray

    from cloud_server.ray_main import HA_PROXY_ENV, LOCAL_OBJECT_STORE_BYTES, start_ray

    calls = []
    monkeypatch.setattr(ray, "init", lambda **kw: calls.append(kw))
    monkeypatch.delenv(HA_PROXY_ENV, raising=False)
    start_ray(num_cpus=2)
    assert os.environ[HA_PROXY_ENV] == "1" and calls[-1]["object_store_memory"] == LOCAL_OBJECT_STORE_BYTES
    monkeypatch.setenv(HA_PROXY_ENV, "0")  # the user's choice stands
    start_ray(num_cpus=2)
    assert os.environ[HA_PROXY_ENV] == "0"
    monkeypatch.delenv(HA_PROXY_ENV)
    start_ray(address="ray://head:10001")  # a cluster of one's own: its nodes' environment decides
    assert HA_PROXY_ENV not in os.environ and calls[-1]["address"] == "ray://head:10001"
