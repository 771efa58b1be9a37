"""Live flight in one process: the in-process simulation (tools/simulation.run stepping
model/tick.step) paced to the wall clock and flown by the scenario's script, a recorded trace or
a person at the keyboard or a gamepad, with the operator station, status line, trace recording
and live dashboard of ``platoon run``.

    platoon sim SCENARIO --pace realtime|Nx [--operator script|trace:FILE|keyboard|gamepad]
                         [--web | --viewer]

Pacing (:class:`Pacer`): the clock starts after a first tick stepped and thrown away (its
one-off costs are not the platoon's); then tick k owns the wall-clock slot [start_k, start_k +
dt / pace). The operator is read at the start of the slot and the tick is computed in it (the
step, the recording, the dashboard, the status line), so the state of sim time (k+1) dt exists
by the wall time it stands for; then the driver sleeps to the next slot. A tick whose work ends
after its slot is *late*: it is counted, the dashboard's event log and the status line say so, and
the next slot starts when it ends (the simulated clock falls behind the wall clock by the
overrun, the *lag*; a late tick never opens a loop, there is no other process to wait for).
The run's summary and metrics.json (``live``) give the late ticks, the worst overrun, the lag
at the end, the achieved real-time factor and the cost of a tick (p50, p99, max) against its
budget dt / pace. Without a pace (``--web`` at pace max) nothing sleeps and nothing is late.

Operators: the scenario's own (script, or trace:FILE, which the command line puts in the
scenario) is a function of time, stepped as ``platoon sim`` steps it. A person (keyboard,
gamepad) flies through the station of leader/station.py: each tick the device's stick target,
shaped by the assists from the leader VNF's state of that tick and smoothed by the stick filter,
is u_user(k dt) with its exact derivative; the tick steps with it as a recorded sample (a
TraceOperator of the session's last samples, which model.operator.command returns exactly at
the sample times), and every sample is written to the trace CSV (``operator_trace.csv`` in the
run folder), replayable by ``--operator trace:FILE``. ``q`` ends the run at the current tick:
the run folder holds what was flown, and the exit status is 0. Ctrl-C does the same and says
"stopped by the user".

The dashboard (``--web``: the Rerun web viewer on 127.0.0.1, its URL printed; ``--viewer``: the
native one) is monitor/dashboard.py, the one that ``platoon run``'s monitor streams to, fed
from the simulation's own state every ``flush_s`` of wall time, and saved as ``monitor.rrd``.
"""

from __future__ import annotations

import contextlib
import math
import signal
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Protocol

import numpy as np
from platoon.leader.assists import Assists, assist_changes, leader_view
from platoon.leader.station import LiveState, StationParams, Status, format_status, station_tick
from platoon.leader.stick import StickFilter
from platoon.model.airframe import angle_of_attack, sideslip
from platoon.model.faults import NO_FAULTS, Faults
from platoon.model.operator import TraceOperator, TraceWriter
from platoon.model.operator import command as operator_command
from platoon.model.scenario import Scenario
from platoon.model.tick import Context, SimState, TickOutput, step
from platoon.tools.simulation import SimResult, run

SCRIPT, TRACE, KEYBOARD, GAMEPAD = "script", "trace", "keyboard", "gamepad"
LIVE_OPERATORS = (KEYBOARD, GAMEPAD)
TRACE_NAME = "operator_trace.csv"
SAMPLES_KEPT = 32  # the live operator's last samples a tick can read (a delayed leader link)
LOG_LATE_FIRST = 5  # late ticks written to the event log in full, then every LOG_LATE_EVERY-th
LOG_LATE_EVERY = 100
# the ticks the statistics and the recording buffer between their vectorised passes: a pass
# lands on one tick, and 256 ticks of 100 UAVs (the batch run's chunk) cost more than a slot
LIVE_CHUNK_TICKS = 16
MAX_DEFER_S = 0.2  # [s] a batch to the dashboard waits at most this long for a slot with time


