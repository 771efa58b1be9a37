"""The world role: owns every airframe and the wind, and runs the platoon in lockstep.

    python -m platoon.world --scenario NAME_OR_PATH [--set KEY=VALUE ...] --run RUN
                    --connect ENDPOINT
                    [--pace max|realtime|Nx] [--hard-deadline] [--deadline-ms MS]
                    [--stall-ms MS] [--start-timeout S]
                    [--faults NAME_OR_PATH] [--log-level L]

Tick k (the semantics of model.tick.step, world/core.py):
    1. (paced runs) sleep until t0 + k dt / factor;
    2. publish TickMsg(k) on ``platoon/<run>/world/tick`` and the measured UavStateMsg(k) of every
       UAV j on ``platoon/<run>/uav/<j>/state``;
    3. wait for the UavCmdMsg(k) of every agent on ``platoon/<run>/uav/*/cmd``. Elastic (the
       default): every live agent is waited for, so a platoon slower than the pace makes the
       simulated clock fall behind the wall clock (the lag) instead of opening its loops; an
       agent from which nothing came for ``--stall-ms`` while the world waited (1000 ms at a
       paced run, 2000 at pace max; StallWatch) is stalled: its commands are held until
       anything arrives from it. ``--hard-deadline`` (or a ``--deadline-ms``) keeps a deadline
       per tick instead (2000 ms at pace max, dt / factor otherwise): every late command is
       held. Tick 0, the platoon's start, gets at least 2000 ms at every pace, and a paced
       world's clock starts when its wait ends (WorldConfig.start_deadline, start_stall). An
       agent whose liveliness token is gone is not waited for (one that leaves during the tick,
       for LEFT_GRACE_S more: its last command can come after its token's withdrawal). A held
       command is the UAV's last one received (zero before the first), counted and published
       as an EventMsg(kind="deadline-miss") on ``platoon/<run>/events``: the world never stalls
       on a dead agent. A paced world publishes the achieved real-time factor and the lag every
       PACE_REPORT_S (EventMsg kind ``pace``) and warns once (kind ``overload``) when it is
       BEHIND_WARN_S behind; with a hard deadline, when more than 10 % of the live agents'
       commands miss it over 100 ticks (world/core.LateWindow). An end request on
       ``platoon/<run>/world/end`` (the operator's ``q``, the supervisor's end of a run that
       lost an agent) ends the run at the current tick, also while the world waits here (an
       operator who quits after answering tick k - 1 leaves agent 1 without a command of tick
       k: nobody has missed it);
    4. the Euler step of every airframe and of the wind (not after the last tick, n_ticks, which
       is only measured, as in the simulation).
Then it publishes EventMsg(kind="end") on ``platoon/<run>/world/ended`` (common.roles.
world_ended_key: only the world may put it, so the world's end is taken from there alone) with a
JSON summary (ticks, wall time, achieved real-time factor, lag p50/p99/max, stalls and misses
per UAV, who ended it), lingers END_LINGER_S for it to leave (a Zenoh session closed at once can
drop its last puts), and exits with status 0.

Commands are decoded and checked (common.wire.decode, LinkGuard per UAV: sender = the key's j,
in tick order, not stale); a malformed, wrong-sender, duplicate, stale or future command is
refused with a counted, logged reason and never changes the control.

Faults (``--faults``, model/faults.py). The world subscribes through a common.faulty_bus.
FaultyBus, which runs each command link ``uav/<j>/cmd`` (base delay 0) through its seeded
transform exactly as model/links.py does in the simulation: step 3 waits until UAV j's link has
its UavCmdMsg(k) (delivered, or physically in), then releases tick k and applies, for each UAV,
the newest command the link delivered (else the one it holds from before). Deadline misses stay
physical (no UavCmdMsg(k) by the deadline). Corrupt deliveries are really corrupted and refused
by decode; every refusal is logged and published as an EventMsg(kind="refused").

Before tick 0 the world prints ``READY`` (bus open, subscriptions and token
``platoon/<run>/alive/world`` declared) and waits up to ``--start-timeout`` s for the liveliness
tokens of all N agents and of the leader; without them it exits with status 1.
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from platoon.common import keys
from platoon.common.bus import DELETE, Bus, BusError, Publisher, Subscription, incoming
from platoon.common.faulty_bus import NO_AGE_LIMIT, FaultyBus, LinkSubscription
from platoon.common.link_guard import LinkGuard
from platoon.common.refusals import BAD_KEY, FUTURE, Refusals, publish_event
from platoon.common.roles import (
    END_REQUEST,
    POLL_S,
    world_end_key,
    world_ended_key,
    world_tick_key,
)
from platoon.common.wire import (
    DecodeError,
    EncodeError,
    EventMsg,
    TickMsg,
    UavCmdMsg,
    decode,
    encode,
    state_messages,
)
from platoon.model.faults import Faults
from platoon.model.scenario import Scenario
from platoon.world.core import (
    CommandHold,
    LateWindow,
    Measured,
    WorldParams,
    WorldState,
    assemble_commands,
    initial_world_state_of,
    world_measure,
    world_params,
    world_step,
    zero_hold,
)

log = logging.getLogger("platoon.world")

MAX_PACE_DEADLINE_S = 2.0  # default deadline at pace max [s]
END_LINGER_S = 0.25  # [s] after the end event, before the session closes (its last puts)
# [s] how long a command is still waited for (within the tick's deadline) from an agent whose
# liveliness token went away during the tick: the token's withdrawal is a declaration, which can
# overtake the agent's last data on the way
LEFT_GRACE_S = 0.05
DEFAULT_STALL_S = 1.0  # [s] elastic paced runs: a live agent silent this long is stalled
BEHIND_WARN_S = 1.0  # [s] elastic paced runs: this far behind the pace, warn once (overload)
PACE_REPORT_S = 1.0  # [s] of wall time between the world's "pace" events (achieved factor, lag)


@dataclass(frozen=True, slots=True, kw_only=True)
class WorldConfig:
    """What the world needs: the scenario, the run id, the pace and the deadlines."""

    scenario: Scenario
    run: str
    pace: float | None = None  # real-time factor; None = as fast as possible
    deadline_s: float | None = None  # per-tick command deadline; None = the pace's default
    start_timeout_s: float = 30.0  # wait for every agent's and the leader's token [s]
    faults: Faults | None = None  # a faults file: the command links run its transforms
    hard_deadline: bool = False  # every tick's deadline held (see deadline); False: elastic
    stall_s: float | None = None  # elastic: a live agent silent this long is stalled [s]

    @property
    def elastic(self) -> bool:
        """The default: a live agent's late command is waited for (the simulated clock falls
        behind the pace); held only once the agent is gone or stalled (``stall``). A hard
        deadline (``--hard-deadline``, or a ``--deadline-ms``) holds every late command."""
        return not self.hard_deadline and self.deadline_s is None

    @property
    def stall(self) -> float:
        """Elastic runs: how long a live agent may send nothing while the world waits for its
        command before it counts as stalled [s]."""
        if self.stall_s is not None:
            return self.stall_s
        return MAX_PACE_DEADLINE_S if self.pace is None else DEFAULT_STALL_S

    @property
    def deadline(self) -> float:
        """The command deadline of a tick [s] (elastic: none)."""
        if self.deadline_s is not None:
            return self.deadline_s
        if self.elastic:
            return math.inf
        if self.pace is None:
            return MAX_PACE_DEADLINE_S
        return self.scenario.dt / self.pace

    @property
    def start_deadline(self) -> float:
        """Tick 0's command deadline [s], the platoon's start: at least MAX_PACE_DEADLINE_S at
        every pace. Its messages meet processes that have not run their tick yet (first calls,
        first routes) and, in chain, the leader's whole lookahead going down the chain at once."""
        return max(self.deadline, MAX_PACE_DEADLINE_S)

    @property
    def start_stall(self) -> float:
        """Tick 0's stall bound [s]: at least MAX_PACE_DEADLINE_S, as start_deadline."""
        return max(self.stall, MAX_PACE_DEADLINE_S)


