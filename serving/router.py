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
``access_control``). ``--cfg KEY:VALUE`` is zenohd's too (a JSON5 value at a configuration path), so a compose
file can configure TLS for either image:

    edgecloud-zenoh-router --listen tls/0.0.0.0:7447 \
        --cfg 'transport/link/tls/listen_certificate:"/certs/router.pem"' \
        --cfg 'transport/link/tls/listen_private_key:"/certs/router.key"'

The TLS paths given so (``listen_certificate``, ``listen_private_key``, ``root_ca_certificate``,
``enable_mtls``) and ``transport/auth/usrpwd/dictionary_file`` are the settings ``--tls-cert``, ``--tls-key``,
``--tls-root-ca``, ``--tls-mtls`` and ``--auth-dictionary`` set, checked the same way; any other key goes into
the configuration as it is. ``-c FILE`` is zenohd's configuration file, applied first; an ``access_control``
block in it is checked as ``--acl``'s. So the site's authentication and access control (``make certs``
writes ``zenoh-users.txt`` and ``zenoh-acl.json5``) reach either router the same way:

    edgecloud-zenoh-router -c certs/zenoh-acl.json5 --listen tls/0.0.0.0:7447 \
        --cfg 'transport/auth/usrpwd/dictionary_file:"certs/zenoh-users.txt"' --cfg ...
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
from collections.abc import Sequence
from pathlib import Path
from types import FrameType
from typing import Any

from selector.help_format import HelpFormatter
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
                                formatter_class=HelpFormatter)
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
    p.add_argument("-c", "--config", type=Path, metavar="PATH",
                   help="zenohd's: a zenoh configuration file (JSON5), applied first; the flags and --cfg go on top. "
                        "Its access_control block, if any, is checked like --acl's (make certs writes one, "
                        "zenoh-acl.json5)")
    p.add_argument("--cfg", action="append", default=[], metavar="KEY:VALUE", type=_cfg,
                   help="zenohd's: a JSON5 VALUE at the configuration path KEY, such as "
                        "'transport/link/tls/listen_certificate:\"/certs/router.pem\"' (repeatable)")
    return p


#: ``--cfg`` keys that are settings of :class:`ZenohSettings` (checked like their flags), and their JSON types
_CFG_SETTINGS: dict[str, tuple[str, type]] = {
    "transport/link/tls/listen_certificate": ("tls_cert", str),
    "transport/link/tls/listen_private_key": ("tls_key", str),
    "transport/link/tls/root_ca_certificate": ("tls_root_ca", str),
    "transport/link/tls/enable_mtls": ("tls_mtls", bool),
    "transport/auth/usrpwd/dictionary_file": ("auth_dictionary", str),
}


def _cfg(text: str) -> tuple[str, str]:
    key, sep, value = text.partition(":")
    if not sep or not key.strip("/ ") or not value.strip():
        raise argparse.ArgumentTypeError(f"{text!r} is not KEY:VALUE (a configuration path, a colon, a JSON5 "
                                         "value, such as 'scouting/gossip/enabled:false')")
    return key.strip("/ "), value


def _cfg_settings(pairs: Sequence[tuple[str, str]]) -> tuple[dict[str, Any], list[tuple[str, str]]]:
    """Split ``--cfg`` pairs into ZenohSettings keywords (the TLS ones, values parsed) and the rest."""
    settings: dict[str, Any] = {}
    rest = []
    for key, value in pairs:
        if key not in _CFG_SETTINGS:
            rest.append((key, value))
            continue
        name, kind = _CFG_SETTINGS[key]
        try:
            parsed = json.loads(value)
        except ValueError:
            parsed = None
        if not isinstance(parsed, kind):
            raise ZenohSettingError(name, f"--cfg {key}: {value!r} is not a JSON {kind.__name__} "
                                          "(a path is quoted: '\"/certs/router.pem\"')")
        settings[name] = Path(parsed) if isinstance(parsed, str) else parsed
    return settings, rest


def _config_file(path: Path) -> tuple[Any, bool]:
    """zenohd's ``-c``: the file's configuration, and whether it holds an ``access_control`` block."""
    import zenoh

    if not path.is_file():
        raise ZenohSettingError("config", f"no file at {path}")
    try:
        conf = zenoh.Config.from_file(str(path))
        block = json.loads(conf.get_json("access_control"))
    except Exception as exc:  # zenoh's own error type: JSON5 syntax or a schema violation
        raise ZenohSettingError("config", f"{path} is not a zenoh configuration file: "
                                f"{str(exc).split(' at /')[0]}") from None
    return conf, bool(block.get("enabled"))


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    listen = args.listen or ["tcp/0.0.0.0:7447"]
    for endpoint in (*listen, *args.connect):
        if "/" not in endpoint:
            print(f"edgecloud-zenoh-router: error: {endpoint!r} is not an endpoint (proto/address:port, "
                  "such as tcp/0.0.0.0:7447)", file=sys.stderr)
            return 2
    try:
        from_cfg, extra = _cfg_settings(args.cfg)
        security = security_from_args(args)
        for name, value in from_cfg.items():
            if security.get(name) not in (None, False) and security[name] != value:
                raise ZenohSettingError(name, "given twice, by its flag and by --cfg, with different values")
        base = None
        if args.config is not None:
            base, has_acl = _config_file(args.config)
            if has_acl:
                if security.get("acl") is not None:
                    raise ZenohSettingError("acl", f"given twice: by --acl and in {args.config}")
                security["acl"] = args.config
        settings = ZenohSettings("router", connect=tuple(args.connect), listen=tuple(listen),
                                 multicast_scouting=args.multicast, **{**security, **from_cfg})
        conf = make_config(settings, base)  # reads and checks the ACL file
    except ZenohSettingError as exc:
        print(f"edgecloud-zenoh-router: error: {exc.named(setting_flag(exc.setting))}", file=sys.stderr)
        return 2
    for key, value in extra:
        try:
            conf.insert_json5(key, value)
        except Exception as exc:  # zenoh's own error type: an unknown key or a value of the wrong type
            print(f"edgecloud-zenoh-router: error: --cfg {key}:{value}: {exc}", file=sys.stderr)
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
