"""The process roles (world, leader, agents) as threads on one in-memory bus: the distributed
platoon reproduces the in-process simulation, every agent reads only its neighbours, garbage on
the links is refused without changing the control, a silent or dead agent never stalls the
world, and a crashed agent rejoins. Also the pure cores and the command lines."""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import Counter
from collections.abc import Callable
from contextlib import closing, contextmanager
from dataclasses import dataclass, field, replace

import msgpack
import numpy as np
import pytest
from platoon.agent import core as agent_core
from platoon.agent.__main__ import cli as agent_cli
from platoon.agent.main import (
    CPU_PHASES,
    AgentConfig,
    AgentLoop,
    AgentResult,
    live_params,
    lowers_tx_priority,
    open_ports,
    vnf_ahead_ticks,
)
from platoon.agent.main import main as agent_main
from platoon.common import keys, wire
from platoon.common.bus import TAKE_LIMIT, Bus, InMemoryHub, LastValueCache, Sample
from platoon.common.command_line import parse_pace
from platoon.common.faulty_bus import FaultyBus
from platoon.common.refusals import Refusals
from platoon.common.roles import END_REQUEST, world_end_key, world_ended_key, world_tick_key
from platoon.leader.__main__ import cli as leader_cli
from platoon.leader.main import (
    DEFAULT_BLOCK_TICKS,
    DEFAULT_LOOKAHEAD_TICKS,
    PACED_LOOKAHEAD_TICKS,
    LeaderConfig,
    leader_message,
)
from platoon.leader.main import main as leader_main
from platoon.model.faults import Faults
from platoon.model.operator import operator_from_config
from platoon.model.scenario import Scenario, load_scenario
from platoon.model.tick import initial_state, make_context, step
from platoon.world import core as world_core
from platoon.world.__main__ import cli as world_cli
from platoon.world.core import CommandHold, assemble_commands, zero_hold
from platoon.world.main import WorldConfig
from platoon.world.main import main as world_main
from platoon.world.main import open_ports as world_open_ports
from waiting import wait_until

RUN = "roles"
TOL = 1e-9
SEGMENT = "operator.segments=[{start=0.2, end=1.8, ramp=0.4, u=[0.3, 0.5, -0.3]}]"
PT = "information.pattern=previous-tick"


def scenario(*overrides: str, n: int = 5, duration: float = 2.0) -> Scenario:
    """A short paper scenario with an early manoeuvre and turbulence."""
    return load_scenario(
        "paper",
        [f"n_uavs={n}", f"duration={duration}", SEGMENT, "wind.turbulence_sigma=0.5", *overrides],
    )


# ---------------------------------------------------------------------------------------------
# The reference and the comparison (also used by tests/test_distributed.py)


@dataclass
class Reference:
    """model.tick.step at every tick: the state at the start of the tick and its outputs."""

    states: list
    outputs: list


def reference(sc: Scenario) -> Reference:
    ctx = make_context(sc)
    st = initial_state(sc, ctx)
    states, outputs = [], []
    for _ in range(sc.n_ticks + 1):
        nxt, out = step(st, ctx)
        states.append(st)
        outputs.append(out)
        st = nxt
    return Reference(states, outputs)


def _dev(a, b) -> float:
    return float(np.max(np.abs(np.asarray(a, dtype=float) - np.asarray(b, dtype=float))))


def deviation(msg, ref: Reference) -> float:
    """Largest |distributed - simulation| over every field of a VnfMsg, UavStateMsg, UavCmdMsg."""
    st, out = ref.states[msg.tick], ref.outputs[msg.tick]
    sources = {
        wire.VnfMsg: [
            (st.vnf, ("p", "R", "s", "s_dot", "w", "u_LI", "theta")),
            (out.rates, ("w_dot", "s_ddot")),
        ],
        wire.UavStateMsg: [(st.uav, ("p", "R", "p_dot", "f_t"))],
        wire.UavCmdMsg: [(out, ("f_t_dot", "omega_B"))],
    }
    if type(msg) not in sources:
        raise TypeError(type(msg))
    return max(
        _dev(getattr(msg, name), getattr(source, name)[msg.j - 1])
        for source, names in sources[type(msg)]
        for name in names
    )


CLASSES = {keys.VNF: wire.VnfMsg, keys.UAV_STATE: wire.UavStateMsg, keys.UAV_CMD: wire.UavCmdMsg}


def decode_run(samples: list[Sample]) -> dict[tuple[str, int, int], list]:
    """(kind, j, tick) -> the messages seen on the run's state, command and VNF keys."""
    seen: dict[tuple[str, int, int], list] = {}
    for s in samples:
        try:
            kind, j = keys.parse(s.key)
        except ValueError:  # platoon/<run>/world/tick, world/ended
            continue
        if kind in CLASSES:
            for msg in wire.decode_many(s.payload, CLASSES[kind]):  # VNF keys carry batches
                seen.setdefault((kind, j, msg.tick), []).append(msg)
    return seen


def assert_reproduces(sc: Scenario, samples: list[Sample], ref: Reference | None = None) -> float:
    """Every VnfMsg, UavStateMsg and UavCmdMsg of every UAV at every tick was seen exactly once
    and equals the simulation's within TOL; returns the largest deviation."""
    ref = ref or reference(sc)
    seen = decode_run(samples)
    want = {
        (kind, j, k)
        for kind in CLASSES
        for j in range(1, sc.n_uavs + 1)
        for k in range(sc.n_ticks + 1)
    }
    assert set(seen) == want, (sorted(want - set(seen))[:5], sorted(set(seen) - want)[:5])
    assert all(len(v) == 1 for v in seen.values())
    worst = max(deviation(v[0], ref) for v in seen.values())
    assert worst <= TOL, worst
    return worst


# ---------------------------------------------------------------------------------------------
# Running the roles as threads


@dataclass
class Platoon:
    """Roles running as threads on one hub; ``results`` by role name once they return."""

    hub: InMemoryHub
    observed: object  # the observer's subscription on platoon/<run>/**
    buses: dict[str, Bus] = field(default_factory=dict)
    stops: dict[str, threading.Event] = field(default_factory=dict)
    threads: dict[str, threading.Thread] = field(default_factory=dict)
    results: dict[str, object] = field(default_factory=dict)
    errors: dict[str, BaseException] = field(default_factory=dict)

    def start(self, name: str, fn: Callable, config) -> None:
        bus = self.hub.bus(name)
        stop = threading.Event()

        def body() -> None:
            try:
                with bus:
                    self.results[name] = fn(config, bus, stop=stop)
            except BaseException as exc:  # reported by join()
                self.errors[name] = exc

        self.buses[name], self.stops[name] = bus, stop
        self.threads[name] = threading.Thread(target=body, name=name, daemon=True)
        self.threads[name].start()

    def join(self, name: str, timeout: float) -> object:
        self.threads[name].join(timeout)
        assert not self.threads[name].is_alive(), f"{name} still running after {timeout} s"
        if name in self.errors:
            raise self.errors[name]
        return self.results[name]

    def stop_all(self) -> None:
        for stop in self.stops.values():
            stop.set()
        for t in self.threads.values():
            t.join(2.0)

    def __enter__(self) -> Platoon:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop_all()


