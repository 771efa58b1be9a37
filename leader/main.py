"""The leader role: the operator station. It flies the forefront VNF {N1} (agent 1) by publishing
the operator's 3-DOF command u_user and its derivative (Sec. IV) on every world tick.

    python -m platoon.leader --scenario NAME_OR_PATH [--set KEY=VALUE ...] --run RUN
                             --connect ENDPOINT [--operator script|trace:FILE|keyboard|gamepad]
                             [--record FILE] [--tty PATH] [--assists FILE] [--assist-floor M]
                             [--assist-min-speed V] [--no-assist NAME] [--stick-omega W]
                             [--key-hold S] [--no-watch] [--log-level L]

On every world tick announcement TickMsg(k) (``platoon/<run>/world/tick``) it publishes
LeaderCmdMsg(tick=k, t=k dt, u, u_dot) on ``platoon/<run>/leader/cmd`` (lockstep: agent 1 waits
for it); a scripted or recorded operator, a function of time, publishes every command up to
tick k + ``--lookahead`` (default DEFAULT_LOOKAHEAD_TICKS, 56, at pace max,
PACED_LOOKAHEAD_TICKS, 12, at a paced run) at once, so that the agents can run their VNF layers
ahead (agent/main.py, "Run-ahead"); a restarted leader starts again from the tick it is told,
and agent 1 refuses, as duplicates, the commands it has already. Anything else that publishes
LeaderCmdMsg there flies the platoon the same way (a script, a ROS 2 bridge). Announcements are
decoded and checked (LinkGuard: in tick order, no duplicate); refusals are counted and logged.
Liveliness token ``platoon/<run>/alive/leader``.

Operators:
    script       the scenario's operator (model/operator.py: its scripted segments, or its trace
                 if operator.kind = "trace"): (u, u_dot) = operator.command(op, k dt), the call
                 tools/simulation.step makes. Stateless between ticks (u_user is a function of
                 time), so a restarted leader is exact at once.
    trace:FILE   the same with the scenario's operator replaced by the trace FILE (the command
                 line adds --set operator.kind=trace --set operator.file=FILE
                 --set operator.segments=[]).
    keyboard, gamepad
                 a person in the loop (leader/station.py): the stick's target from the keys
                 (leader/keyboard.py) or the pad (leader/gamepad.py), shaped by the assists
                 (leader/assists.py) from the leader VNF's state (its VnfMsg on
                 ``platoon/<run>/vnf/1``), smoothed by the stick filter (leader/stick.py); the
                 published u_dot is the filter's exact derivative. A status line on the terminal
                 shows sim time, leader speed, altitude and flight-path angle, the worst |h| and
                 |e| (from ``vnf/*`` and ``uav/*/state``, decoded a few times a second; off with
                 --no-watch), the real-time factor, link health and the active assists. An
                 assist counts as active from the tick it first changes the command until
                 ASSIST_HOLD_S after it last did; each activation and release is an
                 EventMsg(kind="assist") on ``platoon/<run>/events``. q quits (EventMsg
                 kind="operator"). The pure step of a tick is leader/station.station_tick.

Every session with --record FILE (live operators: always; default
``runs/operator-<run>-<time>.csv``) is written as an operator trace CSV ``t,u1,u2,u3`` of what
was published, one row per tick, replayable with ``--operator trace:FILE`` or
``platoon sim SCENARIO --set operator.kind=trace --set operator.file=FILE
--set operator.segments=[]``. Sampled at every tick, the replay's u is exact at every tick and
its u_dot is the clamped cubic spline's (model/operator.py), which differs from the filter's by
a little near the kinks of u_ddot (tests/test_operator_station.py bounds the effect).

It exits with status 0 after tick n_ticks (or when the operator quits).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Protocol

import numpy as np
from platoon.common import keys
from platoon.common.bus import DELETE, SUBSCRIPTION_BUDGET, Bus, BusError, Sample
from platoon.common.link_guard import WORLD_TICK_MAX_AHEAD, LinkGuard
from platoon.common.refusals import Refusals, publish_event
from platoon.common.roles import END_REQUEST, POLL_S, world_end_key, world_tick_key
from platoon.common.wire import (
    DecodeError,
    EventMsg,
    LeaderCmdMsg,
    TickMsg,
    UavStateMsg,
    VnfMsg,
    decode,
    decode_many,
    encode,
)
from platoon.leader.assists import Assists, LeaderView, assist_changes, leader_view_of
from platoon.leader.station import (
    LinkHealth,
    LiveState,
    StationParams,
    Status,
    WorldPace,
    format_status,
    platoon_errors,
    station_tick,
    world_pace,
)
from platoon.leader.stick import StickFilter
from platoon.model.operator import Operator, TraceWriter, operator_from_config
from platoon.model.operator import command as operator_command
from platoon.model.scenario import Scenario

log = logging.getLogger("platoon.leader")

SCRIPT, KEYBOARD, GAMEPAD = "script", "keyboard", "gamepad"
OPERATORS = (SCRIPT, KEYBOARD, GAMEPAD)
LIVE = (KEYBOARD, GAMEPAD)


def leader_message(op: Operator, tick: int, dt: float) -> LeaderCmdMsg:
    """The operator command of a tick: u_user(k dt) and its derivative."""
    u, u_dot = operator_command(op, tick * dt)
    return LeaderCmdMsg(tick=tick, t=tick * dt, u=u, u_dot=u_dot)


class InputSource(Protocol):
    """A live operator's device: leader/keyboard.KeyboardInput, leader/gamepad.GamepadInput."""

    name: str

    def poll(self, tick: int, t: float) -> tuple[np.ndarray, bool]:
        """(the stick's target (3,), quit requested) now."""
        ...

    def show(self, line: str) -> None:
        """Show the status line."""
        ...


