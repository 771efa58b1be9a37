"""Outcomes of distributed runs (real processes over real Zenoh): a diverging scenario is named
and exits non-zero in ``platoon sim`` and ``platoon run``; an agent lost for good ends the run at
once with the "lost" outcome (or goes on with --on-lost continue, its follower in safe flight);
an agent frozen for 2 s at real-time pace costs the run about the stall bound, not its length.
Short scenarios, few agents; each run is bounded in time by the supervisor."""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest
from platoon.common.roles import OUTCOME_EXIT
from platoon.tools.cli import main as cli_main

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


def test_with_on_lost_continue_the_follower_flies_safe_flight(lost_runs):
    tmp, _, (code, m, wall) = lost_runs
    assert code == OUTCOME_EXIT["lost"] and "agent 2 lost" in m["outcome"]["reason"]
    assert m["distributed"]["ticks"] == 801 and not m["diverged"]
    log = (tmp / "continue" / "logs" / "agent-3.log").read_text()
    assert "safe-flight: enter" in log, log[-2000:]
    assert wall < 90.0, wall  # 8 s of simulated time at pace max: no crawl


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
