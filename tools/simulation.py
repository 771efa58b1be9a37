"""The in-process platoon simulation: every VNF, controller and airframe of a scenario in one
process, vectorised across UAVs, stepped tick by tick by model/tick.py. It is the reference that
the distributed runtime must reproduce.
"""

from __future__ import annotations

import gc
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from platoon.model.airframe import angle_of_attack, sideslip
from platoon.model.envelope import EnvelopeLimits, EnvelopeTally, after_tick, tally_update
from platoon.model.faults import NO_FAULTS, Faults
from platoon.model.scenario import Scenario
from platoon.model.tick import (
    Context,
    SimState,
    TickOutput,
    initial_state,
    make_context,
    step,
)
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
) -> SimResult:
    """Run a scenario (with ``faults``) to its end or until it diverges; ``progress(k)`` is
    called every tick; ``hooks`` (a live driver) around every tick, and may end the run.
    ``chunk_ticks``: the ticks buffered before the statistics and the recording take them in
    one vectorised pass (a live run wants small passes: each lands on one tick). ``sinks``:
    (statistics, recording or None) taking the rows in place of the in-memory builders (their
    ``set_rows`` and ``build``; tools/segmented.py writes them to disk as the run goes)."""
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
        for k in range(n_ticks + 1):
            ctx_k = ctx if hooks is None else hooks.before(k, state, ctx)
            try:
                if k < n_ticks:
                    nxt, out = step(state, ctx_k)
                else:  # the last tick is measured, not stepped
                    _, out = step(state, ctx_k)
                    nxt = state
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
    """Per-tick raw values buffered for a chunk of ticks, reduced to TickStats rows in one
    vectorised pass per chunk (cheaper than reducing every tick)."""

    def __init__(self, stats: TickStatsBuilder, n: int, dt: float, chunk: int = 256) -> None:
        self.CHUNK = c = chunk
        self.stats, self.dt, self.start, self.i = stats, dt, 0, 0
        self.h = np.zeros((c, max(n - 1, 0), 3))
        self.e = np.zeros((c, n, 3))
        self.v_side = np.zeros((c, n))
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
        self.v_side[i], self.f_t[i] = out.v_air[:, 1], uav.f_t  # sideslip: air-relative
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

    def flush(self) -> None:
        m = self.i
        if m == 0:
            return
        h_sq = np.einsum("tni,tni->tn", self.h[:m], self.h[:m])
        e_sq = np.einsum("tni,tni->tn", self.e[:m], self.e[:m])
        air = self.v_air[:m]
        air_sq = np.einsum("tni,tni->tn", air, air)
        has_links = h_sq.shape[1] > 0
        rate_sq = np.einsum("tni,tni->tn", self.omega[:m], self.omega[:m])
        self.stats.set_rows(
            self.start,
            t=(self.start + np.arange(m)) * self.dt,
            h_max=np.sqrt(h_sq.max(axis=1)) if has_links else np.zeros(m),
            h_ms=h_sq.mean(axis=1) if has_links else np.zeros(m),
            e_max=np.sqrt(e_sq.max(axis=1)),
            e_ms=e_sq.mean(axis=1),
            v_side_max=np.abs(self.v_side[:m]).max(axis=1),
            thrust_min=self.f_t[:m].min(axis=1),
            thrust_max=self.f_t[:m].max(axis=1),
            # |alpha| = asin(|v3| / |v|) is monotonic in |v3|^2 / |v|^2
            alpha_max=np.arcsin(np.minimum(1.0, np.sqrt((air[:, :, 2] ** 2 / air_sq).max(axis=1)))),
            body_rate_max=np.sqrt(rate_sq.max(axis=1)),
            finite=np.isfinite(self.total[:m]),
        )  # fmt: skip
        self.envelope = tally_update(
            self.envelope, self.start, air, self.f_t[:m], self.omega[:m], self.limits
        )
        self.i = 0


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
