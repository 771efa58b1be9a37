"""The distributed runtime applies the same seeded link faults as the simulation: with a
faults file the roles subscribe through a faulty bus that runs every receiving link through its
transform (common.faulty_bus.FaultyBus), so a faulty platoon of threads on the in-memory bus,
and of real processes over real Zenoh, reproduces tools.simulation.run(..., faults=...) within
1e-9, with the same refusals; corrupted messages are really corrupted, refused by the CRC32
check and counted, and no role crashes; a dead predecessor or a dead leader never stalls a
follower, which holds, then flies safe flight. Also the command lines (``--faults``,
``platoon sim --faults``)."""

from __future__ import annotations

import json
import logging
import re
import time
from collections import Counter

import numpy as np
import pytest
from platoon.agent.__main__ import build_parser as agent_parser
from platoon.agent.main import AgentConfig
from platoon.agent.main import main as agent_main
from platoon.common import keys, wire
from platoon.common.bus import InMemoryHub, LastValueCache
from platoon.common.command_line import faults_from_args, resolve_faults_path, shipped_faults
from platoon.common.faulty_bus import FaultyBus, corrupt_payload, link_name
from platoon.common.refusals import Refusals
from platoon.common.router import free_port
from platoon.common.zenoh_bus import ZenohBus
from platoon.leader.main import LeaderConfig
from platoon.leader.main import main as leader_main
from platoon.model.faults import Faults, LinkFault, LinkReceiver, ReceiverPolicy, load_faults
from platoon.model.scenario import Scenario, ScenarioError, load_scenario
from platoon.model.tick import initial_state, make_context, step
from platoon.tools.cli import main as cli_main
from platoon.tools.simulation import run as sim_run
from platoon.world.__main__ import build_parser as world_parser
from platoon.world.main import WorldConfig
from platoon.world.main import main as world_main
from test_distributed import N, Proc, overrides_of
from test_roles import RUN, Platoon, Reference, decode_run, deviation, scenario
from waiting import wait_until

TOL = 1e-9
STALE = "information.pattern=previous-tick"
NO_DEADLINE_S = 30.0  # input deadline of the equivalence runs: never reached on a loaded host

# every fault kind on the VNF links, loss on one command link (the list)
VNF_FAULTS = (
    LinkFault(links="vnf/1", delay_ticks=1, jitter_ticks=2, loss=0.2),
    LinkFault(
        links="vnf/2",
        ge_good_to_bad=0.05,
        ge_bad_to_good=0.3,
        duplicate=0.2,
        freeze_from=0.6,
        freeze_until=1.0,
    ),
    LinkFault(links="vnf/3", reorder=0.3, corrupt=0.2),
    LinkFault(links="vnf/4", corrupt=0.1, loss=0.1, start=0.3, end=1.5),
    LinkFault(links="uav/2/cmd", loss=0.3),
)
# the other link kinds: the leader's command, the measurements, the commands
OTHER_FAULTS = (
    LinkFault(links="leader/cmd", loss=0.3, delay_ticks=1, corrupt=0.1),
    LinkFault(links="uav/*/state", loss=0.1, corrupt=0.05, duplicate=0.1),
    LinkFault(links="uav/4/cmd", corrupt=0.2, reorder=0.2, duplicate=0.1),
)


# ---------------------------------------------------------------------------------------------
# The reference and the comparison


def faulty_reference(sc: Scenario, faults: Faults) -> tuple[Reference, object]:
    """model.tick.step with the faults at every tick; and the fault counters over every
    tick, the last (measured only) included, as the roles count them."""
    ctx = make_context(sc, faults)
    st = initial_state(sc, ctx)
    states, outputs = [], []
    for _ in range(sc.n_ticks + 1):
        nxt, out = step(st, ctx)
        states.append(st)
        outputs.append(out)
        st = nxt
    return Reference(states, outputs), st.counters


def own_command_ticks(sc: Scenario, faults: Faults, j: int) -> set[int]:
    """The ticks at which the world applies agent j's command of that same tick (the command
    link delivered it on time): there the simulation's recorded command is the agent's own."""
    name = f"uav/{j}/cmd"
    rules = faults.for_link(name)
    if not rules:
        return set(range(sc.n_ticks + 1))
    rx = LinkReceiver(link=name, rules=rules, seed=faults.seed, base_delay=0)
    out = set()
    for k in range(sc.n_ticks + 1):
        rx, _, _ = rx.send(k, sc.dt).release(k)
        if rx.holding == k:
            out.add(k)
    return out


