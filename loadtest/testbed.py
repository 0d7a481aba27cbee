"""Edge and cloud on two hosts: network namespaces joined by a veth pair, the edge's uplink shaped by ``tbf``.

Run as root. Three point-to-point links, each a veth pair with a /30:

    root ns (load generator) --lan--  edge ns  ==wan (tbf on the edge's side)==  cloud ns
    root ns ------------------mgmt-------------------------------------------- cloud ns

* **wan**: the robot's radio between the edge box and the cloud. The edge reaches the cloud only through it;
  ``tc qdisc ... tbf`` on the edge's end limits the uplink (frames go up; answers are small JSON). There is
  no ``netem`` here, so latency comes from real serialization and real queuing in the token bucket.
* **lan**: the camera beside the edge box; the load generator drives the edge over it, unshaped.
* **mgmt**: readiness checks and the slow reference pass, unshaped, so that neither touches the wan.

Everything is torn down on exit from :func:`testbed`, on an exception, on Ctrl-C and on SIGTERM: the
services are stopped, the namespaces deleted (which destroys their veth ends) and the root-side ends
deleted too. ``cleanup()`` removes whatever a killed run left behind (names start with ``ectb``).
Addresses: 10.213.N.0/30 (wan), 10.214.N.0/30 (lan), 10.215.N.0/30 (mgmt) for testbed number N.
"""

from __future__ import annotations

import contextlib
import os
import re
import signal
import subprocess
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from serving.certs import SiteCerts

__all__ = ["PREFIX", "Testbed", "TestbedError", "cleanup", "leftovers", "testbed"]

PREFIX = "ectb"


class TestbedError(RuntimeError):
    """The testbed could not be set up (not root, iproute2 missing, a command failed)."""


