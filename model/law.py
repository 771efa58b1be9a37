"""The control law of Lee & Lee, compiled: the VNF layer (Sec. II), the forefront VNF (Sec. IV),
safe flight, the local layer (Sec. III) and the Euler step of a VNF, as numba functions of one
UAV's rows, and the loops over a string of UAVs that the in-process simulation runs.

This is the only implementation: an agent calls the one-UAV entry points (agent/core.py), the
simulation calls the loops (model/tick.py), so both run the same arithmetic. With
NUMBA_DISABLE_JIT=1 every function runs as plain Python on numpy scalars, the same formulas in
the same order (to debug with pdb or print). tests/reference_law.py is an independent numpy
transcription of the paper's equations, itself checked by finite differences and the Lyapunov
identity; tests/test_kernel.py compares every entry point here with it at random gains.

Symbols (NED inertial frame {O}, e3 down; model/states.py):
    h       formation error h_j,j+1 = p_Nj - p_Nj+1 - R_Nj+1 l_j in {O} [m]            (5)
    l       l_j, the desired position of N_j seen from N_j+1, in {N_j+1}, l(1) > 0     (5)
    q       R_Nj+1^T (p_Nj_dot + k_h h), the compact form of (10) with (14) (docs/CONVENTIONS.md):
            v_ref = e1 (l . q) / l1,  w_ref = (e1 x q) / l1 + (l / l1) u_LI
    s_ref   e1^T v_ref, the reference forward speed [m/s]
    w_bar   w_ref - (l / l1) u_LI, the part of w_ref independent of the roll input
    a_g     w_bar x v_ref - g R^T e3, the "sum of accelerations" of the roll law [m/s^2]
    phi     bank-angle error atan2(a_g(2), -a_g(3)) [rad]
    e       p_B - p_N, position tracking error in {O} [m]
    nu_a    a_des - p_B_ddot, the acceleration error (measured, docs/CONVENTIONS.md)
    v, f    relative wind and measured body force in {B}; J = d f_v / d v (estimates)

Errata (docs/ERRATA.md), implemented corrected: E1 h_dot = -k_h h (the compact q form of (10)),
E2 the + sign of (18), E3 k_s in (26), E4 the Jacobian in (24), E5 (11).

The follower update has two stages because in the zero-delay ("chain") pattern the
predecessor's jerk, which needs its own s_ddot, enters only the speed law (18):
    stage A ``twist_rate``: h, the reference twist and its derivative, (16), (11)-(12)
    stage B ``speed_rate``: s_ddot (18) on the predecessor's jerk; s_ddot_j enters it
        affinely, s_ddot_j+1 = c + b s_ddot_j with b from ``chain_coefficient``.

Gains arrive as named records (``VnfLaw``, ``LocalLaw``: numba reads NamedTuple fields by name).
A VNF layer's output is one array of OUT_SIZE:
    w_dot (3) s_ddot u_LI_dot theta_dot p_dot (3) p_ddot (3) p_dddot (3) s_ref_dot (head)
The compiled code is cached on disk (numba ``cache=True``, next to this file or in
NUMBA_CACHE_DIR): a machine compiles it once.
"""

from __future__ import annotations

import math
from dataclasses import asdict
from typing import NamedTuple

import numba
import numpy as np
from platoon.model.airframe import AeroCoefficients, Airframe
from platoon.model.gains import LocalGains, OperatorScale, VnfGains

OUT_SIZE = 16  # a VNF layer's output (module docstring)
K_LEVEL = 0.5  # [1/s] safe flight's flight-path levelling rate

# Absolute singular-value floor of the pseudo-inverses of (27) (docs/CONVENTIONS.md): values below
# max(PINV_RTOL * s_max, PINV_ATOL) count as zero. A purely relative cutoff inverts the round-off
# of G3 P2 when rank([G1; G2]) = 4 and the roll rate explodes.
PINV_RTOL = 1e-9
PINV_ATOL = 1e-9
# G1 counts as well conditioned when lambda_min(M) >= RANK3_MIN * tr(M) with M = G1 G1^T, which
# bounds its condition number by 1/sqrt(RANK3_MIN) = 1000, so the normal equations lose at most
# ~1e-10 relative accuracy. lambda_min is bounded below without an eigen-solver by det(M) / e2(M),
# e2 = (tr(M)^2 - |M|_F^2) / 2 >= lambda_max lambda_mid. (In the paper scenario cond(G1) ~ 150.)
RANK3_MIN = 1e-6

# the even Taylor series of A = sin t / t and B = (1 - cos t) / t^2 in t^2, as model/so3.py
_SERIES = np.array(
    [[(-1) ** k / math.factorial(2 * k + 1), (-1) ** k / math.factorial(2 * k + 2)]
     for k in range(6)]
)  # fmt: skip


class VnfLaw(NamedTuple):
    """What the VNF layer reads: its gains (model.gains.VnfGains), g, the operator scales."""

    b_w: float
    k_w: float
    b_theta: float
    k_theta: float
    k_h: float
    gamma1: float
    k1: float
    gamma2: float
    k2: float
    g: float  # [m/s^2]
    eta1: float
    eta2: float
    eta3: float


class LocalLaw(NamedTuple):
    """What the local layer reads: its gains, the airframe, the *estimated* coefficients."""

    b_a: float
    k_a: float
    eps: float
    gamma: float
    k: float
    k_r: float
    k_s: float
    mass: float  # [kg]
    g: float  # [m/s^2]
    rho: float  # [kg/m^3]
    wing_area: float  # [m^2]
    C0_Z: float
    Ca_Z: float
    Cb_Y: float
    C0_X: float
    CA_X: float


def vnf_law(gains: VnfGains, g: float, scale: OperatorScale) -> VnfLaw:
    return VnfLaw(g=g, **asdict(gains), **asdict(scale))


def local_law(gains: LocalGains, airframe: Airframe, aero: AeroCoefficients) -> LocalLaw:
    af = airframe
    return LocalLaw(
        **asdict(gains), mass=af.mass, g=af.g, rho=af.rho, wing_area=af.wing_area, **asdict(aero)
    )


def _jit(f):
    # error_model="numpy": a division by zero gives inf / nan as numpy does, never an exception
    return numba.njit(cache=True, nogil=True, error_model="numpy")(f)


# ---------------------------------------------------------------------------------------------
# 3-vectors and small matrices (plain loops: no BLAS call for a 3 x 3)


@_jit
def _matmul(A, B):
    n, m, p = A.shape[0], A.shape[1], B.shape[1]
    out = np.zeros((n, p))
    for i in range(n):
        for j in range(p):
            acc = 0.0
            for k in range(m):
                acc += A[i, k] * B[k, j]
            out[i, j] = acc
    return out


