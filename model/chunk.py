"""Many ticks of the whole platoon in one compiled loop: the in-process simulation's fast path.

``run_chain_chunk`` (the chain pattern without link delay) and ``run_stale_chunk`` (a
stale-tolerant pattern: previous-tick, link delays, faulty VNF links) run ticks k0 .. k0 + m - 1
of model/tick.py's ``step`` (the same order of operations, the same compiled functions) without
returning to Python between ticks; a scenario compiles only the one it needs:

    1. the VNF layer in the scenario's information pattern (law.chain_layers, law.stale_layers
       on the messages the followers' links hold, from a ring of the last VNF messages);
    2. the wind at the tick (model/wind.py's ``wind_rows``) and every airframe's measurement, the
       ideal accelerometer of (19) (model/dynamics.py's ``accelerations``);
    3. the local layer (21)-(27) of every UAV (law.local_layers), its command applied unchanged;
    4. the outputs (h (5), e, the body and air-relative velocities, the thrust and the commands)
       of every UAV into the tick's statistics row and the envelope tally (model/tick_stats.py,
       the functions the per-tick path runs on its rows), whether the state is finite, and on
       a recorded tick into the recorded rows;
    5. the explicit-Euler steps of the VNFs (law.step_rows), the leader's reference speed, the
       airframes (model/dynamics.py's ``euler_rows``, (19)-(20)) and the wind filters.

What it covers: links without fault rules on the leader's, state and command links; the VNF
links ideal or with any seeded fault schedule (the source tick each follower holds at every
tick, ``held``, computed by model/links.py in Python beforehand: the faults do not depend on the
state); both information patterns, link delays, the predictor, safe flight, wind and
turbulence (its seeded noise drawn in Python per chunk). Saturated commands (scenario
``[limits]``), faulty leader/state/command links and a live driver's per-tick hooks take the
per-tick path (model/tick.step). tools/simulation.py decides.

The state arrays are updated in place; the loop stops early, after the statistics of the tick,
at the first tick whose state is not finite (``stop``), as the per-tick path does. Copies
between arrays are element loops (a whole-row assignment compiles numba's shape-error
messages, seconds of a first run).
"""

from __future__ import annotations

import math

from platoon.model import law
from platoon.model.dynamics import accelerations, euler_rows
from platoon.model.tick_stats import STATS, add_follower, add_uav, finish_tick, start_tick
from platoon.model.wind import wind_next, wind_rows

N_STATS = 2 + len(STATS)
"""Columns of the per-tick row the loop writes: a sum of the state that is finite iff every term
is, finite (1.0 or 0.0), then model/tick_stats.py's STATS."""

# The arguments of run_chain_chunk and run_stale_chunk:
ARGUMENTS = """
    k0, m    the chunk's ticks k0 .. k0 + m - 1; tick ``last_tick`` is measured, not stepped;
             ``stop``: end the chunk after the first tick whose state is not finite
    state    (P, R, S, S_dot, W, U_LI, Theta, s_ref, Pb, Rb, Pb_dot, F_t, X): the VNFs (rows of
             model.states.VnfState), the leader's reference speed (1,), the airframes
             (AirframeState) and the wind filters (n, 5), at tick k0, updated in place
    ring     (RP, RR, RS, RS_dot, RW, RU, RT, RL): the VNF messages of the last len(RP) ticks,
             tick t in slot t % len(RP): the state rows and the VNF layer's output rows (rates)
    inputs   (U, U_dot, noise, held): per tick j of the chunk the operator command u_user and its
             rate (m, 3), the wind's held noise (m, n, 3) and the source tick each follower's
             VNF link holds (m, n - 1)
    consts   (offsets, G, L, PH, WM, turbulent, lag, staleness, predictor, stale_jerk, dt):
             l_j, the law's records (model/law.py), the airframe and true aerodynamics
             (model/dynamics.py's Physics), the wind's matrices (A, B, C, Ad, Bd, v_const), ...
    outputs  (stats (m, N_STATS), env, from_tick, bounds): the per-tick rows, the envelope tally
             (model/tick_stats.py) updated in place, its first tick of ``after``, its limits
    rec      (every, r0, tick, vnf_p, vnf_R, vnf_s, vnf_s_dot, vnf_w, vnf_u_LI, vnf_theta, uav_p,
             uav_R, uav_p_dot, uav_f_t, f_t_dot, omega_B, h, e, v_air, v_body): the recorded
             rows (every ``every``-th tick; row k // every - r0); every = 0: none
    scratch  (V_w, V_w_dot, Acc, QP, QR, QS, QS_dot, QW, QW_dot, QS_ddot, ages, safe, acc,
             sums): model/tick_stats.py's (2, n) per-UAV squares
Returns the number of ticks done (fewer than m if ``stop`` and a state turned non-finite)."""


@law._jit
def _copy_rows(dst, r, src):
    """dst[r] = src for (n, c) rows, element by element."""
    for i in range(src.shape[0]):
        for c in range(src.shape[1]):
            dst[r, i, c] = src[i, c]


