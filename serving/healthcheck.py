"""``python -m serving.healthcheck [--ca FILE] URL``: exit 0 when ``URL`` answers 200 within the timeout, else 1.

The containers' healthcheck (stdlib only). Its arguments hold no spaces on purpose: podman's Docker API
splits the words of an exec-form healthcheck at spaces, which breaks ``python -c "import ..."``. For a service
that serves HTTPS, ``--ca`` is the CA bundle (PEM) its certificate is checked against, name included (``make
certs`` puts 127.0.0.1 and localhost in the services' certificates): ``--ca /certs/ca.pem
https://127.0.0.1:8001/readyz``.
"""

from __future__ import annotations

import ssl
import sys
import urllib.error
import urllib.request
from collections.abc import Sequence

__all__ = ["main"]

USAGE = ("usage: python -m serving.healthcheck [--ca FILE] URL  (exit 0 when URL answers 200 within 2 s; "
         "--ca: the CA that signed an https:// URL's certificate)")


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if args and args[0] in ("-h", "--help"):
        print(USAGE, file=sys.stderr)
        return 0
    ca = None
    if len(args) == 3 and args[0] == "--ca":
        ca, args = args[1], args[2:]
    if len(args) != 1 or args[0].startswith("-"):
        print(USAGE, file=sys.stderr)
        return 2
    try:
        context = None if ca is None else ssl.create_default_context(cafile=ca)
        with urllib.request.urlopen(args[0], timeout=2, context=context) as r:  # noqa: S310 - the container's own URL
            ok = r.status == 200
    except (urllib.error.URLError, OSError, ValueError) as exc:
        print(f"{args[0]}: {exc}", file=sys.stderr)
        return 1
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
