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
    platoon/uav/<j>/h                     |h_j-1,j| [m], the link (j-1) -> j that ends at UAV j
                                          (j >= 2; as timeseries.parquet files h)
    platoon/uav/<j>/e                     |e_j| = |p_B - p_N| [m]
    platoon/uav/<j>/v_side                v(2) = e2^T R_B^T (p_B_dot - v_w), air-relative [m/s]
    platoon/uav/<j>/alpha, beta           angle of attack, sideslip [deg]
    platoon/uav/<j>/airspeed              |v| [m/s]
    platoon/uav/<j>/thrust                f_t [N]
    platoon/uav/<j>/body_rate             omega_B command (p, q, r) [rad/s]
    platoon/uav/<j>/health/link_age       ticks since the newest VnfMsg j-1 (j >= 2), at tick k
    platoon/uav/<j>/health/link_drops     VnfMsg j-1 never received, cumulative (j >= 2)
    platoon/uav/<j>/health/deadline_misses, restarts    cumulative counts from the events
    platoon/worst/h, e, v_side            the worst over the platoon (max |.|)
    platoon/links                         segments p_Nj -> p_Nj+1 (that is l_j + h), coloured
                                          by |h_j,j+1| (green 0, yellow h_scale, red 2 h_scale)
    platoon/trails                        the last few seconds of every p_B, in the UAV colours
    platoon/labels                        the UAV numbers at p_B, in the UAV colours
    platoon/leader/u                      operator input u_user (u1, u2, u3)
    platoon/world/rtf                     the world's real-time factor (sim s per wall s)
    platoon/monitor/lag                   monitor lag behind the world [s] (logged - arrived)
    platoon/monitor/backlog, refused, late, cost_ms     its queue, refusals, late messages, cost
    platoon/events                        TextLog: faults, crashes, restarts, refused messages

