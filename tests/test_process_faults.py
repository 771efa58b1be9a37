"""Process faults executed by ``platoon run`` (real processes over real Zenoh): a killed agent is
restarted and rejoins, and the platoon re-converges; a killed leader leaves the platoon in safe
level flight. Bounded in time; the supervisor tears everything down."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tools.cli import main as cli_main
from tools.timeseries import read_timeseries

pytestmark = pytest.mark.integration


def run_with(tmp_path, faults: str, *sets: str) -> tuple[int, dict, object]:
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
    code = cli_main(args)
    metrics = json.loads((out / "metrics.json").read_text())
    return code, metrics, out


def test_killed_agent_12_is_restarted_rejoins_and_the_platoon_reconverges(tmp_path):
    faults = """
seed = 0
[[process]]
kind = "kill"
target = "agent/12"
at = 8.0
[receiver]
policy = "propagate"
staleness_ticks = 100
"""
    code, m, out = run_with(tmp_path, faults, "n_uavs=13", "duration=30", "operator.segments=[]")
    assert code == 0
    procs = json.loads((out / "processes.json").read_text())
    agent12 = [p for p in procs["processes"] if p["role"] == "agent/12"][0]
    assert len(agent12["restarts"]) >= 1
    assert m["process_faults"][0]["target"] == "agent/12"
    assert not m["diverged"]
    # re-converged: the final window within the no-fault thresholds of the paper scenario
    assert m["final"]["h_max"] < 1e-3 and m["final"]["e_max"] < 1e-3


def test_killed_leader_leaves_the_platoon_in_level_flight(tmp_path):
    faults = """
seed = 0
[[process]]
kind = "kill"
target = "leader"
at = 2.0
[receiver]
policy = "propagate"
staleness_ticks = 50
"""
    # the operator climbs and turns from t = 1 s on; the leader dies in the middle of it
    climb = "operator.segments=[{start=1.0, end=30.0, ramp=0.5, u=[0.0, 0.15, -0.1]}]"
    code, m, out = run_with(tmp_path, faults, "n_uavs=3", "duration=20", climb)
    assert code == 0 and not m["diverged"]
    rec = read_timeseries(out / "timeseries.parquet")
    R = rec.vnf_R[-1, 0]  # the forefront VNF at the end
    climb_angle = np.degrees(np.arcsin(-R[2, 0]))
    bank = np.degrees(np.arctan2(R[2, 1], R[2, 2]))
    assert abs(climb_angle) < 0.5 and abs(bank) < 0.5
    speeds = rec.vnf_s[-200:, 0]
    assert np.ptp(speeds) < 0.01  # constant speed
    assert m["final"]["h_max"] < 1e-2