@dataclass(slots=True, kw_only=True)
class WorldResult:
    """What a world run did."""

    started: bool = False  # every token seen and tick 0 begun
    completed: bool = False  # ran to n_ticks and published the end event
    diverged: bool = False  # stopped because an airframe's state became non-finite
    ticks: int = 0  # ticks measured and published
    misses: dict[int, int] = field(default_factory=dict)  # UAV j -> commands held
    overloaded: bool = False  # live agents kept missing the deadline (world/core.LateWindow)
    refused: dict[str, int] = field(default_factory=dict)  # reason -> count
    wall_s: float = 0.0  # from tick 0 to the end
    ended_by: str | None = None  # an end request's source (leader: the operator; supervisor)
    end_reason: str | None = None  # what the end request said
    stalled: dict[int, int] = field(default_factory=dict)  # UAV j -> times it stalled
    lag_s: list[float] = field(default_factory=list)  # paced: per tick, behind the pace [s]

    @property
    def ticks_per_s(self) -> float:
        return self.ticks / self.wall_s if self.wall_s > 0 else 0.0


class Liveliness:
    """The agents' liveliness tokens as the world sees them."""

    def __init__(self, sub: Subscription, run: str, n: int) -> None:
        self.sub = sub
        self.agents = {keys.alive(run, keys.agent_role(j)): j for j in range(1, n + 1)}
        self.key_of = {j: key for key, j in self.agents.items()}
        self.needed = set(self.agents) | {keys.alive(run, "leader")}
        self.alive: set[str] = set()

    def update(self, timeout: float = 0.0) -> None:
        s = self.sub.recv(timeout=timeout) if timeout > 0 else self.sub.try_recv()
        while s is not None:
            (self.alive.discard if s.kind == DELETE else self.alive.add)(s.key)
            s = self.sub.try_recv()

    def is_up(self, j: int) -> bool:
        return self.key_of[j] in self.alive

    def live_count(self) -> int:
        return sum(1 for key in self.agents if key in self.alive)

    def missing(self) -> list[str]:
        return sorted(k.split("/alive/", 1)[1] for k in self.needed - self.alive)


