"""``edgecloud-zenoh-router``: a Zenoh router from the zenoh library itself, for hosts without ``zenohd``.

    edgecloud-zenoh-router --listen tcp/0.0.0.0:7447 --no-multicast-scouting
    edgecloud-zenoh-router --listen tls/0.0.0.0:7447 --tls-cert certs/router.pem --tls-key certs/router.key \
        --tls-root-ca certs/ca.pem --auth-dictionary users.txt --acl acl.json5

It opens a session in router mode (the library's own router, as the demo does), prints the endpoints it
listens on, and runs until SIGTERM or SIGINT, then closes the session (a session left open hangs the
process at exit). The flags ``--listen``, ``--connect`` and the scouting ones are those of ``zenohd`` that the
compose file passes, so ``docker-compose.yml`` runs either this router's image or the official
``eclipse/zenoh`` one with the same command. The security flags are this router's own (``zenohd`` reads the
same settings from a configuration file, ``-c``: ``transport/link/tls``, ``transport/auth/usrpwd``,
``access_control``).
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from collections.abc import Sequence
from types import FrameType

from serving.zenoh_util import (
    ZenohSettingError,
    ZenohSettings,
    add_security_args,
    make_config,
    security_from_args,
    setting_flag,
)

__all__ = ["main"]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="edgecloud-zenoh-router", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("-l", "--listen", action="append", metavar="ENDPOINT",
                   help="an endpoint to listen on, such as tcp/0.0.0.0:7447 (repeatable; default tcp/0.0.0.0:7447)")
    p.add_argument("-e", "--connect", action="append", default=[], metavar="ENDPOINT",
                   help="a router to connect to, such as tcp/site-b:7447 (repeatable), to form a mesh")
    scouting = p.add_mutually_exclusive_group()
    scouting.add_argument("--no-multicast-scouting", dest="multicast", action="store_false",
                          help="do not scout for peers by multicast (the default)")
    scouting.add_argument("--multicast-scouting", dest="multicast", action="store_true",
                          help="scout for peers by UDP multicast on the local network")
    p.set_defaults(multicast=False)
    add_security_args(p, router=True)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    listen = args.listen or ["tcp/0.0.0.0:7447"]
    for endpoint in (*listen, *args.connect):
        if "/" not in endpoint:
            print(f"edgecloud-zenoh-router: error: {endpoint!r} is not an endpoint (proto/address:port, "
                  "such as tcp/0.0.0.0:7447)", file=sys.stderr)
            return 2
    try:
        settings = ZenohSettings("router", connect=tuple(args.connect), listen=tuple(listen),
                                 multicast_scouting=args.multicast, **security_from_args(args))
        conf = make_config(settings)  # reads and checks the ACL file
    except ZenohSettingError as exc:
        print(f"edgecloud-zenoh-router: error: {exc.named(setting_flag(exc.setting))}", file=sys.stderr)
        return 2
    import zenoh

    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    try:
        session = zenoh.open(conf)
    except Exception as exc:  # zenoh raises its own error type for a port in use or a bad endpoint
        print(f"edgecloud-zenoh-router: error: cannot open the router: {exc}", file=sys.stderr)
        return 1
    try:
        print(f"zenoh router {session.zid()} listening on {', '.join(listen)}"
              + (f", connected to {', '.join(args.connect)}" if args.connect else "")
              + (f"; {_security(settings)}" if settings.secured else ""), flush=True)
        while not stop.wait(1.0):
            pass
    finally:
        session.close()
    print("zenoh router stopped", flush=True)
    return 0


def _security(s: ZenohSettings) -> str:
    """What guards the links, for the start-up line (file names, never a password)."""
    parts = []
    if s.tls_cert is not None or s.tls_root_ca is not None:
        parts.append("mutual TLS" if s.tls_mtls else "TLS")
    if s.auth_dictionary is not None:
        parts.append(f"users of {s.auth_dictionary}")
    if s.user is not None:
        parts.append(f"connects as {s.user}")
    if s.acl is not None:
        parts.append(f"access control {s.acl}")
    return ", ".join(parts)


if __name__ == "__main__":
    raise SystemExit(main())