@_jit
def _matvec(A, x):
    out = np.zeros(A.shape[0])
    for i in range(A.shape[0]):
        acc = 0.0
        for k in range(A.shape[1]):
            acc += A[i, k] * x[k]
        out[i] = acc
    return out


@_jit
def _exp_t(phi0, phi1, phi2):
    """exp(hat(phi)) by Rodrigues' formula, with model/so3.py's series below t^2 = 0.01, as a
    9-tuple in row-major order."""
    t2 = phi0 * phi0 + phi1 * phi1 + phi2 * phi2
    if t2 < 0.01:
        A = 0.0
        B = 0.0
        power = 1.0
        for k in range(6):
            A += power * _SERIES[k, 0]
            B += power * _SERIES[k, 1]
            power *= t2
    else:
        t = math.sqrt(t2)
        A = math.sin(t) / t
        B = (1.0 - math.cos(t)) / (t * t)
    c = 1.0 - B * t2
    return (
        phi0 * phi0 * B + c, phi0 * phi1 * B + -phi2 * A, phi0 * phi2 * B + phi1 * A,
        phi1 * phi0 * B + phi2 * A, phi1 * phi1 * B + c, phi1 * phi2 * B + -phi0 * A,
        phi2 * phi0 * B + -phi1 * A, phi2 * phi1 * B + phi0 * A, phi2 * phi2 * B + c,
    )  # fmt: skip


@_jit
def exp_so3(phi):
    """exp(hat(phi)) (``_exp_t``) as a 3 x 3 array."""
    E = _exp_t(phi[0], phi[1], phi[2])
    R = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            R[i, j] = E[3 * i + j]
    return R


@_jit
def lie_euler_into(R, omega, dt):
    """R <- R exp(dt hat(omega)) in place: explicit Euler on SO(3) (docs/CONVENTIONS.md, "Euler
    on SO(3)")."""
    E = _exp_t(dt * omega[0], dt * omega[1], dt * omega[2])
    for i in range(3):
        r0, r1, r2 = R[i, 0], R[i, 1], R[i, 2]
        R[i, 0] = r0 * E[0] + r1 * E[3] + r2 * E[6]
        R[i, 1] = r0 * E[1] + r1 * E[4] + r2 * E[7]
        R[i, 2] = r0 * E[2] + r1 * E[5] + r2 * E[8]


# 3-vectors as tuples (registers, not heap arrays): every helper below indexes its arguments
# only, so an argument may be a tuple or an array row


@_jit
def _add(a, b):
    return (a[0] + b[0], a[1] + b[1], a[2] + b[2])


@_jit
def _sub(a, b):
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


@_jit
def _mul(c, a):
    """c a for a scalar c."""
    return (c * a[0], c * a[1], c * a[2])


@_jit
def _crs(a, b):
    """a x b."""
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


@_jit
def _Rx(R, x):
    """R x."""
    return (
        R[0, 0] * x[0] + R[0, 1] * x[1] + R[0, 2] * x[2],
        R[1, 0] * x[0] + R[1, 1] * x[1] + R[1, 2] * x[2],
        R[2, 0] * x[0] + R[2, 1] * x[1] + R[2, 2] * x[2],
    )


@_jit
def _RTx(R, x):
    """R^T x."""
    return (
        R[0, 0] * x[0] + R[1, 0] * x[1] + R[2, 0] * x[2],
        R[0, 1] * x[0] + R[1, 1] * x[1] + R[2, 1] * x[2],
        R[0, 2] * x[0] + R[1, 2] * x[1] + R[2, 2] * x[2],
    )


@_jit
def _row(A, i, c=0):
    """(A[i, c], A[i, c + 1], A[i, c + 2]), a row of an (n, k) array as a tuple."""
    return (A[i, c], A[i, c + 1], A[i, c + 2])


@_jit
def _array3(a):
    out = np.empty(3)
    out[0], out[1], out[2] = a[0], a[1], a[2]
    return out


# ---------------------------------------------------------------------------------------------
# The VNF layer (Sec. II) and the forefront VNF (Sec. IV)


@_jit
def _kinematics(R, s, s_dot, w):
    """p_dot = R s e1 (1)-(2); p_ddot = R (v_dot + w x v), v = s e1: R_col1 s_dot
    + s (w3 R_col2 - w2 R_col3). Tuples."""
    p_dot = (R[0, 0] * s, R[1, 0] * s, R[2, 0] * s)  # (1)-(2)
    p_ddot = (
        R[0, 0] * s_dot + s * (R[0, 1] * w[2] - R[0, 2] * w[1]),
        R[1, 0] * s_dot + s * (R[1, 1] * w[2] - R[1, 2] * w[1]),
        R[2, 0] * s_dot + s * (R[2, 1] * w[2] - R[2, 2] * w[1]),
    )
    return p_dot, p_ddot


@_jit
def velocity_and_acceleration(R, s, s_dot, w):
    """``_kinematics`` as arrays: (p_dot, p_ddot)."""
    p_dot, p_ddot = _kinematics(R, s, s_dot, w)
    return _array3(p_dot), _array3(p_ddot)


@_jit
def _jerk(R, s, s_dot, w, w_dot, s_ddot):
    """p_dddot = R (v_ddot + 2 w x v_dot + w_dot x v + w x (w x v)), v = s e1: with
    t = 2 s_dot w + s w_dot, t x e1 = (0, t3, -t2) and w x (w x e1) = w1 w - |w|^2 e1. A tuple."""
    t1 = 2.0 * s_dot * w[1] + s * w_dot[1]
    t2 = 2.0 * s_dot * w[2] + s * w_dot[2]
    sw0 = s * w[0]
    body = (
        sw0 * w[0] + (s_ddot - s * (w[0] * w[0] + w[1] * w[1] + w[2] * w[2])),
        sw0 * w[1] + t2,
        sw0 * w[2] - t1,
    )
    return _Rx(R, body)


@_jit
def jerk(R, s, s_dot, w, w_dot, s_ddot):
    """``_jerk`` as an array."""
    return _array3(_jerk(R, s, s_dot, w, w_dot, s_ddot))


@_jit
def _formation_error(pp, p, R, l):
    """h_j,j+1 = p_Nj - p_Nj+1 - R_Nj+1 l_j in {O} (5), a tuple."""
    return _sub(_sub(pp, p), _Rx(R, l))  # (5)


@_jit
def formation_error(pp, p, R, l):
    """h_j,j+1 = p_Nj - p_Nj+1 - R_Nj+1 l_j in {O} (5)."""
    return _array3(_formation_error(pp, p, R, l))  # (5)


