"""``platoon check PATH...``: is a run folder (or one of its files) whole and readable?

A folder: its completion marker (tools/runfolder.py: complete, every listed file of the size and
SHA-256 it had), then its metrics.json, timeseries.parquet and initial_state.npz read back. A
``.parquet`` file: read as a time series (tools/timeseries.py). A ``.rrd`` file: ``rerun rrd
verify``. A ``.npz``: read as an initial state. Each problem is one line naming the file; the
exit status is 0 if everything is whole, 2 if there is a problem, and 3 if everything is whole
but a folder is an aborted run (:func:`aborted`: marked so, or killed while recording with its
durable segments whole), one line each saying at which tick.
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

from platoon.tools.runfolder import SEGMENTS, folder_problems, read_status, segment_problems
from platoon.tools.timeseries import read_timeseries

RRD_VERIFY_S = 120.0  # [s] bound on rerun's verification of one file
RRD_MAGIC = b"RRF"  # an .rrd file's first bytes (RRF2 in Rerun 0.41)


def _npz(path: Path) -> None:
    import numpy as np  # noqa: PLC0415
    from platoon.model.states import check_rotations  # noqa: PLC0415

    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except Exception as err:  # noqa: BLE001 (any unreadable file is reported, in one line)
        raise ValueError(f"{path}: not a readable .npz file ({err})") from None
    for name in ("vnf_R", "uav_R"):
        if name in arrays:
            check_rotations(str(path), name, arrays[name])


def _rrd(path: Path) -> None:
    from platoon.monitor.viewer import rerun_binary  # noqa: PLC0415

    with open(path, "rb") as f:
        magic = f.read(4)
    if not magic.startswith(RRD_MAGIC):  # rerun's verify passes a file it sees no data in
        raise ValueError(f"{path}: not a Rerun recording (starts {magic!r}, not {RRD_MAGIC!r}...)")
    try:
        p = subprocess.run(
            [rerun_binary(), "rrd", "verify", str(path)],
            capture_output=True,
            text=True,
            timeout=RRD_VERIFY_S,
        )
    except (OSError, subprocess.TimeoutExpired) as err:
        raise ValueError(f"{path}: cannot verify the recording ({err})") from None
    if p.returncode != 0:
        lines = [ln.strip() for ln in (p.stderr + p.stdout).splitlines() if ln.strip()]
        why = lines[0] if lines else f"rerun rrd verify exited {p.returncode}"
        raise ValueError(f"{path}: not a valid Rerun recording ({why})")


def check_path(path: Path) -> list[str]:
    """The problems of one run folder or file (empty: it is whole)."""
    path = Path(path)
    if not path.exists():
        return [f"{path}: no such file or folder"]
    readers = {".parquet": read_timeseries, ".rrd": _rrd, ".npz": _npz}
    if path.is_file():
        reader = readers.get(path.suffix)
        if reader is None:
            return [f"{path}: not a run folder, .parquet, .rrd or .npz"]
        try:
            reader(path)
        except ValueError as err:
            return [str(err)]
        return []
    problems = folder_problems(path)
    for name in ("timeseries.parquet", "initial_state.npz", "sim.rrd", "monitor.rrd"):
        f = path / name
        if f.exists():
            problems += check_path(f)
    m = path / "metrics.json"
    if m.exists():
        try:
            json.loads(m.read_text(encoding="utf-8"))
        except (OSError, ValueError) as err:
            problems.append(f"{m}: not readable JSON ({err})")
    return problems


def aborted(path: Path) -> str | None:
    """ "aborted at tick k" for a run folder that is an aborted run and whole as such: its
    marker says so and every file it lists is as listed, or it was killed while recording
    (marker ``recording``) and its segments (tools/runfolder.segment_problems) are readable
    and contiguous from tick 0 (k: their last tick); None otherwise."""
    status = read_status(path)
    if status is None or status.get("complete"):
        return None
    outcome = str(status.get("outcome", ""))
    if outcome.startswith("aborted at tick "):
        return outcome if len(folder_problems(path)) == 1 else None  # the incomplete line only
    if outcome == "recording":
        ticks, problems = segment_problems(path)
        if ticks and not problems:
            held = f"{SEGMENTS}/ holds ticks 0..{ticks - 1}"
            return f"aborted at tick {ticks - 1} (killed while recording: {held})"
    return None


def cmd_check(args) -> int:
    """Exit status 0: every path whole; 3: whole, but a run folder is an aborted run (its
    line says at which tick); 2: a problem."""
    problems, stopped = [], []
    for path in map(Path, args.paths):
        why = aborted(path) if path.is_dir() else None
        if why is not None:
            stopped.append(f"{path}: {why}")
            found = check_path(path)
            problems += [p for p in found if "incomplete run" not in p and "no status" not in p]
        else:
            problems += check_path(path)
    for p in problems + stopped:
        print(f"platoon check: {p}", flush=True)
    if not problems and not stopped:
        print(f"platoon check: {len(args.paths)} whole", flush=True)
    return 2 if problems else 3 if stopped else 0


def add_check_arguments(p) -> None:
    p.add_argument("paths", nargs="+", metavar="PATH", help="run folder, .parquet, .rrd or .npz")
