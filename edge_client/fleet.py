"""Several edges at one site share the site's robots: each robot's frames are answered by exactly one live edge.

The edges of a fleet group (``EDGECLOUD_EDGE_FLEET_GROUP``) each declare a Zenoh liveliness token,
``edgecloud/fleet/<group>/<name>``, and watch the group's tokens. A robot belongs to the live edge with the
highest rendezvous hash of (edge, robot) (highest random weight hashing, Thaler and Ravishankar 1998): every
edge computes the same owner from the same member set without talking to the others, and when an edge joins
or leaves only the robots it takes or held change hands. Zenoh removes the token of an edge whose session
closes, or whose process dies (its TCP link closes), or whose link stays silent past the lease: its robots go
to the others at once, with no coordinator to fail.

The edges all subscribe to every robot's frames; an edge drops the frames of robots it does not own before
reading their payload. That costs the site's LAN a copy of every frame per edge, which a site with a few edges
affords; the alternative (per-robot subscriptions redeclared on every change of membership) would not lose a
frame less.

While membership changes, the two sides can disagree for the time a token takes to propagate (a
millisecond on a LAN): a frame may then be answered twice (robots keep the first answer for a frame id) or
not at all (the robot's next frame is answered).
"""

from __future__ import annotations

import hashlib
import logging
import threading
from collections.abc import Iterable
from typing import Any

from serving.zenoh_util import fleet_key

__all__ = ["Membership", "owner_of"]

log = logging.getLogger(__name__)


def _weight(member: str, robot: str) -> int:
    return int.from_bytes(hashlib.blake2b(f"{member}\x00{robot}".encode(), digest_size=8).digest(), "big")


def owner_of(robot: str, members: Iterable[str]) -> str | None:
    """The member that owns ``robot``: the highest rendezvous weight (ties, impossible in practice, go to the
    greater name); ``None`` without members."""
    return max(members, key=lambda m: (_weight(m, robot), m), default=None)


class Membership:
    """This edge's view of its fleet group, kept current by Zenoh's liveliness (callbacks on zenoh's threads;
    :meth:`owns` is safe from any thread)."""

    def __init__(self, session: Any, group: str, name: str) -> None:
        for label, value in (("group", group), ("name", name)):
            if not value or any(c in value for c in "/*$?#"):
                raise ValueError(f"fleet {label} {value!r} must be a non-empty key chunk (no / * $ ? #)")
        self.group, self.name = group, name
        self._session = session
        self._lock = threading.Lock()
        self._others: frozenset[str] = frozenset()
        self._owners: dict[str, bool] = {}
        self.changes = 0
        self._token: Any = None
        self._subscriber: Any = None

    def start(self) -> None:
        """Watch the group (with the tokens already declared), then declare this edge's own token: an edge
        that joins knows the group before the others hand it robots."""
        live = self._session.liveliness()
        self._subscriber = live.declare_subscriber(fleet_key(self.group), self._on_token, history=True)
        self._token = live.declare_token(fleet_key(self.group, self.name))
        log.info("fleet group %s: joined as %s", self.group, self.name)

    def stop(self) -> None:
        """Leave the group first (the others take this edge's robots at once), then stop watching."""
        if self._token is not None:
            self._token.undeclare()
            self._token = None
        if self._subscriber is not None:
            self._subscriber.undeclare()
            self._subscriber = None

    @property
    def members(self) -> list[str]:
        return sorted(self._others | {self.name})

    def owns(self, robot: str) -> bool:
        owned = self._owners.get(robot)
        if owned is None:
            with self._lock:
                owned = owner_of(robot, self._others | {self.name}) == self.name
                self._owners[robot] = owned
        return owned

    def owner(self, robot: str) -> str | None:
        return owner_of(robot, self._others | {self.name})

    def update(self, member: str, alive: bool) -> None:
        """One token's news (public for tests; the subscriber calls it)."""
        if member == self.name:
            return
        with self._lock:
            others = self._others | {member} if alive else self._others - {member}
            if others == self._others:
                return
            self._others = others
            self._owners = {}
            self.changes += 1
        log.info("fleet group %s: %s %s; members %s", self.group, member, "joined" if alive else "left",
                 ", ".join(self.members))

    def _on_token(self, sample: Any) -> None:  # zenoh's thread
        import zenoh

        try:
            member = str(sample.key_expr).rsplit("/", 1)[1]
            self.update(member, sample.kind == zenoh.SampleKind.PUT)
        except Exception:  # never let a malformed token kill zenoh's thread
            log.exception("ignoring a malformed fleet token")

    def telemetry(self) -> dict[str, Any]:
        return {"group": self.group, "name": self.name, "members": self.members, "changes": self.changes}
