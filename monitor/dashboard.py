"""The Rerun dashboard of a run: the one module that imports rerun (STYLE.md, one seam per
outside system). It maps run data to entities, stamps them with simulation time, logs the static
geometry once and builds the blueprint in one function (:func:`blueprint`). It only observes.

Timelines: ``sim_time`` (duration, simulation time [s]) and ``tick`` (sequence). Entities, with
j = 1..N the UAV index (1 is the platoon's head, the leader):

    platoon                               ViewCoordinates FRD: x north, y east, z down (NED), so
                                          the viewer puts altitude -p3 up
    platoon/ground                        static grid at p3 = 0
    platoon/uav/1/body                    the leader: Transform3D p_B, R_B (body -> {O})
    platoon/uav/1/body/shape              static airframe mesh, gold and larger (highlighted)
    platoon/followers                     static airframe mesh drawn at every follower's pose
                                          (InstancePoses3D p_B, R_B; instance i is UAV i+2)
    platoon/vnfs                          every VNF frame as three arrows R_N e1, e2, e3 at p_N
    platoon/full/h                        |h_j,j+1| of every link at every tick [m] (N-1
                                          values a tick; value i is the link that ends at UAV
                                          i+2; as timeseries.parquet's h)
    platoon/full/e, v_side                |e_j| = |p_B - p_N| [m] and the air-relative
                                          v(2) = e2^T R_B^T (p_B_dot - v_w) [m/s] of every UAV
                                          at every tick (N values; value i is UAV i+1)
    platoon/worst/h, e, v_side            the worst over the platoon (max |.|) at every tick
    platoon/plot/<name>                   what the plots show: one entity per quantity, a value
                                          per UAV (h: per link) and, for h, e and v_side, the
                                          worst case last; decimated to one row every
                                          ``plot_every`` ticks (default 10: 10 Hz), each the
                                          value of largest magnitude of its window, so no peak
                                          is lost; <name> is h, e, v_side, alpha, beta [deg],
                                          airspeed [m/s], thrust [N], body_rate (omega_B command
                                          p, q, r of every UAV [rad/s]), link_age [ticks],
                                          lag (the monitor's)
    platoon/full/link_age                 at every tick, for every follower j >= 2 (value
                                          j-2): the ticks since the newest VnfMsg j-1
    platoon/uav/<j>/health/link_drops     VnfMsg j-1 never received, cumulative (j >= 2)
    platoon/uav/<j>/health/deadline_misses, restarts    cumulative counts from the events
    platoon/chase                         the chase frame: a translation to the leader's p_B
                                          (no rotation), the 3D view's origin, so the view
                                          follows the platoon through the whole mission
    platoon/links                         segments p_Nj -> p_Nj+1 (that is l_j + h), coloured
                                          by |h_j,j+1| (green 0, yellow h_scale, red 2 h_scale)
    platoon/trails                        the last few seconds of every p_B, in the UAV colours
    platoon/labels                        the UAV numbers at p_B, in the UAV colours
    platoon/leader/u                      operator input u_user (u1, u2, u3)
    platoon/world/rtf                     the world's real-time factor (sim s per wall s)
    platoon/world/lag, late_ticks         a paced run's simulated clock behind the wall clock
                                          [s], and the ticks that overran their slot
    platoon/monitor/lag                   monitor lag behind the world [s] (logged - arrived),
                                          every tick; platoon/plot/lag decimated
    platoon/monitor/backlog, refused, late, cost_ms     its queue, refusals, late messages, cost
    platoon/events                        TextLog: faults, crashes, restarts, refused messages

Cost (bench/monitor.py measures it): Rerun's cost is per entity and row, not per value, in the
recording as in the viewer, so every batch of ticks goes out as one Arrow record batch
(``rr.send_record_batch``), a quantity of all UAVs is one entity with a value per UAV, the plots
read decimated series (a person cannot see 100 Hz on a plot a few hundred pixels wide) beside
the full-rate h, e and v_B(2), and the 3D scene is a few batched entities (instanced meshes,
arrow and strip batches) at a lower rate (``pose_every``).
"""

from __future__ import annotations

import colorsys
import functools
import time
import uuid
import warnings
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import rerun as rr
import rerun.blueprint as rrb
from platoon.monitor.quantities import TickFigures

APP_ID = "platoon"
TICK = "tick"
SIM_TIME = "sim_time"
ROOT = "platoon"
EVENTS = f"{ROOT}/events"
LINKS = f"{ROOT}/links"
TRAILS = f"{ROOT}/trails"
LABELS = f"{ROOT}/labels"
GROUND = f"{ROOT}/ground"
FOLLOWERS = f"{ROOT}/followers"
VNFS = f"{ROOT}/vnfs"
CHASE = f"{ROOT}/chase"
PLOT = f"{ROOT}/plot"
FULL = f"{ROOT}/full"

