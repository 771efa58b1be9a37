"""The run folder every run writes: the resolved config, the time series, metrics and plots.

config.toml         the fully resolved scenario (loadable by ``platoon sim``)
initial_state.npz   every VNF's and UAV's initial state (scenario key ``initial.file``)
timeseries.parquet  one row per recorded tick and UAV (tools/timeseries.py)
metrics.json        windowed formation/tracking errors and run figures (tools/metrics.py); with
                    faults also a ``faults`` section (:func:`fault_metrics`); the flight-envelope
                    violations under ``envelope`` (model/envelope.py); ``run_status``: whether
                    the run finished, and how (``"finished"``, ``"aborted at tick k"``)
faults.toml         the faults file of the run, copied as given (runs with ``--faults`` only)
h.png, e.png, v_side.png, trajectory.png, states.png   (tools/plots.py)
status.json         the completion marker, written last (:func:`mark_status`)

Durability: every file is written to a temporary name in the folder, fsynced and renamed over
its name (:func:`write_atomic`), so a file of the folder is either absent, its previous version
or whole. ``status.json`` is written first with ``complete`` false (the run is being recorded)
and rewritten once the other files are in place with ``complete``, the ``outcome`` and the size
and SHA-256 of every file: a folder whose marker is missing, says incomplete, or whose files do
not match it is incomplete (:func:`folder_problems`), and the tools that read a run folder
refuse or warn on it (:func:`require_complete`).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from platoon.model.envelope import report as envelope_report
from platoon.model.scenario import Scenario, scenario_to_toml
from platoon.tools.metrics import compute_metrics, judge, metrics_text
from platoon.tools.timeseries import write_timeseries

if TYPE_CHECKING:  # the run model and the plots bring scipy and matplotlib: imported where used
    from platoon.model.tick import FaultCounters
    from platoon.tools.simulation import SimResult


def fault_metrics(counters: FaultCounters) -> dict:
    """The ``faults`` section of metrics.json: what the faults did over the whole run.

    refused            refused deliveries per reason (corrupt, duplicate, out-of-order)
    refused_total      their sum
    safe_flight_ticks  follower-ticks flown in safe flight (past the staleness limit)
    max_age_ticks      the oldest predecessor data any follower used, in ticks
    """
    refused = {reason: int(n) for reason, n in sorted(counters.refused)}
    return {
        "refused": refused,
        "refused_total": sum(refused.values()),
        "safe_flight_ticks": int(counters.safe_flight_ticks),
        "max_age_ticks": int(counters.max_age_ticks),
    }


STATUS = "status.json"
SEGMENTS = "segments"  # the recorder's durable segments while a run goes (tools/recorder.py)
FINISHED = "finished"
OPEN = ("recording", "writing")  # outcomes of a folder still being written (no file list)
# The monitor's files (monitor/main.py) in a distributed run's folder: the monitor writes them
# while and after the recorder writes the folder (it compacts monitor.rrd once it has taken the
# last tick), so the recorder's marker leaves them out and the supervisor vouches for them once
# the monitor has exited (tools/supervisor.py, refresh_marker)
MONITOR_FILES = ("monitor.rrd", "monitor.json")


class RunFolderError(ValueError):
    """A run folder that cannot be used as asked (non-empty ``--out``, an incomplete folder)."""


# ---------------------------------------------------------------------------------------------
# Atomic files


def _fsync_dir(folder: Path) -> None:
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """A temporary path beside ``path`` (same suffix: writers that pick the format by it still
    do) to write; on success it is fsynced and renamed over ``path``, the folder fsynced; on an
    error it is removed and ``path`` left as it was."""
    path = Path(path)
    fd, name = tempfile.mkstemp(prefix=f".tmp-{path.stem}-", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    tmp = Path(name)
    os.chmod(tmp, 0o644)  # as open() would make it (mkstemp's is 0o600)
    try:
        yield tmp
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)


def write_atomic(path: str | os.PathLike, data: bytes | str) -> None:
    """Write ``data`` (str: UTF-8) to ``path`` atomically (:func:`atomic_path`)."""
    raw = data.encode("utf-8") if isinstance(data, str) else data
    with atomic_path(path) as tmp:
        tmp.write_bytes(raw)


def write_with(path: str | os.PathLike, writer: Callable[[Path], object]) -> None:
    """``writer(tmp)`` writes the file at a temporary path, then it is renamed to ``path``."""
    with atomic_path(path) as tmp:
        writer(tmp)


class SegmentFiles:
    """The durable segments of a run being recorded, ``<out>/segments/seg-<k0>.npz`` of ``size``
    ticks each (ticks < ``next_tick`` written): the recorder's (tools/recorder.py) and the
    simulation's (tools/segmented.py)."""

    def __init__(self, out: str | os.PathLike, size: int) -> None:
        self.folder = Path(out) / SEGMENTS
        self.size = size
        self.next_tick = 0
        self.written = 0
        self.bytes = 0

    def write(self, k0: int, k1: int, arrays: dict, meta: dict) -> Path:
        """The segment of ticks [k0, k1): the ``arrays`` and ``meta`` (JSON, under ``meta``, with
        ``k0`` and ``k1``), written atomically."""
        self.folder.mkdir(parents=True, exist_ok=True)
        path = self.folder / f"seg-{k0:09d}.npz"
        doc = {**arrays, "meta": np.array(json.dumps({"k0": k0, "k1": k1, **meta}))}
        write_with(path, lambda tmp: np.savez(tmp, **doc))
        self.next_tick = k1
        self.written += 1
        self.bytes += path.stat().st_size
        return path

    def summary(self) -> dict:
        return {
            "ticks_per_segment": self.size,
            "written": self.written,
            "bytes_per_segment": round(self.bytes / self.written) if self.written else None,
        }

    def remove(self) -> None:
        """Once the run folder's files are in place: the segments are superseded."""
        shutil.rmtree(self.folder, ignore_errors=True)