class InputSource(Protocol):
    """A live operator's device (leader/keyboard.KeyboardInput, leader/gamepad.GamepadInput)."""

    name: str

    def poll(self, tick: int, t: float) -> tuple[np.ndarray, bool]: ...

    def show(self, line: str) -> None: ...


@dataclass(frozen=True, slots=True, kw_only=True)
class LiveOptions:
    """How a live run flies. pace: simulated seconds per wall second (None: as fast as it
    goes); operator: one of SCRIPT, TRACE (the scenario's), KEYBOARD, GAMEPAD (``source``
    needed); record: the live operator's trace CSV; status_period_s: wall time between status
    lines; flush_s: wall time between batches to the dashboard."""

    pace: float | None
    operator: str = SCRIPT
    record: Path | None = None
    assists: Assists = Assists()
    stick: StickFilter = StickFilter()
    status_period_s: float = 0.2
    flush_s: float = 0.1
    pose_every: int = 10
    plot_every: int = 10

    def __post_init__(self) -> None:
        if self.operator not in (SCRIPT, TRACE, *LIVE_OPERATORS):
            raise ValueError(f"operator: script, trace, keyboard or gamepad, not {self.operator!r}")
        if self.pace is not None and not (self.pace > 0 and math.isfinite(self.pace)):
            raise ValueError(f"pace: a positive factor (got {self.pace})")


# ---------------------------------------------------------------------------------------------
# Pacing


@dataclass(slots=True)
class Pacer:
    """The wall-clock slots of the ticks (module docstring): ``begin`` at the first tick,
    ``done`` after each tick's work (counts a late tick, sleeps to the next slot)."""

    period_s: float | None  # dt / pace; None: no pacing
    clock: Callable[[], float] = time.perf_counter
    sleep: Callable[[float], None] = time.sleep
    t0: float = 0.0
    start: float = 0.0  # the current slot's start
    ticks: int = 0
    late: int = 0
    worst_over_s: float = 0.0  # the largest overrun of a slot [s]
    lag_s: float = 0.0  # how far the simulated clock is behind the wall clock [s]
    end: float = 0.0  # when the last tick's slot ended (its work, unpaced)
    costs: list[float] = field(default_factory=list)  # each tick's work [s]

    def begin(self) -> None:
        self.t0 = self.start = self.end = self.clock()

    def left_s(self) -> float:
        """Wall time left in the current slot [s] (unpaced: unlimited)."""
        if self.period_s is None:
            return math.inf
        return self.start + self.period_s - self.clock()

    def done(self) -> float | None:
        """The tick's work is done: returns its overrun [s] if it was late, else None."""
        now = self.clock()
        self.costs.append(now - self.start)
        self.ticks += 1
        if self.period_s is None:
            self.start = self.end = now
            return None
        deadline = self.start + self.period_s
        over = None
        if now > deadline:
            over = now - deadline
            self.late += 1
            self.worst_over_s = max(self.worst_over_s, over)
            deadline = now  # the next slot starts now: the sim clock falls behind
        self.lag_s = max(deadline - (self.t0 + self.ticks * self.period_s), 0.0)
        if deadline > now:
            self.sleep(deadline - now)
        self.start = self.end = deadline
        return over

    def real_time_factor(self, dt: float) -> float | None:
        wall = self.end - self.t0
        return self.ticks * dt / wall if wall > 0 and self.ticks else None

    def figures(self, dt: float) -> dict:
        """The run's pacing figures (metrics.json ``live``)."""
        c = np.asarray(self.costs) * 1e3
        budget = None if self.period_s is None else self.period_s * 1e3
        pct = (lambda q: float(np.percentile(c, q))) if len(c) else (lambda q: None)
        p99 = pct(99)
        return {
            "pace": None if self.period_s is None else dt / self.period_s,
            "ticks": self.ticks,
            "late_ticks": self.late,
            "worst_overrun_ms": 1e3 * self.worst_over_s,
            "lag_s": self.lag_s,
            "real_time_factor": self.real_time_factor(dt),
            "tick_budget_ms": budget,
            "tick_ms": {"p50": pct(50), "p99": p99, "max": float(c.max()) if len(c) else None},
            # the share of a tick's budget its work leaves free at the 99th percentile
            "headroom_p99": None if budget is None or p99 is None else 1.0 - p99 / budget,
        }


