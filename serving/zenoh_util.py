"""Zenoh: the key expressions of the system and the one way to build a session configuration.

Keys (defined here once)::

    edgecloud/<robot>/frames       robot -> edge   payload: encoded image; attachment: JSON frame header
    edgecloud/<robot>/results      edge  -> robot  payload: the JSON answer (as over HTTP)
    edgecloud/<robot>/telemetry    edge  -> all    payload: JSON telemetry of that robot's stream
    edgecloud/edge/telemetry       edge  -> all    payload: JSON telemetry of the edge as a whole
    edgecloud/cloud/telemetry      cloud -> all    payload: JSON telemetry of the cloud
    edgecloud/fleet/<group>/<edge> edge  -> edges  a liveliness token per live edge of a fleet group

The frame header attachment is ``{"frame_id": int, "capture_ts": float (unix seconds)}``.

Every session of the project is opened with :func:`make_config` from a :class:`ZenohSettings`, which also
carries the links' security: TLS (and mutual TLS), user/password authentication, and the router's access
control (:mod:`serving.zenoh_acl` writes the rules of a site from these keys).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from collections.abc import Mapping, Sequence
from dataclasses import KW_ONLY, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # pydantic is imported where a password is wrapped: the key names stay stdlib-only
    from pydantic import SecretStr

__all__ = [
    "CLOUD_TELEMETRY",
    "EDGE_TELEMETRY",
    "FLEET_PREFIX",
    "FrameHeader",
    "PASSWORD_ENV",
    "PREFIX",
    "ZenohSettingError",
    "ZenohSettings",
    "add_security_args",
    "fleet_key",
    "frames_key",
    "load_acl",
    "make_config",
    "read_password_file",
    "results_key",
    "robot_from_key",
    "security_from_args",
    "setting_flag",
    "telemetry_key",
    "wait_matched",
]

PREFIX = "edgecloud"
CLOUD_TELEMETRY = f"{PREFIX}/cloud/telemetry"
EDGE_TELEMETRY = f"{PREFIX}/edge/telemetry"
FLEET_PREFIX = f"{PREFIX}/fleet"


def frames_key(robot: str = "*") -> str:
    return f"{PREFIX}/{robot}/frames"


def results_key(robot: str) -> str:
    return f"{PREFIX}/{robot}/results"


def telemetry_key(robot: str) -> str:
    return f"{PREFIX}/{robot}/telemetry"


def fleet_key(group: str, name: str = "*") -> str:
    """The liveliness token of edge ``name`` in fleet group ``group`` (``*``: every edge of the group)."""
    return f"{FLEET_PREFIX}/{group}/{name}"


def robot_from_key(key: str) -> str:
    parts = str(key).split("/")
    if len(parts) != 3 or parts[0] != PREFIX:
        raise ValueError(f"not an edgecloud key: {key!r}")
    return parts[1]


@dataclass(frozen=True)
class FrameHeader:
    """The attachment of a frame: its id and capture time, and optional per-frame overrides of the edge's
    policy, estimator, lambda and target slow-call share (as the HTTP endpoint's query parameters; validated
    by the edge)."""

    frame_id: int
    capture_ts: float
    policy: str | None = None
    estimator: str | None = None
    lam: float | None = None
    target_share: float | None = None

    def encode(self) -> bytes:
        obj: dict[str, object] = {"frame_id": self.frame_id, "capture_ts": self.capture_ts}
        obj.update({k: v for k, v in (("policy", self.policy), ("estimator", self.estimator), ("lam", self.lam),
                                      ("target_share", self.target_share)) if v is not None})
        return json.dumps(obj).encode()

    @classmethod
    def decode(cls, data: bytes | None) -> FrameHeader | None:
        """The header, or ``None`` when absent or malformed (the frame is still answered, without an id)."""
        if not data:
            return None
        try:
            obj = json.loads(data)
            lam, share = obj.get("lam"), obj.get("target_share")
            policy, estimator = obj.get("policy"), obj.get("estimator")
            if not all(v is None or isinstance(v, str) for v in (policy, estimator)):
                return None
            return cls(int(obj["frame_id"]), float(obj["capture_ts"]), policy, estimator,
                       None if lam is None else float(lam), None if share is None else float(share))
        except (ValueError, KeyError, TypeError, AttributeError):
            return None


class ZenohSettingError(ValueError):
    """A Zenoh setting that cannot work. ``setting`` is the :class:`ZenohSettings` field, so that each front end
    names it its own way (:meth:`named`: an environment variable, a command-line flag). The message never holds
    a password."""

    def __init__(self, setting: str, problem: str) -> None:
        super().__init__(f"{setting}: {problem}")
        self.setting, self.problem = setting, problem

    def named(self, name: str) -> str:
        return f"{name}: {self.problem}"


def _is_tls(endpoint: str) -> bool:
    return endpoint.split("/", 1)[0].lower() == "tls"


def _check_file(setting: str, path: Path, marker: str | None = None) -> None:
    """A readable file (holding ``marker``, a PEM header, when given); the message names the path, never the
    content."""
    if not path.exists():
        raise ZenohSettingError(setting, f"no file at {path}")
    if not path.is_file():
        raise ZenohSettingError(setting, f"{path} is not a file")
    try:
        text = path.read_bytes()
    except OSError as exc:
        raise ZenohSettingError(setting, f"cannot read {path}: {exc.strerror}") from None
    if marker is not None and marker.encode() not in text:
        raise ZenohSettingError(setting, f"{path} is not PEM with {marker.strip('-')}")


def _check_dictionary(path: Path) -> None:
    _check_file("auth_dictionary", path)
    lines = [ln for ln in path.read_text(errors="replace").splitlines() if ln.strip()]
    if not lines:
        raise ZenohSettingError("auth_dictionary", f"{path} has no user:password line")
    for n, line in enumerate(lines, 1):
        user, sep, password = line.partition(":")
        if not (sep and user.strip() and password):
            # the line itself is not shown: it may hold a password
            raise ZenohSettingError("auth_dictionary", f"non-empty line {n} of {path} is not user:password")


@dataclass(frozen=True)
class ZenohSettings:
    """How to open a Zenoh session: ``mode`` peer, client or router; ``connect`` and ``listen`` endpoints
    (``tcp/127.0.0.1:7447``, ``tls/localhost:7447``); and, optionally, the security of its links.

    TLS: ``tls_root_ca`` is the CA that signed the other side's certificate (needed by a ``tls/`` connect
    endpoint and by mutual TLS); ``tls_cert`` and ``tls_key`` are this participant's own, for a ``tls/`` listener
    and for mutual TLS (``tls_mtls``: both sides show a certificate signed by the CA). Authentication: ``user``
    and ``password`` for a participant that connects; ``auth_dictionary``, a file of ``user:password`` lines,
    for a router that accepts connections. ``acl``: a JSON5 or JSON file with an ``access_control`` block, for
    a router (``edgecloud-zenoh-acl`` writes one). Files are checked when the settings are made
    (:class:`ZenohSettingError`). With any of them set the mode must be client or router: peers link to one
    another directly, past the router's checks.

    Example::

        ZenohSettings("client", connect=("tls/zenoh:7447",), tls_root_ca=Path("certs/ca.pem"),
                      user="robot1", password=SecretStr(os.environ["EDGECLOUD_ZENOH_PASSWORD"]))
    """

    mode: str = "peer"
    connect: Sequence[str] = ()
    listen: Sequence[str] = ()
    multicast_scouting: bool = False
    _: KW_ONLY
    tls_root_ca: Path | None = None
    tls_cert: Path | None = None
    tls_key: Path | None = None
    tls_mtls: bool = False
    user: str | None = None
    password: SecretStr | None = None
    auth_dictionary: Path | None = None
    acl: Path | None = None

    def __post_init__(self) -> None:
        for name in ("tls_root_ca", "tls_cert", "tls_key", "auth_dictionary", "acl"):
            value = getattr(self, name)
            if value is not None and not isinstance(value, Path):
                object.__setattr__(self, name, Path(value))
        if isinstance(self.password, str):  # never keep a bare str that a repr would show
            from pydantic import SecretStr

            object.__setattr__(self, "password", SecretStr(self.password))
        self._validate()

    @property
    def secured(self) -> bool:
        """Whether any TLS, authentication or access-control setting is set."""
        return any(v is not None for v in (self.tls_root_ca, self.tls_cert, self.tls_key, self.user,
                                           self.password, self.auth_dictionary, self.acl)) or self.tls_mtls

    def _validate(self) -> None:
        if self.mode not in ("peer", "client", "router"):
            raise ZenohSettingError("mode", f"must be peer, client or router, got {self.mode!r}")
        tls_connect = any(_is_tls(e) for e in self.connect)
        tls_listen = any(_is_tls(e) for e in self.listen)
        if self.secured and self.mode == "peer":
            raise ZenohSettingError("mode", "peer with TLS, authentication or access control: peers open links "
                                    "to one another that bypass the router's TLS and access control (and zenoh "
                                    "routes nothing between authenticated peers); use client, or router")
        if (self.tls_cert is None) != (self.tls_key is None):
            missing = "tls_key" if self.tls_key is None else "tls_cert"
            raise ZenohSettingError(missing, "tls_cert and tls_key go together (a certificate and its private key)")
        if tls_connect and self.tls_root_ca is None:
            raise ZenohSettingError("tls_root_ca", "a tls/ connect endpoint needs the CA that signed the router's "
                                    "certificate")
        if tls_listen and self.tls_cert is None:
            raise ZenohSettingError("tls_cert", "a tls/ listen endpoint needs this side's certificate and key")
        if self.tls_mtls:
            if self.tls_cert is None:
                raise ZenohSettingError("tls_cert", "mutual TLS (tls_mtls) needs this side's certificate and key")
            if self.tls_root_ca is None:
                raise ZenohSettingError("tls_root_ca", "mutual TLS (tls_mtls) needs the CA that signs the other "
                                        "side's certificate")
        has_tls = any(v is not None for v in (self.tls_root_ca, self.tls_cert)) or self.tls_mtls
        if has_tls and not (tls_connect or tls_listen):
            setting = "tls_mtls" if self.tls_mtls else "tls_root_ca" if self.tls_root_ca is not None else "tls_cert"
            raise ZenohSettingError(setting, "set, but no connect or listen endpoint is tls/: the links would be "
                                    "plain TCP")
        if self.mode == "client" and self.tls_cert is not None and not self.tls_mtls:
            raise ZenohSettingError("tls_cert", "a client listens on nothing: its certificate serves only mutual "
                                    "TLS (tls_mtls)")
        if (self.user is None) != (self.password is None):
            raise ZenohSettingError("password" if self.password is None else "user",
                                    "user and password go together")
        if self.user is not None and (not self.user or ":" in self.user or self.user != self.user.strip()):
            raise ZenohSettingError("user", "must be a non-empty name without ':' or surrounding spaces")
        if self.password is not None and not self.password.get_secret_value():
            raise ZenohSettingError("password", "must not be empty")
        for setting in ("auth_dictionary", "acl"):
            if getattr(self, setting) is not None and self.mode == "client":
                raise ZenohSettingError(setting, "is for a router (a client accepts no connections)")
        if self.mode == "router" and self.user is not None and self.auth_dictionary is None:
            raise ZenohSettingError("auth_dictionary", "a router with a user of its own (for the routers it "
                                    "connects to) refuses every link made to it without one (zenoh 1.10)")
        if self.tls_root_ca is not None:
            _check_file("tls_root_ca", self.tls_root_ca, "-----BEGIN CERTIFICATE-----")
        if self.tls_cert is not None and self.tls_key is not None:
            _check_file("tls_cert", self.tls_cert, "-----BEGIN CERTIFICATE-----")
            _check_file("tls_key", self.tls_key, "PRIVATE KEY-----")
        if self.auth_dictionary is not None:
            _check_dictionary(self.auth_dictionary)
        if self.acl is not None:
            _check_file("acl", self.acl)


def load_acl(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The ``access_control`` block of a JSON5 (or JSON) file, parsed and checked against zenoh's own schema.
    Other keys of the file are ignored, so a zenohd configuration file that holds the block serves too."""
    import zenoh

    p = Path(path)
    _check_file("acl", p)
    try:
        conf = zenoh.Config.from_json5(p.read_text())
        block = json.loads(conf.get_json("access_control"))
    except Exception as exc:  # zenoh raises its own error type for JSON5 syntax and for schema violations
        raise ZenohSettingError("acl", f"{p} is not a valid zenoh access_control block: "
                                f"{str(exc).split(' at /')[0]}") from None
    if not block.get("enabled"):
        raise ZenohSettingError("acl", f"{p} has no access_control block with enabled: true")
    return dict(block)