LEADER_COLOR = (255, 190, 0)
FOLLOWER_COLOR = (70, 110, 170)
WORST_COLOR = (230, 0, 120)  # the worst-case series; no UAV colour is near it
TEXT_LEVEL = {"info": "INFO", "warn": "WARN", "error": "ERROR", "debug": "DEBUG"}

FULL_NAMES = ("h", "e", "v_side", "link_age")  # at every tick, in platoon/full
PLOT_NAMES = ("h", "e", "v_side", "alpha", "beta", "airspeed", "thrust", "body_rate", "link_age")
# ... and the monitor's lag, plot/lag
WORST_NAMES = ("h", "e", "v_side")  # their plots end with the worst case
HEALTH_NAMES = ("link_drops", "deadline_misses", "restarts")  # per UAV, when they change
PLOT_EVERY = 10  # ticks per row of the plots' series (10 Hz at dt = 0.01 s)


def uav_path(j: int, name: str = "") -> str:
    """``platoon/uav/<j>`` or ``platoon/uav/<j>/<name>``."""
    return f"{ROOT}/uav/{j}" + (f"/{name}" if name else "")


def health_path(j: int, name: str) -> str:
    return f"{ROOT}/uav/{j}/health/{name}"


def worst_path(name: str) -> str:
    return f"{ROOT}/worst/{name}"


def full_path(name: str) -> str:
    """``platoon/full/<name>``: h, e, v_side or link_age of every UAV at every tick."""
    return f"{FULL}/{name}"


def plot_path(name: str) -> str:
    """``platoon/plot/<name>``: the decimated series a plot shows."""
    return f"{PLOT}/{name}"


def first_uav(name: str) -> int:
    """The UAV of value 0 of a per-UAV entity: 2 for the links' h and link_age, else 1."""
    return 2 if name in ("h", "link_age") else 1


def peaks(tick: np.ndarray, values: np.ndarray, every: int) -> tuple[np.ndarray, np.ndarray]:
    """Decimation that keeps every peak: the rows of ``values`` (T, k) at ``tick`` (T,) grouped
    in windows of ``every`` ticks (tick // every); per window and column the value of largest
    magnitude (sign kept; NaN only if the window has no value). Returns (the row index where
    each window starts (W,), the peaks (W, k))."""
    w = np.asarray(tick) // every
    starts = np.flatnonzero(np.r_[True, w[1:] != w[:-1]]) if len(w) else np.zeros(0, int)
    v = np.asarray(values, dtype=float).reshape(len(w), -1)
    out = np.empty((len(starts), v.shape[1]))
    cols = np.arange(v.shape[1])
    for r, (a, b) in enumerate(zip(starts, np.r_[starts[1:], len(w)], strict=True)):
        block = v[a:b]
        mag = np.abs(block)
        mag[np.isnan(mag)] = -1.0
        out[r] = block[mag.argmax(axis=0), cols]
    return starts, out


def recording_id(kind: str, name: str) -> str:
    """A stable recording id: every file of one run (a restarted monitor's too) merges in the
    viewer; ``kind`` is "run" (the monitor) or "sim" (platoon sim)."""
    return str(uuid.uuid5(uuid.NAMESPACE_URL, f"platoon/{kind}/{name}"))


def uav_color(j: int, n: int) -> tuple[int, int, int]:
    """UAV j's colour: the leader gold, the followers over hues 280..20 deg (violet, blue, green,
    yellow, orange), clear of WORST_COLOR's hue (330 deg); neighbours alternate in brightness."""
    if j == 1:
        return LEADER_COLOR
    f = (j - 2) / max(n - 2, 1)
    hue = (280.0 - 260.0 * f) / 360.0
    value = 0.85 if j % 2 == 0 else 0.62
    r, g, b = colorsys.hsv_to_rgb(hue, 0.8, value)
    return int(r * 255), int(g * 255), int(b * 255)


def link_colors(h_norm: np.ndarray, h_scale: float) -> np.ndarray:
    """RGB (.., 3) uint8 of |h|: green at 0, yellow at h_scale, red from 2 h_scale; grey NaN."""
    x = np.clip(np.nan_to_num(h_norm, nan=0.0) / h_scale, 0.0, 2.0)
    green, yellow, red = np.array([40, 180, 90]), np.array([240, 200, 0]), np.array([220, 30, 30])
    lo = x[..., None] <= 1.0
    c = np.where(
        lo, green + (yellow - green) * x[..., None], yellow + (red - yellow) * (x[..., None] - 1)
    )
    c = np.where(np.isnan(h_norm)[..., None], 128, c)
    return c.astype(np.uint8)