def start_platoon(
    sc: Scenario,
    *,
    agents: list[int] | None = None,
    world: WorldConfig | None = None,
    hub: InMemoryHub | None = None,
    leader: LeaderConfig | None = None,
) -> Platoon:
    hub = hub or InMemoryHub()
    observer = hub.bus("observer")
    p = Platoon(hub=hub, observed=observer.subscribe(keys.everything(RUN)))
    for j in agents if agents is not None else range(1, sc.n_uavs + 1):
        p.start(f"agent/{j}", agent_main, AgentConfig(scenario=sc, run=RUN, j=j))
    p.start("leader", leader_main, leader or LeaderConfig(scenario=sc, run=RUN))
    p.start("world", world_main, world or WorldConfig(scenario=sc, run=RUN, start_timeout_s=10))
    return p


def run_platoon(sc: Scenario, timeout: float = 30.0, **kw) -> Platoon:
    with start_platoon(sc, **kw) as p:
        p.join("world", timeout)
        for name in list(p.threads):
            p.join(name, 5.0)
    return p


PATTERNS = {
    "chain": (),
    "previous-tick": (PT,),
    "previous-tick+predictor": (PT, "information.predictor=true"),
    "previous-tick+predictor+delay2": (
        PT,
        "information.predictor=true",
        "information.link_delay_ticks=2",
    ),
    "chain+delay2": ("information.link_delay_ticks=2",),
    # model/delay_compensation.py and the world's saturations (model/envelope.py)
    "chain+delay3+state-compensation": (
        "information.link_delay_ticks=3",
        "information.predictor=true",
        'information.compensation="state"',
    ),
    "limits": ("limits.thrust=true", "limits.body_rate=true"),
}


@pytest.mark.parametrize("pattern", list(PATTERNS))
def test_the_platoon_reproduces_the_simulation(pattern):
    sc = scenario(*PATTERNS[pattern])
    p = run_platoon(sc)
    world = p.results["world"]
    assert world.completed and world.ticks == sc.n_ticks + 1
    assert world.misses == {} and world.refused == {} and not world.overloaded
    for j in range(1, sc.n_uavs + 1):
        r = p.results[f"agent/{j}"]
        assert r.completed and r.ticks == sc.n_ticks + 1 and r.refused == {}
        # its CPU budget covers every phase, and the control law's phases cost something
        assert set(r.cpu_us) == set(CPU_PHASES)
        assert r.cpu_us["vnf"] > 0 and r.cpu_us["local"] > 0 and r.cpu_us["encode"] > 0
    assert p.results["leader"].completed
    assert_reproduces(sc, p.observed.drain())


@pytest.mark.parametrize(
    ("rule", "overrides", "pace", "want"),
    [
        (vnf_ahead_ticks, (), None, 64),  # more than the leader's lookahead at pace max (56)
        (vnf_ahead_ticks, (), 1.0, 16),  # more than the paced one (12)
        (vnf_ahead_ticks, (PT,), None, 64),  # the leader's blocks: batches
        (vnf_ahead_ticks, (PT,), 1.0, 1),  # paced: no blocks, one tick
        (vnf_ahead_ticks, ("information.link_delay_ticks=2",), 2.0, 1),
        # the tx priority is lowered only at pace max with a stale pattern; in chain its command
        # must not wait behind the VNF ticks it runs ahead
        (lowers_tx_priority, (), None, False),
        (lowers_tx_priority, (PT,), None, True),
        (lowers_tx_priority, ("information.link_delay_ticks=2",), None, True),
        (lowers_tx_priority, (PT,), 1.0, False),  # paced: latency counts
        (lowers_tx_priority, (PT,), 0.5, False),
    ],
)
def test_how_far_an_agent_runs_its_vnf_ahead_and_when_it_lowers_its_tx_priority(
    rule, overrides, pace, want
):
    sc = scenario(*overrides)
    for j in (1, 2, sc.n_uavs):
        got = rule(agent_core.agent_params(sc, j), pace)
        assert got is want if isinstance(want, bool) else got == want


