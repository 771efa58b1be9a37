"""The in-process platoon simulation: every VNF, controller and airframe of a scenario in one
process. It is the reference that the distributed runtime must reproduce.

Two paths, the same arithmetic (the same compiled functions in the same order):
    fast      model/chunk.py runs chunks of ticks in one compiled loop, with the per-tick
              statistics and the recorded rows written by it: whenever ``fast_path_applies``
              (no saturation, no faults but on the VNF links) and no live driver's hooks;
    per tick  model/tick.step tick by tick (every fault, ``[limits]``, a live run's hooks).
``run(..., fast=False)`` forces the per-tick path (tests/test_kernel.py compares the two).
"""

from __future__ import annotations

import gc
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Protocol

import numpy as np
from platoon.model import chunk, law
from platoon.model.airframe import angle_of_attack, sideslip
from platoon.model.dynamics import physics
from platoon.model.envelope import EnvelopeLimits, EnvelopeTally, after_tick
from platoon.model.faults import NO_FAULTS, Faults
from platoon.model.links import Links, advance, make_links, oldest_needed
from platoon.model.operator import command as operator_command
from platoon.model.scenario import Scenario
from platoon.model.states import AirframeState, VnfState
from platoon.model.tick import (
    Context,
    SimState,
    TickOutput,
    VnfMessage,
    initial_state,
    make_context,
    step,
)
from platoon.model.tick_stats import STATS, bounds, env_array, env_tally, stats_rows
from platoon.model.vnf import layer_of, rates_of
from platoon.model.wind import WindState, tick_noise
from platoon.tools.recording import Recording, RecordingBuilder, TickStatsBuilder


@dataclass(frozen=True, slots=True, kw_only=True)
class SimResult:
    stats: object  # tools.recording.TickStats
    recording: object | None  # tools.recording.Recording
    initial: SimState
    final: SimState
    wall_s: float
    envelope: EnvelopeTally | None = None  # model/envelope.py: the flight-envelope violations


class TickHooks(Protocol):
    """What a driver adds around every tick (tools/live_sim.py flies the run live with it)."""

    def before(self, k: int, state: SimState, ctx: Context) -> Context:
        """The context tick k steps with (a live operator's command goes in here)."""
        ...

    def after(self, k: int, state: SimState, out: TickOutput) -> bool:
        """Tick k is done (state: its start, out: what it computed); False ends the run here."""
        ...