def airframe_mesh(scale: float) -> tuple[np.ndarray, np.ndarray]:
    """A delta wing with a fin in the body frame {B} (x forward, y right wing, z down) [m]."""
    s = scale
    vertices = np.array(
        [
            [1.0 * s, 0.0, 0.0],  # 0 nose
            [-0.6 * s, -1.1 * s, 0.0],  # 1 left wing tip
            [-0.6 * s, 1.1 * s, 0.0],  # 2 right wing tip
            [-0.4 * s, 0.0, 0.0],  # 3 tail
            [-0.7 * s, 0.0, -0.5 * s],  # 4 fin top (up is -z)
        ]
    )
    triangles = np.array([[0, 1, 3], [0, 3, 2], [0, 3, 4], [3, 4, 0]], dtype=np.uint32)
    return vertices, triangles


# ---------------------------------------------------------------------------------------------
# What the dashboard is given (plain arrays; no rerun types cross this module's boundary)


@dataclass(frozen=True, slots=True, kw_only=True)
class TickSeries:
    """Per-tick series of T ticks of N UAVs (NaN where unknown).

    figures: monitor.quantities.TickFigures; thrust (T, N) [N]; omega_B (T, N, 3) [rad/s];
    link_age (T, N-1) ticks, or None; lag (T,) monitor lag [s], or None.
    """

    tick: np.ndarray  # (T,) int64
    t: np.ndarray  # (T,) [s]
    figures: TickFigures
    thrust: np.ndarray
    omega_B: np.ndarray
    link_age: np.ndarray | None = None
    lag: np.ndarray | None = None


@dataclass(frozen=True, slots=True, kw_only=True)
class Poses:
    """Airframe and VNF poses of T' ticks (the 3D rate), and |h| for the links' colours."""

    tick: np.ndarray  # (T',)
    t: np.ndarray
    uav_p: np.ndarray  # (T', N, 3)
    uav_R: np.ndarray  # (T', N, 3, 3)
    vnf_p: np.ndarray  # (T', N, 3)
    vnf_R: np.ndarray  # (T', N, 3, 3)
    h_norm: np.ndarray  # (T', N-1)


# ---------------------------------------------------------------------------------------------
# Arrow columns


def _descriptor_meta(column) -> tuple[dict[bytes, bytes], pa.DataType]:
    d = column.component_descriptor()
    meta = {
        b"rerun:kind": b"data",
        b"rerun:archetype": d.archetype.encode(),
        b"rerun:component": d.component.encode(),
        b"rerun:component_type": d.component_type.encode(),
    }
    return meta, column.as_arrow_array().type


_SCALAR_META, _SCALAR_TYPE = _descriptor_meta(next(iter(rr.Scalars.columns(scalars=[0.0]))))


class _Batch:
    """One Arrow record batch of many entities sharing the index (tick, sim_time)."""

    def __init__(self, tick: np.ndarray, t: np.ndarray) -> None:
        self.n = len(tick)
        index = {b"rerun:kind": b"index"}
        self.fields = [
            pa.field(name, typ, metadata={**index, b"rerun:index_name": name.encode()})
            for name, typ in ((TICK, pa.int64()), (SIM_TIME, pa.duration("ns")))
        ]
        ns = np.round(np.asarray(t, dtype=np.float64) * 1e9).astype(np.int64)
        self.arrays = [pa.array(np.asarray(tick, dtype=np.int64)), pa.array(ns, pa.duration("ns"))]

    def scalars(self, path: str, values: np.ndarray) -> None:
        """values (T,) or (T, k): k scalars per tick on one entity."""
        v = np.ascontiguousarray(values, dtype=np.float64).reshape(self.n, -1)
        k = v.shape[1]
        offsets = pa.array(np.arange(0, (self.n + 1) * k, k, dtype=np.int32))
        self._add(
            path, _SCALAR_META, _SCALAR_TYPE, pa.ListArray.from_arrays(offsets, pa.array(v.ravel()))
        )

    def columns(self, path: str, columns) -> None:
        """Every column of ``columns`` (rerun ComponentColumns) on one entity."""
        for column in columns:
            self.column(path, column)

    def column(self, path: str, column, start: int = 0) -> None:
        """A rerun ComponentColumn (``rr.X.columns(...)``), rows start .. start+T."""
        meta, typ = _descriptor_meta(column)
        self._add(path, meta, typ, column.as_arrow_array().slice(start, self.n))

    def _add(self, path: str, meta: dict[bytes, bytes], typ: pa.DataType, array: pa.Array) -> None:
        m = dict(meta)
        m[b"rerun:entity_path"] = ("/" + path).encode()
        self.fields.append(pa.field(f"/{path}:{m[b'rerun:component'].decode()}", typ, metadata=m))
        self.arrays.append(array)

    def send(self, *recs) -> None:
        """To each of ``recs``: a RecordingStream, or a _Pending that gathers for one."""
        if len(self.fields) > 2 and self.n:
            batch = pa.RecordBatch.from_arrays(self.arrays, schema=pa.schema(self.fields))
            for rec in recs:
                if isinstance(rec, _Pending):
                    rec.add(batch)
                else:
                    rr.send_record_batch(batch, recording=rec)