@_jit
def roll_law(w_bar, s_ref, R, u_LI, theta, G):
    """Roll motion of a VNF (11)-(12), erratum E5: returns (u_LI_dot, theta_dot). a_g = w_bar x
    (s_ref e1) - g R^T e3 = (., s_ref w_bar3 - g R32, -s_ref w_bar2 - g R33)."""
    a2 = s_ref * w_bar[2] - G.g * R[2, 1]
    a3 = -s_ref * w_bar[1] - G.g * R[2, 2]
    phi = math.atan2(a2, -a3)
    u_LI_dot = -G.b_w * u_LI + G.k_w * theta  # (11), erratum E5
    theta_dot = -u_LI - G.b_theta * theta + G.k_theta * phi * math.tanh(math.hypot(a2, a3) / G.g)
    return u_LI_dot, theta_dot  # (12)


@_jit
def _twist(pp, pp_dot, pp_ddot, p, R, s, w, u_LI, theta, l, G):
    """Stage A (``twist_rate``) on tuples."""
    l1 = l[0]
    h = _formation_error(pp, p, R, l)  # (5)
    wl = _crs(w, l)
    h_dot = _sub(pp_dot, _Rx(R, (s + wl[0], wl[1], wl[2])))  # R (v + w x l), v = s e1
    r_dot = _add(pp_ddot, _mul(G.k_h, h_dot))
    q = _RTx(R, _add(pp_dot, _mul(G.k_h, h)))  # (10) with (14), erratum E1
    RT_r_dot = _RTx(R, r_dot)
    y = _RTx(R, h)
    q_dot = _sub(RT_r_dot, _crs(w, q))
    s_ref = (l[0] * q[0] + l[1] * q[1] + l[2] * q[2]) / l1  # (10), first row
    s_ref_dot = (l[0] * q_dot[0] + l[1] * q_dot[1] + l[2] * q_dot[2]) / l1
    w_bar = (0.0, -q[2] / l1, q[1] / l1)  # (e1 x q) / l1
    w_bar_dot = (0.0, -q_dot[2] / l1, q_dot[1] / l1)
    u_LI_dot, theta_dot = roll_law(w_bar, s_ref, R, u_LI, theta, G)  # (11)-(12)
    w_ref = _add(w_bar, _mul(u_LI / l1, l))  # (10), second row
    w_ref_dot = _add(w_bar_dot, _mul(u_LI_dot / l1, l))
    w_dot = _add(_sub(w_ref_dot, _mul(G.k1, _sub(w, w_ref))), _mul(G.gamma1, _crs(l, y)))  # (16)
    y_dot = _sub(_RTx(R, h_dot), _crs(w, y))
    return w_dot, u_LI_dot, theta_dot, q, q_dot, RT_r_dot, y, y_dot, s_ref, s_ref_dot, wl


@_jit
def twist_rate(pp, pp_dot, pp_ddot, p, R, s, w, u_LI, theta, l, G):
    """Stage A for follower (p, R, s, w, u_LI, theta) of a predecessor at pp with velocity pp_dot
    and acceleration pp_ddot: the reference twist (10) with u_C of (14) (erratum E1) and u_LI of
    (11)-(12), its exact derivative, and the angular update law (16):
        h_dot = p_j_dot - R (v + w x l),  q = R^T (p_j_dot + k_h h),
        q_dot = -w x q + R^T (p_j_ddot + k_h h_dot),
        w_dot = w_ref_dot - k1 (w - w_ref) + gamma1 l x y,  y = R^T h                (16)
    Returns (w_dot, u_LI_dot, theta_dot, q, q_dot, RT_r_dot, y, y_dot, s_ref, s_ref_dot, wl),
    the vectors as arrays (``_twist`` computes them as tuples)."""
    w_dot, u_LI_dot, theta_dot, q, q_dot, RT_r_dot, y, y_dot, s_ref, s_ref_dot, wl = _twist(
        pp, pp_dot, pp_ddot, p, R, s, w, u_LI, theta, l, G
    )
    return (_array3(w_dot), u_LI_dot, theta_dot, _array3(q), _array3(q_dot), _array3(RT_r_dot),
            _array3(y), _array3(y_dot), s_ref, s_ref_dot, _array3(wl))  # fmt: skip


@_jit
def speed_rate(pp_ddot, pp_dddot, R, s, s_dot, w, l, w_dot, q, q_dot, RT_r_dot, y, y_dot,
               s_ref, s_ref_dot, wl, G):  # fmt: skip
    """Stage B: the speed update law (18), erratum E2, on the predecessor's acceleration and jerk
    and stage A's quantities. s_ref_ddot = l . q_ddot / l1 with
        h_ddot = p_j_ddot - p_Nj+1_ddot - R (w x (w x l) + w_dot x l)
        q_ddot = -w_dot x q - w x q_dot - w x (R^T r_dot) + R^T (p_j_dddot + k_h h_ddot)"""
    _, p_f_ddot = _kinematics(R, s, s_dot, w)
    h_ddot = _sub(_sub(pp_ddot, p_f_ddot), _Rx(R, _add(_crs(w, wl), _crs(w_dot, l))))
    q_ddot = _sub(
        _sub(_RTx(R, _add(pp_dddot, _mul(G.k_h, h_ddot))), _crs(w_dot, q)),
        _crs(w, _add(q_dot, RT_r_dot)),
    )
    s_ref_ddot = (l[0] * q_ddot[0] + l[1] * q_ddot[1] + l[2] * q_ddot[2]) / l[0]
    return (
        s_ref_ddot
        - (G.k1 + G.k2) * (s_dot - s_ref_dot)
        - (G.k1 * G.k2 + G.gamma2) * (s - s_ref)
        + G.gamma1 * (y_dot[0] + G.k2 * y[0])
    )  # (18), erratum E2


@_jit
def chain_coefficient(pR, R, l):
    """b_j+1 = l^T R_Nj+1^T R_Nj e1 / l1 = d s_ddot_j+1 / d s_ddot_j (docs/CONVENTIONS.md,
    "Information patterns"): s_ddot_j enters p_j_dddot as R_Nj e1 s_ddot_j, only through q_ddot."""
    c = _RTx(R, (pR[0, 0], pR[1, 0], pR[2, 0]))
    return (l[0] * c[0] + l[1] * c[1] + l[2] * c[2]) / l[0]


@_jit
def step_into(p, R, w, s, s_dot, u_LI, theta, w_dot, s_ddot, u_LI_dot, theta_dot, dt):
    """Explicit Euler of the VNF kinematics (1) and its update laws (Sec. IV), the attitude by
    Lie-Euler R <- R exp(dt hat(w)) (docs/CONVENTIONS.md, "Euler on SO(3)"), derivatives at the
    old state: p, R and w in place. Returns the next (s, s_dot, u_LI, theta)."""
    for c in range(3):
        p[c] = p[c] + dt * (R[c, 0] * s)  # (1), v = s e1
    lie_euler_into(R, (w[0], w[1], w[2]), dt)
    for c in range(3):
        w[c] = w[c] + dt * w_dot[c]
    return s + dt * s_dot, s_dot + dt * s_ddot, u_LI + dt * u_LI_dot, theta + dt * theta_dot


