"""The leader role: the operator station. For now it plays the scenario's scripted mission or
recorded trace (leader/operator.py); a live operator would replace :func:`leader_message`.

    python -m leader --scenario NAME_OR_PATH [--set KEY=VALUE ...] --run RUN --connect ENDPOINT
                     [--log-level L]

On every world tick announcement TickMsg(k) (``platoon/<run>/world/tick``) it publishes
LeaderCmdMsg(tick=k, t=k dt, u, u_dot) on ``platoon/<run>/leader/cmd`` with
(u, u_dot) = operator.command(op, k dt), the same call tools/simulation.step makes. It is
stateless between ticks (u_user is a function of time), so a restarted leader is exact at once.
Announcements are decoded and checked (LinkGuard: in tick order, no duplicate); refusals are
counted and logged. It exits with status 0 after tick n_ticks. Liveliness token
``platoon/<run>/alive/leader``.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass, field

from common import keys
from common.bus import Bus, BusError
from common.roles import POLL_S, Refusals, world_tick_key
from common.scenario import Scenario
from common.wire import DecodeError, LeaderCmdMsg, LinkGuard, TickMsg, decode, encode
from leader.operator import Operator, operator_from_config
from leader.operator import command as operator_command

log = logging.getLogger("platoon.leader")


def leader_message(op: Operator, tick: int, dt: float) -> LeaderCmdMsg:
    """The operator command of a tick: u_user(k dt) and its derivative."""
    u, u_dot = operator_command(op, tick * dt)
    return LeaderCmdMsg(tick=tick, t=tick * dt, u=u, u_dot=u_dot)


@dataclass(frozen=True, slots=True, kw_only=True)
class LeaderConfig:
    scenario: Scenario
    run: str


@dataclass(slots=True, kw_only=True)
class LeaderResult:
    completed: bool = False  # answered tick n_ticks
    commands: int = 0  # LeaderCmdMsg published
    refused: dict[str, int] = field(default_factory=dict)


def main(
    config: LeaderConfig,
    bus: Bus,
    *,
    ready: Callable[[], None] | None = None,
    stop: threading.Event | None = None,
) -> LeaderResult:
    """Answer every tick announcement of the run with the operator's command, to n_ticks."""
    sc, run = config.scenario, config.run
    stop = stop or threading.Event()
    op = operator_from_config(sc.operator)
    n_ticks = sc.n_ticks
    result = LeaderResult()

    tick_sub = bus.subscribe(world_tick_key(run))
    pub = bus.publisher(keys.leader_cmd(run))
    events = bus.publisher(keys.events(run))
    bus.liveliness_token(keys.alive(run, "leader"))
    if ready is not None:
        ready()
    guard = LinkGuard(sender=None, max_age_ticks=n_ticks + 1)
    refusals = Refusals(source="leader", log=log, events=events)
    link = world_tick_key(run)

    while not stop.is_set():
        sample = tick_sub.recv(timeout=POLL_S)
        if sample is None:
            continue
        try:
            msg = decode(sample.payload, TickMsg)
        except DecodeError as exc:
            refusals.refuse(link, exc.reason, str(exc), guard.last_tick or 0, 0.0)
            continue
        now = guard.last_tick if guard.last_tick is not None else msg.tick
        reason = guard.accept(msg, now)
        if reason is None and msg.tick > n_ticks:
            reason = "out-of-range"
        if reason is not None:
            refusals.refuse(link, reason, f"tick {msg.tick}", now, now * sc.dt)
            continue
        try:
            pub.put(encode(leader_message(op, msg.tick, sc.dt)))
        except BusError:
            if stop.is_set():
                break
            raise
        result.commands += 1
        if msg.tick == n_ticks:
            result.completed = True
            break
    result.refused = refusals.by_reason()
    log.info(
        "%s after %d commands; refused %s",
        "finished" if result.completed else "stopped",
        result.commands,
        result.refused,
    )
    return result