@law._jit
def _copy_frames(dst, r, src):
    """dst[r] = src for (n, 3, 3) attitudes."""
    for i in range(src.shape[0]):
        for a in range(3):
            for b in range(3):
                dst[r, i, a, b] = src[i, a, b]


@law._jit
def _copy_values(dst, r, src):
    """dst[r] = src for (n,) values."""
    for i in range(src.shape[0]):
        dst[r, i] = src[i]


@law._jit
def _measure_and_control(j, k, layer, state, inputs, consts, outputs, rec, scratch):
    """Steps 2-4 of tick k (the j-th of the chunk) with the VNF layer's rows ``layer``. Returns
    the commands u_B (n, 4) and whether the state is finite."""
    P, R, S, S_dot, W, U_LI, Theta, s_ref, Pb, Rb, Pb_dot, F_t, X = state
    noise = inputs[2]
    offsets, L, PH, WM, turbulent = consts[0], consts[2], consts[3], consts[4], consts[5]
    WA, WB, WC, WAd, WBd, v_const = WM
    stats, env, from_tick, B = outputs
    every, r0 = rec[0], rec[1]
    V_w, V_w_dot, Acc, acc, sums = scratch[0], scratch[1], scratch[2], scratch[12], scratch[13]
    n = len(S)
    # 2. the wind and the measurement: p_B_ddot of (19) at the tick's state
    if turbulent:
        wind_rows(X, noise[j], WA, WB, WC, v_const, V_w, V_w_dot)
    else:
        for i in range(n):
            for c in range(3):
                V_w[i, c] = v_const[c]
                V_w_dot[i, c] = 0.0
    accelerations(Rb, Pb_dot, F_t, V_w, PH, Acc)  # (19)
    # 3. the local layer (21)-(27)
    u_B = law.local_layers(P, R, W, layer, Pb, Rb, Pb_dot, Acc, V_w, V_w_dot, L)
    # 4. outputs, statistics, the envelope and the recorded rows
    recorded = every > 0 and k % every == 0
    r = k // every - r0 if recorded else 0
    start_tick(acc)
    for i in range(n - 1):
        h = law._formation_error(law._row(P, i), law._row(P, i + 1), R[i + 1],
                                 law._row(offsets, i))  # fmt: skip  # (5)
        add_follower(acc, sums, i, h[0], h[1], h[2])
        if recorded:
            for c in range(3):
                rec[16][r, i, c] = h[c]
    total = 0.0
    for i in range(n):
        e = (Pb[i, 0] - P[i, 0], Pb[i, 1] - P[i, 1], Pb[i, 2] - P[i, 2])
        R_B = Rb[i]
        v_body = law._RTx(R_B, law._row(Pb_dot, i))  # R_B^T p_B_dot
        v_air = law._RTx(R_B, law._sub(law._row(Pb_dot, i), law._row(V_w, i)))
        for c in range(3):
            total += P[i, c] + Pb[i, c] + Pb_dot[i, c] + u_B[i, c + 1]
            for d in range(3):
                total += R[i, c, d] + Rb[i, c, d]
        total += u_B[i, 0]
        add_uav(acc, sums, env, k, i, e[0], e[1], e[2], v_air[0], v_air[1], v_air[2], F_t[i],
                u_B[i, 1], u_B[i, 2], u_B[i, 3], from_tick, B)  # fmt: skip
        if recorded:
            for c in range(3):
                rec[17][r, i, c] = e[c]
                rec[18][r, i, c] = v_air[c]
                rec[19][r, i, c] = v_body[c]
                rec[15][r, i, c] = u_B[i, c + 1]
            rec[14][r, i] = u_B[i, 0]
    row = stats[j]
    finish_tick(acc, sums, n, row[2:])
    row[0] = total
    finite = math.isfinite(total)
    row[1] = 1.0 if finite else 0.0
    if recorded:
        rec[2][r] = k
        _copy_rows(rec[3], r, P)
        _copy_frames(rec[4], r, R)
        _copy_values(rec[5], r, S)
        _copy_values(rec[6], r, S_dot)
        _copy_rows(rec[7], r, W)
        _copy_values(rec[8], r, U_LI)
        _copy_values(rec[9], r, Theta)
        _copy_rows(rec[10], r, Pb)
        _copy_frames(rec[11], r, Rb)
        _copy_rows(rec[12], r, Pb_dot)
        _copy_values(rec[13], r, F_t)
    return u_B, finite