@_jit
def step(p, R, s, s_dot, w, u_LI, theta, w_dot, s_ddot, u_LI_dot, theta_dot, dt):
    """``step_into`` on copies. Returns the next (p, R, s, s_dot, w, u_LI, theta)."""
    p, R, w = p.copy(), R.copy(), w.copy()
    s, s_dot, u_LI, theta = step_into(p, R, w, s, s_dot, u_LI, theta, w_dot, s_ddot, u_LI_dot,
                                      theta_dot, dt)  # fmt: skip
    return p, R, s, s_dot, w, u_LI, theta


@_jit
def step_rows(P, R, S, S_dot, W, U_LI, Theta, layer, dt):
    """One Euler step (``step_into``) of every VNF with its rates (layer rows), in place."""
    for i in range(len(S)):  # w_dot as a tuple (``local_layers``)
        S[i], S_dot[i], U_LI[i], Theta[i] = step_into(
            P[i], R[i], W[i], S[i], S_dot[i], U_LI[i], Theta[i], _row(layer, i), layer[i, 3],
            layer[i, 4], layer[i, 5], dt,
        )  # fmt: skip


@_jit
def _pack_into(out, w_dot, s_ddot, u_LI_dot, theta_dot, R, s, s_dot, w, p_dddot):
    """A VNF layer's output row (module docstring) into ``out`` (OUT_SIZE; s_ref_dot zero)."""
    p_dot, p_ddot = _kinematics(R, s, s_dot, w)
    for c in range(3):
        out[c] = w_dot[c]
        out[6 + c] = p_dot[c]
        out[9 + c] = p_ddot[c]
        out[12 + c] = p_dddot[c]
    out[3] = s_ddot
    out[4] = u_LI_dot
    out[5] = theta_dot
    out[15] = 0.0


@_jit
def _stale_follower_into(out, p, R, s, s_dot, w, u_LI, theta, qp, qR, qs, qs_dot, qw, pw_dot,
                         ps_ddot, propagated, stale_jerk, l, G):  # fmt: skip
    """``follower_layer`` of age > 0 on the predecessor's (propagated) kinematics."""
    pp_dot, pp_ddot = _kinematics(qR, qs, qs_dot, qw)
    if propagated and not stale_jerk:
        pp_dddot = _jerk(qR, qs, qs_dot, qw, (0.0, 0.0, 0.0), 0.0)
    else:
        pp_dddot = _jerk(qR, qs, qs_dot, qw, pw_dot, ps_ddot)
    w_dot, u_LI_dot, theta_dot, q, q_dot, RT_r_dot, y, y_dot, s_ref, s_ref_dot, wl = _twist(
        qp, pp_dot, pp_ddot, p, R, s, w, u_LI, theta, l, G
    )
    s_ddot = speed_rate(pp_ddot, pp_dddot, R, s, s_dot, w, l, w_dot, q, q_dot, RT_r_dot, y,
                        y_dot, s_ref, s_ref_dot, wl, G)  # fmt: skip
    p_dddot = _jerk(R, s, s_dot, w, w_dot, s_ddot)
    _pack_into(out, w_dot, s_ddot, u_LI_dot, theta_dot, R, s, s_dot, w, p_dddot)


@_jit
def chain_follower_into(out, p, R, s, s_dot, w, u_LI, theta, pp, pR, ps, ps_dot, pw, pw_dot,
                        ps_ddot, l, G):  # fmt: skip
    """``follower_layer`` of age 0 (the chain) into the output row ``out``."""
    pp_dot, pp_ddot = _kinematics(pR, ps, ps_dot, pw)
    w_dot, u_LI_dot, theta_dot, q, q_dot, RT_r_dot, y, y_dot, s_ref, s_ref_dot, wl = _twist(
        pp, pp_dot, pp_ddot, p, R, s, w, u_LI, theta, l, G
    )
    pred_jerk0 = _jerk(pR, ps, ps_dot, pw, pw_dot, 0.0)
    c = speed_rate(pp_ddot, pred_jerk0, R, s, s_dot, w, l, w_dot, q, q_dot, RT_r_dot, y,
                   y_dot, s_ref, s_ref_dot, wl, G)  # fmt: skip
    s_ddot = c + chain_coefficient(pR, R, l) * ps_ddot
    p_dddot = _add(_jerk(R, s, s_dot, w, w_dot, 0.0), _mul(s_ddot, (R[0, 0], R[1, 0],
                                                                    R[2, 0])))  # fmt: skip
    _pack_into(out, w_dot, s_ddot, u_LI_dot, theta_dot, R, s, s_dot, w, p_dddot)


@_jit
def follower_layer_into(out, p, R, s, s_dot, w, u_LI, theta,
                        pp, pR, ps, ps_dot, pw, pw_dot, ps_ddot, age, predictor, stale_jerk, dt, l,
                        G):  # fmt: skip
    """``follower_layer`` into the output row ``out``."""
    if age == 0:
        chain_follower_into(out, p, R, s, s_dot, w, u_LI, theta, pp, pR, ps, ps_dot, pw, pw_dot,
                            ps_ddot, l, G)  # fmt: skip
    elif predictor:
        qp, qR, qs, qs_dot, qw = pp.copy(), pR.copy(), ps, ps_dot, pw.copy()
        for _ in range(age):
            qp, qR, qs, qs_dot, qw, _u, _t = step(
                qp, qR, qs, qs_dot, qw, 0.0, 0.0, pw_dot, ps_ddot, 0.0, 0.0, dt
            )
        _stale_follower_into(out, p, R, s, s_dot, w, u_LI, theta, qp, qR, qs, qs_dot, qw, pw_dot,
                             ps_ddot, predictor, stale_jerk, l, G)  # fmt: skip  # True
    else:
        _stale_follower_into(out, p, R, s, s_dot, w, u_LI, theta, pp, pR, ps, ps_dot, pw, pw_dot,
                             ps_ddot, predictor, stale_jerk, l, G)  # fmt: skip  # False