def assert_reproduces_faulty(sc: Scenario, faults: Faults, samples, ref: Reference) -> float:
    """Every VnfMsg and UavStateMsg of every UAV at every tick seen exactly once and within TOL
    of the faulty simulation, and so is every UavCmdMsg the world applied on time."""
    seen = decode_run(samples)
    want = {
        (kind, j, k)
        for kind in (keys.VNF, keys.UAV_STATE, keys.UAV_CMD)
        for j in range(1, sc.n_uavs + 1)
        for k in range(sc.n_ticks + 1)
    }
    assert set(seen) == want, (sorted(want - set(seen))[:5], sorted(set(seen) - want)[:5])
    assert all(len(v) == 1 for v in seen.values())
    on_time = {j: own_command_ticks(sc, faults, j) for j in range(1, sc.n_uavs + 1)}
    worst = 0.0
    for (kind, j, k), (msg,) in seen.items():
        if kind == keys.UAV_CMD and k not in on_time[j]:
            continue
        worst = max(worst, deviation(msg, ref))
    assert worst <= TOL, worst
    return worst


def start_roles(
    p: Platoon,
    sc: Scenario,
    faults: Faults,
    input_deadline_s: float,
    deadline_s: float | None,
    stall_s: float | None = None,
) -> None:
    """The agents, the leader and the world as threads of p, with the faults and deadlines
    (``stall_s``: the elastic world's bound on a silent agent, WorldConfig.stall_s)."""
    for j in range(1, sc.n_uavs + 1):
        cfg = AgentConfig(
            scenario=sc, run=RUN, j=j, faults=faults, input_deadline_s=input_deadline_s
        )
        p.start(f"agent/{j}", agent_main, cfg)
    p.start("leader", leader_main, LeaderConfig(scenario=sc, run=RUN))
    world = WorldConfig(
        scenario=sc,
        run=RUN,
        start_timeout_s=10,
        faults=faults,
        deadline_s=deadline_s,
        stall_s=stall_s,
    )
    p.start("world", world_main, world)


def wait_for_vnf_tick(watch, tick: int) -> None:
    """Until the VnfMsgs on the subscription ``watch`` (batches) reach ``tick``."""
    while True:
        s = watch.recv(timeout=10.0)
        assert s is not None
        if wire.decode_many(s.payload, wire.VnfMsg)[-1].tick >= tick:
            return


def run_faulty(sc: Scenario, faults: Faults, *, hub: InMemoryHub | None = None):
    """Every role as a thread on one in-memory hub, with the faults; returns the platoon."""
    hub = hub or InMemoryHub()
    observer = hub.bus("observer")
    p = Platoon(hub=hub, observed=observer.subscribe(keys.everything(RUN)))
    # no bound a loaded host can reach: the world waits for every command (an agent thread
    # starved past the default 2 s stall would have its tick-0 command held)
    start_roles(p, sc, faults, NO_DEADLINE_S, None, stall_s=NO_DEADLINE_S)
    try:
        p.join("world", 60.0)
        for name in list(p.threads):
            p.join(name, 5.0)
    finally:
        p.stop_all()
    return p


def runtime_counters(p: Platoon, n: int) -> tuple[dict[str, int], int, int]:
    """(refusals by reason over every role, safe-flight ticks, oldest data) of a run."""
    refused: Counter[str] = Counter(p.results["world"].refused)
    for j in range(1, n + 1):
        refused.update(p.results[f"agent/{j}"].refused)
    agents = [p.results[f"agent/{j}"] for j in range(1, n + 1)]
    return (
        dict(refused),
        sum(a.safe_flight_ticks for a in agents),
        max(a.max_age_ticks for a in agents),
    )


# ---------------------------------------------------------------------------------------------
# Equivalence on the in-memory bus