def segment_problems(out: str | os.PathLike) -> tuple[int, list[str]]:
    """(ticks, problems) of a folder's segments (a run killed while recording): the ticks
    0 .. ticks - 1 the segments hold, contiguous from tick 0, and why a segment is not
    readable or not the next one (empty: every segment whole)."""
    folder = Path(out) / SEGMENTS
    paths = sorted(folder.glob("seg-*.npz")) if folder.is_dir() else []
    ticks, problems = 0, []
    for path in paths:
        try:
            with np.load(path, allow_pickle=False) as z:
                meta = json.loads(str(z["meta"]))
                for name in z.files:
                    z[name]  # noqa: B018 (read every array: a truncated file fails here)
            k0, k1 = int(meta["k0"]), int(meta["k1"])
        except Exception as err:  # noqa: BLE001 (any unreadable segment, in one line)
            problems.append(f"{path}: not a readable segment ({err})")
            break
        if k0 != ticks or k1 <= k0:
            problems.append(f"{path}: ticks {k0}..{k1 - 1}, expected from tick {ticks}")
            break
        ticks = k1
    return ticks, problems


def write_json(path: str | os.PathLike, doc: dict) -> None:
    """A JSON document (pretty, no NaN: tools.metrics.metrics_text) written atomically."""
    write_atomic(path, metrics_text(doc))


# ---------------------------------------------------------------------------------------------
# The completion marker


def _digest(path: Path) -> dict:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return {"bytes": path.stat().st_size, "sha256": h.hexdigest()}


def _listed(out: Path) -> list[Path]:
    """The files the marker vouches for: the folder's files but the marker, temporary files,
    the logs and processes.json (the supervisor's own records, each written atomically)."""
    skip = {STATUS, "processes.json"}
    return sorted(
        p
        for p in out.iterdir()
        if p.is_file() and p.name not in skip and not p.name.startswith(".tmp-")
    )


