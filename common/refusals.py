"""Refusal accounting and events: every role counts the messages it refuses, by link and reason,
logs them without flooding, and can publish them as EventMsgs on ``platoon/<run>/events``."""

from __future__ import annotations

import contextlib
import logging
from dataclasses import dataclass, field

from platoon.common.bus import BusError, Publisher
from platoon.common.wire import MAX_LONG_TEXT, EncodeError, EventMsg, encode

# Refusal reasons beyond common.wire.REASONS and common.link_guard's
FUTURE = "future"  # a tick the receiver cannot have asked for yet
BAD_KEY = "bad-key"  # a sample on a key outside the scheme


@dataclass(slots=True)
class Refusals:
    """Counts refused messages per (link, reason) and logs them without flooding: the first
    ``log_first`` of each pair, then every ``log_every``-th. If an events publisher is given, the
    logged ones are also published as EventMsg(kind="refused")."""

    source: str  # who refuses, e.g. "agent/3"
    log: logging.Logger
    events: Publisher | None = None
    log_first: int = 5
    log_every: int = 1000
    publish_every: bool = False  # log (DEBUG beyond the first) and publish every refusal
    counts: dict[tuple[str, str], int] = field(default_factory=dict)

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    def by_reason(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for (_, reason), n in self.counts.items():
            out[reason] = out.get(reason, 0) + n
        return out

    def refuse(self, link: str, reason: str, detail: str, tick: int, t: float) -> None:
        n = self.counts.get((link, reason), 0) + 1
        self.counts[(link, reason)] = n
        loud = n <= self.log_first or n % self.log_every == 0
        if loud:
            self.log.warning("refused on %s (%s, #%d): %s", link, reason, n, detail)
        elif self.publish_every:
            self.log.debug("refused on %s (%s, #%d): %s", link, reason, n, detail)
        if loud or self.publish_every:
            publish_event(
                self.events, tick, t, self.source, "refused", f"{link}: {reason}: {detail}"
            )


def publish_event(
    pub: Publisher | None, tick: int, t: float, source: str, kind: str, detail: str
) -> None:
    """Put an EventMsg (detail cut to the wire's limit); never raises on a closed bus."""
    if pub is None:
        return
    with contextlib.suppress(BusError, EncodeError):
        pub.put(
            encode(
                EventMsg(tick=tick, t=t, source=source, kind=kind, detail=detail[:MAX_LONG_TEXT])
            )
        )
