"""The agent role: agent j owns VNF N_j (agent 1: the forefront VNF N_1 and its reference speed
s_ref) and UAV j's local controller. The mathematics is agent/core.py; this is the shell.

    python -m platoon.agent --scenario NAME_OR_PATH [--set KEY=VALUE ...] --run RUN
                    --connect ENDPOINT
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

Run-ahead. The VNF layer of tick k + 1 needs only the VNF's state after tick k and the
predecessor's input, never an airframe state, so the VNF side runs ahead of the local side:
each wake runs the local layer of the oldest tick whose airframe state is in (the world waits
for it), then the VNF layer and step of every tick whose predecessor input is in, up to
:func:`vnf_ahead_ticks` ahead of the oldest tick still waiting for its airframe state, and
publishes that wake's VnfMsgs at once. It waits on its predecessor only when the oldest waiting
tick has no VNF yet, otherwise on its airframe. Each tick's VNF layer sees the inputs of the
tick-by-tick order, so the numbers are the same; only when they go out changes. With a leader
that publishes ahead (a scripted or recorded operator: leader/main.py, ``--lookahead``),
VnfMsgs run down the chain while the world is still stepping: in ``chain`` a tick no longer
waits for one hop per agent, only for the local layers.

Batches. The VnfMsgs of one wake go out as one frame (common.wire.encode_batch, up to
MAX_BATCH; a single one as a plain VnfMsg), and the predecessor's frames are read with
common.wire.decode_many, each message through the link's guard in order. At pace max a
scripted leader publishes in blocks of 8 ticks (leader/main.py, ``--block``), so every agent
down the chain runs 8 VNF ticks a wake and puts one frame: per tick it handles one airframe
state, one command and an eighth of a predecessor frame and of its own, instead of four
messages, and so do the router and the observers. A live operator (lookahead 0) and a paced
run (block 1) give frames of one message.

Every input is decoded and checked (common.wire.decode_many, then a LinkGuard per link: sender,
tick order, not older than needed); malformed, wrong-sender, duplicate, out-of-order and stale
messages are refused with a counted, logged reason and never change the control; early ones
wait in the inbox. It exits with status 0 after publishing tick n_ticks, and logs its main
thread's CPU per tick by phase (``cpu per tick: receive .. us, decode .., vnf .., ...``:
common/cpu_budget.py; bench/distributed.py reads it back).

Gaps. Every agent flies under a receiver policy (:func:`live_params`; below, "Faults" and "Dead
neighbours"): once a link has delivered or physically received a tick or a later one, the agent
uses what it holds, of any age; a tick whose state link holds no airframe state at all is
counted but sends no command. An agent whose closed loop is no longer finite (a VnfMsg or
UavCmdMsg cannot be encoded) gives up with exit status common.roles.DIVERGED_EXIT, which the
supervisor does not restart.

Rejoin (``--rejoin``). What a restarted agent's followers see is its VNF, not its UAV, so to
leave the platoon undisturbed the VNF is continued rather than restarted:
    1. after READY, a ``get`` on its own key ``platoon/<run>/vnf/<j>`` and one on its
       predecessor's ask the run's last-value cache (the recorder's; common.bus.
       REJOIN_HISTORY payloads per key) for its last VnfMsgs and its predecessor's recent ones;
    2. the newest UavStateMsg it has then received fixes the current tick k0 (older ones,
       queued while it started, are past and dropped);
    3. if its newest own VnfMsg not after k0 (with the VNF run ahead, usually that of k0) is at
       most ``--rejoin-max-age`` simulated seconds old (default 5 s), the VNF continues from
       it, carried to k0 by agent/core.coast (its own rates held for up to 10 ticks, the
       first step exactly the one it would have taken, then its twist held: over a long
       outage held rates let the body rate drift by w_dot per second; over a gap of a few
       ticks they are far closer to the undisturbed run, hence the 10).
       Otherwise the VNF is placed on its UAV (agent/core.vnf_from_measurement: zero tracking
       error, zero rates). Agent 1's s_ref restarts at its VNF's speed (it is not on the wire).
It then runs from k0, its inbox filled with the predecessor's cached messages of ticks
>= max(k0 - lag, 0) and those its link received meanwhile (one per tick, in order); its own
VnfMsgs that went out before it died are not published again.

Faults (``--faults``, model/faults.py). The agent subscribes through a
common.faulty_bus.FaultyBus, which runs each of its two links, ``vnf/<j-1>`` (base delay = the
pattern's lag; agent 1: ``leader/cmd``, base 0) and ``uav/<j>/state`` (base 0), through its
seeded transform exactly as model/links.py does in the simulation, so a faulty run reproduces
``platoon sim --faults`` (tests/test_runtime_faults.py). Each side releases its link at its own
tick once the sender's physical messages up to that tick (less the base delay) are in, and
takes what it delivers. The receiver policy is the simulation's (agent/core.py): the
message the link holds is used at its age, ``hold`` as is, ``propagate`` carried forward by its
age with the predecessor's own rates (the faults file's ``[receiver]``, else
``information.predictor``); past ``staleness_ticks`` the follower flies safe flight
(model/safe_flight.py: level, constant speed) until fresh data returns; the local layer uses
the airframe state the link holds (the world is the clock: no deadline). Every refusal
(corrupt, duplicate, out-of-order, garbage on the wire) is counted, logged and published as an
EventMsg(kind="refused"); so are safe-flight entry and exit (``safe-flight``,
``safe-flight-exit``). Process faults in the file (kill, freeze, slow) are the supervisor's.

Dead neighbours (without a faults file, the default receiver policy). Once the predecessor's
link has delivered anything (before, the predecessor is still starting, and the first batches
run down the chain at once) and the world's tick k has started (UavStateMsg(k) is in), a
follower waits at most ``--input-deadline-ms`` (default 2 dt / factor at a paced run,
``--pace``, and platoon run passes the world's stall bound in an elastic run; 1000 ms at pace
max, half the world's default 2 s, so it still answers the world in time), and not at all if
the world is already past tick k. Then it proceeds with what the link holds (EventMsg
``input-timeout``) and waits no more on that link until something arrives on it
(``input-resumed``): one deadline per outage, so it keeps the world's pace. Past the staleness
limit it flies safe flight. Agent 1 holds the leader's last command as the simulation does
(u_user of that tick); once its newest command is older than the staleness limit (the leader is
gone; ``staleness_ticks`` of the faults file, else 100 ticks) it flies the forefront VNF in safe
flight, holding s_ref, until commands return. In a complete run every message arrives, so these
never fire and the run is the simulation's.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

from platoon.agent.core import (
    INBOX_CAPACITY,
    AgentParams,
    AgentState,
    VnfUpdate,
    advance,
    agent_params,
    buffer_input,
    follower_safe,
    held_input,
    held_vnf_update,
    initial_agent_state_of,
    local_command,
    needed_tick,
    rejoin_state,
    warm_up,
)
from platoon.common import keys
from platoon.common.bus import Bus, BusError, Publisher, incoming
from platoon.common.cpu_budget import CpuBudget
from platoon.common.faulty_bus import NO_AGE_LIMIT, FaultyBus, LinkSubscription
from platoon.common.link_guard import LinkGuard
from platoon.common.refusals import Refusals, publish_event
from platoon.common.roles import POLL_S
from platoon.common.wire import (
    MAX_BATCH,
    DecodeError,
    EncodeError,
    LeaderCmdMsg,
    UavStateMsg,
    VnfMsg,
    decode_many,
    encode,
    encode_batch,
)
from platoon.model.faults import Faults, ReceiverPolicy
from platoon.model.scenario import Scenario

log = logging.getLogger("platoon.agent")

RECOVER_TIMEOUT_S = 1.0  # bound of the rejoin's get [s]
MAX_PACE_INPUT_DEADLINE_S = 1.0  # default input deadline at pace max [s]
DEADLINE_POLLS = 4  # the input deadline's clock starts within 1/4 of it


@dataclass(frozen=True, slots=True, kw_only=True)
class AgentConfig:
    scenario: Scenario
    run: str
    j: int  # 1..n_uavs
    rejoin: bool = False  # start from the current tick (after a crash)
    rejoin_max_age_s: float = 5.0  # oldest own VnfMsg a rejoin continues from [s]
    faults: Faults | None = None  # a faults file: the receiving links run its transforms
    pace: float | None = None  # the world's real-time factor (None: max); sets the deadline
    input_deadline_s: float | None = None  # per-input deadline; None: the default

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
    rejoined: str | None = None  # how a rejoin initialised the VNF
    refused: dict[str, int] = field(default_factory=dict)
    safe_flight_ticks: int = 0  # ticks flown in safe flight
    max_age_ticks: int = 0  # oldest predecessor data used, in ticks
    input_timeouts: int = 0  # input deadlines that expired
    cpu_us: dict[str, float] = field(default_factory=dict)  # CPU per tick by phase
    diverged: str | None = None  # the tick and quantity that was no longer finite


# The phases of the tick loop whose thread CPU time the agent accounts and logs
# (common/cpu_budget.py): the Zenoh calls that receive, decoding and checking the inputs, the
# VNF layer, serialising, the Zenoh puts, the local layer, the state update, and the rest.
CPU_PHASES = ("receive", "decode", "vnf", "encode", "put", "local", "advance", "other")


# How far the VNF side may run ahead of the local side (module docstring, "Run-ahead") [ticks]:
# at pace max more than the leader's lookahead (56), so that its blocks of commands run down the
# chain as whole batches (a window below the lookahead opens a tick at a time: frames of one);
# at a paced run in chain 16, more than the paced lookahead (12); with a stale pattern at a paced
# run one tick (the input is there anyway, and the leader sends no blocks).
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
    chain, where its command would wait behind the VNF ticks it runs ahead next; not at a paced
    run, where every message's latency counts against the deadline (docs/PERFORMANCE.md,
    "Choices and the figures behind them")."""
    return pace is None and params.lag > 0


