"""The monitor role: every message of a run in, a Rerun recording (and live dashboard) out.

    main(config, bus, *, ready=None, stop=None) -> MonitorSummary

It subscribes to ``platoon/<run>/**`` and to the run's liveliness tokens, and publishes nothing
but its own token ``platoon/<run>/alive/monitor``: it never feeds back into control, and a monitor
that starts late, restarts or dies does not disturb the platoon.

Per message: decode with common.wire (the type the key asks for); a payload the wire refuses, a
key outside the scheme, a sender that does not match its key, an index beyond N or a tick beyond
the scenario's end is *refused*:
counted by (key kind, reason), logged (the first few of each, then every 1000th) and written
to the recording's event log; the monitor goes on.

Per tick (monitor/ticks.py assembles the VNF, state and command of every UAV): the figures of
monitor/quantities.py, thrust, body rates, the link message age (ticks since the newest VnfMsg
j-1 at tick k) and drops (VnfMsg never received), the deadline misses and restarts that the
events report per agent, the world's real-time factor (simulated over wall time of the ticks'
first arrivals, over about a second), and the monitor's own lag: the wall time from a tick's
first message arriving to the tick being handed to Rerun. The ticks go to the dashboard in
batches (``flush_s``): h, e, v_B(2) and the link ages at every tick, the plots' series
decimated to every ``plot_every``-th tick (monitor/dashboard.py), the 3D poses every
``pose_every`` ticks.

Outputs in ``config.out``: ``monitor.rrd`` (restarted: the earlier file's recording is carried
over into the new one; compacted at the end by ``rerun rrd optimize``, except when stopped by a
signal, which must be quick: the supervisor kills what is left after 2 s) and ``monitor.json``
(ticks, lag percentiles, cost per tick, refusals; written before the compaction).
The run ends on the world's ``end`` event (then every pending tick is handed on) or on ``stop``.
"""

from __future__ import annotations

import json
import logging
import math
import queue
import re
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np
from platoon.common import keys, wire
from platoon.common.bus import DELETE, OVER_BUDGET, SUBSCRIPTION_BUDGET, Bus, sample_bytes
from platoon.common.link_guard import NOT_OWNER, WRONG_SENDER
from platoon.common.refusals import BAD_KEY
from platoon.common.roles import world_ended_key, world_tick_key
from platoon.model.envelope import (
    CHECKS,
    UNITS,
    EnvelopeLimits,
    EnvelopeTally,
    after_tick,
    tally_update,
)
from platoon.model.envelope import report as envelope_report
from platoon.model.envelope import summary_line as envelope_summary_line
from platoon.monitor.dashboard import (
    Dashboard,
    Poses,
    TickSeries,
    camera,
    recording_id,
)
from platoon.monitor.quantities import in_body, tick_figures
from platoon.monitor.ticks import STATE, VNF, TickAssembler, TickFrame
from platoon.monitor.viewer import optimize_rrd

log = logging.getLogger("platoon.monitor")

RRD_NAME = "monitor.rrd"
SUMMARY_NAME = "monitor.json"
END_EVENT = "end"
DEADLINE_MISS_EVENTS = ("deadline-miss", "deadline_miss", "miss")
RESTART_EVENTS = ("restart",)
WARN_EVENTS = ("refused", "fault", "kill", "freeze", "slow", "crash", "stale", "drop")
ERROR_EVENTS = ("diverged", "start-timeout")
BEYOND_END = "beyond-end"  # a tick after the scenario's last (as the recorder says)
LOG_FIRST = 5  # refusals / events of one kind written in full before thinning
LOG_EVERY = 1000
_AGENT = re.compile(r"\b(?:agent/|uav )(\d+)\b")