def _run(*cmd: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    p = subprocess.run(cmd, capture_output=True, text=True)
    if check and p.returncode != 0:
        raise TestbedError(f"{' '.join(cmd)}: {p.stderr.strip() or p.stdout.strip() or f'exit {p.returncode}'}")
    return p


def _namespaces() -> list[str]:
    out = _run("ip", "netns", "list", check=False).stdout
    return [line.split()[0] for line in out.splitlines() if line.strip()]


def _links() -> list[str]:
    out = _run("ip", "-o", "link", "show", check=False).stdout
    return [m.group(1) for m in re.finditer(r"^\d+:\s+([^:@\s]+)", out, re.M)]


def leftovers(n: int | None = None) -> dict[str, list[str]]:
    """Namespaces and root-side links of testbed ``n`` (default: of every testbed) that still exist."""
    ns_re = re.compile(rf"{PREFIX}{n if n is not None else r'[0-9]+'}-(cloud|edge)$")
    link_re = re.compile(rf"{PREFIX}{n if n is not None else r'[0-9]+'}[a-z]{{2}}$")
    return {"namespaces": [x for x in _namespaces() if ns_re.match(x)],
            "links": [x for x in _links() if link_re.match(x)]}


def cleanup(n: int | None = None) -> dict[str, list[str]]:
    """Delete the namespaces and links of testbed ``n`` (default: every testbed); returns what was removed."""
    found = leftovers(n)
    for ns in found["namespaces"]:
        for pid in _run("ip", "netns", "pids", ns, check=False).stdout.split():
            with contextlib.suppress(ProcessLookupError, ValueError):
                os.kill(int(pid), signal.SIGKILL)
        _run("ip", "netns", "del", ns, check=False)
    for link in found["links"]:
        _run("ip", "link", "del", link, check=False)
    return found


def check_root() -> None:
    if os.geteuid() != 0:
        raise TestbedError("the testbed needs root (network namespaces, veth pairs and tc)")
    if _run("ip", "-V", check=False).returncode != 0 or _run("tc", "-V", check=False).returncode != 0:
        raise TestbedError("the testbed needs iproute2's ip and tc")


@dataclass
class Testbed:
    """One testbed: names, addresses, and the operations the experiments use."""

    n: int
    procs: list[subprocess.Popen[bytes]] = field(default_factory=list)
    cloud_env: dict[str, str] = field(default_factory=dict)
    logs: Path | None = None
    #: the site's certificates when the services serve HTTPS (:meth:`start` with ``certs``); None: plain HTTP
    certs: SiteCerts | None = None

    # names (interface names must stay under 16 characters)
    @property
    def cloud_ns(self) -> str:
        return f"{PREFIX}{self.n}-cloud"

    @property
    def edge_ns(self) -> str:
        return f"{PREFIX}{self.n}-edge"

    @property
    def wan_edge(self) -> str:
        return f"{PREFIX}{self.n}we"

    @property
    def wan_cloud(self) -> str:
        return f"{PREFIX}{self.n}wc"

    def ip(self, link: str, host: int) -> str:
        octet = {"wan": 213, "lan": 214, "mgmt": 215}[link]
        return f"10.{octet}.{self.n}.{host}"

    @property
    def addresses(self) -> tuple[str, ...]:
        """The services' addresses, the names their HTTPS certificates must carry
        (``make_certs(..., server_names=tb.addresses)``)."""
        return self.ip("wan", 1), self.ip("mgmt", 2), self.ip("lan", 2)

    @property
    def scheme(self) -> str:
        return "http" if self.certs is None else "https"

    @property
    def cloud_wan_url(self) -> str:
        """The cloud as the edge sees it: across the shaped wan."""
        return f"{self.scheme}://{self.ip('wan', 1)}:8001"

    @property
    def cloud_url(self) -> str:
        """The cloud over the management link (readiness, reference pass)."""
        return f"{self.scheme}://{self.ip('mgmt', 2)}:8001"

    @property
    def edge_url(self) -> str:
        """The edge over the lan (the load generator's side)."""
        return f"{self.scheme}://{self.ip('lan', 2)}:8000"

    @property
    def verify(self) -> Any:
        """httpx's ``verify`` for clients of the services (the site's CA when they serve HTTPS)."""
        from serving.http import ca_context

        return ca_context(None if self.certs is None else self.certs.ca)

    def _pair(self, a: str, a_ns: str | None, b: str, b_ns: str, a_ip: str, b_ip: str) -> None:
        _run("ip", "link", "add", a, "type", "veth", "peer", "name", b)
        if a_ns is not None:
            _run("ip", "link", "set", a, "netns", a_ns)
        _run("ip", "link", "set", b, "netns", b_ns)
        ex_a = ("ip", "netns", "exec", a_ns) if a_ns else ()
        _run(*ex_a, "ip", "addr", "add", f"{a_ip}/30", "dev", a)
        _run(*ex_a, "ip", "link", "set", a, "up")
        _run("ip", "netns", "exec", b_ns, "ip", "addr", "add", f"{b_ip}/30", "dev", b)
        _run("ip", "netns", "exec", b_ns, "ip", "link", "set", b, "up")

    def up(self) -> None:
        for ns in (self.cloud_ns, self.edge_ns):
            _run("ip", "netns", "add", ns)
            _run("ip", "netns", "exec", ns, "ip", "link", "set", "lo", "up")
        self._pair(self.wan_cloud, self.cloud_ns, self.wan_edge, self.edge_ns, self.ip("wan", 1), self.ip("wan", 2))
        self._pair(f"{PREFIX}{self.n}lr", None, f"{PREFIX}{self.n}le", self.edge_ns, self.ip("lan", 1),
                   self.ip("lan", 2))
        self._pair(f"{PREFIX}{self.n}mr", None, f"{PREFIX}{self.n}mc", self.cloud_ns, self.ip("mgmt", 1),
                   self.ip("mgmt", 2))

    def down(self) -> None:
        """Stop the services, delete the namespaces and links; wait until they are gone."""
        from serving.local import stop_process

        for p in reversed(self.procs):
            with contextlib.suppress(Exception):
                stop_process(p, timeout=10)
        self.procs.clear()
        cleanup(self.n)  # what is left in the namespaces is killed with them
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and self.exists():
            time.sleep(0.05)

    def exists(self) -> bool:
        lo = leftovers(self.n)
        return bool(lo["namespaces"] or lo["links"])

    # -- the link ----------------------------------------------------------------------------------------

    def shape(self, rate: str | None, *, burst: str = "32kbit", latency: str = "500ms") -> None:
        """Limit the edge's uplink to ``rate`` (tc syntax: ``2mbit``, ``500kbit``); ``None`` lifts the limit."""
        ex = ("ip", "netns", "exec", self.edge_ns)
        if rate is None:
            _run(*ex, "tc", "qdisc", "del", "dev", self.wan_edge, "root", check=False)
            return
        _run(*ex, "tc", "qdisc", "replace", "dev", self.wan_edge, "root", "tbf", "rate", rate, "burst", burst,
             "latency", latency)

    def qdisc(self) -> str:
        return _run("ip", "netns", "exec", self.edge_ns, "tc", "qdisc", "show", "dev", self.wan_edge).stdout.strip()

    def set_link(self, up: bool) -> None:
        """Cut (``up=False``) or restore the wan, from the edge's side."""
        _run("ip", "netns", "exec", self.edge_ns, "ip", "link", "set", self.wan_edge, "up" if up else "down")

    @contextlib.contextmanager
    def capture(self, path: str | Path, *, port: int = 8001, timeout: float = 10.0) -> Iterator[Path]:
        """Record every packet of TCP ``port`` on the wan (``tcpdump`` on the edge's end, whole packets) into
        the pcap file ``path`` while the block runs: what an eavesdropper on the robot's radio link sees."""
        import shutil

        exe = shutil.which("tcpdump")
        if exe is None:
            raise TestbedError("tcpdump is not installed (apt-get install tcpdump)")
        path = Path(path)
        # --immediate-mode: packets are written as they come, none waits in a buffer when the capture stops
        proc = subprocess.Popen(["ip", "netns", "exec", self.edge_ns, exe, "-i", self.wan_edge, "-s", "0", "-U",
                                 "--immediate-mode", "-n", "-w", str(path), "tcp", "port", str(port)],
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        assert proc.stderr is not None
        deadline = time.monotonic() + timeout
        banner = b""
        while b"listening on" not in banner:  # tcpdump says so once the capture is armed
            if proc.poll() is not None or time.monotonic() > deadline:
                proc.kill()
                raise TestbedError(f"tcpdump did not start: {(banner + proc.stderr.read()).decode(errors='replace')}")
            banner += os.read(proc.stderr.fileno(), 4096)
        try:
            yield path
        finally:
            proc.send_signal(signal.SIGINT)  # flushes and closes the file
            try:
                proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()

    # -- the services ------------------------------------------------------------------------------------

    def start(self, *, logs: str | Path, edge_env: Mapping[str, str] | None = None,
              cloud_env: Mapping[str, str] | None = None, startup_timeout: float = 180.0,
              log_level: str = "info", certs: SiteCerts | None = None) -> str:
        """Start the cloud in its namespace, then the edge in its own; returns the cloud's token.

        With ``certs`` (made with ``server_names=self.addresses``) both serve HTTPS with their ``cloud-https``
        and ``edge-https`` certificates, and the edge verifies the cloud against the site's CA."""
        import secrets
        import sys

        from serving.local import https_env, wait_ready

        logs = Path(logs)
        logs.mkdir(parents=True, exist_ok=True)
        token = secrets.token_urlsafe(24)
        self.certs = certs
        tls_c, tls_e = https_env(certs)
        cenv = {"EDGECLOUD_CLOUD_TOKEN": token, "EDGECLOUD_CLOUD_HOST": "0.0.0.0", "EDGECLOUD_CLOUD_PORT": "8001",
                "EDGECLOUD_CLOUD_LOG_LEVEL": log_level, **tls_c, **(cloud_env or {})}
        eenv = {"EDGECLOUD_EDGE_CLOUD_URL": self.cloud_wan_url, "EDGECLOUD_EDGE_CLOUD_TOKEN": token,
                "EDGECLOUD_EDGE_HOST": "0.0.0.0", "EDGECLOUD_EDGE_PORT": "8000", "EDGECLOUD_EDGE_LOG_LEVEL": log_level,
                **tls_e, **(edge_env or {})}
        self.logs, self.cloud_env = logs, cenv
        wait_ready(f"{self.cloud_url}/readyz", startup_timeout, self.start_cloud(), verify=self.verify)
        with open(logs / "edge.log", "ab") as log:  # the child keeps its own descriptor
            edge = subprocess.Popen(["ip", "netns", "exec", self.edge_ns, sys.executable, "-m", "edge_client"],
                                    env={**os.environ, **eenv}, stdout=log, stderr=subprocess.STDOUT)
        self.procs.append(edge)
        wait_ready(f"{self.edge_url}/readyz", startup_timeout, edge, verify=self.verify)
        return token

    def start_cloud(self) -> subprocess.Popen[bytes]:
        """(Re)start the cloud with the settings of :meth:`start`; it becomes ``procs[0]``."""
        import sys

        assert self.logs is not None, "start() first"
        with open(self.logs / "cloud.log", "ab") as log:
            p = subprocess.Popen(["ip", "netns", "exec", self.cloud_ns, sys.executable, "-m", "cloud_server"],
                                 env={**os.environ, **self.cloud_env}, stdout=log, stderr=subprocess.STDOUT)
        if self.procs and self.procs[0].poll() is not None:
            self.procs[0] = p  # replaces a cloud that was killed
        else:
            self.procs.insert(0, p)
        return p

    def kill_cloud(self) -> None:
        """SIGKILL the cloud process (a crash, not a shutdown)."""
        self.procs[0].kill()
        self.procs[0].wait()


def _free_index() -> int:
    taken = {int(m.group(1)) for n in _namespaces() if (m := re.match(rf"{PREFIX}(\d+)-", n))}
    for n in range(1, 250):
        if n not in taken:
            return n
    raise TestbedError("no free testbed number (250 testbeds exist?)")


@contextlib.contextmanager
def testbed(n: int | None = None) -> Iterator[Testbed]:
    """A testbed, set up and (whatever happens) torn down. SIGTERM is turned into an exception for the
    duration, so that ``kill`` tears down as Ctrl-C does."""
    check_root()
    tb = Testbed(_free_index() if n is None else n)

    def on_term(signum: int, frame: Any) -> None:
        raise SystemExit(128 + signum)

    previous = signal.signal(signal.SIGTERM, on_term)
    try:
        tb.up()
        yield tb
    finally:
        try:
            tb.down()
        finally:
            signal.signal(signal.SIGTERM, previous)


def parse_rate(rate: str) -> float:
    """A tc rate in bits per second: ``parse_rate('2mbit') == 2e6``."""
    m = re.fullmatch(r"(\d+(?:\.\d+)?)\s*(kbit|mbit|gbit|bit)", rate.strip().lower())
    if not m:
        raise ValueError(f"rate {rate!r}: use tc's syntax, e.g. 500kbit, 2mbit, 1gbit")
    return float(m.group(1)) * {"bit": 1, "kbit": 1e3, "mbit": 1e6, "gbit": 1e9}[m.group(2)]


def rates_in_order(rates: Sequence[str]) -> list[str]:
    """Generous to tight."""
    return sorted(rates, key=parse_rate, reverse=True)