NEVER_STALE_TICKS = 10**9  # agent/core.py and model/tick.py: the staleness of no receiver policy


def live_params(params: AgentParams) -> AgentParams:
    """Agent j's constants as it flies in a distributed run (always under the receiver policy,
    agent/core.py): without a faults file, or with one without ``[receiver]``, the default
    staleness (model.faults.ReceiverPolicy: safe flight past 100 ticks), so that a gone or
    stalled predecessor is waited for at most the input deadline and then flown past (module
    docstring, "Dead neighbours"). In a complete run every input arrives and the numbers are
    those of the simulation."""
    # no faults file, or one without a [receiver] (whose simulation never flies safe flight:
    # its links lose no predecessor for good): a predecessor gone for good is flown past
    unbounded = params.staleness_ticks >= NEVER_STALE_TICKS
    staleness = ReceiverPolicy().staleness_ticks if unbounded else params.staleness_ticks
    return replace(params, staleness_ticks=staleness)


def predecessor(run: str, j: int) -> tuple[str, type, int | None]:
    """The one key agent j reads its predecessor from, the message type on it and its sender
    (None: the leader, whose commands carry no j)."""
    if j == 1:
        return keys.leader_cmd(run), LeaderCmdMsg, None
    return keys.vnf(run, j - 1), VnfMsg, j - 1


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