@pytest.mark.parametrize("lookahead", [None, 100, 0])
def test_in_chain_the_vnf_layers_run_ahead_of_the_world(lookahead):
    """With the leader's commands out ahead, the last agent publishes VnfMsgs of ticks the
    world has not reached (agent/main.py, "Run-ahead"), and with the default lookahead (56 at
    pace max) and blocks, in batches ("Batches"; with lookahead 100 the agents' own window of
    64 ticks is what stops them, and it opens a tick at a time); with a leader at its tick (a
    live operator's lookahead 0) nobody can, and the VnfMsgs trail the world's ticks, one per
    frame. Either way the numbers are the simulation's
    (test_the_platoon_reproduces_the_simulation)."""
    sc = scenario()
    with start_platoon(sc, leader=LeaderConfig(scenario=sc, run=RUN, lookahead=lookahead)) as p:
        p.join("world", 30.0)
    world_tick, lead, sizes = -1, [], []
    for s in p.observed.drain():
        if s.key in (world_tick_key(RUN), world_ended_key(RUN)):
            continue
        kind, j = keys.parse(s.key)
        if kind == keys.UAV_STATE:
            world_tick = max(world_tick, wire.decode(s.payload, wire.UavStateMsg).tick)
        elif kind == keys.VNF and j == sc.n_uavs:
            batch = wire.decode_many(s.payload, wire.VnfMsg)
            sizes.append(len(batch))
            lead.extend(m.tick - world_tick for m in batch)
    assert len(lead) == sc.n_ticks + 1
    if lookahead != 0:
        assert max(lead) > 5, max(lead)
    if lookahead is None:
        # the leader's blocks of 8 run down the chain as batches of 8
        assert sorted(sizes)[len(sizes) // 2] == DEFAULT_BLOCK_TICKS, sizes
    elif not lookahead:
        assert max(lead) <= 1, max(lead)
        assert max(sizes) == 1, sizes


def test_the_comparison_sees_a_wrong_number():
    """The equality check can fail: one bit of one VNF changes it."""
    sc = scenario(duration=0.05)
    p = run_platoon(sc)
    samples = p.observed.drain()
    assert_reproduces(sc, samples)
    forged = []
    for s in samples:
        if s.key == keys.vnf(RUN, 3):
            msgs = wire.decode_many(s.payload, wire.VnfMsg)
            if any(m.tick == 2 for m in msgs):
                msgs = [replace(m, s=m.s + 1e-8) if m.tick == 2 else m for m in msgs]
                s = Sample(s.key, wire.encode_batch(msgs))
        forged.append(s)
    with pytest.raises(AssertionError):
        assert_reproduces(sc, forged)


# ---------------------------------------------------------------------------------------------
# Neighbour-only


def test_each_agent_declares_only_its_neighbours_keys():
    sc = scenario(duration=0.05)
    p = run_platoon(sc)
    for j in range(1, sc.n_uavs + 1):
        bus = p.buses[f"agent/{j}"]
        pred = keys.leader_cmd(RUN) if j == 1 else keys.vnf(RUN, j - 1)
        assert sorted(bus.declared_subscriptions) == sorted([keys.uav_state(RUN, j), pred])
        assert sorted(bus.declared_publications) == sorted([keys.vnf(RUN, j), keys.uav_cmd(RUN, j)])
        assert bus.declared_tokens == [keys.alive(RUN, f"agent/{j}")]
    leader = p.buses["leader"]
    assert leader.declared_subscriptions == [world_tick_key(RUN)]
    assert keys.leader_cmd(RUN) in leader.declared_publications


# ---------------------------------------------------------------------------------------------
# Garbage on the links


def _nan_s(payload: bytes) -> bytes:
    """A VnfMsg or a batch of them with s of its (last) message NaN (refused whole: non-finite)."""
    d = msgpack.unpackb(wire.strip_checksum(payload), raw=False)
    (d["msgs"][-1] if "msgs" in d else d)["s"] = float("nan")
    return wire.add_checksum(msgpack.packb(d, use_bin_type=True))


class Injector:
    """Echoes every real message on agent 3's inputs, agent 1's leader link and the world's
    command link of UAV 3 with garbage: a duplicate, an older message again, malformed bytes, a
    message of the wrong type, a NaN, a wrong sender; on the VNF link a batch of the real
    messages again with a NaN in its last (decode_many refuses it whole: non-finite);
    and a future-tick command to the world. ``injected`` counts every (key, payload) it put, to
    tell the real traffic apart."""

    KEYS = (keys.vnf(RUN, 2), keys.uav_state(RUN, 3), keys.leader_cmd(RUN), keys.uav_cmd(RUN, 3))

    def __init__(self, hub: InMemoryHub) -> None:
        self.bus = hub.bus("injector")
        self.taps = [self.bus.subscribe(key) for key in self.KEYS]
        self.pubs = {key: self.bus.publisher(key) for key in self.KEYS}
        self.injected: Counter[tuple[str, bytes]] = Counter()
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, name="injector", daemon=True)

    def _put(self, key: str, payload: bytes) -> None:
        self.injected[(key, payload)] += 1
        self.pubs[key].put(payload)

    def _garbage(self, key: str, payload: bytes, older: bytes | None) -> None:
        self._put(key, payload)  # a duplicate
        if older is not None:
            self._put(key, older)  # out of order
        self._put(key, b"\xc1 not msgpack")
        self._put(key, wire.encode(wire.EventMsg(tick=0, t=0.0, source="x", kind="y", detail="")))
        msgs = wire.decode_many(payload)  # the VNF link carries batches
        msg = msgs[-1]
        if isinstance(msg, wire.VnfMsg):
            self._put(key, _nan_s(wire.encode(msg)))
            self._put(key, wire.encode(replace(msg, j=4)))
            self._put(key, _nan_s(wire.encode_batch(msgs)))
        elif isinstance(msg, wire.UavStateMsg):
            self._put(key, wire.encode(replace(msg, j=2)))
        elif isinstance(msg, wire.UavCmdMsg):
            self._put(key, wire.encode(replace(msg, tick=msg.tick + 5)))
            self._put(key, wire.encode(replace(msg, j=2)))

    def _run(self) -> None:
        older: dict[str, bytes] = {}
        with self.bus:
            while not self.stop.is_set():
                idle = True
                for sub in self.taps:
                    s = sub.try_recv()
                    if s is None:
                        continue
                    idle = False
                    if (s.key, s.payload) in self.injected:  # one of ours coming back
                        continue
                    self._garbage(s.key, s.payload, older.get(s.key))
                    older[s.key] = s.payload
                if idle:  # a poll interval, not a wait for anything
                    time.sleep(0.0002)

    def real(self, samples: list[Sample]) -> list[Sample]:
        """samples without what the injector put (each of its puts removes one occurrence)."""
        left = self.injected.copy()
        out = []
        for s in samples:
            if left[(s.key, s.payload)]:
                left[(s.key, s.payload)] -= 1
            else:
                out.append(s)
        return out


@pytest.mark.parametrize("pattern", ["chain", "previous-tick"])
def test_garbage_is_refused_counted_and_changes_nothing(pattern):
    sc = scenario(*PATTERNS[pattern], duration=0.5)
    hub = InMemoryHub()
    injector = Injector(hub)
    injector.thread.start()
    # the leader 12 ticks ahead, not the default 56 (more than this run's 51 ticks): with every
    # command out at tick 0 the agents would have run their whole VNF side before the garbage
    # came, and never read those links again
    leader = LeaderConfig(scenario=sc, run=RUN, lookahead=PACED_LOOKAHEAD_TICKS)
    try:
        p = run_platoon(sc, hub=hub, leader=leader)
    finally:
        injector.stop.set()
        injector.thread.join(2.0)
    assert_reproduces(sc, injector.real(p.observed.drain()))
    a3 = p.results["agent/3"].refused
    for reason in (
        "duplicate",
        "out-of-order",
        "malformed",
        "unexpected-type",
        "non-finite",
        "wrong-sender",
    ):
        assert a3.get(reason, 0) > 0, (reason, a3)
    assert p.results["agent/1"].refused.get("duplicate", 0) > 0
    w = p.results["world"].refused
    for reason in ("duplicate", "malformed", "future", "wrong-sender"):
        assert w.get(reason, 0) > 0, (reason, w)
    assert p.results["world"].misses == {}
    lag = agent_core.agent_params(sc, 2).lag
    for j in range(2, sc.n_uavs + 1):  # no follower flew on older data than its pattern's
        assert p.results[f"agent/{j}"].max_age_ticks == lag, j


# ---------------------------------------------------------------------------------------------
# A silent or dead agent


NO_COMMAND = (0.0, np.zeros(3))  # (f_t_dot, omega_B)


