"""The agent role: agent j owns VNF N_j (agent 1: the forefront VNF N_1 and its reference speed
s_ref) and UAV j's local controller. The mathematics is agent/core.py; this is the shell.

    python -m agent --scenario NAME_OR_PATH [--set KEY=VALUE ...] --run RUN --connect ENDPOINT
                    --id J [--rejoin] [--rejoin-max-age S] [--log-level L]

Neighbour-only. It subscribes to exactly two keys, its airframe's state
``platoon/<run>/uav/<j>/state`` and its predecessor's VNF ``platoon/<run>/vnf/<j-1>`` (agent 1:
the leader's command ``platoon/<run>/leader/cmd``), and publishes exactly two,
``platoon/<run>/vnf/<j>`` (VnfMsg: state and rates of N_j at tick k) and
``platoon/<run>/uav/<j>/cmd`` (UavCmdMsg), plus its liveliness token
``platoon/<run>/alive/agent/<j>``. Refusals are logged, not published (it owns no other key).

Tick k: wait for the predecessor input the information pattern asks for (agent/core.py: the
message of tick max(k - lag, 0); agent 1: the leader's of tick k), compute the VNF layer and
publish VnfMsg(k) at once (its follower waits for it; the VNF layer needs no measurement); then
wait for UavStateMsg(k), run the local layer, publish UavCmdMsg(k) and step the VNF. With a
stale pattern the input of tick k + 1 is usually there already, so VnfMsg(k + 1) goes out while
the world is still stepping. Every input is decoded and checked
(common.wire.decode, then a LinkGuard per link: sender, tick order, not older than needed);
malformed, wrong-sender, duplicate, out-of-order and stale messages are refused with a counted,
logged reason and never change the control. Predecessor messages that come early are buffered
until needed. It exits with status 0 after publishing tick n_ticks.

Gaps. A link delivers in order, so if the oldest input held is already newer than the tick the
agent is at (its state or its predecessor skipped ticks: a rejoined predecessor, a lost
message), the inputs in between can no longer come: the agent jumps to that tick, carrying its
VNF forward (agent/core.jump, agent/core.coast: its last rates for up to 10 ticks, then its
twist). A follower does not time out on a silent predecessor: it waits (the world holds its
command meanwhile) and jumps when the predecessor comes back.

Rejoin (``--rejoin``), the choice made. A restarted agent must not upset the platoon, and what
its followers see is its VNF, not its UAV, so the VNF is continued rather than restarted:
    1. after READY, one ``get`` on its own key ``platoon/<run>/vnf/<j>`` asks the supervisor's
       last-value cache (common.bus.LastValueCache) for the last VnfMsg it published;
    2. the first UavStateMsg it receives fixes the current tick k0;
    3. if that message is at most ``--rejoin-max-age`` simulated seconds old (default 5 s), the
       VNF continues from it, carried to k0 by agent/core.coast: Euler steps with its own rates
       held for up to 10 ticks (tools.simulation.propagate, the short-delay predictor; its first
       step is exactly the one the agent would have taken), then with its twist held instead.
       Holding the rates over a long outage lets the body rate drift by w_dot per second; the
       followers that waited meanwhile carry their VNFs the same way when they jump (see Gaps),
       so the stalled string stays together. With no cached message, or an older one, the VNF
       is placed on its UAV (position, speed along the measured velocity, e2 the right wing:
       zero tracking error, zero rates). Agent 1's s_ref restarts at its VNF's speed (s_ref is
       not on the wire).
It then runs as usual from k0, taking the first predecessor message of a tick in
[max(k0 - lag, 0), k0] (the ones before it subscribed are gone). Measured in-process for a 1.4 s
outage of agent 2 of 4 at t = 0.8 s (paper scenario, chain), the largest |h| 1.8 s after the
rejoin: 0.11 m (rates held 10 ticks, then coasting), 0.09 m (coasting at once), 0.41 m (rates
held throughout), 0.59 m (VNF placed on its UAV). For a gap of a few ticks holding the rates is
ten times closer to the undisturbed run than coasting at once, hence the 10 ticks.
"""

from __future__ import annotations

import logging
import threading
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

from agent.core import (
    AgentParams,
    AgentState,
    advance,
    agent_params,
    buffer_input,
    initial_agent_state_of,
    input_lost,
    jump,
    local_command,
    rejoin_state,
    select_input,
    vnf_update,
    warm_up,
)
from common import keys
from common.bus import Bus, BusError, Subscription
from common.roles import POLL_S, Refusals
from common.scenario import Scenario
from common.wire import (
    DecodeError,
    EncodeError,
    LeaderCmdMsg,
    LinkGuard,
    UavStateMsg,
    VnfMsg,
    decode,
    encode,
)

