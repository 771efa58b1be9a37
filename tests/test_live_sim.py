"""Live flight in one process (tools/live_sim.py, ``platoon sim --pace ... --operator ...``):
the pacing and its late ticks, the live path stepping the same model as ``platoon sim``, a live
operator's session recorded and replayed exactly, the operator's quit, the dashboard fed from
the simulation, and 100 UAVs at real-time pace with no tick late."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
from dataclasses import fields
from pathlib import Path

import numpy as np
import pytest
from platoon.model.operator import command, load_trace, operator_from_config
from platoon.model.scenario import load_scenario
from platoon.tools import cli
from platoon.tools.live_sim import KEYBOARD, SCRIPT, LiveOptions, Pacer, fly, open_dashboard
from platoon.tools.recording import Recording
from platoon.tools.simulation import run as sim_run
from test_monitor import Proc, assert_matches_recording, read_rrd

ROOT = Path(__file__).resolve().parents[1]


def scenario(n: int = 3, duration: float = 0.5, *more: str):
    return load_scenario("paper", [f"n_uavs={n}", f"duration={duration}", *more])


def assert_same_rows(a: Recording, b: Recording, rows: int) -> None:
    for f in fields(Recording):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray):
            np.testing.assert_array_equal(x[:rows], y[:rows], err_msg=f.name)


class FakeClock:
    """A wall clock that advances only when told (by the work of a tick, or by sleeping)."""

    def __init__(self) -> None:
        self.now = 100.0
        self.slept: list[float] = []

    def __call__(self) -> float:
        return self.now

    def sleep(self, s: float) -> None:
        self.slept.append(s)
        self.now += s


def test_the_pacer_sleeps_to_each_slot_and_counts_an_overrun_as_late():
    clock = FakeClock()
    p = Pacer(0.01, clock=clock, sleep=clock.sleep)
    p.begin()
    for work in (0.002, 0.004, 0.025, 0.003, 0.001):  # the third tick overruns its slot by 15 ms
        clock.now += work
        over = p.done()
        assert (over is not None) == (work > 0.01)
    assert p.late == 1 and p.worst_over_s == pytest.approx(0.015)
    # before it, each tick slept to the end of its slot; after it, the next slot starts when it
    # ended: the simulated clock is 15 ms behind the wall clock from there on
    np.testing.assert_allclose(clock.slept, [0.008, 0.006, 0.007, 0.009])
    assert p.lag_s == pytest.approx(0.015)
    assert p.ticks == 5 and p.real_time_factor(0.01) == pytest.approx(0.05 / 0.065)
    fig = p.figures(0.01)
    assert fig["late_ticks"] == 1 and fig["tick_budget_ms"] == pytest.approx(10.0)
    assert fig["tick_ms"]["max"] == pytest.approx(25.0)


def test_a_live_run_steps_the_same_model_as_platoon_sim(tmp_path):
    """Paced (200x here, so the test is quick) or not, the live run's states are platoon sim's,
    bit for bit."""
    sc = scenario(4, 0.5, "wind.turbulence_sigma=0.5")
    live = fly(sc, LiveOptions(pace=200.0), out=tmp_path)
    ref = sim_run(sc)
    assert live.ended == "completed" and live.last_tick == sc.n_ticks
    assert_same_rows(live.result.recording, ref.recording, sc.n_ticks + 1)
    assert live.pacing["ticks"] == sc.n_ticks + 1 and live.pacing["pace"] == pytest.approx(200.0)


class Pilot:
    """A scripted person at the station: full left yaw from 0.1 s to 0.3 s, a climb after it,
    and q at tick ``quit_at``; the status lines it was shown."""

    name = "keyboard"

    def __init__(self, quit_at: int) -> None:
        self.quit_at = quit_at
        self.lines: list[str] = []

    def poll(self, tick: int, t: float) -> tuple[np.ndarray, bool]:
        target = np.zeros(3)
        if 0.1 <= t < 0.3:
            target[1] = 0.3
        elif t >= 0.3:
            target[2] = -0.15
        return target, tick >= self.quit_at

    def show(self, line: str) -> None:
        self.lines.append(line)


def test_a_person_flies_quits_and_the_recorded_session_replays_exactly(tmp_path):
    sc = scenario(3, 2.0)
    pilot = Pilot(quit_at=60)
    trace = tmp_path / "operator_trace.csv"
    options = LiveOptions(pace=None, operator=KEYBOARD, record=trace, status_period_s=0.0)
    live = fly(sc, options, out=tmp_path, source=pilot)
    # q ends the run at its tick: what was flown is there, nothing after
    assert live.ended == "quit" and live.last_tick == 60
    rec = live.result.recording
    assert rec.n_rows == 61 and np.all(np.isfinite(rec.uav_p))
    assert pilot.lines and "in process" in pilot.lines[-1] and "t    0.60 s" in pilot.lines[-1]
    # the operator's commands are in the trace, one row per tick, with their derivatives
    op = load_trace(trace)
    assert len(op.t) == 61 and op.u_dot is not None
    assert np.ptp(op.u[:, 1]) > 0.05  # the yaw the pilot held (smoothed by the stick filter)
    # replayed by platoon sim (a trace operator), the flight is the same, bit for bit
    replay = sim_run(scenario(3, 0.6, "operator.kind=trace", f"operator.file={trace}",
                              "operator.segments=[]"))  # fmt: skip
    assert_same_rows(rec, replay.recording, 61)
    # and it is not the scenario's own mission
    scripted = sim_run(scenario(3, 0.6)).recording
    assert not np.array_equal(rec.vnf_p[60], scripted.vnf_p[60])


def test_a_stop_ends_the_run_at_its_tick(tmp_path):
    sc = scenario(3, 5.0)
    stop = threading.Event()
    lines: list[str] = []

    def show(line: str) -> None:
        lines.append(line)
        if len(lines) == 3:
            stop.set()

    live = fly(sc, LiveOptions(pace=None, status_period_s=0.0), out=tmp_path, show=show, stop=stop)
    assert live.ended == "stopped" and live.last_tick == 2
    assert live.result.recording.n_rows == 3


def test_the_live_dashboard_records_every_tick(tmp_path):
    sc = scenario(3, 0.6, "wind.turbulence_sigma=0.5")
    options = LiveOptions(pace=None, flush_s=0.0)
    dash = open_dashboard(sc, tmp_path, None, options)
    live = fly(sc, options, out=tmp_path, dashboard=dash)
    dash.close()
    rrd = read_rrd(tmp_path / "monitor.rrd")
    assert_matches_recording(rrd, live.result.recording, range(sc.n_ticks + 1))
    texts = [t for _, _, t in rrd.texts]
    assert any(t.startswith("live flight in one process") for t in texts), texts
    assert any(t.startswith("the run is complete") for t in texts), texts
    assert sorted(rrd.series("platoon/world/rtf")) and sorted(rrd.series("platoon/world/lag"))


def test_late_ticks_are_counted_and_said(tmp_path, capsys):
    """At 2000x (5 us a tick) every tick is late: the summary and metrics.json say how many."""
    out = tmp_path / "run"
    argv = ["sim", "paper", "--set", "n_uavs=3", "--set", "duration=0.2", "--pace", "2000x"]
    code = cli.main([*argv, "--no-plots", "-q", "--out", str(out)])
    assert code == 0
    live = json.loads((out / "metrics.json").read_text())["live"]
    assert live["late_ticks"] >= 15 and live["ticks"] == 21 and live["lag_s"] > 0
    printed = capsys.readouterr().out
    assert f"{live['late_ticks']} late ticks" in printed, printed
    assert "live: completed at t=0.20 s" in printed


def test_the_non_live_sim_is_unchanged(tmp_path, capsys):
    """Without --pace, a live operator, --web or --viewer, platoon sim is the batch run: no
    'live' section, no live line, no dashboard."""
    out = tmp_path / "run"
    code = cli.main(["sim", "paper", "--set", "n_uavs=3", "--set", "duration=0.2", "--no-plots",
                     "-q", "--out", str(out)])  # fmt: skip
    assert code == 0
    assert "live" not in json.loads((out / "metrics.json").read_text())
    assert "live:" not in capsys.readouterr().out
    assert not (out / "monitor.rrd").exists()


def test_a_live_operator_needs_a_source(tmp_path):
    with pytest.raises(ValueError, match="needs an input source"):
        fly(scenario(), LiveOptions(pace=1.0, operator=KEYBOARD), out=tmp_path)
    with pytest.raises(ValueError, match="pace"):
        LiveOptions(pace=0.0, operator=SCRIPT)


LIVE_ATTEMPTS = 3  # runs of the 100-UAV live flight at most (its docstring)


@pytest.mark.slow
def test_100_uavs_fly_live_at_real_time_with_no_tick_late(tmp_path):
    """``platoon sim paper --pace realtime --operator trace:FILE`` with 100 UAVs for 20 s: no
    tick overruns its 10 ms slot (the issue's bound), and the run says so.

    A tick's work is about 1 ms, 2-3 ms where a chunk of statistics is reduced. The virtual
    machine's host can stall its CPU for 20-200 ms at a time, which the guest sees as the
    process's own CPU time (docs/PERFORMANCE.md, the host's stalls): such a stall makes a tick
    late whatever the program does, at a random tick. A tick that the program makes late (a
    first call's compilation or cache load, a slow pass) is late in every run. So the flight
    is flown up to LIVE_ATTEMPTS times, and the test passes at the first with no tick late; it
    fails if every one has a late tick."""
    trace = tmp_path / "paper_trace.csv"
    sc = load_scenario("paper")
    op = operator_from_config(sc.operator)
    rows = ["t,u1,u2,u3,du1,du2,du3"]
    for k in range(0, 2001, 5):
        u, du = command(op, k * sc.dt)
        rows.append(",".join(repr(float(v)) for v in (k * sc.dt, *u, *du)))
    trace.write_text("\n".join(rows) + "\n")
    argv = "-m platoon.tools sim paper --set n_uavs=100 --set duration=20 --pace realtime"
    argv += f" --operator trace:{trace} --no-plots -q --out"
    attempts = []
    for attempt in range(LIVE_ATTEMPTS):
        out = tmp_path / f"run-{attempt}"
        done = subprocess.run(
            [sys.executable, *argv.split(), str(out)],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert done.returncode == 0, done.stdout + done.stderr
        live = json.loads((out / "metrics.json").read_text())["live"]
        print(f"\nFIGURES live 100 UAVs, run {attempt + 1}: {json.dumps(live)}")
        assert live["ticks"] == 2001 and live["ended"] == "completed"
        assert f"{live['late_ticks']} late ticks" in done.stdout  # the run says it
        attempts.append(live)
        if live["late_ticks"] == 0:
            break
    assert attempts[-1]["late_ticks"] == 0, attempts


@pytest.mark.integration
def test_web_prints_the_viewers_url_in_the_terminal(tmp_path):
    """``platoon sim --web`` prints the viewer's URL before it flies, serves it after the run
    until the end of its input (here at once) and exits with the run's status; ``platoon run
    --web`` prints the URL the monitor serves (it is stopped once it has)."""
    sim = Proc(sys.executable, "-m", "platoon.tools", "sim", "paper", "--set", "n_uavs=2",
               "--set", "duration=0.3", "--pace", "5x", "--web", "--no-plots", "-q",
               "--out", str(tmp_path / "sim"))  # fmt: skip
    try:
        url = sim.wait_for("web viewer: ", 60).split()[-1]
        assert url.startswith("http://127.0.0.1:") and "?url=rerun%2Bhttp" in url
        sim.wait_for("serving ", 60)
        assert sim.popen.wait(30) == 0, "\n".join(sim.lines)
    finally:
        sim.stop()
    assert any(ln.startswith("live: completed") for ln in sim.lines), sim.lines
    assert (tmp_path / "sim" / "monitor.rrd").exists()

    run = Proc(sys.executable, "-m", "platoon.tools", "run", "paper", "--set", "n_uavs=2",
               "--set", "duration=0.3", "--web", "--no-plots", "-q",
               "--out", str(tmp_path / "run"))  # fmt: skip
    try:
        url = run.wait_for("web viewer: ", 90).split()[-1]
        assert url.startswith("http://127.0.0.1:") and "?url=rerun%2Bhttp" in url
    finally:
        run.stop()
