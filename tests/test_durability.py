"""Nothing lost (issue 15, items 1-3 and 7): a recorder that may crash, a world that may die, a run
folder written atomically and marked, no silent reuse of ``--out``, true process times.

The real runs are small (3 agents, 6 s of flight at pace max, no monitor, no plots): the segments
are 2 s of simulated time (200 ticks), so a kill at 40 % lands after one durable segment and the
restarted recorder needs both its segment and the supervisor's replay.
"""

from __future__ import annotations

import contextlib
import json
import os
import pickle
import random
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from platoon.common import keys, wire
from platoon.common.bus import Sample
from platoon.common.roles import world_ended_key
from platoon.model.scenario import load_scenario
from platoon.tools.check_sim import compare_recordings
from platoon.tools.recorder import Recorder, RecorderConfig
from platoon.tools.replay import write_replay
from platoon.tools.runfolder import RunFolderError, folder_problems, prepare_out, read_status
from platoon.tools.simulation import run as simulate
from platoon.tools.timeseries import read_timeseries

from tests.test_supervisor import (
    _pid_of,
    finish,
    kill_leftovers,
    platoon,
    wait_world,
    wait_world_tick,
)
from tests.waiting import wait_until

ROOT = Path(__file__).resolve().parents[1]
DURATION = 6.0
SEGMENT_TICKS = 200  # tools/recorder.SEGMENT_S / dt
RUN_ARGS = ("--agents", "3", "--set", f"duration={DURATION:g}", "-q", "--no-plots", "--no-monitor")


TINY = ("--set", "duration=0.05", "--set", "n_uavs=2", "-q", "--no-plots")


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    """``python -m platoon.tools *args``, its output captured."""
    return subprocess.run([sys.executable, "-m", "platoon.tools", *args], capture_output=True,
                          text=True, cwd=ROOT, timeout=120)  # fmt: skip


def _small():
    return load_scenario("paper", ["n_uavs=3", f"duration={DURATION:g}"])


@pytest.mark.integration
@pytest.mark.slow
def test_a_killed_recorder_is_restarted_and_loses_no_tick(tmp_path):
    """kill -9 of the recorder at 40 % of a real run: restarted with --resume, and the final
    time series has every tick, equal to the in-process simulation (which a clean run equals,
    test_supervisor.test_run_matches_the_simulation) to 1e-9."""
    out, run_id = tmp_path / "run", f"krec-{os.getpid()}"
    proc = platoon("run", "paper", *RUN_ARGS, "--out", str(out), "--run-id", run_id,
                   "--check-against-sim")  # fmt: skip
    try:
        wait_world(proc, out)
        wait_world_tick(proc, run_id, int(0.4 * DURATION * 100))
        recorder = _pid_of(run_id, "tools.recorder")
        os.kill(recorder, signal.SIGKILL)
        code, stdout, stderr = finish(proc, 120)
    finally:
        leftovers = kill_leftovers(out)
    assert code == 0, f"{stdout}\n{stderr[-4000:]}"
    assert leftovers == []
    metrics = json.loads((out / "metrics.json").read_text())
    chk = metrics["check_against_sim"]
    assert chk["passed"] and chk["max_abs_diff"] <= 1e-9, chk
    assert chk["ticks_compared"] == int(DURATION * 100) + 1 == chk["ticks_simulation"]
    d = metrics["distributed"]
    assert d["outcome"] == "finished" and sum(d["filled"].values()) == 0, d["filled"]
    assert d["recorder_recovery"]["restarts"] == 1
    assert d["recorder_recovery"]["segments_loaded"] >= 1  # the kill came after a segment
    assert folder_problems(out) == []
    assert not (out / "segments").exists()  # superseded once the folder is complete
    doc = json.loads((out / "processes.json").read_text())
    rec = next(p for p in doc["processes"] if p["role"] == "recorder")
    assert rec["exits"][0]["code"] == -9 and len(rec["restarts"]) == 1
    assert rec["pids"][0] == recorder