log = logging.getLogger("platoon.agent")

RECOVER_TIMEOUT_S = 1.0  # bound of the rejoin's get [s]


@dataclass(frozen=True, slots=True, kw_only=True)
class AgentConfig:
    scenario: Scenario
    run: str
    j: int  # 1..n_uavs
    rejoin: bool = False  # start from the current tick (after a crash)
    rejoin_max_age_s: float = 5.0  # oldest own VnfMsg a rejoin continues from [s]


@dataclass(slots=True, kw_only=True)
class AgentResult:
    completed: bool = False  # published tick n_ticks
    first_tick: int | None = None
    ticks: int = 0  # ticks computed and published
    jumps: list[tuple[int, int, str]] = field(default_factory=list)  # (from, to, why)
    rejoined: str | None = None  # how a rejoin initialised the VNF
    refused: dict[str, int] = field(default_factory=dict)


def predecessor_key(run: str, j: int) -> str:
    """The one key agent j reads its predecessor from."""
    return keys.leader_cmd(run) if j == 1 else keys.vnf(run, j - 1)


def recover_last_vnf(bus: Bus, run: str, j: int, timeout: float) -> VnfMsg | None:
    """The newest valid VnfMsg of agent j a last-value cache answers with, or None."""
    try:
        samples = bus.get(keys.vnf(run, j), timeout=timeout)
    except BusError as exc:
        log.warning("agent %d: recovering its last VnfMsg failed: %s", j, exc)
        return None
    best = None
    for s in samples:
        try:
            msg = decode(s.payload, VnfMsg)
        except DecodeError:
            continue
        if msg.j == j and (best is None or msg.tick > best.tick):
            best = msg
    return best


class _Links:
    """The agent's two input links: decode, LinkGuard, refusal accounting, queues."""

    def __init__(
        self,
        params: AgentParams,
        run: str,
        state_sub: Subscription,
        pred_sub: Subscription,
        refusals: Refusals,
    ) -> None:
        self.params = params
        self.state_sub = state_sub
        self.pred_sub = pred_sub
        self.refusals = refusals
        self.state_key = keys.uav_state(run, params.j)
        self.pred_key = predecessor_key(run, params.j)
        self.pred_cls = LeaderCmdMsg if params.is_head else VnfMsg
        self.state_guard = LinkGuard(sender=params.j, max_age_ticks=0)
        self.pred_guard = LinkGuard(
            sender=None if params.is_head else params.j - 1,
            max_age_ticks=0 if params.is_head else params.lag,
        )
        self.states: deque[UavStateMsg] = deque()

    def pump_states(self, now: int | None, timeout: float) -> None:
        """Receive airframe states (waiting up to timeout for the first) into ``states``.
        ``now``: the agent's tick (None before it knows one: any tick is accepted)."""
        sample = self.state_sub.recv(timeout=timeout)
        while sample is not None:
            try:
                msg = decode(sample.payload, UavStateMsg)
            except DecodeError as exc:
                self._refuse(self.state_key, exc.reason, str(exc), now)
            else:
                reason = self.state_guard.accept(msg, msg.tick if now is None else now)
                if reason is None:
                    self.states.append(msg)
                else:
                    self._refuse(self.state_key, reason, f"j={msg.j} tick {msg.tick}", now)
            sample = self.state_sub.try_recv()

    def pump_predecessor(self, state: AgentState, timeout: float) -> AgentState:
        """Receive predecessor messages (waiting up to timeout for the first) into the inbox."""
        sample = self.pred_sub.recv(timeout=timeout)
        while sample is not None:
            try:
                msg = decode(sample.payload, self.pred_cls)
            except DecodeError as exc:
                self._refuse(self.pred_key, exc.reason, str(exc), state.tick)
            else:
                reason = self.pred_guard.accept(msg, state.tick)
                if reason is None:
                    state, dropped = buffer_input(state, msg)
                    if dropped:
                        self._refuse(
                            self.pred_key, "inbox-full", f"{dropped} oldest dropped", state.tick
                        )
                else:
                    sender = getattr(msg, "j", "-")
                    self._refuse(
                        self.pred_key,
                        reason,
                        f"j={sender} tick {msg.tick} at tick {state.tick}",
                        state.tick,
                    )
            sample = self.pred_sub.try_recv()
        return state

    def _refuse(self, link: str, reason: str, detail: str, now: int | None) -> None:
        k = 0 if now is None else now
        self.refusals.refuse(link, reason, detail, k, k * self.params.dt)


