"""The compose stack for real (``make compose-test``): images built, the site's certificates and robot tokens
made (``make certs``), docker-compose.yml brought up on podman with TLS on every link, frames to the edge's
REST endpoint with a robot's token, the robot and loadtest profiles, the cloud killed mid-stream and
restarted, everything torn down also on failure. Prints the time of every step and the image sizes.

Skipped, with the reason, where podman, docker-compose, debootstrap or runc is not installed or podman
cannot run containers; ``.ci/run`` installs them when Debian's packages are reachable.
"""

from __future__ import annotations

import json
import os
import secrets
import subprocess
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import httpx
import pytest

from loadtest.containers import (
    BASE_IMAGE,
    Compose,
    HealthPump,
    build_base,
    build_images,
    image_size_mb,
    missing_tools,
    podman_env,
    podman_service,
    stack_env,
)

pytestmark = pytest.mark.compose

EDGE = "https://127.0.0.1:8000"
EDGE_ADMIN = "https://127.0.0.1:9000"
CLOUD = "https://127.0.0.1:8001"
CLOUD_ADMIN = "https://127.0.0.1:9001"
CLOUD_RAY = "https://127.0.0.1:8002"


def _skip_reason() -> str | None:
    missing = missing_tools()
    if missing:
        return f"the compose suite needs {', '.join(missing)} (apt-get install {' '.join(missing)})"
    if os.geteuid() != 0:
        return "the compose suite runs rootful podman: run it as root"
    r = subprocess.run(["podman", "info"], env=podman_env(), capture_output=True, text=True)
    if r.returncode != 0:
        return f"podman cannot run here: {r.stderr.strip()[-300:]}"
    return None


class Steps:
    """Times each step and prints them, with the image sizes, as a table at the end."""

    def __init__(self) -> None:
        self.rows: list[tuple[str, float]] = []
        self.notes: list[str] = []

    @contextmanager
    def __call__(self, name: str) -> Iterator[None]:
        t = time.perf_counter()
        yield
        self.rows.append((name, time.perf_counter() - t))
        print(f"[compose-test] {name}: {self.rows[-1][1]:.1f} s", flush=True)

    def report(self) -> str:
        w = max(len(n) for n, _ in self.rows) if self.rows else 10
        lines = ["", "compose-test steps"] + [f"  {n:<{w}}  {s:7.1f} s" for n, s in self.rows] + self.notes
        return "\n".join(lines)


def _frame() -> bytes:
    from loadtest.stream import generated_stream

    return generated_stream(1, seed=3).frames[0].data


class Site:
    """The site's secrets (make certs) as the test's clients use them: the CA, a robot's token."""

    def __init__(self, folder: Path) -> None:
        from serving.auth import read_token_file
        from serving.certs import make_certs
        from serving.http import ca_context

        self.certs = make_certs(folder, group_readable=True)
        self.verify = ca_context(self.certs.ca)
        self.robot_token = read_token_file(self.certs.robot_tokens)["robot1"].get_secret_value()
        self.headers = {"authorization": f"Bearer {self.robot_token}"}

    def client(self, **kw: object) -> httpx.Client:
        return httpx.Client(verify=self.verify, timeout=30, headers=self.headers, **kw)  # type: ignore[arg-type]


SITE: Site


def _infer(client: httpx.Client, frame: bytes, **params: str) -> dict:
    r = client.post(f"{EDGE}/v1/infer", content=frame, headers={"content-type": "image/png"}, params=params)
    assert r.status_code == 200, r.text
    return r.json()


