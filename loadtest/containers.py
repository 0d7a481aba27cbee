"""The compose stack on podman: a base image from Debian's packages, the images built with this host's pip
configuration, podman's Docker API for docker-compose, and the healthchecks that nobody else schedules.

    python -m loadtest.containers build      # the base image and the five images, timed, with their sizes
    python -m loadtest.containers up         # build, make certs, docker-compose up -d until edge and cloud are
                                             # healthy (EDGECLOUD_CLOUD_TOKEN set)
    python -m loadtest.containers down       # docker-compose down

What each piece is for, on a host without a Docker engine or an image registry (CI machines, this one):

* **podman** runs the containers (``deploy/containers.conf``: runc, cgroupfs, no default ulimits, events in
  a file), and ``podman system service`` serves the Docker API on a unix socket that ``docker-compose``
  drives (``DOCKER_HOST``).
* **The base image** comes from ``deploy/base-image.sh`` (debootstrap: Debian's python3), not a registry.
* **The images** are built by ``podman build`` with the host network and the host's pip configuration
  (its index, extra indexes, wheel folders, constraints and CA bundle, mounted read-only into the build),
  so that pip inside the build finds what pip outside finds; users build with ``docker compose build``
  and PyTorch's CPU index instead. The compose file names the images, so ``up --no-build`` runs these.
* **Healthchecks**: podman schedules them with systemd timers; without systemd a container stays
  "starting" forever and ``depends_on: service_healthy`` never fires. :class:`HealthPump` runs
  ``podman healthcheck run`` for every running container that has one, every few seconds.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

__all__ = ["ROOT", "TARGETS", "Compose", "HealthPump", "ImageBuild", "build_base", "build_images",
           "host_pip_config", "missing_tools", "podman_service"]

ROOT = Path(__file__).resolve().parents[1]
CONF = ROOT / "deploy" / "containers.conf"
BASE_IMAGE = "localhost/edgecloud-base:bookworm"
TARGETS = ("zenoh", "cloud", "cloud-ray", "edge", "loadtest")
TOOLS = ("podman", "docker-compose", "debootstrap", "runc")


def podman_env(env: Mapping[str, str] | None = None) -> dict[str, str]:
    """The environment for podman on this kind of host: ``CONTAINERS_CONF`` unless the caller set one."""
    out = dict(os.environ if env is None else env)
    out.setdefault("CONTAINERS_CONF", str(CONF))
    return out


def missing_tools() -> list[str]:
    """The tools of the stack that are not installed (empty when it can run here)."""
    return [t for t in TOOLS if shutil.which(t) is None]


def _run(cmd: Sequence[str], *, env: Mapping[str, str] | None = None, timeout: float = 3600,
         cwd: Path = ROOT, quiet: bool = False) -> subprocess.CompletedProcess[str]:
    """Run ``cmd``; on failure raise with its last lines of output (the build logs are long)."""
    r = subprocess.run(list(cmd), env=podman_env(env), cwd=cwd, text=True, timeout=timeout,
                       stdout=subprocess.PIPE, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    if not quiet and r.stdout:
        sys.stderr.write(r.stdout[-4000:] if r.returncode else "")
    if r.returncode != 0:
        tail = "\n".join(r.stdout.splitlines()[-40:])
        raise RuntimeError(f"{' '.join(cmd[:4])} ... exited {r.returncode}:\n{tail}")
    return r


def build_base(name: str = BASE_IMAGE) -> float:
    """``deploy/base-image.sh``: the debootstrapped base (skipped when it exists); returns its seconds."""
    t = time.perf_counter()
    _run(["bash", str(ROOT / "deploy" / "base-image.sh"), name], timeout=1800)
    return time.perf_counter() - t


@dataclass(frozen=True)
class PipConfig:
    """This host's pip configuration, ready to be mounted into a build: a ``pip.conf`` and the paths it
    names (wheel folders, ``file://`` indexes, the constraint file, the CA bundle)."""

    conf: str
    paths: tuple[str, ...]
    index_url: str


def host_pip_config(python: str = sys.executable) -> PipConfig:
    """What ``pip config list`` and the ``PIP_*`` environment say, as one ``[global]`` section."""
    r = subprocess.run([python, "-m", "pip", "config", "list"], capture_output=True, text=True, check=True)
    values: dict[str, str] = {}
    for line in r.stdout.splitlines():
        key, _, value = line.partition("=")
        name = key.split(".", 1)[-1].strip()
        if name and value:
            values[name] = value.strip().strip("'\"")
    for key, value in os.environ.items():
        if key.startswith("PIP_") and key not in ("PIP_NO_CACHE_DIR", "PIP_DISABLE_PIP_VERSION_CHECK"):
            values[key[4:].lower().replace("_", "-")] = value
    keep = ("index-url", "extra-index-url", "find-links", "constraint", "cert", "default-timeout")
    conf = "[global]\n" + "".join(f"{k} = {values[k]}\n" for k in keep if k in values)
    paths: set[str] = set()
    for k in ("extra-index-url", "find-links", "constraint", "cert", "index-url"):
        for item in values.get(k, "").split():
            p = item.removeprefix("file://")
            if p.startswith("/"):
                path = Path(p)
                # an index's root is the folder above .../simple (its files sit beside it)
                paths.add(str(path.parent if path.name == "simple" else path))
    return PipConfig(conf, tuple(sorted(p for p in paths if Path(p).exists())),
                     values.get("index-url", "https://pypi.org/simple"))


@dataclass(frozen=True)
class ImageBuild:
    target: str
    image: str
    seconds: float
    size_mb: float


def image_size_mb(image: str) -> float:
    r = _run(["podman", "image", "inspect", "--format", "{{.Size}}", image], quiet=True)
    return int(r.stdout.strip()) / 1e6


def build_images(targets: Sequence[str] = TARGETS, *, base: str = BASE_IMAGE, prefix: str = "edgecloud",
                 tag: str = "latest", pip: PipConfig | None = None) -> list[ImageBuild]:
    """``podman build`` of each target of ``deploy/Dockerfile`` on ``base`` with the host's pip
    configuration (the build's pip sees what the host's sees; torch comes from the host's index)."""
    pip = pip or host_pip_config()
    out = []
    with tempfile.TemporaryDirectory() as tmp:
        conf = Path(tmp) / "pip.conf"
        conf.write_text(pip.conf)
        mounts = [f"--volume={conf}:/etc/pip.conf:ro"] + [f"--volume={p}:{p}:ro" for p in pip.paths]
        for target in targets:
            image = f"{prefix}-{target}:{tag}"
            t = time.perf_counter()
            _run(["podman", "build", "--format=docker", "--network=host", "--file", str(ROOT / "deploy" / "Dockerfile"),
                  "--target", target, "--tag", image, "--build-arg", f"BASE_IMAGE={base}",
                  "--build-arg", f"TORCH_INDEX_URL={pip.index_url}", *mounts, str(ROOT)], timeout=3600)
            out.append(ImageBuild(target, image, time.perf_counter() - t, image_size_mb(image)))
    return out


@contextmanager
def podman_service(folder: Path) -> Iterator[str]:
    """``podman system service`` on a unix socket in ``folder``; yields the ``DOCKER_HOST`` for it."""
    sock, log_path = folder / "podman.sock", folder / "podman-service.log"
    with open(log_path, "w") as log:
        proc = subprocess.Popen(["podman", "system", "service", "--time=0", f"unix://{sock}"], env=podman_env(),
                                stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        try:
            deadline = time.monotonic() + 30
            while not sock.exists():
                if proc.poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError(f"podman system service did not start: {log_path.read_text()[-2000:]}")
                time.sleep(0.1)
            yield f"unix://{sock}"
        finally:
            proc.terminate()
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


class HealthPump:
    """Run ``podman healthcheck run`` on every running container with a healthcheck, every ``interval``
    seconds, on a thread of its own (podman leaves the scheduling to systemd, absent here)."""

    def __init__(self, interval: float = 2.0) -> None:
        self.interval = interval
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="healthpump", daemon=True)

    def __enter__(self) -> HealthPump:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=30)

    def _loop(self) -> None:
        while not self._stop.wait(self.interval):
            r = subprocess.run(["podman", "ps", "--format", "json"], env=podman_env(), capture_output=True, text=True)
            try:
                running = json.loads(r.stdout or "[]")
            except ValueError:
                continue
            for c in running:
                # containers with a healthcheck show a status in parentheses: "Up 3 seconds (starting)"
                if "(" in str(c.get("Status", "")):
                    subprocess.run(["podman", "healthcheck", "run", c["Id"]], env=podman_env(),
                                   capture_output=True, timeout=30)