def make_config(s: ZenohSettings, base: Any = None) -> Any:
    """A ``zenoh.Config`` from the settings (multicast scouting off unless asked for), set on top of ``base``
    (a ``zenoh.Config``, such as a configuration file's; a new one by default).

    The config holds the password in clear (zenoh reads it from there): never log it or its ``str``.
    """
    import zenoh

    def put(key: str, value: object) -> None:
        conf.insert_json5(key, json.dumps(value))

    conf = zenoh.Config() if base is None else base
    put("mode", s.mode)
    if s.connect:
        put("connect/endpoints", list(s.connect))
    if s.listen:
        put("listen/endpoints", list(s.listen))
    put("scouting/multicast/enabled", bool(s.multicast_scouting))
    tls = "transport/link/tls"
    if s.tls_root_ca is not None:
        put(f"{tls}/root_ca_certificate", str(s.tls_root_ca))
        put(f"{tls}/verify_name_on_connect", True)  # the default; said here because the SANs depend on it
    if s.tls_cert is not None and s.tls_key is not None:
        if any(_is_tls(e) for e in s.listen):
            put(f"{tls}/listen_certificate", str(s.tls_cert))
            put(f"{tls}/listen_private_key", str(s.tls_key))
        if s.tls_mtls:
            put(f"{tls}/connect_certificate", str(s.tls_cert))
            put(f"{tls}/connect_private_key", str(s.tls_key))
    if s.tls_mtls:
        put(f"{tls}/enable_mtls", True)
    if s.user is not None and s.password is not None:
        put("transport/auth/usrpwd/user", s.user)
        put("transport/auth/usrpwd/password", s.password.get_secret_value())
    if s.auth_dictionary is not None:
        put("transport/auth/usrpwd/dictionary_file", str(s.auth_dictionary))
    if s.acl is not None:
        put("access_control", load_acl(s.acl))
    return conf