# ---------------------------------------------------------------------------------------------
# The live operator


class _Station:
    """A person's device through the operator station: the command of every tick, recorded."""

    def __init__(self, scenario: Scenario, options: LiveOptions, source: InputSource) -> None:
        self.source = source
        self.dt = scenario.dt
        self.params = StationParams(
            dt=scenario.dt, scale=scenario.operator.scale, assists=options.assists,
            filt=options.stick,
        )  # fmt: skip
        self.state = LiveState()
        self.quit = False
        self.samples: deque[tuple[float, np.ndarray, np.ndarray]] = deque(maxlen=SAMPLES_KEPT)
        self.writer = TraceWriter(options.record, rates=True) if options.record else None
        self.changes: list[tuple[str, bool]] = []  # assists that started or stopped acting

    def command(self, k: int, state: SimState, ctx: Context) -> Context:
        """Tick k's context: the station's command as the newest recorded sample."""
        x = state.vnf
        view = leader_view(k, x.p[0], x.R[0], float(x.s[0]))
        target, quit_ = self.source.poll(k, k * self.dt)
        self.quit = self.quit or quit_
        before = self.state.active
        self.state = station_tick(replace(self.state, view=view), k, target, self.params)
        self.changes = assist_changes(before, self.state.active)
        u, u_dot = self.state.stick.u, self.state.stick.u_dot
        t = k * self.dt  # as model.tick.step reads the operator: leader_link.latest[0] * dt
        self.samples.append((t, np.array(u, dtype=float), np.array(u_dot, dtype=float)))
        if self.writer is not None:
            self.writer.write(t, u, u_dot)
        return replace(ctx, operator=_recorded(self.samples, self.dt))

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


def _recorded(samples: deque, dt: float) -> TraceOperator:
    """The last samples as a trace (one sample: held, with a second one dt later)."""
    items = list(samples)
    if len(items) == 1:
        t, u, du = items[0]
        items.append((t + dt, u, du))
    t, u, u_dot = zip(*items, strict=True)
    return TraceOperator(t=np.array(t), u=np.stack(u), u_dot=np.stack(u_dot))


# ---------------------------------------------------------------------------------------------
# The dashboard feed


class _Feed:
    """The simulation's ticks to monitor/dashboard.py's Dashboard, in batches."""

    def __init__(self, dash, scenario: Scenario, options: LiveOptions) -> None:
        self.dash = dash
        self.n = scenario.n_uavs
        self.dt = scenario.dt
        self.pose_every = options.pose_every
        self.rows: list[tuple[int, SimState, TickOutput]] = []
        self.poses: list = []  # the 3D poses of the series already sent, not yet sent

    def add(self, k: int, state: SimState, out: TickOutput) -> None:
        self.rows.append((k, state, out))

    def flush_poses(self) -> None:
        """Send the 3D poses that flush_series left (a batch of its own: a live run sends the
        two on different ticks, each in a slot's slack)."""
        poses, self.poses = self.poses, []
        for p in poses:
            self.dash.log_poses(p)

    def flush_series(self, *, final: bool = False) -> None:
        """Send the series of the ticks so far; keep their 3D poses for flush_poses."""
        # the dashboard's types, imported with it (rerun is a heavy import only a dashboard needs)
        from platoon.monitor.dashboard import Poses, TickSeries  # noqa: PLC0415
        from platoon.monitor.quantities import TickFigures  # noqa: PLC0415

        rows, self.rows = self.rows, []
        if not rows:
            if final:
                self.dash.flush_plots()
            return
        tick = np.array([r[0] for r in rows], dtype=np.int64)
        t = tick * self.dt
        h = np.stack([r[2].h for r in rows])
        e = np.stack([r[2].e for r in rows])
        v_air = np.stack([r[2].v_air for r in rows])
        h_norm = np.sqrt(np.einsum("tni,tni->tn", h, h))
        e_norm = np.sqrt(np.einsum("tni,tni->tn", e, e))
        v_side = v_air[..., 1]  # air-relative, as in the recording (README, timeseries.parquet)
        figures = TickFigures(
            h_norm=h_norm,
            e_norm=e_norm,
            v_side=v_side,
            alpha=angle_of_attack(v_air),
            beta=sideslip(v_air),
            airspeed=np.sqrt(np.einsum("tni,tni->tn", v_air, v_air)),
            h_worst=h_norm.max(axis=1) if self.n > 1 else np.zeros(len(rows)),
            e_worst=e_norm.max(axis=1),
            v_side_worst=np.abs(v_side).max(axis=1),
        )
        series = TickSeries(
            tick=tick,
            t=t,
            figures=figures,
            thrust=np.stack([r[1].uav.f_t for r in rows]),
            omega_B=np.stack([r[2].omega_B for r in rows]),
        )
        self.dash.log_series(series, final=final)
        pose = [i for i, r in enumerate(rows) if r[0] % self.pose_every == 0]
        if pose:
            sel = [rows[i] for i in pose]
            self.poses.append(
                Poses(
                    tick=tick[pose],
                    t=t[pose],
                    uav_p=np.stack([r[1].uav.p for r in sel]),
                    uav_R=np.stack([r[1].uav.R for r in sel]),
                    vnf_p=np.stack([r[1].vnf.p for r in sel]),
                    vnf_R=np.stack([r[1].vnf.R for r in sel]),
                    h_norm=h_norm[pose],
                )
            )