# ---------------------------------------------------------------------------------------------
# The shell's pieces


@dataclass(slots=True)
class Inlet:
    """One receiving link: what its subscription delivers, decoded (common.wire.decode_many) and
    checked by a LinkGuard (sender, tick order, age), refusals counted."""

    sub: LinkSubscription
    key: str
    cls: type
    guard: LinkGuard
    refusals: Refusals
    budget: CpuBudget
    dt: float

    def pump(self, now: int | None, timeout: float) -> list[Any]:
        """The accepted messages of what is delivered (waiting up to timeout for the first).
        ``now``: the receiver's tick (None before it knows one: any tick is accepted)."""
        out: list[Any] = []
        for sample in incoming(self.sub, timeout):
            self.budget.add("receive")
            try:
                msgs = decode_many(sample.payload, self.cls)
            except DecodeError as exc:
                self.refuse(exc.reason, str(exc), now)
                msgs = []
            for msg in msgs:
                reason = self.guard.accept(msg, msg.tick if now is None else now)
                if reason is None:
                    out.append(msg)
                else:
                    at = "" if now is None else f" at tick {now}"
                    self.refuse(reason, f"j={getattr(msg, 'j', '-')} tick {msg.tick}{at}", now)
            self.budget.add("decode")
        self.budget.add("receive")
        return out

    def reached(self, tick: int) -> bool:
        """True once the link has delivered, or physically received, a message of ``tick`` or
        later (it delivers in order: nothing older can change what it holds)."""
        last, horizon = self.guard.last_tick, self.sub.horizon(self.key)
        return (last is not None and last >= tick) or (horizon is not None and horizon >= tick)

    def refuse(self, reason: str, detail: str, now: int | None) -> None:
        k = 0 if now is None else now
        self.refusals.refuse(self.key, reason, detail, k, k * self.dt)


