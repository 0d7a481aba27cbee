"""Real Zenoh sessions for tests: a secured site (certificates, users, the generated ACL), sessions that are
always closed, and sinks that a test waits on (with a timeout) instead of sleeping."""

from __future__ import annotations

import contextlib
import shutil
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
from pydantic import SecretStr

from serving.certs import SiteCerts, make_certs
from serving.local import free_port
from serving.zenoh_acl import site_acl, write_acl
from serving.zenoh_util import ZenohSettings, make_config

NO_OPENSSL = "openssl is not installed: the TLS tests make their certificates with it"
needs_openssl = pytest.mark.skipif(shutil.which("openssl") is None, reason=NO_OPENSSL)

#: The site of the tests: two robots, an edge, the cloud and a telemetry observer, each with its password.
PASSWORDS = {"robot1": "pw-robot1-7d1e", "robot2": "pw-robot2-c3a9", "edge": "pw-edge-51f0", "cloud": "pw-cloud-e8b2",
             "ops": "pw-ops-0a6c"}


def write_site(folder: Path) -> tuple[Path, Path]:
    """The router's user dictionary and the generated ACL of the test site, in ``folder``."""
    folder.mkdir(parents=True, exist_ok=True)
    dictionary = folder / "users.txt"
    dictionary.write_text("".join(f"{u}:{p}\n" for u, p in PASSWORDS.items()))
    acl = folder / "acl.json5"
    write_acl(acl, site_acl(["robot1", "robot2"], observers=["ops"]), header="the test site")
    return dictionary, acl


def certs_in(folder: Path) -> SiteCerts:
    """The site's CA, router and client certificates (``make certs``), or a skip without openssl."""
    if shutil.which("openssl") is None:
        pytest.skip(NO_OPENSSL)
    return make_certs(folder, clients=["edge", "cloud", "robot1", "robot2"])


def client(endpoint: str, user: str | None = None, *, password: str | None = None, **tls: Any) -> ZenohSettings:
    """A client of ``endpoint`` as ``user`` (its site password unless ``password`` is given)."""
    pw = password if password is not None else PASSWORDS.get(user or "")
    return ZenohSettings("client", connect=(endpoint,), user=user,
                         password=SecretStr(pw) if user is not None and pw is not None else None, **tls)


def tcp_endpoint() -> str:
    return f"tcp/127.0.0.1:{free_port()}"


def tls_endpoint() -> str:
    """A ``tls/localhost`` endpoint: the name the router's certificate carries."""
    return f"tls/localhost:{free_port()}"


@contextlib.contextmanager
def session(settings: ZenohSettings) -> Iterator[Any]:
    """An open session, closed on the way out whatever happens (an open one hangs the process at exit)."""
    import zenoh

    s = zenoh.open(make_config(settings))
    try:
        yield s
    finally:
        s.close()


def refused(settings: ZenohSettings) -> bool:
    """Whether a client's session fails to open (zenoh's client gives up at once when no router takes it)."""
    import zenoh

    try:
        s = zenoh.open(make_config(settings))
    except zenoh.ZError:
        return True
    s.close()
    return False


@dataclass
class Sink:
    """The payloads of every sample a subscriber got (zenoh's threads append; tests wait)."""

    got: list[tuple[str, bytes]] = field(default_factory=list)
    cond: threading.Condition = field(default_factory=threading.Condition)

    def __call__(self, sample: Any) -> None:
        with self.cond:
            self.got.append((str(sample.key_expr), sample.payload.to_bytes()))
            self.cond.notify_all()

    @property
    def payloads(self) -> list[bytes]:
        with self.cond:
            return [p for _, p in self.got]

    def wait_for(self, pred: Callable[[list[bytes]], bool], timeout: float = 10.0) -> bool:
        with self.cond:
            return self.cond.wait_for(lambda: pred([p for _, p in self.got]), timeout)

    def wait_payload(self, payload: bytes, timeout: float = 10.0) -> bool:
        return self.wait_for(lambda ps: payload in ps, timeout)


def until_delivered(put: Callable[[], None], sink: Sink, payload: bytes, timeout: float = 10.0) -> bool:
    """Put again and again until ``sink`` has ``payload``: the routes (subscriptions through the router) are
    in place once one sample made it."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        put()
        if sink.wait_payload(payload, 0.2):
            return True
    return False