def open_dashboard(scenario: Scenario, out: Path, grpc_url: str | None, options: LiveOptions):
    """The live run's Dashboard on out/monitor.rrd (and ``grpc_url``, a viewer)."""
    from platoon.monitor.dashboard import Dashboard, camera, recording_id  # noqa: PLC0415

    offsets = np.asarray(scenario.offsets, dtype=float).reshape(-1, 3)
    dash = Dashboard(
        n_uavs=scenario.n_uavs,
        path=out / "monitor.rrd",
        grpc_url=grpc_url,
        rec_id=recording_id("sim-live", out.name),
        name=f"sim {out.name} ({scenario.name}, live)",
        eye=camera(offsets, scenario.initial.altitude),
        trail_points=max(2, round(2.0 / (scenario.dt * 2 * options.pose_every))),
        detail_every=2 * options.pose_every,
        plot_every=options.plot_every,
        duration=scenario.n_ticks * scenario.dt,
    )
    dash.setup()
    return dash


# ---------------------------------------------------------------------------------------------
# The driver


@dataclass(slots=True, kw_only=True)
class LiveResult:
    result: SimResult
    pacing: dict  # Pacer.figures
    ended: str  # "completed", "quit" (the operator), "stopped" (Ctrl-C), "diverged"
    last_tick: int