@dataclass(slots=True)
class Outbox:
    """Puts a message, or a list of them as one batch (common.wire.encode_batch)."""

    name: str
    budget: CpuBudget
    stop: threading.Event
    diverged: str | None = None  # what could not be sent: the closed loop diverged

    def put(self, pub: Publisher, msg: Any) -> bool:
        """False if the agent must stop (diverged, or the bus closed on stop)."""
        self.budget.add("other")
        try:
            payload = encode_batch(msg) if isinstance(msg, list) else encode(msg)
        except EncodeError as exc:  # NaN / inf: the closed loop diverged
            tick = msg[0].tick if isinstance(msg, list) else msg.tick
            log.error("%s: tick %d cannot be sent (%s): diverged, giving up", self.name, tick, exc)
            self.diverged = f"tick {tick}: {exc}"
            return False
        self.budget.add("encode")
        try:
            pub.put(payload)
        except BusError:
            if self.stop.is_set():
                return False
            raise
        self.budget.add("put")
        return True


@dataclass(slots=True)
class InputWait:
    """The input deadline of a receiver policy: when the world's tick ``tick`` was first seen
    started while its predecessor input was missing, and whether the link is silent (its
    deadline expired and nothing has been delivered since)."""

    deadline_s: float
    tick: int = -1
    started: float | None = None
    silent: bool = False

    def expired(self, k: int, world_at_k: bool) -> bool:
        """True once the deadline of tick k has expired (counted from the world's tick k)."""
        if self.tick != k:
            self.tick, self.started = k, None
        if not world_at_k:
            return False
        now = time.monotonic()
        if self.started is None:
            self.started = now
        return now - self.started >= self.deadline_s


@dataclass(frozen=True, slots=True, kw_only=True)
class Recovered:
    """What a rejoin found in the last-value cache: its own VnfMsgs and its predecessor's."""

    own: list[VnfMsg]
    pred: list[Any]


def recover(bus: Bus, config: AgentConfig) -> Recovered:
    """The cached messages a rejoin starts from (none without ``--rejoin``)."""
    if not config.rejoin:
        return Recovered(own=[], pred=[])
    run, j = config.run, config.j
    own = recover_history(bus, keys.vnf(run, j), VnfMsg, j, RECOVER_TIMEOUT_S)
    pred = recover_history(bus, *predecessor(run, j), RECOVER_TIMEOUT_S)
    return Recovered(own=own, pred=pred)


# ---------------------------------------------------------------------------------------------
# The loop