def _stand_in(hub: InMemoryHub, j: int, answer: Callable, leave_at: int | None = None):
    """A thread in agent j's place, holding its token: on its UAV's state of tick k it sends the
    command ``answer(k, token)`` (f_t_dot, omega_B), or none if None; with leave_at it closes
    its bus (withdrawing the token) at that tick. Returns (thread, bus); closing the bus ends
    the thread."""
    bus = hub.bus(f"zombie/{j}")
    sub = bus.subscribe(keys.uav_state(RUN, j))
    pub = bus.publisher(keys.uav_cmd(RUN, j))
    token = bus.liveliness_token(keys.alive(RUN, keys.agent_role(j)))

    def body() -> None:
        with bus:
            while (s := sub.recv(timeout=10.0)) is not None:
                k = wire.decode(s.payload, wire.UavStateMsg).tick
                cmd = answer(k, token)
                if cmd is not None:
                    msg = wire.UavCmdMsg(j=j, tick=k, f_t_dot=cmd[0], omega_B=cmd[1])
                    pub.put(wire.encode(msg))
                if leave_at is not None and k >= leave_at:
                    return

    thread = threading.Thread(target=body, daemon=True)
    thread.start()
    return thread, bus


def _zombie(hub: InMemoryHub, j: int, answer_until: int, leave_at: int | None, cmd):
    """In agent j's place: answers with ``cmd`` for ticks < answer_until, then stays silent."""
    return _stand_in(hub, j, lambda k, _token: cmd if k < answer_until else None, leave_at)


def _run_with_a_silent_agent(sc: Scenario, answer_until: int, deadline_s: float, cmd):
    """The platoon with agent N replaced by a zombie that answers until ``answer_until`` and
    then stays silent, alive; returns (platoon, the run's events as EventMsg)."""
    n = sc.n_uavs
    hub = InMemoryHub()
    zombie, zombie_bus = _zombie(hub, n, answer_until=answer_until, leave_at=None, cmd=cmd)
    events = hub.bus("events").subscribe(keys.everything(RUN))  # events, the world's end
    world = WorldConfig(scenario=sc, run=RUN, deadline_s=deadline_s, start_timeout_s=10)
    try:
        p = run_platoon(sc, hub=hub, agents=list(range(1, n)), world=world)
    finally:
        zombie_bus.close()
        zombie.join(2.0)
    ev_keys = (keys.events(RUN), world_ended_key(RUN))
    return p, [wire.decode(s.payload, wire.EventMsg) for s in events.drain() if s.key in ev_keys]


def test_a_silent_agent_is_held_counted_and_the_world_finishes():
    sc = scenario(duration=0.3)
    n = sc.n_uavs
    cmd = (0.5, np.array([0.0, 0.0, 0.01]))
    # The deadline must cover one whole chain of live agents, all threads of this one process
    # sharing the GIL: 40 ms was missed at tick 0 on a loaded CI machine by the live agents too.
    # 0.2 s leaves them room; the zombie goes silent late so that the waits stay short.
    answer_until = 24
    p, events = _run_with_a_silent_agent(sc, answer_until, 0.2, cmd)
    result = p.results["world"]
    n_missed = sc.n_ticks + 1 - answer_until
    assert result.completed and result.misses == {n: n_missed}
    kinds = [m.kind for m in events]
    assert kinds.count("deadline-miss") == n_missed and kinds[-1] == "end"
    # UAV n flew the zombie's last command, held: f_t grows by dt f_t_dot every tick
    seen = decode_run(p.observed.drain())
    states = [seen[(keys.UAV_STATE, n, k)][0] for k in range(sc.n_ticks + 1)]
    f_t = states[0].f_t
    for m in states:
        assert m.f_t == f_t
        f_t = f_t + sc.dt * cmd[0]
    # the others were not disturbed
    ref = reference(sc)
    for j in range(1, n):
        assert max(deviation(seen[(keys.VNF, j, k)][0], ref) for k in range(sc.n_ticks + 1)) <= TOL


@pytest.mark.slow
def test_a_live_agent_that_keeps_missing_is_reported_as_overload():
    """An agent that is alive but never answers in time (as on a machine too slow for the pace)
    makes 1 in 5 commands late: past 10 % over 100 ticks the world warns, once, with the way
    out. A platoon that keeps up never warns (test_the_platoon_reproduces_the_simulation)."""
    sc = scenario(duration=1.2)
    p, events = _run_with_a_silent_agent(sc, 0, 0.01, NO_COMMAND)
    result = p.results["world"]
    assert result.completed and result.overloaded and result.misses[sc.n_uavs] == sc.n_ticks + 1
    overload = [m for m in events if m.kind == "overload"]
    assert len(overload) == 1 and "--deadline-ms" in overload[0].detail
    assert overload[0].tick >= world_core.OVERLOAD_WINDOW_TICKS - 1


def test_the_late_window_counts_only_a_full_window():
    w = world_core.LateWindow()
    for _ in range(world_core.OVERLOAD_WINDOW_TICKS - 1):
        w = w.add(late=5, live=5)
    assert not w.overloaded  # every command late, but the window is not full yet
    assert w.add(late=5, live=5).overloaded
    w = world_core.LateWindow()
    for k in range(2 * world_core.OVERLOAD_WINDOW_TICKS):
        w = w.add(late=1 if k % 10 == 5 else 0, live=1)  # exactly 10 %: not over
    assert len(w.late) == world_core.OVERLOAD_WINDOW_TICKS and not w.overloaded
    assert w.add(late=1, live=1).overloaded  # 11 of 100


def test_a_paced_world_gives_the_start_its_time():
    """Tick 0 is the platoon's start (WorldConfig.start_deadline): at a paced run an agent that
    answers it 300 ms late, far past the paced deadline, costs no miss, and the world's clock
    starts from there (tick 1 comes after that answer, the later ticks at the pace, not in a
    burst to catch up)."""
    sc = scenario(n=1, duration=0.1)
    hub = InMemoryHub()
    arrived: list[float] = []

    def answer(k: int, _token) -> tuple:
        arrived.append(time.monotonic())
        if k == 0:
            time.sleep(0.3)  # the scenario: a slow start, late with its first command
        return NO_COMMAND

    thread, _ = _stand_in(hub, 1, answer, leave_at=sc.n_ticks)
    world = WorldConfig(scenario=sc, run=RUN, pace=0.5, start_timeout_s=10, hard_deadline=True)
    assert world.deadline == pytest.approx(0.02) and world.start_deadline == 2.0
    elastic = WorldConfig(scenario=sc, run=RUN, pace=0.5)
    assert elastic.deadline == math.inf and elastic.stall == 1.0 and elastic.start_stall == 2.0
    p = run_platoon(sc, hub=hub, agents=[], world=world)
    thread.join(2.0)
    result = p.results["world"]
    assert result.completed and result.misses == {}, result.misses
    assert len(arrived) == sc.n_ticks + 1
    assert arrived[1] - arrived[0] >= 0.3
    # ticks 1..n at the pace (20 ms apart) from the slow answer, not all at once after it: the
    # last is released no sooner than n periods after that answer, so a late delivery of tick 1
    # (a loaded machine) cannot make it look early
    assert arrived[-1] - (arrived[0] + 0.3) >= 0.9 * sc.n_ticks * sc.dt / 0.5