Cost (bench/monitor.py measures it): Rerun's cost is per entity and batch, not per row, so
every batch of ticks goes out as one Arrow record batch (``rr.send_record_batch``, one column
per entity), the 3D scene as a few batched entities (instanced meshes, arrow and strip batches)
rather than 2 N transforms, at a lower rate.
"""

from __future__ import annotations

import colorsys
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

LEADER_COLOR = (255, 190, 0)
FOLLOWER_COLOR = (70, 110, 170)
WORST_COLOR = (230, 0, 120)  # the worst-case series; no UAV colour is near it
TEXT_LEVEL = {"info": "INFO", "warn": "WARN", "error": "ERROR", "debug": "DEBUG"}

SERIES_NAMES = ("h", "e", "v_side", "alpha", "beta", "airspeed", "thrust", "body_rate")
HEALTH_NAMES = ("link_age", "link_drops", "deadline_misses", "restarts")


def uav_path(j: int, name: str = "") -> str:
    """``platoon/uav/<j>`` or ``platoon/uav/<j>/<name>``."""
    return f"{ROOT}/uav/{j}" + (f"/{name}" if name else "")


def health_path(j: int, name: str) -> str:
    return f"{ROOT}/uav/{j}/health/{name}"


def worst_path(name: str) -> str:
    return f"{ROOT}/worst/{name}"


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


def concat_series(parts: list[TickSeries]) -> TickSeries:
    """The TickSeries of consecutive batches, joined along the tick axis."""
    if len(parts) == 1:
        return parts[0]

    def cat(name: str, objs) -> np.ndarray | None:
        arrays = [getattr(o, name) for o in objs]
        return None if any(a is None for a in arrays) else np.concatenate(arrays)

    figs = [p.figures for p in parts]
    figures = TickFigures(**{f: cat(f, figs) for f in TickFigures.__slots__})
    names = ("tick", "t", "thrust", "omega_B", "link_age", "lag")
    return TickSeries(figures=figures, **{f: cat(f, parts) for f in names})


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
        n = len(tick)
        self.n = n
        self.fields = [
            pa.field(
                TICK, pa.int64(), metadata={b"rerun:kind": b"index", b"rerun:index_name": b"tick"}
            ),
            pa.field(
                SIM_TIME,
                pa.duration("ns"),
                metadata={b"rerun:kind": b"index", b"rerun:index_name": b"sim_time"},
            ),
        ]
        self.arrays = [
            pa.array(np.asarray(tick, dtype=np.int64)),
            pa.array(
                np.round(np.asarray(t, dtype=np.float64) * 1e9).astype(np.int64), pa.duration("ns")
            ),
        ]

    def scalars(self, path: str, values: np.ndarray) -> None:
        """values (T,) or (T, k): k scalars per tick on one entity."""
        v = np.ascontiguousarray(values, dtype=np.float64).reshape(self.n, -1)
        k = v.shape[1]
        offsets = pa.array(np.arange(0, (self.n + 1) * k, k, dtype=np.int32))
        self._add(
            path, _SCALAR_META, _SCALAR_TYPE, pa.ListArray.from_arrays(offsets, pa.array(v.ravel()))
        )

    def column(self, path: str, column, start: int = 0) -> None:
        """A rerun ComponentColumn (``rr.X.columns(...)``), rows start .. start+T."""
        meta, typ = _descriptor_meta(column)
        self._add(path, meta, typ, column.as_arrow_array().slice(start, self.n))

    def _add(self, path: str, meta: dict[bytes, bytes], typ: pa.DataType, array: pa.Array) -> None:
        m = dict(meta)
        m[b"rerun:entity_path"] = ("/" + path).encode()
        self.fields.append(pa.field(f"/{path}:{m[b'rerun:component'].decode()}", typ, metadata=m))
        self.arrays.append(array)

    def send(self, rec: rr.RecordingStream) -> None:
        if len(self.fields) > 2 and self.n:
            batch = pa.RecordBatch.from_arrays(self.arrays, schema=pa.schema(self.fields))
            rr.send_record_batch(batch, recording=rec)


# ---------------------------------------------------------------------------------------------
# The blueprint


def _series_view(name: str, entity: str, n: int, *, first: int = 1, worst: bool = True):
    contents = [f"+ {uav_path(j, entity)}" for j in range(first, n + 1)]
    if worst:
        contents.append(f"+ {worst_path(entity)}")
    return rrb.TimeSeriesView(
        name=name,
        origin="/",
        contents=contents,
        plot_legend=rrb.PlotLegend(visible=n <= 8),
    )


def _health_view(name: str, entity: str, n: int, first: int = 1):
    return rrb.TimeSeriesView(
        name=name,
        origin="/",
        contents=[f"+ {health_path(j, entity)}" for j in range(first, n + 1)],
        plot_legend=rrb.PlotLegend(visible=n <= 8),
    )


def camera(offsets: np.ndarray, altitude: float) -> tuple[np.ndarray, np.ndarray]:
    """(eye position, look target) in {O} for the start of a run, a chase camera: it looks at
    the leader (at (0, 0, -altitude)), from behind the platoon, to its left and above; the 3D
    view then tracks the leader."""
    offsets = np.asarray(offsets, dtype=float).reshape(-1, 3)
    length = float(np.abs(offsets[:, 0]).sum()) if len(offsets) else 0.0
    width = float(np.abs(offsets[:, 1]).sum()) if len(offsets) else 0.0
    reach = max(length, width, 10.0)
    target = np.array([0.0, 0.0, -altitude])
    eye = target + np.array([-length - 0.3 * reach - 10.0, -0.5 * reach - 10.0, -0.4 * reach - 8.0])
    return eye, target


def blueprint(n_uavs: int, eye: tuple[np.ndarray, np.ndarray] | None = None) -> rrb.Blueprint:
    """The layout: the 3D view over the events, the |h| / |e| / v_B(2) plots (every UAV plus the
    worst case), and tabs of health (link age and drops, deadline misses, restarts, the world's
    real-time factor, the monitor's lag) and flight figures (alpha, beta, airspeed, thrust, body
    rates, operator input)."""
    n = n_uavs
    view3d = rrb.Spatial3DView(
        name="platoon (NED, altitude up)",
        origin=ROOT,
        contents=[
            f"+ {ROOT}/**",
            f"- {ROOT}/worst/**",
            f"- {ROOT}/world/**",
            f"- {ROOT}/monitor/**",
            f"- {ROOT}/leader/**",
        ],
        eye_controls=rrb.EyeControls3D(
            tracking_entity=uav_path(1, "body"),
            eye_up=(0.0, 0.0, -1.0),  # altitude -p3 is up
            **({} if eye is None else {"position": eye[0], "look_target": eye[1]}),
        ),
        line_grid=rrb.LineGrid3D(visible=False),  # platoon/ground is the ground, at p3 = 0
    )
    events = rrb.TextLogView(name="events", origin=EVENTS)
    health = rrb.Vertical(
        _health_view("link message age [ticks]", "link_age", n, first=2),
        _health_view("link drops", "link_drops", n, first=2),
        _health_view("deadline misses", "deadline_misses", n),
        _health_view("restarts", "restarts", n),
        rrb.TimeSeriesView(
            name="world real-time factor, monitor lag [s]",
            origin="/",
            contents=[f"+ {ROOT}/world/rtf", f"+ {ROOT}/monitor/lag"],
        ),
        name="health",
    )
    flight = rrb.Vertical(
        _series_view("angle of attack [deg]", "alpha", n, worst=False),
        _series_view("sideslip [deg]", "beta", n, worst=False),
        _series_view("airspeed [m/s]", "airspeed", n, worst=False),
        _series_view("thrust [N]", "thrust", n, worst=False),
        _series_view("body rates [rad/s]", "body_rate", n, worst=False),
        rrb.TimeSeriesView(name="operator input", origin=f"{ROOT}/leader"),
        name="flight",
    )
    monitor = rrb.TimeSeriesView(name="monitor", origin=f"{ROOT}/monitor")
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(view3d, events, row_shares=[3, 1]),
            rrb.Vertical(
                _series_view("|h| formation error [m]", "h", n, first=2),
                _series_view("|e| tracking error [m]", "e", n),
                _series_view("v(2) sideways air-relative velocity [m/s]", "v_side", n),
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
    ) -> None:
        self.n = n_uavs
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
        self.rec = rr.RecordingStream(APP_ID, recording_id=rec_id, send_properties=True)
        rr.set_log_time_enabled(False, recording=self.rec)
        rr.set_log_tick_enabled(False, recording=self.rec)
        sinks = []
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            sinks.append(rr.FileSink(str(self.path)))
        if grpc_url is not None:
            sinks.append(rr.GrpcSink(grpc_url))
        if not sinks:
            raise ValueError("a dashboard needs a file path or a gRPC url")
        self.rec.set_sinks(*sinks, default_blueprint=blueprint(n_uavs, eye))
        self.rec.send_recording_name(name)

    # --- static
    def setup(self, *, ground_extent: float = 1500.0, ground_spacing: float = 100.0) -> None:
        """Static: view coordinates, ground grid, airframe meshes, VNF axes, series styles."""
        self._log_scene(ground_extent, ground_spacing)
        self._log_styles()

    def _log_scene(self, ground_extent: float, ground_spacing: float) -> None:
        """The 3D scene's static parts: coordinates, ground, meshes, arrows, trails, labels."""
        n, rec = self.n, self.rec
        rr.log(ROOT, rr.ViewCoordinates.FRD, static=True, recording=rec)  # NED: down is down
        a = ground_extent
        ticks = np.arange(-a, a + ground_spacing / 2, ground_spacing)
        strips = [[[x, -a, 0.0], [x, a, 0.0]] for x in ticks]
        strips += [[[-a, y, 0.0], [a, y, 0.0]] for y in ticks]
        rr.log(
            GROUND,
            rr.LineStrips3D(strips, colors=[(150, 150, 150)], radii=[0.2]),
            static=True,
            recording=rec,
        )
        v, tri = airframe_mesh(self.body_scale * 1.6)
        rr.log(
            uav_path(1, "body/shape"),
            rr.Mesh3D(vertex_positions=v, triangle_indices=tri, albedo_factor=(*LEADER_COLOR, 255)),
            static=True,
            recording=rec,
        )
        if n >= 2:
            v, tri = airframe_mesh(self.body_scale)
            rr.log(
                FOLLOWERS,
                rr.Mesh3D(
                    vertex_positions=v, triangle_indices=tri, albedo_factor=(*FOLLOWER_COLOR, 255)
                ),
                static=True,
                recording=rec,
            )
        colors = [uav_color(j, n) for j in range(1, n + 1)]
        axes = [(230, 60, 60), (60, 180, 60), (60, 90, 230)] * n  # e1 red, e2 green, e3 blue
        rr.log(VNFS, rr.Arrows3D.from_fields(colors=axes, radii=0.03), static=True, recording=rec)
        rr.log(
            TRAILS,
            rr.LineStrips3D.from_fields(colors=colors, radii=0.05),
            static=True,
            recording=rec,
        )
        rr.log(
            LABELS,
            rr.Points3D.from_fields(
                colors=colors,
                radii=0.12,
                labels=["leader" if j == 1 else str(j) for j in range(1, n + 1)],
            ),
            static=True,
            recording=rec,
        )
        rr.log(LINKS, rr.LineStrips3D.from_fields(radii=0.08), static=True, recording=rec)

    def _log_styles(self) -> None:
        """The series' names, colours and widths: per UAV, the worst cases, the health."""
        n, rec = self.n, self.rec
        colors = [uav_color(j, n) for j in range(1, n + 1)]
        for j in range(1, n + 1):
            color = colors[j - 1]
            label = "leader" if j == 1 else f"UAV {j}"
            for name in SERIES_NAMES:
                if name == "h" and j == 1:
                    continue
                if name == "body_rate":
                    style = rr.SeriesLines(
                        colors=[color] * 3, names=[f"{label} p", f"{label} q", f"{label} r"]
                    )
                else:
                    style = rr.SeriesLines(colors=[color], names=[label], widths=[1.0])
                rr.log(uav_path(j, name), style, static=True, recording=rec)
            for name in HEALTH_NAMES:
                if name.startswith("link") and j == 1:
                    continue
                rr.log(
                    health_path(j, name),
                    rr.SeriesLines(colors=[color], names=[label]),
                    static=True,
                    recording=rec,
                )
        for name in ("h", "e", "v_side"):
            rr.log(
                worst_path(name),
                rr.SeriesLines(colors=[WORST_COLOR], names=["worst"], widths=[2.5]),
                static=True,
                recording=rec,
            )
        for path, label in (
            (f"{ROOT}/world/rtf", "world real-time factor"),
            (f"{ROOT}/monitor/lag", "monitor lag [s]"),
        ):
            rr.log(path, rr.SeriesLines(names=[label], widths=[1.5]), static=True, recording=rec)
        rr.log(
            f"{ROOT}/leader/u",
            rr.SeriesLines(names=["u1 (forward)", "u2 (yaw)", "u3 (pitch)"]),
            static=True,
            recording=rec,
        )

    # --- per tick
    def log_series(
        self, s: TickSeries, *, fast: bool = True, slow: bool = True, worst: bool = True
    ) -> None:
        """The per-tick series of T ticks, in one record batch. ``fast``: |h|, |e|, v_B(2), the
        worst cases and the monitor's lag; ``slow``: alpha, beta, airspeed, thrust, body rates
        and link ages (the monitor sends these less often: the cost is per entity and batch).
        ``worst`` False leaves the worst cases out (see :meth:`log_worst`)."""
        f = s.figures
        b = _Batch(s.tick, s.t)
        deg = 180.0 / np.pi
        for i in range(self.n):
            j = i + 1
            if fast:
                if j >= 2:
                    b.scalars(uav_path(j, "h"), f.h_norm[:, i - 1])
                b.scalars(uav_path(j, "e"), f.e_norm[:, i])
                b.scalars(uav_path(j, "v_side"), f.v_side[:, i])
            if slow:
                b.scalars(uav_path(j, "alpha"), f.alpha[:, i] * deg)
                b.scalars(uav_path(j, "beta"), f.beta[:, i] * deg)
                b.scalars(uav_path(j, "airspeed"), f.airspeed[:, i])
                b.scalars(uav_path(j, "thrust"), s.thrust[:, i])
                b.scalars(uav_path(j, "body_rate"), s.omega_B[:, i, :])
                if j >= 2 and s.link_age is not None:
                    b.scalars(health_path(j, "link_age"), s.link_age[:, i - 1])
        if fast and worst:
            self._add_worst(b, f.h_worst, f.e_worst, f.v_side_worst)
            if s.lag is not None:
                b.scalars(f"{ROOT}/monitor/lag", s.lag)
        b.send(self.rec)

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
        """The 3D scene at T' ticks, in one record batch: the leader's transform, the followers'
        instance poses, the VNF axes, the links coloured by |h|, the trails and the labels."""
        T, n = len(p.tick), self.n
        if T == 0:
            return
        uav_p = self._hold("uav_p", p.uav_p)
        uav_R = self._hold("uav_R", p.uav_R)
        vnf_p = self._hold("vnf_p", p.vnf_p)
        vnf_R = self._hold("vnf_R", p.vnf_R)
        b = _Batch(p.tick, p.t)
        for col in rr.Transform3D.columns(translation=uav_p[:, 0], mat3x3=uav_R[:, 0]):
            b.column(uav_path(1, "body"), col)
        if n >= 2:
            poses = rr.InstancePoses3D.columns(
                translations=uav_p[:, 1:].reshape(-1, 3), mat3x3=uav_R[:, 1:].reshape(-1, 3, 3)
            ).partition([n - 1] * T)
            for col in poses:
                b.column(FOLLOWERS, col)
        # VNF axes: 3 arrows per frame, R_N e_i scaled, from p_N (the columns of R_N)
        vectors = self.vnf_axis * vnf_R.transpose(0, 1, 3, 2)  # (T', N, axis i, R e_i)
        origins = np.broadcast_to(vnf_p[:, :, None, :], vectors.shape)
        for col in rr.Arrows3D.columns(
            origins=origins.reshape(-1, 3), vectors=vectors.reshape(-1, 3)
        ).partition([3 * n] * T):
            b.column(VNFS, col)
        if n >= 2:
            segs = np.stack((vnf_p[:, :-1], vnf_p[:, 1:]), axis=2).reshape(-1, 2, 3)
            colors = link_colors(p.h_norm, self.h_scale).reshape(-1, 3)
            for col in rr.LineStrips3D.columns(strips=list(segs), colors=colors).partition(
                [n - 1] * T
            ):
                b.column(LINKS, col)
        trails = []
        for r in range(T):
            self._trail.append(uav_p[r])
            trails.extend(np.stack(self._trail, axis=1))  # N strips of the last K positions
        for col in rr.LineStrips3D.columns(strips=trails).partition([n] * T):
            b.column(TRAILS, col)
        for col in rr.Points3D.columns(positions=uav_p.reshape(-1, 3)).partition([n] * T):
            b.column(LABELS, col)
        b.send(self.rec)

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
        b.send(self.rec)

    def log_scalars(self, tick: np.ndarray, t: np.ndarray, series: dict[str, np.ndarray]) -> None:
        """Series of ``platoon/<name>`` (e.g. "world/rtf", "leader/u"), values (T,) or (T, k)."""
        b = _Batch(np.asarray(tick), np.asarray(t))
        for name, v in series.items():
            b.scalars(f"{ROOT}/{name}", v)
        b.send(self.rec)

    def log_event(self, tick: int, t: float, level: str, text: str) -> None:
        """A text log entry at its simulation time; level one of info, warn, error, debug."""
        rr.set_time(TICK, sequence=int(tick), recording=self.rec)
        rr.set_time(SIM_TIME, duration=float(t), recording=self.rec)
        rr.log(EVENTS, rr.TextLog(text, level=TEXT_LEVEL.get(level, "INFO")), recording=self.rec)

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
        self.rec.flush()

    def close(self) -> None:
        """Flush and finish the sinks (the file gets its footer). Idempotent."""
        if self._closed:
            return
        self._closed = True
        self.rec.flush()
        self.rec.disconnect()

    def __enter__(self) -> Dashboard:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