def run(
    scenario: Scenario,
    *,
    record: bool = True,
    progress: Callable[[int], None] | None = None,
    stop_on_divergence: bool = True,
    faults: Faults = NO_FAULTS,
    hooks: TickHooks | None = None,
    chunk_ticks: int = 256,
    sinks: tuple | None = None,
    fast: bool = True,
    stop: Callable[[], bool] | None = None,
) -> SimResult:
    """Run a scenario (with ``faults``) to its end or until it diverges; ``progress(k)`` is
    called every tick (on the fast path after each compiled chunk); ``hooks`` (a live driver)
    around every tick, and may end the run. ``chunk_ticks``: the ticks buffered before the
    statistics and the recording take them in one vectorised pass (a live run wants small
    passes: each lands on one tick), on the fast path at most the ticks of one compiled chunk.
    ``sinks``: (statistics, recording or None) taking the rows in place of the in-memory
    builders (their ``set_rows`` and ``build``; tools/segmented.py writes them to disk as the
    run goes). ``fast``: use model/chunk.py where it applies (module docstring). ``stop()``:
    True ends the run after the tick just done (on the fast path after the compiled chunk)."""
    ctx = make_context(scenario, faults)
    state0 = initial_state(scenario, ctx)
    n_ticks = scenario.n_ticks
    every = scenario.output.record_every
    if sinks is None:
        stats = TickStatsBuilder(n_ticks + 1)
        rec = RecordingBuilder((n_ticks // every) + 1, scenario.n_uavs) if record else None
    else:
        stats, rec = sinks
    buffer = _StatsBuffer(stats, scenario.n_uavs, scenario.dt, chunk_ticks)
    buffer.limits = scenario.envelope
    buffer.envelope = EnvelopeTally(from_tick=after_tick(scenario.dt))
    recorded = (
        _RecordBuffer(rec, scenario.n_uavs, every, scenario.dt, chunk_ticks)
        if rec is not None
        else None
    )
    state = state0
    # The loop makes many short-lived containers and no reference cycles: collect rarely.
    gc_thresholds = gc.get_threshold()
    gc.set_threshold(100_000, 50, 50)
    t0 = time.perf_counter()
    # A diverging run overflows before it is caught by the finiteness check: that is reported
    # as divergence in the statistics, not as floating-point warnings.
    with np.errstate(over="ignore", invalid="ignore"):
        k_start, over = 0, False
        if fast and hooks is None and fast_path_applies(ctx):
            # sinks on disk (tools/segmented.py) take a segment per pass: a kill loses at most one
            size = FAST_CHUNK_TICKS if sinks is None else min(FAST_CHUNK_TICKS, chunk_ticks)
            state, over = _run_fast(
                state0, ctx, buffer, rec, progress, stop_on_divergence, size, stop
            )
            k_start = state.tick
        if hooks is not None:  # a live run's slots start at its first tick: the compiled
            buffer.warm()  # reduction's first call (a load from the cache) comes before it
        for k in range(k_start, n_ticks + 1) if not over else ():
            ctx_k = ctx if hooks is None else hooks.before(k, state, ctx)
            try:
                nxt, out = step(state, ctx_k)
            except np.linalg.LinAlgError:
                # a state that has already blown up (|e| far past the divergence limit) can make the
                # controller's linear algebra fail before it turns non-finite: that is divergence
                if not stop_on_divergence:
                    raise
                break
            finite = buffer.add(k, state, out)
            if recorded is not None:
                recorded.add(k, state, out)
            if progress is not None:
                progress(k)
            if not finite and stop_on_divergence:
                break
            if hooks is not None and not hooks.after(k, state, out):
                break
            if stop is not None and stop():
                break
            if k < n_ticks:  # the last tick is measured, not stepped
                state = nxt
    buffer.flush()
    if recorded is not None:
        recorded.flush()
    wall = time.perf_counter() - t0
    gc.set_threshold(*gc_thresholds)
    return SimResult(
        stats=stats.build(),
        recording=rec.build() if rec is not None else None,
        initial=state0,
        final=state,
        wall_s=wall,
        envelope=buffer.envelope,
    )


class _StatsBuffer:
    """Per-tick raw values buffered for a chunk of ticks, reduced to TickStats rows and the
    envelope tally in one compiled pass per chunk (model/tick_stats.py, the functions the
    compiled chunks run inside their loop)."""

    def __init__(self, stats: TickStatsBuilder, n: int, dt: float, chunk: int = 256) -> None:
        self.CHUNK = c = chunk
        self.stats, self.dt, self.start, self.i = stats, dt, 0, 0
        self.h = np.zeros((c, max(n - 1, 0), 3))
        self.e = np.zeros((c, n, 3))
        self.v_air = np.zeros((c, n, 3))
        self.f_t = np.zeros((c, n))
        self.omega = np.zeros((c, n, 3))
        self.total = np.zeros(c)
        self.limits = EnvelopeLimits()  # the scenario's, set by run()
        self.envelope = EnvelopeTally(from_tick=0)

    def add(self, k: int, state: SimState, out: TickOutput) -> bool:
        x, uav, i = state.vnf, state.uav, self.i
        if i == 0:
            self.start = k
        self.h[i], self.e[i], self.v_air[i], self.omega[i] = out.h, out.e, out.v_air, out.omega_B
        self.f_t[i] = uav.f_t
        # a sum is finite iff every term is (an overflow to inf counts as divergence too)
        self.total[i] = total = (
            x.p.sum() + x.R.sum() + uav.p.sum() + uav.R.sum() + uav.p_dot.sum()
            + out.omega_B.sum() + out.f_t_dot.sum()
        )  # fmt: skip
        self.i += 1
        finite = bool(np.isfinite(total))
        if self.i == self.CHUNK or not finite:
            self.flush()
        return finite

    def warm(self) -> None:
        """The compiled reduction called once on a tick of zeros, its results thrown away: its
        first call's cost (about 10 ms, the load from numba's cache) before a paced run, not in
        the slot of the tick that fills the first chunk."""
        rows, env = np.empty((1, len(STATS))), env_array(self.envelope)
        stats_rows(0, self.h[:1] * 0.0, self.e[:1] * 0.0, self.v_air[:1] * 0.0,
                   self.f_t[:1] * 0.0, self.omega[:1] * 0.0, self.envelope.from_tick,
                   bounds(self.limits), env, rows)  # fmt: skip

    def flush(self) -> None:
        m = self.i
        if m == 0:
            return
        rows = np.empty((m, len(STATS)))
        env = env_array(self.envelope)
        stats_rows(self.start, self.h[:m], self.e[:m], self.v_air[:m], self.f_t[:m],
                   self.omega[:m], self.envelope.from_tick, bounds(self.limits), env,
                   rows)  # fmt: skip  # model/tick_stats.py
        self.stats.set_rows(self.start, **stats_table(self.start, self.dt, rows),
                            finite=np.isfinite(self.total[:m]))  # fmt: skip
        self.envelope = env_tally(env, self.envelope.from_tick)
        self.i = 0


def stats_table(start: int, dt: float, rows: np.ndarray) -> dict[str, np.ndarray]:
    """The TickStats rows (tools/recording.py) of ticks start.. from model/tick_stats.py's
    (m, len(STATS)) rows (the distributed recorder computes the same rows in numpy,
    tools/recorder.py)."""
    return dict(t=(start + np.arange(len(rows))) * dt,
                **{name: rows[:, c] for c, name in enumerate(STATS)})  # fmt: skip


class _RecordBuffer:
    """The recorded rows (every ``every``-th tick) buffered for a chunk and handed to the
    RecordingBuilder with one ``set_rows`` per chunk: its per-row ``set`` checks every field's
    shape, about 50 us a tick for 25 UAVs, a tenth of the run. Angle of attack, sideslip and
    airspeed are computed per chunk from the buffered air-relative velocities; they are
    elementwise, so the values are bit-identical to computing them row by row (the distributed
    recorder, tools/recorder.py, computes them the same way)."""

    DERIVED = ("alpha", "beta", "airspeed")

    def __init__(
        self, rec: RecordingBuilder, n: int, every: int, dt: float, chunk: int = 256
    ) -> None:
        self.CHUNK = chunk
        self.rec, self.every, self.dt, self.start, self.i = rec, every, dt, 0, 0
        specs = Recording.field_specs(n)
        self.buf = {
            name: np.empty((self.CHUNK, *shape), dtype=dtype)
            for name, (shape, dtype) in specs.items()
            if name not in self.DERIVED
        }
        self.v_air = np.empty((self.CHUNK, n, 3))

    def add(self, k: int, state: SimState, out: TickOutput) -> None:
        if k % self.every:
            return
        x, uav, b, i = state.vnf, state.uav, self.buf, self.i
        if i == 0:
            self.start = k // self.every
        b["tick"][i], b["t"][i] = k, k * self.dt
        b["vnf_p"][i], b["vnf_R"][i], b["vnf_s"][i], b["vnf_s_dot"][i] = x.p, x.R, x.s, x.s_dot
        b["vnf_w"][i], b["vnf_u_LI"][i], b["vnf_theta"][i] = x.w, x.u_LI, x.theta
        b["uav_p"][i], b["uav_R"][i], b["uav_p_dot"][i] = uav.p, uav.R, uav.p_dot
        b["uav_f_t"][i], b["f_t_dot"][i], b["omega_B"][i] = uav.f_t, out.f_t_dot, out.omega_B
        b["h"][i], b["e"][i], b["v_side"][i] = out.h, out.e, out.v_air[:, 1]
        b["v_air"][i], b["v_body"][i] = out.v_air, out.v_body
        self.v_air[i] = out.v_air
        self.i += 1
        if self.i == self.CHUNK:
            self.flush()

    def flush(self) -> None:
        m = self.i
        if m == 0:
            return
        v_air = self.v_air[:m]
        self.rec.set_rows(
            self.start,
            **{name: a[:m] for name, a in self.buf.items()},
            alpha=angle_of_attack(v_air),
            beta=sideslip(v_air),
            airspeed=np.linalg.norm(v_air, axis=-1),
        )
        self.i = 0


FAST_CHUNK_TICKS = 1024
FAST_VALUES_PER_CHUNK = 2**17
"""The fast path's chunk: at most FAST_CHUNK_TICKS ticks and FAST_VALUES_PER_CHUNK UAV-ticks per
compiled call (a chunk's recorded rows stay in the caches until they are handed over)."""


def fast_path_applies(ctx: Context) -> bool:
    """Whether model/chunk.py runs this context: no saturation (``[limits]``) and no fault rules
    on the leader's, state or command links (the VNF links may have any)."""
    sc = ctx.scenario
    if sc.limits.thrust or sc.limits.body_rate:
        return False
    if not ctx.faults.links:
        return True
    names = ["leader/cmd"] + [f"uav/{j}/{kind}" for j in range(1, sc.n_uavs + 1)
                              for kind in ("state", "cmd")]  # fmt: skip
    return not any(ctx.faults.for_link(name) for name in names)


class _FastRun:
    """A run on model/chunk.py: the arrays the compiled loop updates in place, the ring of the
    last VNF messages, the VNF links (their fault schedule runs here, in Python, per chunk), and
    the fault counters, as the per-tick path's SimState holds them."""

    def __init__(self, state: SimState, ctx: Context) -> None:
        sc = ctx.scenario
        self.ctx, self.n, self.dt = ctx, sc.n_uavs, sc.dt
        self.k = state.tick
        self.arrays = _state_arrays(state)
        self.vnf_links = state.vnf_links
        self.counters = state.counters
        self.ring = self._empty_ring(ctx.lag + 2 if ctx.lag > 0 else 0)
        for msg in state.history:
            self._put(msg)
        w = ctx.wind
        self.consts = (
            np.ascontiguousarray(ctx.offsets, dtype=float), ctx.vnf_law, ctx.local_law,
            physics(sc.airframe, sc.true_aero),
            tuple(np.ascontiguousarray(a, dtype=float) for a in (w.A, w.B, w.C, w.Ad, w.Bd,
                                                                  w.v_const)),
            w.sigma > 0.0, ctx.lag, ctx.staleness_ticks, ctx.propagate,
            sc.information.compensation == "rates", sc.dt,
        )  # fmt: skip
        n, q = self.n, max(self.n - 1, 0)
        self.scratch = (
            np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((q, 3)),
            np.zeros((q, 3, 3)), np.zeros(q), np.zeros(q), np.zeros((q, 3)), np.zeros((q, 3)),
            np.zeros(q), np.zeros(q, dtype=np.int64), np.zeros(q, dtype=bool), np.zeros(16),
            np.zeros((2, n)),
        )  # fmt: skip
        commands = [operator_command(ctx.operator, k * sc.dt) for k in range(sc.n_ticks + 1)]
        self.U = np.array([c[0] for c in commands], dtype=float).reshape(-1, 3)
        self.U_dot = np.array([c[1] for c in commands], dtype=float).reshape(-1, 3)
        self._pending: list[tuple[Links, list[tuple[str, str, int]], int, int]] = []

    def _empty_ring(self, size: int) -> tuple[np.ndarray, ...]:
        n = self.n
        return (np.zeros((size, n, 3)), np.zeros((size, n, 3, 3)), np.zeros((size, n)),
                np.zeros((size, n)), np.zeros((size, n, 3)), np.zeros((size, n)),
                np.zeros((size, n)), np.zeros((size, n, law.OUT_SIZE)))  # fmt: skip

    def _put(self, msg: VnfMessage) -> None:
        slot = msg.tick % len(self.ring[0])
        x = msg.state
        for a, v in zip(self.ring, (x.p, x.R, x.s, x.s_dot, x.w, x.u_LI, x.theta), strict=False):
            a[slot] = v
        self.ring[7][slot] = layer_of(msg.rates)

    def _grow_ring(self, size: int) -> None:
        """A ring of ``size`` slots holding the old one's messages (ticks k - H .. k - 1)."""
        old, H = self.ring, len(self.ring[0])
        new = self._empty_ring(size)
        for t in range(max(self.k - H, 0), self.k):
            for a, b in zip(new, old, strict=True):
                a[t % size] = b[t % H]
        self.ring = new

    def schedule(self, m: int) -> np.ndarray:
        """The source tick each follower's VNF link holds at ticks k .. k + m - 1, (m, n - 1):
        the links advanced through them (model/links.py); ``commit`` keeps what the ticks
        that were stepped did to the links and the fault counters."""
        ctx, k0, q = self.ctx, self.k, max(self.n - 1, 0)
        self._pending = []
        held = np.empty((m, q), dtype=np.int64)
        if not self.vnf_links.faulty:  # ideal links: tick max(k - delay, 0), no refusal
            ticks = np.arange(k0, k0 + m)
            held[:] = np.maximum(ticks - self.vnf_links.base_delay, 0)[:, None]
            for k in ticks.tolist():
                age = min(k, ctx.lag) if q and ctx.lag > 0 and k > 0 else 0
                safe = q if age > ctx.staleness_ticks else 0
                self._pending.append((None, [], safe, age))
            return held
        links = self.vnf_links
        for j in range(m):
            k = k0 + j
            links, refusals = advance(links, k, self.dt)
            held[j] = links.latest
            safe = age = 0
            if q and ctx.lag > 0 and k > 0:
                ages = k - held[j]
                safe, age = int((ages > ctx.staleness_ticks).sum()), int(ages.max())
                used = int(np.where(ages > ctx.staleness_ticks, 0, ages).max())
                if used + 2 > len(self.ring[0]):  # the ring must hold every message still read
                    self._grow_ring(max(used + 2, 2 * len(self.ring[0])))
            self._pending.append((links, refusals, safe, age))
        return held

    def commit(self, stepped: int) -> None:
        """Ticks k .. k + stepped - 1 were stepped: the links and counters after them."""
        for links, refusals, safe, age in self._pending[:stepped]:
            c = self.counters
            if refusals or safe or age > c.max_age_ticks:
                self.counters = c.add(refusals, safe, age)
            if links is not None:
                self.vnf_links = links
        if stepped and self._pending[0][0] is None:  # ideal links after tick k + stepped - 1
            v = self.vnf_links
            latest = max(self.k + stepped - 1 - v.base_delay, 0)
            self.vnf_links = replace(v, latest=(latest,) * len(v.names))
        self.k += stepped
        self._pending = []

    def noise(self, m: int) -> np.ndarray:
        w, n = self.ctx.wind, self.n
        if w.sigma == 0.0:  # not read
            return np.zeros((m, 0, 3))
        return np.stack([tick_noise(w, n, self.k + j) for j in range(m)]).reshape(m, n, 3)

    def sim_state(self) -> SimState:
        """The run's state at the start of tick k, as the per-tick path holds it."""
        ctx, k, lag = self.ctx, self.k, self.ctx.lag
        P, R, S, S_dot, W, U_LI, Theta, s_ref, Pb, Rb, Pb_dot, F_t, X = (
            a.copy() for a in self.arrays
        )
        history: tuple[VnfMessage, ...] = ()
        if lag > 0 and k > 0:
            H = len(self.ring[0])
            oldest = min(k - lag, oldest_needed(self.vnf_links))
            for t in range(max(oldest, k - H + 1, 0), k):
                rows = [a[t % H].copy() for a in self.ring]
                vnf = VnfState(**dict(zip(VnfState.__slots__, rows[:7], strict=True)))
                history += (VnfMessage(tick=t, state=vnf, rates=rates_of(rows[7])),)
        n, faults = self.n, ctx.faults

        def at(*names: str) -> Links:
            """A link of the run's start (model/tick.initial_state) as an ideal one after tick
            k - 1: the fast path does not keep the leader's, state and command links."""
            links = make_links(names, 0, faults)
            if k == 0:
                return links
            return replace(links, latest=(max(k - 1 - links.base_delay, 0),) * len(links.names))

        return SimState(
            tick=k,
            vnf=VnfState(p=P, R=R, s=S, s_dot=S_dot, w=W, u_LI=U_LI, theta=Theta),
            s_ref=s_ref,
            uav=AirframeState(p=Pb, R=Rb, p_dot=Pb_dot, f_t=F_t),
            wind=WindState(x=X, tick=k),
            history=history,
            vnf_links=self.vnf_links,
            leader_link=at("leader/cmd"),
            state_links=at(*(f"uav/{j}/state" for j in range(1, n + 1))),
            cmd_links=at(*(f"uav/{j}/cmd" for j in range(1, n + 1))),
            meas_history=(),
            cmd_history=(),
            counters=self.counters,
        )


def _state_arrays(state: SimState) -> tuple[np.ndarray, ...]:
    x, uav = state.vnf, state.uav
    return tuple(np.array(a, dtype=float, order="C") for a in (
        x.p, x.R, x.s, x.s_dot, x.w, x.u_LI, x.theta, state.s_ref,
        uav.p, uav.R, uav.p_dot, uav.f_t, state.wind.x))  # fmt: skip


def _run_fast(
    state: SimState,
    ctx: Context,
    buffer: _StatsBuffer,
    rec: RecordingBuilder | None,
    progress: Callable[[int], None] | None,
    stop_on_divergence: bool,
    chunk_ticks: int,
    stop: Callable[[], bool] | None = None,
) -> tuple[SimState, bool]:
    """Ticks state.tick .. n_ticks on model/chunk.py. Returns the state it stopped at and
    whether the run is over (False: a compiled chunk failed, and the per-tick path takes over at
    the returned state, the chunk's start, which then reports what failed)."""
    sc = ctx.scenario
    n, last, dt = sc.n_uavs, sc.n_ticks, sc.dt
    every = sc.output.record_every
    fast = _FastRun(state, ctx)
    size = max(1, min(chunk_ticks, FAST_VALUES_PER_CHUNK // n))
    # the chain without link delay keeps no ring of messages: it compiles only its own loop
    run_chunk = chunk.run_stale_chunk if ctx.lag > 0 else chunk.run_chain_chunk
    stats = np.zeros((size, chunk.N_STATS))
    env = env_array(buffer.envelope)
    from_tick = buffer.envelope.from_tick
    limits = bounds(buffer.limits)
    specs = Recording.field_specs(n)
    rows = size // every + 1 if rec is not None else 0
    rec_buf = {name: np.zeros((rows, *shape), dtype=dtype) for name, (shape, dtype) in
               specs.items() if name in _REC_FIELDS}  # fmt: skip
    try:
        while fast.k <= last:
            k0 = fast.k
            m = min(size, last + 1 - k0)
            held = fast.schedule(m)
            backup = (tuple(a.copy() for a in fast.arrays), tuple(a.copy() for a in fast.ring),
                      env.copy())  # fmt: skip
            r0 = -(-k0 // every)  # the first recorded row of the chunk
            try:
                done = run_chunk(
                    k0, m, last, stop_on_divergence, fast.arrays, fast.ring,
                    (fast.U[k0:k0 + m], fast.U_dot[k0:k0 + m], fast.noise(m), held),
                    fast.consts, (stats, env, from_tick, limits),
                    (every if rec is not None else 0, r0, *(rec_buf[f] for f in _REC_FIELDS)),
                    fast.scratch,
                )  # fmt: skip
            except (np.linalg.LinAlgError, ZeroDivisionError, ValueError):
                fast.arrays, fast.ring, env = backup
                fast.commit(0)
                return fast.sim_state(), False
            buffer.stats.set_rows(k0, **stats_table(k0, dt, stats[:done, 2:]),
                                  finite=stats[:done, 1] > 0.0)  # fmt: skip
            if rec is not None:
                got = (k0 + done - 1) // every - r0 + 1  # recorded rows of the ticks done
                if got > 0:
                    b = {name: a[:got] for name, a in rec_buf.items()}
                    air = b["v_air"]
                    rec.set_rows(
                        r0, **b, t=b["tick"] * dt, v_side=air[:, :, 1].copy(),
                        alpha=angle_of_attack(air), beta=sideslip(air),
                        airspeed=np.linalg.norm(air, axis=-1),
                    )  # fmt: skip
            if progress is not None:
                for k in range(k0, k0 + done):
                    progress(k)
            diverged = done < m
            ended = diverged or k0 + done - 1 == last or (stop is not None and stop())
            fast.commit(done - 1 if ended else done)  # an ended run keeps its last tick's start
            if ended:
                return fast.sim_state(), True
        return fast.sim_state(), True
    finally:
        buffer.envelope = env_tally(env, from_tick)


_REC_FIELDS = ("tick", "vnf_p", "vnf_R", "vnf_s", "vnf_s_dot", "vnf_w", "vnf_u_LI", "vnf_theta",
               "uav_p", "uav_R", "uav_p_dot", "uav_f_t", "f_t_dot", "omega_B", "h", "e",
               "v_air", "v_body")  # fmt: skip