def main(
    config: AgentConfig,
    bus: Bus,
    *,
    ready: Callable[[], None] | None = None,
    stop: threading.Event | None = None,
) -> AgentResult:
    """Run agent j to the end of the scenario (or until ``stop`` is set)."""
    sc, run, j = config.scenario, config.run, config.j
    stop = stop or threading.Event()
    params = agent_params(sc, j)
    result = AgentResult()
    name = keys.agent_role(j)

    # the predecessor link first: whoever sees our airframe's tick k also reaches us with the
    # predecessor's tick-k message
    pred_sub = bus.subscribe(predecessor_key(run, j))
    state_sub = bus.subscribe(keys.uav_state(run, j))
    vnf_pub = bus.publisher(keys.vnf(run, j))
    cmd_pub = bus.publisher(keys.uav_cmd(run, j))
    initial = initial_agent_state_of(sc, j)
    warm_up(params, initial)
    bus.liveliness_token(keys.alive(run, name))
    if ready is not None:
        ready()

    refusals = Refusals(source=name, log=log)
    links = _Links(params, run, state_sub, pred_sub, refusals)
    last = None
    if config.rejoin:
        last = recover_last_vnf(bus, run, j, RECOVER_TIMEOUT_S)
        state: AgentState | None = None
    else:
        state = initial
    max_age = int(round(config.rejoin_max_age_s / sc.dt))

    def publish(pub, msg) -> bool:
        """Put a message; False if the agent must stop (diverged, or the bus closed on stop)."""
        try:
            pub.put(encode(msg))
        except EncodeError as exc:  # NaN / inf: the closed loop diverged
            log.error("%s: tick %d cannot be sent (%s): diverged, giving up", name, msg.tick, exc)
            return False
        except BusError:
            if stop.is_set():
                return False
            raise
        return True

    def finish() -> AgentResult:
        result.refused = refusals.by_reason()
        log.info(
            "%s %s after %d ticks (first %s); jumps %s; refused %s",
            name,
            "finished" if result.completed else "stopped",
            result.ticks,
            result.first_tick,
            [(a, b) for a, b, _ in result.jumps],
            result.refused,
        )
        return result

    def wait_state(k: int) -> UavStateMsg | None:
        """The airframe state of tick k, or a newer one if k's can no longer come; None on stop."""
        while not stop.is_set():
            while links.states and links.states[0].tick < k:  # of ticks skipped by a jump
                links.states.popleft()
            if links.states:
                return links.states[0]
            links.pump_states(k, POLL_S)
        return None

    def jump_to(tick: int, why: str) -> None:
        nonlocal state
        assert state is not None
        result.jumps.append((state.tick, tick, why))
        log.warning("%s jumps from tick %d to %d: %s", name, state.tick, tick, why)
        state = jump(state, tick, params)

    while not stop.is_set():
        if state is None:  # rejoin: the first airframe state fixes the tick
            if not links.states:
                links.pump_states(None, POLL_S)
                continue
            state, how = rejoin_state(params, links.states[0], last, max_age)
            result.rejoined = how
            log.info("%s rejoins at tick %d: VNF %s", name, state.tick, how)
        k = state.tick

        # --- the predecessor's input, then the VNF layer: the follower waits for this first
        pred = select_input(state, params)
        if pred is None:
            lost = input_lost(state, params)
            if lost is not None:
                jump_to(lost, f"predecessor skipped to tick {lost}")
            else:
                state = links.pump_predecessor(state, POLL_S)
            continue
        update = vnf_update(state, pred, params)
        if not publish(vnf_pub, update.msg):
            break

        # --- the airframe's state, then the local layer
        meas = wait_state(k)
        if meas is None:
            break
        if result.first_tick is None:
            result.first_tick = k
        result.ticks += 1
        if meas.tick > k:  # state k will not come: the world is ahead
            state = advance(state, update, params)
            if meas.tick > state.tick:
                jump_to(meas.tick, f"no airframe state for tick {k}")
            continue
        links.states.popleft()
        if not publish(cmd_pub, local_command(state, update, meas, params)):
            break
        state = advance(state, update, params)
        if k >= params.n_ticks:
            result.completed = True
            break
    return finish()
