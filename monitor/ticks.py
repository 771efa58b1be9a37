"""Assembles the messages of a tick as they arrive, in any order, and hands ticks on in order.

A tick k is *ready* when every UAV still expected has delivered its VnfMsg, UavStateMsg and
UavCmdMsg of tick k, or when the newest tick the world has reached (its newest UavStateMsg) is
``max_wait_ticks`` ahead of it (it then goes on with NaN where something is missing). The
world's states are the clock, not the VnfMsgs: those run ahead of the world (up to 64 ticks at
pace max, agent/main.py "Run-ahead"), and would hand ticks on before their states came. A UAV
is no longer expected once none of its messages of a kind has arrived for
``absent_after_ticks`` ticks (a dead agent does not stall the dashboard); it is expected again
as soon as one arrives.

A monitor that starts late (or restarts) begins at the first tick it sees complete: the partial
ticks before it are discarded, not counted as drops. A message for a tick already handed on is
*late* (counted, not shown). Missing VNF messages of a handed-on tick are the link's *drops*
(the link j -> j+1 carries VnfMsg j).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

VNF, STATE, CMD = 0, 1, 2  # message kinds a tick is made of


@dataclass(frozen=True, slots=True, kw_only=True)
class TickFrame:
    """Everything of one tick; NaN rows where a message was missing (``have`` says which).

    t: simulation time [s] (from the messages; tick * dt if none carried it).
    first_arrival: when the tick's first UavStateMsg arrived, that is when the world reached it
        (its first message of any kind if no state came) (monitor clock [s]).
    have: (3, N) bool, per kind (VNF, STATE, CMD) and UAV.
    """

    tick: int
    t: float
    first_arrival: float
    vnf_p: np.ndarray  # (N, 3)
    vnf_R: np.ndarray  # (N, 3, 3)
    uav_p: np.ndarray  # (N, 3)
    uav_R: np.ndarray  # (N, 3, 3)
    uav_p_dot: np.ndarray  # (N, 3)
    v_w: np.ndarray  # (N, 3)
    f_t: np.ndarray  # (N,)
    omega_B: np.ndarray  # (N, 3) body-rate command
    have: np.ndarray  # (3, N)


class _Building:
    """The arrays of one tick while its messages come in."""

    __slots__ = (
        "tick",
        "t",
        "first_arrival",
        "state_arrival",
        "vnf_p",
        "vnf_R",
        "uav_p",
        "uav_R",
        "uav_p_dot",
        "v_w",
        "f_t",
        "omega_B",
        "have",
    )

    def __init__(self, tick: int, n: int, stamp: float) -> None:
        nan = np.nan
        self.tick = tick
        self.t = nan
        self.first_arrival = stamp
        self.state_arrival: float | None = None
        self.vnf_p = np.full((n, 3), nan)
        self.vnf_R = np.full((n, 3, 3), nan)
        self.uav_p = np.full((n, 3), nan)
        self.uav_R = np.full((n, 3, 3), nan)
        self.uav_p_dot = np.full((n, 3), nan)
        self.v_w = np.full((n, 3), nan)
        self.f_t = np.full(n, nan)
        self.omega_B = np.full((n, 3), nan)
        self.have = np.zeros((3, n), dtype=bool)

    def frame(self, dt: float) -> TickFrame:
        return TickFrame(
            tick=self.tick,
            t=self.tick * dt if np.isnan(self.t) else self.t,
            first_arrival=self.first_arrival if self.state_arrival is None else self.state_arrival,
            vnf_p=self.vnf_p,
            vnf_R=self.vnf_R,
            uav_p=self.uav_p,
            uav_R=self.uav_R,
            uav_p_dot=self.uav_p_dot,
            v_w=self.v_w,
            f_t=self.f_t,
            omega_B=self.omega_B,
            have=self.have,
        )


class TickAssembler:
    """Messages of N UAVs in, ready TickFrames out, in tick order (see the module docstring).

    ``add_*`` return False for a late message (its tick was already handed on). ``ready(stamp)``
    pops the ticks that are ready. Counters: ``late``, ``discarded`` (partial ticks before the
    first complete one), ``drops`` (N-1,) per link, missing VnfMsg of handed-on ticks.
    """

    def __init__(
        self,
        n_uavs: int,
        dt: float,
        *,
        max_wait_ticks: int = 25,
        absent_after_ticks: int = 50,
    ) -> None:
        if n_uavs < 1:
            raise ValueError(f"n_uavs must be >= 1, got {n_uavs}")
        self.n = n_uavs
        self.dt = dt
        self.max_wait_ticks = max_wait_ticks
        self.absent_after_ticks = absent_after_ticks
        self._open: dict[int, _Building] = {}
        self.newest = -1  # newest tick of a UavStateMsg: the world's
        self.next_tick: int | None = None  # ticks below it were handed on (None: not started)
        self._last_seen = np.full((3, n_uavs), -1, dtype=np.int64)  # per kind and UAV
        self._first_seen: int | None = None
        self.late = 0
        self.discarded = 0
        self.drops = np.zeros(max(n_uavs - 1, 0), dtype=np.int64)

    # --- input
    def _slot(self, kind: int, j: int, tick: int, stamp: float) -> _Building | None:
        """The tick being assembled, with UAV j's message of ``kind`` marked as in; None for a
        late message (its tick was already handed on)."""
        if self.next_tick is not None and tick < self.next_tick:
            self.late += 1
            return None
        b = self._open.get(tick)
        if b is None:
            b = self._open[tick] = _Building(tick, self.n, stamp)
            if self._first_seen is None:
                self._first_seen = tick
                self._last_seen[:] = tick  # every UAV is expected from the start
        b.have[kind, j - 1] = True
        self._last_seen[kind, j - 1] = max(self._last_seen[kind, j - 1], tick)
        return b

    def add_vnf(self, j: int, tick: int, t: float, p, R, stamp: float) -> bool:
        b = self._slot(VNF, j, tick, stamp)
        if b is None:
            return False
        b.vnf_p[j - 1] = p
        b.vnf_R[j - 1] = R
        b.t = t
        return True

    def add_state(self, j: int, tick: int, t: float, p, R, p_dot, v_w, f_t, stamp: float) -> bool:
        b = self._slot(STATE, j, tick, stamp)
        if b is None:
            return False
        i = j - 1
        b.uav_p[i] = p
        b.uav_R[i] = R
        b.uav_p_dot[i] = p_dot
        b.v_w[i] = v_w
        b.f_t[i] = f_t
        b.t = t
        if b.state_arrival is None:
            b.state_arrival = stamp
        self.newest = max(self.newest, tick)
        return True

    def add_cmd(self, j: int, tick: int, omega_B, stamp: float) -> bool:
        b = self._slot(CMD, j, tick, stamp)
        if b is None:
            return False
        b.omega_B[j - 1] = omega_B
        return True

    # --- output
    def expected(self) -> np.ndarray:
        """(3, N) bool: which UAVs' messages of each kind a tick waits for."""
        return self._last_seen >= self.newest - self.absent_after_ticks

    def _complete(self, b: _Building, expected: np.ndarray) -> bool:
        return bool(np.all(b.have | ~expected))

    def ready(self) -> list[TickFrame]:
        """Pop every tick that is ready, oldest first."""
        out: list[TickFrame] = []
        if not self._open:
            return out
        expected = self.expected()
        while self._open:
            k = min(self._open) if self.next_tick is None else self.next_tick
            b = self._open.get(k)
            if b is None:  # nothing at all arrived for tick k (nor, maybe, for a few more)
                gap = min(min(self._open), self.newest - self.max_wait_ticks + 1) - k
                if gap > 0:
                    self.next_tick = k + gap
                    self.drops += gap
                    continue
                break
            complete = self._complete(b, expected)
            if self.next_tick is None:  # not started: wait for the first complete tick
                if complete:
                    self.next_tick = k
                elif self.newest - k >= self.max_wait_ticks or any(
                    self._complete(o, expected) for o in self._open.values()
                ):
                    del self._open[k]
                    self.discarded += 1
                    continue
                else:
                    break
            if not complete and self.newest - k < self.max_wait_ticks:
                break
            out.append(self._hand_on(self._open.pop(k)))
        return out

    def _hand_on(self, b: _Building) -> TickFrame:
        """Tick b.tick goes out: its missing VnfMsgs are drops of their links."""
        self.next_tick = b.tick + 1
        self.drops += ~b.have[VNF, :-1]
        return b.frame(self.dt)

    def flush_all(self) -> list[TickFrame]:
        """Hand on every open tick now (end of the run), in order, complete or not."""
        out: list[TickFrame] = []
        for k in sorted(self._open):
            if self.next_tick is None or k >= self.next_tick:
                out.append(self._hand_on(self._open.pop(k)))
        self._open.clear()
        return out

    @property
    def pending(self) -> int:
        """Ticks still being assembled."""
        return len(self._open)
