"""The leader role: the operator station. It flies the forefront VNF {N1} (agent 1) by publishing
the operator's 3-DOF command u_user and its derivative (Sec. IV) on every world tick.

    python -m leader --scenario NAME_OR_PATH [--set KEY=VALUE ...] --run RUN --connect ENDPOINT
                     [--operator script|trace:FILE|keyboard|gamepad] [--record FILE]
                     [--tty PATH] [--assists FILE] [--assist-floor M] [--assist-min-speed V]
                     [--no-assist NAME] [--stick-omega W] [--key-hold S] [--no-watch]
                     [--log-level L]

On every world tick announcement TickMsg(k) (``platoon/<run>/world/tick``) it publishes
LeaderCmdMsg(tick=k, t=k dt, u, u_dot) on ``platoon/<run>/leader/cmd`` (lockstep: agent 1 waits
for it); a scripted or recorded operator, a function of time, publishes every command up to
tick k + ``--lookahead`` (default DEFAULT_LOOKAHEAD_TICKS, 56, at pace max, PACED_LOOKAHEAD_TICKS,
12, at a paced run) at once, so that the agents can run
their VNF layers ahead (agent/main.py, "Run-ahead"); a restarted leader starts again from the
tick it is told, and agent 1 refuses, as duplicates, the commands it has already. Anything
else that publishes LeaderCmdMsg there flies the platoon the same way (a script, a ROS 2
bridge). Announcements are decoded and checked (LinkGuard: in tick order, no
duplicate); refusals are counted and logged. Liveliness token ``platoon/<run>/alive/leader``.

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
                 kind="operator").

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
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np
from platoon.common import keys
from platoon.common.bus import DELETE, Bus, BusError
from platoon.common.roles import POLL_S, Refusals, publish_event, world_tick_key
from platoon.common.wire import (
    DecodeError,
    LeaderCmdMsg,
    LinkGuard,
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
    StationParams,
    Status,
    format_status,
    live_step,
    platoon_errors,
    reported_assists,
)
from platoon.leader.stick import StickFilter, stick_rest
from platoon.model.operator import Operator, TraceWriter, operator_from_config
from platoon.model.operator import command as operator_command
from platoon.model.scenario import Scenario

log = logging.getLogger("platoon.leader")

SCRIPT, KEYBOARD, GAMEPAD = "script", "keyboard", "gamepad"
OPERATORS = (SCRIPT, KEYBOARD, GAMEPAD)
LIVE = (KEYBOARD, GAMEPAD)
RTF_WINDOW_S = 2.0  # [s] of wall time the real-time factor is measured over
ASSIST_HOLD_S = 0.5  # [s] of simulation time an assist is still reported after it last acted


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
# world: on TickMsg(k) the leader publishes every command up to tick k + lookahead. Agents run
# their VNF layer ahead on them (agent/main.py, "Run-ahead"); in ``chain`` that takes the hops
# of the chain off the world's tick. At pace max 56 ticks: a block (below) must get down the
# chain of 25 agents before the world reaches it, and lookahead - block ticks is the time it has
# (25 agents, chain, pace max, one run each, interleaved: lookahead 12 0.55-0.57x with p99 tick
# latency 62-64 ms, 24 0.72-0.75x, 40 0.75-0.84x, 56 0.91x with p99 16 ms; previous-tick, whose
# chain has a tick of slack per hop, unchanged); below the agents' window (64). At a paced run
# 12 (one command a tick, so there is no block to wait for). A live operator is sampled at its
# tick: 0.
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


def _open_record(config: LeaderConfig) -> TraceWriter | None:
    if config.record is None:
        return None
    path = Path(config.record)
    path.parent.mkdir(parents=True, exist_ok=True)
    return TraceWriter(path, rates=True)


def _put(pub, cmd: LeaderCmdMsg, stop: threading.Event) -> bool:
    """Publish a command; False if the bus closed because the leader is stopping."""
    try:
        pub.put(encode(cmd))
    except BusError:
        if stop.is_set():
            return False
        raise
    return True


def _accept_tick(sample, guard: LinkGuard, refusals: Refusals, link: str, sc: Scenario):
    """The TickMsg of a sample if it is acceptable, else None (refusal counted)."""
    try:
        msg = decode(sample.payload, TickMsg)
    except DecodeError as exc:
        refusals.refuse(link, exc.reason, str(exc), guard.last_tick or 0, 0.0)
        return None
    now = guard.last_tick if guard.last_tick is not None else msg.tick
    reason = guard.accept(msg, now)
    if reason is None and msg.tick > sc.n_ticks:
        reason = "out-of-range"
    if reason is not None:
        refusals.refuse(link, reason, f"tick {msg.tick}", now, now * sc.dt)
        return None
    return msg


def _scripted(
    config: LeaderConfig, bus: Bus, ready: Callable[[], None] | None, stop: threading.Event
) -> LeaderResult:
    sc, run = config.scenario, config.run
    op = operator_from_config(sc.operator)
    n_ticks = sc.n_ticks
    result = LeaderResult()

    tick_sub = bus.subscribe(world_tick_key(run))
    pub = bus.publisher(keys.leader_cmd(run))
    events = bus.publisher(keys.events(run))
    bus.liveliness_token(keys.alive(run, "leader"))
    rec = _open_record(config)
    result.record = None if rec is None else rec.path
    if ready is not None:
        ready()
    guard = LinkGuard(sender=None, max_age_ticks=n_ticks + 1)
    refusals = Refusals(source="leader", log=log, events=events)
    link = world_tick_key(run)
    sent = -1  # the last tick whose command is out

    try:
        while not stop.is_set():
            sample = tick_sub.recv(timeout=POLL_S)
            if sample is None:
                continue
            msg = _accept_tick(sample, guard, refusals, link, sc)
            if msg is None:
                continue
            # every command from the announced tick (a restarted leader: from its first) up to
            # lookahead ticks ahead that is not out yet, once a block of them is due
            if sent - msg.tick > config.lookahead_ticks - config.block_ticks and msg.tick < n_ticks:
                continue
            first = max(sent + 1, msg.tick)
            for tick in range(first, min(msg.tick + config.lookahead_ticks, n_ticks) + 1):
                cmd = leader_message(op, tick, sc.dt)
                if not _put(pub, cmd, stop):
                    break
                sent = tick
                result.commands += 1
                if rec is not None:
                    rec.write(cmd.t, cmd.u, cmd.u_dot)
            if stop.is_set():
                break
            if msg.tick == n_ticks:
                result.completed = True
                break
    finally:
        if rec is not None:
            rec.close()
    result.refused = refusals.by_reason()
    log.info(
        "%s after %d commands; refused %s",
        "finished" if result.completed else "stopped",
        result.commands,
        result.refused,
    )
    return result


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


def _live(
    config: LeaderConfig,
    bus: Bus,
    ready: Callable[[], None] | None,
    stop: threading.Event,
    source: InputSource,
) -> LeaderResult:
    sc, run = config.scenario, config.run
    n_ticks, dt, n = sc.n_ticks, sc.dt, sc.n_uavs
    params = StationParams(
        dt=dt, scale=sc.operator.scale, assists=config.assists, filt=config.stick
    )
    offsets = np.asarray(sc.offsets, dtype=float).reshape(-1, 3)
    result = LeaderResult()

    tick_sub = bus.subscribe(world_tick_key(run))
    vnf1_sub = bus.subscribe(keys.vnf(run, 1))
    alive_sub = bus.subscribe_alive(keys.all_alive(run), history=True)
    watch = _Watch(bus, run, n) if config.watch else None
    pub = bus.publisher(keys.leader_cmd(run))
    events = bus.publisher(keys.events(run))
    bus.liveliness_token(keys.alive(run, "leader"))
    rec = _open_record(config)
    result.record = None if rec is None else rec.path
    if ready is not None:
        ready()
    guard = LinkGuard(sender=None, max_age_ticks=n_ticks + 1)
    refusals = Refusals(source="leader", log=log, events=events)
    link = world_tick_key(run)
    vnf1_link = keys.vnf(run, 1)
    vnf1_guard = LinkGuard(sender=1, max_age_ticks=n_ticks + 1)

    stick = stick_rest()
    view: LeaderView | None = None
    last_k: int | None = None
    active: tuple[str, ...] = ()  # the assists reported active (held ASSIST_HOLD_S)
    last_acted: dict[str, int] = {}  # assist -> the last tick it changed the command
    hold_ticks = max(int(round(ASSIST_HOLD_S / dt)), 0)
    skipped = 0
    alive: set[str] = set()
    rates: deque[tuple[float, int]] = deque()
    next_status = 0.0
    agent_keys = {keys.alive(run, keys.agent_role(j)) for j in range(1, n + 1)}
    world_key = keys.alive(run, "world")

    def status(now: float) -> None:
        while (s := alive_sub.try_recv()) is not None:
            (alive.discard if s.kind == DELETE else alive.add)(s.key)
        h_max = e_max = None
        if watch is not None:
            watch.update()
            h_max, e_max = platoon_errors(watch.vnfs, watch.states, offsets)
        rtf = None
        if len(rates) >= 2 and rates[-1][0] > rates[0][0]:
            rtf = (rates[-1][1] - rates[0][1]) * dt / (rates[-1][0] - rates[0][0])
        health = LinkHealth(
            ticks_skipped=skipped,
            vnf1_age=None if view is None or last_k is None else last_k - view.tick,
            agents_alive=len(agent_keys & alive),
            n_agents=n,
            world_alive=world_key in alive,
            refused=refusals.total,
        )
        source.show(
            format_status(
                Status(
                    tick=last_k,
                    t=None if last_k is None else last_k * dt,
                    view=view,
                    h_max=h_max,
                    e_max=e_max,
                    rtf=rtf,
                    link=health,
                    active=active,
                    enabled=config.assists.enabled,
                    u=stick.u,
                )
            )
        )

    publish_event(
        events, 0, 0.0, "leader", "operator",
        f"{source.name} station up; assists {', '.join(config.assists.enabled) or 'off'}",
    )  # fmt: skip
    try:
        while not stop.is_set():
            sample = tick_sub.recv(timeout=POLL_S)
            now = time.monotonic()
            if sample is None:
                _, quit_ = source.poll(last_k or 0, (last_k or 0) * dt)
                if quit_:
                    result.quit = True
                    break
                if now >= next_status:
                    status(now)
                    next_status = now + config.status_period_s
                continue
            msg = _accept_tick(sample, guard, refusals, link, sc)
            if msg is None:
                continue
            k = msg.tick
            for s in vnf1_sub.drain():  # the leader VNF's newest state (tick k-1 in lockstep)
                try:
                    vs = decode_many(s.payload, VnfMsg)  # a VNF key carries batches
                except DecodeError as exc:
                    refusals.refuse(vnf1_link, exc.reason, str(exc), k, k * dt)
                    continue
                for v in vs:
                    reason = vnf1_guard.accept(v, v.tick)
                    if reason is not None:
                        refusals.refuse(vnf1_link, reason, f"j={v.j} tick {v.tick}", k, k * dt)
                        continue
                    view = leader_view_of(v)
            target, quit_ = source.poll(k, k * dt)
            if last_k is not None:
                skipped += max(k - last_k - 1, 0)
                stick, _, acting = live_step(stick, target, view, params, ticks=k - last_k)
                last_acted.update((name, k) for name in acting)
            now_active = reported_assists(last_acted, k, hold_ticks)
            cmd = LeaderCmdMsg(tick=k, t=k * dt, u=stick.u, u_dot=stick.u_dot)
            if not _put(pub, cmd, stop):
                break
            result.commands += 1
            last_k = k
            if rec is not None:
                rec.write(cmd.t, cmd.u, cmd.u_dot)
            for name, on in assist_changes(active, now_active):
                detail = f"{name} {'on' if on else 'off'}"
                if view is not None:
                    detail += (
                        f" (altitude {view.altitude:.1f} m, speed {view.speed:.1f} m/s, "
                        f"flight path {math.degrees(view.gamma):+.1f} deg)"
                    )
                publish_event(events, k, k * dt, "leader", "assist", detail)
                result.assist_events += 1
            active = now_active
            rates.append((now, k))
            while rates and rates[0][0] < now - RTF_WINDOW_S:
                rates.popleft()
            if now >= next_status:
                status(now)
                next_status = now + config.status_period_s
            if quit_:
                result.quit = True
                break
            if k == n_ticks:
                result.completed = True
                break
        if result.quit:
            t_q = (last_k or 0) * dt
            publish_event(
                events,
                last_k or 0,
                t_q,
                "leader",
                "operator",
                f"quit by the operator at t={t_q:.2f} s",
            )
        status(time.monotonic())
    finally:
        if rec is not None:
            rec.close()
    result.refused = refusals.by_reason()
    log.info(
        "%s after %d commands; refused %s; trace %s",
        "finished" if result.completed else ("quit" if result.quit else "stopped"),
        result.commands,
        result.refused,
        result.record,
    )
    return result