# A scripted or recorded operator is a function of time, so its commands can go out ahead of the
# world: on TickMsg(k) the leader publishes every command up to tick k + lookahead, a block of at
# least `block` ticks at a time. The agents run their VNF layers ahead on them (agent/main.py,
# "Run-ahead"), which takes the hops of the chain off the world's tick. At pace max a block must
# get down the whole chain before the world reaches it (it has lookahead - block ticks), and the
# lookahead stays below the agents' window (64 ticks): 56 and 8. At a paced run one command goes
# out a tick, so there is no block to wait for: 12 and 1. A live operator is sampled at its tick: 0.
DEFAULT_LOOKAHEAD_TICKS = 56
PACED_LOOKAHEAD_TICKS = 12
DEFAULT_BLOCK_TICKS = 8


@dataclass(frozen=True, slots=True, kw_only=True)
class LeaderConfig:
    scenario: Scenario
    run: str
    operator: str = SCRIPT  # one of OPERATORS
    record: Path | None = None  # trace CSV of every published command; None: not recorded
    assists: Assists = Assists()  # live operators only
    stick: StickFilter = StickFilter()  # live operators only
    watch: bool = True  # live: watch vnf/* and uav/*/state for the worst |h| and |e|
    status_period_s: float = 0.2  # [s] between status line refreshes (wall time)
    lookahead: int | None = None  # scripted: commands published this far ahead (None: below)
    block: int | None = None  # scripted: ... at least this many at a time (None: block_ticks)
    pace: float | None = None  # the world's pace (None: max); sets the defaults of both

    def __post_init__(self) -> None:
        if self.operator not in OPERATORS:
            raise ValueError(f"operator: one of {', '.join(OPERATORS)} (got {self.operator!r})")
        for name, v in (("lookahead", self.lookahead), ("block", self.block)):
            if v is not None and (isinstance(v, bool) or not isinstance(v, int)):
                raise ValueError(f"{name}: an int number of ticks (got {v!r})")
        if self.lookahead_ticks < 0:
            raise ValueError(f"lookahead: >= 0 ticks (got {self.lookahead})")
        if not 1 <= self.block_ticks <= self.lookahead_ticks + 1:
            raise ValueError(
                f"block: 1 to lookahead + 1 = {self.lookahead_ticks + 1} ticks (got {self.block})"
            )

    @property
    def lookahead_ticks(self) -> int:
        """The lookahead: ``lookahead``; else DEFAULT_LOOKAHEAD_TICKS at pace max,
        PACED_LOOKAHEAD_TICKS at a paced run."""
        if self.lookahead is not None:
            return self.lookahead
        return DEFAULT_LOOKAHEAD_TICKS if self.pace is None else PACED_LOOKAHEAD_TICKS

    @property
    def block_ticks(self) -> int:
        """The block: ``block``; else at pace max DEFAULT_BLOCK_TICKS (or lookahead + 1 if that
        is less), at a paced run 1."""
        if self.block is not None:
            return self.block
        return min(DEFAULT_BLOCK_TICKS, self.lookahead_ticks + 1) if self.pace is None else 1