@dataclass
class Compose:
    """``docker-compose`` against podman's API, on the repository's ``docker-compose.yml``."""

    docker_host: str
    env: dict[str, str] = field(default_factory=dict)
    project: str = "edgecloud"
    file: Path = ROOT / "docker-compose.yml"

    def _env(self) -> dict[str, str]:
        return podman_env({**os.environ, "DOCKER_HOST": self.docker_host, **self.env})

    def __call__(self, *args: str, timeout: float = 900, check: bool = True) -> subprocess.CompletedProcess[str]:
        cmd = ["docker-compose", "--ansi", "never", "--project-name", self.project, "--file", str(self.file), *args]
        r = subprocess.run(cmd, env=self._env(), cwd=self.file.parent, capture_output=True, text=True,
                           timeout=timeout, stdin=subprocess.DEVNULL)
        if check and r.returncode != 0:
            raise RuntimeError(f"docker-compose {' '.join(args)} exited {r.returncode}:\n{r.stdout[-3000:]}\n"
                               f"{r.stderr[-3000:]}")
        return r

    def container(self, service: str) -> str:
        """The container of ``service`` (the first, when scaled)."""
        r = self("ps", "-q", service)
        ids = r.stdout.split()
        if not ids:
            raise RuntimeError(f"no container for {service}")
        return ids[0]

    def health(self, service: str) -> str:
        r = subprocess.run(["podman", "inspect", "--format", "{{.State.Health.Status}}", self.container(service)],
                           env=podman_env(), capture_output=True, text=True)
        return r.stdout.strip()

    def wait_healthy(self, *services: str, timeout: float = 300) -> float:
        t0 = time.monotonic()
        while True:
            states = {s: self.health(s) for s in services}
            if all(v == "healthy" for v in states.values()):
                return time.monotonic() - t0
            if time.monotonic() - t0 > timeout:
                raise TimeoutError(f"not healthy after {timeout:.0f} s: {states}")
            time.sleep(1.0)

    def logs(self) -> str:
        return self("logs", "--no-color", "--tail", "200", check=False).stdout