@pytest.mark.parametrize("policy", ["hold", "propagate"])
def test_a_faulty_platoon_reproduces_the_faulty_simulation(policy):
    faults = Faults(
        seed=7, links=VNF_FAULTS, receiver=ReceiverPolicy(policy=policy, staleness_ticks=20)
    )
    sc = scenario(STALE, duration=2.0)
    ref, counters = faulty_reference(sc, faults)
    # the faults bite: refusals of every kind, a freeze long enough for safe flight
    assert {r for r, _ in counters.refused} == {"corrupt", "duplicate", "out-of-order"}
    assert counters.safe_flight_ticks > 0 and counters.max_age_ticks >= 40
    p = run_faulty(sc, faults)
    world = p.results["world"]
    assert world.completed and world.misses == {}
    for j in range(1, sc.n_uavs + 1):
        r = p.results[f"agent/{j}"]
        assert r.completed and r.input_timeouts == 0, (j, r)
    samples = p.observed.drain()
    assert_reproduces_faulty(sc, faults, samples, ref)
    refused, safe, age = runtime_counters(p, sc.n_uavs)
    assert refused == dict(counters.refused)
    assert (safe, age) == (counters.safe_flight_ticks, counters.max_age_ticks)
    # ... and the comparison can fail: another seed is another run
    other, _ = faulty_reference(sc, Faults(seed=8, links=VNF_FAULTS, receiver=faults.receiver))
    with pytest.raises(AssertionError):
        assert_reproduces_faulty(sc, faults, samples, other)


def test_faults_on_every_other_link_kind_reproduce_the_simulation_in_a_chain():
    """Leader command, measurements and commands; the chain pattern (VNF links ideal)."""
    faults = Faults(seed=11, links=OTHER_FAULTS)
    sc = scenario(duration=1.5)
    ref, counters = faulty_reference(sc, faults)
    p = run_faulty(sc, faults)
    assert p.results["world"].completed
    samples = p.observed.drain()
    assert_reproduces_faulty(sc, faults, samples, ref)
    refused, safe, _ = runtime_counters(p, sc.n_uavs)
    assert refused == dict(counters.refused) and sum(refused.values()) > 100
    assert refused.get("corrupt", 0) > 50 and p.results["world"].refused.get("corrupt", 0) > 0
    assert safe == 0
    # the lost leader commands really were held: agent 1 is not the fault-free agent 1
    ideal, _ = faulty_reference(sc, Faults())
    vnf1 = [m for m in decode_run(samples).items() if m[0][0] == keys.VNF and m[0][1] == 1]
    assert max(deviation(msgs[0], ideal) for _, msgs in vnf1) > 1e-6


def test_without_a_faults_file_the_agent_declares_what_it_did(tmp_path):
    """A faults file adds the events key to an agent's publications, nothing else."""
    sc = scenario(STALE, duration=0.05)
    p = run_faulty(sc, Faults(seed=1, links=(LinkFault(links="vnf/*", loss=0.5),)))
    for j in range(1, sc.n_uavs + 1):
        bus = p.buses[f"agent/{j}"]
        pred = keys.leader_cmd(RUN) if j == 1 else keys.vnf(RUN, j - 1)
        assert sorted(bus.declared_subscriptions) == sorted([keys.uav_state(RUN, j), pred])
        assert sorted(bus.declared_publications) == sorted(
            [keys.vnf(RUN, j), keys.uav_cmd(RUN, j), keys.events(RUN)]
        )


# ---------------------------------------------------------------------------------------------
# Corruption


def test_a_corrupted_payload_is_refused_by_decode_and_reproducible():
    data = wire.encode(_vnf(2, 5))
    reasons = Counter()
    for tick in range(500):
        bad = corrupt_payload(data, 3, "vnf/2", 5, tick)
        assert bad != data and len(bad) == len(data) and bad[0] == data[0]
        assert bad[1] == data[1] ^ 0xFF
        assert bad == corrupt_payload(data, 3, "vnf/2", 5, tick)  # seeded: the same again
        with pytest.raises(wire.DecodeError) as info:
            wire.decode(bad, wire.VnfMsg)
        reasons[info.value.reason] += 1
    assert reasons == {"corrupt": 500}
    assert corrupt_payload(data, 4, "vnf/2", 5, 0) != corrupt_payload(data, 3, "vnf/2", 5, 0)


