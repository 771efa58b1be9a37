"""The in-process simulation's per-tick statistics and flight-envelope tally, compiled: one UAV at
a time, so that model/chunk.py computes them inside its loop over the UAVs (no per-tick output
arrays, no numpy pass after each chunk) and the per-tick path (tools/simulation.py) from its
buffered rows with the same functions in the same order.

Per tick (the TickStats rows of tools/recording.py, in STATS order):
    h_max, h_ms       max |h_j,j+1| (5) and the mean of |h|^2 over the followers (0 without any)
    e_max, e_ms       max |e_j| and the mean of |e|^2, e = p_B - p_N
    v_side_max        max |v2|, v = R_B^T (p_B_dot - v_w) the air-relative velocity in {B}
    thrust_min, _max  min and max f_t
    alpha_max         max |alpha| = asin(min(1, sqrt(max v3^2 / |v|^2)))
    body_rate_max     max |omega_B| of the commands
A maximum or minimum is NaN if any term is (numpy's max and min), so a blown-up state shows.

The envelope tally is model/envelope.py's ``tally_update`` (CHECKS, EXCESS_TOLERANCE, the first
and the worst violation, over the run and from ``from_tick`` on) on one UAV-tick at a time, in
tick then UAV order, so its first and worst are numpy's argmax over the (T, N) chunk; it is held
in an array ``env`` (2, len(CHECKS), len(ENV_FIELDS)): [run | after, check, field].
tests/test_kernel.py checks both against the numpy forms.
"""

from __future__ import annotations

import math
from dataclasses import asdict
from typing import NamedTuple

import numpy as np
from platoon.model.envelope import (
    CHECKS,
    EXCESS_TOLERANCE,
    NO_VIOLATION,
    CheckTally,
    EnvelopeLimits,
    EnvelopeTally,
)
from platoon.model.law import _jit

STATS = ("h_max", "h_ms", "e_max", "e_ms", "v_side_max", "thrust_min", "thrust_max",
         "alpha_max", "body_rate_max")  # fmt: skip
"""The columns of a tick's statistics row (TickStats fields; the module docstring)."""

ENV_FIELDS = ("count", "first_tick", "first_uav", "first_value", "worst_tick", "worst_uav",
              "worst_value", "worst_excess")  # fmt: skip
"""The fields of model.envelope.CheckTally, the last axis of ``env``."""

_ACC = 10  # a tick's running sums and extremes (``start_tick``)
_DEG = 180.0 / math.pi  # numpy's degrees: x * (180 / pi)


class Bounds(NamedTuple):
    """model.envelope.EnvelopeLimits as numba reads it (fields by name)."""

    alpha_min_deg: float
    alpha_max_deg: float
    stall_airspeed: float
    beta_max_deg: float
    thrust_min: float
    thrust_max: float
    body_rate_max: float


def bounds(limits: EnvelopeLimits) -> Bounds:
    return Bounds(**asdict(limits))


def env_array(tally: EnvelopeTally) -> np.ndarray:
    """The tally as the compiled functions hold it (module docstring)."""
    parts = (tally.run, tally.after)
    return np.array([[[getattr(t, f) for f in ENV_FIELDS] for t in p] for p in parts], dtype=float)


def env_tally(env: np.ndarray, from_tick: int) -> EnvelopeTally:
    """``env`` back as a model.envelope.EnvelopeTally."""

    def check(row: np.ndarray) -> CheckTally:
        if row[0] == 0:
            return NO_VIOLATION
        return CheckTally(
            count=int(row[0]), first_tick=int(row[1]), first_uav=int(row[2]),
            first_value=float(row[3]), worst_tick=int(row[4]), worst_uav=int(row[5]),
            worst_value=float(row[6]), worst_excess=float(row[7]),
        )  # fmt: skip

    run, after = (tuple(check(env[p, c]) for c in range(len(CHECKS))) for p in (0, 1))
    return EnvelopeTally(from_tick=from_tick, run=run, after=after)


