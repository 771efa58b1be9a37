"""Many ticks of the whole platoon in one compiled loop: the in-process simulation's fast path.

``run_chunk`` runs ticks k0 .. k0 + m - 1 of model/tick.py's ``step`` (the same order of
operations, the same compiled functions) without returning to Python between ticks:

    1. the VNF layer in the scenario's information pattern (law.chain_layers, law.stale_layers
       on the messages the followers' links hold, from a ring of the last VNF messages);
    2. the wind at the tick (model/wind.py's ``wind_rows``) and every airframe's measurement, the
       ideal accelerometer of (19) (model/dynamics.py's ``accelerations``);
    3. the local layer (21)-(27) of every UAV (law.local_layers), its command applied unchanged;
    4. the outputs (h (5), e, the body and air-relative velocities, the thrust and the commands)
       written into preallocated arrays, from which tools/simulation.py computes the per-tick
       statistics (the numpy code of the per-tick path, so that both give the same bits), and
       whether the state is finite;
    5. the explicit-Euler steps of the VNFs (law.step), the leader's reference speed, the
       airframes (model/dynamics.py's ``euler_rows``, (19)-(20)) and the wind filters.

What it covers: links without fault rules on the leader's, state and command links; the VNF
links ideal or with any seeded fault schedule (the source tick each follower holds at every
tick, ``held``, computed by model/links.py in Python beforehand: the faults do not depend on the
state); both information patterns, link delays, the predictor, safe flight, wind and
turbulence (its seeded noise drawn in Python per chunk). Saturated commands (scenario
``[limits]``), faulty leader/state/command links and a live driver's per-tick hooks take the
per-tick path (model/tick.step). tools/simulation.py decides.

The state arrays are updated in place; the loop stops early, after the statistics of the tick,
at the first tick whose state is not finite (``stop``), as the per-tick path does.
"""

from __future__ import annotations

import math

import numpy as np
from platoon.model import law
from platoon.model.dynamics import accelerations, euler_rows
from platoon.model.wind import wind_next, wind_rows

N_STATS = 2
"""Columns of the per-tick statistics the loop computes: a sum of the state that is finite iff
every term is, and finite (1.0 or 0.0). The others (tools/simulation.py) come from its outputs."""


@law._jit
def _sum(a: np.ndarray) -> float:
    acc = 0.0
    for x in a.ravel():
        acc += x
    return acc