@pytest.mark.skipif(_skip_reason() is not None, reason=str(_skip_reason()))
@pytest.mark.timeout(5400)  # the base image and five images built from nothing take most of it
def test_the_compose_stack_end_to_end(tmp_path):
    steps = Steps()
    with steps("base image (debootstrap, podman import; skipped when present)"):
        build_base()
    with steps("images: zenoh, cloud, cloud-ray, edge, loadtest"):
        builds = build_images()
    steps.notes.append(f"  {BASE_IMAGE}: {image_size_mb(BASE_IMAGE):.0f} MB")
    steps.notes += [f"  {b.image}: built in {b.seconds:.0f} s, {b.size_mb:.0f} MB" for b in builds]
    runs = tmp_path / "runs"
    runs.mkdir()
    os.chown(runs, 10001, 10001)  # the loadtest image runs as the edgecloud user (uid 10001)
    token = secrets.token_hex(16)
    frame = _frame()
    global SITE
    with steps("make certs (the site's CA, certificates, robot tokens)"):
        SITE = Site(tmp_path / "certs")
    with podman_service(tmp_path) as docker_host:
        compose = Compose(docker_host, stack_env(token, runs, SITE.certs.folder))
        try:
            with HealthPump(interval=2.0):
                _run_stack(compose, steps, frame, runs)
        except BaseException:
            (tmp_path / "compose.log").write_text(compose.logs())
            print(compose.logs()[-6000:])
            raise
        finally:
            with steps("docker-compose down"):
                compose("--profile", "ray", "down", "--remove-orphans", "--timeout", "10", check=False)
            left = subprocess.run(["podman", "ps", "-aq", "--filter", "label=com.docker.compose.project=edgecloud"],
                                  env=podman_env(), capture_output=True, text=True).stdout.split()
            if left:
                subprocess.run(["podman", "rm", "-f", *left], env=podman_env(), capture_output=True)
            print(steps.report(), flush=True)
    assert not left, f"containers left after down: {left}"


def _run_stack(compose: Compose, steps: Steps, frame: bytes, runs: Path) -> None:
    with steps("docker-compose up -d (zenoh, cloud, edge)"):
        compose("up", "-d", "--no-build")
    with steps("until cloud and edge are healthy"):
        compose.wait_healthy("cloud", "edge", timeout=300)
    user = subprocess.run(["podman", "exec", compose.container("edge"), "id", "-u"], env=podman_env(),
                          capture_output=True, text=True).stdout.strip()
    assert user == "10001", f"the edge runs as uid {user!r}, not the edgecloud user"

    with SITE.client() as client, steps("20 frames to the edge's REST endpoint, over HTTPS with a robot token"):
        answers = [_infer(client, frame) for _ in range(10)] + [_infer(client, frame, policy="slow")
                                                                for _ in range(10)]
        assert all(a["decision"]["policy"].startswith("selector") for a in answers[:10]), answers[0]["decision"]
        # the edge reached the cloud over HTTPS, verifying it against the site's CA
        assert all(a["model"] == "slow" and not a["degraded"] for a in answers[10:]), answers[10:]
        assert client.get(f"{CLOUD}/v1/infer").status_code in (401, 405)  # the published cloud port answers
        metrics = client.get(f"{EDGE_ADMIN}/metrics").text  # the admin port, on the host's loopback
        assert "edgecloud" in metrics
        assert client.get(f"{EDGE}/metrics").status_code == 404  # not on the inference port
        assert "edgecloud_cloud_requests_total" in client.get(f"{CLOUD_ADMIN}/metrics").text
        assert client.get(f"{CLOUD}/metrics").status_code == 404
    with httpx.Client(verify=SITE.verify, timeout=30) as anonymous, steps("without a token, without TLS"):
        r = anonymous.post(f"{EDGE}/v1/infer", content=frame, headers={"content-type": "image/png"})
        assert r.status_code == 401 and r.json()["error"]["code"] == "unauthorized", r.text
        for url in ("http://127.0.0.1:8000/readyz", "http://127.0.0.1:8001/readyz"):
            with pytest.raises(httpx.HTTPError):  # plain HTTP on a TLS port: the connection is dropped
                httpx.get(url, timeout=10)
        _zenoh_refuses_plain_tcp()
        logs = compose.logs()
        assert SITE.robot_token not in logs and compose.env["EDGECLOUD_CLOUD_TOKEN"] not in logs

    with steps("robot profile: 30 frames over Zenoh, as robot1 with its password"):
        r = compose("--profile", "robot", "run", "--rm", "robot", "edgecloud-robot", "--mode", "client",
                    "--connect", "tls/zenoh:7447", "--tls-root-ca", "/run/secrets/ca", "--robot", "robot1",
                    "--user", "robot1", "--password-file", "/run/secrets/zenoh_robot1", "--frames", "30", "--fps",
                    "10", "--quiet", timeout=600)
        summary = json.loads(r.stdout[r.stdout.index("{"):])
        # the edge answers every frame it does not replace by a newer one of the same robot (when it falls
        # behind it keeps the newest): nothing is lost without being counted
        zenoh = httpx.get(f"{EDGE_ADMIN}/v1/telemetry", timeout=30, verify=SITE.verify).json()["zenoh"]
        assert len(zenoh) == 1, zenoh
        (robot,) = zenoh.values()
        assert summary["frames_sent"] == robot["received"] == 30, (summary, robot)
        assert robot["processed"] + robot["dropped"] == 30 and robot["errors"] == 0, robot
        assert summary["answered"] == robot["processed"] >= 20, (summary, robot)
        steps.notes.append(f"  robot: {summary['answered']} of 30 frames answered over Zenoh, {robot['dropped']} "
                           "replaced by a newer frame while the edge was busy")

    with steps("loadtest profile: 24 frames per policy, report on the host"):
        compose("--profile", "loadtest", "run", "--rm", "loadtest", "edgecloud-loadtest", "run", "--edge",
                "https://edge:8000", "--cloud", "https://cloud:8001", "--ca", "/run/secrets/ca",
                "--robot-token-file", "/run/secrets/robot_tokens", "--frames", "24", "--out", "/runs/loadtest",
                "--quiet", timeout=900)
        report = json.loads((runs / "loadtest" / "report.json").read_text())
        assert {"fast", "slow", "random"} <= set(report["policies"]) and report["frames"] == 24
        assert (runs / "loadtest" / "cost_vs_loss.png").stat().st_uid == 10001  # written by the non-root user

    _kill_the_cloud_mid_stream(compose, steps, frame)
    _the_ray_profile(compose, steps, frame)


