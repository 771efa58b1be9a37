"""Outcomes of distributed runs (real processes over real Zenoh): a diverging scenario is named
and exits non-zero in ``platoon sim`` and ``platoon run``; an agent lost for good ends the run at
once with the "lost" outcome (or goes on with --on-lost continue, its follower in safe flight);
an agent frozen for 2 s at real-time pace costs the run about the stall bound, not its length.
Short scenarios, few agents; each run is bounded in time by the supervisor."""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from platoon.common.roles import OUTCOME_EXIT
from platoon.tools.cli import main as cli_main
from waiting import wait_until

pytestmark = pytest.mark.integration

BASE = ["-q", "--no-plots", "--set", "n_uavs=3"]


def platoon_run(out: Path, *args: str) -> tuple[int, dict, float]:
    """(exit status, metrics.json, wall time [s]) of ``platoon run paper ARGS``."""
    t0 = time.monotonic()
    code = cli_main(["run", "paper", "--out", str(out), "--no-monitor", *BASE, *args])
    wall = time.monotonic() - t0
    metrics = json.loads((out / "metrics.json").read_text())
    return code, metrics, wall


def faults_file(tmp_path: Path, body: str) -> str:
    path = tmp_path / "faults.toml"
    path.write_text("seed = 0\n" + body)
    return str(path)


def test_a_diverging_scenario_is_named_and_fails_in_sim_and_run(tmp_path, capsys):
    """vnf_gains.k_h=300 (accepted by the config, unstable for Euler at dt 0.01)."""
    sets = ["--set", "vnf_gains.k_h=300", "--set", "duration=3"]
    code = cli_main(["sim", "paper", "--out", str(tmp_path / "sim"), *BASE, *sets])
    sim = json.loads((tmp_path / "sim" / "metrics.json").read_text())["outcome"]
    assert code != 0 and code == sim["exit_status"] == OUTCOME_EXIT[sim["outcome"]]
    assert sim["outcome"] in ("non-finite", "limit", "vnf-speed")
    assert sim["tick"] is not None and sim["uav"] is not None and sim["quantity"]
    assert "outcome: diverged" in capsys.readouterr().out
    code, m, _ = platoon_run(tmp_path / "run", *sets)
    run = m["outcome"]
    assert code != 0 and code == run["exit_status"]
    assert run["outcome"] in ("non-finite", "limit", "vnf-speed"), run
    assert "diverged" in run["reason"] and "agent" in run["reason"]
    assert m["diverged"] is True


@pytest.fixture(scope="module")
def lost_runs(tmp_path_factory):
    """Agent 2 of 3 killed at t = 2 s with --max-restarts 0: once stopping at the loss
    (the default), once going on without it."""
    tmp = tmp_path_factory.mktemp("lost")
    faults = faults_file(tmp, '[[process]]\nkind = "kill"\ntarget = "agent/2"\nat = 2.0\n')
    common = ["--faults", faults, "--max-restarts", "0", "--set", "duration=8"]
    stop = platoon_run(tmp / "stop", *common)
    go_on = platoon_run(tmp / "continue", *common, "--on-lost", "continue")
    return tmp, stop, go_on


@pytest.mark.slow  # two 8 s runs at pace max (the fixture): 35-75 s
def test_a_lost_agent_ends_the_run_at_once(lost_runs):
    tmp, (code, m, wall), _ = lost_runs
    assert code == OUTCOME_EXIT["lost"] == m["outcome"]["exit_status"]
    assert m["outcome"]["reason"].startswith("agent 2 lost at tick ")
    assert "the platoon split" in m["outcome"]["reason"]
    world = m["distributed"]["world"]
    assert world["ended_by"] == "supervisor" and world["ticks"] < 801  # before its last tick
    # at once: within a second (100 ticks of the 200 ticks a second the world runs) of the kill
    assert world["ticks"] <= 200 + 100 + 50, world["ticks"]
    assert not m["diverged"]
    # did not crawl: the whole run, start-up included, well under the minutes of a crawl
    assert wall < 90.0, wall


