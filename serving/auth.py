"""Bearer tokens: who presented one, found in constant time, and the file that holds a service's tokens.

A token file has one ``id:token`` line per holder (``#`` comments and blank lines are ignored), for instance the
robots allowed to use an edge::

    robot1:0c5d7f3e...
    robot2:b71e90aa...

:class:`BearerTokens` compares a presented token with every token it holds, each with ``hmac.compare_digest``
on SHA-256 digests: the digests have one length, and no comparison is skipped, so neither a token's length nor
which holder matched shows in the time taken. Tokens are kept as ``SecretStr``; no error message, log line or
``repr`` here shows one (an error about a file names the line, never its text).

:class:`TokenFile` serves a file's tokens and reads it again when it changes (checked at most once a
``check_every_s``, by its size, modification time and inode), so a robot is added or a token rotated
without a restart: ``make certs CERT_ARGS="--robot robot2"`` rewrites the file in place, a Kubernetes secret
swaps a symlink. A file that no longer reads keeps the last good tokens, with one warning per change.

Example::

    tokens = TokenFile("certs/robot-tokens.txt")
    app.post("/v1/infer", dependencies=[Depends(bearer_dependency(tokens, "a robot's token"))])
"""

from __future__ import annotations

import hashlib
import hmac
import logging
import os
import threading
import time
from collections.abc import Awaitable, Callable, Mapping
from pathlib import Path
from typing import Protocol

from fastapi import Depends
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from pydantic import SecretStr

from serving.errors import Unauthorized

__all__ = ["BearerTokens", "TokenFile", "TokenFileError", "TokenHolders", "bearer_dependency", "read_token_file"]

log = logging.getLogger("edgecloud.auth")


class TokenFileError(ValueError):
    """A token file that cannot be used: unreadable, or a line that is not ``id:token``."""


def read_token_file(path: str | os.PathLike[str]) -> dict[str, SecretStr]:
    """The ``id -> token`` lines of ``path``. Ids and tokens are stripped; both must be non-empty, ids unique,
    tokens without spaces (an HTTP header could not carry them whole)."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise TokenFileError(f"{path}: cannot read it ({type(exc).__name__})") from None
    out: dict[str, SecretStr] = {}
    for n, raw in enumerate(text.splitlines(), 1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        holder, sep, token = (part.strip() for part in line.partition(":"))
        if not sep or not holder or not token or any(c.isspace() for c in token):
            raise TokenFileError(f"{path}, line {n}: not 'id:token' (an id, a colon, a token without spaces)")
        if holder in out:
            raise TokenFileError(f"{path}, line {n}: the id {holder!r} appears twice")
        out[holder] = SecretStr(token)
    if not out:
        raise TokenFileError(f"{path}: no 'id:token' line")
    return out


def _digest(token: str) -> bytes:
    return hashlib.sha256(token.encode()).digest()


class BearerTokens:
    """The holders of a service's tokens, and the holder of a presented token (``None``: no one)."""

    def __init__(self, tokens: Mapping[str, SecretStr]) -> None:
        self._digests = [(holder, _digest(t.get_secret_value())) for holder, t in tokens.items()]
        if any(not t.get_secret_value() for t in tokens.values()):
            raise ValueError("a token must not be empty")

    def __len__(self) -> int:
        return len(self._digests)

    def __repr__(self) -> str:
        return f"BearerTokens({len(self)} holders)"

    def holder(self, presented: str | None) -> str | None:
        if presented is None:
            return None
        got = _digest(presented.strip())
        found = None
        for holder, expected in self._digests:  # every one, found or not
            if hmac.compare_digest(got, expected):
                found = holder
        return found


class TokenHolders(Protocol):
    """What :func:`bearer_dependency` asks of its tokens."""

    def holder(self, presented: str | None) -> str | None: ...


def _signature(path: Path) -> tuple[int, int, int, int] | None:
    try:
        st = path.stat()  # follows a symlink: a Kubernetes secret's update swaps one
    except OSError:
        return None
    return st.st_ino, st.st_dev, st.st_size, st.st_mtime_ns


class TokenFile:
    """The tokens of a token file (:func:`read_token_file`), read again when the file changes.

    ``holder`` stats the file at most once every ``check_every_s`` seconds; when its inode, size or
    modification time changed it reads it again. A file that is gone or does not parse keeps the tokens of
    the last good read, with a warning (naming the file and the line, never a token) once per change. The
    first read must succeed (:class:`TokenFileError` otherwise)."""

    def __init__(self, path: str | os.PathLike[str], *, check_every_s: float = 1.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.path = Path(path)
        self.check_every_s = check_every_s
        self._clock = clock
        self._lock = threading.Lock()
        self._sig = _signature(self.path)
        self._tokens = BearerTokens(read_token_file(self.path))
        self._checked = clock()
        #: how many times the file was read again, and failed to be
        self.reloads = 0
        self.failed_reloads = 0

    def __len__(self) -> int:
        return len(self._tokens)

    def __repr__(self) -> str:
        return f"TokenFile({str(self.path)!r}, {len(self)} holders)"

    def _maybe_reload(self) -> None:
        now = self._clock()
        if now - self._checked < self.check_every_s:
            return
        with self._lock:
            if now - self._checked < self.check_every_s:
                return
            self._checked = now
            sig = _signature(self.path)
            if sig == self._sig:
                return
            self._sig = sig
            try:
                tokens = BearerTokens(read_token_file(self.path))
            except (TokenFileError, ValueError) as exc:
                self.failed_reloads += 1
                log.warning("%s changed but cannot be used (%s): keeping the %d tokens read before", self.path, exc,
                            len(self._tokens))
                return
            self._tokens = tokens
            self.reloads += 1
            log.info("%s read again: %d token holders", self.path, len(tokens))

    def holder(self, presented: str | None) -> str | None:
        self._maybe_reload()
        return self._tokens.holder(presented)


def bearer_dependency(tokens: TokenHolders, description: str, *,
                      on_refusal: Callable[[], object] | None = None) -> Callable[..., Awaitable[str]]:
    """A FastAPI dependency that answers the holder of the request's bearer token, declared through
    ``HTTPBearer`` so that the OpenAPI schema documents it; a missing or unknown token raises
    :class:`~serving.errors.Unauthorized` (401, ``WWW-Authenticate: Bearer``), after ``on_refusal()``."""
    scheme = HTTPBearer(auto_error=False, description=description)

    async def check(creds: HTTPAuthorizationCredentials | None = Depends(scheme)) -> str:  # noqa: B008
        holder = tokens.holder(None if creds is None else creds.credentials)
        if holder is None:
            if on_refusal is not None:
                on_refusal()
            raise Unauthorized()
        return holder

    return check