def test_an_ideal_link_holds_what_the_transform_without_an_active_rule_holds():
    """The faulty bus's fast path for links no rule matches, over a stream with an outage."""

    def held_ticks(faults: Faults) -> list[int | None]:
        hub = InMemoryHub()
        refusals = Refusals(source="t", log=logging.getLogger("t"))
        bus = FaultyBus(hub.bus("rx"), faults=faults, run=RUN, dt=0.01, refusals=refusals,
                        vnf_delay=2)  # fmt: skip
        sub = bus.subscribe(keys.vnf(RUN, 2))
        pub = hub.bus("tx").publisher(keys.vnf(RUN, 2))
        out, held = [], None
        for k in range(100):
            if not 40 <= k < 60:  # the sender is gone for 20 ticks
                pub.put(wire.encode(_vnf(2, k)))
            sub.release(k)
            for sample in sub.drain():  # what is delivered at tick k; the newest is held
                held = wire.decode(sample.payload, wire.VnfMsg).tick
            out.append(held)
        assert refusals.total == 0
        return out

    ideal = held_ticks(Faults())
    assert ideal == held_ticks(Faults(links=(LinkFault(links="vnf/2", start=1e9),)))
    assert ideal[:42] == [0, 0] + list(range(40)) and ideal[45] == 39 and ideal[99] == 97


def _vnf(j: int, tick: int) -> wire.VnfMsg:
    return wire.VnfMsg(j=j, tick=tick, t=0.01 * tick, p=np.zeros(3), R=np.eye(3), s=15.0,
                       s_dot=0.0, w=np.zeros(3), w_dot=np.zeros(3), s_ddot=0.0, u_LI=0.0,
                       theta=0.0)  # fmt: skip


def test_corrupted_messages_are_refused_counted_published_and_nothing_crashes():
    """30 % corruption on every link the roles receive: every role finishes, every refusal is
    counted (as the simulation counts it) and published as an EventMsg."""
    faults = Faults(
        seed=5,
        links=(LinkFault(links="**", corrupt=0.3),),
        receiver=ReceiverPolicy(policy="propagate", staleness_ticks=50),
    )
    sc = scenario(STALE, duration=1.0)
    ref, counters = faulty_reference(sc, faults)
    hub = InMemoryHub()
    events = hub.bus("events").subscribe(keys.events(RUN))
    p = run_faulty(sc, faults, hub=hub)
    assert not p.errors
    assert p.results["world"].completed
    assert all(p.results[f"agent/{j}"].completed for j in range(1, sc.n_uavs + 1))
    assert_reproduces_faulty(sc, faults, p.observed.drain(), ref)
    refused, _, _ = runtime_counters(p, sc.n_uavs)
    n_corrupt = dict(counters.refused)["corrupt"]
    assert refused == dict(counters.refused) and n_corrupt > 0.25 * 3 * sc.n_uavs * sc.n_ticks
    published = Counter()
    for s in events.drain():
        e = wire.decode(s.payload, wire.EventMsg)
        if e.kind == "refused":
            reason = e.detail.split(": ")[1]
            published[reason] += 1
            if reason == "corrupt":  # decode saw the flipped bytes: the checksum refused them
                assert "flipped bytes: corrupt: CRC32" in e.detail, e.detail
    assert published == Counter(dict(counters.refused))


# ---------------------------------------------------------------------------------------------
# Dead neighbours


