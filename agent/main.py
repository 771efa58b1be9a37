"""The agent role: agent j owns VNF N_j (agent 1: the forefront VNF N_1 and its reference speed
s_ref) and UAV j's local controller. The mathematics is agent/core.py; this is the shell.

    python -m agent --scenario NAME_OR_PATH [--set KEY=VALUE ...] --run RUN --connect ENDPOINT
                    --id J [--rejoin] [--rejoin-max-age S] [--faults NAME_OR_PATH]
                    [--pace max|realtime|Nx] [--input-deadline-ms MS] [--log-level L]

Neighbour-only. It subscribes to exactly two keys, its airframe's state
``platoon/<run>/uav/<j>/state`` and its predecessor's VNF ``platoon/<run>/vnf/<j-1>`` (agent 1:
the leader's command ``platoon/<run>/leader/cmd``), and publishes exactly two,
``platoon/<run>/vnf/<j>`` (VnfMsg: state and rates of N_j at tick k) and
``platoon/<run>/uav/<j>/cmd`` (UavCmdMsg), plus its liveliness token
``platoon/<run>/alive/agent/<j>``. Refusals are logged, not published (it owns no other key),
except with a faults file (below), which adds ``platoon/<run>/events``.

Tick k: wait for the predecessor input the information pattern asks for (agent/core.py: the
message of tick max(k - lag, 0); agent 1: the leader's of tick k), compute the VNF layer and
publish VnfMsg(k) at once (its follower waits for it; the VNF layer needs no measurement); then
wait for UavStateMsg(k), run the local layer and publish UavCmdMsg(k).

Run-ahead. The VNF layer of tick k + 1 needs only the VNF's own state after tick k and the
predecessor's input, never an airframe state, so the agent runs its VNF side ahead of its local
side: whenever it wakes it first runs the local layer of the oldest tick whose airframe state is
in (the world waits for it), then the VNF layer (and the VNF step) of every tick whose
predecessor input is in, up to :func:`vnf_ahead_ticks` ahead of the oldest tick still waiting
for its airframe state (64 at pace max; at a paced run 16 in chain, 1 with a stale pattern), and
publishes the VnfMsgs of that wake at once, as one batch if there are several (below). It waits
on its predecessor only when the oldest waiting tick has no VNF yet, otherwise on its airframe.
The numbers are those of the tick-by-tick order (each tick's VNF layer sees exactly the same
inputs); only the time they go out changes. With a leader that publishes its commands ahead (a
scripted or recorded operator: leader/main.py, ``--lookahead``), VnfMsgs run down the chain
while the world is still stepping: in ``chain`` a tick then waits for one hop per agent no
longer, only for the local layers.

Batches. The VnfMsgs of one wake go out as one frame (common.wire.encode_batch, up to
MAX_BATCH), and the predecessor's frames are read with common.wire.decode_many, each message
through the link's guard in order. A scripted leader publishes its commands in blocks at pace
max (leader/main.py, ``--block``, 8 ticks), so agent 1 runs 8 VNF ticks in one wake and puts one
frame, and so does every agent down the chain: per tick an agent then handles one airframe
state, one command and an eighth of a predecessor frame and of its own, instead of four
messages, and so do the router and the observers. A live operator (lookahead 0) and a paced run
(block 1) give frames of one message, which go out as a plain VnfMsg.

Every input is decoded and checked
(common.wire.decode_many, then a LinkGuard per link: sender, tick order, not older than needed);
malformed, wrong-sender, duplicate, out-of-order and stale messages are refused with a counted,
logged reason and never change the control. Predecessor messages that come early are buffered
until needed. It exits with status 0 after publishing tick n_ticks, and logs what a tick cost
its main thread, by phase (``cpu per tick: receive .. us, decode .., vnf .., ...``: thread CPU
time, common/cpu_budget.py; bench/distributed.py reads it back).

Gaps. A link delivers in order, so if the oldest input held is already newer than the tick the
agent is at (its state or its predecessor skipped ticks: a rejoined predecessor, a lost
message), the inputs in between can no longer come: the agent jumps to that tick, carrying its
VNF forward (agent/core.jump, agent/core.coast: its last rates for up to 10 ticks, then its
twist). A follower does not time out on a silent predecessor: it waits (the world holds its
command meanwhile) and jumps when the predecessor comes back.

Rejoin (``--rejoin``), the choice made. A restarted agent must not upset the platoon, and what
its followers see is its VNF, not its UAV, so the VNF is continued rather than restarted:
    1. after READY, a ``get`` on its own key ``platoon/<run>/vnf/<j>`` and one on its
       predecessor's key ask the run's last-value cache (the recorder's; common.bus.
       REJOIN_HISTORY payloads per key) for the VnfMsgs it published last and for its
       predecessor's recent messages;
    2. the newest UavStateMsg it has then received fixes the current tick k0 (older ones, queued
       while it started, are of ticks already past and are dropped);
    3. if its newest own VnfMsg not after k0 (with the VNF run ahead, usually the one of k0
       itself) is at most ``--rejoin-max-age`` simulated seconds old (default 5 s), the
       VNF continues from it, carried to k0 by agent/core.coast: Euler steps with its own rates
       held for up to 10 ticks (model.tick.propagate, the short-delay predictor; its first
       step is exactly the one the agent would have taken), then with its twist held instead.
       Holding the rates over a long outage lets the body rate drift by w_dot per second; the
       followers that waited meanwhile carry their VNFs the same way when they jump (see Gaps),
       so the stalled string stays together. With no cached message, or an older one, the VNF
       is placed on its UAV (position, speed along the measured velocity, e2 the right wing:
       zero tracking error, zero rates). Agent 1's s_ref restarts at its VNF's speed (s_ref is
       not on the wire).
It then runs as usual from k0, with its inbox filled from the predecessor's cached messages of
ticks >= max(k0 - lag, 0) and those its link received meanwhile (one per tick, in order); its
own VnfMsgs that went out before it died are not published again. Measured in-process for a 1.4 s
outage of agent 2 of 4 at t = 0.8 s (paper scenario, chain), the largest |h| 1.8 s after the
rejoin: 0.11 m (rates held 10 ticks, then coasting), 0.09 m (coasting at once), 0.41 m (rates
held throughout), 0.59 m (VNF placed on its UAV). For a gap of a few ticks holding the rates is
ten times closer to the undisturbed run than coasting at once, hence the 10 ticks.

Faults (``--faults``, model/faults.py; without it none of this runs and the agent behaves as
above). The agent becomes the receiving end of its two links exactly as model/links.py is in
the simulation, so a faulty run reproduces ``platoon sim --faults`` (tests/test_runtime_faults.py):
    links      ``vnf/<j-1>`` (base delay = the pattern's lag; agent 1: ``leader/cmd``, base 0)
               and ``uav/<j>/state`` (base 0), each a common.roles.FaultyLink: every physically
               received message of tick m is decoded, checked (sender, physical order) and sent
               into the link's seeded transform, in tick order;
    tick k     wait until the predecessor's physical messages up to k - base delay are in (the
               transport must be complete; the transform decides what is delivered), release
               tick k, and use the message the link holds, at its age: ``hold`` uses it as is,
               ``propagate`` carries it forward by its age with the predecessor's own rates
               (the faults file's ``[receiver]``, else ``information.predictor``); past
               ``staleness_ticks`` the follower flies safe flight (model/safe_flight.py: level,
               constant speed) until fresh data returns. Then the same for its airframe state
               (the world is the clock: no deadline), the local layer with the state the link
               holds, UavCmdMsg(k);
    corrupt    a delivery marked corrupt has its bytes really flipped (common.roles.
               corrupt_payload, seeded) and is refused by decode's CRC32 check; every refusal
               (corrupt, duplicate, out-of-order, and garbage on the wire) is counted, logged and
               published as an EventMsg(kind="refused"); so are safe-flight entry and exit
               (kinds ``safe-flight``, ``safe-flight-exit``).
Dead neighbours. A follower never stalls on a dead predecessor: once the world's tick k has
started (its UavStateMsg(k) is in) it waits at most ``--input-deadline-ms`` (default 2 dt / factor
at a paced run, ``--pace``; 1000 ms at pace max, half the world's default 2 s, so it still
answers the world in time), and not at all if the world is already past tick k. Then it proceeds
with what the link holds (EventMsg ``input-timeout``) and waits no more on that link until
something arrives on it again (``input-resumed``): one deadline per outage, so it keeps the
world's pace. Past the staleness limit it flies safe flight. Agent 1 holds the leader's last
command as the simulation does (u_user of that tick); when its newest *physically received*
command is older than the staleness limit (the leader process is gone; ``staleness_ticks`` of
the faults file, else 100 ticks) it flies the forefront VNF in safe flight, holding s_ref, and
resumes the forefront law when commands return. In a complete run every message arrives, so
deadlines and this leader check never fire and the run stays the simulation's. Process faults
in the file (kill, freeze, slow) are the supervisor's to apply; the agent ignores them.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field, replace

from platoon.agent.core import (
    AgentParams,
    AgentState,
    VnfUpdate,
    advance,
    agent_params,
    buffer_input,
    follower_safe,
    held_vnf_update,
    initial_agent_state_of,
    input_lost,
    jump,
    local_command,
    needed_tick,
    rejoin_state,
    select_input,
    vnf_update,
    warm_up,
)
from platoon.common import keys
from platoon.common.bus import Bus, BusError, Publisher, Subscription
from platoon.common.cpu_budget import CpuBudget
from platoon.common.roles import POLL_S, FaultyLink, Refusals, publish_event
from platoon.common.wire import (
    MAX_BATCH,
    DecodeError,
    EncodeError,
    LeaderCmdMsg,
    LinkGuard,
    UavStateMsg,
    VnfMsg,
    decode,
    decode_many,
    encode,
    encode_batch,
)
from platoon.model.faults import Faults, ReceiverPolicy
from platoon.model.scenario import Scenario

log = logging.getLogger("platoon.agent")

RECOVER_TIMEOUT_S = 1.0  # bound of the rejoin's get [s]
MAX_PACE_INPUT_DEADLINE_S = 1.0  # default input deadline at pace max [s]
DEADLINE_POLLS = 4  # the input deadline's clock starts within 1/4 of it (faults only)


@dataclass(frozen=True, slots=True, kw_only=True)
class AgentConfig:
    scenario: Scenario
    run: str
    j: int  # 1..n_uavs
    rejoin: bool = False  # start from the current tick (after a crash)
    rejoin_max_age_s: float = 5.0  # oldest own VnfMsg a rejoin continues from [s]
    faults: Faults | None = None  # a faults file: the receiving links run its transforms
    pace: float | None = None  # the world's real-time factor (None: max); sets the deadline
    input_deadline_s: float | None = None  # per-input deadline (faults only); None: default

    @property
    def input_deadline(self) -> float:
        """How long a missing predecessor input is waited for once the world's tick has started
        [s]: input_deadline_s, else 2 dt / factor at a paced run and 1 s at pace max (half the
        world's default 2 s, so a follower of a dead agent still answers in time)."""
        if self.input_deadline_s is not None:
            return self.input_deadline_s
        if self.pace is None:
            return MAX_PACE_INPUT_DEADLINE_S
        return 2.0 * self.scenario.dt / self.pace


@dataclass(slots=True, kw_only=True)
class AgentResult:
    completed: bool = False  # published tick n_ticks
    first_tick: int | None = None
    ticks: int = 0  # ticks computed and published
    jumps: list[tuple[int, int, str]] = field(default_factory=list)  # (from, to, why)
    rejoined: str | None = None  # how a rejoin initialised the VNF
    refused: dict[str, int] = field(default_factory=dict)
    safe_flight_ticks: int = 0  # ticks flown in safe flight (faults only)
    max_age_ticks: int = 0  # oldest predecessor data used, in ticks (faults only)
    input_timeouts: int = 0  # input deadlines that expired (faults only)
    cpu_us: dict[str, float] = field(default_factory=dict)  # CPU per tick by phase (no faults)


# The phases of the fault-free tick loop whose thread CPU time the agent accounts and logs
# (common/cpu_budget.py): the Zenoh calls that receive, decoding and checking the inputs, the
# VNF layer, serialising, the Zenoh puts, the local layer, the state update, and the rest.
CPU_PHASES = ("receive", "decode", "vnf", "encode", "put", "local", "advance", "other")


# How far the VNF side may run ahead of the local side (module docstring, "Run-ahead") [ticks]:
# at pace max more than the leader's lookahead (56), so that its blocks of commands run down the
# chain as whole batches (a window below the lookahead opens a tick at a time: frames of one);
# at a paced run in chain 16, more than the paced lookahead (12); with a stale pattern at a paced
# run one tick (the input is there anyway, and the leader sends no blocks: before the batches,
# 16 ticks ahead measured slower than 1 at pace max, 0.58x against 0.69x, one message per VNF
# tick).
VNF_AHEAD_TICKS = 64
VNF_AHEAD_PACED_TICKS = 16
VNF_AHEAD_STALE_PACED_TICKS = 1


def vnf_ahead_ticks(params: AgentParams, pace: float | None) -> int:
    """How many ticks agent j's VNF side may run ahead of its local side (``pace``: the
    world's, None at pace max)."""
    if pace is None:
        return VNF_AHEAD_TICKS
    return VNF_AHEAD_STALE_PACED_TICKS if params.lag > 0 else VNF_AHEAD_PACED_TICKS


def lowers_tx_priority(params: AgentParams, pace: float | None) -> bool:
    """Whether agent j's Zenoh tx threads run at lower priority (common.zenoh_bus,
    ``lower_tx_priority``), a trade of latency for throughput: only at pace max (``pace``
    None), where a put then no longer preempts the agent, and only in a stale pattern. Not in
    chain, where its command would wait behind the VNF ticks it runs ahead next (measured: 11 %
    fewer ticks per second); not at a paced run, where every message's latency counts against
    the deadline (measured, the world's at nice 10, chain at real-time pace: 0.5-3 % of the
    commands late against 0.3-0.6 %). With the VNF batches it is about neutral in previous-tick
    (in-run A/Bs, docs/DISTRIBUTED.md "Scheduling": 67.7 against 69.4 ticks/s in session 6;
    with the 64-tick window of session 7, 63.2 against 61.5), so it is kept."""
    return pace is None and params.lag > 0


def predecessor_key(run: str, j: int) -> str:
    """The one key agent j reads its predecessor from."""
    return keys.leader_cmd(run) if j == 1 else keys.vnf(run, j - 1)


def recover_history(bus: Bus, key: str, cls: type, sender: int | None, timeout: float) -> list:
    """The valid messages of ``cls`` from ``sender`` (None: any) that a last-value cache answers
    for ``key`` with (common.bus.REJOIN_HISTORY of them), one per tick, in tick order."""
    try:
        samples = bus.get(key, timeout=timeout)
    except BusError as exc:
        log.warning("recovering %s failed: %s", key, exc)
        return []
    by_tick = {}
    for s in samples:
        try:
            msgs = decode_many(s.payload, cls)
        except DecodeError:
            continue
        for msg in msgs:
            if sender is None or msg.j == sender:
                by_tick[msg.tick] = msg
    return [by_tick[k] for k in sorted(by_tick)]


def own_vnf_at(history: list[VnfMsg], k: int) -> VnfMsg | None:
    """The newest of an agent's own cached VnfMsgs that is not newer than tick k (with the VNF
    run ahead, the newest one may be ahead of the world), or None."""
    older = [m for m in history if m.tick <= k]
    return older[-1] if older else None


class _Links:
    """The agent's two input links: decode, LinkGuard, refusal accounting, queues."""

    def __init__(
        self,
        params: AgentParams,
        run: str,
        state_sub: Subscription,
        pred_sub: Subscription,
        refusals: Refusals,
        budget: CpuBudget,
    ) -> None:
        self.params = params
        self.budget = budget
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
            self.budget.add("receive")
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
            self.budget.add("decode")
            sample = self.state_sub.try_recv()
        self.budget.add("receive")

    def pump_predecessor(self, state: AgentState, timeout: float) -> AgentState:
        """Receive predecessor messages (waiting up to timeout for the first) into the inbox."""
        sample = self.pred_sub.recv(timeout=timeout)
        while sample is not None:
            self.budget.add("receive")
            try:
                msgs = decode_many(sample.payload, self.pred_cls)
            except DecodeError as exc:
                self._refuse(self.pred_key, exc.reason, str(exc), state.tick)
                msgs = ()
            for msg in msgs:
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
            self.budget.add("decode")
            sample = self.pred_sub.try_recv()
        self.budget.add("receive")
        return state

    def prefill_predecessor(self, state: AgentState, history: list) -> AgentState:
        """At a rejoin: the predecessor's recent messages from the cache (``history``, in tick
        order) and those the link has received meanwhile, one per tick, into the inbox in tick
        order; those older than the rejoin tick needs are not wanted and are dropped."""
        by_tick = {m.tick: m for m in history}
        state = self.pump_predecessor(replace(state, inbox=()), 0.0)  # what the link holds
        received, state = list(state.inbox), replace(state, inbox=())
        for m in received:
            by_tick.setdefault(m.tick, m)
        self.pred_guard.last_tick = None  # in tick order from here, the merged list included
        lo = needed_tick(self.params, state.tick)
        for tick in sorted(by_tick):
            if tick < lo:
                continue
            msg = by_tick[tick]
            if self.pred_guard.accept(msg, state.tick) is None:
                state, _ = buffer_input(state, msg)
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
    params = agent_params(sc, j, config.faults)
    result = AgentResult()
    name = keys.agent_role(j)
    faulty = config.faults is not None

    # the predecessor link first: whoever sees our airframe's tick k also reaches us with the
    # predecessor's tick-k message
    pred_sub = bus.subscribe(predecessor_key(run, j))
    state_sub = bus.subscribe(keys.uav_state(run, j))
    vnf_pub = bus.publisher(keys.vnf(run, j))
    cmd_pub = bus.publisher(keys.uav_cmd(run, j))
    events = bus.publisher(keys.events(run)) if faulty else None
    initial = initial_agent_state_of(sc, j)
    warm_up(params, initial)
    bus.liveliness_token(keys.alive(run, name))
    if ready is not None:
        ready()

    refusals = Refusals(source=name, log=log, events=events, publish_every=faulty)
    budget = CpuBudget(CPU_PHASES)
    links = _Links(params, run, state_sub, pred_sub, refusals, budget)
    last = None
    own_history: list[VnfMsg] = []
    pred_history: list = []
    if config.rejoin:
        own_history = recover_history(bus, keys.vnf(run, j), VnfMsg, j, RECOVER_TIMEOUT_S)
        last = own_history[-1] if own_history else None
        if not faulty:
            pred_history = recover_history(
                bus, predecessor_key(run, j), links.pred_cls, links.pred_guard.sender,
                RECOVER_TIMEOUT_S,
            )  # fmt: skip
        state: AgentState | None = None
    else:
        state = initial
    max_age = int(round(config.rejoin_max_age_s / sc.dt))

    def publish(pub, msg) -> bool:
        """Put a message, or a list of them as one batch; False if the agent must stop
        (diverged, or the bus closed on stop)."""
        budget.add("other")
        try:
            payload = encode_batch(msg) if isinstance(msg, list) else encode(msg)
        except EncodeError as exc:  # NaN / inf: the closed loop diverged
            tick = msg[0].tick if isinstance(msg, list) else msg.tick
            log.error("%s: tick %d cannot be sent (%s): diverged, giving up", name, tick, exc)
            return False
        budget.add("encode")
        try:
            pub.put(payload)
        except BusError:
            if stop.is_set():
                return False
            raise
        budget.add("put")
        return True

    def finish() -> AgentResult:
        result.refused = refusals.by_reason()
        if budget.ticks:
            result.cpu_us = budget.per_tick_us()
            log.info("%s %s", name, budget.summary())
        log.info(
            "%s %s after %d ticks (first %s); jumps %s; refused %s",
            name,
            "finished" if result.completed else "stopped",
            result.ticks,
            result.first_tick,
            [(a, b) for a, b, _ in result.jumps],
            result.refused,
        )
        if faulty:
            log.info(
                "%s faults: safe flight %d ticks, oldest data %d ticks, input timeouts %d",
                name,
                result.safe_flight_ticks,
                result.max_age_ticks,
                result.input_timeouts,
            )
        return result

    if faulty:
        shell = _FaultShell(
            config=config,
            params=params,
            result=result,
            refusals=refusals,
            events=events,
            pred_sub=pred_sub,
            state_sub=state_sub,
            stop=stop,
        )
        shell.run(state, last, max_age, lambda msg: publish(vnf_pub, msg),
                  lambda msg: publish(cmd_pub, msg))  # fmt: skip
        return finish()

    def jump_to(tick: int, why: str) -> None:
        nonlocal state
        assert state is not None
        result.jumps.append((state.tick, tick, why))
        log.warning("%s jumps from tick %d to %d: %s", name, state.tick, tick, why)
        state = jump(state, tick, params)

    # Two sides in one thread (module docstring, "Run-ahead"): ``state`` is the VNF side, at
    # the next tick whose VNF layer is to run; ``pending`` the ticks whose VNF layer has run
    # and whose local layer waits for the airframe's state, oldest first.
    pending: deque[tuple[AgentState, VnfUpdate]] = deque()
    ahead = vnf_ahead_ticks(params, config.pace)
    republished_upto = -1  # a rejoin: the newest tick of its own cached VnfMsgs

    def run_vnf_ahead() -> bool:
        """Run the VNF layer for every tick whose predecessor input is in, up to ``ahead`` ticks
        ahead of the local layer; False if the agent must stop."""
        nonlocal state
        assert state is not None
        out: list[VnfMsg] = []  # the VnfMsgs of this call, put as one batch at its end

        def flush() -> bool:
            if not out:
                return True
            ok = publish(vnf_pub, out if len(out) > 1 else out[0])
            out.clear()
            return ok

        while state.tick <= params.n_ticks and (
            not pending or state.tick - pending[0][0].tick < ahead
        ):
            pred = select_input(state, params)
            if pred is None:  # not in the inbox: what the link holds now, then again
                state = links.pump_predecessor(state, 0.0)
                pred = select_input(state, params)
            if pred is None:
                lost = input_lost(state, params)
                if lost is None:
                    return flush()
                if not flush():
                    return False
                jump_to(lost, f"predecessor skipped to tick {lost}")
                continue
            budget.add("other")
            update = vnf_update(state, pred, params)
            budget.add("vnf")
            if state.tick > republished_upto:
                out.append(update.msg)
                if len(out) == MAX_BATCH and not flush():
                    return False
            pending.append((state, update))
            state = advance(state, update, params)
            budget.add("advance")
        return flush()

    budget.mark()
    while not stop.is_set():
        if state is None:  # rejoin: the first airframe state fixes the tick
            if not links.states:
                links.pump_states(None, POLL_S)
                continue
            links.pump_states(None, 0.0)  # the newest state is the world's tick: rejoin there
            while len(links.states) > 1:  # (older ones queued while it started are past)
                links.states.popleft()
            k0 = links.states[0].tick
            state, how = rejoin_state(params, links.states[0], own_vnf_at(own_history, k0), max_age)
            result.rejoined = how
            state = links.prefill_predecessor(state, pred_history)
            # what it published before it went down is out already: not again
            republished_upto = own_history[-1].tick if own_history else -1
            log.info(
                "%s rejoins at tick %d: VNF %s; %d predecessor messages from the cache",
                name, state.tick, how, len(pred_history),
            )  # fmt: skip

        # --- the local side first (the world waits for it): the oldest pending tick, if its
        # airframe state is in
        if pending:
            before, update = pending[0]
            k = before.tick
            while links.states and links.states[0].tick < k:  # of ticks skipped by a jump
                links.states.popleft()
            if not links.states:
                links.pump_states(k, 0.0)
            if links.states:
                meas = links.states[0]
                pending.popleft()
                if result.first_tick is None:
                    result.first_tick = k
                result.ticks += 1
                if meas.tick > k:  # state k will not come: the world is ahead
                    if not pending and meas.tick > state.tick:
                        jump_to(meas.tick, f"no airframe state for tick {k}")
                    continue
                links.states.popleft()
                budget.add("other")
                command = local_command(before, update, meas, params)
                budget.add("local")
                if not publish(cmd_pub, command):
                    break
                budget.tick()
                if k >= params.n_ticks:
                    result.completed = True
                    break
                continue

        # --- then the VNF side: every predecessor input that is in, as far ahead as allowed
        if not run_vnf_ahead():
            break
        if not pending:  # the oldest uncontrolled tick's VNF waits for its predecessor
            state = links.pump_predecessor(state, POLL_S)
        elif not links.states:  # its VNF is out: wait for its airframe state
            links.pump_states(pending[0][0].tick, POLL_S)
        # else its state came meanwhile: the local side runs at the top of the loop
    return finish()


class _FaultShell:
    """The agent's loop with a faults file (module docstring, "Faults"): both receiving links
    through their seeded transforms (common.roles.FaultyLink), the receiver policy, the input
    deadline and safe flight."""

    def __init__(
        self,
        *,
        config: AgentConfig,
        params: AgentParams,
        result: AgentResult,
        refusals: Refusals,
        events: Publisher | None,
        pred_sub: Subscription,
        state_sub: Subscription,
        stop: threading.Event,
    ) -> None:
        sc, run, j = config.scenario, config.run, config.j
        faults = config.faults
        assert faults is not None
        self.params, self.result, self.events, self.stop = params, result, events, stop
        self.name = keys.agent_role(j)
        self.dt = sc.dt
        self.pred_sub, self.state_sub = pred_sub, state_sub
        self.deadline_s = config.input_deadline
        self.poll_s = min(POLL_S, self.deadline_s / DEADLINE_POLLS)
        self.pred = FaultyLink(
            run=run,
            key=predecessor_key(run, j),
            cls=LeaderCmdMsg if params.is_head else VnfMsg,
            faults=faults,
            base_delay=0 if params.is_head else params.lag,
            dt=sc.dt,
            sender=None if params.is_head else j - 1,
            refusals=refusals,
        )
        self.state = FaultyLink(
            run=run,
            key=keys.uav_state(run, j),
            cls=UavStateMsg,
            faults=faults,
            base_delay=0,
            dt=sc.dt,
            sender=j,
            refusals=refusals,
        )
        # agent 1: safe flight once its newest leader command is physically this old (the
        # leader is gone); the simulation's agent 1 only ever holds, so this is the receiver
        # policy's limit, or ReceiverPolicy's default without one
        receiver = faults.receiver or ReceiverPolicy()
        self.leader_staleness = receiver.staleness_ticks
        self.safe = False

    def event(self, k: int, kind: str, detail: str) -> None:
        log.warning("%s tick %d: %s: %s", self.name, k, kind, detail)
        publish_event(self.events, k, k * self.dt, self.name, kind, detail)

    def pump(self, sub: Subscription, link: FaultyLink, timeout: float, now: int) -> None:
        """Receive what has come on one link (waiting up to timeout for the first)."""
        sample = sub.recv(timeout=timeout) if timeout > 0 else sub.try_recv()
        while sample is not None:
            msg = link.receive(sample.payload, now)
            if msg is not None and link.silent:
                link.silent = False
                self.event(now, "input-resumed", f"{link.key}: tick {msg.tick} arrived")
            sample = sub.try_recv()

    def wait_predecessor(self, k: int) -> None:
        """Until the predecessor's physical messages up to tick k - base_delay are in, or the
        input deadline (counted from the arrival of the world's tick k) expires, or the world
        is already past tick k. After an expiry the link is silent: not waited for again until
        something arrives on it."""
        link = self.pred
        needed = max(k - link.base_delay, 0)
        started = None
        while not self.stop.is_set():
            self.pump(self.state_sub, self.state, 0.0, k)
            self.pump(self.pred_sub, link, 0.0, k)  # what has come (and ends a silence)
            if link.has_through(needed) or link.silent:
                return
            newest = self.state.newest
            if newest is not None and newest > k:  # the world has finished tick k without us
                return
            now = time.monotonic()
            if started is None and newest is not None and newest >= k:
                started = now
            if started is not None and now - started >= self.deadline_s:
                link.silent = True
                self.result.input_timeouts += 1
                self.event(
                    k,
                    "input-timeout",
                    f"{link.key}: no tick {needed} within {self.deadline_s * 1e3:.0f} ms of "
                    f"tick {k}'s start; proceeding with what it holds",
                )
                return
            # block on the predecessor; until the tick has started, wake now and then to see
            # the airframe state (which starts the deadline's clock) arrive
            wait = self.poll_s if started is None else self.deadline_s - (now - started)
            self.pump(self.pred_sub, link, min(max(wait, 1e-4), POLL_S), k)

    def predecessor_input(self, k: int):
        """(message, safe flight?) of tick k after the link's release."""
        self.pred.release(k)
        held = self.pred.holding()
        if held is None:  # a late joiner (rejoin): the held tick-0 message never came
            held = self.pred.newest_message(k)
        params = self.params
        if params.is_head:
            newest = self.pred.newest
            gone = newest is None or k - newest > self.leader_staleness
            return held, held is None or gone
        if k > 0:
            age = k - self.pred.held_tick
            self.result.max_age_ticks = max(self.result.max_age_ticks, age)
        return held, follower_safe(params, k, held)

    def run(
        self,
        state: AgentState | None,
        last: VnfMsg | None,
        max_age: int,
        publish_vnf: Callable[[VnfMsg], bool],
        publish_cmd: Callable[[object], bool],
    ) -> None:
        params, result, stop = self.params, self.result, self.stop
        while not stop.is_set():
            if state is None:  # rejoin: the first airframe state fixes the tick
                self.pump(self.state_sub, self.state, POLL_S, 0)
                if self.state.newest is None:
                    continue
                first = self.state.store[self.state.newest][0]
                state, how = rejoin_state(params, first, last, max_age)
                result.rejoined = how
                log.info("%s rejoins at tick %d: VNF %s", self.name, state.tick, how)
            k = state.tick

            # --- the predecessor's input (held, aged, or safe flight), then the VNF layer
            self.wait_predecessor(k)
            if stop.is_set():
                break
            pred, safe = self.predecessor_input(k)
            if safe != self.safe:
                self.safe = safe
                if safe:
                    age = "none" if pred is None else f"{k - pred.tick} ticks old"
                    self.event(k, "safe-flight", f"enter: predecessor data {age}; flying level")
                else:
                    self.event(k, "safe-flight-exit", f"data of tick {pred.tick} again")
            if safe:
                result.safe_flight_ticks += 1
            update = held_vnf_update(state, pred, params, safe=safe)
            if not publish_vnf(update.msg):
                break

            # --- the airframe's state (the world is the clock: no deadline), the local layer
            while not stop.is_set() and not self.state.has_through(k):
                self.pump(self.state_sub, self.state, POLL_S, k)
            if stop.is_set():
                break
            self.state.release(k)
            meas = self.state.holding()
            if meas is None:  # a late joiner whose held tick never arrived
                meas = self.state.newest_message(k)
            if result.first_tick is None:
                result.first_tick = k
            result.ticks += 1
            if meas is not None:
                cmd = local_command(state, update, meas, params, held=True)
                if not publish_cmd(cmd):
                    break
            state = advance(state, update, params)
            if k >= params.n_ticks:
                result.completed = True
                break
