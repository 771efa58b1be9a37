"""The receiver-side check of one link, applied after :func:`platoon.common.wire.decode`:
expected sender, no duplicate or older tick, not older than a staleness limit. A batch's
messages (:func:`platoon.common.wire.decode_many`) are seen one by one, in order.

The refusal reasons are the four constants below, beside the wire's own (common.wire.REASONS).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

WRONG_SENDER = "wrong-sender"
DUPLICATE = "duplicate"
OUT_OF_ORDER = "out-of-order"
STALE = "stale"


@dataclass(slots=True, kw_only=True)
class LinkGuard:
    """Accepts the decoded messages of one link, in tick order, from one sender.

    ``sender``: the expected ``msg.j`` (None: the message type carries no sender, e.g.
    LeaderCmdMsg). ``max_age_ticks``: a message with ``now_tick - msg.tick > max_age_ticks`` is
    stale. State (mutated by :meth:`accept`): ``last_tick`` of the last accepted message,
    ``accepted`` count and ``refused`` counts per reason.
    """

    sender: int | None
    max_age_ticks: int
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
        return None

    def age(self, now_tick: int) -> int | None:
        """Ticks since the last accepted message's tick (None if nothing accepted yet)."""
        return None if self.last_tick is None else now_tick - self.last_tick