@pytest.mark.slow
def test_a_dead_predecessor_and_a_dead_leader_never_stall_the_platoon():
    """Agent 3 and the leader stop at tick 100: agent 4 and agent 1 wait one input deadline,
    then go on with what they hold, and fly safe flight past the staleness limit (level,
    constant speed); the world finishes; every transition is an event."""
    faults = Faults(receiver=ReceiverPolicy(policy="propagate", staleness_ticks=20))
    sc = scenario(STALE, duration=3.0)
    hub = InMemoryHub()
    events = hub.bus("events").subscribe(keys.events(RUN))
    watch = hub.bus("watch").subscribe(keys.vnf(RUN, 3))
    observer = hub.bus("observer")
    p = Platoon(hub=hub, observed=observer.subscribe(keys.everything(RUN)))
    start_roles(p, sc, faults, 0.2, 0.5)
    try:
        wait_for_vnf_tick(watch, 100)
        p.stops["agent/3"].set()
        p.stops["leader"].set()
        p.join("world", 60.0)
        for name in list(p.threads):
            p.join(name, 5.0)
    finally:
        p.stop_all()
    assert not p.errors
    assert p.results["world"].completed and 3 in p.results["world"].misses
    a1, a4 = p.results["agent/1"], p.results["agent/4"]
    assert a1.completed and a4.completed and p.results["agent/5"].completed
    # one deadline per outage, not one per tick: 200 ticks without inputs cost 0.2 s, not 40 s
    assert a1.input_timeouts == 1 and a4.input_timeouts == 1
    samples = p.observed.drain()
    last = {  # the last tick each dead sender published
        "agent/1": max(_ticks(samples, keys.leader_cmd(RUN), wire.LeaderCmdMsg)),
        "agent/4": max(_ticks(samples, keys.vnf(RUN, 3), wire.VnfMsg)),
    }
    staleness = faults.receiver.staleness_ticks
    for who, r in (("agent/1", a1), ("agent/4", a4)):
        # safe flight from the first tick the newest input is older than the limit, to the end
        assert r.safe_flight_ticks == sc.n_ticks - last[who] - staleness, (who, last)
    kinds = Counter()
    for s in events.drain():
        e = wire.decode(s.payload, wire.EventMsg)
        kinds[(e.source, e.kind)] += 1
    for who in ("agent/1", "agent/4"):
        assert kinds[(who, "input-timeout")] == 1 and kinds[(who, "safe-flight")] == 1
    # safe flight: the speed settles (s_dot damped at k1 + k2 = 11 1/s) and is then held, the
    # flight path levels (sin gamma = -R31 decays at 0.5 1/s)
    seen = decode_run(samples)
    for who, j in (("agent/1", 1), ("agent/4", 4)):
        start = last[who] + staleness + 1
        v = [seen[(keys.VNF, j, k)][0] for k in range(start, sc.n_ticks + 1)]
        speed = np.array([m.s for m in v[50:]])
        sin_gamma = np.abs([-m.R[2, 0] for m in v])
        assert np.ptp(speed) < 1e-3 and abs(v[-1].s_dot) < 1e-4, (np.ptp(speed), v[-1].s_dot)
        assert sin_gamma[-1] < 0.75 * sin_gamma[0] + 1e-6, (sin_gamma[0], sin_gamma[-1])


def test_a_crashed_agent_rejoins_a_faulty_platoon():
    """Agent 3 crashes at tick 60 and comes back with --rejoin, under loss on every VNF link:
    it continues its VNF, its follower holds meanwhile, and the platoon stays together."""
    faults = Faults(
        seed=4,
        links=(LinkFault(links="vnf/*", loss=0.1),),
        receiver=ReceiverPolicy(policy="propagate", staleness_ticks=50),
    )
    sc = scenario(STALE, duration=2.0)
    ref, _ = faulty_reference(sc, faults)
    hub = InMemoryHub()
    cache = LastValueCache(hub.bus("cache"), keys.everything(RUN))
    watch = hub.bus("watch").subscribe(keys.vnf(RUN, 3))
    p = Platoon(hub=hub, observed=hub.bus("observer").subscribe(keys.everything(RUN)))
    start_roles(p, sc, faults, 0.1, 0.1)
    try:
        wait_for_vnf_tick(watch, 60)
        p.stops["agent/3"].set()
        p.join("agent/3", 2.0)
        time.sleep(0.1)  # the outage: agent 3 is down a moment before its restart
        cfg = AgentConfig(
            scenario=sc, run=RUN, j=3, rejoin=True, faults=faults, input_deadline_s=0.1
        )
        p.start("agent/3+", agent_main, cfg)
        p.join("world", 30.0)
        for name in list(p.threads):
            p.join(name, 5.0)
    finally:
        p.stop_all()
        cache.close()
    again = p.results["agent/3+"]
    assert again.completed and again.rejoined.startswith("continued from its VnfMsg")
    assert p.results["world"].completed and p.results["agent/5"].completed
    worst = 0.0
    for (kind, j, k), msgs in decode_run(p.observed.drain()).items():
        if kind == keys.VNF:
            worst = max(worst, float(np.linalg.norm(msgs[-1].p - ref.states[k].vnf.p[j - 1])))
    print(f"\nrejoin under faults: {again.rejoined}; largest VNF deviation {worst:.3g} m")
    assert worst < 0.1, worst


