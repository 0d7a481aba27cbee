"""Bearer tokens: who presented one, found in constant time, and the file that holds a service's tokens.

A token file has one ``id:token`` line per holder (``#`` comments and blank lines are ignored), for instance the
robots allowed to use an edge::

    robot1:0c5d7f3e...
    robot2:b71e90aa...

:class:`BearerTokens` compares a presented token with every token it holds, each with ``hmac.compare_digest``
on SHA-256 digests: the digests have one length, and no comparison is skipped, so neither a token's length nor
which holder matched shows in the time taken. Tokens are kept as ``SecretStr``; no error message, log line or
``repr`` here shows one (an error about a file names the line, never its text).

Example::

    tokens = BearerTokens(read_token_file("certs/robot_tokens.txt"))
    app.post("/v1/infer", dependencies=[Depends(bearer_dependency(tokens, "a robot's token"))])
"""

from __future__ import annotations

import hashlib
import hmac
import os
from collections.abc import Awaitable, Callable, Mapping
from pathlib import Path

from fastapi import Depends
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from pydantic import SecretStr

from serving.errors import Unauthorized

__all__ = ["BearerTokens", "TokenFileError", "bearer_dependency", "read_token_file"]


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


def bearer_dependency(tokens: BearerTokens, description: str, *,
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
