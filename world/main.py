"""The world role: owns every airframe and the wind, and runs the platoon in lockstep.

    python -m world --scenario NAME_OR_PATH [--set KEY=VALUE ...] --run RUN --connect ENDPOINT
                    [--pace max|realtime|Nx] [--deadline-ms MS] [--start-timeout S]
                    [--faults NAME_OR_PATH] [--log-level L]

Tick k (the semantics of tools/simulation.step, world/core.py):
    1. (paced runs) sleep until t0 + k dt / factor;
    2. publish TickMsg(k) on ``platoon/<run>/world/tick`` and the measured UavStateMsg(k) of every
       UAV j on ``platoon/<run>/uav/<j>/state``;
    3. wait for the UavCmdMsg(k) of every agent on ``platoon/<run>/uav/*/cmd``, until the deadline
       (``--deadline-ms``: default 2000 ms at pace max, dt / factor otherwise; tick 0, the
       platoon's start, at least 2000 ms at every pace, and a paced world's clock starts when
       its wait ends: WorldConfig.start_deadline). An agent whose
       liveliness token is gone is not waited for (one that leaves during the tick, for
       LEFT_GRACE_S more: its last command can come after its token's withdrawal). A command
       that misses the deadline is replaced by the last one received from that UAV (zero before
       the first), counted and published as an EventMsg(kind="deadline-miss") on
       ``platoon/<run>/events``: the world never stalls on a dead agent. When more than 10 % of
       the live agents' commands miss it over 100 ticks (world/core.LateWindow: the agents are
       there but cannot keep the pace, as 25 agents at real time on 2 cores), it warns once, in
       its log and as EventMsg(kind="overload"), with the ways out (a slower pace, fewer agents,
       a longer deadline);
    4. the Euler step of every airframe and of the wind (not after the last tick, n_ticks, which
       is only measured, as in the simulation).
Then it publishes EventMsg(kind="end") with a JSON summary, lingers END_LINGER_S for it to
leave (a Zenoh session closed at once can drop its last puts), and exits with status 0.

Commands are decoded and checked (common.wire.decode, LinkGuard per UAV: sender = the key's j,
in tick order, not stale); a malformed, wrong-sender, duplicate, stale or future command is
refused with a counted, logged reason and never changes the control.

Faults (``--faults``, model/faults.py; without it all of this is off). Each command link
``uav/<j>/cmd`` (base delay 0) runs through its seeded transform exactly as model/links.py
runs it in the simulation (common.roles.FaultyLink): every physically received UavCmdMsg of tick
m is sent into the transform in tick order; after step 3 the world releases tick k and applies,
for each UAV, the command the link holds (the newest accepted delivery; before the first, the
tick-0 command), falling back to the held one of step 3 if it never arrived. Deadline misses stay
physical (no UavCmdMsg(k) by the deadline). Corrupt deliveries are really corrupted and refused
by decode; every refusal is logged and published as an EventMsg(kind="refused").

Before tick 0 the world prints ``READY`` (bus open, subscriptions and token
``platoon/<run>/alive/world`` declared) and waits up to ``--start-timeout`` s for the liveliness
tokens of all N agents and of the leader; without them it exits with status 1.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from platoon.common import keys
from platoon.common.bus import DELETE, Bus, BusError, Sample
from platoon.common.roles import (
    BAD_KEY,
    FUTURE,
    POLL_S,
    FaultyLink,
    Refusals,
    parse_pace,
    publish_event,
    world_tick_key,
)
from platoon.common.wire import (
    DecodeError,
    EncodeError,
    LinkGuard,
    TickMsg,
    UavCmdMsg,
    decode,
    encode,
)
from platoon.model.faults import Faults
from platoon.model.scenario import Scenario
from platoon.world.core import (
    LateWindow,
    WorldState,
    assemble_commands,
    initial_world_state_of,
    state_messages,
    world_measure,
    world_params,
    world_step,
    zero_hold,
)

log = logging.getLogger("platoon.world")

MAX_PACE_DEADLINE_S = 2.0  # default deadline at pace max [s]
END_LINGER_S = 0.25  # [s] after the end event, before the session closes
# [s] how long a command is still waited for (within the tick's deadline) from an agent whose
# liveliness token went away during the tick: the token's withdrawal is a declaration, which can
# overtake the agent's last data on the way (seen: an agent that put its command of the last
# tick and exited was counted as a miss, its command arriving after its token's DELETE)
LEFT_GRACE_S = 0.05


__all__ = ["WorldConfig", "WorldResult", "main", "parse_pace"]


@dataclass(frozen=True, slots=True, kw_only=True)
class WorldConfig:
    """What the world needs: the scenario, the run id, the pace and the deadlines."""

    scenario: Scenario
    run: str
    pace: float | None = None  # real-time factor; None = as fast as possible
    deadline_s: float | None = None  # per-tick command deadline; None = the pace's default
    start_timeout_s: float = 30.0  # wait for every agent's and the leader's token [s]
    faults: Faults | None = None  # a faults file: the command links run its transforms

    @property
    def deadline(self) -> float:
        """The command deadline of a tick [s]: deadline_s, else 2 s at pace max and one paced
        tick (dt / factor) otherwise."""
        if self.deadline_s is not None:
            return self.deadline_s
        if self.pace is None:
            return MAX_PACE_DEADLINE_S
        return self.scenario.dt / self.pace

    @property
    def start_deadline(self) -> float:
        """Tick 0's command deadline [s], the platoon's start: at least MAX_PACE_DEADLINE_S at
        every pace. Its messages meet processes that have not run their tick yet (first calls,
        first routes) and, in chain, the leader's whole lookahead going down the chain at once:
        at real-time pace every agent missed ticks 0-1 and most of them 2-4 (6 agents, chain:
        23-31 of 3000 commands, 1 %, all at the start, zero commands applied at tick 0)."""
        return max(self.deadline, MAX_PACE_DEADLINE_S)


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

    @property
    def ticks_per_s(self) -> float:
        return self.ticks / self.wall_s if self.wall_s > 0 else 0.0


def main(
    config: WorldConfig,
    bus: Bus,
    *,
    ready: Callable[[], None] | None = None,
    stop: threading.Event | None = None,
) -> WorldResult:
    """Run the world of a scenario to its end (or until ``stop`` is set)."""
    sc, run = config.scenario, config.run
    stop = stop or threading.Event()
    params = world_params(sc)
    n = sc.n_uavs
    result = WorldResult()

    cmd_sub = bus.subscribe(keys.all_uav_cmds(run))
    alive_sub = bus.subscribe_alive(keys.all_alive(run), history=True)
    state_pubs = [bus.publisher(keys.uav_state(run, j)) for j in range(1, n + 1)]
    tick_pub = bus.publisher(world_tick_key(run))
    events = bus.publisher(keys.events(run))
    state: WorldState = initial_world_state_of(sc)
    for msg in state_messages(world_measure(state, params), 0, sc.dt):  # first-call costs
        encode(msg)
    bus.liveliness_token(keys.alive(run, "world"))
    if ready is not None:
        ready()

    agent_keys = {keys.alive(run, keys.agent_role(j)): j for j in range(1, n + 1)}
    key_of = {j: key for key, j in agent_keys.items()}
    alive: set[str] = set()

    def update_alive() -> None:
        while (s := alive_sub.try_recv()) is not None:
            (alive.discard if s.kind == DELETE else alive.add)(s.key)

    # --- wait for the platoon
    needed = set(agent_keys) | {keys.alive(run, "leader")}
    deadline = time.monotonic() + config.start_timeout_s
    while not needed <= alive:
        if stop.is_set():
            return result
        if time.monotonic() >= deadline:
            missing = sorted(k.split("/alive/", 1)[1] for k in needed - alive)
            log.error("start timeout after %.1f s: missing %s", config.start_timeout_s, missing)
            publish_event(events, 0, 0.0, "world", "start-timeout", f"missing {missing}")
            return result
        s = alive_sub.recv(timeout=POLL_S)
        if s is not None:
            (alive.discard if s.kind == DELETE else alive.add)(s.key)
            update_alive()
    result.started = True
    log.info(
        "%d agents and the leader are up: running %d ticks, pace %s, deadline %.0f ms",
        n,
        params.n_ticks,
        "max" if config.pace is None else f"{config.pace:g}x",
        config.deadline * 1e3,
    )

    guards = {j: LinkGuard(sender=j, max_age_ticks=0) for j in range(1, n + 1)}
    faulty = config.faults is not None
    refusals = Refusals(source="world", log=log, events=events, publish_every=faulty)
    links: dict[int, FaultyLink] = {}
    if config.faults is not None:
        links = {
            j: FaultyLink(
                run=run,
                key=keys.uav_cmd(run, j),
                cls=UavCmdMsg,
                faults=config.faults,
                base_delay=0,
                dt=sc.dt,
                sender=j,
                refusals=refusals,
            )
            for j in range(1, n + 1)
        }
    hold = zero_hold(n)
    window = LateWindow()  # late commands of live agents, for the overload warning
    dt = sc.dt
    t0 = time.monotonic()

    def take(sample: Sample, k: int, received: dict[int, UavCmdMsg]) -> None:
        t = k * dt
        try:
            kind, j = keys.parse(sample.key)
        except ValueError:
            kind, j = None, None
        if kind != keys.UAV_CMD or j not in guards:
            refusals.refuse(sample.key, BAD_KEY, "not the command key of a UAV of this run", k, t)
            return
        if faulty:
            links[j].receive(sample.payload, k, max_tick=k)
            return
        try:
            msg = decode(sample.payload, UavCmdMsg)
        except DecodeError as exc:
            refusals.refuse(sample.key, exc.reason, str(exc), k, t)
            return
        if msg.tick > k:
            refusals.refuse(sample.key, FUTURE, f"tick {msg.tick} while at tick {k}", k, t)
            return
        reason = guards[j].accept(msg, k)
        if reason is not None:
            refusals.refuse(sample.key, reason, f"j={msg.j} tick {msg.tick} at tick {k}", k, t)
            return
        received[j] = msg

    paced_from = t0  # a paced world's clock: from the end of tick 0's wait (start_deadline)
    for k in range(params.n_ticks + 1):
        if config.pace is not None and k > 0:
            target = paced_from + k * dt / config.pace
            wait = target - time.monotonic()
            if wait > 0 and stop.wait(wait):
                break
        if stop.is_set():
            break
        t = k * dt
        measured = world_measure(state, params)
        try:
            payloads = [encode(msg) for msg in state_messages(measured, k, dt)]
        except EncodeError as exc:  # an airframe's state is no longer finite
            log.error("tick %d: the airframes diverged (%s); stopping", k, exc)
            publish_event(events, k, t, "world", "diverged", str(exc))
            result.diverged = True
            break
        try:
            tick_pub.put(encode(TickMsg(tick=k, t=t)))
            for pub, payload in zip(state_pubs, payloads, strict=True):
                pub.put(payload)
        except BusError:
            if stop.is_set():
                break
            raise
        result.ticks = k + 1

        received: dict[int, UavCmdMsg] = {}
        tick_deadline = time.monotonic() + (config.start_deadline if k == 0 else config.deadline)
        update_alive()
        alive_at_start = set(alive)
        left_at: float | None = None  # when an agent alive at the tick's start was seen gone
        while True:  # the liveliness is updated just above, then after every receive
            now = time.monotonic()
            if left_at is None and not alive_at_start <= alive:
                left_at = now
            in_grace = left_at is not None and now - left_at < LEFT_GRACE_S
            waiting = [
                j
                for key, j in agent_keys.items()
                if (key in alive or (in_grace and key in alive_at_start))
                and not (links[j].has_through(k) if faulty else j in received)
            ]
            if not waiting:
                break
            left = tick_deadline - now
            if left <= 0 or stop.is_set():
                break
            if in_grace:  # then for the live ones only
                left = min(left, left_at + LEFT_GRACE_S - now)
            sample = cmd_sub.recv(timeout=min(left, POLL_S))
            while sample is not None:
                take(sample, k, received)
                sample = cmd_sub.try_recv()
            update_alive()
        if stop.is_set():
            break
        if k == 0:
            paced_from = time.monotonic()

        if faulty:  # what each link's transform holds at tick k; misses stay physical
            missed = tuple(j for j, link in links.items() if not link.has_through(k))
            for j, link in links.items():
                link.release(k)
                held = link.holding()
                if held is not None:
                    received[j] = held
            cmd, _, hold = assemble_commands(hold, received)
        else:
            cmd, missed, hold = assemble_commands(hold, received)
        if not result.overloaded:  # the window is only needed until the one warning
            late = sum(1 for j in missed if key_of[j] in alive)
            window = window.add(late, sum(1 for key in agent_keys if key in alive))
            if window.overloaded:
                result.overloaded = True
                detail = (
                    f"{sum(window.late)} of {sum(window.live)} commands of live agents missed "
                    f"the {config.deadline * 1e3:.0f} ms deadline over the last "
                    f"{len(window.late)} ticks: the agents cannot keep this pace (held commands "
                    "open their loops); run at a slower pace (--pace max, 0.5x), with fewer "
                    "agents, or with a longer --deadline-ms"
                )
                log.warning("tick %d: %s", k, detail)
                publish_event(events, k, t, "world", "overload", detail)
        for j in missed:
            count = result.misses.get(j, 0) + 1
            result.misses[j] = count
            up = key_of[j] in alive
            detail = (
                f"uav {j}: no command for tick {k} within {config.deadline * 1e3:.0f} ms "
                f"(agent {'alive' if up else 'not alive'}); holding its last command"
            )
            if count <= 5 or count % 100 == 0:
                log.warning("%s (miss #%d)", detail, count)
            publish_event(events, k, t, "world", "deadline-miss", detail)
        if k < params.n_ticks:
            state = world_step(state, measured, cmd, params)

    result.wall_s = time.monotonic() - t0
    result.refused = refusals.by_reason()
    if result.ticks == params.n_ticks + 1 and not stop.is_set() and not result.diverged:
        result.completed = True
    summary = {
        "ticks": result.ticks,
        "completed": result.completed,
        "wall_s": round(result.wall_s, 6),
        "ticks_per_s": round(result.ticks_per_s, 3),
        "deadline_misses": {str(j): c for j, c in sorted(result.misses.items())},
        "refused": result.refused,
    }
    if result.completed:
        publish_event(
            events, params.n_ticks, params.n_ticks * dt, "world", "end", json.dumps(summary)
        )
        # a Zenoh session closed right after a put can drop it (seen once in about 50 runs:
        # the supervisor and the recorder never got the end event); the run waits for it
        time.sleep(END_LINGER_S)
    log.info(
        "%s after %d ticks in %.2f s (%.0f ticks/s, %.2fx real time); misses %s; refused %s",
        "finished" if result.completed else "stopped",
        result.ticks,
        result.wall_s,
        result.ticks_per_s,
        result.ticks_per_s * dt,
        summary["deadline_misses"],
        result.refused,
    )
    return result