class CommandInlet:
    """The command links ``uav/*/cmd``: decoded, checked (a LinkGuard per UAV), refused with a
    counted reason; ``reached(j, k)`` once UAV j's link has its command of tick k."""

    def __init__(
        self,
        sub: LinkSubscription,
        run: str,
        n: int,
        refusals: Refusals,
        dt: float,
        *,
        any_age: bool,
    ) -> None:
        self.sub, self.refusals, self.dt = sub, refusals, dt
        age = NO_AGE_LIMIT if any_age else 0  # a faulty link delivers old commands too
        self.guards = {j: LinkGuard(sender=j, max_age_ticks=age) for j in range(1, n + 1)}
        self.keys = {j: keys.uav_cmd(run, j) for j in range(1, n + 1)}
        self.seen: dict[int, float] = {}  # UAV j -> when anything last came on its link

    def take(self, k: int, received: dict[int, UavCmdMsg], timeout: float) -> None:
        """What is delivered (waiting up to timeout for the first) into ``received``."""
        for sample in incoming(self.sub, timeout):
            msg = self.accept(sample.key, sample.payload, k)
            if msg is not None:
                received[msg.j] = msg

    def accept(self, key: str, payload: bytes, k: int) -> UavCmdMsg | None:
        t = k * self.dt
        try:
            kind, j = keys.parse(key)
        except ValueError:
            kind, j = None, None
        if kind != keys.UAV_CMD or j not in self.guards:
            self.refusals.refuse(key, BAD_KEY, "not the command key of a UAV of this run", k, t)
            return None
        self.seen[j] = time.monotonic()  # the agent is making progress, late or not
        try:
            msg = decode(payload, UavCmdMsg)
        except DecodeError as exc:
            self.refusals.refuse(key, exc.reason, str(exc), k, t)
            return None
        if msg.tick > k:
            self.refusals.refuse(key, FUTURE, f"tick {msg.tick} while at tick {k}", k, t)
            return None
        reason = self.guards[j].accept(msg, k)
        if reason is not None:
            self.refusals.refuse(key, reason, f"j={msg.j} tick {msg.tick} at tick {k}", k, t)
            return None
        return msg

    def reached(self, j: int, k: int) -> bool:
        last = self.guards[j].last_tick
        if last is not None and last >= k:
            return True
        horizon = self.sub.horizon(self.keys[j])
        return horizon is not None and horizon >= k


