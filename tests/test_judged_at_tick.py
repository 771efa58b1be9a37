"""Every run's outcome judged as it goes (issue 13): the recorder judges |h| and |e| at the tick
(tools/recorder.LimitWatch) and the supervisor ends a ``platoon run`` there, with the outcome
and exit status ``platoon sim`` gives (tools/metrics.judge); and ``platoon run --no-record``
(issue 15), judged from what the supervisor sees.

The diverging scenario: 3 UAVs, the links 150 ticks late (information.link_delay_ticks) while
the operator accelerates the leader at 100 m/s^2 from t = 1 s: the followers' stale view of
their predecessors opens |h| of link 1->2 past the 100 m limit at about tick 260 of 2000,
finite and with every VNF speed positive (a limit, not a blow-up). The slowing scenario: 2 UAVs,
the operator decelerating the leader at 50 m/s^2 from t = 0.5 s to 1 s: VNF 1's speed s goes
below zero at tick 86 of 1000, with |h| and |e| about 1 m and every state finite to the end."""

from __future__ import annotations

import json

import numpy as np
import pytest
from platoon.common import keys
from platoon.common.roles import OUTCOME_EXIT
from platoon.model.scenario import load_scenario
from platoon.tools.metrics import DIVERGENCE_LIMIT_M, judge
from platoon.tools.recorder import LimitWatch, TickAssembler
from platoon.tools.simulation import run as simulate

from tests.test_supervisor import finish, kill_leftovers, platoon, run_paper

LIMIT_SETS = (
    "duration=20",
    "information.link_delay_ticks=150",
    "operator.segments=[{start=1.0, end=20.0, ramp=0.5, u=[100.0, 0.0, 0.0]}]",
)

SPEED_SETS = (
    "duration=10",
    "operator.segments=[{start=0.5, end=1.0, ramp=0.1, u=[-50.0, 0.0, 0.0]}]",
)
OFFSETS = np.array([[-5.0, 0.0, 0.0], [-5.0, 0.0, 0.0]])  # l_1, l_2 [m] of the 3 UAVs below


def test_the_limit_watch_finds_the_first_tick_beyond_the_limit_once():
    """LimitWatch on an assembler: h (5) and e of each tick once its VNFs and UAV states are
    in; the first tick beyond the limit with its UAV and quantity; a tick missing entries
    waits for them (or LATE_TICKS newer ticks); a judged tick is not judged again."""
    n, ticks = 3, 600
    a = TickAssembler(n, ticks)
    p = np.zeros((ticks + 1, n, 3))
    p[:, 1, 0], p[:, 2, 0] = 5.0, 10.0  # h = p_j - p_j+1 - l_j = 0 (R = I)
    p[250:260, 2, 0] += 150.0  # link 2->3 opens past the limit at ticks 250-259
    uav_p = p.copy()
    uav_p[50:60, 1, 2] += 120.0  # and UAV 2 leaves its VNF at ticks 50-59
    vnf = a.arrays[keys.VNF]
    vnf["p"][:], vnf["R"][:], vnf["s"][:] = p, np.eye(3), 15.0
    a.arrays[keys.UAV_STATE]["p"][:] = uav_p
    watch = LimitWatch(OFFSETS, DIVERGENCE_LIMIT_M)
    a.have[keys.VNF][:40] = a.have[keys.UAV_STATE][:40] = True
    a.last_state_tick = 39
    assert watch.scan(a) is None and watch.next_tick == 40
    a.have[keys.VNF][:300] = a.have[keys.UAV_STATE][:300] = True
    a.have[keys.VNF][200, 0] = False  # tick 200 misses VNF 1: judged once 200 are newer
    a.last_state_tick = 299
    k, j, quantity, value = watch.scan(a)
    assert (k, j, quantity, value) == (50, 2, "e", pytest.approx(120.0))
    assert watch.next_tick == 200  # up to the gap
    a.have[keys.VNF][200, 0] = True
    k, j, quantity, value = watch.scan(a)
    assert (k, j, quantity) == (250, 2, "h") and value == pytest.approx(150.0)
    a.have[keys.VNF][:] = a.have[keys.UAV_STATE][:] = True
    a.have[keys.VNF][320, 1] = False  # late: 200 newer ticks have a state
    a.last_state_tick = ticks
    assert watch.scan(a) is None and watch.next_tick == ticks + 1
    assert watch.scan(a) is None  # nothing new


def test_the_limit_watch_finds_the_first_vnf_speed_at_or_below_zero():
    """LimitWatch judges every VNF speed s of a tick that is in: the first tick with s <= 0
    (0 itself counts), the first such VNF of that tick (as tools/metrics.judge names it), a
    missing entry (NaN in the arrays) not judged; at one tick a limit comes first."""
    n, ticks = 3, 400
    a = TickAssembler(n, ticks)
    vnf = a.arrays[keys.VNF]
    vnf["p"][:] = 0.0
    vnf["p"][:, :, 0] = [0.0, 5.0, 10.0]
    vnf["R"][:] = np.eye(3)
    vnf["s"][:] = 15.0
    a.arrays[keys.UAV_STATE]["p"][:] = vnf["p"]
    vnf["s"][100, 1] = np.nan  # not in (a gap): not judged
    a.have[keys.UAV_STATE][:] = a.have[keys.VNF][:] = True
    a.have[keys.VNF][100, 1] = False
    vnf["s"][120, 2], vnf["s"][120, 1] = -3.0, 0.0  # VNF 2 is the first of tick 120 at <= 0
    a.last_state_tick = ticks
    watch = LimitWatch(OFFSETS, DIVERGENCE_LIMIT_M)
    assert watch.scan(a) == (120, 2, "s", 0.0)
    b = TickAssembler(n, ticks)  # the same tick with e beyond the limit: the limit first
    for kind in (keys.VNF, keys.UAV_STATE):
        for name, v in a.arrays[kind].items():
            b.arrays[kind][name][:] = v
        b.have[kind][:] = a.have[kind]
    b.arrays[keys.UAV_STATE]["p"][120, 0, 2] += 150.0
    b.last_state_tick = ticks
    assert LimitWatch(OFFSETS, DIVERGENCE_LIMIT_M).scan(b) == (120, 1, "e", pytest.approx(150.0))


