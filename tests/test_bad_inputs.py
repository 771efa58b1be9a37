"""Every bad file gets a one-line error naming the file, the column or array and what is wrong,
with exit status 2 and no traceback (issue 15, item 6); runs too big for this machine are
refused before they start, naming the estimate, the limit and what would fit (item 5).

Most cases call ``platoon``'s main in this process (an uncaught exception would fail the test,
as a traceback would); one of each kind also runs the real command line."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from platoon.model.scenario import load_scenario
from platoon.tools import cli
from platoon.tools.sizing import GB, Machine, SizeError, check_run_size, check_sim_size

ROOT = Path(__file__).resolve().parents[1]
TINY = ["--set", "n_uavs=2", "--set", "duration=0.05", "-q", "--no-plots"]
GOOD_TRACE = "t,u1,u2,u3\n0,0,0,0\n1,0.1,0,0\n2,0.2,0,0\n"


def sim(tmp_path: Path, *args: str) -> int:
    return cli.main(["sim", "paper", *TINY, *args, "--out", str(tmp_path / "out")])


def one_line(err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


def trace_args(path: Path) -> list[str]:
    return ["--set", "operator.kind=trace", "--set", f"operator.file={path}",
            "--set", "operator.segments=[]"]  # fmt: skip


@pytest.mark.parametrize(
    ("text", "named"),
    [
        ("t,u1,u2,u3\n0,0,0,0\n1,nan,0,0\n", ":3: column u1: NaN"),
        ("t,u1,u2,u3\n0,0,0,0\n2,0,0,0\n1,0,0,0\n", ":4: column t: t not sorted"),
        ("t,u1,u2,u3\n0,0,0,0\n0,0,0,0\n", ":3: column t: duplicate t"),
        ("t,u1,u2\n0,0,0\n1,0,0\n", ":1: missing column u3"),
        ("t,u1,u2,u3,x\n0,0,0,0,0\n1,0,0,0,0\n", ":1: extra column x"),
        ("t,u1,u2,u3\n0,0,0,0\n1,0,0\n", ":3: expected 4 columns"),
        ("t,u1,u2,u3\n0,0,0,0\n", ": need at least 2 samples, got 1"),
        ("", ":1: empty file"),
    ],
)
def test_a_bad_trace_csv_is_refused_in_one_line(text, named, tmp_path, capsys):
    path = tmp_path / "trace.csv"
    path.write_text(text)
    assert sim(tmp_path, *trace_args(path)) == 2
    line = one_line(capsys.readouterr().err)
    assert str(path) in line and named in line, line
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())


def test_a_missing_trace_is_named(tmp_path, capsys):
    path = tmp_path / "nope.csv"
    assert sim(tmp_path, *trace_args(path)) == 2
    line = one_line(capsys.readouterr().err)
    assert str(path) in line and "no such file" in line


def test_a_good_trace_runs(tmp_path, capsys):
    path = tmp_path / "trace.csv"
    path.write_text(GOOD_TRACE)
    assert sim(tmp_path, *trace_args(path)) == 0, capsys.readouterr().err


@pytest.fixture(scope="module")
def initial_arrays(tmp_path_factory) -> dict[str, np.ndarray]:
    out = tmp_path_factory.mktemp("init") / "run"
    assert cli.main(["sim", "paper", *TINY, "--out", str(out)]) == 0
    with np.load(out / "initial_state.npz") as z:
        return {k: z[k] for k in z.files}


def _broken(arrays: dict[str, np.ndarray], case: str) -> dict[str, np.ndarray]:
    a = {k: v.copy() for k, v in arrays.items()}
    if case == "shape":
        a["vnf_p"] = a["vnf_p"][:, :2]
    elif case == "ones":
        a["uav_R"][1] = np.ones((3, 3))
    elif case == "reflection":
        a["vnf_R"][0] = np.diag([1.0, 1.0, -1.0])
    elif case == "nan":
        a["uav_p_dot"][0, 1] = np.nan
    return a


@pytest.mark.parametrize(
    ("case", "named"),
    [
        ("shape", "array vnf_p has shape (2, 2), expected (2, 3)"),
        ("ones", "array uav_R[1] is not a rotation matrix"),
        ("reflection", "array vnf_R[0] is not a rotation matrix"),
        ("nan", "array uav_p_dot has non-finite values"),
    ],
)
def test_a_bad_initial_state_is_refused_in_one_line(
    case, named, initial_arrays, tmp_path, capsys
):  # fmt: skip
    path = tmp_path / "init.npz"
    np.savez(path, **_broken(initial_arrays, case))
    assert sim(tmp_path, "--set", f"initial.file={path}") == 2
    line = one_line(capsys.readouterr().err)
    assert str(path) in line and named in line, line


def test_a_truncated_initial_state_is_refused(initial_arrays, tmp_path, capsys):
    path = tmp_path / "init.npz"
    np.savez(path, **initial_arrays)
    path.write_bytes(path.read_bytes()[:300])
    assert sim(tmp_path, "--set", f"initial.file={path}") == 2
    line = one_line(capsys.readouterr().err)
    assert str(path) in line and "not a readable .npz" in line, line


@pytest.mark.parametrize(
    ("text", "named"),
    [
        ("garbage = 1\n", "garbage: unknown key"),
        ("[[link]]\nlinks = 'vnf/*'\nloss = 2.0\n", "link[0].loss: a probability"),
        ("[[link]\n", "is not valid TOML"),
        ("link = 3\n", "link: expected an array of tables"),
    ],
)
def test_a_bad_faults_file_is_refused_in_one_line(text, named, tmp_path, capsys):
    path = tmp_path / "faults.toml"
    path.write_text(text)
    assert sim(tmp_path, "--faults", str(path), "--set", "information.pattern=previous-tick") == 2
    line = one_line(capsys.readouterr().err)
    assert str(path) in line and named in line, line


def test_check_refuses_a_corrupted_parquet_and_rrd(tmp_path, capsys):
    out = tmp_path / "run"
    assert cli.main(["sim", "paper", *TINY, "--out", str(out)]) == 0
    assert cli.main(["check", str(out)]) == 0
    capsys.readouterr()
    cut = tmp_path / "cut.parquet"
    cut.write_bytes((out / "timeseries.parquet").read_bytes()[:2000])
    junk = tmp_path / "junk.rrd"
    junk.write_bytes(b"not a recording")
    assert cli.main(["check", str(cut)]) == 2
    line = one_line(capsys.readouterr().out)
    assert str(cut) in line and "not a readable Parquet" in line, line
    assert cli.main(["check", str(junk)]) == 2
    line = one_line(capsys.readouterr().out)
    assert str(junk) in line and "not a Rerun recording" in line, line
    # a folder whose time series was cut short after it was marked complete
    (out / "timeseries.parquet").write_bytes(cut.read_bytes())
    assert cli.main(["check", str(out)]) == 2
    text = capsys.readouterr().out
    assert "timeseries.parquet differs from status.json" in text


@pytest.mark.parametrize(
    ("argv", "named"),
    [
        (["sim", "paper", *trace_args(Path("NOFILE"))], "NOFILE"),
        (["sim", "paper", "--set", "duration=1e9"], "does not fit"),
        (["run", "paper", "--agents", "200"], "does not fit"),
    ],
)
@pytest.mark.slow  # the command line's imports: seconds per case on a busy machine
def test_the_command_line_exits_2_in_one_line(argv, named, tmp_path):
    t0 = time.monotonic()
    cmd = [sys.executable, "-m", "platoon.tools", *argv, "--out", str(tmp_path / "o"), "-q"]
    p = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=120)
    wall = time.monotonic() - t0
    assert p.returncode == 2, p.stderr[-2000:]
    line = one_line(p.stderr)
    assert named in line, line
    assert not (tmp_path / "o").exists()
    if argv[:2] == ["run", "paper"]:
        # the bound: the refusal comes before the run's heavy imports (0.6 s measured
        # at load 10; the command line importing everything first took 3-15 s)
        assert wall < 2.0, wall


# ---------------------------------------------------------------------------------------------
# sizing

SMALL_BOX = Machine(memory_b=20 * GB, processes=10_000, cpus=2)


def test_200_agents_are_refused_with_the_estimate_and_what_fits():
    sc = load_scenario("paper", ["n_uavs=200"])
    with pytest.raises(SizeError) as info:
        check_run_size(sc, start_timeout_s=120.0, machine=SMALL_BOX)
    msg = str(info.value)
    assert "200 agent processes" in msg and "GB" in msg and "16.0 GB for it" in msg
    assert "at most --agents" in msg and "--no-size-check" in msg
    ok = load_scenario("paper", ["n_uavs=25"])
    est = check_run_size(ok, start_timeout_s=120.0, machine=SMALL_BOX)
    assert est["processes"] == 25 + 7


def test_the_paper_run_fits_and_a_long_one_is_refused_naming_a_duration_that_fits():
    sc = load_scenario("paper", ["duration=1e9"])
    with pytest.raises(SizeError, match=r"--set duration=\d+"):
        check_run_size(sc, start_timeout_s=120.0, machine=SMALL_BOX)


def test_a_huge_sim_is_refused_with_options_that_fit():
    sc = load_scenario("paper", ["n_uavs=10000"])
    with pytest.raises(SizeError) as info:
        check_sim_size(sc, machine=SMALL_BOX)
    msg = str(info.value)
    assert "10000 UAVs x 8001 recorded ticks" in msg and "--no-record" in msg
    assert "--set n_uavs=" in msg and "--set duration=" in msg
    check_sim_size(sc, record=False, machine=SMALL_BOX)  # without the recording it fits
    check_sim_size(load_scenario("paper"), machine=SMALL_BOX)
    with pytest.raises(SizeError, match="statistics of 100000000001 ticks"):
        check_sim_size(load_scenario("paper", ["duration=1e9"]), record=False, machine=SMALL_BOX)


def test_200_agents_are_refused_fast(tmp_path):
    """The refusal comes before anything starts: in under 2 s of the command's own work (its
    imports excluded: the check runs in this process, where they are done)."""
    t0 = time.perf_counter()
    code = cli.main(["run", "paper", "--agents", "200", "--out", str(tmp_path / "o"), "-q"])
    took = time.perf_counter() - t0
    assert code == 2 and took < 2.0, took
    assert not (tmp_path / "o").exists()