@dataclass(frozen=True, slots=True, kw_only=True)
class Ports:
    """What the world declares on its bus."""

    commands: CommandInlet
    liveliness: Liveliness
    state_pubs: list[Publisher]
    tick_pub: Publisher
    events: Publisher
    refusals: Refusals
    end_requests: Subscription
    ended: Publisher  # the world's own end (common.roles.world_ended_key)


def open_ports(config: WorldConfig, bus: Bus) -> Ports:
    run, n = config.run, config.scenario.n_uavs
    events = bus.publisher(keys.events(run))
    faulty = config.faults is not None
    refusals = Refusals(source="world", log=log, events=events, publish_every=faulty)
    links = FaultyBus(bus, faults=config.faults, run=run, dt=config.scenario.dt, refusals=refusals)
    sub = links.subscribe(keys.all_uav_cmds(run), fifo=True)  # read in every wait
    alive = Liveliness(bus.subscribe_alive(keys.all_alive(run), history=True), run, n)
    return Ports(
        commands=CommandInlet(sub, run, n, refusals, config.scenario.dt, any_age=faulty),
        liveliness=alive,
        state_pubs=[bus.publisher(keys.uav_state(run, j)) for j in range(1, n + 1)],
        tick_pub=bus.publisher(world_tick_key(run)),
        events=events,
        refusals=refusals,
        end_requests=bus.subscribe(world_end_key(run)),
        ended=bus.publisher(world_ended_key(run)),
    )


def wait_for_platoon(config: WorldConfig, ports: Ports, stop: threading.Event) -> bool:
    """Until every agent's and the leader's token is alive; False on stop or timeout."""
    alive = ports.liveliness
    deadline = time.monotonic() + config.start_timeout_s
    while not alive.needed <= alive.alive:
        if stop.is_set():
            return False
        if time.monotonic() >= deadline:
            missing = alive.missing()
            log.error("start timeout after %.1f s: missing %s", config.start_timeout_s, missing)
            publish_event(ports.events, 0, 0.0, "world", "start-timeout", f"missing {missing}")
            return False
        alive.update(POLL_S)
    return True


def publish_tick(
    k: int, state: WorldState, params: WorldParams, ports: Ports, result: WorldResult
) -> Measured | None:
    """TickMsg(k) and every UAV's UavStateMsg(k); the measurement, or None if the airframes
    diverged."""
    t = k * params.dt
    measured = world_measure(state, params)
    try:
        payloads = [encode(msg) for msg in state_messages(measured.meas, k, t)]
    except EncodeError as exc:  # an airframe's state is no longer finite
        log.error("tick %d: the airframes diverged (%s); stopping", k, exc)
        publish_event(ports.events, k, t, "world", "diverged", str(exc))
        result.diverged = True
        return None
    ports.tick_pub.put(encode(TickMsg(tick=k, t=t)))
    for pub, payload in zip(ports.state_pubs, payloads, strict=True):
        pub.put(payload)
    result.ticks = k + 1
    return measured