def mark_status(
    out: str | os.PathLike,
    *,
    complete: bool,
    outcome: str,
    leave: tuple[str, ...] = (),
    **extra,
) -> dict:
    """Write ``status.json``: ``complete`` (the run finished and every file is written),
    ``outcome`` ("finished", "aborted at tick k"; "recording", "writing" while open), and for
    a closed folder the size and SHA-256 of each file but those named in ``leave`` (files
    another process is still writing). Returns the document."""
    out = Path(out)
    doc: dict = {"complete": bool(complete), "outcome": outcome, **extra}
    if outcome not in OPEN:
        doc["files"] = {p.name: _digest(p) for p in _listed(out) if p.name not in leave}
    write_json(out / STATUS, doc)
    return doc


def read_status(out: str | os.PathLike) -> dict | None:
    """The folder's ``status.json`` (None if it has none or it is unreadable)."""
    try:
        doc = json.loads((Path(out) / STATUS).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return doc if isinstance(doc, dict) else None


def _plain(entry: dict) -> dict:
    return {k: v for k, v in entry.items() if k != "previous"}


def folder_problems(out: str | os.PathLike) -> list[str]:
    """Why the run folder ``out`` is not a complete run (empty: it is): no marker, a marker
    that says incomplete, a listed file missing, truncated or changed."""
    out = Path(out)
    doc = read_status(out)
    if doc is None:
        return [f"{out}: no {STATUS} (a run folder being written, killed, or of an old version)"]
    problems = []
    if not doc.get("complete"):
        problems.append(f"{out}: incomplete run ({doc.get('outcome', 'no outcome')})")
    for name, want in (doc.get("files") or {}).items():
        p = out / name
        if not p.exists():
            problems.append(f"{out}: {name} is missing")
        elif _digest(p) not in (_plain(want), want.get("previous")):
            problems.append(f"{out}: {name} differs from {STATUS} (truncated or rewritten)")
    return problems


def require_complete(out: str | os.PathLike, *, what: str, warn: Callable[[str], None] | None):
    """Refuse (RunFolderError) a run folder that is not complete, or with ``warn`` only report
    each problem through it; ``what`` names the tool."""
    problems = folder_problems(out)
    if problems and warn is None:
        raise RunFolderError(f"{what}: {problems[0]}")
    for p in problems:
        if warn is not None:
            warn(f"{what}: warning: {p}")


def update_json(out: str | os.PathLike, name: str, change: Callable[[dict], None]) -> None:
    """Rewrite the JSON file ``name`` of a run folder (``change`` edits the document in place),
    atomically, keeping a closed marker true at every instant: first the marker accepts the
    old and the new version, then the file is replaced, then the marker names the new one."""
    out = Path(out)
    path = out / name
    doc = json.loads(path.read_text(encoding="utf-8"))
    change(doc)
    raw = metrics_text(doc).encode("utf-8")
    new = {"bytes": len(raw), "sha256": hashlib.sha256(raw).hexdigest()}
    status = read_status(out)
    closed = status is not None and "files" in status
    if closed:
        status["files"][name] = {**new, "previous": _digest(path)}  # type: ignore[index]
        write_json(out / STATUS, status)  # type: ignore[arg-type]
    write_atomic(path, raw)
    if closed:
        status["files"][name] = new  # type: ignore[index]
        write_json(out / STATUS, status)  # type: ignore[arg-type]


def refresh_marker(out: str | os.PathLike, name: str) -> None:
    """The closed marker of ``out`` vouches for the file ``name`` as it is now (a file added
    or rewritten after the marker: the supervisor's merges, ``platoon sim --rrd``)."""
    out = Path(out)
    status = read_status(out)
    if status is not None and "files" in status:
        status["files"][name] = _digest(out / name)
        write_json(out / STATUS, status)


# ---------------------------------------------------------------------------------------------
# The folder of a new run


def prepare_out(out: str | os.PathLike, *, overwrite: bool = False, resume: bool = False) -> Path:
    """The folder a new run writes: created if absent; a non-empty one is refused
    (RunFolderError) unless ``overwrite`` (its contents removed first) or ``resume`` (kept:
    what resumes there knows what it finds)."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise RunFolderError(f"--out {out}: exists and is not a folder")
    if out.is_dir() and any(out.iterdir()):
        if resume:
            return out
        if not overwrite:
            raise RunFolderError(
                f"--out {out}: the folder is not empty (a previous run's files); "
                "--overwrite clears it first, or choose another folder"
            )
        for p in out.iterdir():
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p)
            else:
                p.unlink()
    out.mkdir(parents=True, exist_ok=True)
    return out


def write_plots(out: Path, recording, stats) -> None:
    """The PNG plots (tools/plots.py), each written to a temporary name and renamed."""
    from platoon.tools.plots import plot_run  # noqa: PLC0415 (matplotlib)

    with tempfile.TemporaryDirectory(prefix=".tmp-plots-", dir=out) as tmp:
        plot_run(recording, stats, Path(tmp))
        for png in sorted(Path(tmp).iterdir()):
            with open(png, "rb+") as f:
                os.fsync(f.fileno())
            os.replace(png, out / png.name)
    _fsync_dir(out)


def write_inputs(out: Path, scenario: Scenario, initial, faults_path: Path | None) -> None:
    """config.toml, faults.toml (``faults_path`` copied, if given) and initial_state.npz
    (``initial``: model.tick.SimState), each atomically."""
    from platoon.model.tick import save_initial_state  # noqa: PLC0415 (scipy)

    write_atomic(out / "config.toml", scenario_to_toml(scenario))
    if faults_path is not None:
        write_atomic(out / "faults.toml", Path(faults_path).read_bytes())
    write_with(out / "initial_state.npz", lambda tmp: save_initial_state(tmp, initial))


def write_run_folder(
    out: Path,
    scenario: Scenario,
    result: SimResult,
    *,
    plots: bool = True,
    faults_path: Path | None = None,
    fault_counters: FaultCounters | None = None,
    outcome: str = FINISHED,
    extra: dict | None = None,
    leave: tuple[str, ...] = (),
) -> dict:
    """Write every output of a run into ``out`` (created), each file atomically, then the
    marker (status.json, complete iff ``outcome`` is "finished"); returns the metrics.
    ``faults_path``: the run's faults file, copied as faults.toml; ``fault_counters`` (the
    simulation's ``result.final.counters``): the ``faults`` section of metrics.json; ``extra``:
    more sections of metrics.json (the recorder's ``distributed``); ``leave``: files of the
    folder that the marker does not vouch for (:func:`mark_status`)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    mark_status(out, complete=False, outcome="writing")
    write_inputs(out, scenario, result.initial, faults_path)
    if result.recording is not None:
        write_with(out / "timeseries.parquet", lambda tmp: write_timeseries(tmp, result.recording))
        if plots:
            write_plots(out, result.recording, result.stats)
    metrics = compute_metrics(result.stats, duration=scenario.duration, wall_s=result.wall_s)
    # the flight's outcome, checked at every tick (tools/metrics.judge); ``outcome`` is the folder's
    verdict = judge(result.stats, result.recording, n_ticks=scenario.n_ticks)
    metrics["outcome"] = verdict
    metrics["diverged"] = verdict["outcome"] in ("non-finite", "limit", "vnf-speed")
    if result.envelope is not None:  # model/envelope.py: the flight-envelope violations
        metrics["envelope"] = envelope_report(result.envelope, scenario.envelope, scenario.dt)
    if fault_counters is not None:
        metrics["faults"] = fault_metrics(fault_counters)
    metrics.update(extra or {})
    complete = outcome == FINISHED
    metrics["run_status"] = {"complete": complete, "outcome": outcome}
    write_json(out / "metrics.json", metrics)
    mark_status(out, complete=complete, outcome=outcome, leave=leave)
    return metrics
