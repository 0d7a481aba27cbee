"""``python -m serving.certs`` (``make certs``): the certificates of a site, for the Zenoh TLS links and the
services' HTTPS, made with the ``openssl`` command line (stdlib only, so that it runs before anything is
installed).

    python -m serving.certs --out certs --client edge --client cloud --client robot1 --server edge --server cloud

writes into ``--out``:

    ca.pem, ca.key            the site's certificate authority (every participant's ``tls_root_ca``, the
                              edge's ``cloud_ca``, the CA a robot or a healthcheck verifies the edge with)
    router.pem, router.key    the Zenoh router's certificate: SANs localhost, 127.0.0.1 and the compose service
                              names zenoh, edge and cloud (``--san`` adds more); for listeners and mTLS
    <client>.pem, .key        one per ``--client``: common name = the name (what an ACL's
                              ``cert_common_names`` matches), for Zenoh's mutual TLS
    <server>-https.pem, .key  one per ``--server``: an HTTPS server certificate (the services' ``tls_cert``
                              and ``tls_key``), SANs the name (the compose service; the cloud's also
                              cloud-ray), localhost and 127.0.0.1 (``--server-san`` adds more)
    robot-tokens.txt          ``id:token`` lines, one random token per ``--robot`` (default robot1): the
                              edge's ``robot_tokens_file``, and what a load test presents
                              (``edgecloud-loadtest --robot-token-file``)
    zenoh-users.txt           ``user:password`` lines for the Zenoh router's user/password authentication
                              (its ``transport/auth/usrpwd/dictionary_file``): the edge, the cloud and every
                              robot
    zenoh-<user>.password     each of those users' password alone, what that participant mounts
                              (``ZENOH_PASSWORD_FILE``, ``edgecloud-robot --password-file``)
    zenoh-acl.json5           the router's access control for those robots (:func:`serving.zenoh_acl.site_acl`:
                              a robot puts only its own frames and reads only its own answers; deny by
                              default), a zenohd configuration file (``zenohd -c``)

It is idempotent: the CA is made only when missing, a robot keeps its token and a Zenoh user its password
(the access control then covers every robot of ``zenoh-users.txt``), and a certificate is kept while
it is signed by that CA, matches its key, carries the names asked for and is valid for 30 more days;
otherwise it is made again. Keys are EC P-256, written with mode 0600 (so are the token and password
files). With ``--group-readable`` the leaves' keys, the token and the password files are 0640 (the CA's
key stays 0600), for services that run as another user of the same group: docker-compose.yml gives its
containers the group ``EDGECLOUD_GID`` (``group_add``), as Debian's ``ssl-cert`` group shares keys with
daemons.
"""

from __future__ import annotations

import argparse
import ipaddress
import os
import secrets
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

from selector.help_format import HelpFormatter

__all__ = ["DEFAULT_CLIENTS", "DEFAULT_ROBOTS", "DEFAULT_SERVERS", "ROUTER_SANS", "SERVER_ALIASES", "SERVER_SANS",
           "SERVICE_USERS", "SiteCerts", "make_certs", "make_robot_tokens", "make_zenoh_users", "main"]

#: Names a router is reached by here and in docker-compose.yml (its services zenoh, edge and cloud).
ROUTER_SANS = ("localhost", "127.0.0.1", "zenoh", "edge", "cloud")
DEFAULT_CLIENTS = ("edge", "cloud", "robot1")
#: The HTTPS servers: the services of docker-compose.yml, each also reached as localhost and 127.0.0.1 (by
#: its healthcheck, and on one machine).
DEFAULT_SERVERS = ("edge", "cloud")
#: The robots that get an HTTP token in ``robot-tokens.txt``.
DEFAULT_ROBOTS = ("robot1",)
#: The Zenoh users of the site's services (the robots are the other users of ``zenoh-users.txt``).
SERVICE_USERS = ("edge", "cloud")
SERVER_SANS = ("localhost", "127.0.0.1")
#: Other compose services that serve with a server's certificate: the cloud on Ray Serve (profile ray).
SERVER_ALIASES = {"cloud": ("cloud-ray",)}
_RENEW_BEFORE_S = 30 * 24 * 3600