def _ticks(samples, key: str, cls) -> list[int]:
    return [m.tick for s in samples if s.key == key for m in wire.decode_many(s.payload, cls)]


# ---------------------------------------------------------------------------------------------
# The command lines


def test_shipped_fault_files_load_and_resolve(tmp_path):
    names = shipped_faults()
    assert {"delay2-loss20", "kill-agent12"} <= set(names)
    for name in names:
        load_faults(resolve_faults_path(name))
    f = load_faults(resolve_faults_path("delay2-loss20"))
    assert f.for_link("vnf/7")[0].delay_ticks == 2 and f.for_link("vnf/7")[0].loss == 0.2
    k = load_faults(resolve_faults_path("kill-agent12"))
    assert k.processes[0].target == "agent/12" and k.processes[0].at == 30.0
    with pytest.raises(ScenarioError, match="unknown fault scenario"):
        resolve_faults_path("no-such-faults")
    assert resolve_faults_path(str(tmp_path / "x.toml")) == tmp_path / "x.toml"
    assert link_name("r1", keys.vnf("r1", 12)) == "vnf/12"


def test_agent_and_world_take_a_faults_option(tmp_path, capsys):
    base = ["--scenario", "paper", "--run", "r", "--connect", "tcp/127.0.0.1:1"]
    stale = ["--set", STALE]
    for build, extra in ((agent_parser, ["--id", "2"]), (world_parser, [])):
        parser = build()
        args = parser.parse_args([*base, *stale, *extra, "--faults", "delay2-loss20"])
        sc = load_scenario("paper", [STALE])
        assert faults_from_args(parser, args, sc).for_link("vnf/1")
        args = parser.parse_args([*base, *extra])
        assert faults_from_args(parser, args, load_scenario("paper")) is None
        for bad in ("no-such-faults", str(tmp_path / "missing.toml")):
            args = parser.parse_args([*base, *stale, *extra, "--faults", bad])
            with pytest.raises(SystemExit) as info:
                faults_from_args(parser, args, sc)
            assert info.value.code == 2
        # VNF-link faults on a zero-delay chain: refused as the simulation refuses them
        args = parser.parse_args([*base, *extra, "--faults", "delay2-loss20"])
        with pytest.raises(SystemExit):
            faults_from_args(parser, args, load_scenario("paper"))
    args = agent_parser().parse_args([*base, "--id", "2", "--pace", "realtime"])
    cfg = AgentConfig(scenario=load_scenario("paper"), run="r", j=2, pace=args.pace)
    assert cfg.input_deadline == pytest.approx(0.02)
    assert AgentConfig(scenario=cfg.scenario, run="r", j=2).input_deadline == 1.0
    with pytest.raises(SystemExit):
        agent_parser().parse_args([*base, "--id", "2", "--input-deadline-ms", "0"])
    capsys.readouterr()


def test_platoon_sim_with_faults_writes_them_into_the_run_folder(tmp_path, capsys):
    path = tmp_path / "f.toml"
    path.write_text('seed = 2\n[[link]]\nlinks = "vnf/*"\nloss = 0.3\nduplicate = 0.2\n')
    out = tmp_path / "run"
    argv = ["sim", "paper", "--set", "n_uavs=4", "--set", "duration=1", "--set", STALE]
    code = cli_main([*argv, "--faults", str(path), "--out", str(out), "-q", "--no-plots"])
    assert code == 0
    assert (out / "faults.toml").read_text() == path.read_text()
    m = json.loads((out / "metrics.json").read_text())
    sc = load_scenario("paper", ["n_uavs=4", "duration=1", STALE])
    counters = sim_run(sc, record=False, faults=load_faults(path)).final.counters
    assert m["faults"]["refused"] == dict(counters.refused)
    assert m["faults"]["refused"]["duplicate"] > 0
    assert m["faults"]["max_age_ticks"] == counters.max_age_ticks >= 2
    assert "faults:" in capsys.readouterr().out
    # a shipped name; without --faults there is no faults section and no faults.toml
    out2 = tmp_path / "run2"
    code = cli_main([*argv, "--faults", "delay2-loss20", "--out", str(out2), "-q", "--no-plots"])
    assert code == 0
    assert "max_age_ticks" in json.loads((out2 / "metrics.json").read_text())["faults"]
    out3 = tmp_path / "run3"
    assert cli_main([*argv, "--out", str(out3), "-q", "--no-plots"]) == 0
    assert "faults" not in json.loads((out3 / "metrics.json").read_text())
    assert not (out3 / "faults.toml").exists()
    assert cli_main(["sim", "paper", "--faults", "no-such", "-q"]) == 2
    capsys.readouterr()


