"""Client failover for replicated serving (docs/replicas.md, "Failover"): what a session keeps
so that it can move to another replica when its own becomes unreachable.

A session under failover holds its last snapshot and every step request sent since with the
response it got. When a call fails in a way that says the replica is gone, the session
restores the snapshot through the proxy (which routes it to a live replica), sends the
recorded requests again and checks that every response is bit for bit the one already
received (the server's outputs do not depend on load or process on CPU: docs/serving.md,
"Determinism"), then sends the failed request. The caller sees no failure; a mismatch is an
`SdvtError` DATA_LOSS, since the session could not be moved faithfully.
"""

from __future__ import annotations

import json
import secrets
from dataclasses import dataclass, field

# Routing (docs/replicas.md): the client sets the session key on every call of a session; a
# replicated endpoint's proxy sets REPLICATED_HEADER on every response.
SESSION_KEY_HEADER = "x-sdvt-session-key"
REPLICATED_HEADER = "x-sdvt-replicated"

# Answers that mean "this replica cannot serve the session any more": it is unreachable
# (UNAVAILABLE) or does not answer in time, the proxy reset the stream when it died
# (CANCELLED), or the replica the proxy now routes to never had the session (NOT_FOUND). The
# server's own errors (invalid input, a stale seq, INTERNAL for a non-finite result) are not.
FAILOVER_CODES = frozenset({"UNAVAILABLE", "CANCELLED", "DEADLINE_EXCEEDED", "NOT_FOUND"})


def new_session_key() -> str:
    """The routing key a session carries on every call (a proxy hashes it to a replica)."""
    return secrets.token_hex(16)


def restore_key(snapshot: bytes) -> str:
    """The routing key to restore `snapshot` under: the one it was taken with, which the server
    writes into the snapshot's JSON payload (docs/serving.md, "Snapshots"), so that behind a
    proxy the restore reaches the replica of the live session and its epoch fence holds; a new
    key for a snapshot without one."""
    magic, header = b"SDVTSNAP", 16
    if snapshot[: len(magic)] == magic and len(snapshot) >= header:
        length = int.from_bytes(snapshot[12:header], "little")
        try:
            key = json.loads(snapshot[header : header + length]).get("routing_key")
        except (ValueError, AttributeError):
            key = None
        if isinstance(key, str) and key:
            return key
    return new_session_key()


@dataclass(frozen=True)
class Failover:
    """How a session under failover keeps itself movable.

    - `snapshot_every`: also snapshot after this many steps within a rollout (0: only at
      creation and after every rollout end; a Meta-World rollout is 500 steps, so a failover
      replays at most that many).
    - `attempts`: restores tried before giving up (each through the proxy, which routes to a
      live replica), `backoff_s` the wait before the second, doubled after each."""

    snapshot_every: int = 0
    attempts: int = 5
    backoff_s: float = 0.2

    def __post_init__(self) -> None:
        if self.snapshot_every < 0 or self.attempts < 1 or self.backoff_s < 0:
            raise ValueError(f"invalid failover settings: {self}")


@dataclass
class Journal:
    """The last snapshot and the (request, serialized response) of every step since."""

    snapshot: bytes
    steps: list[tuple[object, bytes]] = field(default_factory=list)
    # Times the session moved to another replica.
    failovers: int = 0

    def rebase(self, snapshot: bytes) -> None:
        self.snapshot = snapshot
        self.steps.clear()