@dataclass(frozen=True)
class SiteCerts:
    """Where :func:`make_certs` put the files; ``made`` lists the files it (re)made this time."""

    folder: Path
    clients: tuple[str, ...]
    made: tuple[str, ...]
    servers: tuple[str, ...] = ()
    #: the robots that got a new token in ``robot-tokens.txt`` this time
    new_robots: tuple[str, ...] = ()

    @property
    def ca(self) -> Path:
        return self.folder / "ca.pem"

    @property
    def router_cert(self) -> Path:
        return self.folder / "router.pem"

    @property
    def router_key(self) -> Path:
        return self.folder / "router.key"

    def client_cert(self, name: str) -> Path:
        return self.folder / f"{name}.pem"

    def client_key(self, name: str) -> Path:
        return self.folder / f"{name}.key"

    def server_cert(self, name: str) -> Path:
        """The HTTPS certificate of server ``name`` (its ``TLS_CERT``)."""
        return self.folder / f"{name}-https.pem"

    def server_key(self, name: str) -> Path:
        return self.folder / f"{name}-https.key"

    @property
    def robot_tokens(self) -> Path:
        """The robots' ``id:token`` file (:func:`make_robot_tokens`)."""
        return self.folder / "robot-tokens.txt"

    @property
    def zenoh_users(self) -> Path:
        """The Zenoh router's ``user:password`` dictionary (:func:`make_zenoh_users`)."""
        return self.folder / "zenoh-users.txt"

    def zenoh_password(self, user: str) -> Path:
        """The file that holds Zenoh user ``user``'s password alone."""
        return self.folder / f"zenoh-{user}.password"

    @property
    def zenoh_acl(self) -> Path:
        """The router's access control for the site's robots (a zenohd configuration file)."""
        return self.folder / "zenoh-acl.json5"


def _openssl(*args: str, input: bytes | None = None) -> subprocess.CompletedProcess[bytes]:
    exe = shutil.which("openssl")
    if exe is None:
        raise FileNotFoundError("the openssl command is not installed (apt-get install openssl)")
    return subprocess.run([exe, *args], input=input, capture_output=True, check=False)


def _run(*args: str) -> bytes:
    r = _openssl(*args)
    if r.returncode != 0:
        raise RuntimeError(f"openssl {args[0]} failed: {r.stderr.decode(errors='replace').strip()}")
    return r.stdout


def _write_private(path: Path, data: bytes) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as fh:
        fh.write(data)
    os.chmod(path, 0o600)  # when the file was there before with a wider mode


def _new_key(path: Path) -> None:
    _write_private(path, _run("genpkey", "-algorithm", "EC", "-pkeyopt", "ec_paramgen_curve:P-256"))


def _san(names: Sequence[str]) -> str:
    out = []
    for n in names:
        try:
            out.append(f"IP:{ipaddress.ip_address(n)}")
        except ValueError:
            out.append(f"DNS:{n}")
    return ",".join(out)


def _sans_of(cert: Path) -> set[str]:
    text = _run("x509", "-noout", "-ext", "subjectAltName", "-in", str(cert)).decode()
    body = text.split("\n", 1)[1] if "\n" in text else ""
    return {s.strip().replace("IP Address:", "IP:") for s in body.replace("\n", ",").split(",") if s.strip()}


def _valid(cert: Path, key: Path, ca: Path, sans: Sequence[str]) -> bool:
    if not (cert.is_file() and key.is_file()):
        return False
    if _openssl("verify", "-CAfile", str(ca), str(cert)).returncode != 0:
        return False
    if _openssl("x509", "-checkend", str(_RENEW_BEFORE_S), "-noout", "-in", str(cert)).returncode != 0:
        return False
    cert_pub = _openssl("x509", "-pubkey", "-noout", "-in", str(cert)).stdout
    key_pub = _openssl("pkey", "-pubout", "-in", str(key)).stdout
    if not cert_pub or cert_pub != key_pub:
        return False
    return _sans_of(cert) == set(_san(sans).split(","))


def _sign(tmp: Path, ca: Path, ca_key: Path, cert: Path, key: Path, cn: str, sans: Sequence[str], usage: str,
          days: int) -> None:
    cfg = tmp / "leaf.cnf"
    cfg.write_text("[req]\ndistinguished_name = dn\nprompt = no\n[dn]\nCN = " + cn + "\n"
                   "[leaf]\nbasicConstraints = critical,CA:FALSE\nkeyUsage = critical,digitalSignature\n"
                   f"extendedKeyUsage = {usage}\nsubjectAltName = {_san(sans)}\n"
                   "subjectKeyIdentifier = hash\nauthorityKeyIdentifier = keyid\n")
    _new_key(key)
    csr = tmp / "leaf.csr"
    _run("req", "-new", "-config", str(cfg), "-key", str(key), "-out", str(csr))
    _run("x509", "-req", "-in", str(csr), "-CA", str(ca), "-CAkey", str(ca_key), "-set_serial",
         f"0x{secrets.token_hex(16)}", "-days", str(days), "-sha256", "-extfile", str(cfg), "-extensions", "leaf",
         "-out", str(cert))


