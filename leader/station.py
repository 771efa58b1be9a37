"""The pure core of the live operator station (keyboard, gamepad): one tick of command shaping
and smoothing, the platoon's worst errors from the latest messages, and the status line.
leader/main.py is the shell that reads the inputs and the bus and publishes.

One tick k of the station (lockstep with the world's TickMsg(k)):
    the operator's stick target r (keys or pad) and the leader VNF's latest state (its VnfMsg of
    tick k-1, the newest there is: agent 1 computes tick k only from this tick's command) ->
    the assists shape r (leader/assists.py) -> the stick filter moves from tick k-1 to k under
    the shaped target (leader/stick.py) -> LeaderCmdMsg(k, k dt, u, u_dot) with the filter's u
    and its exact derivative. The first command of a session is the stick at rest.

:func:`station_tick` is that step on the station's explicit state (:class:`LiveState`).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace

import numpy as np
from platoon.leader.assists import ASSIST_NAMES, Assists, LeaderView, shape
from platoon.leader.stick import StickFilter, StickState, stick_rest, stick_step
from platoon.model.gains import OperatorScale

ASSIST_HOLD_S = 0.5  # [s] of simulation time an assist is still reported after it last acted


@dataclass(frozen=True, slots=True, kw_only=True)
class StationParams:
    """Constants of a live session."""

    dt: float  # the scenario's tick [s]
    scale: OperatorScale  # eta1..eta3 (the assists convert between u_user and rates)
    assists: Assists = Assists()
    filt: StickFilter = StickFilter()
    hold_s: float = ASSIST_HOLD_S  # an assist is reported active this long after it acted [s]

    @property
    def hold_ticks(self) -> int:
        return max(int(round(self.hold_s / self.dt)), 0)


def live_step(
    stick: StickState,
    target: np.ndarray,
    view: LeaderView | None,
    params: StationParams,
    ticks: int = 1,
) -> tuple[StickState, np.ndarray, tuple[str, ...]]:
    """The stick ``ticks`` ticks later under the operator's target shaped by the assists (for
    the leader state ``view``, None: no assist); returns (stick, shaped target, active assists)."""
    shaped, active = shape(target, view, params.assists, params.scale)
    return stick_step(stick, shaped, ticks * params.dt, params.filt), shaped, active


def reported_assists(last_acted: Mapping[str, int], tick: int, hold_ticks: int) -> tuple[str, ...]:
    """The assists to show as active at ``tick``: those that acted within the last hold_ticks
    ticks (last_acted: name -> last tick it acted), so the status line and the events do not
    flicker when an assist hovers at its threshold. Ordered as leader.assists.ASSIST_NAMES."""
    return tuple(n for n in ASSIST_NAMES if n in last_acted and tick - last_acted[n] <= hold_ticks)


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class LiveState:
    """What the station carries from one tick to the next."""

    stick: StickState = field(default_factory=stick_rest)
    view: LeaderView | None = None  # the leader VNF's newest state (None: none yet)
    last_k: int | None = None  # the last tick answered
    active: tuple[str, ...] = ()  # the assists reported active (reported_assists)
    last_acted: Mapping[str, int] = field(default_factory=dict)  # assist -> last tick it acted
    skipped: int = 0  # world ticks that never reached the station


def station_tick(state: LiveState, k: int, target: np.ndarray, params: StationParams) -> LiveState:
    """The state after answering tick k with the operator's stick ``target``: the stick moves
    from the last tick answered to k under the shaped target (the first tick: at rest), and the
    assists that acted are reported for hold_ticks. The command is LeaderCmdMsg(k, k dt,
    stick.u, stick.u_dot) of the result."""
    stick, last_acted, skipped = state.stick, state.last_acted, state.skipped
    if state.last_k is not None:
        skipped += max(k - state.last_k - 1, 0)
        stick, _, acting = live_step(stick, target, state.view, params, ticks=k - state.last_k)
        last_acted = {**last_acted, **{name: k for name in acting}}
    return replace(
        state,
        stick=stick,
        last_k=k,
        active=reported_assists(last_acted, k, params.hold_ticks),
        last_acted=last_acted,
        skipped=skipped,
    )


def real_time_factor(rates: Sequence[tuple[float, int]], dt: float) -> float | None:
    """Simulated seconds per wall second over (wall time [s], tick) samples, oldest first;
    None with fewer than two samples or no wall time between them."""
    if len(rates) < 2 or rates[-1][0] <= rates[0][0]:
        return None
    return (rates[-1][1] - rates[0][1]) * dt / (rates[-1][0] - rates[0][0])


@dataclass(frozen=True, slots=True, kw_only=True)
class WorldPace:
    """The world's own measure of its pace (world/main.PaceKeeper, EventMsg kind ``pace``,
    detail JSON ``{"rtf", "lag_s", "tick"}``): what the status line shows, not the station's
    view of it (the station answers ticks ahead of the world at pace max, and stops counting
    once it is gone)."""

    tick: int  # the world's tick of the report
    rtf: float | None  # achieved real-time factor over the last report interval
    lag_s: float | None  # how far the simulated clock is behind the wall clock [s]


def world_pace(ev: object, current: WorldPace | None) -> WorldPace | None:
    """``current`` updated by one decoded EventMsg ``ev``: a ``pace`` event of the world with a
    well-formed detail, newer than ``current``, replaces it; anything else leaves it."""
    if getattr(ev, "kind", None) != "pace" or getattr(ev, "source", None) != "world":
        return current
    try:
        doc = json.loads(ev.detail)  # type: ignore[attr-defined]
    except (TypeError, ValueError):
        return current
    if not isinstance(doc, dict):
        return current

    def num(x: object) -> float | None:
        ok = isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)
        return float(x) if ok else None  # type: ignore[arg-type]

    tick = doc.get("tick", getattr(ev, "tick", None))
    if not isinstance(tick, int) or isinstance(tick, bool):
        return current
    if current is not None and tick < current.tick:
        return current  # an older report, late
    return WorldPace(tick=tick, rtf=num(doc.get("rtf")), lag_s=num(doc.get("lag_s")))


def platoon_errors(
    vnfs: Mapping[int, object], states: Mapping[int, object], offsets: np.ndarray
) -> tuple[float | None, float | None]:
    """(max_j |h_j,j+1|, max_j |e_j|) [m] from the latest VnfMsg of each VNF j and UavStateMsg of
    each UAV j, using only pairs of the same tick (None if there is none):
    h_j,j+1 = p_Nj - p_Nj+1 - R_Nj+1 l_j (5),  e_j = p_Bj - p_Nj."""
    h_max = e_max = None
    for j, a in vnfs.items():
        b = vnfs.get(j + 1)
        if b is not None and b.tick == a.tick and j - 1 < len(offsets):
            h = np.linalg.norm(a.p - b.p - b.R @ offsets[j - 1])
            h_max = h if h_max is None else max(h_max, h)
        st = states.get(j)
        if st is not None and st.tick == a.tick:
            e = np.linalg.norm(st.p - a.p)
            e_max = e if e_max is None else max(e_max, e)
    return (None if h_max is None else float(h_max)), (None if e_max is None else float(e_max))


@dataclass(frozen=True, slots=True, kw_only=True)
class LinkHealth:
    """What the station sees of the links it depends on."""

    ticks_skipped: int = 0  # world ticks that never reached the station
    vnf1_age: int | None = None  # ticks between the newest TickMsg and the newest vnf/1 (1 = ok)
    agents_alive: int = 0
    n_agents: int = 0
    world_alive: bool = False
    refused: int = 0  # messages the station refused

    @property
    def ok(self) -> bool:
        return self.agents_alive == self.n_agents and not self._problems()

    def _problems(self) -> list[str]:
        parts = []
        if not self.world_alive:
            parts.append("no world")
        if self.vnf1_age is None:
            parts.append("no vnf/1")
        elif self.vnf1_age > 2:
            parts.append(f"vnf/1 {self.vnf1_age} ticks old")
        if self.ticks_skipped:
            parts.append(f"{self.ticks_skipped} ticks skipped")
        if self.refused:
            parts.append(f"{self.refused} refused")
        return parts

    def text(self) -> str:
        parts = [f"{self.agents_alive}/{self.n_agents} agents", *self._problems()]
        return ("ok " if self.ok else "BAD ") + ", ".join(parts)


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class Status:
    """Everything the status line shows; None: not known (yet)."""

    tick: int | None
    t: float | None  # sim time [s]
    view: LeaderView | None
    h_max: float | None
    e_max: float | None
    rtf: float | None  # real-time factor: sim seconds per wall second
    link: LinkHealth | None  # None: no links (the simulation in one process)
    active: tuple[str, ...]
    enabled: tuple[str, ...]
    u: np.ndarray  # (3,) the last command published
    lag_s: float | None = None  # how far the simulated clock is behind the wall clock [s]
    late_ticks: int | None = None  # ticks that overran their wall-clock slot so far


def _num(x: float | None, fmt: str) -> str:
    return "-" if x is None or not math.isfinite(x) else format(x, fmt)


def format_status(st: Status) -> str:
    """The status line, e.g.
    ``t 12.34 s | V 15.0 m/s alt 100.0 m gam -1.2 deg | |h| 0.012 |e| 0.008 m | 1.00x |
    link ok 5/5 agents | assist: level | u +0.00 +0.30 +0.00``; with a lag or late ticks
    known, ``1.00x lag 0.00 s late 0``; without links, ``in process`` in place of the link."""
    v = st.view
    lead = (
        f"V {_num(v.speed, '.1f')} m/s alt {_num(v.altitude, '.1f')} m "
        f"gam {_num(math.degrees(v.gamma), '+.1f')} deg"
        if v is not None
        else "leader -"
    )
    if st.active:
        assists = "ASSIST " + " ".join(st.active)
    elif st.enabled:
        assists = "assists idle"
    else:
        assists = "assists off"
    u = st.u
    pace = f"{_num(st.rtf, '.2f')}x"
    if st.lag_s is not None:
        pace += f" lag {_num(st.lag_s, '.2f')} s"
    if st.late_ticks is not None:
        pace += f" late {st.late_ticks}"
    link = "in process" if st.link is None else f"link {st.link.text()}"
    return (
        f"t {_num(st.t, '7.2f')} s | {lead} | |h| {_num(st.h_max, '.3f')} |e| "
        f"{_num(st.e_max, '.3f')} m | {pace} | {link} | "
        f"{assists} | u {u[0]:+.2f} {u[1]:+.2f} {u[2]:+.2f}"
    )