@dataclass(slots=True)
class StallWatch:
    """Elastic runs: which live agents the world no longer waits for. Agent j owes the command
    of every tick it has not reached since ``owed_since[j]`` (when the world started waiting for
    it); it is stalled once neither that nor anything arriving on its link
    (``CommandInlet.seen``) is more recent than ``bound`` s, and waited for again as soon as
    something arrives from it (an agent back from a freeze catches up)."""

    owed_since: dict[int, float] = field(default_factory=dict)
    stalled: set[int] = field(default_factory=set)

    def owes(self, j: int, now: float) -> None:
        self.owed_since.setdefault(j, now)

    def paid(self, j: int) -> None:
        self.owed_since.pop(j, None)
        self.stalled.discard(j)

    def is_stalled(self, j: int, now: float, seen: float | None, bound: float) -> bool:
        ref = self.owed_since.get(j, now)
        if seen is not None:
            ref = max(ref, seen)
        return now - ref > bound

    def still_waited(self, waiting: list[int], now: float, seen: dict[int, float], bound: float,
                     newly: list[int]) -> list[int]:  # fmt: skip
        """The UAVs of ``waiting`` not stalled; those that stall now are appended to newly."""
        still = []
        for j in waiting:
            if self.is_stalled(j, now, seen.get(j), bound):
                if j not in self.stalled:
                    self.stalled.add(j)
                    newly.append(j)
            else:
                self.stalled.discard(j)
                still.append(j)
        return still


def collect_commands(
    k: int,
    deadline_s: float,
    ports: Ports,
    stop: threading.Event,
    watch: StallWatch | None = None,
    stall_s: float = math.inf,
) -> tuple[dict[int, UavCmdMsg], tuple[int, ...], tuple[int, ...], EventMsg | None]:
    """Step 3: wait until every live agent's link has its command of tick k, or the deadline
    (hard deadline), or until each one still missing is stalled (elastic: ``watch``); then
    release tick k. Returns the commands delivered, the UAVs that missed, the UAVs that
    stalled at this tick, and an end request that came while the world waited (then tick k
    is not flown, and nobody has missed it: agent 1 of an operator who quit after tick k - 1
    waits for a command of tick k that never comes)."""
    commands, alive = ports.commands, ports.liveliness
    received: dict[int, UavCmdMsg] = {}
    start = time.monotonic()
    tick_deadline = start + deadline_s
    alive.update()
    at_start = set(alive.alive)
    left_at: float | None = None  # when an agent alive at the tick's start was seen gone
    if watch is not None:
        for j in alive.agents.values():
            if not commands.reached(j, k):
                watch.owes(j, start)
    newly: list[int] = []
    while not stop.is_set():  # the liveliness is updated just above, then after every receive
        req = end_request(ports)
        if req is not None:
            return received, (), (), req
        now = time.monotonic()
        if left_at is None and not at_start <= alive.alive:
            left_at = now
        in_grace = left_at is not None and now - left_at < LEFT_GRACE_S
        waiting = [
            j
            for key, j in alive.agents.items()
            if (key in alive.alive or (in_grace and key in at_start)) and not commands.reached(j, k)
        ]
        if watch is not None:
            waiting = watch.still_waited(waiting, now, commands.seen, stall_s, newly)
        left = tick_deadline - now
        if not waiting or left <= 0:
            break
        if left_at is not None and in_grace:  # then for the live ones only
            left = min(left, left_at + LEFT_GRACE_S - now)
        commands.take(k, received, min(left, POLL_S))
        alive.update()
    missed = tuple(j for j in alive.agents.values() if not commands.reached(j, k))
    commands.sub.release(k)
    commands.take(k, received, 0.0)
    if watch is not None:
        for j in alive.agents.values():
            if commands.reached(j, k):
                watch.paid(j)
    return received, missed, tuple(newly), None