def _check_name(kind: str, name: str) -> None:
    if not name or name in ("ca", "router") or name.endswith("-https") or any(c in name for c in "/\\ \t\n*$?#"):
        raise ValueError(f"{kind} name {name!r} must be a plain word other than ca and router, not ending in -https")


def make_certs(out: str | os.PathLike[str], *, clients: Sequence[str] = DEFAULT_CLIENTS,
               router_names: Sequence[str] = ROUTER_SANS, servers: Sequence[str] = DEFAULT_SERVERS,
               server_names: Sequence[str] = (), days: int = 825, ca_days: int = 3650,
               robots: Sequence[str] = DEFAULT_ROBOTS, group_readable: bool = False) -> SiteCerts:
    """Make (or keep) the CA, the router's certificate, one client certificate per name in ``clients``, one
    HTTPS server certificate per name in ``servers`` (SANs: the name and its :data:`SERVER_ALIASES`, localhost,
    127.0.0.1, ``server_names``) and an HTTP token per robot of ``robots`` (:func:`make_robot_tokens`).

    Example::

        certs = make_certs("certs", clients=["edge", "robot1"])
        ZenohSettings("client", connect=("tls/localhost:7447",), tls_root_ca=str(certs.ca))
        CloudSettings(token="...", tls_cert=certs.server_cert("cloud"), tls_key=certs.server_key("cloud"))
    """
    for name in clients:
        _check_name("client", name)
    for name in servers:
        _check_name("server", name)
    _check_robots(robots)
    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    ca, ca_key = folder / "ca.pem", folder / "ca.key"
    made: list[str] = []
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        if not (ca.is_file() and ca_key.is_file()):
            cfg = tmp / "ca.cnf"
            cfg.write_text("[req]\ndistinguished_name = dn\nprompt = no\n[dn]\nCN = edgecloud site CA\n"
                           "[ca]\nbasicConstraints = critical,CA:TRUE\nkeyUsage = critical,keyCertSign,cRLSign\n"
                           "subjectKeyIdentifier = hash\n")
            _new_key(ca_key)
            _run("req", "-x509", "-new", "-config", str(cfg), "-extensions", "ca", "-key", str(ca_key), "-sha256",
                 "-days", str(ca_days), "-set_serial", f"0x{secrets.token_hex(16)}", "-out", str(ca))
            made.append(ca.name)
        leaves = [("router", "router", list(router_names), "serverAuth,clientAuth")]
        leaves += [(name, name, [name], "clientAuth") for name in clients]
        extra = [n for n in server_names if n not in SERVER_SANS]
        leaves += [(f"{name}-https", name,
                    list(dict.fromkeys([name, *SERVER_ALIASES.get(name, ()), *SERVER_SANS, *extra])), "serverAuth")
                   for name in servers]
        for stem, cn, sans, usage in leaves:
            cert, key = folder / f"{stem}.pem", folder / f"{stem}.key"
            if not _valid(cert, key, ca, sans):
                _sign(tmp, ca, ca_key, cert, key, cn, sans, usage, days)
                made.append(cert.name)
            os.chmod(key, 0o640 if group_readable else 0o600)
    site = SiteCerts(folder, tuple(clients), tuple(made), tuple(servers))
    if not robots:
        return site
    new_robots = make_robot_tokens(site.robot_tokens, robots, group_readable=group_readable)
    make_zenoh_users(site, robots, group_readable=group_readable)
    return replace(site, new_robots=tuple(new_robots))


def _read_pairs(path: Path) -> list[tuple[str, str]]:
    if not path.is_file():
        return []
    out = []
    for line in path.read_text(encoding="utf-8").splitlines():
        if line.strip() and not line.lstrip().startswith("#"):
            name, _, value = line.partition(":")
            out.append((name.strip(), value.strip()))
    return out


def _check_robots(robots: Sequence[str]) -> None:
    for name in robots:
        _check_name("robot", name)
        if ":" in name or name in SERVICE_USERS:
            raise ValueError(f"robot name {name!r} must not hold a colon nor be one of {', '.join(SERVICE_USERS)}")


def make_zenoh_users(site: SiteCerts, robots: Sequence[str], *, group_readable: bool = False) -> list[str]:
    """Give the services' users (:data:`SERVICE_USERS`) and every robot of ``robots`` a Zenoh password (24 random
    url-safe bytes) in ``zenoh-users.txt`` unless they have one, write each user's ``zenoh-<user>.password``, and
    the access control of every robot in the file to ``zenoh-acl.json5``. Returns the users that got a password."""
    from serving.zenoh_acl import site_acl, write_acl

    _check_robots(robots)
    new = _give_secrets(site.zenoh_users, [*SERVICE_USERS, *robots], 24, group_readable=group_readable)
    pairs = _read_pairs(site.zenoh_users)
    mode = 0o640 if group_readable else 0o600
    for user, pw in pairs:
        path = site.zenoh_password(user)
        if not path.is_file() or path.read_text(encoding="utf-8").strip() != pw:
            _write_private(path, (pw + "\n").encode())
        os.chmod(path, mode)
    write_acl(site.zenoh_acl, site_acl([u for u, _ in pairs if u not in SERVICE_USERS]),
              header="made by make certs (python -m serving.certs) for the robots of zenoh-users.txt;\n"
                     "a zenohd configuration file: zenohd -c zenoh-acl.json5")
    return new