@pytest.mark.slow
def test_with_on_lost_continue_the_follower_flies_safe_flight(lost_runs):
    tmp, _, (code, m, wall) = lost_runs
    assert code == OUTCOME_EXIT["lost"] and "agent 2 lost" in m["outcome"]["reason"]
    assert m["distributed"]["ticks"] == 801 and not m["diverged"]
    log = (tmp / "continue" / "logs" / "agent-3.log").read_text()
    assert "safe-flight: enter" in log, log[-2000:]
    assert wall < 90.0, wall  # 8 s of simulated time at pace max: no crawl


@pytest.mark.slow  # two 6 s runs at real-time pace: 35-70 s
def test_an_agent_frozen_for_2_s_costs_about_the_stall_bound(tmp_path):
    """Real-time pace: the world waits for the frozen agent up to the stall bound (1 s), then
    holds its commands; back from the freeze it catches up. Compared with a clean run's time on
    the world's clock (start-up excluded): a few seconds at most, not the 100 s of a stall."""
    freeze = '[[process]]\nkind = "freeze"\ntarget = "agent/2"\nat = 2.0\nduration = 2.0\n'
    common = ["--pace", "realtime", "--set", "duration=6", "--set",
              "information.pattern=previous-tick"]  # fmt: skip
    _, clean, _ = platoon_run(tmp_path / "clean", *common, "--faults", faults_file(tmp_path, ""))
    code, frozen, _ = platoon_run(
        tmp_path / "frozen", *common, "--faults", faults_file(tmp_path, freeze)
    )
    assert code == 0 and not frozen["diverged"], frozen["outcome"]
    dt_clean = clean["distributed"]["world"]["wall_s"]
    dt_frozen = frozen["distributed"]["world"]["wall_s"]
    assert dt_frozen <= dt_clean + 3.0, (dt_clean, dt_frozen)
    assert frozen["distributed"]["world"]["stalled"].get("2", 0) >= 1


# 25 agents, the paper's platoon: live at real-time pace under a terminal (tmux), q, Ctrl-C

N_PAPER = 25
ROOT = Path(__file__).resolve().parents[1]


def tmux_run(tmp_path: Path, name: str, pattern: str, *, quit_at_tick: int | None):
    """``platoon run paper --agents 25 --pace realtime --operator keyboard`` (10 s) in a tmux
    terminal: the left arrow held for a while once the world ticks, and ``q`` at
    ``quit_at_tick`` (None: flown to the end). Returns (exit status, screen, metrics, out)."""
    from test_operator_station import Tmux  # noqa: PLC0415 (the harness of the station tests)

    if shutil.which("tmux") is None:
        pytest.skip("tmux is not installed (apt-get install tmux)")
    out = tmp_path / name
    duration = 10.0
    n_ticks = int(round(duration / 0.01))
    cmd = (
        f"cd {ROOT} && env PYTHONUNBUFFERED=1 {sys.executable} -m platoon.tools.cli run paper "
        f"--agents {N_PAPER} --pace realtime --operator keyboard --set duration={duration:g} "
        f"--set information.pattern={pattern} --no-monitor --no-plots --out {out}; "
        "echo RUN-EXIT=$?; sleep 120"
    )
    tmux = Tmux(f"platoon-live-{os.getpid()}-{name}")
    bar = re.compile(rf"(\d+)/{n_ticks + 1}")

    def tick() -> int:
        found = bar.findall(tmux.screen())
        return int(found[-1]) if found else -1

    def exited() -> str | None:
        shown = tmux.screen()
        return shown if "RUN-EXIT=" in shown else None

    try:
        tmux.start(cmd)
        wait_until(lambda: tick() >= 100, 240.0, "the world to fly", step=0.2)
        for k in range(100, 300, 10):  # the left arrow held by repetition, ticks 100-300
            wait_until(lambda k=k: tick() >= k, 120.0, f"tick {k}", step=0.05)
            tmux.keys("Left")
        if quit_at_tick is not None:
            wait_until(lambda: tick() >= quit_at_tick, 120.0, f"tick {quit_at_tick}", step=0.05)
            tmux.keys("q")
        screen = wait_until(exited, 240.0, "the run to end", step=0.2)
    finally:
        tmux.kill()
    code = int(re.search(r"RUN-EXIT=(\d+)", screen).group(1))
    metrics = json.loads((out / "metrics.json").read_text())
    return code, screen, metrics, out


def no_live_command_held(metrics: dict) -> None:
    world = metrics["distributed"]["world"]
    assert world["deadline_misses"] == {} and world["stalled"] == {}, world
    assert not world["hard_deadline"]