def test_a_dead_agent_is_not_waited_for():
    """An agent whose token is gone costs no deadline: with a deadline of an hour, the world's
    31 ticks end (run_platoon's join bounds a hang) with the gone agent's commands held."""
    sc = scenario(duration=0.3)
    n = sc.n_uavs
    hub = InMemoryHub()
    zombie, _ = _zombie(hub, n, answer_until=5, leave_at=5, cmd=NO_COMMAND)
    world = WorldConfig(scenario=sc, run=RUN, deadline_s=3600.0, start_timeout_s=10)
    p = run_platoon(sc, hub=hub, agents=list(range(1, n)), world=world)
    result = p.results["world"]
    assert result.completed and result.misses == {n: sc.n_ticks + 1 - 5}
    zombie.join(2.0)


def test_a_command_that_comes_after_its_agents_token_is_taken():
    """The withdrawal of a token can overtake the agent's last data (it is a declaration): an
    agent that answers the last tick and leaves at once must not be counted as a miss. Here
    its token goes first and its command 10 ms later; the world waits for it (world/main.py,
    LEFT_GRACE_S) and takes it."""
    sc = scenario(duration=0.1)
    n, last = sc.n_uavs, sc.n_ticks
    hub = InMemoryHub()

    def answer(k: int, token) -> tuple:
        if k == last:
            token.undeclare()  # gone first ...
            time.sleep(0.01)  # (the scenario: the withdrawal overtakes the command)
        return NO_COMMAND  # ... its last command after

    zombie, _ = _stand_in(hub, n, answer, leave_at=last)
    world = WorldConfig(scenario=sc, run=RUN, deadline_s=5.0, start_timeout_s=10)
    p = run_platoon(sc, hub=hub, agents=list(range(1, n)), world=world)
    zombie.join(2.0)
    assert p.results["world"].completed and p.results["world"].misses == {}


def test_the_world_gives_up_without_its_agents():
    sc = scenario(duration=0.1)
    world = WorldConfig(scenario=sc, run=RUN, start_timeout_s=0.3)
    with start_platoon(sc, agents=[1, 2], world=world) as p:
        result = p.join("world", 5.0)
    assert not result.started and not result.completed and result.ticks == 0


# ---------------------------------------------------------------------------------------------
# Rejoin


@pytest.mark.slow
@pytest.mark.parametrize("pattern", ["chain", "previous-tick+predictor"])
def test_a_crashed_agent_rejoins_without_upsetting_the_platoon(pattern):
    sc = scenario(*PATTERNS[pattern], duration=2.0)
    hub = InMemoryHub()
    cache = LastValueCache(hub.bus("cache"), keys.everything(RUN))
    watch = hub.bus("watch").subscribe(keys.uav_state(RUN, 3))
    vnf3 = hub.bus("watch-vnf").subscribe(keys.vnf(RUN, 3))
    # a quarter of real-time pace: the outage lasts a tick per 40 ms of restart, however slow
    # the machine (at pace max the world would race through it: agents 4 and 5 fly on the
    # VnfMsgs agent 3 ran ahead, agent/main.py "Run-ahead", and UAV 3 flies its held command)
    world = WorldConfig(scenario=sc, run=RUN, pace=0.25, deadline_s=0.1, start_timeout_s=10)
    with closing(cache), start_platoon(sc, world=world, hub=hub) as p:
        while True:  # crash agent 3 once the world is at tick 60
            s = watch.recv(timeout=10.0)
            assert s is not None
            if wire.decode(s.payload, wire.UavStateMsg).tick >= 60:
                break
        p.stops["agent/3"].set()
        p.join("agent/3", 2.0)
        crashed_at = p.results["agent/3"].ticks - 1
        published = max(wire.decode_many(s.payload, wire.VnfMsg)[-1].tick for s in vnf3.drain())
        time.sleep(0.02)  # the outage: agent 3 is down a moment before its restart
        cfg = AgentConfig(scenario=sc, run=RUN, j=3, rejoin=True)
        p.start("agent/3+", agent_main, cfg)
        p.join("world", 30.0)
        for name in list(p.threads):
            p.join(name, 5.0)
    again = p.results["agent/3+"]
    assert again.completed and again.first_tick > crashed_at
    assert again.rejoined.startswith("continued from its VnfMsg of tick")
    assert p.results["world"].completed
    # the platoon stays near the undisturbed simulation, VNFs and UAVs alike
    ref = reference(sc)
    seen = decode_run(p.observed.drain())
    worst = {}
    for (kind, _j, _k), msgs in seen.items():
        for m in msgs:
            if kind != keys.UAV_CMD:
                dev = _position_deviation(m, ref)
                worst[kind] = max(worst.get(kind, 0.0), dev)
    assert worst[keys.VNF] < 0.05 and worst[keys.UAV_STATE] < 0.05, worst
    # ... and where agent 3 had run its VNF ahead past the rejoin tick (agent/main.py,
    # "Run-ahead": in chain up to the leader's lookahead, 56 ticks, usually more than this
    # outage) seamlessly: the cache holds its VnfMsg of the very rejoin tick, and its followers
    # had its VnfMsgs for the whole outage: nobody skipped a tick or refused a message
    gap = again.first_tick - published  # ticks of agent 3's VNF that never went out, plus 1
    if gap <= 0:
        assert again.rejoined.endswith("(0 ticks old)"), again.rejoined
    else:  # it had not: it continued from its newest one
        assert again.rejoined.endswith(f"({gap} ticks old)"), (again.rejoined, published)
    # its follower flew the ticks it never published on the newest VnfMsg it held, older than
    # the pattern's lag; nobody refused a message
    lag = agent_core.agent_params(sc, 4).lag
    ages = {j: p.results[f"agent/{j}"].max_age_ticks for j in (4, 5)}
    assert (ages[4] > lag) == (gap > 1), (ages, gap)
    for j in (4, 5):
        assert p.results[f"agent/{j}"].refused == {}


def _position_deviation(msg, ref: Reference) -> float:
    st = ref.states[msg.tick]
    p = st.vnf.p if isinstance(msg, wire.VnfMsg) else st.uav.p
    return float(np.linalg.norm(np.asarray(msg.p) - p[msg.j - 1]))


