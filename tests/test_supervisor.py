"""The supervisor (``platoon run``), the recorder and ``platoon agents``.

Unit tests (no process): the recorder's assembly of wire messages equals what the in-process
simulation records, gaps are filled and counted, the check against the simulation detects a
difference, restart policy and id ranges.

Integration tests (real processes over real Zenoh, each bounded, nothing left behind):
``platoon run paper --agents 4 --set duration=2 --check-against-sim`` in chain and previous-tick;
SIGTERM to the supervisor mid-run stops every process by SIGINT (none needs a SIGKILL), and its
SIGKILL stops them too (each child dies with it); ``kill -9`` of agent 2 mid-run: it is
restarted with --rejoin, the run completes and does not diverge.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from platoon.common import keys, wire
from platoon.common.bus import InMemoryHub, Sample
from platoon.common.credentials import load_credentials, role_file
from platoon.common.roles import world_ended_key, world_tick_key
from platoon.common.zenoh_bus import ZenohBus
from platoon.model.dynamics import measure
from platoon.model.faults import ProcessFault
from platoon.model.scenario import load_scenario
from platoon.model.tick import make_context, step
from platoon.model.wind import wind_velocity
from platoon.tools.agents import parse_ids
from platoon.tools.check_sim import compare_recordings
from platoon.tools.cli import main as cli_main
from platoon.tools.process_faults import ProcessFaults
from platoon.tools.processes import (
    ManagedProcess,
    ProcessSpec,
    RestartPolicy,
    Spares,
    child_env,
    not_ready,
)
from platoon.tools.recorder import Recorder, RecorderConfig, TickAssembler
from platoon.tools.run_cli import summary_lines
from platoon.tools.simulation import run
from platoon.tools.supervisor import RunConfig, Supervisor
from platoon.tools.timeseries import read_timeseries
from waiting import wait_until

ROOT = Path(__file__).resolve().parents[1]
RUN = "rt"

# ---------------------------------------------------------------------------------------------
# The recorder against the simulation, in process


def simulated_messages(scenario):
    """Every VnfMsg, UavStateMsg and UavCmdMsg the distributed roles would publish for the
    scenario, computed with tools.simulation (tick by tick), as (key, payload) in tick order."""
    ctx = make_context(scenario)
    state = run(scenario, record=False).initial
    out = []
    for k in range(scenario.n_ticks + 1):
        nxt, o = step(state, ctx)
        v_w, v_w_dot = wind_velocity(ctx.wind, state.wind)
        meas = measure(state.uav, v_w, v_w_dot, scenario.airframe, scenario.true_aero)
        x = state.vnf
        for i in range(scenario.n_uavs):
            j = i + 1
            msgs = {
                keys.uav_state(RUN, j): wire.UavStateMsg(
                    j=j,
                    tick=k,
                    t=k * scenario.dt,
                    p=meas.p[i],
                    R=meas.R[i],
                    p_dot=meas.p_dot[i],
                    p_ddot=meas.p_ddot[i],
                    f_t=float(meas.f_t[i]),
                    v_w=meas.v_w[i],
                    v_w_dot=meas.v_w_dot[i],
                ),
                keys.vnf(RUN, j): wire.VnfMsg(
                    j=j,
                    tick=k,
                    t=k * scenario.dt,
                    p=x.p[i],
                    R=x.R[i],
                    s=float(x.s[i]),
                    s_dot=float(x.s_dot[i]),
                    w=x.w[i],
                    w_dot=o.rates.w_dot[i],
                    s_ddot=float(o.rates.s_ddot[i]),
                    u_LI=float(x.u_LI[i]),
                    theta=float(x.theta[i]),
                ),
                keys.uav_cmd(RUN, j): wire.UavCmdMsg(
                    j=j, tick=k, f_t_dot=float(o.f_t_dot[i]), omega_B=o.omega_B[i]
                ),
            }
            out += [(key, wire.encode(m)) for key, m in msgs.items()]
        state = nxt
    return out


@pytest.fixture(scope="module")
def small():
    return load_scenario("paper", ["n_uavs=4", "duration=0.5", "operator.segments=[]"])


@pytest.fixture(scope="module")
def small_messages(small):
    return simulated_messages(small)


def record(scenario, messages, tmp_path, *, drop=()):
    rec = Recorder(RecorderConfig(scenario=scenario, run=RUN, out=tmp_path, plots=False))
    stamp = 0.0
    for key, payload in messages:
        if key not in drop:
            rec.take([Sample(key, payload)], stamp)
        stamp += 1e-4
    rec.decode_some(None)
    return rec


def test_recorder_assembles_exactly_what_the_simulation_records(small, small_messages, tmp_path):
    rec = record(small, small_messages, tmp_path)
    stats, recording, _ = rec.assembler.assemble(small)
    ref = run(small)
    cmp = compare_recordings(recording, ref.recording, tolerance=0.0)
    assert cmp["passed"], cmp
    assert cmp["max_abs_diff_all_fields"] == 0.0, cmp["fields"]
    for name in ("h_max", "h_ms", "e_max", "e_ms", "v_side_max", "alpha_max", "body_rate_max"):
        np.testing.assert_array_equal(getattr(stats, name), getattr(ref.stats, name), name)
    np.testing.assert_array_equal(stats.finite, ref.stats.finite)
    assert rec.assembler.filled() == {keys.VNF: 0, keys.UAV_STATE: 0, keys.UAV_CMD: 0}
    assert rec.counters.refused == {}


def test_recorder_writes_the_run_folder_with_distributed_metrics(small, small_messages, tmp_path):
    rec = record(small, small_messages, tmp_path)
    tick_key = f"{keys.run_prefix(RUN)}/world/tick"  # the world announces every tick first
    for k in range(small.n_ticks + 1):
        rec.take([Sample(tick_key, wire.encode(wire.TickMsg(tick=k, t=k * small.dt)))], 0.9)
    end = wire.EventMsg(tick=small.n_ticks, t=0.5, source="world", kind="end", detail="done")
    rec.take([Sample(world_ended_key(RUN), wire.encode(end))], 1.0)
    assert rec.end_at == 1.0
    metrics = rec.write()
    for name in ("config.toml", "initial_state.npz", "timeseries.parquet", "metrics.json"):
        assert (tmp_path / name).is_file(), name
    d = json.loads((tmp_path / "metrics.json").read_text())["distributed"]
    assert d == metrics["distributed"]
    assert d["complete"] and d["ticks"] == small.n_ticks + 1
    assert d["tick_latency_ms"]["n"] == small.n_ticks + 1
    # 12 messages per tick 0.1 ms apart: first state (index 0) to last command (index 11)
    assert d["tick_latency_ms"]["p50"] == pytest.approx(1.1, abs=1e-6)
    assert d["events"] == {"end": 1}


def test_recorder_counts_refusals_and_fills_gaps(small, small_messages, tmp_path):
    msgs = list(small_messages)
    # a missing VnfMsg of agent 2 at tick 3, a duplicate, a corrupt payload, a wrong sender
    gap = 3 * 12 + 3 + 1  # tick 3, UAV 2, its VnfMsg (state, vnf, cmd per UAV)
    assert msgs[gap][0] == keys.vnf(RUN, 2)
    dropped = msgs.pop(gap)
    msgs.append(msgs[0])
    msgs.append((keys.uav_cmd(RUN, 1), b"\x93garbage"))
    msgs.append((keys.uav_cmd(RUN, 3), msgs[2][1]))  # UAV 1's command on UAV 3's key
    rec = record(small, msgs, tmp_path)
    with pytest.raises(wire.DecodeError) as garbage:
        wire.decode(b"\x93garbage")
    assert rec.counters.refused == {"duplicate": 1, garbage.value.reason: 1, "wrong-sender": 1}
    assert rec.assembler.filled() == {keys.VNF: 1, keys.UAV_STATE: 0, keys.UAV_CMD: 0}
    _, recording, _ = rec.assembler.assemble(small)
    # VNF 2's tick 3 is its tick-2 message stepped with its rates: exactly the real one, but for
    # the roll-law states whose rates are not on the wire
    lost = wire.decode(dropped[1])
    assert (lost.tick, lost.j) == (3, 2)
    for name in ("p", "R", "s", "s_dot", "w"):
        np.testing.assert_array_equal(getattr(recording, f"vnf_{name}")[3, 1], getattr(lost, name))
    prev = wire.decode(msgs[2 * 12 + 3 + 1][1])
    assert (prev.tick, prev.j) == (2, 2)
    assert recording.vnf_u_LI[3, 1] == prev.u_LI != lost.u_LI


def test_compare_recordings_sees_a_difference_and_a_missing_tick(small):
    ref = run(small).recording
    fields = {name: np.array(getattr(ref, name)) for name in type(ref).__slots__}
    fields["uav_p"][7, 2, 1] += 2e-9
    bumped = type(ref)(**fields)
    cmp = compare_recordings(bumped, ref)
    assert not cmp["passed"]
    assert cmp["worst_field"] == "uav_p" and cmp["worst_tick"] == 7
    assert cmp["max_abs_diff"] == pytest.approx(2e-9, rel=1e-3)
    short = type(ref)(**{name: a[:-1] for name, a in fields.items()})
    assert not compare_recordings(short, ref)["passed"]
    assert compare_recordings(ref, ref)["passed"]


def test_restart_backoff_and_ids():
    p = RestartPolicy(max_restarts=3, backoff_s=0.2, factor=2.0, max_backoff_s=0.5)
    assert [p.delay(n) for n in range(4)] == [0.2, 0.4, 0.5, 0.5]
    assert parse_ids("1-12") == list(range(1, 13))
    assert parse_ids("1,3,5-7") == [1, 3, 5, 6, 7]
    for bad in ("0-3", "5-2", "a", "1-", ""):
        with pytest.raises(ValueError):
            parse_ids(bad)


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs 2 CPUs to pin to one")
def test_a_pinned_process_and_its_threads_run_on_its_cpu(tmp_path):
    """ManagedProcess.cpus: the child, and the threads it starts later (as Zenoh's), run there."""
    cpu = max(os.sched_getaffinity(0))
    code = "import threading, time; threading.Thread(target=time.sleep, args=(5,)).start()"
    spec = ProcessSpec(role="pinned", argv=("timeit", "-n", "1", "-r", "1", code))
    proc = ManagedProcess(spec, tmp_path, dict(os.environ))
    proc.cpus = frozenset({cpu})
    proc.start()
    try:

        def threads() -> list[str] | None:  # the main thread and the one it starts
            tids = os.listdir(f"/proc/{proc.pid}/task")
            return tids if len(tids) >= 2 else None

        tids = wait_until(threads, 10.0, "the child's second thread")
        assert all(os.sched_getaffinity(int(tid)) == {cpu} for tid in tids)
    finally:
        proc.signal(signal.SIGKILL)
        proc.wait(5.0)


def test_a_restart_becomes_the_warm_spare_and_runs_the_module_as_python_m_would(tmp_path):
    """Spares: the restarted process is the spare (its pid), runs ``python -m <argv>`` (here the
    agent's --help, so its usage and exit status), its stderr in the role's log; the next spare
    is started once the restarted process is READY."""
    spares = Spares(child_env(), tmp_path)
    spares.start()
    spare = spares.take()
    assert spare is not None
    spec = ProcessSpec(role="agent/1", argv=("platoon.agent", "--help"), from_spare=True)
    proc = ManagedProcess(spec, tmp_path, child_env())
    try:
        proc.start(spare=spare)
        assert proc.pid == spare.pid
        spares.refill([proc])
        assert spares._spare is None or proc.ready.is_set()  # not while it is starting
        assert proc.wait(120.0) == 0
        spares.refill([proc])
        assert spares._spare is not None  # it has ended: nothing running is starting
        log = (tmp_path / "agent-1.log").read_text()
        assert f"start (spare pid {spare.pid})" in log and "stdout: usage:" in log, log
        assert "--rejoin" in log
    finally:
        spares.close()
        proc.signal(signal.SIGKILL)
        proc.wait(5.0)


def test_a_spare_that_gets_no_task_exits_0_and_close_ends_the_waiting_one(tmp_path):
    spares = Spares(child_env(), tmp_path)
    spares.start()
    spare = spares.take()
    spares.refill([])
    successor = spares._spare
    spares.close()
    assert spare is not None and successor is not None
    assert successor.returncode == 0  # left by itself on the end of its input, not killed
    spare.stdin.close()
    assert spare.wait(120.0) == 0
    spare.stdout.close()


def test_tick_assembler_refuses_ticks_beyond_the_end():
    a = TickAssembler(2, 3)
    cmd = wire.UavCmdMsg(j=1, tick=4, f_t_dot=0.0, omega_B=np.zeros(3))
    assert a.add(cmd, 0.0) == "beyond-end"
    assert a.add(wire.UavCmdMsg(j=1, tick=3, f_t_dot=0.0, omega_B=np.zeros(3)), 0.0) is None


# ---------------------------------------------------------------------------------------------
# Real processes


def platoon(*args: str, **kw) -> subprocess.Popen:
    env = os.environ | {"PYTHONPATH": str(ROOT), "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen(
        [sys.executable, "-m", "platoon.tools", *args],
        cwd=ROOT,
        env=env,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
        **kw,
    )


def finish(proc: subprocess.Popen, timeout: float) -> tuple[int, str, str]:
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, err = proc.communicate(timeout=5)
        pytest.fail(f"platoon did not finish in {timeout} s:\n{out}\n{err[-4000:]}")
    return proc.returncode, out, err


def run_paper(out: Path, agents: int, duration: float, *args: str) -> subprocess.Popen:
    """``platoon run paper`` of ``agents`` flying ``duration`` [s] into ``out``, quiet."""
    return platoon(
        "run", "paper", "--agents", str(agents), "--set", f"duration={duration:g}", *args,
        "--out", str(out), "-q",
    )  # fmt: skip


def wait_world(
    proc: subprocess.Popen, out: Path, marker: str = "are up: running", timeout: float = 60.0
) -> None:
    """Wait until the world's log shows ``marker``: by default that it has started tick 0 (every
    agent and the leader up: agents load their compiled kernel first, so that can be a few
    seconds after the world's READY). processes.json is written only at the end, so this reads
    the log; fails if the supervisor exits first."""
    world_log = out / "logs" / "world.log"

    def shown() -> bool:
        assert proc.poll() is None, proc.communicate()
        return world_log.exists() and marker in world_log.read_text()

    wait_until(shown, timeout, f"{marker!r} in the world's log")


def router_args(proc: subprocess.Popen) -> list[str]:
    """The command line of the run's embedded router."""
    for pid in _children_of(proc.pid):
        args = Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace").split("\0")
        if "platoon.common.router" in args:
            return args
    raise AssertionError("the supervisor has no router among its children")


def wait_world_tick(proc: subprocess.Popen, run_id: str, tick: int, timeout: float = 60.0) -> None:
    """Wait until the run's world has started ``tick`` (its TickMsg, over the run's router, as
    the supervisor's user: the router refuses a client without credentials). The router's
    command line gives its endpoint, and its --security file sits among the run's credentials."""
    args = router_args(proc)
    folder = Path(args[args.index("--security") + 1]).parent
    cred = load_credentials(folder / role_file("supervisor"))
    with ZenohBus(args[args.index("--listen") + 1], open_timeout=10.0, credentials=cred) as bus:
        sub = bus.subscribe(world_tick_key(run_id))

        def reached() -> bool:
            assert proc.poll() is None, proc.communicate()
            first = sub.recv(timeout=0.1)  # then everything queued: the newest tick counts
            samples = [first, *sub.drain()] if first is not None else []
            return any(wire.decode(s.payload).tick >= tick for s in samples)

        wait_until(reached, timeout, f"the world's tick {tick}")


def pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie is gone for our purposes
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def kill_leftovers(folder: Path) -> list[int]:
    """SIGKILL (and report) any process of the run still alive."""
    if not (folder / "processes.json").exists():
        return []
    doc = json.loads((folder / "processes.json").read_text())
    alive = [pid for p in doc["processes"] for pid in p["pids"] if pid_alive(pid)]
    for pid in alive:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(pid, signal.SIGKILL)
    return alive


def test_a_kill_with_a_duration_holds_its_role_down_for_that_long_in_simulated_time():
    """A kill's duration (model/faults.py) is the least outage: the killed role is not
    restarted before the world's tick of at + duration; a kill without one is restarted at
    once (the restart policy's backoff), and other roles are not held."""

    class Proc:
        pid = 4242

        def __init__(self):
            self.signals = []

        def signal(self, sig):
            self.signals.append(sig)

    faults = ProcessFaults(
        [ProcessFault(kind="kill", target="leader", at=2.0, duration=0.6),
         ProcessFault(kind="kill", target="agent/2", at=2.0)], dt=0.01,
    )  # fmt: skip
    leader, agent = Proc(), Proc()
    for fault, proc in zip(faults.due(200), (leader, agent), strict=True):
        faults.execute(fault, proc, 200)
    assert leader.signals == agent.signals == [signal.SIGKILL]
    assert faults.held_down("leader", 200) and faults.held_down("leader", 259)
    assert not faults.held_down("leader", 260)
    assert not faults.held_down("agent/2", 200) and not faults.held_down("agent/3", 200)


@pytest.mark.integration
@pytest.mark.parametrize("pattern", ["chain", "previous-tick"])
def test_run_matches_the_simulation(pattern, tmp_path):
    out = tmp_path / "run"
    plots = () if pattern == "chain" else ("--no-plots",)
    proc = run_paper(
        out, 4, 2, "--set", f"information.pattern={pattern}", "--check-against-sim", *plots
    )
    try:
        code, stdout, stderr = finish(proc, 90)
    finally:
        leftovers = kill_leftovers(out)
    assert code == 0, f"{stdout}\n{stderr[-4000:]}"
    assert leftovers == []
    assert "PASS" in stdout
    metrics = json.loads((out / "metrics.json").read_text())
    chk = metrics["check_against_sim"]
    assert chk["passed"] and chk["max_abs_diff"] <= 1e-9
    assert chk["ticks_compared"] == 201 == chk["ticks_simulation"]
    assert not metrics["diverged"]
    d = metrics["distributed"]
    assert d["complete"] and d["refused"] == {} and sum(d["filled"].values()) == 0
    files = ["config.toml", "initial_state.npz", "timeseries.parquet", "processes.json"]
    if pattern == "chain":
        files += ["h.png", "e.png", "v_side.png", "trajectory.png", "states.png"]
    for name in files:
        assert (out / name).is_file(), name
    procs = json.loads((out / "processes.json").read_text())["processes"]
    roles = sorted(p["role"] for p in procs)
    assert roles == sorted(
        ["router", "recorder", "monitor", "world", "leader", *(f"agent/{j}" for j in range(1, 5))]
    )
    assert all(p["exit_code"] is not None for p in procs)
    assert all(p["restarts"] == [] for p in procs)
    assert (out / "logs" / "agent-3.log").is_file()


@pytest.mark.integration
def test_sigterm_stops_every_process_by_sigint(tmp_path):
    """SIGTERM to the supervisor mid-run: every role stops by itself on the SIGINT it passes on
    (none needs the SIGKILL after the grace), nothing is left behind, the monitor's recording
    and summary are written."""
    out = tmp_path / "run"
    run_id = f"term-{os.getpid()}"
    proc = run_paper(out, 4, 30, "--pace", "realtime", "--run-id", run_id, "--no-plots")
    try:
        wait_world(proc, out)
        wait_world_tick(proc, run_id, 50)
        proc.send_signal(signal.SIGTERM)
        code, stdout, stderr = finish(proc, 30)
    finally:
        leftovers = kill_leftovers(out)
    assert code == 128 + signal.SIGTERM, stderr[-3000:]
    assert leftovers == []
    doc = json.loads((out / "processes.json").read_text())
    assert doc["stopped_by"] == "SIGTERM"
    assert len(doc["processes"]) == 9  # router, recorder, monitor, world, leader, 4 agents
    assert all(p["exit_code"] is not None for p in doc["processes"])
    # every role stopped by itself on SIGINT (none needed the SIGKILL after the grace), and the
    # monitor's recording and summary are there
    killed = [p["role"] for p in doc["processes"] if p["exit_code"] == -signal.SIGKILL]
    assert killed == []
    assert (out / "monitor.json").exists() and (out / "monitor.rrd").stat().st_size > 0


def _children_of(pid: int) -> list[int]:
    """Every process whose parent is pid (from /proc)."""
    found = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as f:
                ppid = int(f.read().rsplit(")", 1)[1].split()[1])
        except (OSError, IndexError, ValueError):
            continue
        if ppid == pid:
            found.append(int(entry))
    return found


@pytest.mark.integration
def test_a_killed_supervisor_leaves_no_process_behind(tmp_path):
    """SIGKILL of the supervisor itself (nothing of it runs to clean up): every process it
    started gets SIGTERM from the kernel (common/lifeline.py) and is gone."""
    out = tmp_path / "run"
    proc = run_paper(out, 3, 60, "--pace", "realtime", "--no-plots")
    children: list[int] = []
    try:
        wait_world(proc, out, "stdout: READY")
        children = _children_of(proc.pid)
        # router, recorder, monitor, world, leader, 3 agents and the agents' spare
        assert len(children) == 9, children
        os.kill(proc.pid, signal.SIGKILL)
        proc.communicate(timeout=10)

        def left() -> list[bytes]:
            return [Path(f"/proc/{c}/cmdline").read_bytes()[:300] for c in children if pid_alive(c)]

        wait_until(lambda: not left(), 30.0, "the supervisor's children to stop")
    finally:
        for c in children:
            if pid_alive(c):
                os.kill(c, signal.SIGKILL)


@pytest.mark.integration
def test_killed_agent_is_restarted_and_the_run_completes(tmp_path):
    """kill -9 of agent 2 about 1 s into a real-time run of 4 UAVs: the supervisor restarts it,
    it rejoins by continuing its VNF, the VNF layer never notices and every UAV converges again.

    How long the outage lasts is up to the machine (backoff plus the start of a new Python
    process: under a second to seconds, with the load), and meanwhile the world holds UAV 2's
    last command (and its followers', which wait for it), so how far the UAVs drift from their
    VNFs is physics, not control. The checks therefore measure the outage from the agent's own
    log, run 10 s so that a rejoin by 6 s leaves 4 s to converge, and assert what the design
    guarantees: |h| bridged by the continued VNF over the whole run, and |e| back down by the
    end by the local layer's exponential rate (about 1.4 / s in the paper scenario: a factor 0.2
    takes about 1.2 s, a margin of 3x)."""
    out = tmp_path / "run"
    run_id = f"kill-{os.getpid()}"
    proc = run_paper(out, 4, 10, "--pace", "realtime", "--run-id", run_id, "--no-plots")
    try:
        wait_world(proc, out)
        wait_world_tick(proc, run_id, 100)  # 1 s into the run
        pid = _pid_of(run_id, "agent/2")
        os.kill(pid, signal.SIGKILL)
        code, stdout, stderr = finish(proc, 90)
    finally:
        leftovers = kill_leftovers(out)
    assert code == 0, f"{stdout}\n{stderr[-4000:]}"
    assert leftovers == []
    doc = json.loads((out / "processes.json").read_text())
    agent2 = next(p for p in doc["processes"] if p["role"] == "agent/2")
    assert len(agent2["restarts"]) == 1 and agent2["restarts"][0]["after_exit"] == -9
    assert agent2["exits"][0]["code"] == -9 and agent2["pids"][0] == pid
    metrics = json.loads((out / "metrics.json").read_text())
    assert not metrics["diverged"]
    assert metrics["distributed"]["complete"]
    assert metrics["distributed"]["events"].get("restart", 0) >= 1
    # the outage, from the restarted agent's log: its last VnfMsg before the kill, its rejoin
    log = (out / "logs" / "agent-2.log").read_text()
    found = re.search(r"rejoins at tick (\d+): VNF continued from its VnfMsg of tick (\d+)", log)
    assert found, log[-2000:]
    rejoin, last = int(found[1]), int(found[2])
    rec = read_timeseries(out / "timeseries.parquet")
    n_ticks = rec.h.shape[0]
    assert 0 < last < rejoin <= n_ticks - 400, f"outage ticks {last}-{rejoin} of {n_ticks}"
    # the VNF layer bridges it: |h| never exceeds the initial 1 m formation errors
    h = np.linalg.norm(rec.h, axis=-1)
    assert h.max() < 1.0 + 1e-6, h.max()
    # every UAV converges again: by the end |e| is below a fifth of its largest value after the
    # rejoin (or 5 cm, whichever is larger); the peak itself is reported on failure
    e = np.linalg.norm(rec.e, axis=-1)
    peak = e[rejoin:].max(axis=0)
    end = e[-50:].max(axis=0)
    assert np.all(end < np.maximum(0.2 * peak, 0.05)), (end, peak, last, rejoin)


def _pid_of(run_id: str, role: str) -> int:
    """A running role's pid, from /proc (the supervisor writes processes.json only at the end):
    the process whose command line has the role's module, id and the run id."""
    name, _, j = role.partition("/")
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            argv = (d / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        args = [a.decode(errors="replace") for a in argv]
        module = args[args.index("-m") + 1 : args.index("-m") + 2] if "-m" in args else []
        if module == [f"platoon.{name}"]:
            if (not j or ("--id" in args and args[args.index("--id") + 1] == j)) and (
                run_id in args
            ):
                return int(d.name)
    raise AssertionError(f"no process for {role}")


@pytest.mark.parametrize(
    ("args", "named"),
    [
        (["--agents", "0"], "--agents"),
        (["--pace", "0x"], "--pace"),
        (["--pace", "fast"], "--pace"),
        (["--deadline-ms", "-5"], "--deadline-ms"),
        (["--deadline-ms", "nan"], "--deadline-ms"),
        (["--start-timeout", "0"], "--start-timeout"),
        (["--max-restarts", "-1"], "--max-restarts"),
        (["--faults", "no-such-faults"], "no-such-faults"),
        (["--set", "n_uavs=abc"], "n_uavs"),
    ],
)
def test_run_refuses_bad_arguments_before_starting_anything(args, named, capsys, tmp_path):
    out = tmp_path / "run"
    assert cli_main(["run", "paper", "--out", str(out), "-q", *args]) == 2
    err = capsys.readouterr().err
    assert err.startswith("platoon run: ") and named in err, err
    assert not (out / "logs").exists()  # no process was started


def test_a_role_that_exits_before_ready_is_named_with_its_last_log_line(tmp_path):
    spec = ProcessSpec(role="world", argv=("platoon.world", "--deadline-ms", "-5"))
    proc = ManagedProcess(spec, tmp_path, child_env())
    proc.start()
    assert proc.wait(60.0) == 2
    why = not_ready([proc], 120.0)
    assert why.startswith("world exited 2 before it was ready (logs/world.log: ")
    assert "--deadline-ms: must be > 0" in why, why


def test_the_worlds_overload_warning_is_shown_and_summarised(tmp_path):
    """The world's 'overload' event (world/core.LateWindow) reaches the supervisor's log and the
    final summary of ``platoon run``, where a user looks; deadline misses are still counted."""
    sup = Supervisor(RunConfig(scenario="paper", agents=2, out=tmp_path / "run", quiet=True))
    hub = InMemoryHub()
    sup._events_sub = hub.bus("supervisor").subscribe(keys.events(sup.run_id))
    pub = hub.bus("world").publisher(keys.events(sup.run_id))
    for kind, detail in (
        ("deadline-miss", "uav 2: no command for tick 99"),
        ("overload", "150 of 200 commands of live agents missed the 10 ms deadline"),
        ("overload", "a second one is not news"),
    ):
        ev = wire.EventMsg(tick=99, t=0.99, source="world", kind=kind, detail=detail)
        pub.put(wire.encode(ev))
    sup._events()
    assert sup.deadline_misses == 1
    assert sup.overload == "tick 99: 150 of 200 commands of live agents missed the 10 ms deadline"
    assert f"overload at {sup.overload}" in summary_lines(1, sup)


def test_a_near_process_fault_lands_on_its_tick_not_a_pause_later(tmp_path):
    """The supervision loop pauses 50 ms between rounds, 5-6 ticks at 1x real time. With a process
    fault near, it waits on the world's tick messages instead and executes the fault at the first
    tick at or after its time: here all ticks 0..100 are queued before one pause, and the kill
    due at t = 0.5 s is sent at tick 50, not at tick 100 where the pause would have left it."""
    sup = Supervisor(RunConfig(scenario="paper", agents=2, out=tmp_path / "run", quiet=True))
    sup.process_faults.pending = [ProcessFault(kind="kill", target="agent/2", at=0.5)]

    class Agent:
        pid = 4242

        def __init__(self):
            self.signals = []

        def signal(self, sig):
            self.signals.append((sup.last_tick, sig))

    sup.agents = [Agent(), Agent()]
    hub = InMemoryHub()
    sup._tick_sub = hub.bus("supervisor").subscribe(world_tick_key(sup.run_id))
    pub = hub.bus("world").publisher(world_tick_key(sup.run_id))
    sup.last_tick = 0
    for k in range(1, 101):
        pub.put(wire.encode(wire.TickMsg(tick=k, t=k * 0.01)))

    class Bar:
        total, n = 10**6, 0

        def update(self, d):
            self.n += d

    sup._pause(0.05, Bar())
    assert sup.agents[1].signals == [(50, signal.SIGKILL)]
    assert sup.process_faults.log[0]["at_s"] == 0.5 and not sup.process_faults.pending
    assert sup.last_tick == 50  # the ticks after it wait for the next round, none is lost
    sup._progress(Bar())
    assert sup.last_tick == 100


@pytest.mark.integration
def test_six_agents_do_not_stay_behind_at_real_time_pace(tmp_path):
    """Six agents, previous-tick, real-time pace with the hard deadline (one tick), real
    processes. An agent whose airframe state came while it ran its VNF layer uses it at once, so
    one that fell a tick behind at the start catches up rather than having every later command
    held or refused as stale (the failure this guards against: one agent late on every tick
    from the start on). How many ticks a loaded machine makes late is a figure, not a test
    (bench/live_pace.py --agents 6 --patterns previous-tick --duration 3 --hard-deadline)."""
    out = tmp_path / "run"
    proc = run_paper(out, 6, 3, "--set", "information.pattern=previous-tick", "--pace",
                     "realtime", "--hard-deadline", "--no-plots")  # fmt: skip
    _, err = proc.communicate(timeout=180)
    assert proc.returncode == 0, err[-3000:]
    d = json.loads((out / "metrics.json").read_text())["distributed"]
    world = d["world"]
    n_ticks = 300
    # an agent that stays behind misses nearly all of its 300 ticks (each of its commands comes
    # a tick late: held, then refused as stale); one that catches up misses only where the
    # machine was late, spread over the agents (the world's stale count sums them all)
    assert set(world["deadline_misses"]) <= {str(j) for j in range(1, 7)}
    assert max(world["deadline_misses"].values(), default=0) < n_ticks // 2, world