@_jit
def follower_layer(p, R, s, s_dot, w, u_LI, theta,
                   pp, pR, ps, ps_dot, pw, pw_dot, ps_ddot, age, predictor, stale_jerk, dt, l,
                   G):  # fmt: skip
    """The VNF layer of follower N_j+1 from its predecessor's message (pp, pR, ps, ps_dot, pw,
    pw_dot, ps_ddot) of age ``age`` ticks (docs/CONVENTIONS.md, "Information patterns"):
        age 0   stage A on the predecessor's same-tick kinematics; s_ddot = c + b s_ddot_pred
                with c from stage B on its jerk without its s_ddot, b the chain coefficient;
                own jerk = jerk(w_dot, 0) + R e1 s_ddot
        age > 0 the predecessor propagated by its age with its own rates (u_LI_dot, theta_dot
                zero: the follower reads none of its roll-law states) if ``predictor``; stages
                A and B on its kinematics, with the predecessor's jerk from the message's rates
                if ``stale_jerk`` (information.compensation = "rates"), else with none of its
                stale jerk fed forward (compensation "state", model/delay_compensation.py:
                jerk(0, 0) when propagated); own jerk = jerk(w_dot, s_ddot)
    Returns the output array (module docstring)."""
    out = np.empty(OUT_SIZE)
    follower_layer_into(out, p, R, s, s_dot, w, u_LI, theta, pp, pR, ps, ps_dot, pw, pw_dot,
                        ps_ddot, age, predictor, stale_jerk, dt, l, G)  # fmt: skip
    return out


@_jit
def head_layer_into(out, p, R, s, s_dot, w, u_LI, theta, s_ref, u, u_dot, chain_form, G):
    """The forefront VNF N_1 (Sec. IV) from the operator input u_user = u and its rate:
        e1^T v_ref_dot = eta1 u1,  w_ref = (u_LI, -eta3 u3, -eta2 u2)
        w_dot  = w_ref_dot - k1 (w - w_ref)
        s_ddot = s_ref_ddot - (k1 + k2)(s_dot - s_ref_dot) - (k1 k2 + gamma2)(s - s_ref)
    its jerk in the chain form jerk(w_dot, 0) + R e1 s_ddot if ``chain_form``. Returns the output
    array with s_ref_dot = eta1 u1 last (``head_layer``; into ``out``)."""
    s_ref_dot = G.eta1 * u[0]
    s_ref_ddot = G.eta1 * u_dot[0]
    w_ref = np.empty(3)
    w_ref[0], w_ref[1], w_ref[2] = 0.0, -G.eta3 * u[2], -G.eta2 * u[1]
    w_ref_dot = np.empty(3)
    w_ref_dot[1], w_ref_dot[2] = -G.eta3 * u_dot[2], -G.eta2 * u_dot[1]
    u_LI_dot, theta_dot = roll_law(w_ref, s_ref, R, u_LI, theta, G)  # (11)-(12)
    w_ref[0] = u_LI
    w_ref_dot[0] = u_LI_dot
    w_dot = w_ref_dot - G.k1 * (w - w_ref)
    s_ddot = (
        s_ref_ddot - (G.k1 + G.k2) * (s_dot - s_ref_dot) - (G.k1 * G.k2 + G.gamma2) * (s - s_ref)
    )
    if chain_form:
        p_dddot = jerk(R, s, s_dot, w, w_dot, 0.0) + R[:, 0] * s_ddot
    else:
        p_dddot = jerk(R, s, s_dot, w, w_dot, s_ddot)
    _pack_into(out, w_dot, s_ddot, u_LI_dot, theta_dot, R, s, s_dot, w, p_dddot)
    out[15] = s_ref_dot


@_jit
def head_layer(p, R, s, s_dot, w, u_LI, theta, s_ref, u, u_dot, chain_form, G):
    """``head_layer_into`` a new output array."""
    out = np.empty(OUT_SIZE)
    head_layer_into(out, p, R, s, s_dot, w, u_LI, theta, s_ref, u, u_dot, chain_form, G)
    return out


@_jit
def safe_layer_into(out, R, s, s_dot, w, u_LI, theta, G):
    """Safe flight of a VNF that has lost its predecessor (fault handling, not in the paper): a
    forefront VNF whose "operator" levels the flight path and holds the speed,
        w_ref = (u_LI, -K_LEVEL gamma, 0),  s_ref = s,  w_dot = w_ref_dot - k1 (w - w_ref),
        s_ddot = -(k1 + k2) s_dot
    with gamma = asin(-e3^T R e1) (climb > 0) and gamma_dot = -(R32 w3 - R33 w2) / cos(gamma);
    the roll law (11)-(12) levels the wings. Jerk in the stale form. Into the output row ``out``."""
    sin_gamma = min(max(-R[2, 0], -1.0), 1.0)
    cos_gamma = math.sqrt(max(1.0 - sin_gamma * sin_gamma, 1e-12))
    gamma_dot = -(R[2, 1] * w[2] - R[2, 2] * w[1]) / cos_gamma
    w_ref = np.zeros(3)
    w_ref[1] = -K_LEVEL * math.asin(sin_gamma)
    u_LI_dot, theta_dot = roll_law(w_ref, s, R, u_LI, theta, G)  # (11)-(12), v_ref = s e1
    w_ref[0] = u_LI
    w_ref_dot = np.zeros(3)
    w_ref_dot[0] = u_LI_dot
    w_ref_dot[1] = -K_LEVEL * gamma_dot
    w_dot = w_ref_dot - G.k1 * (w - w_ref)
    s_ddot = -(G.k1 + G.k2) * s_dot  # s_ref = s: e_v = 0, e_v_dot = s_dot
    _pack_into(out, w_dot, s_ddot, u_LI_dot, theta_dot, R, s, s_dot, w,
               jerk(R, s, s_dot, w, w_dot, s_ddot))  # fmt: skip


@_jit
def safe_layer(R, s, s_dot, w, u_LI, theta, G):
    """``safe_layer_into`` a new output array."""
    out = np.empty(OUT_SIZE)
    safe_layer_into(out, R, s, s_dot, w, u_LI, theta, G)
    return out


# ---------------------------------------------------------------------------------------------
# The local layer (Sec. III)


@_jit
def aero_jacobian(v, L):
    """d f_v / d v with the estimated coefficients (erratum E4; model.airframe.aero_jacobian), as
    three row tuples."""
    k = 0.5 * L.rho * L.wing_area
    speed = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    u = (v[0] / speed, v[1] / speed, v[2] / speed)
    wz = L.C0_Z * speed + L.Ca_Z * v[2]
    dwz = (L.C0_Z * u[0], L.C0_Z * u[1], L.C0_Z * u[2] + L.Ca_Z)
    cx1 = -2.0 * k * L.C0_X
    cx2 = (2.0 * k * L.CA_X) * wz
    J0 = (cx1 * v[0] - cx2 * dwz[0], cx1 * v[1] - cx2 * dwz[1], cx1 * v[2] - cx2 * dwz[2])
    cy = (-k * L.Cb_Y) * v[1]
    J1 = (cy * u[0], cy * u[1] - (k * L.Cb_Y) * speed, cy * u[2])
    J2 = (-k * (wz * u[0] + speed * dwz[0]), -k * (wz * u[1] + speed * dwz[1]),
          -k * (wz * u[2] + speed * dwz[2]))  # fmt: skip
    return J0, J1, J2


