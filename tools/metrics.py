"""Scores of a run from its per-tick statistics (``tools.recording.TickStats``).

Windows (bounds inclusive, on simulation time t, with ``end`` the requested duration):
    transient   0 <= t <= 5        the decay of the initial errors
    manoeuvres  10 <= t <= end     the loops and the descent flown by the pilot
    final       end - 5 <= t <= end
Each window reports ``h_max``, ``h_rms``, ``e_max``, ``e_rms`` [m] and ``v_side_max`` [m/s], where
``h_rms = sqrt(mean over the window's ticks of h_ms)`` (mean over links, then over ticks), and
likewise ``e_rms``. A window with no ticks (a short or stopped run) reports null values.

The result is JSON-safe: plain floats, ints and bools, and null in place of any non-finite value
(``write_metrics`` refuses NaN outright).
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import fields
from pathlib import Path

import numpy as np
from platoon.common.roles import OUTCOME_EXIT, OUTCOME_TEXT
from platoon.tools.recording import Recording, TickStats

DIVERGENCE_LIMIT_M = 100.0
"""A run has diverged if, at any tick, a state is non-finite or |h| or |e| exceeds this [m].
The paper's scenario keeps |h| and |e| below a metre after the first seconds; 100 m is far outside
anything a converging platoon does and well before the numbers overflow."""

WINDOW_TOLERANCE_S = 1e-9
"""Slack on the window bounds [s], so ticks at t = k dt that land a round-off away from a bound
(e.g. 4.999999999999999 for 5) are still counted."""


def window_bounds(end: float) -> dict[str, tuple[float, float]]:
    """The (start, stop) times [s] of each window for a run of duration ``end`` [s]."""
    return {
        "transient": (0.0, 5.0),
        "manoeuvres": (10.0, end),
        "final": (end - 5.0, end),
    }


def _num(x) -> float | None:
    """A plain float, or None if x is not finite."""
    x = float(x)
    return x if math.isfinite(x) else None


def _max(a: np.ndarray) -> float | None:
    return _num(np.max(a)) if a.size else None


def _min(a: np.ndarray) -> float | None:
    return _num(np.min(a)) if a.size else None


def _rms(ms: np.ndarray) -> float | None:
    return _num(np.sqrt(np.mean(ms))) if ms.size else None


def _window(stats: TickStats, start: float, stop: float) -> dict[str, float | None]:
    sel = (stats.t >= start - WINDOW_TOLERANCE_S) & (stats.t <= stop + WINDOW_TOLERANCE_S)
    return {
        "h_max": _max(stats.h_max[sel]),
        "h_rms": _rms(stats.h_ms[sel]),
        "e_max": _max(stats.e_max[sel]),
        "e_rms": _rms(stats.e_ms[sel]),
        "v_side_max": _max(stats.v_side_max[sel]),
    }


def diverged_ticks(stats: TickStats) -> np.ndarray:
    """(T,) bool: a state is non-finite, or h_max or e_max is above DIVERGENCE_LIMIT_M or NaN."""
    return (
        ~stats.finite
        | ~(stats.h_max <= DIVERGENCE_LIMIT_M)  # NaN compares False, so it counts
        | ~(stats.e_max <= DIVERGENCE_LIMIT_M)
    )


def compute_metrics(stats: TickStats, *, duration: float, wall_s: float) -> dict:
    """Scores of one run.

    duration: the requested simulated duration [s] (the windows end there); wall_s: wall-clock
    time the run took [s]. Returns a dict with one entry per window (see the module docstring) and
    the run-level ``diverged``, ``diverged_at_s`` (first tick that diverged, or null),
    ``thrust_min``, ``thrust_max`` [N], ``alpha_max_deg`` [deg], ``body_rate_max`` [rad/s],
    ``wall_s``, ``duration_s`` (requested), ``sim_s`` (the last simulated t) [s] and
    ``real_time_factor`` = sim_s / wall_s.
    """
    out: dict = {
        name: _window(stats, start, stop) for name, (start, stop) in window_bounds(duration).items()
    }
    bad = diverged_ticks(stats)
    sim_s = float(stats.t[-1]) if stats.n_ticks else 0.0
    alpha_max = _max(stats.alpha_max)
    out |= {
        "diverged": bool(bad.any()),
        "diverged_at_s": _num(stats.t[np.argmax(bad)]) if bad.any() else None,
        "thrust_min": _min(stats.thrust_min),
        "thrust_max": _max(stats.thrust_max),
        "alpha_max_deg": None if alpha_max is None else math.degrees(alpha_max),
        "body_rate_max": _max(stats.body_rate_max),
        "wall_s": _num(wall_s),
        "duration_s": _num(duration),
        "sim_s": _num(sim_s),
        "real_time_factor": _num(sim_s / wall_s) if wall_s > 0 else None,
    }
    return out


def judge(stats: TickStats, recording: Recording | None, *, n_ticks: int) -> dict:
    """The run's outcome, checked at every tick: the first tick at which a state is not finite
    (``non-finite``), |h| or |e| is beyond DIVERGENCE_LIMIT_M (``limit``), or a VNF speed s is
    at or below zero (``vnf-speed``), with the UAV and the quantity named; else ``stopped``
    if the run has fewer than n_ticks + 1 ticks, else ``done``. The tick comes from the
    per-tick statistics (every tick); the UAV and the quantity from the recording's row of that
    tick (or the next recorded one), the VNF speed from every recorded row. Returns
    ``{"outcome", "tick", "t", "uav", "quantity", "value", "reason", "exit_status"}``."""
    found: list[tuple[int, str, str]] = []  # (tick, kind, quantity)
    bad_finite = ~stats.finite
    if bad_finite.any():
        found.append((int(np.argmax(bad_finite)), "non-finite", "state"))
    for name, series in (("h", stats.h_max), ("e", stats.e_max)):
        over = ~(series <= DIVERGENCE_LIMIT_M) & stats.finite
        if over.any():
            found.append((int(np.argmax(over)), "limit", name))
    speed_at: tuple[int, int, float] | None = None  # (tick, UAV j, s)
    if recording is not None and recording.tick.size:
        low = ~(recording.vnf_s > 0.0)  # (T', N); NaN counts
        rows = np.flatnonzero(low.any(axis=1))
        if rows.size:
            r = int(rows[0])
            i = int(np.argmax(low[r]))
            speed_at = (int(recording.tick[r]), i + 1, float(recording.vnf_s[r, i]))
            found.append((speed_at[0], "vnf-speed", "s"))
    out: dict = {"outcome": "done", "tick": None, "t": None, "uav": None, "quantity": None,
                 "value": None}  # fmt: skip
    if found:
        tick, kind, quantity = min(found)
        uav, value = _culprit(recording, tick, quantity)
        if kind == "vnf-speed" and speed_at is not None and speed_at[0] == tick:
            uav, value = speed_at[1], speed_at[2]
        t = float(stats.t[tick]) if tick < stats.n_ticks else None
        out |= {"outcome": kind, "tick": tick, "t": t, "uav": uav, "quantity": quantity,
                "value": _num(value) if value is not None else None}  # fmt: skip
    elif stats.n_ticks < n_ticks + 1:
        last = stats.n_ticks - 1
        t_last = float(stats.t[last]) if last >= 0 else None
        out |= {"outcome": "stopped", "tick": last, "t": t_last}
    out["reason"] = outcome_reason(out)
    out["exit_status"] = OUTCOME_EXIT[out["outcome"]]
    return out


def _culprit(
    recording: Recording | None, tick: int, quantity: str
) -> tuple[int | None, float | None]:
    """(UAV j, value) of the quantity at the recording's row of ``tick`` (or the next one): the
    UAV with the largest |h| (j: the link j -> j+1), |e|, or a non-finite state."""
    if recording is None or not recording.tick.size:
        return None, None
    rows = np.flatnonzero(recording.tick >= tick)
    if not rows.size:
        return None, None
    r = int(rows[0])
    with np.errstate(invalid="ignore", over="ignore"):
        if quantity in ("h", "e"):
            arr = recording.h[r] if quantity == "h" else recording.e[r]
            if arr.shape[0] == 0:
                return None, None
            norm = np.linalg.norm(arr, axis=-1)
            norm = np.where(np.isfinite(norm), norm, np.inf)
            i = int(np.argmax(norm))
            return i + 1, float(norm[i])
        n = recording.vnf_s.shape[1]
        per_uav = np.ones(n, dtype=bool)
        for f in fields(recording):
            a = getattr(recording, f.name)
            if not isinstance(a, np.ndarray) or a.ndim < 2 or a.shape[1] != n:
                continue  # the per-UAV fields (T', N, ...): states, commands, errors
            row = a[r]
            per_uav &= np.isfinite(row.reshape(n, -1)).all(axis=1)
    bad = np.flatnonzero(~per_uav)
    return (int(bad[0]) + 1, None) if bad.size else (None, None)


def outcome_reason(o: dict) -> str:
    """One line naming an outcome: what, at which tick, of which UAV."""
    kind = o["outcome"]
    text = OUTCOME_TEXT[kind]
    if kind == "done":
        return text
    where = f" at tick {o['tick']}" if o.get("tick") is not None else ""
    uav = o.get("uav")
    if kind == "limit":
        q = o["quantity"]
        who = f" (link {uav}->{uav + 1})" if q == "h" and uav else (f" (UAV {uav})" if uav else "")
        val = f" = {o['value']:.3g} m" if o.get("value") is not None else ""
        return f"{text}: |{q}|{val} > {DIVERGENCE_LIMIT_M:g} m{where}{who}"
    if kind == "vnf-speed":
        val = f" = {o['value']:.3g} m/s" if o.get("value") is not None else ""
        return f"{text}: VNF {uav} speed s{val} <= 0{where}"
    if kind == "non-finite":
        who = f" (UAV {uav})" if uav else ""
        return f"{text}{where}{who}"
    return f"{text}{where}"


def metrics_text(metrics: dict) -> str:
    """``metrics`` as pretty JSON; raises ValueError if a NaN or infinity slipped in."""
    return json.dumps(metrics, indent=2, allow_nan=False) + "\n"


def write_metrics(path: str | os.PathLike, metrics: dict) -> None:
    """Write ``metrics`` as pretty JSON; raises ValueError if a NaN or infinity slipped in."""
    Path(path).write_text(metrics_text(metrics), encoding="utf-8")
