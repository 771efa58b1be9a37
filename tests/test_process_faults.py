"""Process faults executed by ``platoon run`` (real processes over real Zenoh): a killed agent is
restarted and rejoins, and the platoon re-converges; a killed leader leaves the platoon in safe
level flight. Bounded in time; the supervisor tears everything down."""

from __future__ import annotations

import json
import re
from importlib import resources
from pathlib import Path

import numpy as np
import pytest
from platoon.model.faults import load_faults
from platoon.model.scenario import load_scenario
from platoon.tools.cli import main as cli_main
from platoon.tools.simulation import run as simulate
from platoon.tools.timeseries import read_timeseries

pytestmark = pytest.mark.integration


def run_with(
    tmp_path, faults: str, *sets: str, pace: str = "max", extra: tuple[str, ...] = ()
) -> tuple[int, dict, object]:
    path = tmp_path / "faults.toml"
    path.write_text(faults)
    out = tmp_path / "run"
    args = [
        "run",
        "paper",
        "--out",
        str(out),
        "--faults",
        str(path),
        "-q",
        "--no-plots",
        "--no-monitor",
        "--set",
        "information.pattern=previous-tick",
    ]
    for s in sets:
        args += ["--set", s]
    code = cli_main([*args, "--pace", pace, *extra])
    metrics = json.loads((out / "metrics.json").read_text())
    return code, metrics, out


KILL_RUN_S = 68.0
"""[s] The paper scenario flown to 68 s of its 80 (this is the suite's longest run: 25 agent
processes at pace max): the loops, the descent and the start of its pull-up. The final window,
63-68 s, comes 33 s after the kill; there the scenario's own formation error is at most 2.0e-4 m
of h and 1.0e-4 m of e (the simulation of the same scenario and faults file; over 75-80 s, 6e-5 m
and 2e-5 m), 5 times under the 1e-3 m asserted. Until 61 s the pilot's manoeuvres alone keep
|h| above 1e-3 m: no run much shorter can assert the re-convergence."""


def test_killed_agent_12_at_30s_restarts_rejoins_and_the_paper_platoon_reconverges(tmp_path):
    """The shipped ``kill-agent12`` faults on the paper scenario (25 UAVs, its first KILL_RUN_S,
    the pilot's loops and descent; information pattern previous-tick): agent 12 is SIGKILLed at
    t = 30 s, in the middle of the second lateral loop. The supervisor restarts it, it rejoins
    from its last VnfMsg, the platoon re-converges (the final window within the no-fault
    thresholds), and the UAVs ahead of it are not disturbed at all: they fly exactly the
    in-process simulation of the same scenario and faults file (which runs no process fault).

    The restart takes the supervisor's warm spare, so the outage is the rejoin (a fraction of a
    second) even on a busy machine, where a cold start took seconds; at pace max the world runs
    on meanwhile, and an outage past the follower's staleness limit (100 ticks) has it fly safe
    flight while the rejoined VNF continues the turn."""
    shipped = Path(str(resources.files("platoon.model"))) / "fault_plans" / "kill-agent12.toml"
    code, m, out = run_with(tmp_path, shipped.read_text(), f"duration={KILL_RUN_S:g}")
    assert code == 0
    procs = json.loads((out / "processes.json").read_text())
    agent12 = [p for p in procs["processes"] if p["role"] == "agent/12"][0]
    assert len(agent12["restarts"]) >= 1
    fault = m["process_faults"][0]
    assert fault["target"] == "agent/12" and fault["kind"] == "kill"
    assert abs(fault["at_s"] - 30.0) <= 0.05  # executed at the world tick of t = 30 s
    log12 = "".join(p.read_text() for p in (out / "logs").glob("agent-12*"))
    assert "rejoins at tick" in log12, log12[-2000:]
    # the restart is the warm spare (tools/spare.py): the outage is the rejoin, not a cold start
    assert f"start (spare pid {agent12['restarts'][0]['pid']})" in log12, log12[-2000:]
    assert not m["diverged"]
    # re-converged: the final window within the no-fault thresholds of the paper scenario
    assert m["final"]["h_max"] < 1e-3 and m["final"]["e_max"] < 1e-3
    # the run is the in-process simulation of the same scenario and faults file (which runs no
    # process fault) up to the kill, for every UAV; the UAVs ahead of agent 12 stay exactly on
    # it to the end; from 12 on the UAVs leave it at the kill (the fault was real: the world
    # held UAV 12's commands while its agent was down; the VNFs its follower had received ahead
    # carried the chain over the outage) but their formation error stays far below a metre
    sc = load_scenario("paper", ['information.pattern="previous-tick"', f"duration={KILL_RUN_S:g}"])
    ref = simulate(sc, faults=load_faults(shipped)).recording
    rec = read_timeseries(out / "timeseries.parquet")
    assert rec.tick.tolist() == ref.tick.tolist()
    killed_at = int(np.searchsorted(rec.t, fault["at_s"] - 1e-9))
    for name in ("vnf_p", "vnf_R", "uav_p", "uav_R"):
        got, want = getattr(rec, name), getattr(ref, name)
        np.testing.assert_allclose(got[:killed_at], want[:killed_at], rtol=0, atol=1e-9)
        np.testing.assert_allclose(got[:, :11], want[:, :11], rtol=0, atol=1e-9, err_msg=name)
    left = np.abs(rec.uav_p[killed_at:, 11:] - ref.uav_p[killed_at:, 11:]).max()
    assert left > 1e-6
    assert np.linalg.norm(rec.h[killed_at:, 11:], axis=-1).max() < 0.5