class AgentLoop:
    """Agent j's one loop (module docstring, "Run-ahead"), fault or not: ``state`` is the VNF
    side, at the next tick whose VNF layer is to run; ``pending`` the ticks whose VNF layer has
    run and whose local layer waits for the airframe's state, oldest first; ``states`` the
    airframe states delivered and not yet used."""

    def __init__(
        self,
        config: AgentConfig,
        params: AgentParams,
        ports: Ports,
        result: AgentResult,
        stop: threading.Event,
    ) -> None:
        self.config, self.params, self.ports, self.result, self.stop = (
            config, params, ports, result, stop,
        )  # fmt: skip
        self.name = keys.agent_role(params.j)
        self.ahead = vnf_ahead_ticks(params, config.pace)
        self.pending: deque[tuple[AgentState, VnfUpdate]] = deque()
        self.states: deque[UavStateMsg] = deque()
        self.early: list[Any] = []  # the predecessor's messages before a rejoin (prefill)
        self.state: AgentState | None = None
        self.republished_upto = -1  # a rejoin: the newest tick of its own cached VnfMsgs
        self.wait = InputWait(deadline_s=config.input_deadline)
        self.poll_s = min(POLL_S, config.input_deadline / DEADLINE_POLLS)
        self.safe = False
        # agent 1 under a receiver policy: safe flight once its newest leader command is this
        # old (the leader is gone); the simulation's agent 1 only ever holds
        receiver = (config.faults.receiver if config.faults else None) or ReceiverPolicy()
        self.leader_staleness = receiver.staleness_ticks

    def run(self, state: AgentState | None, recovered: Recovered) -> None:
        self.state = state
        self.ports.budget.mark()
        while not self.stop.is_set():
            if self.state is None and not self.rejoin(recovered):
                continue
            ran = self.local_side()
            if ran is None:
                return
            if ran:
                continue
            if not self.vnf_side():
                return
            self.idle()

    # -- events

    def event(self, k: int, kind: str, detail: str) -> None:
        log.warning("%s tick %d: %s: %s", self.name, k, kind, detail)
        publish_event(self.ports.events, k, k * self.params.dt, self.name, kind, detail)

    # -- inputs

    def take_states(self, now: int | None, timeout: float) -> None:
        self.states.extend(self.ports.states.pump(now, timeout))

    def take_predecessor(self, timeout: float) -> None:
        k = self.current.tick
        msgs = self.ports.pred.pump(k, timeout)
        if msgs and self.wait.silent:
            self.wait.silent = False
            self.event(k, "input-resumed", f"{self.ports.pred.key}: tick {msgs[-1].tick} arrived")
        for msg in msgs:
            self.state, dropped = buffer_input(self.current, msg)
            if dropped:
                self.ports.pred.refuse("inbox-full", f"{dropped} oldest dropped", k)

    # -- a rejoin: the first airframe state fixes the tick

    def rejoin(self, recovered: Recovered) -> bool:
        states = self.ports.states
        self.take_states(None, POLL_S)
        self.take_early_predecessor()
        horizon = states.sub.horizon(states.key)
        if not self.states and horizon is not None:  # the link delivers in its ticks
            states.sub.release(horizon)
            self.take_states(None, 0.0)
        if not self.states:
            return False
        while len(self.states) > 1:  # the newest is the world's tick (older ones are past)
            self.states.popleft()
        k0 = self.states[0].tick
        max_age = int(round(self.config.rejoin_max_age_s / self.params.dt))
        older = [m for m in recovered.own if m.tick <= k0]  # the VNF may have run ahead of k0
        own = older[-1] if older else None
        self.state, how = rejoin_state(self.params, self.states[0], own, max_age)
        self.result.rejoined = how
        self.prefill(recovered.pred)
        self.republished_upto = recovered.own[-1].tick if recovered.own else -1
        log.info("%s rejoins at tick %d: VNF %s; %d predecessor messages from the cache",
                 self.name, k0, how, len(recovered.pred))  # fmt: skip
        return True

    def take_early_predecessor(self) -> None:
        """Before a rejoin fixes the tick: what the predecessor's link delivers, kept for
        ``prefill`` (left in its channel, it could fill it and hold back the airframe's states:
        ``idle``), at most INBOX_CAPACITY messages, the oldest dropped and counted."""
        self.early.extend(self.ports.pred.pump(None, 0.0))
        dropped = len(self.early) - INBOX_CAPACITY
        if dropped > 0:
            del self.early[:dropped]
            self.ports.pred.refuse("inbox-full", f"{dropped} oldest dropped before a rejoin", None)

    def prefill(self, history: list) -> None:
        """The predecessor's recent messages from the cache and those its link delivered
        meanwhile, one per tick, into the inbox in tick order (not older than needed)."""
        k = self.current.tick
        guard = self.ports.pred.guard
        by_tick = {m.tick: m for m in history}
        for m in [*self.early, *self.ports.pred.pump(k, 0.0)]:
            by_tick.setdefault(m.tick, m)
        self.early.clear()
        guard.last_tick = None  # in tick order from here, the merged list included
        for tick in sorted(t for t in by_tick if t >= needed_tick(self.params, k)):
            if guard.accept(by_tick[tick], k) is None:
                self.state, _ = buffer_input(self.current, by_tick[tick])

    # -- the local side (the world waits for it): the oldest pending tick

    def local_side(self) -> bool | None:
        """Run the local layer of the oldest pending tick if its airframe state is in: True if
        a tick was used, False if it waits, None if the agent must stop."""
        if not self.pending:
            return False
        before, update = self.pending[0]
        k = before.tick
        meas = self.measurement(k)
        if meas is False:
            return False
        self.pending.popleft()
        result = self.result
        if result.first_tick is None:
            result.first_tick = k
        result.ticks += 1
        if meas is None:  # no airframe state for tick k: the world is ahead, or none held
            return True
        self.ports.budget.add("other")
        command = local_command(before, update, meas, self.params, held=True)
        self.ports.budget.add("local")
        if not self.ports.outbox.put(self.ports.cmd_pub, command):
            return None
        self.ports.budget.tick()
        if k >= self.params.n_ticks:
            result.completed = True
            return None
        return True

    def measurement(self, k: int) -> UavStateMsg | None | bool:
        """The airframe state the local layer of tick k uses; False: not in yet; None: there
        is none to use (the tick is skipped). It is what the link holds once tick k is
        complete."""
        if not self.ports.states.reached(k):
            self.take_states(k, 0.0)
            if not self.ports.states.reached(k):
                return False
        self.ports.states.sub.release(k)
        self.take_states(k, 0.0)
        while len(self.states) > 1 and self.states[1].tick <= k:
            self.states.popleft()
        return self.states[0] if self.states and self.states[0].tick <= k else None

    # -- the VNF side: every tick whose predecessor input is in, as far ahead as allowed

    def vnf_side(self) -> bool:
        """Run the VNF layer of every tick whose input is in, up to ``ahead`` ticks ahead of
        the local side, its VnfMsgs put as one batch; False if the agent must stop."""
        out: list[VnfMsg] = []
        while self.may_run_ahead():
            update = self.vnf_update()
            if update is None:
                break
            state = self.current
            if state.tick > self.republished_upto:
                out.append(update.msg)
                if len(out) == MAX_BATCH and not self.flush(out):
                    return False
            self.pending.append((state, update))
            self.state = advance(state, update, self.params)
            self.ports.budget.add("advance")
        return self.flush(out)

    @property
    def current(self) -> AgentState:
        """The VNF side's state (known once a rejoin has fixed the tick)."""
        assert self.state is not None
        return self.state

    def may_run_ahead(self) -> bool:
        k = self.current.tick
        window = not self.pending or k - self.pending[0][0].tick < self.ahead
        return k <= self.params.n_ticks and window

    def flush(self, out: list[VnfMsg]) -> bool:
        if not out:
            return True
        ok = self.ports.outbox.put(self.ports.vnf_pub, out if len(out) > 1 else out[0])
        out.clear()
        return ok

    def vnf_update(self) -> VnfUpdate | None:
        """The VNF layer of tick k under the receiver policy, or None if its input is not
        settled yet: once the predecessor's link is complete for tick k (or its deadline
        expired, or the world is past tick k), release it and use what it holds."""
        k = self.current.tick
        if not self.input_ready(k):
            return None
        self.ports.pred.sub.release(k)
        self.take_predecessor(0.0)
        pred = held_input(self.current, self.params)
        safe = self.input_safe(k, pred)
        if safe:
            self.result.safe_flight_ticks += 1
        self.ports.budget.add("other")
        update = held_vnf_update(self.current, pred, self.params, safe=safe)
        self.ports.budget.add("vnf")
        return update

    def input_ready(self, k: int) -> bool:
        """Whether tick k's predecessor input is settled: its link is complete through tick
        needed(k), or silent, or the world is already past tick k, or the deadline expired."""
        pred = self.ports.pred
        self.take_predecessor(0.0)  # what has come (and ends a silence)
        needed = needed_tick(self.params, k)
        if pred.reached(needed):
            return True
        self.take_states(k, 0.0)
        world_at_k = self.ports.states.reached(k)
        if self.wait.silent:  # not waited for, but not run ahead of the world either
            return world_at_k
        if self.ports.states.reached(k + 1):  # the world has finished tick k without us
            return True
        if not self.wait.expired(k, world_at_k and pred.reached(0)):  # a link that has spoken
            return False
        self.wait.silent = True
        self.result.input_timeouts += 1
        self.event(k, "input-timeout", f"{pred.key}: no tick {needed} within "
                   f"{self.wait.deadline_s * 1e3:.0f} ms of tick {k}'s start; proceeding with "
                   "what it holds")  # fmt: skip
        return True

    def input_safe(self, k: int, pred: Any) -> bool:
        """Safe flight at tick k (and its entry and exit events): a follower's held data is
        older than the staleness limit; agent 1's newest leader command is (the leader is gone)."""
        params = self.params
        if params.is_head:
            newest = self.ports.pred.guard.last_tick  # the newest accepted
            safe = pred is None or newest is None or k - newest > self.leader_staleness
        else:
            if k > 0 and pred is not None:
                self.result.max_age_ticks = max(self.result.max_age_ticks, k - pred.tick)
            safe = follower_safe(params, k, pred)
        if safe != self.safe:
            self.safe = safe
            if safe:
                age = "none" if pred is None else f"{k - pred.tick} ticks old"
                self.event(k, "safe-flight", f"enter: predecessor data {age}; flying level")
            else:
                self.event(k, "safe-flight-exit", f"data of tick {pred.tick} again")
        return safe

    # -- waiting

    def idle(self) -> None:
        """Wait for what the loop needs next: the predecessor if the oldest uncontrolled tick's
        VNF waits for it, else the airframe's state; then take what the other link has
        delivered meanwhile: a full channel holds back every link of the agent's session
        (common/zenoh_bus.py, ``FIFO_CAPACITY``), so no wait leaves one undrained."""
        if not self.pending:
            if self.wait.silent:  # flown past: the world is the clock
                self.take_states(self.current.tick, self.poll_s)
                self.take_predecessor(0.0)
            else:
                self.take_predecessor(self.poll_s)
                self.take_states(self.current.tick, 0.0)
            return
        k = self.pending[0][0].tick
        if not self.ports.states.reached(k):
            self.take_states(k, POLL_S)
            self.take_predecessor(0.0)