def _the_ray_profile(compose: Compose, steps: Steps, frame: bytes) -> None:
    """The cloud on Ray Serve (profile ray): two replicas answer on the published port with the plain cloud's
    API, and the edge, pointed at it, offloads to both."""
    token = compose.env["EDGECLOUD_CLOUD_TOKEN"]
    with steps("ray profile: docker-compose up -d cloud-ray, until healthy"):
        compose("--profile", "ray", "up", "-d", "--no-build", "cloud-ray")
        compose.wait_healthy("cloud-ray", timeout=400)
    with httpx.Client(timeout=30, verify=SITE.verify) as client, \
            steps("frames to cloud-ray's published port (HTTPS) until both replicas answered"):
        replicas = set()
        deadline = time.monotonic() + 120  # Serve's proxy learns of a replica a few seconds after it is up
        while len(replicas) < 2 and time.monotonic() < deadline:
            r = client.post(f"{CLOUD_RAY}/v1/infer", content=frame,
                            headers={"content-type": "image/png", "authorization": f"Bearer {token}"})
            assert r.status_code == 200 and r.json()["model"] == "slow", r.text[:300]
            replicas.add(r.json()["replica"])
        r = client.post(f"{CLOUD_RAY}/v1/infer", content=frame, headers={"content-type": "image/png"})
        assert r.status_code == 401 and r.json()["error"]["code"] == "unauthorized"
    assert len(replicas) == 2, replicas  # the profile's two replicas both serve
    ray_compose = Compose(compose.docker_host, {**compose.env, "EDGECLOUD_EDGE_CLOUD_URL": "https://cloud-ray:8001"})
    with steps("the edge recreated with EDGECLOUD_EDGE_CLOUD_URL=https://cloud-ray:8001, until healthy"):
        ray_compose("--profile", "ray", "up", "-d", "--no-build", "--no-deps", "edge")
        ray_compose.wait_healthy("edge", timeout=300)
    with SITE.client() as client, steps("frames with policy=slow through the edge to Ray Serve"):
        answers = [_infer(client, frame, policy="slow") for _ in range(20)]
        while len({a["slow"]["replica"] for a in answers if a["slow"]}) < 2 and len(answers) < 80:
            answers.append(_infer(client, frame, policy="slow"))
    assert all(a["model"] == "slow" and not a["degraded"] for a in answers), [a["degraded_reason"] for a in answers]
    served = {a["slow"]["replica"] for a in answers}
    assert served <= replicas and len(served) == 2, (served, replicas)
    steps.notes.append(f"  ray profile: replicas {sorted(replicas)} answered directly and through the edge")


