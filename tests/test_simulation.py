"""The in-process simulation against the paper (Sec. IV, docs/CONVENTIONS.md "The paper's
scenario, implemented"), the information patterns, reproducibility, and ``platoon sim``."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
from platoon.model.envelope import report as envelope_report
from platoon.model.scenario import load_scenario
from platoon.model.tick import save_initial_state
from platoon.tools.cli import main as cli_main
from platoon.tools.metrics import compute_metrics
from platoon.tools.simulation import run


def metrics_of(scenario, result):
    return compute_metrics(result.stats, duration=scenario.duration, wall_s=result.wall_s)


@pytest.fixture(scope="module")
def paper_chain():
    sc = load_scenario("paper")
    result = run(sc, record=False)
    return sc, result, metrics_of(sc, result)


@pytest.mark.slow
@pytest.mark.parallel
def test_paper_scenario_chain_reproduces_the_paper(paper_chain):
    _, _, m = paper_chain
    assert not m["diverged"]
    assert m["manoeuvres"]["h_max"] < 0.03
    assert m["manoeuvres"]["e_max"] < 0.02
    assert m["final"]["h_max"] < 1e-3
    assert m["final"]["e_max"] < 1e-3
    assert m["final"]["v_side_max"] < 0.05
    # docs/CONVENTIONS.md: |h| decays at k_h = 0.5 1/s, about 0.14 m left at t = 5 s
    assert m["transient"]["h_max"] == pytest.approx(1.0, abs=1e-6)


@pytest.mark.slow
@pytest.mark.parallel
def test_paper_scenario_h_at_5s_matches_designed_decay(paper_chain):
    sc, result, _ = paper_chain
    k5 = int(round(5.0 / sc.dt))
    assert 0.10 < result.stats.h_max[k5] < 0.18
    assert result.stats.e_max[k5] < 0.01


@pytest.mark.slow
@pytest.mark.parallel
def test_leader_turning_east_stays_converged():
    """Erratum E1: with the printed (14) a platoon heading east diverges (|h| ~ e^{0.5 t})."""
    sc = load_scenario("east")
    result = run(sc, record=False)
    m = metrics_of(sc, result)
    heading = result.final.vnf.R[0][:, 0]
    assert heading[1] > 0.9  # the leader flies east
    assert not m["diverged"]
    assert m["final"]["h_max"] < 1e-3 and m["final"]["e_max"] < 1e-3


LEVEL = ["operator.segments=[]", "duration=20", "n_uavs=10"]


def test_previous_tick_without_predictor_shows_the_V_tau_bias():
    sc = load_scenario("paper", [*LEVEL, "information.pattern=previous-tick"])
    result = run(sc)
    h = np.linalg.norm(result.recording.h[-1], axis=1)
    bias = sc.initial.speed * sc.dt  # V tau = 0.15 m per link
    np.testing.assert_allclose(h, bias, rtol=0.02)


@pytest.mark.slow
@pytest.mark.parallel
def test_previous_tick_with_predictor_removes_the_bias():
    sc = load_scenario("paper", ["information.pattern=previous-tick", "information.predictor=true"])
    m = metrics_of(sc, run(sc, record=False))
    assert not m["diverged"]
    assert m["final"]["h_max"] < 5e-3


def test_link_delay_ticks_scale_the_bias():
    sc = load_scenario("paper", [*LEVEL, "information.link_delay_ticks=2"])
    h = np.linalg.norm(run(sc).recording.h[-1], axis=1)
    np.testing.assert_allclose(h, 2 * sc.initial.speed * sc.dt, rtol=0.02)


def test_same_seed_same_run_other_seed_other_run():
    a, b, c = (
        run(load_scenario("paper", ["duration=1", "n_uavs=4", *seed]), record=False).stats
        for seed in ([], [], ["seed=2"])
    )
    np.testing.assert_array_equal(a.h_max, b.h_max)
    assert not np.array_equal(a.h_max, c.h_max)


def test_initial_state_file_reproduces_a_run(tmp_path):
    sc = load_scenario("paper", ["duration=1", "n_uavs=4"])
    first = run(sc)
    path = tmp_path / "init.npz"
    save_initial_state(path, first.initial)
    again = run(load_scenario("paper", ["duration=1", "n_uavs=4", f'initial.file="{path}"']))
    np.testing.assert_array_equal(first.recording.uav_p, again.recording.uav_p)


def test_single_uav_flies():
    sc = load_scenario("paper", ["n_uavs=1", "duration=8", "operator.segments=[]"])
    result = run(sc, record=False)
    assert not metrics_of(sc, result)["diverged"]
    assert result.stats.e_max[-1] < 1e-4 and result.stats.h_max.max() == 0.0


def test_cli_sim_writes_the_run_folder(tmp_path):
    out = tmp_path / "run"
    code = cli_main(
        ["sim", "paper", "--out", str(out), "-q", "--set", "n_uavs=3", "--set", "duration=6"]
    )
    assert code == 0
    written = ["config.toml", "initial_state.npz", "timeseries.parquet", "metrics.json"]
    for name in [*written, "h.png", "e.png", "v_side.png"]:
        assert (out / name).stat().st_size > 0, name
    m = json.loads((out / "metrics.json").read_text())
    for window in ["transient", "manoeuvres", "final"]:
        assert set(m[window]) >= {"h_max", "h_rms", "e_max", "e_rms", "v_side_max"}
    flight = {"diverged", "thrust_min", "thrust_max", "alpha_max_deg", "body_rate_max"}
    assert flight | {"wall_s", "sim_s", "real_time_factor"} <= set(m)
    # the resolved config reproduces the run
    again = tmp_path / "again"
    assert cli_main(["sim", str(out / "config.toml"), "--out", str(again), "-q", "--no-plots"]) == 0
    assert json.loads((again / "metrics.json").read_text())["final"] == m["final"]


def test_cli_refuses_bad_settings(capsys):
    assert cli_main(["sim", "paper", "-q", "--set", "formation.offset=[-1.0, 0.0, 0.0]"]) == 2
    assert "formation.offset" in capsys.readouterr().err
    assert cli_main(["sim", "paper", "-q", "--set", "dt=0.05"]) == 2
    assert "dt" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli_main(["sim"])


def test_cli_sweep_is_wired_and_refuses_a_bad_grid(capsys):
    assert cli_main(["sweep", "paper", "--grid", "delay=x"]) == 2
    assert "delay" in capsys.readouterr().err


def _final_states() -> dict[str, np.ndarray]:
    """VNF and airframe states after 50 ticks of 4 UAVs, chain and previous-tick + predictor."""
    out = {}
    for pattern in ("chain", "previous-tick"):
        sc = load_scenario("paper", ["n_uavs=4", "duration=0.5", f'information.pattern="{pattern}"',
                                     "information.predictor=true"])  # fmt: skip
        final = run(sc, record=False).final
        out[pattern] = np.concatenate([final.vnf.p.ravel(), final.vnf.R.ravel(),
                                       final.uav.p.ravel(), final.uav.R.ravel()])  # fmt: skip
    return out


_UNCOMPILED_RUN = (
    "import sys, numpy as np, test_simulation as t; np.savez(sys.argv[1], **t._final_states())"
)


@pytest.mark.slow
@pytest.mark.parallel
def test_the_uncompiled_law_gives_the_same_numbers(tmp_path):
    """NUMBA_DISABLE_JIT=1 (to debug the law in plain Python) runs the same arithmetic: the
    states after 50 ticks agree with the compiled run's to round-off, in both patterns."""
    env = dict(os.environ, NUMBA_DISABLE_JIT="1")
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [os.path.dirname(__file__),
                                                      env.get("PYTHONPATH")]))  # fmt: skip
    out = tmp_path / "uncompiled.npz"
    subprocess.run([sys.executable, "-c", _UNCOMPILED_RUN, str(out)], env=env, check=True)
    compiled = _final_states()
    with np.load(out) as plain:
        for pattern, x in compiled.items():
            np.testing.assert_allclose(plain[pattern], x, rtol=0, atol=1e-11)