def make_robot_tokens(path: str | os.PathLike[str], robots: Sequence[str], *,
                      group_readable: bool = False) -> list[str]:
    """Give every robot of ``robots`` without a line in the ``id:token`` file ``path`` a random token (32 url-safe
    bytes); the others keep theirs. Returns the robots that got one. The file's mode is 0600 (0640 with
    ``group_readable``)."""
    path = Path(path)
    for name in robots:
        _check_name("robot", name)
        if ":" in name:
            raise ValueError(f"robot name {name!r} must not hold a colon (the file's lines are id:token)")
    return _give_secrets(path, robots, 32, group_readable=group_readable)


def _give_secrets(path: Path, names: Sequence[str], nbytes: int, *, group_readable: bool) -> list[str]:
    """Append a ``name:secret`` line (``nbytes`` random url-safe bytes) to the file ``path`` for every name of
    ``names`` without one; set its mode (0600, 0640 with ``group_readable``). Returns the names that got one."""
    lines = path.read_text(encoding="utf-8").splitlines() if path.is_file() else []
    have = {name for name, _ in _read_pairs(path)}
    new = [name for name in dict.fromkeys(names) if name not in have]
    if new:  # the lines already there are kept as they are (their readers check the file where it is read)
        lines += [f"{name}:{secrets.token_urlsafe(nbytes)}" for name in new]
        _write_private(path, ("\n".join(lines) + "\n").encode())
    os.chmod(path, 0o640 if group_readable else 0o600)
    return new


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m serving.certs", description=__doc__.split("\n\n")[0],
                                formatter_class=HelpFormatter)
    p.add_argument("--out", default="certs", help="folder for the files (created; git-ignored as certs/)")
    p.add_argument("--client", action="append", metavar="NAME",
                   help="a participant that gets a client certificate (repeatable; default "
                   f"{' '.join(DEFAULT_CLIENTS)})")
    p.add_argument("--san", action="append", default=[], metavar="NAME",
                   help="another DNS name or IP address of the router (repeatable), beside " + ", ".join(ROUTER_SANS))
    p.add_argument("--server", action="append", metavar="NAME",
                   help="a service that gets an HTTPS server certificate NAME-https.pem (repeatable; default "
                   f"{' '.join(DEFAULT_SERVERS)}); its SANs are NAME, {', '.join(SERVER_SANS)}")
    p.add_argument("--server-san", action="append", default=[], metavar="NAME",
                   help="another DNS name or IP address of every HTTPS server (repeatable)")
    p.add_argument("--robot", action="append", metavar="NAME",
                   help="a robot that gets an HTTP token in robot-tokens.txt and a Zenoh password in zenoh-users.txt "
                   f"(repeatable; default {' '.join(DEFAULT_ROBOTS)}); robots already there keep theirs")
    p.add_argument("--group-readable", action="store_true",
                   help="leaf keys mode 0640 instead of 0600, for containers that run as another user in your "
                   "group (docker-compose.yml: EDGECLOUD_GID); the CA's key stays 0600")
    p.add_argument("--days", type=int, default=825, help="validity of the router's, clients' and servers' "
                   "certificates")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.days < 31:
        print("certs: error: --days must be at least 31 (certificates are renewed 30 days before they end)",
              file=sys.stderr)
        return 2
    try:
        certs = make_certs(args.out, clients=args.client or DEFAULT_CLIENTS,
                           router_names=(*ROUTER_SANS, *(s for s in args.san if s not in ROUTER_SANS)),
                           servers=args.server or DEFAULT_SERVERS, server_names=args.server_san, days=args.days,
                           robots=args.robot or DEFAULT_ROBOTS, group_readable=args.group_readable)
    except (ValueError, FileNotFoundError, RuntimeError, OSError) as exc:
        print(f"certs: error: {exc}", file=sys.stderr)
        return 1
    print(f"{certs.folder}: " + (f"made {', '.join(certs.made)}" if certs.made else "every certificate still valid")
          + (f"; new robot tokens for {', '.join(certs.new_robots)} in {certs.robot_tokens.name}"
             if certs.new_robots else ""))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