@law._jit
def _euler(j, layer, u_B, state, inputs, consts, scratch):
    """Step 5: the Euler steps of the VNFs, the leader's reference speed, the airframes (19)-(20)
    and the wind filters."""
    P, R, S, S_dot, W, U_LI, Theta, s_ref, Pb, Rb, Pb_dot, F_t, X = state
    WM, turbulent, dt = consts[4], consts[5], consts[10]
    law.step_rows(P, R, S, S_dot, W, U_LI, Theta, layer, dt)
    s_ref[0] = s_ref[0] + dt * layer[0, 15]
    euler_rows(Pb, Rb, Pb_dot, F_t, u_B[:, 0], u_B[:, 1:], scratch[2], dt)  # (19)-(20)
    if turbulent:
        wind_next(X, inputs[2][j], WM[3], WM[4])


@law._jit
def run_chain_chunk(k0, m, last_tick, stop, state, ring, inputs, consts, outputs, rec, scratch):
    """The chunk in the chain pattern without link delay (no ring of messages)."""
    P, R, S, S_dot, W, U_LI, Theta, s_ref = state[:8]
    U, U_dot = inputs[0], inputs[1]
    offsets, G = consts[0], consts[1]
    for j in range(m):
        k = k0 + j
        layer = law.chain_layers(P, R, S, S_dot, W, U_LI, Theta, s_ref[0], U[j], U_dot[j],
                                 offsets, G)  # fmt: skip
        u_B, finite = _measure_and_control(j, k, layer, state, inputs, consts, outputs, rec,
                                           scratch)  # fmt: skip
        if stop and not finite:
            return j + 1
        if k < last_tick:  # the last tick is measured, not stepped
            _euler(j, layer, u_B, state, inputs, consts, scratch)
    return m


@law._jit
def _put_message(ring, k, state, layer):
    """Tick k's VNF message (the state rows and the layer's rows) into its slot of the ring."""
    RP, RR, RS, RS_dot, RW, RU, RT, RL = ring
    P, R, S, S_dot, W, U_LI, Theta = state[:7]
    slot = k % len(RP)
    _copy_rows(RP, slot, P)
    _copy_frames(RR, slot, R)
    _copy_values(RS, slot, S)
    _copy_values(RS_dot, slot, S_dot)
    _copy_rows(RW, slot, W)
    _copy_values(RU, slot, U_LI)
    _copy_values(RT, slot, Theta)
    _copy_rows(RL, slot, layer)


@law._jit
def _held_messages(j, k, ring, held, staleness, scratch):
    """Row i of the predecessor messages the followers hold at tick k (the message of tick
    held[j, i], sender i) into the scratch rows QP .. QS_ddot, their ages and safe flight."""
    RP, RR, RS, RS_dot, RW, RU, RT, RL = ring
    QP, QR, QS, QS_dot, QW, QW_dot, QS_ddot, ages, safe = scratch[3:12]
    H = len(RP)
    for i in range(len(QS)):
        t = held[j, i]
        slot = t % H
        for c in range(3):
            QP[i, c] = RP[slot, i, c]
            QW[i, c] = RW[slot, i, c]
            QW_dot[i, c] = RL[slot, i, c]
            for d in range(3):
                QR[i, c, d] = RR[slot, i, c, d]
        QS[i] = RS[slot, i]
        QS_dot[i] = RS_dot[slot, i]
        QS_ddot[i] = RL[slot, i, 3]
        ages[i] = k - t
        safe[i] = ages[i] > staleness


@law._jit
def run_stale_chunk(k0, m, last_tick, stop, state, ring, inputs, consts, outputs, rec, scratch):
    """The chunk in a stale-tolerant pattern (link delay > 0): every tick's message into the
    ring, the followers reading what their links hold."""
    P, R, S, S_dot, W, U_LI, Theta, s_ref = state[:8]
    U, U_dot, held = inputs[0], inputs[1], inputs[3]
    offsets, G, staleness = consts[0], consts[1], consts[7]
    predictor, stale_jerk, dt = consts[8], consts[9], consts[10]
    QP, QR, QS, QS_dot, QW, QW_dot, QS_ddot, ages, safe = scratch[3:12]
    n = len(S)
    for j in range(m):
        k = k0 + j
        # 1. the VNF layer (model/tick.py's vnf_layer)
        if n == 1 or k == 0:
            layer = law.chain_layers(P, R, S, S_dot, W, U_LI, Theta, s_ref[0], U[j], U_dot[j],
                                     offsets, G)  # fmt: skip
        else:
            _held_messages(j, k, ring, held, staleness, scratch)
            layer = law.stale_layers(
                P, R, S, S_dot, W, U_LI, Theta, s_ref[0], U[j], U_dot[j],
                QP, QR, QS, QS_dot, QW, QW_dot, QS_ddot, ages, safe, predictor, stale_jerk, dt,
                offsets, G,
            )  # fmt: skip
        _put_message(ring, k, state, layer)  # for the followers of later ticks
        u_B, finite = _measure_and_control(j, k, layer, state, inputs, consts, outputs, rec,
                                           scratch)  # fmt: skip
        if stop and not finite:
            return j + 1
        if k < last_tick:  # the last tick is measured, not stepped
            _euler(j, layer, u_B, state, inputs, consts, scratch)
    return m