class _Hooks:
    """tools.simulation.TickHooks of a live run: the operator, the pacing, the dashboard, the
    status line."""

    def __init__(
        self,
        scenario: Scenario,
        options: LiveOptions,
        *,
        station: _Station | None,
        feed: _Feed | None,
        show: Callable[[str], None] | None,
        stop: threading.Event,
    ) -> None:
        self.sc = scenario
        self.options = options
        self.station = station
        self.feed = feed
        self.show = show
        self.stop = stop
        self.clock = time.perf_counter  # the Pacer's
        self.pacer = Pacer(None if options.pace is None else scenario.dt / options.pace)
        self.next_flush = self.next_status = 0.0
        self.flush_cost = 0.0  # [s] the last batch to the dashboard took
        self.last_k = -1
        self.last: tuple[SimState, TickOutput] | None = None
        self.ctx: Context | None = None  # the context of the last tick
        self.started = False

    def before(self, k: int, state: SimState, ctx: Context) -> Context:
        if not self.started:  # the first step's one-off costs (caches, allocations) come
            self.started = True  # before the clock starts: a tick stepped and thrown away
            step(state, ctx)
            self.pacer.begin()
        self.ctx = ctx if self.station is None else self.station.command(k, state, ctx)
        return self.ctx

    def after(self, k: int, state: SimState, out: TickOutput) -> bool:
        self.last_k, self.last = k, (state, out)
        now = self.clock()
        if self.feed is not None:
            self.feed.add(k, state, out)
            if self.station is not None:
                for name, on in self.station.changes:
                    self._event(k, "info", f"assist {name} {'on' if on else 'off'}")
            # a batch goes out in a slot that has the time for it (the last one's cost), or once
            # it is MAX_DEFER_S overdue: the dashboard uses the ticks' slack, not their slots
            # (the series and the poses of a batch go out on different ticks)
            due = now >= self.next_flush
            if due and (
                self.pacer.left_s() > self.flush_cost or now >= self.next_flush + MAX_DEFER_S
            ):
                if self.feed.poses:
                    self.feed.flush_poses()
                    self.next_flush = self.clock() + self.options.flush_s
                else:
                    self.feed.flush_series()
                    self._log_pacing(k)
                    self.next_flush = self.clock()  # the poses: the next slot with the time
                self.flush_cost = self.clock() - now
        if self.show is not None and now >= self.next_status:
            self.show(self._status(k, state, out))
            self.next_status = now + self.options.status_period_s
        over = self.pacer.done()
        if over is not None and (
            self.pacer.late <= LOG_LATE_FIRST or self.pacer.late % LOG_LATE_EVERY == 0
        ):
            self._event(
                k, "warn", f"tick {k} late by {1e3 * over:.1f} ms (late ticks: {self.pacer.late})"
            )
        quit_ = self.station is not None and self.station.quit
        return not (quit_ or self.stop.is_set())

    def _event(self, k: int, level: str, text: str) -> None:
        if self.feed is not None:
            self.feed.dash.log_event(k, k * self.sc.dt, level, text)

    def _log_pacing(self, k: int) -> None:
        rtf = self.pacer.real_time_factor(self.sc.dt)
        series = {"world/lag": np.array([self.pacer.lag_s])}
        series["world/late_ticks"] = np.array([float(self.pacer.late)])
        if rtf is not None:
            series["world/rtf"] = np.array([rtf])
        self.feed.dash.log_scalars(np.array([k]), np.array([k * self.sc.dt]), series)

    def _scripted_u(self, k: int) -> np.ndarray:
        """The scripted (or recorded) operator's u_user at tick k."""
        if self.ctx is None:
            return np.zeros(3)
        return operator_command(self.ctx.operator, k * self.sc.dt)[0]

    def _status(self, k: int, state: SimState, out: TickOutput) -> str:
        x = state.vnf
        h_max = float(np.sqrt((out.h**2).sum(axis=1).max())) if len(out.h) else None
        e_max = float(np.sqrt((out.e**2).sum(axis=1).max()))
        st = self.station.state if self.station is not None else None
        return format_status(
            Status(
                tick=k,
                t=k * self.sc.dt,
                view=leader_view(k, x.p[0], x.R[0], float(x.s[0])),
                h_max=h_max,
                e_max=e_max,
                rtf=self.pacer.real_time_factor(self.sc.dt),
                link=None,
                active=() if st is None else st.active,
                enabled=self.options.assists.enabled if st is not None else (),
                u=st.stick.u if st is not None else self._scripted_u(k),
                lag_s=self.pacer.lag_s if self.pacer.period_s is not None else None,
                late_ticks=self.pacer.late if self.pacer.period_s is not None else None,
            )
        )