def _run(tmp_path, agents: int, settings: list[str]):
    """``platoon run paper`` with ``agents`` and the scenario ``settings``: its exit status,
    stdout, stderr, metrics.json and the supervisor's log."""
    out = tmp_path / "run"
    sets = [a for s in settings for a in ("--set", s)]
    proc = platoon("run", "paper", "--agents", str(agents), *sets, "-q", "--no-plots",
                   "--no-monitor", "--out", str(out))  # fmt: skip
    try:
        code, stdout, err = finish(proc, 240)
    finally:
        kill_leftovers(out)
    path, log = out / "metrics.json", out / "logs" / "supervisor.log"
    metrics = json.loads(path.read_text()) if path.exists() else {}  # asserted by the caller
    return code, stdout, err, metrics, log.read_text() if log.exists() else ""


@pytest.mark.integration
def test_a_run_beyond_the_limit_ends_at_that_tick_as_the_sim_judges_it(tmp_path):
    """The distributed run of the diverging scenario ends soon after its |h| passes the limit
    (not at its last tick), with the outcome ``limit`` of the simulation's judgement: its
    quantity and link, its tick within a few ticks (the distributed run is not bit-equal: its
    agents see their predecessors through the bus), exit status 4 for both."""
    sc = load_scenario("paper", ["n_uavs=3", *LIMIT_SETS])
    sim = simulate(sc)
    want = judge(sim.stats, sim.recording, n_ticks=sc.n_ticks)
    assert want["outcome"] == "limit" and 100 < want["tick"] < sc.n_ticks // 2, want
    code, stdout, err, metrics, log = _run(tmp_path, 3, LIMIT_SETS)
    assert code == OUTCOME_EXIT["limit"] == want["exit_status"], err[-3000:]
    got = metrics["outcome"]
    assert (got["outcome"], got["quantity"], got["uav"]) == ("limit", want["quantity"], want["uav"])
    assert abs(got["tick"] - want["tick"]) <= 10, (got, want)
    ticks = metrics["distributed"]["ticks"]
    assert got["tick"] < ticks < sc.n_ticks + 1  # ended there, not at the last tick
    assert "beyond the limit at tick" in log and "ending the run" in log
    assert got["reason"] in stdout


@pytest.mark.integration
def test_run_no_record_starts_no_recorder_and_says_so(tmp_path):
    """--no-record: no recorder process; the outcome is the world's end (done, exit 0), in
    metrics.json with ``recorded`` false and in the summary, which says nothing was recorded."""
    out = tmp_path / "run"
    proc = run_paper(out, 2, 1, "--no-plots", "--no-record")
    try:
        code, stdout, err = finish(proc, 180)
    finally:
        kill_leftovers(out)
    assert code == 0, err[-3000:]
    roles = [p["role"] for p in json.loads((out / "processes.json").read_text())["processes"]]
    assert "recorder" not in roles and "world" in roles and "monitor" not in roles
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["recorded"] is False and metrics["outcome"]["outcome"] == "done"
    assert metrics["distributed"]["world"]["ticks"] == 101
    assert not (out / "timeseries.parquet").exists()
    assert "nothing recorded (--no-record)" in stdout and ": done" in stdout, stdout
    status = json.loads((out / "status.json").read_text())
    assert status["complete"] is True and status["recorded"] is False


@pytest.mark.integration
def test_a_run_whose_vnf_speed_goes_to_zero_ends_at_the_tick_the_sim_names(tmp_path):
    """The distributed run of the slowing scenario ends soon after VNF 1's speed goes below
    zero (not at its last tick), with the simulation's judgement word for word: the outcome
    ``vnf-speed``, its tick, UAV and value (2 agents in the default pattern fly as the
    simulation does), exit status 5 for both."""
    sc = load_scenario("paper", ["n_uavs=2", *SPEED_SETS])
    sim = simulate(sc)
    want = judge(sim.stats, sim.recording, n_ticks=sc.n_ticks)
    assert want["outcome"] == "vnf-speed" and 50 < want["tick"] < sc.n_ticks // 4, want
    assert sim.stats.finite.all()  # a speed, not a blow-up
    code, stdout, err, metrics, log = _run(tmp_path, 2, SPEED_SETS)
    assert code == OUTCOME_EXIT["vnf-speed"] == want["exit_status"], err[-3000:]
    got = metrics["outcome"]
    for name in ("outcome", "tick", "uav", "quantity", "reason", "exit_status"):
        assert got[name] == want[name], (name, got, want)
    assert got["value"] == pytest.approx(want["value"], abs=1e-9)
    ticks = metrics["distributed"]["ticks"]
    assert got["tick"] < ticks < sc.n_ticks + 1  # ended there, not at the last tick
    assert (
        f"the recorder: VNF 1 speed s = {want['value']:.3g} m/s <= 0 at tick {want['tick']}"
        f": ending the run" in log
    ), log[-3000:]
    assert want["reason"] in stdout
