"""``edgecloud-zenoh-router``: a Zenoh router from the zenoh library itself, for hosts without ``zenohd``.

    edgecloud-zenoh-router --listen tcp/0.0.0.0:7447 --no-multicast-scouting

It opens a session in router mode (the library's own router, as the demo does), prints the endpoints it
listens on, and runs until SIGTERM or SIGINT, then closes the session (a session left open hangs the
process at exit). The flags are those of ``zenohd`` that the compose file passes, so ``docker-compose.yml``
runs either this router's image or the official ``eclipse/zenoh`` one with the same command.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from collections.abc import Sequence
from types import FrameType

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
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    listen = args.listen or ["tcp/0.0.0.0:7447"]
    for endpoint in (*listen, *args.connect):
        if "/" not in endpoint:
            print(f"edgecloud-zenoh-router: error: {endpoint!r} is not an endpoint (proto/address:port, "
                  "such as tcp/0.0.0.0:7447)", file=sys.stderr)
            return 2
    import zenoh

    from serving.zenoh_util import ZenohSettings, make_config

    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    settings = ZenohSettings("router", connect=tuple(args.connect), listen=tuple(listen),
                             multicast_scouting=args.multicast)
    try:
        session = zenoh.open(make_config(settings))
    except Exception as exc:  # zenoh raises its own error type for a port in use or a bad endpoint
        print(f"edgecloud-zenoh-router: error: cannot open the router: {exc}", file=sys.stderr)
        return 1
    try:
        print(f"zenoh router {session.zid()} listening on {', '.join(listen)}"
              + (f", connected to {', '.join(args.connect)}" if args.connect else ""), flush=True)
        while not stop.wait(1.0):
            pass
    finally:
        session.close()
    print("zenoh router stopped", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
