"""The in-process run as a Rerun recording: the same entities, timelines and blueprint as the
monitor's ``monitor.rrd`` of a distributed run (monitor/dashboard.py), so a ``platoon sim`` run
and a ``platoon run`` open side by side in one viewer (``rerun sim.rrd run/monitor.rrd``) and
compare entity by entity.

    write_rrd(path, recording, stats)

From the Recording (every ``output.record_every``-th tick): per UAV |h|, |e|, v_B(2), alpha,
beta, airspeed, thrust and the body-rate command, the airframe and VNF poses (every
``pose_every``-th recorded row); from the TickStats (every tick): the worst case of |h|, |e| and
|v_B(2)| over the platoon. There is no transport in process, so no health series.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from platoon.monitor.dashboard import Dashboard, Poses, TickSeries, camera, recording_id
from platoon.monitor.quantities import TickFigures
from platoon.tools.recording import Recording, TickStats
from platoon.tools.runfolder import atomic_path

CHUNK_ROWS = 1000  # rows per record batch


def _norm(a: np.ndarray) -> np.ndarray:
    return np.sqrt(np.einsum("...i,...i->...", a, a))


def write_rrd(
    path: str | Path,
    recording: Recording,
    stats: TickStats | None = None,
    *,
    name: str | None = None,
    pose_every: int = 5,
) -> Path:
    """Write ``recording`` (and the full-rate worst cases of ``stats``) as a .rrd at path;
    returns the path. ``name``: the recording's name in the viewer (default: the file's
    folder name)."""
    path = Path(path)
    rec = recording
    n = rec.n_uavs
    name = name or path.parent.name or path.stem
    every = int(rec.tick[1] - rec.tick[0]) if rec.n_rows > 1 else 1  # output.record_every
    dt = float(rec.t[1] - rec.t[0]) / every if rec.n_rows > 1 else 0.01
    stride = max(1, round(pose_every / every))  # recorded rows between poses
    l_guess = rec.vnf_p[0, :-1] - rec.vnf_p[0, 1:]  # the camera only: the platoon's extent
    eye = camera(l_guess, float(-rec.vnf_p[0, 0, 2]))
    with (
        atomic_path(path) as tmp,
        Dashboard(  # written whole or not at all (tools/runfolder.py)
            n_uavs=n,
            path=tmp,
            rec_id=recording_id("sim", name),
            name=f"sim {name}",
            eye=eye,
            trail_points=max(2, round(3.0 / (dt * every * stride))),
        ) as dash,
    ):
        dash.setup()
        for lo in range(0, rec.n_rows, CHUNK_ROWS):
            sl = slice(lo, min(lo + CHUNK_ROWS, rec.n_rows))
            dash.log_series(_series(rec, sl), worst=stats is None)
            rows = np.arange(sl.start, sl.stop)
            dash.log_poses(_poses(rec, rows[rows % stride == 0]))
        if stats is not None:
            _log_stats(dash, stats, name)
    return path


def _series(rec: Recording, sl: slice) -> TickSeries:
    """The recorded rows ``sl`` as the dashboard's time series."""
    h_norm = _norm(rec.h[sl])
    e_norm = _norm(rec.e[sl])
    figures = TickFigures(
        h_norm=h_norm,
        e_norm=e_norm,
        v_side=rec.v_side[sl],
        alpha=rec.alpha[sl],
        beta=rec.beta[sl],
        airspeed=rec.airspeed[sl],
        h_worst=h_norm.max(axis=1) if rec.n_uavs > 1 else np.zeros(h_norm.shape[0]),
        e_worst=e_norm.max(axis=1),
        v_side_worst=np.abs(rec.v_side[sl]).max(axis=1),
    )
    return TickSeries(
        tick=rec.tick[sl], t=rec.t[sl], figures=figures, thrust=rec.uav_f_t[sl],
        omega_B=rec.omega_B[sl],
    )  # fmt: skip


def _poses(rec: Recording, rows: np.ndarray) -> Poses:
    """The poses of the recorded rows ``rows``."""
    return Poses(
        tick=rec.tick[rows],
        t=rec.t[rows],
        uav_p=rec.uav_p[rows],
        uav_R=rec.uav_R[rows],
        vnf_p=rec.vnf_p[rows],
        vnf_R=rec.vnf_R[rows],
        h_norm=_norm(rec.h[rows]),
    )


def _log_stats(dash: Dashboard, stats: TickStats, name: str) -> None:
    """The full-rate worst cases of every tick, and the run's end as an event."""
    ticks = np.arange(stats.n_ticks, dtype=np.int64)
    for lo in range(0, stats.n_ticks, 10 * CHUNK_ROWS):
        sl = slice(lo, min(lo + 10 * CHUNK_ROWS, stats.n_ticks))
        dash.log_worst(
            ticks[sl], stats.t[sl], stats.h_max[sl], stats.e_max[sl], stats.v_side_max[sl]
        )
    diverged = not bool(np.all(stats.finite))
    dash.log_event(
        stats.n_ticks - 1,
        float(stats.t[-1]),
        "error" if diverged else "info",
        f"platoon sim {name}: {stats.n_ticks} ticks, " + ("diverged" if diverged else "finite"),
    )