def stack_env(token: str, runs: Path, certs: Path, *, gid: int | None = None, prefix: str = "edgecloud",
              tag: str = "latest") -> dict[str, str]:
    """The compose variables for a stack of the images :func:`build_images` made, with the site's secrets in
    ``certs`` (what ``make certs`` made there, keys readable by the group ``gid``: by default the folder's)."""
    return {"EDGECLOUD_CLOUD_TOKEN": token, "EDGECLOUD_IMAGE_PREFIX": prefix, "EDGECLOUD_IMAGE_TAG": tag,
            "EDGECLOUD_ZENOH_IMAGE": f"{prefix}-zenoh:{tag}", "EDGECLOUD_RUNS": str(runs),
            "EDGECLOUD_CERTS": str(certs), "EDGECLOUD_GID": str(certs.stat().st_gid if gid is None else gid)}


def _report(builds: Sequence[ImageBuild], base_s: float) -> str:
    lines = [f"base image {BASE_IMAGE}: {base_s:.0f} s ({image_size_mb(BASE_IMAGE):.0f} MB)"]
    lines += [f"{b.image:<28} built in {b.seconds:6.0f} s, {b.size_mb:7.0f} MB" for b in builds]
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m loadtest.containers", description=__doc__.split("\n\n")[0])
    p.add_argument("command", choices=("build", "up", "down"))
    p.add_argument("--base", default=BASE_IMAGE, help="the base image (made by deploy/base-image.sh if missing)")
    args = p.parse_args(argv)
    missing = missing_tools()
    if missing:
        print(f"containers: error: not installed: {', '.join(missing)} (apt-get install {' '.join(missing)})",
              file=sys.stderr)
        return 2
    try:
        if args.command in ("build", "up"):
            base_s = build_base(args.base) if args.base == BASE_IMAGE else 0.0
            print(_report(build_images(base=args.base), base_s))
        if args.command in ("up", "down"):
            from serving.certs import make_certs

            token = os.environ.get("EDGECLOUD_CLOUD_TOKEN")
            if not token:
                print("containers: error: set EDGECLOUD_CLOUD_TOKEN to a secret (openssl rand -hex 24)",
                      file=sys.stderr)
                return 2
            certs = make_certs(ROOT / "certs", group_readable=True).folder  # make certs: kept while valid
            folder = Path(tempfile.mkdtemp(prefix="edgecloud-podman-"))
            with podman_service(folder) as host:
                compose = Compose(host, stack_env(token, ROOT / "runs", certs))
                if args.command == "down":
                    compose("down", "--remove-orphans")
                    return 0
                with HealthPump():
                    compose("up", "-d", "--no-build")
                    took = compose.wait_healthy("cloud", "edge")
                print(f"edge https://127.0.0.1:8000 and cloud https://127.0.0.1:8001 healthy after {took:.0f} s "
                      f"(CA {certs}/ca.pem, robot tokens {certs}/robot-tokens.txt; Zenoh on tls/localhost:7447 "
                      f"for the users of {certs}/zenoh-users.txt); healthchecks are not scheduled "
                      "without systemd: run `podman healthcheck run` yourself, or watch /readyz")
    except (RuntimeError, TimeoutError, subprocess.SubprocessError) as exc:
        print(f"containers: error: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
