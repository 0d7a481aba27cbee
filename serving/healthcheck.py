"""``python -m serving.healthcheck [--ca FILE] URL`` or ``--service edge|cloud``: exit 0 when the service answers
200 on its readiness path within 2 s, else 1.

The containers' healthcheck (stdlib only). Its arguments hold no spaces on purpose: podman's Docker API
splits the words of an exec-form healthcheck at spaces, which breaks ``python -c "import ..."``.

``--service edge`` (or ``cloud``) checks the service of this container as its own settings describe it:
``https://127.0.0.1:PORT/readyz`` when ``EDGECLOUD_EDGE_TLS_CERT`` is set, else ``http://``, with the port of
``EDGECLOUD_EDGE_PORT`` (default 8000; the cloud's 8001). Over HTTPS it trusts exactly the certificate the
service was given (that file as the only trust anchor, its name checked), so the check needs no CA of its own
and fails when the service serves anything else. This is what the images and docker-compose.yml run.

With a URL, ``--ca`` is the CA bundle (PEM) an ``https://`` URL's certificate is checked against, name included
(``make certs`` puts 127.0.0.1 and localhost in the services' certificates): ``--ca /certs/ca.pem
https://127.0.0.1:8001/readyz``.
"""

from __future__ import annotations

import os
import ssl
import sys
import urllib.error
import urllib.request
from collections.abc import Mapping, Sequence

__all__ = ["SERVICES", "main", "service_target"]

USAGE = ("usage: python -m serving.healthcheck [--ca FILE] URL | --service edge|cloud  (exit 0 when the service "
         "answers 200 within 2 s; --ca: the CA that signed an https:// URL's certificate; --service: the "
         "container's own service, from its EDGECLOUD_* settings)")

#: service -> (its settings' prefix, its default port)
SERVICES = {"edge": ("EDGECLOUD_EDGE_", 8000), "cloud": ("EDGECLOUD_CLOUD_", 8001)}


def service_target(service: str, environ: Mapping[str, str] | None = None) -> tuple[str, ssl.SSLContext | None]:
    """The readiness URL of ``service`` from its settings in ``environ``, and the TLS context that trusts its
    own certificate (None over plain HTTP). Raises ValueError for an unknown service or a bad port."""
    if service not in SERVICES:
        raise ValueError(f"unknown service {service!r} (edge or cloud)")
    env = os.environ if environ is None else environ
    prefix, default_port = SERVICES[service]
    port_text = env.get(f"{prefix}PORT", str(default_port))
    if not port_text.isdigit() or not 0 < int(port_text) < 65536:
        raise ValueError(f"{prefix}PORT={port_text!r} is not a port")
    cert = env.get(f"{prefix}TLS_CERT")
    if not cert:
        return f"http://127.0.0.1:{port_text}/readyz", None
    context = ssl.create_default_context(cafile=cert)
    context.verify_flags |= ssl.VERIFY_X509_PARTIAL_CHAIN  # the service's own leaf is the trust anchor
    return f"https://127.0.0.1:{port_text}/readyz", context


def _check(url: str, context: ssl.SSLContext | None) -> int:
    try:
        with urllib.request.urlopen(url, timeout=2, context=context) as r:  # noqa: S310 - the container's own URL
            ok = r.status == 200
    except (urllib.error.URLError, OSError, ValueError) as exc:
        print(f"{url}: {exc}", file=sys.stderr)
        return 1
    return 0 if ok else 1


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if args and args[0] in ("-h", "--help"):
        print(USAGE, file=sys.stderr)
        return 0
    if len(args) == 2 and args[0] == "--service":
        try:
            url, context = service_target(args[1])
        except (ValueError, OSError, ssl.SSLError) as exc:  # OSError, SSLError: an unreadable certificate
            print(f"healthcheck: {exc}", file=sys.stderr)
            return 2
        return _check(url, context)
    ca = None
    if len(args) == 3 and args[0] == "--ca":
        ca, args = args[1], args[2:]
    if len(args) != 1 or args[0].startswith("-"):
        print(USAGE, file=sys.stderr)
        return 2
    try:
        context = None if ca is None else ssl.create_default_context(cafile=ca)
    except (OSError, ssl.SSLError) as exc:
        print(f"healthcheck: --ca {ca}: {exc}", file=sys.stderr)
        return 2
    return _check(args[0], context)


if __name__ == "__main__":
    raise SystemExit(main())