def test_a_restarted_recorder_takes_what_only_the_replay_holds(tmp_path):
    """The world may end while no recorder is up (a kill near the end of a run at pace max): the
    restarted recorder then finds the world's end, and the world's last events, only in the
    supervisor's replay, older than what it took live before reading it (the supervisor's
    restart event). They are taken; an event that came both live and in the replay is counted
    once."""
    sc = load_scenario("paper", ["n_uavs=2", "duration=1"])
    run = "rr"
    rec = Recorder(RecorderConfig(scenario=sc, run=run, out=tmp_path, plots=False, resume=True))
    rec.resume()  # no segments yet: everything is in the replay

    def event(key: str, source: str, kind: str, stamp: float) -> Sample:
        ev = wire.EventMsg(tick=sc.n_ticks, t=sc.n_ticks * sc.dt, source=source, kind=kind,
                           detail="")  # fmt: skip
        return Sample(key, wire.encode(ev), timestamp=stamp)

    pace = event(keys.events(run), "world", "pace", 4.0)
    end = event(world_ended_key(run), "world", "end", 5.0)
    restart = event(keys.events(run), "supervisor", "restart", 9.0)
    rec.take([restart], 9.0)  # live, before the replay is read
    write_replay(rec.segments.replay_path(os.getpid()), [pace, end, restart])
    rec._take_replay(time.monotonic())
    assert not rec.replay_pending
    assert rec.end_at == 5.0
    assert rec.counters.events == {"pace": 1, "end": 1, "restart": 1}
    assert rec.counters.refused == {}


@pytest.mark.integration
@pytest.mark.slow
def test_a_killed_world_leaves_every_tick_so_far_marked_aborted(tmp_path):
    """kill -9 of the world at 50 %: the folder holds every tick up to the kill (at most one
    segment less), equal to the simulation, and says "aborted at tick k"."""
    out, run_id = tmp_path / "run", f"kworld-{os.getpid()}"
    proc = platoon("run", "paper", *RUN_ARGS, "--out", str(out), "--run-id", run_id)
    k_kill = int(0.5 * DURATION * 100)
    try:
        wait_world(proc, out)
        wait_world_tick(proc, run_id, k_kill)
        os.kill(_pid_of(run_id, "world"), signal.SIGKILL)
        code, stdout, stderr = finish(proc, 120)
    finally:
        leftovers = kill_leftovers(out)
    assert code == 1, f"{stdout}\n{stderr[-4000:]}"
    assert leftovers == []
    metrics = json.loads((out / "metrics.json").read_text())
    k = metrics["distributed"]["ticks"] - 1
    print(f"\nFIGURES world killed at tick >= {k_kill}: the folder holds ticks 0..{k}")
    assert k >= k_kill - SEGMENT_TICKS
    assert metrics["run_status"] == {"complete": False, "outcome": f"aborted at tick {k}"}
    status = read_status(out)
    assert status is not None and status["complete"] is False
    assert status["outcome"] == f"aborted at tick {k}"
    rec = read_timeseries(out / "timeseries.parquet")
    assert rec.tick.tolist() == list(range(k + 1))
    ref = simulate(_small(), record=True, stop_on_divergence=False).recording
    cmp = compare_recordings(rec, ref)
    assert cmp["ticks_compared"] == k + 1 and cmp["max_abs_diff"] <= 1e-9, cmp
    assert folder_problems(out)  # incomplete, and said so
    doc = json.loads((out / "processes.json").read_text())
    world = next(p for p in doc["processes"] if p["role"] == "world")
    assert world["exit_code"] == -9


