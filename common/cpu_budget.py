"""Where a role's own thread spends its CPU: thread CPU time per named phase of its loop.

A :class:`CpuBudget` adds up ``time.thread_time_ns`` (the calling thread's CPU time: time spent
blocked in a ``recv`` or waiting for a CPU does not count) between marks, per phase, and reports
the mean per tick. The agent keeps one for its tick loop (agent/main.py) and logs it when it
finishes, so every run's logs say what one tick cost in compute, serialisation and the Zenoh
calls; bench/distributed.py prints the medians over the agents beside each thread's CPU from
/proc. A mark is one ``clock_gettime`` system call, about 1 us: an agent makes about ten
a tick, under 1 % of its tick.
"""

from __future__ import annotations

import time
from collections.abc import Iterable

_now = time.thread_time_ns


class CpuBudget:
    """Thread CPU time per phase. ``mark()`` starts a span; ``add(phase)`` charges the CPU time
    since the last mark (or add) to ``phase`` and starts the next span; ``tick()`` counts one
    tick of the loop. Only the thread that marks may use it."""

    def __init__(self, phases: Iterable[str]) -> None:
        self.ns = dict.fromkeys(phases, 0)
        self.ticks = 0
        self._last = _now()

    def mark(self) -> None:
        self._last = _now()

    def add(self, phase: str) -> None:
        now = _now()
        self.ns[phase] += now - self._last  # KeyError for a phase not declared: a bug
        self._last = now

    def tick(self) -> None:
        self.ticks += 1

    def per_tick_us(self) -> dict[str, float]:
        """Mean CPU time per tick of every phase [us] (zeros before the first tick)."""
        n = max(self.ticks, 1)
        return {phase: ns / n / 1e3 for phase, ns in self.ns.items()}

    def summary(self) -> str:
        """``cpu per tick: vnf 243 us, ... (total 1146 us over 4001 ticks)``, for the log."""
        us = self.per_tick_us()
        parts = ", ".join(f"{phase} {v:.0f} us" for phase, v in us.items())
        return f"cpu per tick: {parts} (total {sum(us.values()):.0f} us over {self.ticks} ticks)"


def parse_summary(line: str) -> dict[str, float] | None:
    """The phases of a :meth:`CpuBudget.summary` found in ``line`` [us per tick], or None."""
    head, sep, rest = line.partition("cpu per tick: ")
    if not sep:
        return None
    body = rest.split(" (total ", 1)[0]
    out: dict[str, float] = {}
    for part in body.split(", "):
        name, _, value = part.rpartition(" ")
        if value != "us":
            return None
        phase, _, number = name.rpartition(" ")
        try:
            out[phase] = float(number)
        except ValueError:
            return None
    return out