@dataclass(slots=True)
class MissReport:
    """Deadline misses and the overload warning (world/core.LateWindow)."""

    deadline_s: float
    elastic: bool = False
    window: LateWindow = field(default_factory=LateWindow)

    def stalled(self, k: int, t: float, j: int, bound: float, ports: Ports) -> None:
        detail = (
            f"uav {j}: agent alive but nothing from it for {bound * 1e3:.0f} ms: stalled; "
            "holding its last command until it catches up"
        )
        log.warning("tick %d: %s", k, detail)
        publish_event(ports.events, k, t, "world", "stalled", detail)

    def behind(self, k: int, t: float, lag: float | None, rtf: float | None, ports: Ports,
               result: WorldResult) -> None:  # fmt: skip
        """Elastic: warn once when the simulated clock is BEHIND_WARN_S behind the pace."""
        if not self.elastic or result.overloaded or lag is None or lag < BEHIND_WARN_S:
            return
        result.overloaded = True
        achieved = "" if rtf is None else f" (lately {rtf:.2f}x real time)"
        detail = (
            f"the platoon cannot keep the pace{achieved}: the simulated clock is {lag:.1f} s "
            "behind; the world waits for every live agent, so the loops stay closed. To keep "
            "up: fewer agents, a slower pace such as 0.5x, or --pace max (as fast as the "
            "machine allows, no pace)"
        )
        log.warning("tick %d: %s", k, detail)
        publish_event(ports.events, k, t, "world", "overload", detail)

    def report(
        self, k: int, t: float, missed: tuple[int, ...], ports: Ports, result: WorldResult
    ) -> None:
        alive = ports.liveliness
        if not result.overloaded and not self.elastic:  # only until the one warning
            late = sum(1 for j in missed if alive.is_up(j))
            self.window = self.window.add(late, alive.live_count())
            if self.window.overloaded:
                result.overloaded = True
                self.warn_overload(k, t, ports)
        for j in missed:
            count = result.misses.get(j, 0) + 1
            result.misses[j] = count
            within = "" if self.elastic else f" within {self.deadline_s * 1e3:.0f} ms"
            why = "stalled" if alive.is_up(j) else "not alive"
            detail = (
                f"uav {j}: no command for tick {k}{within} (agent {why}); holding its last command"
            )
            if count <= 5 or count % 100 == 0:
                log.warning("%s (miss #%d)", detail, count)
            publish_event(ports.events, k, t, "world", "deadline-miss", detail)

    def warn_overload(self, k: int, t: float, ports: Ports) -> None:
        w = self.window
        detail = (
            f"{sum(w.late)} of {sum(w.live)} commands of live agents missed the "
            f"{self.deadline_s * 1e3:.0f} ms deadline over the last {len(w.late)} ticks: the "
            "agents cannot keep this pace (held commands open their loops); drop the hard "
            "deadline (the world then waits for live agents and falls behind instead), or run "
            "at a slower pace such as 0.5x, with fewer agents, with a longer --deadline-ms, or "
            "at --pace max (as fast as the machine allows)"
        )
        log.warning("tick %d: %s", k, detail)
        publish_event(ports.events, k, t, "world", "overload", detail)