@law._jit
def run_chunk(
    k0: int,
    m: int,
    last_tick: int,
    stop: bool,
    state: tuple,
    ring: tuple,
    inputs: tuple,
    consts: tuple,
    outputs: tuple,
    rec: tuple,
    scratch: tuple,
) -> int:
    """Ticks k0 .. k0 + m - 1 (tick ``last_tick`` measured, not stepped). Returns the number of
    ticks done (fewer than m if ``stop`` and a state turned non-finite).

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
    outputs  (stats (m, N_STATS), h (m, n - 1, 3), e (m, n, 3), v_air (m, n, 3), f_t (m, n),
             omega_B (m, n, 3)) per tick
    rec      (every, r0, tick, vnf_p, vnf_R, vnf_s, vnf_s_dot, vnf_w, vnf_u_LI, vnf_theta, uav_p,
             uav_R, uav_p_dot, uav_f_t, f_t_dot, omega_B, h, e, v_air, v_body): the recorded
             rows (every ``every``-th tick; row k // every - r0); every = 0: none
    scratch  (V_w, V_w_dot, Acc, QP, QR, QS, QS_dot, QW, QW_dot, QS_ddot, ages, safe, V_body)
    """
    P, R, S, S_dot, W, U_LI, Theta, s_ref, Pb, Rb, Pb_dot, F_t, X = state
    RP, RR, RS, RS_dot, RW, RU, RT, RL = ring
    U, U_dot, noise, held = inputs
    offsets, G, L, PH, WM, turbulent, lag, staleness, predictor, stale_jerk, dt = consts
    WA, WB, WC, WAd, WBd, v_const = WM
    stats, out_h, out_e, out_v_air, out_f_t, out_omega = outputs
    every, r0 = rec[0], rec[1]
    V_w, V_w_dot, Acc, QP, QR, QS, QS_dot, QW, QW_dot, QS_ddot, ages, safe, V_body = scratch
    n = len(S)
    H = len(RP)
    for j in range(m):
        k = k0 + j
        # 1. the VNF layer (model/tick.py's vnf_layer)
        if n == 1 or lag == 0 or k == 0:
            layer = law.chain_layers(P, R, S, S_dot, W, U_LI, Theta, s_ref[0], U[j], U_dot[j],
                                     offsets, G)  # fmt: skip
        else:
            for i in range(n - 1):
                t = held[j, i]
                slot = t % H
                QP[i] = RP[slot, i]
                QR[i] = RR[slot, i]
                QS[i] = RS[slot, i]
                QS_dot[i] = RS_dot[slot, i]
                QW[i] = RW[slot, i]
                QW_dot[i] = RL[slot, i, 0:3]
                QS_ddot[i] = RL[slot, i, 3]
                ages[i] = k - t
                safe[i] = ages[i] > staleness
            layer = law.stale_layers(
                P, R, S, S_dot, W, U_LI, Theta, s_ref[0], U[j], U_dot[j],
                QP, QR, QS, QS_dot, QW, QW_dot, QS_ddot, ages, safe, predictor, stale_jerk, dt,
                offsets, G,
            )  # fmt: skip
        if H > 0:  # this tick's message, for the followers of later ticks
            slot = k % H
            RP[slot] = P
            RR[slot] = R
            RS[slot] = S
            RS_dot[slot] = S_dot
            RW[slot] = W
            RU[slot] = U_LI
            RT[slot] = Theta
            RL[slot] = layer
        # 2. the wind and the measurement: p_B_ddot of (19) at the tick's state
        if turbulent:
            wind_rows(X, noise[j], WA, WB, WC, v_const, V_w, V_w_dot)
        else:
            for i in range(n):
                V_w[i] = v_const
                V_w_dot[i] = 0.0
        accelerations(Rb, Pb_dot, F_t, V_w, PH, Acc)  # (19)
        # 3. the local layer (21)-(27)
        u_B = law.local_layers(P, R, W, layer, Pb, Rb, Pb_dot, Acc, V_w, V_w_dot, L)
        # 4. outputs and statistics
        h = law.formation_errors(P, R, offsets)  # (5)
        out_h[j] = h
        E = out_e[j]
        v_air = out_v_air[j]
        for i in range(n):
            for c in range(3):
                E[i, c] = Pb[i, c] - P[i, c]
                V_body[i, c] = (
                    Pb_dot[i, 0] * Rb[i, 0, c] + Pb_dot[i, 1] * Rb[i, 1, c]
                    + Pb_dot[i, 2] * Rb[i, 2, c]
                )  # fmt: skip
                v_air[i, c] = (
                    (Pb_dot[i, 0] - V_w[i, 0]) * Rb[i, 0, c]
                    + (Pb_dot[i, 1] - V_w[i, 1]) * Rb[i, 1, c]
                    + (Pb_dot[i, 2] - V_w[i, 2]) * Rb[i, 2, c]
                )
            out_f_t[j, i] = F_t[i]
            out_omega[j, i] = u_B[i, 1:]
        row = stats[j]
        total = (
            _sum(P) + _sum(R) + _sum(Pb) + _sum(Rb) + _sum(Pb_dot)
            + _sum(u_B[:, 1:]) + _sum(u_B[:, 0])
        )  # fmt: skip
        row[0] = total
        finite = math.isfinite(total)
        row[1] = 1.0 if finite else 0.0
        if every > 0 and k % every == 0:
            r = k // every - r0
            rec[2][r] = k
            rec[3][r] = P
            rec[4][r] = R
            rec[5][r] = S
            rec[6][r] = S_dot
            rec[7][r] = W
            rec[8][r] = U_LI
            rec[9][r] = Theta
            rec[10][r] = Pb
            rec[11][r] = Rb
            rec[12][r] = Pb_dot
            rec[13][r] = F_t
            rec[14][r] = u_B[:, 0]
            rec[15][r] = u_B[:, 1:]
            rec[16][r] = h
            rec[17][r] = E
            rec[18][r] = v_air
            rec[19][r] = V_body
        if stop and not finite:
            return j + 1
        if k >= last_tick:  # the last tick is measured, not stepped
            continue
        # 5. the Euler steps
        law.step_rows(P, R, S, S_dot, W, U_LI, Theta, layer, dt)
        s_ref[0] = s_ref[0] + dt * layer[0, 15]
        euler_rows(Pb, Rb, Pb_dot, F_t, u_B[:, 0], u_B[:, 1:], Acc, dt)  # (19)-(20)
        if turbulent:
            wind_next(X, noise[j], WAd, WBd)
    return m