@contextlib.contextmanager
def _sigint_sets(stop: threading.Event) -> Iterator[None]:
    """Ctrl-C (SIGINT) and SIGTERM set ``stop`` (the run ends at its tick, cleanly) while open."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    handler = lambda signum, frame: stop.set()  # noqa: E731
    saved = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in saved.items():
            signal.signal(s, h)


def fly(
    scenario: Scenario,
    options: LiveOptions,
    *,
    out: Path,
    faults: Faults = NO_FAULTS,
    source: InputSource | None = None,
    dashboard=None,
    show: Callable[[str], None] | None = None,
    stop: threading.Event | None = None,
) -> LiveResult:
    """Fly ``scenario`` live (module docstring) to its end, the operator's quit or ``stop``
    (Ctrl-C sets it). ``source``: the live operator's device; ``dashboard``: an open Dashboard
    (open_dashboard) or None; ``show``: where the status line goes (None: nowhere; a live
    operator's device shows it by default)."""
    stop = stop or threading.Event()
    station = None
    if options.operator in LIVE_OPERATORS:
        if source is None:
            raise ValueError(f"the {options.operator} operator needs an input source")
        station = _Station(scenario, options, source)
        show = show or source.show
    feed = None
    if dashboard is not None:
        feed = _Feed(dashboard, scenario, options)
        enabled = ", ".join(options.assists.enabled) or "off"
        who = f"{options.operator} station up; assists {enabled}" if station else options.operator
        pace = "max" if options.pace is None else f"{options.pace:g}x"
        dashboard.log_event(0, 0.0, "info", f"live flight in one process, pace {pace}: {who}")
    hooks = _Hooks(scenario, options, station=station, feed=feed, show=show, stop=stop)
    try:
        with _sigint_sets(stop):
            result = run(scenario, faults=faults, hooks=hooks, chunk_ticks=LIVE_CHUNK_TICKS)
    finally:
        if station is not None:
            station.close()
    k = hooks.last_k
    if station is not None and station.quit:
        ended = "quit"
    elif stop.is_set() and k < scenario.n_ticks:
        ended = "stopped"
    elif k < scenario.n_ticks:
        ended = "diverged"
    else:
        ended = "completed"
    pacing = hooks.pacer.figures(scenario.dt)
    if feed is not None:
        feed.flush_series(final=True)
        feed.flush_poses()
        hooks._log_pacing(max(k, 0))
        hooks._event(max(k, 0), "error" if ended == "diverged" else "info", _end_text(ended, k,
                     scenario.dt, pacing))  # fmt: skip
    if show is not None and hooks.last is not None:
        show(hooks._status(k, *hooks.last))
    return LiveResult(result=result, pacing=pacing, ended=ended, last_tick=k)


def _end_text(ended: str, k: int, dt: float, pacing: dict) -> str:
    what = {
        "completed": "the run is complete",
        "quit": f"quit by the operator at t={k * dt:.2f} s",
        "stopped": f"stopped by the user at t={k * dt:.2f} s",
        "diverged": f"the run diverged at t={k * dt:.2f} s",
    }[ended]
    return f"{what}; {summary_line(pacing)}"


def summary_line(pacing: dict) -> str:
    """The pacing figures in one line, e.g. ``pace 1x achieved 1.00x, 0 late ticks ...``."""

    def ms(x: float | None) -> str:
        return "-" if x is None else f"{x:.2f}"

    pace = "max" if pacing["pace"] is None else f"{pacing['pace']:g}x"
    rtf = pacing["real_time_factor"]
    tick = pacing["tick_ms"]
    line = f"pace {pace} achieved {'-' if rtf is None else f'{rtf:.2f}'}x"
    if pacing["pace"] is not None:
        line += (
            f", {pacing['late_ticks']} late ticks (worst overrun {pacing['worst_overrun_ms']:.1f}"
            f" ms), lag {pacing['lag_s']:.3f} s"
        )
    line += f", tick p50 {ms(tick['p50'])} p99 {ms(tick['p99'])} max {ms(tick['max'])} ms"
    if pacing["tick_budget_ms"] is not None:
        line += f" of {pacing['tick_budget_ms']:.1f} ms"
    return line


def stderr_status() -> Callable[[str], None] | None:
    """A status line rewritten in place on stderr, if it is a terminal (else None)."""
    if not sys.stderr.isatty():
        return None

    def show(line: str) -> None:
        sys.stderr.write("\r" + line[:200] + "\x1b[K")
        sys.stderr.flush()

    return show