@_jit
def _G1_row(Jr, v, f_hat_r):
    """Columns 1..3 of a row of G1 = [e1, J hat(v) - hat(f)]: (J_r hat(v)) - hat(f)_r."""
    return (
        Jr[0] * 0.0 + Jr[1] * v[2] + Jr[2] * -v[1] - f_hat_r[0],
        Jr[0] * -v[2] + Jr[1] * 0.0 + Jr[2] * v[0] - f_hat_r[1],
        Jr[0] * v[1] + Jr[1] * -v[0] + Jr[2] * 0.0 - f_hat_r[2],
    )


@_jit
def objectives(p_N, p_dot_N, p_ddot_N, p_dddot_N, R_N, w_N,
               p_B, R_B, p_dot, p_ddot, v_w, v_w_dot, L):  # fmt: skip
    """The objectives G_i u = d_i of (24)-(26) of UAV j tracking its VNF N_j:
        a_des = p_N_ddot - b_a e_dot - k_a e,  nu_a = a_des - p_B_ddot
        G1 = [e1, J v^ - f^],  d1 = -J R_B^T (p_B_ddot - v_w_dot) + m R_B^T (a_des_dot - u_nua)
        d2 = R_B^T R_N w_N^ e2 - k_r (I - R_B^T R_N) e2,  d3 = ... e1 with k_s (erratum E3)
    (G2 = [0, -e2^], G3 = [0, -e1^] are constants). Returns (G1's rows, d1, d2, d3), tuples."""
    e = _sub(p_B, p_N)
    e_dot = _sub(p_dot, p_dot_N)
    e_ddot = _sub(p_ddot, p_ddot_N)
    nu_a = _sub(_sub(_sub(p_ddot_N, _mul(L.b_a, e_dot)), _mul(L.k_a, e)), p_ddot)
    a_des_dot = _sub(_sub(p_dddot_N, _mul(L.b_a, e_ddot)), _mul(L.k_a, e_dot))
    u_nua = _add(_mul(-L.k, nu_a), _mul(L.gamma, _add(e_dot, _mul(L.eps, e))))  # (23)
    v = _RTx(R_B, _sub(p_dot, v_w))  # relative wind in {B}
    f = _mul(L.mass, _RTx(R_B, (p_ddot[0], p_ddot[1], p_ddot[2] - L.g)))  # measured body force
    J0, J1, J2 = aero_jacobian(v, L)
    # (24): hat(f) rows (0, -f3, f2), (f3, 0, -f1), (-f2, f1, 0)
    a0 = _G1_row(J0, v, (0.0, -f[2], f[1]))
    a1 = _G1_row(J1, v, (f[2], 0.0, -f[0]))
    a2 = _G1_row(J2, v, (-f[1], f[0], 0.0))
    g0 = (1.0, a0[0], a0[1], a0[2])
    g1 = (0.0, a1[0], a1[1], a1[2])
    g2 = (0.0, a2[0], a2[1], a2[2])
    b = _RTx(R_B, _sub(p_ddot, v_w_dot))
    Jb = (J0[0] * b[0] + J0[1] * b[1] + J0[2] * b[2], J1[0] * b[0] + J1[1] * b[1] + J1[2] * b[2],
          J2[0] * b[0] + J2[1] * b[1] + J2[2] * b[2])  # fmt: skip
    d1 = _add(_mul(-1.0, Jb), _mul(L.mass, _RTx(R_B, _sub(a_des_dot, u_nua))))
    # R_BN = R_B^T R_N: its columns 0 and 1, and those of R_BN hat(w_N)
    c0 = _RTx(R_B, (R_N[0, 0], R_N[1, 0], R_N[2, 0]))
    c1 = _RTx(R_B, (R_N[0, 1], R_N[1, 1], R_N[2, 1]))
    c2 = _RTx(R_B, (R_N[0, 2], R_N[1, 2], R_N[2, 2]))
    w = w_N
    Rw0 = (c1[0] * w[2] + c2[0] * -w[1], c1[1] * w[2] + c2[1] * -w[1], c1[2] * w[2] + c2[2] * -w[1])
    Rw1 = (c0[0] * -w[2] + c2[0] * w[0], c0[1] * -w[2] + c2[1] * w[0], c0[2] * -w[2] + c2[2] * w[0])
    d2 = _sub(Rw1, _mul(L.k_r, (0.0 - c1[0], 1.0 - c1[1], 0.0 - c1[2])))  # (25)
    d3 = _sub(Rw0, _mul(L.k_s, (1.0 - c0[0], 0.0 - c0[1], 0.0 - c0[2])))  # (26), erratum E3
    return g0, g1, g2, d1, d2, d3


@_jit
def _G23():
    """G2 = [0, -e2^] (25) and G3 = [0, -e1^] (26)."""
    G2 = np.zeros((3, 4))
    G2[0, 3], G2[2, 1] = -1.0, 1.0
    G3 = np.zeros((3, 4))
    G3[1, 3], G3[2, 2] = 1.0, -1.0
    return G2, G3


@_jit
def _pinv(A):
    """Moore-Penrose pseudo-inverse with the absolute cutoff PINV_ATOL: V diag(1 / S) U^T."""
    U, S, Vt = np.linalg.svd(A, full_matrices=False)
    cutoff = max(PINV_RTOL * S[0], PINV_ATOL)
    S_inv = np.zeros(len(S))
    for i in range(len(S)):
        if S[i] > cutoff:
            S_inv[i] = 1.0 / S[i]
    out = np.empty((A.shape[1], A.shape[0]))
    for a in range(A.shape[1]):  # plain loops (numpy's broadcasting compiles for seconds)
        for b in range(A.shape[0]):
            acc = 0.0
            for k in range(len(S)):
                acc += Vt[k, a] * (S_inv[k] * U[b, k])
            out[a, b] = acc
    return out


@_jit
def _vplus(a, b, sign):
    """a + sign b for vectors (sign = 1.0 or -1.0), in a plain loop."""
    out = np.empty(len(a))
    for i in range(len(a)):
        out[i] = a[i] + b[i] if sign > 0.0 else a[i] - b[i]
    return out


@_jit
def _mminus(A, B):
    """A - B for matrices, in a plain loop."""
    out = np.empty((A.shape[0], A.shape[1]))
    for i in range(A.shape[0]):
        for j in range(A.shape[1]):
            out[i, j] = A[i, j] - B[i, j]
    return out