@dataclass(frozen=True, slots=True, kw_only=True)
class MonitorConfig:
    """What the monitor needs of the run (from its scenario) and how it logs.

    offsets: l_j (N-1, 3) of the formation [m]. out: the run folder. grpc_url: a viewer to
    stream to besides the file (``rerun+http://127.0.0.1:PORT/proxy``). flush_s: wall time
    between batches to Rerun. pose_every: ticks between 3D poses; plot_every: ticks per row of
    the plots' decimated series. h_scale: |h| [m] at which a link turns yellow (red at twice).
    exit_on_end: return after the world's end event.
    """

    run: str
    name: str
    n_uavs: int
    dt: float
    offsets: tuple[tuple[float, float, float], ...]
    out: Path
    n_ticks: int | None = None
    altitude: float = 100.0  # the leader's initial height [m] (where the camera looks first)
    grpc_url: str | None = None
    flush_s: float = 0.1
    pose_every: int = 10
    plot_every: int = 10
    max_wait_ticks: int = 25
    absent_after_ticks: int = 50
    end_grace_s: float = 2.0
    h_scale: float = 1.0
    trail_s: float = 2.0
    exit_on_end: bool = True
    carry_over: bool = True  # a restarted monitor re-sends the earlier monitor.rrd
    optimize: bool = True  # compact monitor.rrd at the end (rerun rrd optimize)
    envelope: EnvelopeLimits = EnvelopeLimits()  # the flight envelope checked (model/envelope.py)

    def __post_init__(self) -> None:
        keys.check_run(self.run)
        if self.n_uavs < 1:
            raise ValueError(f"n_uavs must be >= 1, got {self.n_uavs}")
        if len(self.offsets) != self.n_uavs - 1:
            raise ValueError(f"need {self.n_uavs - 1} offsets l_j, got {len(self.offsets)}")
        if not self.dt > 0:
            raise ValueError(f"dt must be > 0, got {self.dt}")
        for name in ("pose_every", "plot_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")


def config_from_scenario(scenario, *, run: str, out: str | Path, **options) -> MonitorConfig:
    """The monitor config of a run of ``scenario`` (model.scenario.Scenario)."""
    offsets = np.asarray(scenario.offsets, dtype=float).reshape(-1, 3)
    return MonitorConfig(
        run=run,
        name=scenario.name,
        n_uavs=scenario.n_uavs,
        dt=scenario.dt,
        offsets=tuple(tuple(float(v) for v in row) for row in offsets),
        n_ticks=scenario.n_ticks,
        altitude=scenario.initial.altitude,
        envelope=scenario.envelope,
        out=Path(out),
        **options,
    )


@dataclass(slots=True, kw_only=True)
class MonitorSummary:
    """What the monitor did (written as monitor.json)."""

    run: str
    rrd: str
    ticks_logged: int = 0
    first_tick: int | None = None
    last_tick: int | None = None
    messages: int = 0
    refused: dict[str, int] = field(default_factory=dict)
    late: int = 0
    discarded: int = 0
    link_drops: int = 0
    deadline_misses: int = 0
    restarts: int = 0
    events: int = 0
    lag_s: dict[str, float | None] = field(default_factory=dict)
    cost_ms_per_tick: float | None = None
    real_time_factor: float | None = None
    ended: bool = False
    wall_s: float = 0.0
    carried_over: bool = False
    optimized: bool = False
    envelope: dict = field(default_factory=dict)  # model/envelope.report of the ticks shown


def _percentiles(values: list[float]) -> dict[str, float | None]:
    if not values:
        return dict.fromkeys(("p50", "p95", "p99", "max"))
    a = np.asarray(values)
    return {f"p{q}": float(np.percentile(a, q)) for q in (50, 95, 99)} | {"max": float(a.max())}


def agent_of(event: wire.EventMsg) -> int | None:
    """The agent an event is about: its source ``agent/<j>``, else the first ``agent/<j>`` or
    ``uav <j>`` in its detail (the supervisor's restart events and the world's deadline misses
    name the agent there)."""
    for text in (event.source, event.detail):
        m = _AGENT.search(text)
        if m:
            return int(m.group(1))
    return None


# ---------------------------------------------------------------------------------------------
# Receiving: a thread stamps the samples as they arrive, so the lag includes queueing