@dataclass(slots=True, kw_only=True)
class LeaderResult:
    completed: bool = False  # answered tick n_ticks
    quit: bool = False  # the operator quit
    commands: int = 0  # LeaderCmdMsg published
    refused: dict[str, int] = field(default_factory=dict)
    record: str | None = None  # the trace written
    assist_events: int = 0  # assist activations and releases published


def main(
    config: LeaderConfig,
    bus: Bus,
    *,
    ready: Callable[[], None] | None = None,
    stop: threading.Event | None = None,
    source: InputSource | None = None,
) -> LeaderResult:
    """Answer every tick announcement of the run with the operator's command, to n_ticks.
    A live operator (keyboard, gamepad) needs its input ``source``."""
    stop = stop or threading.Event()
    if config.operator in LIVE:
        if source is None:
            raise ValueError(f"leader: the {config.operator} operator needs an input source")
        return _live(config, bus, ready, stop, source)
    return _scripted(config, bus, ready, stop)


def commands_due(sent: int, tick: int, config: LeaderConfig) -> range:
    """The ticks whose scripted commands go out on TickMsg(tick) when those up to ``sent`` are
    out: every one from the announced tick (a restarted leader: from its first) up to lookahead
    ticks ahead that is not out yet, once a block of them is due."""
    n_ticks, ahead = config.scenario.n_ticks, config.lookahead_ticks
    if sent - tick > ahead - config.block_ticks and tick < n_ticks:
        return range(0)
    return range(max(sent + 1, tick), min(tick + ahead, n_ticks) + 1)


class _Ticks:
    """The world's tick announcements, decoded and checked (in tick order, no duplicate, within
    the run)."""

    def __init__(self, bus: Bus, config: LeaderConfig) -> None:
        self.scenario = config.scenario
        self.link = world_tick_key(config.run)
        self.sub = bus.subscribe(self.link, fifo=True)  # read in every wait
        # max_ahead: a lost tick or two pass; the last tick from the middle of the run does not
        self.guard = LinkGuard(
            sender=None, max_age_ticks=self.scenario.n_ticks + 1, max_ahead=WORLD_TICK_MAX_AHEAD
        )

    def accept(self, sample: Sample, refusals: Refusals) -> TickMsg | None:
        """The TickMsg of a sample if it is acceptable, else None (refusal counted)."""
        guard, sc = self.guard, self.scenario
        try:
            msg = decode(sample.payload, TickMsg)
        except DecodeError as exc:
            refusals.refuse(self.link, exc.reason, str(exc), guard.last_tick or 0, 0.0)
            return None
        now = guard.last_tick if guard.last_tick is not None else msg.tick
        reason = guard.accept(msg, now)
        if reason is None and msg.tick > sc.n_ticks:
            reason = "out-of-range"
        if reason is not None:
            refusals.refuse(self.link, reason, f"tick {msg.tick}", now, now * sc.dt)
            return None
        return msg