@_jit
def hierarchy_svd(G1, d1, d2, d3):
    """Null-space hierarchical control (27) literally:
    u1 = G1^+ d1
    u2 = u1 + P1 (G2 P1)^+ (d2 - G2 u1),    P1 = I - G1^+ G1
    u  = u2 + P2 (G3 P2)^+ (d3 - G3 u2),    P2 = P1 - (G2 P1)^+ G2 P1"""
    G2, G3 = _G23()
    G1p = _pinv(G1)
    u1 = _matvec(G1p, d1)
    eye = np.zeros((4, 4))
    for i in range(4):
        eye[i, i] = 1.0
    P1 = _mminus(eye, _matmul(G1p, G1))
    G2P1 = _matmul(G2, P1)
    G2P1p = _pinv(G2P1)
    u2 = _vplus(u1, _matvec(P1, _matvec(G2P1p, _vplus(d2, _matvec(G2, u1), -1.0))), 1.0)
    P2 = _mminus(P1, _matmul(G2P1p, G2P1))
    G3P2p = _pinv(_matmul(G3, P2))
    return _vplus(u2, _matvec(P2, _matvec(G3P2p, _vplus(d3, _matvec(G3, u2), -1.0))), 1.0)  # (27)


@_jit
def _det3(a00, a01, a02, a10, a11, a12, a20, a21, a22):
    return (
        a00 * (a11 * a22 - a12 * a21)
        - a01 * (a10 * a22 - a12 * a20)
        + a02 * (a10 * a21 - a11 * a20)
    )


@_jit
def _dot4(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2] + a[3] * b[3]


@_jit
def _solve3_t(M, b):
    """M^-1 b for a 3 x 3 M (a row-major 9-tuple) by Gaussian elimination with partial pivoting
    (LAPACK's dgesv), on tuples."""
    r0 = (M[0], M[1], M[2], b[0])
    r1 = (M[3], M[4], M[5], b[1])
    r2 = (M[6], M[7], M[8], b[2])
    if abs(r1[0]) > abs(r0[0]):
        if abs(r2[0]) > abs(r1[0]):
            r0, r2 = r2, r0
        else:
            r0, r1 = r1, r0
    elif abs(r2[0]) > abs(r0[0]):
        r0, r2 = r2, r0
    inv = 1.0 / r0[0]
    f = r1[0] * inv
    r1 = (r1[0], r1[1] - f * r0[1], r1[2] - f * r0[2], r1[3] - f * r0[3])
    f = r2[0] * inv
    r2 = (r2[0], r2[1] - f * r0[1], r2[2] - f * r0[2], r2[3] - f * r0[3])
    if abs(r2[1]) > abs(r1[1]):
        r1, r2 = r2, r1
    f = r2[1] * (1.0 / r1[1])
    r2 = (r2[0], r2[1], r2[2] - f * r1[2], r2[3] - f * r1[3])
    x2 = r2[3] / r2[2]
    x1 = (r1[3] - r1[2] * x2) / r1[1]
    x0 = (r0[3] - r0[1] * x1 - r0[2] * x2) / r0[0]
    return (x0, x1, x2)


@_jit
def _hierarchy_rows(g0, g1, g2, d1, d2, d3):
    """(27) on G1's rows as tuples. When rank(G1) = 3 (well conditioned, RANK3_MIN): P1 = n n^T
    with n the unit null vector of G1, G2 P1 = a n^T (a = G2 n) has the pseudo-inverse
    n a^T / |a|^2 (zero if |a| is below PINV_ATOL), so u = u1 + n a^T (d2 - G2 u1) / |a|^2 and
    P2 = 0 unless a = 0, when the third level acts the same way with b = G3 n. Exactly (27)
    without SVDs; else ``hierarchy_svd``. Returns u = (f_t_dot, omega_B) as a tuple of 4.
    n_i = (-1)^i det(G1 without column i) is the generalised cross product of G1's rows:
    G1 n = 0, |n|^2 = det(G1 G1^T) (Cauchy-Binet)."""
    nv0 = _det3(g0[1], g0[2], g0[3], g1[1], g1[2], g1[3], g2[1], g2[2], g2[3])
    nv1 = -_det3(g0[0], g0[2], g0[3], g1[0], g1[2], g1[3], g2[0], g2[2], g2[3])
    nv2 = _det3(g0[0], g0[1], g0[3], g1[0], g1[1], g1[3], g2[0], g2[1], g2[3])
    nv3 = -_det3(g0[0], g0[1], g0[2], g1[0], g1[1], g1[2], g2[0], g2[1], g2[2])
    M = (_dot4(g0, g0), _dot4(g0, g1), _dot4(g0, g2), _dot4(g1, g0), _dot4(g1, g1),
         _dot4(g1, g2), _dot4(g2, g0), _dot4(g2, g1), _dot4(g2, g2))  # fmt: skip
    det = nv0 * nv0 + nv1 * nv1 + nv2 * nv2 + nv3 * nv3
    tr = M[0] + M[4] + M[8]  # M = G1 G1^T, row-major
    sq = 0.0
    for i in range(9):
        sq += M[i] * M[i]
    e2 = 0.5 * (tr * tr - sq)
    if not det > RANK3_MIN * tr * e2:
        G1 = np.empty((3, 4))
        for c in range(4):
            G1[0, c], G1[1, c], G1[2, c] = g0[c], g1[c], g2[c]
        u = hierarchy_svd(G1, _array3(d1), _array3(d2), _array3(d3))
        return (u[0], u[1], u[2], u[3])
    z = _solve3_t(M, d1)
    u1 = (  # G1^T M^-1 d1
        g0[0] * z[0] + g1[0] * z[1] + g2[0] * z[2],
        g0[1] * z[0] + g1[1] * z[1] + g2[1] * z[2],
        g0[2] * z[0] + g1[2] * z[1] + g2[2] * z[2],
        g0[3] * z[0] + g1[3] * z[1] + g2[3] * z[2],
    )
    norm = math.sqrt(det)
    n0, n1, n2, n3 = nv0 / norm, nv1 / norm, nv2 / norm, nv3 / norm
    # G2 n = (-n4, 0, n2) and G3 n = (0, n4, -n3) ((25), (26): G2 = [0, -e2^], G3 = [0, -e1^])
    sq2 = n3 * n3 + n1 * n1
    sq3 = n3 * n3 + n2 * n2
    if sq2 > PINV_ATOL * PINV_ATOL:  # level 2 acts on the null direction
        gain = (-n3 * (d2[0] + u1[3]) + n1 * (d2[2] - u1[1])) / sq2
    elif sq3 > PINV_ATOL * PINV_ATOL:  # it cannot: level 3 does
        gain = (n3 * (d3[1] - u1[3]) - n2 * (d3[2] + u1[2])) / sq3
    else:
        gain = 0.0
    return (u1[0] + n0 * gain, u1[1] + n1 * gain, u1[2] + n2 * gain, u1[3] + n3 * gain)  # (27)


