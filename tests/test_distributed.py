"""The real thing: a router, the world, the leader and N = 4 agents as OS processes
(``python -m ...``) over real Zenoh, reproducing the in-process simulation within 1e-9 in both
information patterns, and stopping cleanly on SIGINT or SIGTERM. The test process only observes,
with a ZenohBus subscribed to ``platoon/<run>/**``. Every wait is bounded (a bound on a hang, not
a measurement) and every process is killed in a ``finally``."""

from __future__ import annotations

import contextlib
import os
import queue
import re
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from platoon.common import keys, wire
from platoon.common.bus import LastValueCache, Sample, Subscription
from platoon.common.router import free_port
from platoon.common.zenoh_bus import TX_NICE, ZenohBus
from platoon.model.scenario import Scenario, load_scenario
from test_roles import CLASSES, SEGMENT, assert_reproduces, decode_run, reference
from waiting import wait_until

pytestmark = pytest.mark.integration

N = 4


class Proc:
    """A ``python ARGS`` subprocess (its stdin a pipe if ``stdin``); a reader thread collects its
    merged stdout/stderr lines."""

    def __init__(self, *args: str, stdin: bool = False) -> None:
        self.args = args
        self.popen = subprocess.Popen(
            [sys.executable, *args],
            env=os.environ | {"PYTHONUNBUFFERED": "1"},
            stdin=subprocess.PIPE if stdin else subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        self.lines: list[str] = []
        self._q: queue.Queue[str] = queue.Queue()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.popen.stdout is not None
        for line in self.popen.stdout:
            self.lines.append(line.rstrip("\n"))
            self._q.put(line.rstrip("\n"))

    def wait_for(self, prefix: str, deadline: float) -> str:
        """The first new output line starting with prefix; fails at the deadline (monotonic)."""
        while time.monotonic() < deadline:
            try:
                line = self._q.get(timeout=0.05)
            except queue.Empty:
                if self.popen.poll() is not None and self._q.empty():
                    self._reader.join(0.5)
                    if self._q.empty():
                        break
                continue
            if line.startswith(prefix):
                return line
        pytest.fail(f"{self.args[:2]}: no {prefix!r} line; output:\n" + "\n".join(self.lines))

    def output(self) -> str:
        return "\n".join(self.lines)

    def kill(self) -> None:
        """Kill it if it still runs, reap it, close its pipes. Safe to call twice."""
        if self.popen.poll() is None:
            self.popen.kill()
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.popen.wait(5)
        if self.popen.stdin is not None:
            self.popen.stdin.close()
        self._reader.join(2.0)
        if self.popen.stdout is not None:
            self.popen.stdout.close()


def tx_nices(pid: int) -> set[int]:
    """The niceness of every Zenoh tx thread (``tx-<n>``) of a process."""
    out = set()
    for tid in os.listdir(f"/proc/{pid}/task"):
        with open(f"/proc/{pid}/task/{tid}/comm", encoding="utf-8") as f:
            if f.read().startswith("tx-"):
                out.add(os.getpriority(os.PRIO_PROCESS, int(tid)))
    return out


@pytest.fixture(scope="module")
def router():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = Proc("-m", "platoon.common.router", "--listen", endpoint)
    try:
        proc.wait_for("READY", time.monotonic() + 15)
        yield endpoint
    finally:
        if proc.popen.poll() is None:
            proc.popen.send_signal(signal.SIGINT)
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.popen.wait(5)
        proc.kill()


def start_roles(
    endpoint: str,
    run: str,
    overrides: list[str],
    pace: str = "max",
    world: tuple[str, ...] = (),
    leader: bool = True,
    leader_args: tuple[str, ...] = (),
) -> list[Proc]:
    """Agents 1..N, the leader (unless not ``leader``) and the world (last), with extra world
    and leader arguments; the leader is told the world's pace, as the supervisor does (it sets
    the leader's default lookahead and block)."""
    common = ["--scenario", "paper", "--run", run, "--connect", endpoint, "--log-level", "INFO"]
    for o in overrides:
        common += ["--set", o]
    procs = [Proc("-m", "platoon.agent", *common, "--id", str(j)) for j in range(1, N + 1)]
    if leader:
        procs.append(Proc("-m", "platoon.leader", *common, "--pace", pace, *leader_args))
    procs.append(
        Proc("-m", "platoon.world", *common, "--pace", pace, "--start-timeout", "30", *world)
    )
    return procs


def drain_run(sub: Subscription, sc: Scenario) -> list[Sample]:
    """What the observer received of a run, once the last tick's VnfMsg, UavStateMsg and
    UavCmdMsg of every UAV are in: each publisher's earlier messages came before its last."""
    samples: list[Sample] = []
    seen: set[tuple[str, int, int]] = set()
    last = {(kind, j, sc.n_ticks) for kind in CLASSES for j in range(1, sc.n_uavs + 1)}

    def complete() -> bool:
        new = sub.drain()
        samples.extend(new)
        seen.update(decode_run(new))
        return last <= seen

    wait_until(complete, 10.0, "the last tick's messages of every UAV at the observer")
    return samples


def overrides_of(pattern: str) -> list[str]:
    """2.5 s of the paper scenario with N UAVs, an early manoeuvre and turbulence."""
    base = [f"n_uavs={N}", "duration=2.5", SEGMENT, "wind.turbulence_sigma=0.5"]
    return base + ([] if pattern == "chain" else [f"information.pattern={pattern}"])


@pytest.mark.parametrize("pattern", ["chain", "previous-tick"])
def test_real_processes_reproduce_the_simulation(router, pattern):
    run = f"dist-{pattern}"
    overrides = overrides_of(pattern)
    sc = load_scenario("paper", overrides)
    with ZenohBus(router) as observer:
        sub = observer.subscribe(keys.everything(run))
        procs: list[Proc] = []
        try:
            procs = start_roles(router, run, overrides)
            deadline = time.monotonic() + 60
            for p in procs:
                p.wait_for("READY", deadline)
            for p in procs:
                left = max(deadline - time.monotonic(), 0.1)
                assert p.popen.wait(left) == 0, p.output()
            world = procs[-1].output()
        finally:
            for p in procs:
                p.kill()
        samples = drain_run(sub, sc)
    m = re.search(r"finished after (\d+) ticks in ([\d.]+) s \((\d+) ticks/s", world)
    assert m is not None, world
    print(f"\n{pattern}: {m.group(1)} ticks in {m.group(2)} s = {m.group(3)} ticks/s")
    worst = assert_reproduces(sc, samples)
    print(f"{pattern}: largest deviation from the simulation {worst:.3g}")


def test_a_rejoining_agent_gets_its_last_vnfs_over_zenoh(router):
    """The supervisor's last-value cache answers the rejoin's get across processes with every
    payload it holds of the key, oldest first (not only the newest: Zenoh's default
    consolidation would keep that one alone)."""
    run = "dist-cache"
    with ZenohBus(router) as cache_bus, ZenohBus(router) as other:
        with LastValueCache(cache_bus, keys.everything(run)):
            pub = other.publisher(keys.vnf(run, 2))
            assert pub.wait_matched(10.0)  # the cache's subscription reached the router
            for i in range(3):
                pub.put(bytes([i]))

            def held() -> list[Sample]:
                got = other.get(keys.vnf(run, 2), timeout=1.0)
                return got if len(got) == 3 else []

            got = wait_until(held, 10.0, "the cache holding the three payloads")
            assert [(s.key, s.payload) for s in got] == [
                (keys.vnf(run, 2), bytes([i])) for i in range(3)
            ]
            assert other.get(keys.vnf(run, 3), timeout=1.0) == []


def test_a_killed_agent_rejoins_over_zenoh(router):
    """kill -9 of agent 2 mid-run, restarted with --rejoin: it continues its VNF from the
    last-value cache, its followers skip the gap, the world finishes, and the platoon stays
    within centimetres of the undisturbed simulation."""
    run = "dist-rejoin"
    overrides = overrides_of("previous-tick") + ["information.predictor=true"]
    sc = load_scenario("paper", overrides)
    with ZenohBus(router) as observer, ZenohBus(router) as cache_bus:
        cache = LastValueCache(cache_bus, keys.everything(run))
        sub = observer.subscribe(keys.everything(run))
        watch = observer.subscribe(keys.uav_state(run, 2))  # the world's tick, not the VNF's
        procs: list[Proc] = []
        try:
            # The leader 12 ticks ahead, not 56: at pace max the world does not wait for a dead
            # agent, so UAV 2 flies on held commands for as many ticks as the world makes while
            # agent 2 restarts; with 56 its followers still have its VNFs for all of that and
            # the whole platoon keeps the world's full rate (50-60 ticks held, 0.6 m off), with
            # 12 they soon wait for its VNFs, and so does the world (about 0.03 m)
            procs = start_roles(router, run, overrides, world=("--deadline-ms", "100"),
                                leader_args=("--lookahead", "12"))  # fmt: skip
            deadline = time.monotonic() + 60
            for p in procs:
                p.wait_for("READY", deadline)
            while time.monotonic() < deadline:
                s = watch.recv(timeout=0.5)
                if s is not None and wire.decode(s.payload, wire.UavStateMsg).tick >= 50:
                    break
            procs[1].popen.kill()  # agent 2
            procs[1].popen.wait(5)
            procs.append(Proc(*procs[1].args, "--rejoin"))
            procs[-1].wait_for("READY", deadline)
            for p in procs[:1] + procs[2:]:
                assert p.popen.wait(max(deadline - time.monotonic(), 0.1)) == 0, p.output()
        finally:
            for p in procs:
                p.kill()
            cache.close()
        samples = drain_run(sub, sc)
    rejoined = procs[-1].output()
    assert "rejoins at tick" in rejoined and "continued from its VnfMsg" in rejoined, rejoined
    world = procs[-2].output()  # before the rejoined agent
    assert "finished after" in world and "misses {}" not in world, world
    ref = reference(sc)
    worst = 0.0
    for (kind, j, k), msgs in decode_run(samples).items():
        if kind != keys.UAV_CMD:
            st = ref.states[k]
            p = st.vnf.p if kind == keys.VNF else st.uav.p
            worst = max(worst, float(np.linalg.norm(np.asarray(msgs[-1].p) - p[j - 1])))
    print(f"\nrejoin over Zenoh: largest position deviation from the simulation {worst:.3g} m")
    assert worst < 0.2


def test_sigint_and_sigterm_stop_every_role_cleanly(router):
    """A platoon flying in real time; SIGINT (SIGTERM for two agents) ends every role with
    status 0."""
    run = "dist-sigint"
    overrides = [f"n_uavs={N}", "duration=600"]
    with ZenohBus(router) as observer:
        sub = observer.subscribe(keys.all_vnfs(run))
        procs: list[Proc] = []
        try:
            procs = start_roles(router, run, overrides, pace="realtime")
            deadline = time.monotonic() + 60
            for p in procs:
                p.wait_for("READY", deadline)
            while time.monotonic() < deadline:  # the platoon is flying
                s = sub.recv(timeout=0.5)
                if s is not None and s.key == keys.vnf(run, N):
                    break
            else:
                pytest.fail("no VnfMsg from the last agent")
            # a paced run: every role's Zenoh tx threads keep their priority (common.zenoh_bus,
            # lower_tx_priority; the pace-max test at the end)
            for p in procs:
                assert tx_nices(p.popen.pid) == {0}, p.args
            for i, p in enumerate(procs):  # agents 2 and 4 get SIGTERM, the others SIGINT
                p.popen.send_signal(signal.SIGTERM if i in (1, 3) else signal.SIGINT)
            codes = []
            for p in procs:
                try:
                    codes.append(p.popen.wait(30.0))
                except subprocess.TimeoutExpired:
                    pytest.fail(f"{p.args[1]} still running after SIGINT:\n{p.output()}")
            assert codes == [0] * len(procs), [p.output() for p in procs]
        finally:
            for p in procs:
                p.kill()


@pytest.mark.parametrize("pattern", ["previous-tick", "chain"])
def test_at_pace_max_the_world_and_stale_pattern_agents_lower_their_tx_priority(router, pattern):
    """At pace max the world's and (previous-tick) every agent's Zenoh tx threads run at
    TX_NICE; in chain the agents keep theirs. No leader is started, so the world waits for it
    and the agents for their inputs: their threads are looked at while they wait; SIGINT then
    ends them."""
    run = f"dist-nice-{pattern}"
    overrides = [f"n_uavs={N}"] + ([] if pattern == "chain" else [f"information.pattern={pattern}"])
    procs = start_roles(router, run, overrides, pace="max", leader=False)
    try:
        deadline = time.monotonic() + 60
        for p in procs:
            p.wait_for("READY", deadline)
        for p in procs:
            lowered = p.args[1] == "platoon.world" or pattern != "chain"
            assert tx_nices(p.popen.pid) == {TX_NICE if lowered else 0}, p.args
        for p in procs:
            p.popen.send_signal(signal.SIGINT)
        for p in procs:
            assert p.popen.wait(10) == 0, p.output()
    finally:
        for p in procs:
            p.kill()