# ---------------------------------------------------------------------------------------------
# The role


@dataclass(frozen=True, slots=True, kw_only=True)
class Ports:
    """What agent j declares on its bus, and the accounting its loop shares."""

    pred: Inlet
    states: Inlet
    vnf_pub: Publisher
    cmd_pub: Publisher
    events: Publisher | None
    outbox: Outbox
    budget: CpuBudget
    refusals: Refusals


def open_ports(config: AgentConfig, params: AgentParams, bus: Bus, stop: threading.Event) -> Ports:
    """Subscriptions (through a common.faulty_bus.FaultyBus: the faults file's links), then
    publishers: the predecessor link first, since whoever sees our airframe's tick k also
    reaches us with the predecessor's tick-k message."""
    run, j, name = config.run, config.j, keys.agent_role(config.j)
    faulty = config.faults is not None
    events = bus.publisher(keys.events(run)) if faulty else None
    refusals = Refusals(source=name, log=log, events=events, publish_every=faulty)
    links = FaultyBus(
        bus, faults=config.faults, run=run, dt=params.dt, refusals=refusals, vnf_delay=params.lag
    )
    budget = CpuBudget(CPU_PHASES)

    def inlet(key: str, cls: type, sender: int | None) -> Inlet:
        guard = LinkGuard(sender=sender, max_age_ticks=NO_AGE_LIMIT)  # the policy holds any age
        return Inlet(links.subscribe(key, fifo=True), key, cls, guard, refusals, budget, params.dt)

    pred = inlet(*predecessor(run, j))
    states = inlet(keys.uav_state(run, j), UavStateMsg, j)
    return Ports(
        pred=pred,
        states=states,
        vnf_pub=bus.publisher(keys.vnf(run, j)),
        cmd_pub=bus.publisher(keys.uav_cmd(run, j)),
        events=events,
        outbox=Outbox(name, budget, stop),
        budget=budget,
        refusals=refusals,
    )