def _kill_the_cloud_mid_stream(compose: Compose, steps: Steps, frame: bytes) -> None:
    """Stream frames that ask for the cloud; kill it; every request still answers (degraded), and after
    the restart the edge offloads again."""
    results: list[dict] = []
    errors: list[str] = []
    stop = threading.Event()

    def stream() -> None:
        with SITE.client() as client:
            while not stop.is_set():
                try:
                    r = client.post(f"{EDGE}/v1/infer", content=frame, params={"policy": "slow"},
                                    headers={"content-type": "image/png"})
                    if r.status_code != 200:
                        errors.append(f"{r.status_code} {r.text[:200]}")
                    else:
                        results.append({**r.json(), "t": time.monotonic()})
                except httpx.HTTPError as exc:
                    errors.append(repr(exc))
                time.sleep(0.05)

    worker = threading.Thread(target=stream, daemon=True)
    worker.start()
    try:
        _wait(lambda: sum(a["model"] == "slow" for a in results) >= 5, 60, "offloaded answers before the kill")
        cloud = compose.container("cloud")
        with steps("kill the cloud mid-stream, until answers degrade"):
            subprocess.run(["podman", "kill", cloud], env=podman_env(), check=True, capture_output=True)
            t_kill = time.monotonic()
            _wait(lambda: any(a["degraded"] for a in results if a["t"] > t_kill), 60, "a degraded answer")
        time.sleep(5)  # an outage of a few seconds, whatever the restart policy does meanwhile
        with steps("restart the cloud, until the edge offloads again"):
            running = subprocess.run(["podman", "inspect", "--format", "{{.State.Running}}", cloud],
                                     env=podman_env(), capture_output=True, text=True).stdout.strip() == "true"
            if not running:
                compose("start", "cloud")
            compose.wait_healthy("cloud", timeout=300)
            t_healthy = time.monotonic()
            _wait(lambda: any(a["model"] == "slow" for a in results if a["t"] > t_healthy), 120,
                  "an offloaded answer after the restart")
        t_degraded = min(a["t"] for a in results if a["t"] > t_kill and a["degraded"])
        t_back = min(a["t"] for a in results if a["t"] > t_degraded and a["model"] == "slow")
        time.sleep(2)
    finally:
        stop.set()
        worker.join(timeout=60)
    outage = [a for a in results if t_degraded <= a["t"] < t_back]
    degraded = [a for a in outage if a["degraded"]]
    local = [a for a in outage if not a["degraded"] and "unreachable" in a["decision"]["reason"]]
    steps.notes.append(
        f"  kill/restart: {len(results)} answers while streaming, {len(errors)} failed requests; first degraded "
        f"answer {t_degraded - t_kill:.1f} s after the kill, first offloaded one again {t_back - t_kill:.1f} s after "
        f"it ({len(outage)} answers between, all by the fast tier: {len(degraded)} degraded (the call failed), "
        f"{len(local)} decided locally while c_slow was infinite (the breaker open)); cloud restarted by "
        f"{'its restart policy' if running else 'the test'}, "
        f"healthy {t_healthy - t_kill:.1f} s after the kill")
    assert not errors, errors[:5]
    assert outage and all(a["model"] == "fast" for a in outage)
    assert degraded and all(a["degraded_reason"] for a in results if a["degraded"])
    assert len(degraded) + len(local) == len(outage), [a["decision"]["reason"] for a in outage][:5]


def _zenoh_refuses_plain_tcp() -> None:
    """The router's published port speaks TLS only, to the site's users: a plain tcp/ client cannot open a
    session, nor can a TLS client without a user's password or with a wrong one."""
    import zenoh

    from serving.zenoh_util import ZenohSettings, make_config, read_password_file

    with pytest.raises(zenoh.ZError):
        zenoh.open(make_config(ZenohSettings("client", connect=("tcp/127.0.0.1:7447",)))).close()
    tls = {"connect": ("tls/localhost:7447",), "tls_root_ca": SITE.certs.ca}
    with pytest.raises(zenoh.ZError):
        zenoh.open(make_config(ZenohSettings("client", **tls))).close()
    with pytest.raises(zenoh.ZError):
        zenoh.open(make_config(ZenohSettings("client", **tls, user="robot1", password="not-its-password"))).close()
    password = read_password_file(SITE.certs.zenoh_password("robot1"))
    # and a client that trusts the site's CA, as one of its users, can
    zenoh.open(make_config(ZenohSettings("client", **tls, user="robot1", password=password))).close()


def _wait(cond, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            raise TimeoutError(f"no {what} within {timeout:.0f} s")
        time.sleep(0.2)