class _Pending:
    """Record batches for a viewer's stream, sent together every ``period_s`` of wall time
    (batches of one kind joined into one): a viewer redraws on every batch it gets, and in
    software rendering a redraw costs more than the data."""

    def __init__(self, rec: rr.RecordingStream, period_s: float, clock=time.monotonic) -> None:
        self.rec, self.period_s, self.clock = rec, period_s, clock
        self.batches: dict[tuple[str, ...], list[pa.RecordBatch]] = {}
        self.next_at = clock() + period_s

    def add(self, batch: pa.RecordBatch) -> None:
        self.batches.setdefault(tuple(batch.schema.names), []).append(batch)
        if self.clock() >= self.next_at:
            self.flush()

    def flush(self) -> None:
        groups, self.batches = self.batches, {}
        self.next_at = self.clock() + self.period_s
        for batches in groups.values():
            table = pa.Table.from_batches(batches).combine_chunks()
            for batch in table.to_batches():
                rr.send_record_batch(batch, recording=self.rec)


# ---------------------------------------------------------------------------------------------
# The blueprint


def _time_axis(duration: float | None):
    """The plots' time axis: the whole run, 0 to its duration, so a live plot fills from the
    left and shows how far the run has come (None: fitted to the data)."""
    if duration is None:
        return None
    return rrb.TimeAxis(
        view_range=rr.TimeRange(
            start=rrb.TimeRangeBoundary.absolute(seconds=0.0),
            end=rrb.TimeRangeBoundary.absolute(seconds=float(duration)),
        )
    )


def _series_view(name: str, entity: str, n: int, duration: float | None):
    return _view(name, [f"+ {plot_path(entity)}"], n, duration)


def _health_view(name: str, entity: str, n: int, duration: float | None, first: int = 1):
    return _view(name, [f"+ {health_path(j, entity)}" for j in range(first, n + 1)], n, duration)


def _view(name: str, contents: list[str], n: int, duration: float | None):
    return rrb.TimeSeriesView(
        name=name,
        origin="/",
        contents=contents,
        plot_legend=rrb.PlotLegend(visible=n <= 8),
        axis_x=_time_axis(duration),
    )


def camera(offsets: np.ndarray, altitude: float) -> tuple[np.ndarray, np.ndarray]:
    """(eye position, look target) of the chase camera in the chase frame (platoon/chase: NED
    axes, origin at the leader; ``altitude`` is no longer needed there and kept for callers):
    it looks at the middle of the platoon, from behind it, to its left and above, far enough
    to keep the whole formation in sight while it turns."""
    del altitude  # the chase frame moves with the leader
    offsets = np.asarray(offsets, dtype=float).reshape(-1, 3)
    length = float(np.abs(offsets[:, 0]).sum()) if len(offsets) else 0.0
    width = float(np.abs(offsets[:, 1]).sum()) if len(offsets) else 0.0
    reach = max(length, width, 10.0)
    target = np.array([-0.5 * length, 0.0, 0.0])
    eye = target + np.array([-0.6 * reach - 10.0, -0.9 * reach - 10.0, -0.6 * reach - 8.0])
    return eye, target


def blueprint(
    n_uavs: int,
    eye: tuple[np.ndarray, np.ndarray] | None = None,
    duration: float | None = None,
) -> rrb.Blueprint:
    """The layout: the 3D view (in the chase frame, so it follows the platoon) over the events,
    the |h| / |e| / v_B(2) plots (every UAV plus the worst case), and tabs of flight figures
    (alpha, beta, airspeed, thrust, body rates, operator input) and health (link age and drops,
    deadline misses, restarts, the world's real-time factor, the monitor's lag). The plots read
    the decimated platoon/plot series over the run's ``duration`` [s] (None: fitted)."""
    n = n_uavs
    view3d = rrb.Spatial3DView(
        name="platoon (NED, altitude up; follows the leader)",
        origin=CHASE,
        contents=[
            f"+ {ROOT}/**",
            f"- {ROOT}/worst/**",
            f"- {ROOT}/world/**",
            f"- {ROOT}/monitor/**",
            f"- {ROOT}/leader/**",
            f"- {FULL}/**",
            f"- {PLOT}/**",
        ],
        eye_controls=rrb.EyeControls3D(
            eye_up=(0.0, 0.0, -1.0),  # altitude -p3 is up
            **({} if eye is None else {"position": eye[0], "look_target": eye[1]}),
        ),
        line_grid=rrb.LineGrid3D(visible=False),  # platoon/ground is the ground, at p3 = 0
    )
    events = rrb.TextLogView(name="events", origin=EVENTS)
    health = rrb.Vertical(
        _series_view("link message age [ticks]", "link_age", n, duration),
        _health_view("link drops", "link_drops", n, duration, first=2),
        _health_view("deadline misses", "deadline_misses", n, duration),
        _health_view("restarts", "restarts", n, duration),
        rrb.TimeSeriesView(
            name="world real-time factor, lag [s]; monitor lag [s]",
            origin="/",
            contents=[f"+ {ROOT}/world/rtf", f"+ {ROOT}/world/lag", f"+ {plot_path('lag')}"],
            axis_x=_time_axis(duration),
        ),
        name="health",
    )
    flight = rrb.Vertical(
        _series_view("angle of attack [deg]", "alpha", n, duration),
        _series_view("sideslip [deg]", "beta", n, duration),
        _series_view("airspeed [m/s]", "airspeed", n, duration),
        _series_view("thrust [N]", "thrust", n, duration),
        _series_view("body rates [rad/s]", "body_rate", n, duration),
        rrb.TimeSeriesView(
            name="operator input", origin=f"{ROOT}/leader", axis_x=_time_axis(duration)
        ),
        name="flight",
    )
    monitor = rrb.TimeSeriesView(name="monitor", origin=f"{ROOT}/monitor")
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(view3d, events, row_shares=[3, 1]),
            rrb.Vertical(
                _series_view("|h| formation error [m]", "h", n, duration),
                _series_view("|e| tracking error [m]", "e", n, duration),
                _series_view("v(2) sideways air-relative velocity [m/s]", "v_side", n, duration),
            ),
            rrb.Tabs(health, flight, monitor, name="health / flight"),
            column_shares=[4, 3, 3],
        ),
        rrb.TimePanel(timeline=SIM_TIME, state="collapsed"),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
    )