@dataclass(slots=True)
class PaceKeeper:
    """A paced world's clock. Hard deadline: tick k is released at t0 + k dt / factor (late
    ticks go out in a burst to catch up). Elastic: each tick at least dt / factor after the
    previous one's release, never to catch up, so a late platoon flies at its own speed and the
    simulated clock falls behind the wall clock (``lag``), and one faster than the pace again
    sleeps to it. ``report`` publishes the achieved real-time factor and the lag every
    PACE_REPORT_S (EventMsg kind ``pace``, detail JSON ``{"rtf", "lag_s", "tick"}``)."""

    period: float  # dt / factor [s]
    dt: float
    elastic: bool
    t0: float = 0.0  # tick 0's release (the end of its wait)
    next_at: float = 0.0
    report_at: float = 0.0
    report_tick: int = 0
    report_wall: float = 0.0
    rtf: float | None = None  # achieved over the last report interval

    def start(self, now: float) -> None:
        self.t0 = self.report_wall = now
        self.next_at = now + self.period
        self.report_at = now + PACE_REPORT_S

    def wait_s(self, k: int, now: float) -> float:
        target = self.next_at if self.elastic else self.t0 + k * self.period
        return target - now

    def released(self, k: int, now: float) -> float:
        """Tick k goes out at ``now``: the next release, and the lag [s] (how far the simulated
        clock is behind the pace's)."""
        if self.elastic:
            self.next_at = max(self.next_at, now) + self.period
        return max(now - self.t0 - k * self.period, 0.0)

    def report(self, k: int, now: float, lag: float | None, ports: Ports) -> None:
        if now < self.report_at:
            return
        wall = now - self.report_wall
        self.rtf = (k - self.report_tick) * self.dt / wall if wall > 0 else None
        self.report_tick, self.report_wall, self.report_at = k, now, now + PACE_REPORT_S
        detail = {"rtf": None if self.rtf is None else round(self.rtf, 4), "tick": k,
                  "lag_s": None if lag is None else round(lag, 4)}  # fmt: skip
        publish_event(ports.events, k, k * self.dt, "world", "pace", json.dumps(detail))


def end_request(ports: Ports) -> EventMsg | None:
    """An end request on ``world/end`` (common.roles.world_end_key), if one came."""
    sample = ports.end_requests.try_recv()
    while sample is not None:
        try:
            ev = decode(sample.payload, EventMsg)
        except DecodeError as exc:
            ports.refusals.refuse(sample.key, exc.reason, str(exc), 0, 0.0)
        else:
            if ev.kind == END_REQUEST:
                return ev
        sample = ports.end_requests.try_recv()
    return None


def ended(k: int, req: EventMsg, result: WorldResult) -> None:
    """The run ends at tick k on an end request (common.roles.world_end_key)."""
    result.ended_by, result.end_reason = req.source, req.detail
    log.info("tick %d: the %s ends the run: %s", k, req.source, req.detail)


def run_ticks(config: WorldConfig, params: WorldParams, ports: Ports, result: WorldResult,
              stop: threading.Event) -> None:  # fmt: skip
    """Ticks 0..n_ticks (module docstring, "Tick k")."""
    state = initial_world_state_of(config.scenario)
    hold: CommandHold = zero_hold(params.n_uavs)
    misses = MissReport(deadline_s=config.deadline, elastic=config.elastic)
    paced = config.pace is not None
    clock = PaceKeeper(
        period=params.dt / config.pace if config.pace else 0.0, dt=params.dt, elastic=config.elastic
    )
    clock.start(time.monotonic())
    watch = StallWatch() if config.elastic else None
    for k in range(params.n_ticks + 1):
        if paced and k > 0:
            wait = clock.wait_s(k, time.monotonic())
            if wait > 0 and stop.wait(wait):
                return
        if stop.is_set():
            return
        req = end_request(ports)
        if req is not None:
            ended(k, req, result)
            return
        now = time.monotonic()
        lag = clock.released(k, now) if paced and k > 0 else (0.0 if paced else None)
        if lag is not None:
            result.lag_s.append(lag)
        measured = publish_tick(k, state, params, ports, result)
        if measured is None:
            return
        deadline = config.start_deadline if k == 0 else config.deadline
        stall = config.start_stall if k == 0 else config.stall
        received, missed, stalled, req = collect_commands(k, deadline, ports, stop, watch, stall)
        if stop.is_set():
            return
        if req is not None:
            ended(k, req, result)
            return
        if k == 0:
            clock.start(time.monotonic())
        cmd, _, hold = assemble_commands(hold, received)
        misses.report(k, k * params.dt, missed, ports, result)
        for j in stalled:
            result.stalled[j] = result.stalled.get(j, 0) + 1
            misses.stalled(k, k * params.dt, j, stall, ports)
        misses.behind(k, k * params.dt, lag, clock.rtf, ports, result)
        clock.report(k, time.monotonic(), lag, ports)
        if k < params.n_ticks:
            state = world_step(state, measured, cmd, params)