# ---------------------------------------------------------------------------------------------
# Stopping


def test_every_role_stops_mid_flight_when_asked():
    """Stop set mid-flight (a 60 s run at real-time pace): every role returns its result, and
    the world says it did not complete. (How fast they stop is bench/ material; the join's
    bound is a bound on a hang.)"""
    sc = scenario(duration=60.0)
    world = WorldConfig(scenario=sc, run=RUN, pace=1.0, start_timeout_s=10)
    with start_platoon(sc, world=world) as p:
        wait_until(
            lambda: any(s.key.endswith("/vnf/5") for s in p.observed.drain()),
            10.0,
            "the last agent's first VnfMsg",
        )
        for stop in p.stops.values():
            stop.set()
        for name in p.threads:
            p.join(name, 10.0)
        assert not p.results["world"].completed


# ---------------------------------------------------------------------------------------------
# The cores


def _vnf_msg(j: int, tick: int) -> wire.VnfMsg:
    return wire.VnfMsg(
        j=j,
        tick=tick,
        t=0.01 * tick,
        p=np.zeros(3),
        R=np.eye(3),
        s=15.0,
        s_dot=0.0,
        w=np.zeros(3),
        w_dot=np.zeros(3),
        s_ddot=0.0,
        u_LI=0.0,
        theta=0.0,
    )


def test_the_inbox_serves_the_tick_the_pattern_needs():
    sc = scenario(PT, "information.link_delay_ticks=1")
    params = agent_core.agent_params(sc, 3)
    assert params.lag == 2 and params.l.shape == (1, 3)
    assert [agent_core.needed_tick(params, k) for k in range(5)] == [0, 0, 0, 1, 2]
    head = agent_core.agent_params(sc, 1)
    assert agent_core.needed_tick(head, 7) == 7
    st = agent_core.initial_agent_state_of(sc, 3)
    st = agent_core.AgentState(tick=5, vnf=st.vnf, s_ref=None, inbox=(), rates=None)
    assert agent_core.held_input(st, params) is None
    for k in (1, 3, 4, 5):
        st, dropped = agent_core.buffer_input(st, _vnf_msg(2, k))
        assert dropped == 0
    assert agent_core.held_input(st, params).tick == 3  # exactly k - lag
    gap = replace(st, inbox=(_vnf_msg(2, 1), _vnf_msg(2, 8)))  # ticks 2..7 never delivered
    assert agent_core.held_input(gap, params).tick == 1  # what the link holds, of any age
    later = agent_core.advance(gap, agent_core.held_vnf_update(gap, _vnf_msg(2, 1), params,
                                                             safe=False), params)  # fmt: skip
    assert [m.tick for m in later.inbox] == [1, 8]  # the held one stays until a newer is used
    with pytest.raises(ValueError):
        agent_core.agent_params(sc, sc.n_uavs + 1)


def test_the_inbox_is_bounded():
    sc = scenario()
    st = agent_core.initial_agent_state_of(sc, 2)
    for k in range(agent_core.INBOX_CAPACITY):
        st, dropped = agent_core.buffer_input(st, _vnf_msg(1, k))
    st, dropped = agent_core.buffer_input(st, _vnf_msg(1, agent_core.INBOX_CAPACITY))
    assert dropped == 1 and st.inbox[0].tick == 1 and len(st.inbox) == agent_core.INBOX_CAPACITY


def test_a_vnf_placed_on_its_uav_has_no_tracking_error():
    c, s = np.cos(0.4), np.sin(0.4)
    R_B = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])  # pitched up
    p_B, v, z = np.array([1.0, 2.0, -50.0]), np.array([14.0, 2.0, -1.0]), np.zeros(3)
    meas = wire.UavStateMsg(
        j=2, tick=9, t=0.09, p=p_B, R=R_B, p_dot=v, p_ddot=z, f_t=2.0, v_w=z, v_w_dot=z
    )
    x = agent_core.vnf_from_measurement(meas)
    R = x.R[0]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(R[:, 0] * x.s[0], v, atol=1e-12)  # e_dot = 0, constraint (2)
    np.testing.assert_array_equal(x.p[0], meas.p)
    params = agent_core.agent_params(scenario(), 2)
    st, how = agent_core.rejoin_state(params, meas, None, 100)
    assert st.tick == 9 and how.startswith("placed on its UAV")
    old = _vnf_msg(2, 3)
    st, how = agent_core.rejoin_state(params, meas, old, 100)
    assert how.startswith("continued") and st.vnf.p[0, 0] == pytest.approx(6 * 0.01 * 15.0)
    st, how = agent_core.rejoin_state(params, meas, old, 5)  # too old
    assert how.startswith("placed on its UAV")


def test_the_world_holds_missing_commands():
    hold = zero_hold(3)
    c1 = wire.UavCmdMsg(j=1, tick=0, f_t_dot=1.0, omega_B=np.array([0.1, 0.2, 0.3]))
    c3 = wire.UavCmdMsg(j=3, tick=0, f_t_dot=3.0, omega_B=np.array([0.3, 0.2, 0.1]))
    cmd, missed, hold = assemble_commands(hold, {1: c1, 3: c3})
    assert missed == (2,) and cmd.f_t_dot.tolist() == [1.0, 0.0, 3.0]
    cmd, missed, hold = assemble_commands(hold, {2: c3})
    assert missed == (1, 3) and cmd.f_t_dot.tolist() == [1.0, 3.0, 3.0]
    np.testing.assert_array_equal(cmd.omega_B[0], c1.omega_B)
    assert isinstance(hold, CommandHold)


def test_parse_pace():
    assert parse_pace("max") is None and parse_pace("realtime") == 1.0 and parse_pace("2.5x") == 2.5
    for bad in ("0x", "-1x", "fast", "x", "infx", "nanx", "2"):
        with pytest.raises(ValueError):
            parse_pace(bad)


def test_last_value_cache_answers_gets():
    """A get is answered with the last ``depth`` payloads of every matching key, oldest first."""
    hub = InMemoryHub()
    a, b = hub.bus("a"), hub.bus("b")
    cache = LastValueCache(a, keys.everything(RUN), exclude=[keys.all_uav_states(RUN)], depth=2)
    pub = b.publisher(keys.vnf(RUN, 2))
    b.publisher(keys.uav_state(RUN, 2)).put(b"s")  # excluded; the cache sees it before the VNFs
    for i in range(3):
        pub.put(bytes([i]))
    wait_until(lambda: cache.latest(keys.vnf(RUN, 2)) == bytes([2]), 2.0, "the cache's VNFs")
    last_two = [Sample(keys.vnf(RUN, 2), bytes([1])), Sample(keys.vnf(RUN, 2), bytes([2]))]
    assert b.get(keys.vnf(RUN, 2)) == last_two
    assert b.get(keys.all_vnfs(RUN)) == last_two
    assert b.get(keys.vnf(RUN, 3)) == [] and b.get(keys.uav_state(RUN, 2)) == []
    cache.close()
    assert b.get(keys.vnf(RUN, 2)) == []
    with pytest.raises(ValueError, match="depth"):
        LastValueCache(a, keys.everything(RUN), depth=0)