# ---------------------------------------------------------------------------------------------
# The dashboard


class Dashboard:
    """A Rerun recording of one run, written to ``path`` (a .rrd file) and, if given, streamed
    to a viewer's gRPC url (``rerun+http://127.0.0.1:PORT/proxy``).

    ``setup`` logs the static geometry and styles once; then ``log_series``, ``log_poses``,
    ``log_counters``, ``log_scalars`` and ``log_event`` stamp everything with simulation time.
    ``close`` flushes and finishes the file (a context manager does it too).
    """

    def __init__(
        self,
        *,
        n_uavs: int,
        path: str | Path | None,
        grpc_url: str | None = None,
        rec_id: str,
        name: str,
        h_scale: float = 1.0,
        trail_points: int = 30,
        body_scale: float = 0.7,
        vnf_axis: float = 1.0,
        eye: tuple[np.ndarray, np.ndarray] | None = None,
        plot_every: int = PLOT_EVERY,
        duration: float | None = None,
        viewer_every_s: float = 0.5,
        detail_every: int = 20,
    ) -> None:
        if plot_every < 1:
            raise ValueError(f"plot_every must be >= 1, got {plot_every}")
        self.n = n_uavs
        self.plot_every = plot_every
        self.detail_every = detail_every  # ticks between the VNF axes' and trails' rows
        # the rows of the plots' series not yet in a complete window: tick, t, name -> values
        self._pending: tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]] | None = None
        self.path = Path(path) if path is not None else None
        self.h_scale = h_scale
        self.body_scale = body_scale
        self.vnf_axis = vnf_axis
        self._trail: deque[np.ndarray] = deque(maxlen=trail_points)
        # the last known pose of every airframe and VNF, held where a tick lacks one
        self._held = {
            "uav_p": np.zeros((n_uavs, 3)),
            "uav_R": np.broadcast_to(np.eye(3), (n_uavs, 3, 3)).copy(),
            "vnf_p": np.zeros((n_uavs, 3)),
            "vnf_R": np.broadcast_to(np.eye(3), (n_uavs, 3, 3)).copy(),
        }
        self._closed = False
        if self.path is None and grpc_url is None:
            raise ValueError("a dashboard needs a file path or a gRPC url")
        bp = blueprint(n_uavs, eye, duration)
        # the file gets everything; a viewer only what its views show (the plots' decimated
        # series, not the full-rate ones): what it must ingest live is what it draws
        self.rec = self._stream(rec_id, name, bp, self.path, None if self.path else grpc_url)
        self.streams = [self.rec]
        self._viewer: _Pending | None = None  # what goes to the viewer, in batches
        self._out: list = [self.rec]  # where the views' data go
        if self.path is not None and grpc_url is not None:
            self.streams.append(self._stream(rec_id, name, bp, None, grpc_url))
            self._viewer = _Pending(self.streams[-1], viewer_every_s)
            self._out.append(self._viewer)

    @staticmethod
    def _stream(rec_id: str, name: str, bp, path: Path | None, grpc_url: str | None):
        rec = rr.RecordingStream(APP_ID, recording_id=rec_id, send_properties=True)
        rr.set_log_time_enabled(False, recording=rec)
        rr.set_log_tick_enabled(False, recording=rec)
        sinks: list = []
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            sinks.append(rr.FileSink(str(path)))
        if grpc_url is not None:
            sinks.append(rr.GrpcSink(grpc_url))
        rec.set_sinks(*sinks, default_blueprint=bp)
        rec.send_recording_name(name)
        return rec

    # --- static
    def setup(self, *, ground_extent: float = 1500.0, ground_spacing: float = 100.0) -> None:
        """Static: view coordinates, ground grid, airframe meshes, VNF axes, series styles."""
        for rec in self.streams:
            self._log_scene(rec, ground_extent, ground_spacing)
            self._log_styles(rec)

    def _log_scene(self, rec, ground_extent: float, ground_spacing: float) -> None:
        """The 3D scene's static parts: coordinates, ground, meshes, arrows, trails, labels."""
        n = self.n
        static = functools.partial(rr.log, static=True, recording=rec)
        static(ROOT, rr.ViewCoordinates.FRD)  # NED: down is down
        static(CHASE, rr.ViewCoordinates.FRD)
        a = ground_extent
        ticks = np.arange(-a, a + ground_spacing / 2, ground_spacing)
        strips = [[[x, -a, 0.0], [x, a, 0.0]] for x in ticks]
        strips += [[[-a, y, 0.0], [a, y, 0.0]] for y in ticks]
        static(GROUND, rr.LineStrips3D(strips, colors=[(150, 150, 150)], radii=[0.2]))

        def mesh(scale: float, color: tuple[int, int, int]) -> rr.Mesh3D:
            v, tri = airframe_mesh(scale)
            return rr.Mesh3D(vertex_positions=v, triangle_indices=tri, albedo_factor=(*color, 255))

        static(uav_path(1, "body/shape"), mesh(self.body_scale * 1.6, LEADER_COLOR))
        if n >= 2:
            static(FOLLOWERS, mesh(self.body_scale, FOLLOWER_COLOR))
        colors = [uav_color(j, n) for j in range(1, n + 1)]
        axes = [(230, 60, 60), (60, 180, 60), (60, 90, 230)] * n  # e1 red, e2 green, e3 blue
        static(VNFS, rr.Arrows3D.from_fields(colors=axes, radii=0.03))
        static(TRAILS, rr.LineStrips3D.from_fields(colors=colors, radii=0.05))
        labels = ["leader" if j == 1 else str(j) for j in range(1, n + 1)]
        static(LABELS, rr.Points3D.from_fields(colors=colors, radii=0.12, labels=labels))
        static(LINKS, rr.LineStrips3D.from_fields(radii=0.08))

    def _log_styles(self, rec) -> None:
        """The series' names, colours and widths: per UAV, the worst cases, the health."""
        n = self.n
        static = functools.partial(rr.log, static=True, recording=rec)
        colors = [uav_color(j, n) for j in range(1, n + 1)]
        labels = ["leader" if j == 1 else f"UAV {j}" for j in range(1, n + 1)]
        for name in PLOT_NAMES:
            first = first_uav(name)
            c, lab = colors[first - 1 :], labels[first - 1 :]
            if name == "body_rate":
                c = [x for x in c for _ in range(3)]
                lab = [f"{x} {axis}" for x in lab for axis in "pqr"]
            widths = [1.0] * len(c)
            if name in FULL_NAMES:
                static(full_path(name), rr.SeriesLines(colors=c, names=lab))
            if name in WORST_NAMES:
                c, lab, widths = [*c, WORST_COLOR], [*lab, "worst"], [*widths, 2.5]
            static(plot_path(name), rr.SeriesLines(colors=c, names=lab, widths=widths))
        for j in range(1, n + 1):
            for name in HEALTH_NAMES:
                if not (name.startswith("link") and j == 1):
                    style = rr.SeriesLines(colors=[colors[j - 1]], names=[labels[j - 1]])
                    static(health_path(j, name), style)
        for name in WORST_NAMES:
            worst = rr.SeriesLines(colors=[WORST_COLOR], names=["worst"], widths=[2.5])
            static(worst_path(name), worst)
        for path, label in (
            (f"{ROOT}/world/rtf", "world real-time factor"),
            (f"{ROOT}/world/lag", "world lag behind the wall clock [s]"),
            (f"{ROOT}/world/late_ticks", "late ticks"),
            (f"{ROOT}/monitor/lag", "monitor lag [s]"),
            (plot_path("lag"), "monitor lag [s]"),
        ):
            static(path, rr.SeriesLines(names=[label], widths=[1.5]))
        static(f"{ROOT}/leader/u", rr.SeriesLines(names=["u1 (forward)", "u2 (yaw)", "u3 (pitch)"]))

    # --- per tick
    def log_series(self, s: TickSeries, *, worst: bool = True, final: bool = False) -> None:
        """The per-tick series of T ticks: h, e, v_B(2) of every UAV at every tick
        (platoon/full), the worst cases at every tick (``worst`` False leaves them out: see
        :meth:`log_worst`), the link ages and the monitor's lag at every tick, and the plots'
        decimated series of every complete window of plot_every ticks (``final``: the last,
        incomplete one too; :meth:`close` sends it otherwise)."""
        f = s.figures
        b = _Batch(s.tick, s.t)
        if self.n >= 2:
            b.scalars(full_path("h"), f.h_norm)
        b.scalars(full_path("e"), f.e_norm)
        b.scalars(full_path("v_side"), f.v_side)
        if worst:
            self._add_worst(b, f.h_worst, f.e_worst, f.v_side_worst)
        if s.link_age is not None and self.n >= 2:
            b.scalars(full_path("link_age"), s.link_age)
        if s.lag is not None:
            b.scalars(f"{ROOT}/monitor/lag", s.lag)
        b.send(self.rec)
        self._plot(s, final=final)

    def _plot(self, s: TickSeries, *, final: bool) -> None:
        """Queue the rows of the plots' series; send the complete windows (all if final)."""
        f, deg = s.figures, 180.0 / np.pi
        rows = {
            "e": np.column_stack((f.e_norm, f.e_worst)),
            "v_side": np.column_stack((f.v_side, f.v_side_worst)),
            "alpha": f.alpha * deg,
            "beta": f.beta * deg,
            "airspeed": f.airspeed,
            "thrust": s.thrust,
            "body_rate": np.asarray(s.omega_B).reshape(len(s.tick), -1),
        }
        if self.n >= 2:
            rows["h"] = np.column_stack((f.h_norm, f.h_worst))
            if s.link_age is not None:
                rows["link_age"] = s.link_age
        if s.lag is not None:
            rows["lag"] = np.asarray(s.lag).reshape(-1, 1)
        tick, t = np.asarray(s.tick, dtype=np.int64), np.asarray(s.t, dtype=float)
        if self._pending is not None:
            p_tick, p_t, p_rows = self._pending
            tick, t = np.concatenate((p_tick, tick)), np.concatenate((p_t, t))
            rows = {k: np.concatenate((p_rows[k], v)) for k, v in rows.items() if k in p_rows}
        self._pending = None
        if not final and len(tick):  # the last window may get more rows
            last = tick // self.plot_every == tick[-1] // self.plot_every
            keep = int(np.argmax(last))
            self._pending = (tick[keep:], t[keep:], {k: v[keep:] for k, v in rows.items()})
            tick, t, rows = tick[:keep], t[:keep], {k: v[:keep] for k, v in rows.items()}
        if not len(tick):
            return
        b = None
        for name, v in rows.items():
            starts, values = peaks(tick, v, self.plot_every)
            if b is None:
                b = _Batch(tick[starts], t[starts])
            b.scalars(plot_path(name), values)
        if b is not None:
            b.send(*self._out)

    def flush_plots(self) -> None:
        """Send the plots' last, incomplete window (the run has ended)."""
        if self._pending is not None:
            tick, t, rows = self._pending
            self._pending = None
            b = _Batch(tick[:1], t[:1])
            for name, v in rows.items():
                b.scalars(plot_path(name), peaks(tick, v, self.plot_every)[1][:1])
            b.send(*self._out)

    def _add_worst(self, b: _Batch, h: np.ndarray, e: np.ndarray, v_side: np.ndarray) -> None:
        if self.n >= 2:
            b.scalars(worst_path("h"), h)
        b.scalars(worst_path("e"), e)
        b.scalars(worst_path("v_side"), v_side)

    def log_worst(self, tick, t, h: np.ndarray, e: np.ndarray, v_side: np.ndarray) -> None:
        """The worst cases over the platoon of T ticks: max |h|, max |e|, max |v_B(2)|."""
        b = _Batch(np.asarray(tick), np.asarray(t))
        self._add_worst(b, h, e, v_side)
        b.send(self.rec)

    def log_poses(self, p: Poses) -> None:
        """The 3D scene at T' ticks, in one record batch: the leader's transform (and the chase
        frame), the followers' instance poses, the links coloured by |h| and the labels; at the
        ticks that are multiples of detail_every, the VNF axes and the trails too."""
        T, n = len(p.tick), self.n
        if T == 0:
            return
        uav_p = self._hold("uav_p", p.uav_p)
        uav_R = self._hold("uav_R", p.uav_R)
        vnf_p = self._hold("vnf_p", p.vnf_p)
        vnf_R = self._hold("vnf_R", p.vnf_R)
        b = _Batch(p.tick, p.t)
        b.columns(
            uav_path(1, "body"), rr.Transform3D.columns(translation=uav_p[:, 0], mat3x3=uav_R[:, 0])
        )
        b.columns(CHASE, rr.Transform3D.columns(translation=uav_p[:, 0]))  # the chase frame
        if n >= 2:
            poses = rr.InstancePoses3D.columns(
                translations=uav_p[:, 1:].reshape(-1, 3), mat3x3=uav_R[:, 1:].reshape(-1, 3, 3)
            ).partition([n - 1] * T)
            b.columns(FOLLOWERS, poses)
            segs = np.stack((vnf_p[:, :-1], vnf_p[:, 1:]), axis=2).reshape(-1, 2, 3)
            colors = link_colors(p.h_norm, self.h_scale).reshape(-1, 3)
            strips = rr.LineStrips3D.columns(strips=list(segs), colors=colors)
            b.columns(LINKS, strips.partition([n - 1] * T))
        b.columns(LABELS, rr.Points3D.columns(positions=uav_p.reshape(-1, 3)).partition([n] * T))
        b.send(*self._out)
        rows = np.flatnonzero(np.asarray(p.tick) % self.detail_every == 0)
        if len(rows):
            self._log_details(p, rows, uav_p[rows], vnf_p[rows], vnf_R[rows])

    def _log_details(self, p: Poses, rows: np.ndarray, uav_p, vnf_p, vnf_R) -> None:
        """The 3D scene's details at the rows of every detail_every-th tick: the VNF axes and
        the trails (a point per row)."""
        T, n = len(rows), self.n
        b = _Batch(np.asarray(p.tick)[rows], np.asarray(p.t)[rows])
        # VNF axes: 3 arrows per frame, R_N e_i scaled, from p_N (the columns of R_N)
        vectors = self.vnf_axis * vnf_R.transpose(0, 1, 3, 2)  # (T', N, axis i, R e_i)
        origins = np.broadcast_to(vnf_p[:, :, None, :], vectors.shape)
        arrows = rr.Arrows3D.columns(origins=origins.reshape(-1, 3), vectors=vectors.reshape(-1, 3))
        b.columns(VNFS, arrows.partition([3 * n] * T))
        trails = []
        for r in range(T):
            self._trail.append(uav_p[r])
            trails.extend(np.stack(self._trail, axis=1))  # N strips of the last K positions
        b.columns(TRAILS, rr.LineStrips3D.columns(strips=trails).partition([n] * T))
        b.send(*self._out)

    def _hold(self, name: str, a: np.ndarray) -> np.ndarray:
        """a (T', N, ...) with every UAV's NaN rows replaced by its last known value."""
        held = self._held[name]
        out = np.array(a, dtype=float)
        for r in range(out.shape[0]):
            bad = np.isnan(out[r].reshape(self.n, -1)).any(axis=1)
            out[r][bad] = held[bad]
            held[...] = out[r]
        return out

    def log_counters(self, tick, t, name: str, values: np.ndarray, first: int) -> None:
        """Cumulative health counters (logged when they change): tick, t (T,), values (T, M),
        column i is UAV first+i's."""
        values = np.asarray(values, dtype=float).reshape(len(np.atleast_1d(tick)), -1)
        b = _Batch(np.atleast_1d(tick), np.atleast_1d(t))
        for i in range(values.shape[1]):
            b.scalars(health_path(first + i, name), values[:, i])
        b.send(*self._out)

    def log_scalars(self, tick: np.ndarray, t: np.ndarray, series: dict[str, np.ndarray]) -> None:
        """Series of ``platoon/<name>`` (e.g. "world/rtf", "leader/u"), values (T,) or (T, k)."""
        b = _Batch(np.asarray(tick), np.asarray(t))
        for name, v in series.items():
            b.scalars(f"{ROOT}/{name}", v)
        b.send(*self._out)

    def log_event(self, tick: int, t: float, level: str, text: str) -> None:
        """A text log entry at its simulation time; level one of info, warn, error, debug."""
        for rec in self.streams:
            rr.set_time(TICK, sequence=int(tick), recording=rec)
            rr.set_time(SIM_TIME, duration=float(t), recording=rec)
            rr.log(EVENTS, rr.TextLog(text, level=TEXT_LEVEL.get(level, "INFO")), recording=rec)

    # --- files
    def append_file(self, path: str | Path) -> bool:
        """Re-send the recording in an earlier .rrd (a restarted monitor keeps its history in
        one file); False if it could not be read (it is left in place)."""
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # a file without footer (a killed monitor)
                stream = rr.chunk.RrdReader(path).stream()
                rr.send_chunks(stream, recording=self.rec)
            return True
        except Exception:  # any reader error: keep the old file, start afresh
            return False

    def flush(self) -> None:
        if self._viewer is not None:
            self._viewer.flush()
        for rec in self.streams:
            rec.flush()

    def close(self) -> None:
        """Flush and finish the sinks (the file gets its footer). Idempotent."""
        if self._closed:
            return
        self._closed = True
        self.flush_plots()
        self.flush()
        for rec in self.streams:
            rec.disconnect()

    def __enter__(self) -> Dashboard:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