class _Outlet:
    """What the leader puts out: the commands (also written to the trace record), its events,
    its refusals and its liveliness token."""

    def __init__(self, config: LeaderConfig, bus: Bus, stop: threading.Event) -> None:
        run = config.run
        self.pub = bus.publisher(keys.leader_cmd(run))
        self.events = bus.publisher(keys.events(run))
        self.end = bus.publisher(world_end_key(run))  # the operator's quit ends the run
        bus.liveliness_token(keys.alive(run, "leader"))
        self.rec: TraceWriter | None = None
        if config.record is not None:
            Path(config.record).parent.mkdir(parents=True, exist_ok=True)
            self.rec = TraceWriter(Path(config.record), rates=True)
        self.refusals = Refusals(source="leader", log=log, events=self.events)
        self.stop = stop
        self.commands = 0

    def send(self, cmd: LeaderCmdMsg) -> bool:
        """Publish and record a command; False if the bus closed because the leader is stopping."""
        try:
            self.pub.put(encode(cmd))
        except BusError:
            if self.stop.is_set():
                return False
            raise
        self.commands += 1
        if self.rec is not None:
            self.rec.write(cmd.t, cmd.u, cmd.u_dot)
        return True

    def event(self, tick: int, t: float, kind: str, detail: str) -> None:
        publish_event(self.events, tick, t, "leader", kind, detail)

    def end_run(self, tick: int, t: float, detail: str) -> None:
        """Ask the world to end the run at its current tick (common.roles.world_end_key)."""
        ev = EventMsg(tick=tick, t=t, source="leader", kind=END_REQUEST, detail=detail)
        try:
            self.end.put(encode(ev))
        except BusError as exc:
            log.warning("cannot ask the world to end the run: %s", exc)

    def close(self) -> None:
        if self.rec is not None:
            self.rec.close()


def _finish(result: LeaderResult, out: _Outlet) -> LeaderResult:
    result.commands = out.commands
    result.record = None if out.rec is None else out.rec.path
    result.refused = out.refusals.by_reason()
    how = "finished" if result.completed else ("quit" if result.quit else "stopped")
    trace = "" if result.record is None else f"; trace {result.record}"
    log.info("%s after %d commands; refused %s%s", how, result.commands, result.refused, trace)
    return result


def _scripted(
    config: LeaderConfig, bus: Bus, ready: Callable[[], None] | None, stop: threading.Event
) -> LeaderResult:
    sc = config.scenario
    op = operator_from_config(sc.operator)
    ticks = _Ticks(bus, config)
    out = _Outlet(config, bus, stop)
    if ready is not None:
        ready()
    result = LeaderResult()
    sent = -1  # the last tick whose command is out
    try:
        while not stop.is_set():
            sample = ticks.sub.recv(timeout=POLL_S)
            msg = None if sample is None else ticks.accept(sample, out.refusals)
            if msg is None:
                continue
            for tick in commands_due(sent, msg.tick, config):
                if not out.send(leader_message(op, tick, sc.dt)):
                    break
                sent = tick
            if stop.is_set():
                break
            if msg.tick == sc.n_ticks:
                result.completed = True
                break
    finally:
        out.close()
    return _finish(result, out)


class _Watch:
    """The latest VnfMsg and UavStateMsg of every UAV, decoded only when the status asks."""

    def __init__(self, bus: Bus, run: str, n: int) -> None:
        self.vnf_sub = bus.subscribe(keys.all_vnfs(run), capacity=4 * n)
        self.state_sub = bus.subscribe(keys.all_uav_states(run), capacity=4 * n)
        self.vnfs: dict[int, VnfMsg] = {}
        self.states: dict[int, UavStateMsg] = {}

    def update(self) -> None:
        for sub, cls, into in (
            (self.vnf_sub, VnfMsg, self.vnfs),
            (self.state_sub, UavStateMsg, self.states),
        ):
            latest: dict[int, bytes] = {}
            for s in sub.drain():
                try:
                    _, j = keys.parse(s.key)
                except ValueError:
                    continue
                if j is not None:
                    latest[j] = s.payload
            for j, payload in latest.items():
                try:
                    msg = decode_many(payload, cls)[-1]  # a VNF key carries batches
                except DecodeError:
                    continue
                if msg.j == j and (j not in into or into[j].tick <= msg.tick):
                    into[j] = msg


