"""The receiver-side check of one link, applied after :func:`platoon.common.wire.decode`:
expected sender, values within physical bounds (common.wire.implausible), no duplicate or older
tick, not older than a staleness limit, not further ahead of the receiver than ``max_ahead``.
A batch's messages (:func:`platoon.common.wire.decode_many`) are seen one by one, in order.

A refused message changes nothing but the refusal counts: the link's tick order
(``last_tick``) and its age (the staleness clock, :meth:`LinkGuard.age`) move only on an
accepted message, so a receiver that refuses everything its link brings sees the link as lost.
The jump ahead bound keeps a message with a tick far in the future (a forgery, a bug) from
making a receiver catch up over that many ticks.

The refusal reasons are the constants below, beside the wire's own (common.wire.REASONS).

Control messages are their owners' by key: the world's tick and its end come on keys only the
world may put (``world/tick``, ``world/ended``: common/roles.py, common/access.py); an ``end`` on
the events key, which every role may put, is refused as ``NOT_OWNER``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from platoon.common.wire import implausible

WRONG_SENDER = "wrong-sender"
DUPLICATE = "duplicate"
OUT_OF_ORDER = "out-of-order"
STALE = "stale"
TOO_FAR_AHEAD = "too-far-ahead"
IMPLAUSIBLE = "implausible"

# How far a message may be ahead of the receiver's tick [ticks]: ten seconds at 100 Hz, far
# beyond the leader's lookahead (56) and the agents' run-ahead window (64), and a catch-up
# over it costs milliseconds.
DEFAULT_MAX_AHEAD = 1000
# The world's ticks come one by one: a receiver of world/tick lets a lost one or two pass, never
# a jump from the middle of the run to its end (a forged "last tick").
WORLD_TICK_MAX_AHEAD = 50


@dataclass(slots=True, kw_only=True)
class LinkGuard:
    """Accepts the decoded messages of one link, in tick order, from one sender.

    ``sender``: the expected ``msg.j`` (None: the message type carries no sender, e.g.
    LeaderCmdMsg). ``max_age_ticks``: a message with ``now_tick - msg.tick > max_age_ticks`` is
    stale. ``max_ahead``: a message with ``msg.tick - now_tick > max_ahead`` is too far ahead
    (with ``now_tick`` the receiver's tick; a caller that has none passes the last accepted
    tick). State (mutated by :meth:`accept`): ``last_tick`` of the last accepted message,
    ``accepted`` count and ``refused`` counts per reason.
    """

    sender: int | None
    max_age_ticks: int
    max_ahead: int = DEFAULT_MAX_AHEAD
    last_tick: int | None = None
    accepted: int = 0
    refused: dict[str, int] = field(default_factory=dict)

    def accept(self, msg: Any, now_tick: int) -> str | None:
        """None if msg is accepted (and becomes the latest), else the refusal reason."""
        reason = self.check(msg, now_tick)
        if reason is None:
            self.last_tick = msg.tick
            self.accepted += 1
        else:
            self.refused[reason] = self.refused.get(reason, 0) + 1
        return reason

    def check(self, msg: Any, now_tick: int) -> str | None:
        """The refusal reason :meth:`accept` would give, without changing any state."""
        if getattr(msg, "j", None) != self.sender:
            return WRONG_SENDER
        tick = msg.tick
        if self.last_tick is not None:
            if tick == self.last_tick:
                return DUPLICATE
            if tick < self.last_tick:
                return OUT_OF_ORDER
        if now_tick - tick > self.max_age_ticks:
            return STALE
        if tick - now_tick > self.max_ahead:
            return TOO_FAR_AHEAD
        if implausible(msg) is not None:
            return IMPLAUSIBLE
        return None

    def why(self, msg: Any) -> str:
        """The physical bound a refused message broke, else ""."""
        return implausible(msg) or ""

    def age(self, now_tick: int) -> int | None:
        """Ticks since the last accepted message's tick (None if nothing accepted yet)."""
        return None if self.last_tick is None else now_tick - self.last_tick


NOT_OWNER = "not-owner"
