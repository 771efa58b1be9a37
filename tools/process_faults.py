"""The process faults of a faults file (model/faults.py ProcessFault), executed by ``platoon run``
at the world's tick: ``kill`` (SIGKILL; the killed role, agent or leader, is restarted with
``--rejoin``, no sooner than the fault's duration in simulated time after the kill: an outage of
a known length whatever the machine's speed), ``freeze`` (SIGSTOP, SIGCONT after the fault's
duration) and ``slow`` (stopped for slow_ms of every 50 ms for the duration: the process misses
deadlines)."""

from __future__ import annotations

import logging
import signal
import threading
import time
from collections.abc import Sequence
from typing import Any

from platoon.model.faults import ProcessFault
from platoon.tools.processes import ManagedProcess

log = logging.getLogger("platoon.supervisor")

SLOW_PERIOD_S = 0.05  # a slow fault's cycle: stopped for slow_ms of every SLOW_PERIOD_S
SLOW_MAX_MS = 45.0  # at most this much of a cycle stopped


class ProcessFaults:
    """The faults still to execute, those executed (``log``, for metrics.json), the roles a
    fault took down for good (``no_restart``) and the roles a kill holds down until a world
    tick (``down_until``)."""

    def __init__(self, faults: Sequence[ProcessFault], dt: float) -> None:
        self.pending = list(faults)
        self.dt = dt
        self.log: list[dict[str, Any]] = []
        self.no_restart: set[str] = set()
        self.down_until: dict[str, int] = {}

    def held_down(self, role: str, tick: int) -> bool:
        """True while a kill's duration keeps ``role`` from being restarted (the world at
        ``tick``)."""
        return tick < self.down_until.get(role, -1)

    def near(self, tick: int, within_s: float) -> bool:
        """True if a pending fault is due within ``within_s`` simulated seconds of ``tick``."""
        t = max(tick, 0) * self.dt
        return any(f.at - t <= within_s for f in self.pending)

    def due(self, tick: int) -> list[ProcessFault]:
        """The pending faults due at ``tick`` (at or before its time), no longer pending."""
        t = tick * self.dt
        due = [f for f in self.pending if f.at <= t]
        self.pending = [f for f in self.pending if f not in due]
        return due

    def execute(self, fault: ProcessFault, proc: ManagedProcess, tick: int) -> None:
        """Apply ``fault`` to ``proc`` at ``tick`` and log it."""
        t = tick * self.dt
        self.log.append(
            {"kind": fault.kind, "target": fault.target, "at_s": round(t, 3), "pid": proc.pid,
             "duration_s": fault.duration}
        )  # fmt: skip
        log.info("fault: %s %s at t = %.2f s", fault.kind, fault.target, t)
        if fault.kind == "kill":
            if fault.duration > 0:
                self.down_until[fault.target] = tick + round(fault.duration / self.dt)
            proc.signal(signal.SIGKILL)
        elif fault.kind == "freeze":
            proc.signal(signal.SIGSTOP)
            threading.Timer(fault.duration, proc.signal, args=(signal.SIGCONT,)).start()
        elif fault.kind == "slow":
            threading.Thread(target=slow_down, args=(proc, fault), daemon=True).start()


def slow_down(proc: ManagedProcess, fault: ProcessFault) -> None:
    """A ``slow`` fault: the process is stopped for slow_ms of every 50 ms for the duration."""
    end = time.monotonic() + fault.duration
    pause = min(fault.slow_ms, SLOW_MAX_MS) / 1000.0
    while time.monotonic() < end and proc.running:
        proc.signal(signal.SIGSTOP)
        time.sleep(pause)
        proc.signal(signal.SIGCONT)
        time.sleep(SLOW_PERIOD_S - pause)
