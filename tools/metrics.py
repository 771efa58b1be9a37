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

import numpy as np
from platoon.tools.recording import TickStats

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


def metrics_text(metrics: dict) -> str:
    """``metrics`` as pretty JSON; raises ValueError if a NaN or infinity slipped in."""
    return json.dumps(metrics, indent=2, allow_nan=False) + "\n"


def write_metrics(path: str | os.PathLike, metrics: dict) -> None:
    """Write ``metrics`` as pretty JSON; raises ValueError if a NaN or infinity slipped in."""
    text = metrics_text(metrics)
    with open(path, "w", encoding="utf-8") as f:
        f.write(text)