@pytest.mark.slow
@pytest.mark.parametrize("pattern", ["chain", "previous-tick"])
def test_25_agents_live_at_real_time_hold_no_command(tmp_path, pattern):
    """Overload is not a fault: 25 agents at --pace realtime (which this machine may not keep)
    hold no command of a live agent, diverge in nothing, and the summary prints the world's
    achieved real-time factor and lag. Chain flies the 10 s through; previous-tick is ended by
    the operator's q at 5 s: exit status 0, the run folder complete."""
    quit_at = 500 if pattern == "previous-tick" else None
    code, screen, m, out = tmux_run(tmp_path, pattern, pattern, quit_at_tick=quit_at)
    assert code == 0, screen
    no_live_command_held(m)
    assert not m["diverged"] and m["outcome"]["outcome"] in ("done", "operator"), m["outcome"]
    assert re.search(r"real-time factor \d+\.?\d*x \(lag p99 \d", screen), screen
    rtf = m["distributed"]["world"]["real_time_factor"]
    print(f"\n{pattern}: achieved real-time factor {rtf}, lag {m['distributed']['world']['lag_s']}")
    if quit_at is not None:
        assert m["outcome"]["outcome"] == "operator", m["outcome"]
        assert m["distributed"]["world"]["ended_by"] == "leader"
        assert quit_at <= m["distributed"]["ticks"] < 1001
        for name in ("config.toml", "timeseries.parquet", "metrics.json", "processes.json"):
            assert (out / name).exists(), name
    else:
        assert m["outcome"]["outcome"] == "done" and m["distributed"]["ticks"] == 1001


@pytest.mark.slow
def test_ctrl_c_at_25_agents_stops_every_process_by_itself_within_5_s(tmp_path):
    """SIGINT to platoon run with 25 agents flying: every process leaves through its own
    signal handling (the supervisor's log names none it had to SIGKILL; none exited -9), the
    supervisor within its 5 s bound (plus a second for its own interpreter), and the summary
    says only "stopped by the user"."""
    out = tmp_path / "run"
    argv = [sys.executable, "-m", "platoon.tools.cli", "run", "paper", "--agents",
            str(N_PAPER), "--set", "duration=60", "--no-monitor", "--no-plots", "-q",
            "--out", str(out)]  # fmt: skip
    proc = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)  # fmt: skip
    try:
        log = out / "logs" / "supervisor.log"
        wait_until(lambda: log.exists() and "processes ready" in log.read_text(), 240.0,
                   "every process to be ready", step=0.2)  # fmt: skip
        world = out / "logs" / "world.log"
        wait_until(lambda: "are up" in world.read_text(), 60.0, "the world to fly", step=0.1)
        t0 = time.monotonic()
        proc.send_signal(signal.SIGINT)
        text, _ = proc.communicate(timeout=30)
        took = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, text
    sup = log.read_text()
    assert "SIGKILL" not in sup, sup[-3000:]
    doc = json.loads((out / "processes.json").read_text())
    codes = {p["role"]: p["exit_code"] for p in doc["processes"]}
    assert all(c is not None and c != -9 for c in codes.values()), codes
    assert took <= 6.0, took
    summary = [line for line in text.splitlines() if line.startswith("run folder:")]
    assert len(summary) == 1 and summary[0].endswith("stopped by the user"), text[-2000:]
    assert "diverged=" not in text and "status" not in summary[0]


def test_a_web_run_ends_once_the_world_has_ended(tmp_path):
    """platoon run --web: the monitor's web viewer serves until stopped, and the supervisor
    stops it once its recording is written instead of waiting for it (the run used to sit at
    "waiting for the recorder" until Ctrl-C)."""
    out = tmp_path / "run"
    argv = [sys.executable, "-m", "platoon.tools.cli", "run", "paper", "--agents", "2", "--set",
            "duration=2", "--web", "--no-plots", "-q", "--out", str(out)]  # fmt: skip
    proc = subprocess.run(argv, cwd=ROOT, stdin=subprocess.DEVNULL, capture_output=True,
                          text=True, timeout=240)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "stopping its web viewer" in (out / "logs" / "supervisor.log").read_text()
    assert (out / "monitor.json").exists() and (out / "metrics.json").exists()