def main(
    config: AgentConfig,
    bus: Bus,
    *,
    ready: Callable[[], None] | None = None,
    stop: threading.Event | None = None,
) -> AgentResult:
    """Run agent j to the end of the scenario (or until ``stop`` is set)."""
    stop = stop or threading.Event()
    params = live_params(agent_params(config.scenario, config.j, config.faults))
    initial = initial_agent_state_of(config.scenario, config.j)
    warm_up(params, initial)  # before subscribing: a restarted agent's links fill meanwhile
    ports = open_ports(config, params, bus, stop)
    bus.liveliness_token(keys.alive(config.run, keys.agent_role(config.j)))
    if ready is not None:
        ready()
    recovered = recover(bus, config)
    result = AgentResult()
    loop = AgentLoop(config, params, ports, result, stop)
    loop.run(None if config.rejoin else initial, recovered)
    return finish(keys.agent_role(config.j), result, ports, faulty=config.faults is not None)


def finish(name: str, result: AgentResult, ports: Ports, *, faulty: bool) -> AgentResult:
    """The result with its refusals and CPU costs, logged."""
    result.refused = ports.refusals.by_reason()
    result.diverged = ports.outbox.diverged
    budget = ports.budget
    if budget.ticks:
        result.cpu_us = budget.per_tick_us()
        log.info("%s %s", name, budget.summary())
    log.info(
        "%s %s after %d ticks (first %s); refused %s",
        name,
        "finished" if result.completed else "stopped",
        result.ticks,
        result.first_tick,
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