@_jit
def local_layer_into(out, p_N, p_dot_N, p_ddot_N, p_dddot_N, R_N, w_N,
                     p_B, R_B, p_dot, p_ddot, v_w, v_w_dot, L):  # fmt: skip
    """``local_layer`` into ``out`` (4)."""
    g0, g1, g2, d1, d2, d3 = objectives(p_N, p_dot_N, p_ddot_N, p_dddot_N, R_N, w_N,
                                        p_B, R_B, p_dot, p_ddot, v_w, v_w_dot, L)  # fmt: skip
    out[0], out[1], out[2], out[3] = _hierarchy_rows(g0, g1, g2, d1, d2, d3)  # (27)


@_jit
def local_layer(p_N, p_dot_N, p_ddot_N, p_dddot_N, R_N, w_N,
                p_B, R_B, p_dot, p_ddot, v_w, v_w_dot, L):  # fmt: skip
    """The local control layer (21)-(27) of one UAV: u = (f_t_dot, omega_B)."""
    out = np.empty(4)
    local_layer_into(out, p_N, p_dot_N, p_ddot_N, p_dddot_N, R_N, w_N,
                     p_B, R_B, p_dot, p_ddot, v_w, v_w_dot, L)  # fmt: skip
    return out


# ---------------------------------------------------------------------------------------------
# A string of UAVs (the in-process simulation): row i of every array is UAV / VNF i + 1


@_jit
def chain_layers(P, R, S, S_dot, W, U_LI, Theta, s_ref, u, u_dot, offsets, G):
    """The VNF layer of the whole string in the chain pattern: the head from the operator input,
    then each follower from its predecessor's same-tick output (age 0). Returns (N, OUT_SIZE)."""
    n = len(S)
    out = np.empty((n, OUT_SIZE))
    head_layer_into(out[0], P[0], R[0], S[0], S_dot[0], W[0], U_LI[0], Theta[0], s_ref, u,
                    u_dot, n > 1, G)  # fmt: skip
    for i in range(1, n):  # vector rows as tuples (``local_layers``)
        chain_follower_into(
            out[i], _row(P, i), R[i], S[i], S_dot[i], _row(W, i), U_LI[i], Theta[i],
            _row(P, i - 1), R[i - 1], S[i - 1], S_dot[i - 1], _row(W, i - 1), _row(out, i - 1),
            out[i - 1, 3], _row(offsets, i - 1), G,
        )  # fmt: skip
    return out


@_jit
def stale_layers(P, R, S, S_dot, W, U_LI, Theta, s_ref, u, u_dot,
                 QP, QR, QS, QS_dot, QW, QW_dot, QS_ddot, ages, safe, predictor, stale_jerk,
                 dt, offsets, G):  # fmt: skip
    """The VNF layer of the whole string in a stale-tolerant pattern: the head from the operator
    input (stale-form jerk), follower i + 1 from predecessor message row i (QP ... QS_ddot) of age
    ages[i], or safe flight where safe[i]. Returns (N, OUT_SIZE)."""
    n = len(S)
    out = np.empty((n, OUT_SIZE))
    head_layer_into(out[0], P[0], R[0], S[0], S_dot[0], W[0], U_LI[0], Theta[0], s_ref, u,
                    u_dot, n < 0, G)  # fmt: skip  # n < 0: a bool False (a literal compiles anew)
    for i in range(1, n):
        if safe[i - 1]:
            safe_layer_into(out[i], R[i], S[i], S_dot[i], W[i], U_LI[i], Theta[i], G)
        else:
            follower_layer_into(
                out[i], P[i], R[i], S[i], S_dot[i], W[i], U_LI[i], Theta[i],
                QP[i - 1], QR[i - 1], QS[i - 1], QS_dot[i - 1], QW[i - 1], QW_dot[i - 1, 0:3],
                QS_ddot[i - 1], ages[i - 1], predictor, stale_jerk, dt, offsets[i - 1], G,
            )  # fmt: skip
    return out


@_jit
def local_layers(P_N, R_N, W_N, layer, P_B, R_B, P_dot, P_ddot, V_w, V_w_dot, L):
    """The local layer of every UAV from its VNF (its state and its VNF layer's output rows) and
    its measurement. Returns (N, 4): (f_t_dot, omega_B) per row."""
    n = len(P_N)
    u = np.empty((n, 4))
    for i in range(n):
        # vector rows as tuples: an array view costs two atomic reference counts where it is
        # made and two in every compiled function it is passed to, more than the law itself
        g0, g1, g2, d1, d2, d3 = objectives(
            _row(P_N, i), _row(layer, i, 6), _row(layer, i, 9), _row(layer, i, 12), R_N[i],
            _row(W_N, i), _row(P_B, i), R_B[i], _row(P_dot, i), _row(P_ddot, i), _row(V_w, i),
            _row(V_w_dot, i), L,
        )  # fmt: skip
        u[i, 0], u[i, 1], u[i, 2], u[i, 3] = _hierarchy_rows(g0, g1, g2, d1, d2, d3)  # (27)
    return u


@_jit
def steps(P, R, S, S_dot, W, U_LI, Theta, layer, dt, ticks):
    """``ticks`` Euler steps of every VNF with its rates (layer rows) held. Returns the arrays."""
    P, R, S, S_dot, W = P.copy(), R.copy(), S.copy(), S_dot.copy(), W.copy()
    U_LI, Theta = U_LI.copy(), Theta.copy()
    for _ in range(ticks):
        step_rows(P, R, S, S_dot, W, U_LI, Theta, layer, dt)
    return P, R, S, S_dot, W, U_LI, Theta


@_jit
def lie_euler(R, omega, dt):
    """R_i exp(dt hat(omega_i)) of every row (model.so3.lie_euler), (N, 3, 3)."""
    out = R.copy()
    for i in range(len(R)):
        lie_euler_into(out[i], omega[i], dt)
    return out


@_jit
def formation_errors(P, R, offsets):
    """h_j,j+1 (5) of every follower, (N-1, 3)."""
    h = np.empty((len(offsets), 3))
    for i in range(len(offsets)):
        h[i, 0], h[i, 1], h[i, 2] = _formation_error(P[i], P[i + 1], R[i + 1], offsets[i])
    return h


def jit_disabled() -> bool:
    """Whether the law runs as plain Python (NUMBA_DISABLE_JIT=1)."""
    return bool(getattr(numba.config, "DISABLE_JIT", False))