# ---------------------------------------------------------------------------------------------
# Command lines


CLI_BASE = ["--scenario", "paper", "--run", "r", "--connect", "tcp/127.0.0.1:1"]


@pytest.mark.parametrize("cli", [world_cli, leader_cli, agent_cli])
def test_help_and_bad_arguments(cli, capsys):
    with pytest.raises(SystemExit) as info:
        cli(["--help"])
    assert info.value.code == 0
    out = capsys.readouterr().out
    assert "--scenario" in out and "--connect" in out and "--run" in out
    base = CLI_BASE + (["--id", "2"] if cli is agent_cli else [])
    for bad in (
        [],  # required arguments missing
        [*base, "--set", "n_uavs=0"],  # a bad scenario
        [*base[:3], "r/*", *base[4:]],  # a run id that would widen a key
        [*base, "--log-level", "LOUD"],
    ):
        with pytest.raises(SystemExit) as info:
            cli(bad)
        assert info.value.code == 2, bad
    capsys.readouterr()


def test_cli_specific_bad_arguments(capsys):
    for cli, extra in (
        (agent_cli, ["--id", "26"]),
        (agent_cli, ["--id", "0"]),
        (world_cli, ["--pace", "slow"]),
        (world_cli, ["--deadline-ms", "-5"]),
        (leader_cli, ["--lookahead", "-1"]),
        (leader_cli, ["--lookahead", "many"]),
        (leader_cli, ["--block", "0"]),
        (leader_cli, ["--pace", "slow"]),
        (leader_cli, ["--lookahead", "4", "--block", "6"]),
    ):
        with pytest.raises(SystemExit) as info:
            cli([*CLI_BASE, *extra])
        assert info.value.code == 2, extra
    capsys.readouterr()


@contextmanager
def _leader(cfg: LeaderConfig):
    """The leader in a thread on a hub, once it is ready: yields the subscription to its
    commands and the world's tick publisher; stopped on exit."""
    hub = InMemoryHub()
    cmds = hub.bus("agent").subscribe(keys.leader_cmd(RUN))
    ticks = hub.bus("world").publisher(world_tick_key(RUN))
    stop, ready = threading.Event(), threading.Event()
    t = threading.Thread(target=leader_main, args=(cfg, hub.bus("leader")),
                         kwargs={"ready": ready.set, "stop": stop})  # fmt: skip
    t.start()
    assert ready.wait(5.0)
    try:
        yield cmds, ticks
    finally:
        stop.set()
        t.join(5.0)


def test_a_scripted_leader_publishes_its_lookahead_once():
    """On TickMsg(k) every command up to k + lookahead that is not out yet, each once, each
    the operator's command of its tick; a negative lookahead is refused."""
    sc = scenario()
    with _leader(LeaderConfig(scenario=sc, run=RUN, lookahead=7, block=1)) as (cmds, ticks):
        for k in (0, 1, 2, 5):
            ticks.put(wire.encode(wire.TickMsg(tick=k, t=k * sc.dt)))
        seen = []
        deadline = time.monotonic() + 5.0
        while len(seen) < 13 and time.monotonic() < deadline:
            s = cmds.recv(timeout=0.1)
            if s is not None:
                seen.append(wire.decode(s.payload, wire.LeaderCmdMsg))
    assert [m.tick for m in seen] == list(range(13))  # 0..7, then 8, 9, then 10..12
    op = operator_from_config(sc.operator)
    for m in seen:
        want = leader_message(op, m.tick, sc.dt)
        assert np.array_equal(m.u, want.u) and np.array_equal(m.u_dot, want.u_dot)
    with pytest.raises(ValueError, match="lookahead"):
        LeaderConfig(scenario=sc, run=RUN, lookahead=-1)


def test_a_scripted_leader_publishes_in_blocks():
    """With lookahead 12 and blocks of 8 (the default block at pace max), announced ticks 0..20
    one by one get the commands 0..12 at tick 0, 13..20 at tick 8 (4 out ahead) and 21..28 at
    tick 16: every command once, in order; the block must be 1 to lookahead + 1. The default
    lookahead is 56 ticks at pace max, 12 at a paced run."""
    sc = scenario()
    default = LeaderConfig(scenario=sc, run=RUN)
    assert (default.lookahead_ticks, default.block_ticks) == (DEFAULT_LOOKAHEAD_TICKS, 8) == (56, 8)
    paced = LeaderConfig(scenario=sc, run=RUN, pace=1.0)
    assert (paced.lookahead_ticks, paced.block_ticks) == (PACED_LOOKAHEAD_TICKS, 1) == (12, 1)
    cfg = LeaderConfig(scenario=sc, run=RUN, lookahead=12)
    assert (cfg.lookahead_ticks, cfg.block_ticks) == (12, 8)
    with _leader(cfg) as (cmds, ticks):
        after = {}  # announced tick -> the newest command out once the leader has read it
        for k in range(21):
            ticks.put(wire.encode(wire.TickMsg(tick=k, t=k * sc.dt)))
            seen = []
            while (s := cmds.recv(timeout=0.3 if k in (0, 8, 16) else 0.05)) is not None:
                seen.append(wire.decode(s.payload, wire.LeaderCmdMsg).tick)
                if k in (0, 8, 16) and seen[-1] == {0: 12, 8: 20, 16: 28}[k]:
                    break
            if seen:
                after[k] = seen
    assert after == {0: list(range(13)), 8: list(range(13, 21)), 16: list(range(21, 29))}
    assert LeaderConfig(scenario=sc, run=RUN, lookahead=0).block_ticks == 1
    assert LeaderConfig(scenario=sc, run=RUN, pace=1.0).block_ticks == 1  # paced: no blocks
    assert LeaderConfig(scenario=sc, run=RUN, pace=1.0, block=4).block_ticks == 4
    for bad in (0, 14):
        with pytest.raises(ValueError, match="block"):
            LeaderConfig(scenario=sc, run=RUN, lookahead=12, block=bad)
    with pytest.raises(ValueError, match="block"):
        LeaderConfig(scenario=sc, run=RUN, pace=1.0, block=14)  # the paced lookahead, 12