@pytest.mark.slow
@pytest.mark.parallel
def test_paper_run_after_the_transient_flags_exactly_alpha_beta_and_thrust(paper_chain):
    """The flight envelope (model/envelope.py) of the paper's mission at its gains, 5-80 s: the
    airspeed never falls below stall and the body rate stays under PX4's default, but the
    longitudinal loop takes the angle of attack to 13.7 deg (past the 12 deg linear range), the
    lateral loops sideslip the trailing UAVs up to 38.8 deg, and the law commands thrust from
    -13.8 N (a propeller cannot) to 21.0 N (above the 16.9 N of a thrust-to-weight ratio of 1)."""
    sc, result, m = paper_chain
    rep = envelope_report(result.envelope, sc.envelope, sc.dt)
    after = rep["after"]
    assert rep["from_s"] == 5.0
    assert after["stall"] == {"count": 0} and after["body_rate"] == {"count": 0}
    assert after["alpha"]["worst_value"] == pytest.approx(13.7, abs=0.05)
    assert 41.0 <= after["alpha"]["worst_t"] <= 50.0  # the longitudinal loop
    assert after["beta"]["worst_value"] == pytest.approx(38.8, abs=0.05)
    assert after["thrust"]["worst_value"] == pytest.approx(-13.8, abs=0.05)
    assert m["thrust_max"] == pytest.approx(21.0, abs=0.05)
    assert not m["diverged"]  # outside the envelope is not diverged
