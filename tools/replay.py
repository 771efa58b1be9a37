"""The supervisor's replay of a run's recent traffic, for a recorder that crashed.

A recorder killed outright loses what it had not yet made durable (at most its last segment,
tools/recorder.py) and everything put on the bus until its replacement has subscribed. The
supervisor (tools/supervisor.py) therefore keeps its own subscription to ``platoon/<run>/**``
(:class:`ReplayBuffer`), undecoded, and trims it by the recorder's watermark, the EventMsg
``recorded`` it puts after each durable segment: a watermark drops what came before the
last-but-one before it, so that the buffer always covers the last two durable segments and
everything since (a margin for the time the watermark takes to reach the supervisor). When the
recorder is restarted (``--resume``) and subscribed, the supervisor writes the buffer to
``<out>/segments/replay-<pid>.bin`` (:func:`write_replay`, atomic) and the new recorder takes it
(:func:`read_replay`): with its segments and its live subscription, every tick.

The file: a sequence of records ``<d I I`` (the sample's router timestamp, NaN if none; the
key's and the payload's byte lengths), then the key (UTF-8) and the payload.
"""

from __future__ import annotations

import logging
import math
import struct
from collections import deque
from pathlib import Path

from platoon.common import keys, wire
from platoon.common.bus import Bus, Sample, sample_bytes
from platoon.tools.runfolder import write_atomic

log = logging.getLogger("platoon.supervisor")

RECORDED_EVENT = "recorded"  # tools/recorder.py's watermark: ticks <= its tick are durable
CAPACITY = 2_000_000  # samples held at most (overflow counted: the replay is then short)
# [bytes] held at most (common.bus.sample_bytes), the subscription's queue and the buffer each:
# two segments of a 25-agent run and what follows them are about 15 MB; beyond it a sample is
# refused and counted in ``overflowed`` (the replay is then short, and says so)
BUDGET = 64 << 20
_HEAD = struct.Struct("<dII")


class ReplayBuffer:
    """What the run put on the bus since the recorder's last-but-one watermark (module
    docstring). ``pump()`` moves what arrived into the buffer (call it often); ``samples()`` is
    the buffer, oldest first."""

    def __init__(self, bus: Bus, run: str) -> None:
        self.events_key = keys.events(run)
        self._sub = bus.subscribe(keys.everything(run), capacity=CAPACITY, budget=BUDGET)
        self._held: deque[Sample] = deque()
        self._held_bytes = 0
        self._refused = 0  # samples beyond BUDGET in the buffer
        self._dropped = 0  # samples trimmed so far
        self._marks: deque[int] = deque([0, 0])  # absolute positions of the last two marks
        self.watermark = -1  # the recorder's last durable tick

    @property
    def overflowed(self) -> int:
        sub = self._sub
        over = getattr(sub, "overflowed", 0) + sum(getattr(sub, "refused", {}).values())
        return int(over) + self._refused

    def pump(self) -> None:
        for s in self._sub.drain():
            size = sample_bytes(s)
            if self._held_bytes + size > BUDGET:
                self._refused += 1
                continue
            self._held.append(s)
            self._held_bytes += size
            if s.key == self.events_key:
                self._watermark(s)

    def _watermark(self, s: Sample) -> None:
        try:
            ev = wire.decode(s.payload, wire.EventMsg)
        except wire.DecodeError:
            return
        if ev.kind != RECORDED_EVENT or ev.source != "recorder" or ev.tick <= self.watermark:
            return
        self.watermark = ev.tick
        here = self._dropped + len(self._held)
        oldest = self._marks.popleft()  # what came before the last-but-one mark goes
        for _ in range(oldest - self._dropped):
            self._held_bytes -= sample_bytes(self._held.popleft())
        self._dropped = max(self._dropped, oldest)
        self._marks.append(here)

    def samples(self) -> list[Sample]:
        self.pump()
        return list(self._held)

    def close(self) -> None:
        self._sub.close()


def write_replay(path: Path, samples: list[Sample]) -> int:
    """Write ``samples`` to ``path`` (atomically); returns the bytes written."""
    parts = []
    for s in samples:
        key = s.key.encode("utf-8")
        stamp = math.nan if s.timestamp is None else float(s.timestamp)
        parts += [_HEAD.pack(stamp, len(key), len(s.payload)), key, s.payload]
    data = b"".join(parts)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, data)
    return len(data)


def read_replay(path: Path) -> list[Sample]:
    """The samples of a replay file (ValueError naming the file if it is cut short)."""
    data = Path(path).read_bytes()
    out, pos = [], 0
    while pos < len(data):
        if pos + _HEAD.size > len(data):
            raise ValueError(f"{path}: replay file cut short at byte {pos}")
        stamp, nk, np_ = _HEAD.unpack_from(data, pos)
        pos += _HEAD.size
        if pos + nk + np_ > len(data):
            raise ValueError(f"{path}: replay file cut short at byte {pos}")
        key = data[pos : pos + nk].decode("utf-8")
        payload = data[pos + nk : pos + nk + np_]
        pos += nk + np_
        out.append(Sample(key, payload, timestamp=None if math.isnan(stamp) else stamp))
    return out