#: Where the command lines read the password of ``--user`` when no ``--password-file`` is given (a flag's value
#: would show in ``ps``).
PASSWORD_ENV = "EDGECLOUD_ZENOH_PASSWORD"


def add_security_args(p: argparse.ArgumentParser, *, router: bool = False) -> None:
    """The command-line flags of :class:`ZenohSettings`' security (``router``: those of a router too)."""
    g = p.add_argument_group("link security (TLS, user/password, access control)")
    g.add_argument("--tls-root-ca", type=Path, metavar="PEM",
                   help="the CA that signed the other side's certificate (for tls/ connect endpoints and mTLS)")
    g.add_argument("--tls-cert", type=Path, metavar="PEM",
                   help="this side's certificate" + (", for tls/ listeners and mTLS" if router else ", for mTLS"))
    g.add_argument("--tls-key", type=Path, metavar="PEM", help="the private key of --tls-cert")
    g.add_argument("--tls-mtls", action="store_true",
                   help="mutual TLS: both sides show a certificate signed by --tls-root-ca")
    g.add_argument("--user", help="username to authenticate with" + (" to the routers it connects to" if router
                                                                      else ""))
    g.add_argument("--password-file", type=Path, metavar="PATH",
                   help=f"file holding the password of --user (without it: the environment variable {PASSWORD_ENV})")
    if router:
        g.add_argument("--auth-dictionary", type=Path, metavar="PATH",
                       help="file of user:password lines: only these users may connect")
        g.add_argument("--acl", type=Path, metavar="PATH",
                       help="JSON5 file with an access_control block (edgecloud-zenoh-acl writes one)")