def test_out_reuse_is_refused_and_overwrite_clears(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    (out / "metrics.json").write_text("{}")
    (out / "logs").mkdir()
    (out / "logs" / "world.log").write_text("old")
    with pytest.raises(RunFolderError, match="not empty.*--overwrite"):
        prepare_out(out)
    assert (out / "metrics.json").exists()
    prepare_out(out, overwrite=True)
    assert list(out.iterdir()) == []
    prepare_out(tmp_path / "new" / "run")  # created, with its parents
    assert (tmp_path / "new" / "run").is_dir()
    (out / "x").write_text("kept")
    assert prepare_out(out, resume=True) == out and (out / "x").exists()


@pytest.mark.parametrize("command", ["sim", "run"])
def test_the_cli_refuses_a_non_empty_out_with_exit_2(command, tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    (out / "metrics.json").write_text('{"old": true}')
    p = _cli(command, "paper", *TINY, "--out", str(out))
    assert p.returncode == 2, p.stderr
    assert "not empty" in p.stderr and "--overwrite" in p.stderr
    assert "Traceback" not in p.stderr
    assert json.loads((out / "metrics.json").read_text()) == {"old": True}


def test_sim_overwrite_clears_and_writes_a_marked_folder(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    (out / "stale.txt").write_text("a previous run's")
    p = _cli("sim", "paper", *TINY, "--out", str(out), "--overwrite")
    assert p.returncode == 0, p.stderr
    assert not (out / "stale.txt").exists()
    assert folder_problems(out) == []
    assert read_status(out)["outcome"] == "finished"  # type: ignore[index]


# ---------------------------------------------------------------------------------------------
# SIGKILL at random points of the final write

WRITER = textwrap.dedent(
    """
    import os, pickle, sys, time
    from pathlib import Path
    from platoon.model.tick import save_initial_state  # noqa: F401 (loaded before the forks)
    from platoon.tools.runfolder import mark_status, update_json, write_json, write_run_folder
    scenario, result = pickle.loads(Path(sys.argv[1]).read_bytes())
    print("LOADED", flush=True)
    for line in sys.stdin:  # one forked writer per folder: no import per kill
        out = Path(line.strip())
        pid = os.fork()
        if pid == 0:
            out.mkdir(parents=True, exist_ok=True)
            mark_status(out, complete=False, outcome="recording")  # as the recorder's start
            print("WRITING", os.getpid(), flush=True)
            t0 = time.perf_counter()
            write_run_folder(out, scenario, result, plots=False)  # the recorder's final write
            update_json(out, "metrics.json", lambda m: m.update(monitor={"lag": 0}))  # supervisor
            write_json(out / "processes.json", {"processes": []})
            print("DONE", time.perf_counter() - t0, flush=True)
            os._exit(0)
        os.waitpid(pid, 0)
        print("REAPED", flush=True)
    """
)


def _check_folder(out: Path) -> str:
    """ "complete" or "incomplete"; fails on a folder that is neither honestly."""
    status = read_status(out)
    assert status is not None, f"{out}: no readable status.json"
    if not status["complete"]:
        return "incomplete"
    assert folder_problems(out) == [], folder_problems(out)
    for p in out.iterdir():  # but the temporary file of a write the kill cut short (its name
        # says so, and the marker does not vouch for it: tools/runfolder._listed)
        if p.is_file() and not p.name.startswith(".tmp-"):
            assert p.stat().st_size > 0, f"{p}: 0 bytes in a complete folder"
    json.loads((out / "metrics.json").read_text())
    read_timeseries(out / "timeseries.parquet")
    with np.load(out / "initial_state.npz") as z:
        assert "uav_R" in z
    return "complete"


@pytest.mark.integration
def test_a_kill_during_the_final_write_never_leaves_an_unmarked_broken_folder(tmp_path):
    """SIGKILL of the writing process at 20 random points of the final write (the recorder's
    write_run_folder, then the supervisor's metrics merge and processes.json): each folder is
    complete and verifiable, or marked incomplete."""
    sc = load_scenario("paper", ["n_uavs=5", "duration=2"])
    blob = tmp_path / "result.pickle"
    blob.write_bytes(pickle.dumps((sc, simulate(sc))))
    zygote = subprocess.Popen(
        [sys.executable, "-c", WRITER, str(blob)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        cwd=ROOT,
    )
    assert zygote.stdin is not None and zygote.stdout is not None
    lines = zygote.stdout

    def write(out: Path, kill_after: float | None) -> list[str]:
        zygote.stdin.write(f"{out}\n")  # type: ignore[union-attr]
        zygote.stdin.flush()  # type: ignore[union-attr]
        writing = lines.readline().split()
        assert writing[0] == "WRITING", writing
        if kill_after is not None:
            time.sleep(kill_after)  # the kill point, not a synchronisation
            with contextlib.suppress(ProcessLookupError):
                os.kill(int(writing[1]), signal.SIGKILL)
        got = []
        while (line := lines.readline().strip()) != "REAPED":
            got.append(line)
        return got

    try:
        assert lines.readline().strip() == "LOADED"
        probes = []  # how long an unkilled write takes: the median of 3 (one can be slowed)
        for i in range(3):
            done = write(tmp_path / f"probe{i}", None)
            probes.append(float(done[0].split()[1]))
            assert _check_folder(tmp_path / f"probe{i}") == "complete"
        write_s = sorted(probes)[1]
        rng = random.Random(15)
        seen = []
        for i in range(20):
            out = tmp_path / f"run{i}"
            write(out, rng.uniform(0.0, 1.2 * write_s))
            seen.append(_check_folder(out))
    finally:
        zygote.stdin.close()
        zygote.wait(30)
        lines.close()
    assert "incomplete" in seen  # the kills did land inside the write


def test_processes_json_gives_the_true_exit_not_the_reaping(tmp_path):
    """A child that exits at once but is reaped later: its ``wall_s`` is to its exit (the
    watcher thread's waitid), its ``ended`` before the reaping (processes.json, item 7)."""
    from platoon.tools.processes import ManagedProcess, ProcessSpec, child_env  # noqa: PLC0415

    proc = ManagedProcess(ProcessSpec(role="quick", argv=("json.tool", "--help")), tmp_path,
                          child_env())  # fmt: skip
    proc.start()
    pid = proc.pid
    wait_until(lambda: pid in proc._ended, 30.0, "the exit to be seen")
    reap_after = time.monotonic() + 1.0
    wait_until(lambda: time.monotonic() > reap_after, 5.0, "a second to pass before reaping")
    assert proc.poll() == 0
    (exit_,) = proc.exits
    assert proc.started_at is not None
    assert exit_["wall_s"] < reap_after - proc.started_at - 0.5  # not the moment it was reaped
    assert exit_["started"] <= exit_["ended"]
    assert proc.summary()["started"] == exit_["started"]


def test_sim_of_an_incomplete_folders_config_warns(tmp_path, capsys):
    from platoon.tools import cli  # noqa: PLC0415
    from platoon.tools.runfolder import mark_status  # noqa: PLC0415

    first = tmp_path / "first"
    assert cli.main(["sim", "paper", *TINY, "--out", str(first)]) == 0
    again = ["sim", str(first / "config.toml"), "-q", "--no-plots"]
    assert cli.main([*again, "--out", str(tmp_path / "second")]) == 0
    assert "warning" not in capsys.readouterr().err
    mark_status(first, complete=False, outcome="aborted at tick 3")
    assert cli.main([*again, "--out", str(tmp_path / "third")]) == 0
    err = capsys.readouterr().err
    assert "platoon sim: warning:" in err and "incomplete run (aborted at tick 3)" in err


# ---------------------------------------------------------------------------------------------
# platoon sim in segments, killed mid-run

SIM_KILL = ("paper", "--set", "n_uavs=3", "--set", "duration=120", "-q", "--no-plots")


def _sims_in_segments(*outs: Path) -> list[subprocess.Popen]:
    """``platoon sim --durable`` of a run far longer than the test (120 s of flight) into each
    folder, side by side, each waited for until it has written two segments."""
    argv = [sys.executable, "-m", "platoon.tools", "sim", *SIM_KILL, "--durable", "--out"]
    procs = [subprocess.Popen([*argv, str(out)], cwd=ROOT, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for out in outs]  # fmt: skip
    try:
        for p, out in zip(procs, outs, strict=True):
            segs = out / "segments"
            wait_until(lambda segs=segs, p=p: len(list(segs.glob("seg-*.npz"))) >= 2
                       or p.poll() is not None, 120, "two segments of the sim")  # fmt: skip
            assert p.poll() is None, p.communicate()[1][-2000:]
    except BaseException:
        for p in procs:
            p.kill()
        raise
    return procs


def _check(out: Path) -> tuple[int, str]:
    c = _cli("check", str(out))
    return c.returncode, c.stdout


@pytest.mark.integration
def test_a_sim_in_segments_killed_mid_run_keeps_every_segment_up_to_the_kill(tmp_path):
    """SIGTERM: the run ends at its tick, the folder is written from the segments, marked
    "aborted at tick k", outcome "stopped by the user" (exit 143), and ``platoon check`` reads it
    as an aborted run (exit 3). SIGKILL: no handler runs; the folder holds its config, initial
    state and every segment written, each equal to the same ticks of the SIGTERM run (the
    simulation is deterministic), contiguous from tick 0, ending within one segment of the
    kill; ``platoon check`` reads it as a run aborted at the last segment's tick."""
    term, kill = tmp_path / "term", tmp_path / "kill"
    p, q = _sims_in_segments(term, kill)
    q.kill()
    p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 128 + signal.SIGTERM, err[-2000:]
    status = read_status(term)
    assert status is not None and status["complete"] is False
    k = int(status["outcome"].removeprefix("aborted at tick "))
    metrics = json.loads((term / "metrics.json").read_text())
    assert metrics["outcome"]["outcome"] == "user" and metrics["outcome"]["tick"] == k
    assert metrics["run_status"]["outcome"] == f"aborted at tick {k}"
    rec = read_timeseries(term / "timeseries.parquet")
    assert np.array_equal(rec.tick, np.arange(k + 1))  # every tick up to the end, none lost
    assert not (term / "segments").exists()  # merged into the folder
    code, text = _check(term)
    assert code == 3 and f"aborted at tick {k}" in text, text

    q.communicate(timeout=60)
    assert (read_status(kill) or {}).get("outcome") == "recording"
    assert (kill / "config.toml").exists() and (kill / "initial_state.npz").exists()
    segs = sorted((kill / "segments").glob("seg-*.npz"))
    assert len(segs) >= 2
    k0 = 0
    for path in segs:
        with np.load(path) as z:
            meta = json.loads(str(z["meta"]))
            assert meta["k0"] == k0 and meta["k1"] - k0 == SEGMENT_TICKS
            ticks = z["rec.tick"]
            assert np.array_equal(ticks, np.arange(k0, meta["k1"]))
            if meta["k1"] <= k + 1:  # the same ticks as the SIGTERM run's, bit for bit
                assert np.array_equal(z["rec.uav_p"], rec.uav_p[k0 : meta["k1"]])
            k0 = meta["k1"]
    code, text = _check(kill)
    assert code == 3 and f"aborted at tick {k0 - 1} (killed while recording" in text, text


def test_the_recorders_marker_leaves_the_monitors_files_to_the_supervisor(tmp_path):
    """The monitor writes monitor.rrd while and after the recorder marks the folder (it compacts
    it once it has the last tick): the recorder's marker leaves the monitor's files out, so the
    monitor's later write does not make a finished folder look rewritten; once the supervisor
    vouches for them (refresh_marker, after the monitor has exited) a change to them shows."""
    from platoon.tools.runfolder import MONITOR_FILES, mark_status, refresh_marker  # noqa: PLC0415

    out = tmp_path / "run"
    out.mkdir()
    (out / "metrics.json").write_text("{}")
    rrd = out / "monitor.rrd"
    rrd.write_bytes(b"while the run goes")
    mark_status(out, complete=True, outcome="finished", leave=MONITOR_FILES)
    rrd.write_bytes(b"compacted at the end")
    (out / "monitor.json").write_text("{}")
    assert folder_problems(out) == []
    for name in MONITOR_FILES:
        refresh_marker(out, name)
    assert set(read_status(out)["files"]) == {"metrics.json", *MONITOR_FILES}  # type: ignore[index]
    assert folder_problems(out) == []
    rrd.write_bytes(b"truncated")
    assert folder_problems(out) == [
        f"{out}: monitor.rrd differs from status.json (truncated or rewritten)"
    ]