def main(
    config: WorldConfig,
    bus: Bus,
    *,
    ready: Callable[[], None] | None = None,
    stop: threading.Event | None = None,
) -> WorldResult:
    """Run the world of a scenario to its end (or until ``stop`` is set)."""
    stop = stop or threading.Event()
    params = world_params(config.scenario)
    result = WorldResult()
    ports = open_ports(config, bus)
    state = initial_world_state_of(config.scenario)
    for msg in state_messages(world_measure(state, params).meas, 0, 0.0):  # first-call costs
        encode(msg)
    bus.liveliness_token(keys.alive(config.run, "world"))
    if ready is not None:
        ready()
    if not wait_for_platoon(config, ports, stop):
        return result
    result.started = True
    log.info(
        "%d agents and the leader are up: running %d ticks, pace %s, deadline %.0f ms",
        params.n_uavs,
        params.n_ticks,
        "max" if config.pace is None else f"{config.pace:g}x",
        config.deadline * 1e3,
    )
    t0 = time.monotonic()
    try:
        run_ticks(config, params, ports, result, stop)
    except BusError:
        if not stop.is_set():
            raise
    result.wall_s = time.monotonic() - t0
    return finish(config, params, ports, result, stop)


def finish(config: WorldConfig, params: WorldParams, ports: Ports, result: WorldResult,
           stop: threading.Event) -> WorldResult:  # fmt: skip
    """The end event with a JSON summary (a completed run), and the log line."""
    result.refused = ports.refusals.by_reason()
    if result.ticks == params.n_ticks + 1 and not stop.is_set() and not result.diverged:
        result.completed = True
    lag = sorted(result.lag_s)
    summary = {
        "ticks": result.ticks,
        "completed": result.completed,
        "ended_by": result.ended_by,
        "end_reason": result.end_reason,
        "wall_s": round(result.wall_s, 6),
        "ticks_per_s": round(result.ticks_per_s, 3),
        "real_time_factor": round(result.ticks_per_s * params.dt, 4),
        "pace": config.pace,
        "hard_deadline": not config.elastic,
        "lag_s": {
            "p50": round(_quantile(lag, 0.5), 4),
            "p99": round(_quantile(lag, 0.99), 4),
            "max": round(lag[-1], 4),
            "final": round(result.lag_s[-1], 4),
        }
        if lag
        else None,
        "stalled": {str(j): c for j, c in sorted(result.stalled.items())},
        "deadline_misses": {str(j): c for j, c in sorted(result.misses.items())},
        "refused": result.refused,
    }
    if result.completed or result.ended_by is not None:
        end = max(result.ticks - 1, 0)
        publish_event(ports.ended, end, end * params.dt, "world", "end", json.dumps(summary))
        time.sleep(END_LINGER_S)  # a Zenoh session closed right after a put can drop it
    log.info(
        "%s after %d ticks in %.2f s (%.0f ticks/s, %.2fx real time); misses %s; refused %s",
        "finished"
        if result.completed
        else f"ended by the {result.ended_by}"
        if result.ended_by
        else "stopped",
        result.ticks,
        result.wall_s,
        result.ticks_per_s,
        result.ticks_per_s * params.dt,
        summary["deadline_misses"],
        result.refused,
    )
    return result


def _quantile(sorted_values: list[float], q: float) -> float:
    """The q-quantile of sorted values (nearest rank)."""
    i = min(int(math.ceil(q * len(sorted_values))) - 1, len(sorted_values) - 1)
    return sorted_values[max(i, 0)]