class _LeaderVnf:
    """The leader VNF's state as the assists see it, from its VnfMsg on ``vnf/1``."""

    def __init__(self, bus: Bus, config: LeaderConfig) -> None:
        self.link = keys.vnf(config.run, 1)
        self.sub = bus.subscribe(self.link, fifo=True)  # read at every tick and between
        self.guard = LinkGuard(sender=1, max_age_ticks=config.scenario.n_ticks + 1)
        self.dt = config.scenario.dt

    def newest(self, view: LeaderView | None, k: int, refusals: Refusals) -> LeaderView | None:
        """The newest acceptable state (tick k-1 in lockstep), else ``view``."""
        for s in self.sub.drain():
            try:
                vs = decode_many(s.payload, VnfMsg)  # a VNF key carries batches
            except DecodeError as exc:
                refusals.refuse(self.link, exc.reason, str(exc), k, k * self.dt)
                continue
            for v in vs:
                reason = self.guard.accept(v, v.tick)
                if reason is not None:
                    refusals.refuse(self.link, reason, f"j={v.j} tick {v.tick}", k, k * self.dt)
                    continue
                view = leader_view_of(v)
        return view


class _StatusLine:
    """The status line on the operator's device, refreshed every status_period_s of wall time:
    the station's state, the worst |h| and |e| (the watch), the world's achieved real-time
    factor and lag (its ``pace`` events, station.world_pace) and the health of the links
    (liveliness tokens, refusals)."""

    def __init__(self, bus: Bus, config: LeaderConfig, source: InputSource) -> None:
        run, n = config.run, config.scenario.n_uavs
        self.alive_sub = bus.subscribe_alive(keys.all_alive(run), history=True)
        self.watch = _Watch(bus, run, n) if config.watch else None
        self.source = source
        self.config = config
        self.offsets = np.asarray(config.scenario.offsets, dtype=float).reshape(-1, 3)
        self.agent_keys = {keys.alive(run, keys.agent_role(j)) for j in range(1, n + 1)}
        self.world_key = keys.alive(run, "world")
        self.alive: set[str] = set()
        self.events_sub = bus.subscribe(keys.events(run), budget=SUBSCRIPTION_BUDGET)  # all roles'
        self.pace: WorldPace | None = None  # the world's latest pace report
        self.next_at = 0.0

    def _take_pace(self) -> None:
        for s in self.events_sub.drain():
            try:
                ev = decode(s.payload, EventMsg)
            except DecodeError:
                continue
            self.pace = world_pace(ev, self.pace)

    def refresh(self, now: float, state: LiveState, refused: int) -> None:
        if now >= self.next_at:
            self.show(state, refused)
            self.next_at = now + self.config.status_period_s

    def show(self, state: LiveState, refused: int) -> None:
        while (s := self.alive_sub.try_recv()) is not None:
            (self.alive.discard if s.kind == DELETE else self.alive.add)(s.key)
        h_max = e_max = None
        if self.watch is not None:
            self.watch.update()
            h_max, e_max = platoon_errors(self.watch.vnfs, self.watch.states, self.offsets)
        self._take_pace()
        pace = self.pace
        dt, view, k = self.config.scenario.dt, state.view, state.last_k
        health = LinkHealth(
            ticks_skipped=state.skipped,
            vnf1_age=None if view is None or k is None else k - view.tick,
            agents_alive=len(self.agent_keys & self.alive),
            n_agents=len(self.agent_keys),
            world_alive=self.world_key in self.alive,
            refused=refused,
        )
        status = Status(
            tick=k,
            t=None if k is None else k * dt,
            view=view,
            h_max=h_max,
            e_max=e_max,
            rtf=None if pace is None else pace.rtf,
            lag_s=None if pace is None else pace.lag_s,
            link=health,
            active=state.active,
            enabled=self.config.assists.enabled,
            u=state.stick.u,
        )
        self.source.show(format_status(status))