def read_password_file(path: str | os.PathLike[str]) -> SecretStr:
    """The password a file holds alone on one line (a trailing newline is dropped); :class:`ZenohSettingError`
    (setting ``password``) for a missing file or one of several lines."""
    from pydantic import SecretStr

    p = Path(path)
    _check_file("password", p)
    text = p.read_text().rstrip("\r\n")
    if "\n" in text or not text:
        raise ZenohSettingError("password", f"{p} must hold the password alone, on one line")
    return SecretStr(text)


def security_from_args(args: argparse.Namespace, environ: Mapping[str, str] | None = None) -> dict[str, Any]:
    """Keyword arguments of :class:`ZenohSettings` from the flags of :func:`add_security_args`; the password
    from ``--password-file`` or, with ``--user``, from :data:`PASSWORD_ENV`."""
    from pydantic import SecretStr

    env = os.environ if environ is None else environ
    password: SecretStr | None = None
    if args.password_file is not None:
        password = read_password_file(args.password_file)
    elif args.user is not None and PASSWORD_ENV in env:
        password = SecretStr(env[PASSWORD_ENV])
    kw: dict[str, Any] = {"tls_root_ca": args.tls_root_ca, "tls_cert": args.tls_cert, "tls_key": args.tls_key,
                          "tls_mtls": bool(args.tls_mtls), "user": args.user, "password": password}
    for name in ("auth_dictionary", "acl"):
        if getattr(args, name, None) is not None:
            kw[name] = getattr(args, name)
    return kw


def setting_flag(setting: str) -> str:
    """The command-line flag of a :class:`ZenohSettings` field, for error messages."""
    if setting == "password":
        return f"--password-file (or {PASSWORD_ENV})"
    return "--" + setting.replace("_", "-")


def wait_matched(pub: Any, timeout: float) -> bool:
    """Wait until ``pub`` knows of a matching subscriber, for at most ``timeout`` seconds; whether it does.
    A declared publisher drops what it puts before then (its subscribers' declarations reach it through the
    router, asynchronously), so a stream waits for this before its first frame."""
    deadline = time.monotonic() + timeout
    while not pub.matching_status.matching:
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.01)
    return True