# ---------------------------------------------------------------------------------------------
# Over real Zenoh


@pytest.mark.integration
def test_real_processes_with_loss_and_corruption_reproduce_the_simulation(tmp_path):
    """A router, the world, the leader and 4 agents as OS processes with a faults file: 20 %
    loss and 15 % corruption on every VNF link, previous-tick with hold. Every message equals
    the faulty simulation's within 1e-9; the agents refuse exactly the corrupt deliveries the
    simulation counts, and publish each as an event."""
    path = tmp_path / "faults.toml"
    path.write_text(
        'seed = 21\n[[link]]\nlinks = "vnf/*"\nloss = 0.2\ncorrupt = 0.15\n'
        '[receiver]\npolicy = "hold"\nstaleness_ticks = 100\n'
    )
    faults = load_faults(path)
    run = "faults-zenoh"
    overrides = overrides_of("previous-tick")
    sc = load_scenario("paper", overrides)
    ref, counters = faulty_reference(sc, faults)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    procs: list[Proc] = []
    try:
        procs.append(Proc("-m", "platoon.common.router", "--listen", endpoint))
        procs[0].wait_for("READY", time.monotonic() + 15)
        with ZenohBus(endpoint) as observer:
            sub = observer.subscribe(keys.everything(run))
            common = ["--scenario", "paper", "--run", run, "--connect", endpoint]
            for o in overrides:
                common += ["--set", o]
            common += ["--faults", str(path)]
            roles = [
                Proc("-m", "platoon.agent", *common, "--id", str(j), "--input-deadline-ms", "20000")
                for j in range(1, N + 1)
            ]
            roles.append(Proc("-m", "platoon.leader", *common[:-2]))
            world_args = ("--start-timeout", "30", "--deadline-ms", "20000")
            roles.append(Proc("-m", "platoon.world", *common, *world_args))
            procs += roles
            deadline = time.monotonic() + 90
            for p in roles:
                p.wait_for("READY", deadline)
            for p in roles:
                assert p.popen.wait(max(deadline - time.monotonic(), 0.1)) == 0, p.output()
            samples: list = []
            seen: set = set()

            def every_message_in() -> bool:  # the last ones may still be in flight
                new = sub.drain()
                samples.extend(new)
                seen.update(decode_run(new))
                return len(seen) == 3 * sc.n_uavs * (sc.n_ticks + 1)

            wait_until(every_message_in, 15.0, "every state, command and VNF of the run", 0.1)
    finally:
        for p in reversed(procs):
            p.kill()
    worst = assert_reproduces_faulty(sc, faults, samples, ref)
    sim_refused = dict(counters.refused)
    assert sim_refused["corrupt"] > 50
    logged: Counter[str] = Counter()
    for p in roles[:N]:
        m = re.search(r"refused (\{.*\})\s*$", [x for x in p.lines if "finished after" in x][0])
        logged.update(json.loads(m.group(1).replace("'", '"')))
    assert dict(logged) == sim_refused
    published = Counter()
    for s in samples:
        if s.key == keys.events(run):
            e = wire.decode(s.payload, wire.EventMsg)
            if e.kind == "refused":
                published[e.detail.split(": ")[1]] += 1
    assert published == Counter(sim_refused)
    rate = re.search(r"finished after \d+ ticks in ([\d.]+) s \((\d+) ticks/s", roles[-1].output())
    assert rate is not None, roles[-1].output()
    print(
        f"\nfaulty run over Zenoh: {sim_refused} refused, largest deviation {worst:.3g}, "
        f"{rate.group(2)} ticks/s"
    )