def test_killed_leader_leaves_the_platoon_in_level_flight_and_is_restarted(tmp_path):
    """The leader SIGKILLed at t = 2 s in the middle of a climbing turn and held down for 0.6 s
    of simulated time (the kill's duration): agent 1 flies the forefront VNF in safe flight
    (level, at constant speed) once its last command is 20 ticks old, nothing diverges, and the
    supervisor restarts the leader, whose commands take the platoon over again from where it is
    (agent 1 leaves safe flight)."""
    faults = """
seed = 0
[[process]]
kind = "kill"
target = "leader"
at = 2.0
duration = 0.6
[receiver]
policy = "propagate"
staleness_ticks = 20
"""
    # the operator climbs and turns from t = 1 s on; the leader dies in the middle of it
    climb = "operator.segments=[{start=1.0, end=30.0, ramp=0.5, u=[0.0, 0.15, -0.1]}]"
    # real-time pace, agent 1 waiting at most 200 ms for a command (--stall-ms; an elastic world
    # waits for a live agent 1 while it waits for its leader, then flies on)
    code, m, out = run_with(tmp_path, faults, "n_uavs=3", "duration=8", climb, pace="realtime",
                            extra=("--stall-ms", "200"))  # fmt: skip
    assert code == 0 and not m["diverged"], m["outcome"]
    doc = json.loads((out / "processes.json").read_text())
    leader = next(p for p in doc["processes"] if p["role"] == "leader")
    assert len(leader["restarts"]) == 1 and leader["restarts"][0]["after_exit"] == -9
    log = (out / "logs" / "agent-1.log").read_text()
    enter = [int(x) for x in re.findall(r"tick (\d+): safe-flight: enter", log)]
    leave = [int(x) for x in re.findall(r"tick (\d+): safe-flight-exit", log)]
    assert enter and leave, log[-3000:]
    # the outage: the leader down from tick 200 to 260 at least; agent 1 held commands the
    # leader had published ahead, then 20 ticks of staleness (a late leader on a busy machine
    # may add short episodes of its own: the outage is the longest)
    enter, leave = max(zip(enter, leave, strict=False), key=lambda el: el[1] - el[0])
    assert 200 < enter < 260 and leave > 260 and leave - enter >= 10, log[-3000:]
    rec = read_timeseries(out / "timeseries.parquet")
    window = slice(enter, leave)
    assert np.ptp(rec.vnf_s[window, 0]) < 0.01  # constant speed

    # levelling off: safe flight's references are no turn and a pitch rate against the climb
    # (model/law.py safe_layer); the VNF's rates follow them within tenths of a second, while
    # its attitude keeps turning for longer than the leader may stay down (the restarted
    # leader can take over 4 ticks after the outage's 0.6 s), so the rates are what is checked
    w = rec.vnf_w[:, 0]
    assert w[enter, 1] > 0 and w[enter, 2] < 0  # climbing and turning when the leader died
    assert abs(w[leave - 1, 2]) < 0.5 * abs(w[enter, 2]), (w[enter], w[leave - 1])
    assert w[leave - 1, 1] < 0, (w[enter], w[leave - 1])  # pitching the climb down