def test_tick_message_round_trip_and_refusals():
    msg = wire.TickMsg(tick=42, t=0.42)
    back = wire.decode(wire.encode(msg), wire.TickMsg)
    assert wire.messages_equal(back, msg)
    with pytest.raises(wire.EncodeError):
        wire.encode(wire.TickMsg(tick=-1, t=0.0))
    with pytest.raises(wire.DecodeError) as info:
        wire.decode(wire.encode(msg), wire.LeaderCmdMsg)
    assert info.value.reason == "unexpected-type"
    assert world_tick_key("r1") == "platoon/r1/world/tick"
    with pytest.raises(ValueError):
        world_tick_key("r/*")


def test_an_end_request_while_the_world_waits_ends_the_run_with_no_miss():
    """The operator quits after answering tick k - 1 while the world waits for tick k, which
    agent 1 cannot answer without the leader: the end request ends the run at tick k, and
    nobody has missed or stalled. Here agent N, alive, stops answering at tick 20 and the stall
    bound is 30 s: the end request, sent once the world has published tick 20, ends the run."""
    sc = scenario(duration=1.0)
    n = sc.n_uavs
    hub = InMemoryHub()
    zombie, zombie_bus = _zombie(hub, n, answer_until=20, leave_at=None, cmd=NO_COMMAND)
    ender = hub.bus("leader-ends")
    states = ender.subscribe(keys.uav_state(RUN, n))
    end = ender.publisher(world_end_key(RUN))
    world = WorldConfig(scenario=sc, run=RUN, stall_s=30.0, start_timeout_s=10)
    p = start_platoon(sc, hub=hub, agents=list(range(1, n)), world=world)
    try:
        wait_until(lambda: any(wire.decode(s.payload, wire.UavStateMsg).tick == 20
                               for s in states.drain()), 10.0, "tick 20")  # fmt: skip
        end.put(wire.encode(wire.EventMsg(tick=19, t=0.19, source="leader", kind=END_REQUEST,
                                          detail="quit by the operator at t=0.19 s")))  # fmt: skip
        result = p.join("world", 10.0)
    finally:
        p.stop_all()
        zombie_bus.close()
        zombie.join(2.0)
    assert result.ended_by == "leader" and result.end_reason.startswith("quit by the operator")
    assert result.ticks == 21 and not result.completed  # 0..20 published, 0..19 flown
    assert result.misses == {} and result.stalled == {}


def test_every_wait_of_an_agent_ends_with_both_its_links_taken():
    """A full channel holds back every link of a Zenoh session (common/zenoh_bus.py,
    FIFO_CAPACITY), so whichever link agent j waits for, the wait ends with what the other one
    delivered taken too: waiting for its predecessor it takes the airframe's state, waiting for
    the airframe's state it takes the predecessor's message."""
    sc = scenario(n=3)
    hub = InMemoryHub()
    config = AgentConfig(scenario=sc, run=RUN, j=3)
    params = live_params(agent_core.agent_params(sc, 3))
    stop = threading.Event()
    loop = AgentLoop(config, params, open_ports(config, params, hub.bus("agent/3"), stop),
                     AgentResult(), stop)  # fmt: skip
    loop.state = agent_core.initial_agent_state_of(sc, 3)
    x = loop.state.vnf
    world, agent2 = hub.bus("world"), hub.bus("agent/2")
    state_pub, vnf_pub = world.publisher(keys.uav_state(RUN, 3)), agent2.publisher(keys.vnf(RUN, 2))
    rates = agent_core.VnfRates(w_dot=np.zeros((1, 3)), s_ddot=np.zeros(1),
                                u_LI_dot=np.zeros(1), theta_dot=np.zeros(1))  # fmt: skip

    def airframe(k: int) -> bytes:
        zero = np.zeros(3)
        msg = wire.UavStateMsg(j=3, tick=k, t=k * sc.dt, p=x.p[0], R=x.R[0],
                               p_dot=x.R[0][:, 0] * x.s[0], p_ddot=zero, f_t=0.0, v_w=zero,
                               v_w_dot=zero)  # fmt: skip
        return wire.encode(msg)

    state_pub.put(airframe(0))  # nothing pending: the agent waits for its predecessor
    loop.idle()
    assert [m.tick for m in loop.states] == [0] and ports_empty(loop)
    # tick 1's VNF layer has run, its local layer waits for the airframe's state
    loop.pending.append((replace(loop.current, tick=1), None))
    vnf_pub.put(wire.encode(agent_core.vnf_message(2, 0, sc.dt, x, rates)))
    loop.idle()
    assert [m.tick for m in loop.current.inbox] == [0] and ports_empty(loop)


def ports_empty(loop: AgentLoop) -> bool:
    """Both of the agent's subscriptions are empty (what they delivered has been taken)."""
    return all(inlet.sub.try_recv() is None for inlet in (loop.ports.pred, loop.ports.states))


def test_one_receive_takes_at_most_take_limit_samples_and_leaves_the_rest_queued():
    """A flood that arrives as fast as it is refused cannot keep a role in one receive: the
    agent's pump, the world's command intake and a faulty link's release each take at most
    TAKE_LIMIT samples and come back; what is left stays queued for the next call, and
    nothing is lost."""
    sc = scenario(n=3)
    hub = InMemoryHub()
    config = AgentConfig(scenario=sc, run=RUN, j=3)
    params = live_params(agent_core.agent_params(sc, 3))
    ports = open_ports(config, params, hub.bus("agent/3"), threading.Event())
    junk = hub.bus("agent/2").publisher(keys.vnf(RUN, 2))

    def flood(pub) -> None:
        for _ in range(TAKE_LIMIT + 10):
            pub.put(b"junk")

    flood(junk)
    assert ports.pred.pump(0, 0.0) == [] and ports.refusals.total == TAKE_LIMIT
    assert ports.pred.pump(0, 0.0) == [] and ports.refusals.total == TAKE_LIMIT + 10

    world_bus = hub.bus("world")
    commands = world_open_ports(WorldConfig(scenario=sc, run=RUN), world_bus).commands
    flood(hub.bus("agent/1").publisher(keys.uav_cmd(RUN, 1)))
    received: dict = {}
    commands.take(0, received, 0.0)
    assert commands.refusals.total == TAKE_LIMIT
    commands.take(0, received, 0.0)
    assert commands.refusals.total == TAKE_LIMIT + 10 and received == {}
    # a faulty link's physical intake too, at its release
    refusals = Refusals(source="agent/3", log=logging.getLogger("test"))
    links = FaultyBus(hub.bus("faulty"), faults=Faults(), run=RUN, dt=sc.dt, refusals=refusals)
    link = links.subscribe(keys.vnf(RUN, 2), fifo=True)
    flood(junk)
    link.release(0)
    assert refusals.total == TAKE_LIMIT
    link.release(1)
    assert refusals.total == TAKE_LIMIT + 10