class _Receiver:
    """Moves samples from a subscription into a queue of (arrival stamp, samples) batches.

    A ``queue.Queue``, not a ``SimpleQueue``: in CPython 3.11 a ``SimpleQueue.get(timeout=...)``
    that a signal interrupts near its timeout can wait forever (the retry computes a negative
    timeout, which means none), and the main thread, which waits on it, is the one that receives
    SIGINT / SIGTERM: a monitor told to stop would hang. tests/test_monitor.py pesters the wait
    with signals.

    What the batches hold is bounded by ``budget`` [bytes] (common.bus.sample_bytes): a sample
    that would take them past it is refused, counted per key (``take_refused``: the monitor's
    refusals, reason common.bus.OVER_BUDGET); the receiver never waits for the main thread."""

    def __init__(self, sub, poll_s: float = 0.001, budget: int = SUBSCRIPTION_BUDGET) -> None:
        self.sub = sub
        self.batches: queue.Queue = queue.Queue()
        self.budget = budget
        self.held = 0  # [bytes] in the batches not yet taken
        self._refused: dict[str, int] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._poll_s = poll_s
        self._thread = threading.Thread(target=self._run, name="monitor-receiver", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        sub, put, clock = self.sub, self.batches.put, time.perf_counter
        while not self._stop.is_set():
            s = sub.recv(timeout=0.05)
            if s is None:
                if getattr(sub, "closed", False):
                    return
                continue
            stamp = clock()
            put(self._within_budget(stamp, [s, *sub.drain()]))
            time.sleep(self._poll_s)  # batch the next arrivals (1 ms resolution of the stamps)

    def _within_budget(self, stamp: float, samples: list) -> tuple[float, list, int]:
        with self._lock:
            room = self.budget - self.held
        kept, size = [], 0
        for x in samples:
            b = sample_bytes(x)
            if size + b > room:
                self._refused[x.key] = self._refused.get(x.key, 0) + 1
                continue
            kept.append(x)
            size += b
        with self._lock:
            self.held += size
        return stamp, kept, size

    def take_refused(self) -> dict[str, int]:
        """Samples refused beyond the budget since the last call, per key."""
        with self._lock:
            out, self._refused = self._refused, {}
        return out

    def next(self, timeout: float = 0.0) -> tuple[float, list] | None:
        """The next (stamp, samples) batch, waiting up to ``timeout`` [s] (0: not at all)."""
        try:
            stamp, samples, size = self.batches.get(block=timeout > 0, timeout=timeout)
        except queue.Empty:
            return None
        with self._lock:
            self.held -= size
        return stamp, samples

    def close(self) -> None:
        self._stop.set()
        self._thread.join(1.0)


# ---------------------------------------------------------------------------------------------
# The monitor


class Monitor:
    """The processing of one run: ``handle`` every sample, ``poll`` hands ready ticks to the
    dashboard. Built and driven by :func:`main`; usable directly in tests."""

    def __init__(
        self, config: MonitorConfig, dashboard, *, clock: Callable[[], float] = time.perf_counter
    ) -> None:
        self.cfg = config
        self.dash = dashboard
        self.clock = clock
        n = config.n_uavs
        self.n = n
        self.offsets = np.asarray(config.offsets, dtype=float).reshape(-1, 3)
        self.asm = TickAssembler(
            n,
            config.dt,
            max_wait_ticks=config.max_wait_ticks,
            absent_after_ticks=config.absent_after_ticks,
        )
        self._tick_key = world_tick_key(config.run)
        self._ended_key = world_ended_key(config.run)  # the world's end: only the world puts it
        self.frames: list[TickFrame] = []  # ready, not yet flushed
        self.leader_rows: list[tuple[int, float, np.ndarray]] = []
        self.refusals: dict[tuple[str, str], int] = {}
        self.event_counts: dict[tuple[str, str], int] = {}
        self.deadline_misses = np.zeros(n, dtype=np.int64)
        self.restarts = np.zeros(n, dtype=np.int64)
        self._logged_drops = np.zeros(max(n - 1, 0), dtype=np.int64)
        self._last_vnf_tick = np.full(n, -1, dtype=np.int64)
        self._arrivals: deque[tuple[float, float]] = deque()  # (first arrival, t) of ticks
        self.lags: list[float] = []
        self.cost_s = 0.0
        self.cost_ticks = 0
        self.messages = 0
        self.events = 0
        self.ended = False
        self.end_stamp: float | None = None
        self.alive: dict[str, bool] = {}
        self.rtf: float | None = None
        self._last_flush = clock()
        # counter values at the events that changed them, sent at the next flush
        self._counter_rows: dict[str, list[tuple[int, float, np.ndarray]]] = {
            name: [] for name in ("deadline_misses", "restarts")
        }
        self.summary = MonitorSummary(run=config.run, rrd=RRD_NAME)
        self.envelope = EnvelopeTally(from_tick=after_tick(config.dt))  # of the ticks shown

    # --- time of "now" for things that have no tick of their own
    def _now_tick(self) -> tuple[int, float]:
        k = max(self.asm.newest, 0)
        return k, k * self.cfg.dt

    # --- refusals
    def refuse(self, link: str, reason: str, detail: str) -> None:
        n = self.refusals.get((link, reason), 0) + 1
        self.refusals[(link, reason)] = n
        if n <= LOG_FIRST or n % LOG_EVERY == 0:
            log.warning("refused on %s (%s, #%d): %s", link, reason, n, detail)
            k, t = self._now_tick()
            self.dash.log_event(
                k, t, "warn", f"monitor refused a message on {link} ({reason}, #{n}): {detail}"
            )

    # --- input
    def handle(self, key: str, payload: bytes, stamp: float) -> None:
        """One sample of the run's key space."""
        self.messages += 1
        try:
            _, kind, j = keys.split(key)
        except ValueError:
            self._world_key(key, payload)
            return
        if kind == keys.VNF:  # a single VnfMsg or a batch of them
            try:
                msgs = wire.decode_many(payload, wire.VnfMsg)
            except wire.DecodeError as exc:
                self.refuse(kind, exc.reason, f"{key}: {exc}")
                msgs = ()
            for msg in msgs:
                if self._sender_ok(key, kind, msg, j):
                    self.asm.add_vnf(msg.j, msg.tick, msg.t, msg.p, msg.R, stamp)
        elif kind == keys.UAV_STATE:
            msg = self._decode(key, payload, wire.UavStateMsg, kind)
            if msg is not None and self._sender_ok(key, kind, msg, j):
                self.asm.add_state(
                    msg.j, msg.tick, msg.t, msg.p, msg.R, msg.p_dot, msg.v_w, msg.f_t, stamp
                )
        elif kind == keys.UAV_CMD:
            msg = self._decode(key, payload, wire.UavCmdMsg, kind)
            if msg is not None and self._sender_ok(key, kind, msg, j):
                self.asm.add_cmd(msg.j, msg.tick, msg.omega_B, stamp)
        elif kind == keys.LEADER_CMD:
            msg = self._decode(key, payload, wire.LeaderCmdMsg, kind)
            if msg is not None:
                self.leader_rows.append((msg.tick, msg.t, np.asarray(msg.u)))
        elif kind == keys.EVENTS:
            msg = self._decode(key, payload, wire.EventMsg, kind)
            if msg is not None and msg.kind == END_EVENT:  # the world's comes on its own key
                self.refuse(key, NOT_OWNER, f"end from {msg.source!r} on the events key")
            elif msg is not None:
                self.on_event(msg)
        else:  # an alive/ key carries liveliness tokens, never data
            self.refuse(key, BAD_KEY, f"data on a {kind} key")

    def _world_key(self, key: str, payload: bytes) -> None:
        """A sample on one of the world's own keys (its tick; its end, which only the world may
        put and the monitor takes from nowhere else), else refused."""
        if key == self._tick_key:
            self._decode(key, payload, wire.TickMsg, "world_tick")
        elif key == self._ended_key:
            msg = self._decode(key, payload, wire.EventMsg, "world_end")
            if msg is not None and msg.kind == END_EVENT and msg.source == "world":
                self.on_event(msg)
            elif msg is not None:
                self.refuse(key, NOT_OWNER, f"{msg.kind} from {msg.source!r}")
        else:
            self.refuse(key, BAD_KEY, "not a key of the scheme")

    def _decode(self, key: str, payload: bytes, cls, kind: str):
        try:
            return wire.decode(payload, cls)
        except wire.DecodeError as exc:
            self.refuse(kind, exc.reason, f"{key}: {exc}")
            return None

    def _sender_ok(self, key: str, kind: str, msg, key_j: int | None) -> bool:
        """The message's sender is its key's, within the platoon, at a tick of the run."""
        if msg.j != key_j:
            self.refuse(kind, WRONG_SENDER, f"{key}: message of j={msg.j}")
            return False
        if msg.j > self.n:
            self.refuse(kind, "out-of-range", f"{key}: j={msg.j} > N={self.n}")
            return False
        if self.cfg.n_ticks is not None and msg.tick > self.cfg.n_ticks:
            self.refuse(kind, BEYOND_END, f"{key}: tick {msg.tick} > {self.cfg.n_ticks}")
            return False
        return True

    def on_event(self, ev: wire.EventMsg) -> None:
        """An EventMsg: counted per agent where it is a deadline miss or a restart, written to
        the event log at its time (the first few of each source and kind, then every 1000th)."""
        self.events += 1
        j = agent_of(ev)
        kind = ev.kind
        if j is not None and 1 <= j <= self.n:
            if kind in DEADLINE_MISS_EVENTS:
                self.deadline_misses[j - 1] += 1
                self._counter_rows["deadline_misses"].append(
                    (ev.tick, ev.t, self.deadline_misses.copy())
                )
            elif kind in RESTART_EVENTS:
                self.restarts[j - 1] += 1
                self._counter_rows["restarts"].append((ev.tick, ev.t, self.restarts.copy()))
        if kind == END_EVENT:
            self.ended = True
            self.end_stamp = self.clock()
        n = self.event_counts.get((ev.source, kind), 0) + 1
        self.event_counts[(ev.source, kind)] = n
        if n <= LOG_FIRST or n % LOG_EVERY == 0 or kind in RESTART_EVENTS or kind == END_EVENT:
            level = "info"
            if kind in RESTART_EVENTS or kind in DEADLINE_MISS_EVENTS or kind in WARN_EVENTS:
                level = "warn"
            elif kind in ERROR_EVENTS:
                level = "error"
            more = f" (#{n})" if n > 1 else ""
            self.dash.log_event(ev.tick, ev.t, level, f"{ev.source} {kind}{more}: {ev.detail}")

    def on_liveliness(self, key: str, kind: str) -> None:
        """A process's token appeared or went away (a crash, a kill or a normal exit)."""
        try:
            role = keys.role_of(key)
        except ValueError:
            return
        if role == "monitor":  # itself, or another monitor: not part of the platoon
            return
        k, t = self._now_tick()
        if kind == DELETE:
            self.alive[role] = False
            if self.ended:
                self.dash.log_event(k, t, "info", f"{role} left")
            else:
                self.dash.log_event(
                    k, t, "error", f"{role} left the run before its end (crash or kill?)"
                )
        else:
            was = self.alive.get(role)
            self.alive[role] = True
            if was is False:
                self.dash.log_event(k, t, "warn", f"{role} is back (restarted)")
            elif was is None and self.asm.newest >= 0:
                self.dash.log_event(k, t, "info", f"{role} joined")

    # --- output
    def poll(self, *, force: bool = False) -> int:
        """Collect the ready ticks; flush them to the dashboard when flush_s has passed (or
        force). Returns the number of ticks flushed."""
        self.frames.extend(self.asm.ready())
        now = self.clock()
        if not force and now - self._last_flush < self.cfg.flush_s:
            return 0
        return self.flush()

    def finish(self) -> int:
        """Hand on every pending tick (the run has ended) and flush."""
        self.frames.extend(self.asm.ready())
        self.frames.extend(self.asm.flush_all())
        return self.flush(final=True)

    def flush(self, *, final: bool = False) -> int:
        """Send the ready ticks to the dashboard (if final, the plots' last window too)."""
        c0 = time.thread_time()
        frames, self.frames = self.frames, []
        self._last_flush = self.clock()
        self._flush_counters()
        self._flush_leader()
        if not frames:
            if final:
                self.dash.flush_plots()
            return 0
        tick = np.array([f.tick for f in frames], dtype=np.int64)
        t = np.array([f.t for f in frames])
        if self.summary.first_tick is None:
            self._zero_counters(tick[:1], t[:1])
        series, poses = self._series(frames, tick, t)
        self.dash.log_series(series, final=final)
        rows = [r for r, f in enumerate(frames) if f.tick % self.cfg.pose_every == 0]
        if rows:
            self.dash.log_poses(_rows(poses, rows))
        self._flush_drops(tick, t)
        rtf = self._count_arrivals(frames)
        self._flush_health(tick, t, rtf, c0, len(frames))
        s = self.summary
        s.ticks_logged += len(frames)
        s.first_tick = int(tick[0]) if s.first_tick is None else s.first_tick
        s.last_tick = int(tick[-1])
        return len(frames)

    def _flush_counters(self) -> None:
        """The counters the events changed since the last flush, at the events' ticks."""
        for name, rows in self._counter_rows.items():
            if rows:
                tick, t, values = _columns(rows)
                self.dash.log_counters(tick, t, name, values, 1)
                rows.clear()

    def _flush_leader(self) -> None:
        if self.leader_rows:
            tick, t, u = _columns(self.leader_rows)
            self.leader_rows = []
            self.dash.log_scalars(tick, t, {"leader/u": u})

    def _zero_counters(self, k0: np.ndarray, t0: np.ndarray) -> None:
        """The health counters start at 0, at the first tick (unless one has counted already)."""
        n = self.n
        for name in ("deadline_misses", "restarts"):
            if not self.summary.ticks_logged and not np.any(getattr(self, name)):
                self.dash.log_counters(k0, t0, name, np.zeros((1, n)), 1)
        if n > 1 and not self.asm.drops.any():
            self.dash.log_counters(k0, t0, "link_drops", np.zeros((1, n - 1)), 2)

    def _series(
        self, frames: list[TickFrame], tick: np.ndarray, t: np.ndarray
    ) -> tuple[TickSeries, Poses]:
        """The per-tick series of the frames (figures, link ages, the monitor's lag) and every
        frame's poses."""
        vnf_p = np.stack([f.vnf_p for f in frames])
        vnf_R = np.stack([f.vnf_R for f in frames])
        uav_p = np.stack([f.uav_p for f in frames])
        uav_R = np.stack([f.uav_R for f in frames])
        uav_p_dot = np.stack([f.uav_p_dot for f in frames])
        v_w = np.stack([f.v_w for f in frames])
        figures = tick_figures(
            vnf_p=vnf_p,
            vnf_R=vnf_R,
            uav_p=uav_p,
            uav_R=uav_R,
            uav_p_dot=uav_p_dot,
            v_w=v_w,
            offsets=self.offsets,
        )
        thrust = np.stack([f.f_t for f in frames])
        omega_B = np.stack([f.omega_B for f in frames])
        self._check_envelope(tick, in_body(uav_R, uav_p_dot - v_w), thrust, omega_B)
        link_age = self._link_ages(frames)
        now = self.clock()
        lag = np.array([now - f.first_arrival for f in frames])
        self.lags.extend(lag.tolist())
        series = TickSeries(
            tick=tick,
            t=t,
            figures=figures,
            thrust=thrust,
            omega_B=omega_B,
            link_age=link_age,
            lag=lag,
        )
        poses = Poses(
            tick=tick,
            t=t,
            uav_p=uav_p,
            uav_R=uav_R,
            vnf_p=vnf_p,
            vnf_R=vnf_R,
            h_norm=figures.h_norm,
        )
        return series, poses

    def _check_envelope(
        self, tick: np.ndarray, v_air: np.ndarray, f_t: np.ndarray, omega_B: np.ndarray
    ) -> None:
        """The flight envelope (model/envelope.py) on the ticks shown, tick by tick (a frame's
        tick is its own: ticks may be missing): the first violation of each check is an event on
        the dashboard; the whole run's report is the last event (:func:`_close`)."""
        before = [c.count for c in self.envelope.run]
        if len(tick) and tick[-1] - tick[0] == len(tick) - 1:  # consecutive: one pass
            runs = [(int(tick[0]), slice(0, len(tick)))]
        else:
            runs = [(int(k), slice(i, i + 1)) for i, k in enumerate(tick)]
        for k0, rows in runs:
            self.envelope = tally_update(
                self.envelope, k0, v_air[rows], f_t[rows], omega_B[rows], self.cfg.envelope
            )
        for name, count, c in zip(CHECKS, before, self.envelope.run, strict=True):
            if count == 0 and c.count:
                self.dash.log_event(
                    c.first_tick, c.first_tick * self.cfg.dt, "warn",
                    f"envelope: UAV {c.first_uav} left it ({name} {c.first_value:.3g} "
                    f"{UNITS[name]})",
                )  # fmt: skip

    def _link_ages(self, frames: list[TickFrame]) -> np.ndarray:
        """(T, N-1): at tick k, the ticks since the newest VnfMsg j-1 the monitor holds."""
        link_age = np.full((len(frames), max(self.n - 1, 0)), np.nan)
        for r, f in enumerate(frames):
            self._last_vnf_tick[f.have[VNF]] = f.tick
            known = self._last_vnf_tick[:-1] >= 0
            link_age[r, known] = f.tick - self._last_vnf_tick[:-1][known]
        return link_age

    def _flush_drops(self, tick: np.ndarray, t: np.ndarray) -> None:
        if self.n > 1 and np.any(self.asm.drops != self._logged_drops):
            self._logged_drops = self.asm.drops.copy()
            self.dash.log_counters(int(tick[-1]), float(t[-1]), "link_drops", self._logged_drops, 2)

    def _count_arrivals(self, frames: list[TickFrame]) -> float | None:
        """The world's real-time factor: simulated time over the wall time of the first arrivals
        of the ticks with a state, over about a second (None: not measurable yet)."""
        for f in frames:
            if f.have[STATE].any():
                self._arrivals.append((f.first_arrival, f.t))
        while len(self._arrivals) > 2 and self._arrivals[-1][0] - self._arrivals[0][0] > 1.0:
            self._arrivals.popleft()
        if len(self._arrivals) >= 2:
            (a0, t0), (a1, t1) = self._arrivals[0], self._arrivals[-1]
            if a1 > a0:
                self.rtf = (t1 - t0) / (a1 - a0)
                return self.rtf
        return None

    def _flush_health(
        self, tick: np.ndarray, t: np.ndarray, rtf: float | None, c0: float, n_frames: int
    ) -> None:
        """The monitor's own series at the last tick: backlog, refusals, late messages, the
        world's real-time factor and the cost per tick of this flush (CPU time since c0)."""
        series = {
            "monitor/backlog": np.array([float(self.asm.pending)]),
            "monitor/refused": np.array([float(sum(self.refusals.values()))]),
            "monitor/late": np.array([float(self.asm.late)]),
        }
        if rtf is not None:
            series["world/rtf"] = np.array([rtf])
        cost = time.thread_time() - c0
        self.cost_s += cost
        self.cost_ticks += n_frames
        series["monitor/cost_ms"] = np.array([1e3 * cost / n_frames])
        self.dash.log_scalars(tick[-1:], t[-1:], series)

    def add_cost(self, seconds: float) -> None:
        """CPU time of the main thread spent outside flush (decoding), for the cost per tick
        (the receiver thread and the transport's threads are not in it: see bench/monitor.py
        for the whole process)."""
        self.cost_s += seconds

    def final_summary(self, wall_s: float) -> MonitorSummary:
        s = self.summary
        s.messages = self.messages
        by_reason: dict[str, int] = {}
        for (_, reason), k in self.refusals.items():
            by_reason[reason] = by_reason.get(reason, 0) + k
        s.refused = by_reason
        s.late = self.asm.late
        s.discarded = self.asm.discarded
        s.link_drops = int(self.asm.drops.sum())
        s.deadline_misses = int(self.deadline_misses.sum())
        s.restarts = int(self.restarts.sum())
        s.events = self.events
        s.lag_s = _percentiles(self.lags)
        s.cost_ms_per_tick = 1e3 * self.cost_s / self.cost_ticks if self.cost_ticks else None
        s.real_time_factor = self.rtf
        s.ended = self.ended
        s.wall_s = wall_s
        return s


# ---------------------------------------------------------------------------------------------
# The role


def _open_dashboard(config: MonitorConfig):
    """The dashboard on out/monitor.rrd; an earlier monitor.rrd (a restart) is carried over."""
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / RRD_NAME
    previous = None
    if path.exists() and config.carry_over:
        previous = out / f"monitor.previous-{time.strftime('%Y%m%d-%H%M%S')}.rrd"
        path.rename(previous)
    dash = Dashboard(
        n_uavs=config.n_uavs,
        path=path,
        grpc_url=config.grpc_url,
        rec_id=recording_id("run", config.run),
        name=f"run {config.run} ({config.name})",
        h_scale=config.h_scale,
        trail_points=max(2, int(round(config.trail_s / (config.dt * 2 * config.pose_every)))),
        detail_every=2 * config.pose_every,
        eye=camera(np.asarray(config.offsets).reshape(-1, 3), config.altitude),
        plot_every=config.plot_every,
        duration=None if config.n_ticks is None else config.n_ticks * config.dt,
    )
    carried = False
    if previous is not None:
        carried = dash.append_file(previous)
        if carried:
            previous.unlink()
            log.info("carried the earlier recording over into %s", path)
        else:
            log.warning("could not read the earlier recording %s; kept it", previous)
    dash.setup()
    return dash, carried


def _columns(
    rows: list[tuple[int, float, np.ndarray]],
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(tick, t, value) rows as the columns tick (T,), t (T,) and the values stacked (T, ...)."""
    tick, t, values = zip(*rows, strict=True)
    return np.array(tick), np.array(t), np.stack(values)


def _rows(p: Poses, rows: list[int]) -> Poses:
    """The poses of the given rows."""
    return Poses(**{f.name: getattr(p, f.name)[rows] for f in fields(p)})


def write_summary(out: Path, summary: MonitorSummary) -> Path:
    path = Path(out) / SUMMARY_NAME
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(asdict(summary), indent=2, sort_keys=True) + "\n")
    tmp.replace(path)
    return path


def main(
    config: MonitorConfig,
    bus: Bus,
    *,
    ready: Callable[[], None] | None = None,
    stop: threading.Event | None = None,
    dashboard=None,
) -> MonitorSummary:
    """Observe the run until its end event (with ``exit_on_end``) or ``stop``; write
    monitor.rrd and monitor.json into ``config.out``. ``dashboard``: an already open Dashboard
    (tests); by default one on ``config.out/monitor.rrd`` (and ``config.grpc_url``)."""
    stop = stop or threading.Event()
    wall0 = time.perf_counter()
    carried = False
    if dashboard is None:
        dash, carried = _open_dashboard(config)
    else:
        dash = dashboard
        dash.setup()
    mon = Monitor(config, dash)
    mon.summary.carried_over = carried
    run = config.run
    data = bus.subscribe(keys.everything(run), budget=SUBSCRIPTION_BUDGET)
    live = bus.subscribe_alive(keys.all_alive(run))
    bus.liveliness_token(keys.alive(run, "monitor"))
    receiver = _Receiver(data)
    k0, t0 = mon._now_tick()
    dash.log_event(k0, t0, "info", f"monitor subscribed to {keys.everything(run)}")
    if ready is not None:
        ready()
    try:
        _observe(mon, receiver, live, stop)
    finally:
        receiver.close()
        data.close()
        live.close()
        summary = _close(
            mon, time.perf_counter() - wall0, own_dashboard=dashboard is None, stop=stop
        )
    return summary


def _observe(mon: Monitor, receiver: _Receiver, live, stop: threading.Event) -> None:
    """Hand every sample and liveliness change to the monitor and its ready ticks to the
    dashboard, until ``stop`` or (with exit_on_end) the run is over."""
    while not stop.is_set():
        batch = receiver.next(timeout=0.02)
        c0 = time.thread_time()
        while batch is not None:
            stamp, samples = batch
            for s in samples:
                mon.handle(s.key, s.payload, stamp)
            batch = receiver.next()
        for s in live.drain():
            mon.on_liveliness(s.key, s.kind)
        for key, n in receiver.take_refused().items():
            mon.refuse(key, OVER_BUDGET, f"{n} samples beyond its {receiver.budget}-byte budget")
            mon.refusals[(key, OVER_BUDGET)] += n - 1
        mon.add_cost(time.thread_time() - c0)
        mon.poll()
        if mon.cfg.exit_on_end and _run_over(mon):
            return


def _run_over(mon: Monitor) -> bool:
    """The world's end event has come, and with it every tick of the run, or end_grace_s."""
    if not mon.ended:
        return False
    cfg, nxt = mon.cfg, mon.asm.next_tick
    done = cfg.n_ticks is not None and nxt is not None and nxt > cfg.n_ticks
    return done or mon.clock() - mon.end_stamp > cfg.end_grace_s


def _close(
    mon: Monitor, wall_s: float, *, own_dashboard: bool, stop: threading.Event
) -> MonitorSummary:
    """Hand on every pending tick, close the recording (if the monitor opened it), write
    monitor.json and compact monitor.rrd (unless stopping: a stop must be quick)."""
    config, dash = mon.cfg, mon.dash
    mon.finish()
    summary = mon.final_summary(wall_s)
    lag = summary.lag_s
    k, t = mon._now_tick()
    dash.log_event(
        k,
        t,
        "info",
        f"monitor done: {summary.ticks_logged} ticks, lag p50 {_ms(lag.get('p50'))} "
        f"p99 {_ms(lag.get('p99'))} ms, {sum(summary.refused.values())} refused",
    )
    envelope = envelope_report(mon.envelope, config.envelope, config.dt)
    summary.envelope = envelope
    dash.log_event(k, t, "info", envelope_summary_line(envelope))  # model/envelope.py
    if own_dashboard:
        dash.close()  # the recording is complete from here (flushed, its footer written)
    write_summary(config.out, summary)  # before compacting, which a stop may cut short
    if own_dashboard and config.optimize:
        if stop.is_set():  # stopping (Ctrl-C, a failed run): no time for it; file kept
            log.info("stopping: %s left uncompacted", RRD_NAME)
        else:
            summary.optimized = optimize_rrd(Path(config.out) / RRD_NAME)
            if summary.optimized:
                write_summary(config.out, summary)
    return summary


def _ms(x: float | None) -> str:
    return "n/a" if x is None or not math.isfinite(x) else f"{1e3 * x:.1f}"