@dataclass(slots=True, kw_only=True)
class _Live:
    """The live station's inputs and outputs."""

    ticks: _Ticks
    leader: _LeaderVnf
    status: _StatusLine
    out: _Outlet
    source: InputSource


def _live(
    config: LeaderConfig,
    bus: Bus,
    ready: Callable[[], None] | None,
    stop: threading.Event,
    source: InputSource,
) -> LeaderResult:
    sc = config.scenario
    params = StationParams(
        dt=sc.dt, scale=sc.operator.scale, assists=config.assists, filt=config.stick
    )
    io = _Live(
        ticks=_Ticks(bus, config),
        leader=_LeaderVnf(bus, config),
        status=_StatusLine(bus, config, source),
        out=_Outlet(config, bus, stop),
        source=source,
    )
    if ready is not None:
        ready()
    result = LeaderResult()
    enabled = ", ".join(config.assists.enabled) or "off"
    io.out.event(0, 0.0, "operator", f"{source.name} station up; assists {enabled}")
    try:
        state = _fly(io, params, stop, result)
        if result.quit:
            k = state.last_k or 0
            quit_detail = f"quit by the operator at t={k * sc.dt:.2f} s"
            io.out.end_run(k, k * sc.dt, quit_detail)
            io.out.event(k, k * sc.dt, "operator", quit_detail)
        io.status.show(state, io.out.refusals.total)
    finally:
        io.out.close()
    return _finish(result, io.out)


def _fly(
    io: _Live, params: StationParams, stop: threading.Event, result: LeaderResult
) -> LiveState:
    """Answer the ticks to n_ticks, the operator's quit or ``stop``; the station's last state."""
    dt, n_ticks = params.dt, io.ticks.scenario.n_ticks
    state = LiveState()
    while not stop.is_set():
        sample = io.ticks.sub.recv(timeout=POLL_S)
        now = time.monotonic()
        if sample is None:  # between ticks: the operator may quit, the status line moves on
            k = state.last_k or 0
            # what vnf/1 delivered meanwhile: a full channel would hold back the world's ticks
            # (common/zenoh_bus.py, FIFO_CAPACITY)
            state = replace(state, view=io.leader.newest(state.view, k, io.out.refusals))
            if io.source.poll(k, k * dt)[1]:
                result.quit = True
                break
            io.status.refresh(now, state, io.out.refusals.total)
            continue
        msg = io.ticks.accept(sample, io.out.refusals)
        if msg is None:
            continue
        k = msg.tick
        state = replace(state, view=io.leader.newest(state.view, k, io.out.refusals))
        target, quit_ = io.source.poll(k, k * dt)
        answered = station_tick(state, k, target, params)
        if not io.out.send(
            LeaderCmdMsg(tick=k, t=k * dt, u=answered.stick.u, u_dot=answered.stick.u_dot)
        ):
            break
        result.assist_events += _assist_events(io.out, state.active, answered, dt)
        state = answered
        io.status.refresh(now, state, io.out.refusals.total)
        if quit_ or k == n_ticks:
            result.quit, result.completed = quit_, not quit_
            break
    return state


def _assist_events(out: _Outlet, before: tuple[str, ...], state: LiveState, dt: float) -> int:
    """Publish an EventMsg(kind="assist") for every assist that started or stopped acting at
    the state's tick; returns how many."""
    k, view = state.last_k or 0, state.view
    changes = assist_changes(before, state.active)
    for name, on in changes:
        detail = f"{name} {'on' if on else 'off'}"
        if view is not None:
            detail += (
                f" (altitude {view.altitude:.1f} m, speed {view.speed:.1f} m/s, "
                f"flight path {math.degrees(view.gamma):+.1f} deg)"
            )
        out.event(k, k * dt, "assist", detail)
    return len(changes)