@_jit
def _max(m, x):
    """numpy's max of two: NaN if either is."""
    return x if (x > m or x != x) else m


@_jit
def _min(m, x):
    """numpy's min of two: NaN if either is."""
    return x if (x < m or x != x) else m


@_jit
def _sq(x0, x1, x2):
    """|x|^2 as numpy's einsum("...i,...i") sums it: (x0^2 + x2^2) + x1^2 (the same bits as the
    distributed recorder's statistics, tools/recorder.py)."""
    return (x0 * x0 + x2 * x2) + x1 * x1


@_jit
def _block_sum(a, lo, n):
    """numpy's pairwise summation of at most 128 values: eight running sums."""
    if n < 8:
        res = -0.0
        for i in range(n):
            res += a[lo + i]
        return res
    r0, r1, r2, r3 = a[lo], a[lo + 1], a[lo + 2], a[lo + 3]
    r4, r5, r6, r7 = a[lo + 4], a[lo + 5], a[lo + 6], a[lo + 7]
    i = 8
    while i < n - n % 8:
        r0 += a[lo + i]
        r1 += a[lo + i + 1]
        r2 += a[lo + i + 2]
        r3 += a[lo + i + 3]
        r4 += a[lo + i + 4]
        r5 += a[lo + i + 5]
        r6 += a[lo + i + 6]
        r7 += a[lo + i + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        res += a[lo + i]
        i += 1
    return res


@_jit
def pairwise_sum(a, n):
    """a[0] + ... + a[n - 1] as numpy sums a contiguous row: blocks of at most 128 values
    (``_block_sum``), above that the sum of two halves, the first a multiple of 8 long. The
    halving runs on an explicit stack (numba's cache cannot load a recursive function)."""
    if n <= 128:
        return _block_sum(a, 0, n)
    los, ns, combine = np.empty(64, np.int64), np.empty(64, np.int64), np.empty(64, np.bool_)
    values = np.empty(64)
    top, nv = 1, 0
    los[0], ns[0], combine[0] = 0, n, False
    while top > 0:
        top -= 1
        lo, c = los[top], ns[top]
        if combine[top]:  # both halves summed: left then right on the stack of values
            nv -= 1
            values[nv - 1] = values[nv - 1] + values[nv]
        elif c <= 128:
            values[nv] = _block_sum(a, lo, c)
            nv += 1
        else:
            n2 = c // 2
            n2 -= n2 % 8
            los[top], ns[top], combine[top] = lo, c, True
            los[top + 1], ns[top + 1], combine[top + 1] = lo + n2, c - n2, False
            los[top + 2], ns[top + 2], combine[top + 2] = lo, n2, False
            top += 3
    return values[0]


@_jit
def start_tick(acc):
    """Running extremes of a tick (``acc``, _ACC): |h|^2 max (1), |e|^2 max (3), |v2| max,
    f_t min and max, v3^2 / |v|^2 max, |omega_B|^2 max (the sums of squares go in ``sums``)."""
    for c in range(_ACC):
        acc[c] = 0.0
    for c in (1, 3, 4, 6, 7, 8):
        acc[c] = -math.inf
    acc[5] = math.inf


@_jit
def add_follower(acc, sums, i, h0, h1, h2):
    """Follower i's formation error h (5) into the tick's ``acc`` and ``sums`` (2, N)."""
    sq = _sq(h0, h1, h2)
    sums[0, i] = sq
    acc[1] = _max(acc[1], sq)


@_jit
def add_uav(acc, sums, env, k, i, e0, e1, e2, v0, v1, v2, f_t, w0, w1, w2, from_tick, B):
    """UAV i at tick k into the tick's ``acc`` and ``sums`` (2, N) and the envelope tally
    ``env`` (its tracking error e, its air-relative velocity v in {B}, its thrust and its
    body-rate command), B the envelope's Bounds."""
    e_sq = _sq(e0, e1, e2)
    air_sq = _sq(v0, v1, v2)
    rate_sq = _sq(w0, w1, w2)
    sums[1, i] = e_sq
    acc[3] = _max(acc[3], e_sq)
    acc[4] = _max(acc[4], abs(v1))
    acc[5] = _min(acc[5], f_t)
    acc[6] = _max(acc[6], f_t)
    acc[7] = _max(acc[7], v2 * v2 / air_sq)
    acc[8] = _max(acc[8], rate_sq)
    # model/envelope.py's quantities and excesses (NaN: no violation)
    speed = math.sqrt(v0 * v0 + v1 * v1 + v2 * v2)  # numpy's norm: in order
    alpha = math.asin(min(max(v2 / speed, -1.0), 1.0)) * _DEG
    beta = math.asin(min(max(v1 / speed, -1.0), 1.0)) * _DEG
    rate = math.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
    late = k >= from_tick
    for check in range(5):
        if check == 0:
            value, over = speed, B.stall_airspeed - speed
        elif check == 1:
            value, over = alpha, max(alpha - B.alpha_max_deg, B.alpha_min_deg - alpha)
        elif check == 2:
            value, over = beta, abs(beta) - B.beta_max_deg
        elif check == 3:
            value, over = f_t, max(f_t - B.thrust_max, B.thrust_min - f_t)
        else:
            value, over = rate, rate - B.body_rate_max
        if not over > EXCESS_TOLERANCE:
            continue
        for part in range(2 if late else 1):  # the run, and the ticks from from_tick on
            env[part, check, 0] += 1.0
            if env[part, check, 0] == 1.0:  # the first violation
                env[part, check, 1] = k
                env[part, check, 2] = i + 1
                env[part, check, 3] = value
            if over > env[part, check, 7]:  # the worst: the first of equal ones, as argmax
                env[part, check, 4] = k
                env[part, check, 5] = i + 1
                env[part, check, 6] = value
                env[part, check, 7] = over


@_jit
def finish_tick(acc, sums, n, row):
    """The tick's statistics row (STATS) of n UAVs from its ``acc`` and ``sums``."""
    q = n - 1
    row[0] = math.sqrt(acc[1]) if q > 0 else 0.0
    row[1] = pairwise_sum(sums[0], q) / q if q > 0 else 0.0  # numpy's mean
    row[2] = math.sqrt(acc[3])
    row[3] = pairwise_sum(sums[1], n) / n
    row[4] = acc[4]
    row[5] = acc[5]
    row[6] = acc[6]
    row[7] = math.asin(_min(1.0, math.sqrt(acc[7])))
    row[8] = math.sqrt(acc[8])


@_jit
def stats_rows(tick0, h, e, v_air, f_t, omega, from_tick, B, env, rows):
    """Ticks tick0 .. tick0 + m - 1 from their (m, N - 1, 3) h, (m, N, 3) e, air-relative
    velocities, (m, N) thrusts and (m, N, 3) body-rate commands: the statistics rows into
    ``rows`` (m, len(STATS)) and the envelope into ``env`` (the per-tick path's pass)."""
    acc = np.empty(_ACC)
    m, n = f_t.shape
    sums = np.empty((2, n))
    for j in range(m):
        start_tick(acc)
        for i in range(n - 1):
            add_follower(acc, sums, i, h[j, i, 0], h[j, i, 1], h[j, i, 2])
        for i in range(n):
            add_uav(acc, sums, env, tick0 + j, i, e[j, i, 0], e[j, i, 1], e[j, i, 2],
                    v_air[j, i, 0], v_air[j, i, 1], v_air[j, i, 2], f_t[j, i], omega[j, i, 0],
                    omega[j, i, 1], omega[j, i, 2], from_tick, B)  # fmt: skip
        finish_tick(acc, sums, n, rows[j])
