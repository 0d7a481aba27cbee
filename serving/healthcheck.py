"""``python -m serving.healthcheck URL``: exit 0 when ``URL`` answers 200 within the timeout, else 1.

The containers' healthcheck (stdlib only). Its arguments hold no spaces on purpose: podman's Docker API
splits the words of an exec-form healthcheck at spaces, which breaks ``python -c "import ..."``.
"""

from __future__ import annotations

import sys
import urllib.error
import urllib.request
from collections.abc import Sequence

__all__ = ["main"]


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if len(args) != 1 or args[0] in ("-h", "--help"):
        print("usage: python -m serving.healthcheck URL  (exit 0 when URL answers 200 within 2 s)", file=sys.stderr)
        return 0 if args and args[0] in ("-h", "--help") else 2
    try:
        with urllib.request.urlopen(args[0], timeout=2) as r:  # noqa: S310 - a URL of the container itself
            ok = r.status == 200
    except (urllib.error.URLError, OSError, ValueError) as exc:
        print(f"{args[0]}: {exc}", file=sys.stderr)
        return 1
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
