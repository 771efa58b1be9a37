"""Agent j's tick, compiled: the VNF layer, the local layer and the Euler step of one UAV as
numba functions of flat float64 arrays.

Why: in a distributed run each agent is a process that computes one UAV per tick, and numpy on
(1, 3) arrays costs about 1 us per call whatever the size: about 300 calls, 270 us a warm tick
and 3-4 times that in a machine full of processes (docs/PERFORMANCE.md, "Where the time goes").
The same arithmetic as scalar code is a few microseconds.

The reference is the numpy code, which stays the one the simulation runs and the one the
derivative tests check against finite differences; this module repeats it formula by formula,
in the same order, for one row, and tests/test_kernel.py checks every entry point against it
(to round-off: BLAS and libm may round the last bit differently). The equations and their
numbers are documented where they live:

    twist_rate, speed_rate, chain_coefficient, jerk, roll_law, step   model/vnf.py (5)-(18)
    leader_update                                                      model/forefront.py
    objectives, _hierarchy_rank3, aero_jacobian      model/local_control.py (21)-(27), E3, E4
    exp (Rodrigues, the same Taylor series)                            model/so3.py

Errata (docs/ERRATA.md) as there: E1 in h_dot = -k_h h (the compact q form of (10)),
E2 the + sign of (18), E3 k_s in (26), E4 the Jacobian in (24), E5 (11).

Layout of the flat arguments:
    a VNF       p (3,), R (3, 3), s, s_dot, w (3,), u_LI, theta
    VG          vnf_gains(...):  b_w k_w b_theta k_theta k_h gamma1 k1 gamma2 k2 g
    LG          local_gains(...): b_a k_a eps gamma k k_r k_s  m g rho A  C0_Z Ca_Z Cb_Y C0_X CA_X
    a VNF layer's output (OUT_SIZE,): w_dot (3) s_ddot u_LI_dot theta_dot p_dot (3) p_ddot (3)
                                      p_dddot (3) [s_ref_dot (head)]

``AVAILABLE`` is False if numba cannot be imported; agent/core.py then runs the numpy code
(also when PLATOON_KERNEL=numpy). The compiled code is cached on disk (numba ``cache=True``,
next to this file or in NUMBA_CACHE_DIR); agent.core.compile_all fills the cache, which the
supervisor does once before it starts the agents, so they load it instead of each compiling it.
"""

from __future__ import annotations

import math
import os

import numpy as np
from platoon.model.airframe import AeroCoefficients, Airframe
from platoon.model.gains import LocalGains, VnfGains
from platoon.model.local_control import PINV_ATOL, RANK3_MIN

try:
    import numba
except ImportError:  # pragma: no cover - numba is a dependency; this keeps the numpy path alive
    numba = None

ENV = "PLATOON_KERNEL"  # "compiled" (default) or "numpy"
AVAILABLE = numba is not None
OUT_SIZE = 16  # a VNF layer's output (module docstring)

# the even Taylor series of A = sin t / t and B = (1 - cos t) / t^2 in t^2, as model/so3.py
_SERIES = np.array(
    [[(-1) ** k / math.factorial(2 * k + 1), (-1) ** k / math.factorial(2 * k + 2)]
     for k in range(6)]
)  # fmt: skip


def wanted() -> bool:
    """Whether agents run the compiled tick: numba is there and PLATOON_KERNEL is not numpy."""
    choice = os.environ.get(ENV, "compiled")
    if choice not in ("compiled", "numpy"):
        raise ValueError(f"{ENV} must be 'compiled' or 'numpy', got {choice!r}")
    return AVAILABLE and choice == "compiled"


def vnf_gains(gains: VnfGains, g: float) -> np.ndarray:
    """VG (module docstring)."""
    return np.array(
        [gains.b_w, gains.k_w, gains.b_theta, gains.k_theta, gains.k_h, gains.gamma1,
         gains.k1, gains.gamma2, gains.k2, g]
    )  # fmt: skip


def local_gains(gains: LocalGains, airframe: Airframe, aero: AeroCoefficients) -> np.ndarray:
    """LG (module docstring): the local gains, the airframe, the *estimated* coefficients."""
    return np.array(
        [gains.b_a, gains.k_a, gains.eps, gains.gamma, gains.k, gains.k_r, gains.k_s,
         airframe.mass, airframe.g, airframe.rho, airframe.wing_area,
         aero.C0_Z, aero.Ca_Z, aero.Cb_Y, aero.C0_X, aero.CA_X]
    )  # fmt: skip


def _jit(f):
    if numba is None:
        return f
    # error_model="numpy": a division by zero gives inf / nan as numpy does, never an exception
    return numba.njit(cache=True, nogil=True, error_model="numpy")(f)


# ---------------------------------------------------------------------------------------------
# 3-vectors


@_jit
def _cross(a, b):
    out = np.empty(3)
    out[0] = a[1] * b[2] - a[2] * b[1]
    out[1] = a[2] * b[0] - a[0] * b[2]
    out[2] = a[0] * b[1] - a[1] * b[0]
    return out


@_jit
def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


@_jit
def _rot(R, x):
    """R x."""
    out = np.empty(3)
    for i in range(3):
        out[i] = R[i, 0] * x[0] + R[i, 1] * x[1] + R[i, 2] * x[2]
    return out


@_jit
def _rot_T(R, x):
    """R^T x."""
    out = np.empty(3)
    for i in range(3):
        out[i] = R[0, i] * x[0] + R[1, i] * x[1] + R[2, i] * x[2]
    return out


@_jit
def _matmul(A, B):
    """A B for small matrices (plain loops: no BLAS call for a 3 x 3)."""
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
def _solve3(M, b):
    """M^-1 b for a 3 x 3 M by Gaussian elimination with partial pivoting (LAPACK's dgesv, as
    numpy.linalg.solve does it)."""
    A = M.copy()
    x = b.copy()
    for c in range(3):
        piv = c
        for r in range(c + 1, 3):
            if abs(A[r, c]) > abs(A[piv, c]):
                piv = r
        if piv != c:
            for j in range(3):
                A[c, j], A[piv, j] = A[piv, j], A[c, j]
            x[c], x[piv] = x[piv], x[c]
        inv = 1.0 / A[c, c]
        for r in range(c + 1, 3):
            f = A[r, c] * inv
            for j in range(c + 1, 3):
                A[r, j] -= f * A[c, j]
            x[r] -= f * x[c]
    for c in range(2, -1, -1):
        acc = x[c]
        for j in range(c + 1, 3):
            acc -= A[c, j] * x[j]
        x[c] = acc / A[c, c]
    return x


# ---------------------------------------------------------------------------------------------
# The VNF layer (model/vnf.py, model/forefront.py)


@_jit
def velocity_and_acceleration(R, s, s_dot, w):
    """p_dot = R s e1, p_ddot = R_col1 s_dot + s (w3 R_col2 - w2 R_col3) (model.vnf)."""
    p_dot = np.empty(3)
    p_ddot = np.empty(3)
    for i in range(3):
        p_dot[i] = R[i, 0] * s
        p_ddot[i] = R[i, 0] * s_dot + s * (R[i, 1] * w[2] - R[i, 2] * w[1])
    return p_dot, p_ddot


@_jit
def jerk(R, s, s_dot, w, w_dot, s_ddot):
    """p_dddot = R (v_ddot + 2 w x v_dot + w_dot x v + w x (w x v)), v = s e1 (model.vnf.jerk)."""
    t1 = 2.0 * s_dot * w[1] + s * w_dot[1]
    t2 = 2.0 * s_dot * w[2] + s * w_dot[2]
    sw0 = s * w[0]
    body = np.empty(3)
    body[0] = sw0 * w[0] + (s_ddot - s * (w[0] * w[0] + w[1] * w[1] + w[2] * w[2]))
    body[1] = sw0 * w[1] + t2
    body[2] = sw0 * w[2] - t1
    return _rot(R, body)


@_jit
def roll_law(w_bar, s_ref, R, u_LI, theta, VG):
    """(11)-(12), erratum E5: (u_LI_dot, theta_dot) (model.vnf.roll_law)."""
    g = VG[9]
    a2 = s_ref * w_bar[2] - g * R[2, 1]
    a3 = -s_ref * w_bar[1] - g * R[2, 2]
    phi = math.atan2(a2, -a3)
    u_LI_dot = -VG[0] * u_LI + VG[1] * theta  # (11)
    theta_dot = -u_LI - VG[2] * theta + VG[3] * phi * math.tanh(math.hypot(a2, a3) / g)  # (12)
    return u_LI_dot, theta_dot


@_jit
def twist_rate(pp, pp_dot, pp_ddot, p, R, s, w, u_LI, theta, l, VG):
    """Stage A, (10), (14) corrected (E1), (11)-(12), (16) (model.vnf.twist_rate) for follower
    (p, R, s, w, u_LI, theta) of a predecessor at pp with velocity pp_dot, acceleration pp_ddot.
    Returns (w_dot, u_LI_dot, theta_dot, q, q_dot, RT_r_dot, y, y_dot, s_ref, s_ref_dot, wl)."""
    k_h = VG[4]
    l1 = l[0]
    v = np.zeros(3)
    v[0] = s
    h = pp - p - _rot(R, l)  # (5)
    wl = _cross(w, l)
    h_dot = pp_dot - _rot(R, v + wl)
    r_dot = pp_ddot + k_h * h_dot
    q = _rot_T(R, pp_dot + k_h * h)
    RT_r_dot = _rot_T(R, r_dot)
    y = _rot_T(R, h)
    RT_h_dot = _rot_T(R, h_dot)
    q_dot = RT_r_dot - _cross(w, q)
    s_ref = _dot(l, q) / l1  # (10), first row
    s_ref_dot = _dot(l, q_dot) / l1
    w_bar = np.empty(3)  # (e1 x q) / l1 = (0, -q3, q2) / l1
    w_bar[0], w_bar[1], w_bar[2] = 0.0, -q[2] / l1, q[1] / l1
    w_bar_dot = np.empty(3)
    w_bar_dot[0], w_bar_dot[1], w_bar_dot[2] = 0.0, -q_dot[2] / l1, q_dot[1] / l1
    u_LI_dot, theta_dot = roll_law(w_bar, s_ref, R, u_LI, theta, VG)
    w_ref = w_bar + l * (u_LI / l1)  # (10), second row
    w_ref_dot = w_bar_dot + l * (u_LI_dot / l1)
    w_dot = w_ref_dot - VG[6] * (w - w_ref) + VG[5] * _cross(l, y)  # (16)
    y_dot = RT_h_dot - _cross(w, y)
    return w_dot, u_LI_dot, theta_dot, q, q_dot, RT_r_dot, y, y_dot, s_ref, s_ref_dot, wl


@_jit
def speed_rate(pp_ddot, pp_dddot, R, s, s_dot, w, l, w_dot, q, q_dot, RT_r_dot, y, y_dot,
               s_ref, s_ref_dot, wl, VG):  # fmt: skip
    """Stage B, (18) with erratum E2: s_ddot (model.vnf.speed_rate, reference_speed_ddot)."""
    k_h, gamma1, k1, gamma2, k2 = VG[4], VG[5], VG[6], VG[7], VG[8]
    _, p_f_ddot = velocity_and_acceleration(R, s, s_dot, w)
    h_ddot = pp_ddot - p_f_ddot - _rot(R, _cross(w, wl) + _cross(w_dot, l))
    q_ddot = _rot_T(R, pp_dddot + k_h * h_ddot) - _cross(w_dot, q) - _cross(w, q_dot + RT_r_dot)
    s_ref_ddot = _dot(l, q_ddot) / l[0]
    return (
        s_ref_ddot
        - (k1 + k2) * (s_dot - s_ref_dot)
        - (k1 * k2 + gamma2) * (s - s_ref)
        + gamma1 * (y_dot[0] + k2 * y[0])
    )  # (18), erratum E2


@_jit
def exp_so3(phi):
    """exp(hat(phi)) by Rodrigues' formula with model/so3.py's series below t^2 = 0.01."""
    t2 = phi[0] * phi[0] + phi[1] * phi[1] + phi[2] * phi[2]
    if t2 < 0.01:
        A = 0.0
        B = 0.0
        power = 1.0
        for k in range(6):
            A += power * _SERIES[k, 0]
            B += power * _SERIES[k, 1]
            power *= t2
    else:  # t2 >= 0.01: model.so3.exp's "small" branch (t2 < 1e-8) cannot apply
        t = math.sqrt(t2)
        A = math.sin(t) / t
        B = (1.0 - math.cos(t)) / (t * t)
    c = 1.0 - B * t2
    R = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            R[i, j] = phi[i] * phi[j] * B
    R[0, 1] += -phi[2] * A
    R[0, 2] += phi[1] * A
    R[1, 0] += phi[2] * A
    R[1, 2] += -phi[0] * A
    R[2, 0] += -phi[1] * A
    R[2, 1] += phi[0] * A
    R[0, 0] += c
    R[1, 1] += c
    R[2, 2] += c
    return R


@_jit
def step(p, R, s, s_dot, w, u_LI, theta, w_dot, s_ddot, u_LI_dot, theta_dot, dt):
    """Explicit Euler of (1) and the update laws, R <- R exp(dt hat(w)) (model.vnf.step).
    Returns the next (p, R, s, s_dot, w, u_LI, theta)."""
    v = np.zeros(3)
    v[0] = s
    p_next = p + dt * _rot(R, v)
    R_next = _matmul(R, exp_so3(dt * w))
    return (
        p_next,
        R_next,
        s + dt * s_dot,
        s_dot + dt * s_ddot,
        w + dt * w_dot,
        u_LI + dt * u_LI_dot,
        theta + dt * theta_dot,
    )


@_jit
def _pack(out, w_dot, s_ddot, u_LI_dot, theta_dot, R, s, s_dot, w, p_dddot):
    out[0:3] = w_dot
    out[3] = s_ddot
    out[4] = u_LI_dot
    out[5] = theta_dot
    p_dot, p_ddot = velocity_and_acceleration(R, s, s_dot, w)
    out[6:9] = p_dot
    out[9:12] = p_ddot
    out[12:15] = p_dddot


@_jit
def follower_layer(p, R, s, s_dot, w, u_LI, theta,
                   pp, pR, ps, ps_dot, pw, pw_dot, ps_ddot, age, predictor, dt, l, VG):  # fmt: skip
    """The VNF layer of follower N_j from its predecessor's VnfMsg (pp, pR, ps, ps_dot, pw,
    pw_dot, ps_ddot) of age ``age`` ticks (agent.core._follower_rates):

        age 0   stage A on the predecessor's same-tick kinematics; s_ddot = c + b s_ddot_pred
                with c from stage B on its jerk without its s_ddot, b the chain coefficient;
                own jerk = jerk(w_dot, 0) + R e1 s_ddot
        age > 0 the predecessor propagated by its age with its own rates (u_LI_dot, theta_dot
                zero) if ``predictor``; stages A and B on its kinematics; jerk(w_dot, s_ddot)
    Returns the output array (module docstring)."""
    out = np.zeros(OUT_SIZE)
    if age == 0:
        pp_dot, pp_ddot = velocity_and_acceleration(pR, ps, ps_dot, pw)
        w_dot, u_LI_dot, theta_dot, q, q_dot, RT_r_dot, y, y_dot, s_ref, s_ref_dot, wl = twist_rate(
            pp, pp_dot, pp_ddot, p, R, s, w, u_LI, theta, l, VG
        )
        pred_jerk0 = jerk(pR, ps, ps_dot, pw, pw_dot, 0.0)
        c = speed_rate(pp_ddot, pred_jerk0, R, s, s_dot, w, l, w_dot, q, q_dot, RT_r_dot, y,
                       y_dot, s_ref, s_ref_dot, wl, VG)  # fmt: skip
        b = _dot(l, _rot_T(R, pR[:, 0])) / l[0]  # chain_coefficient
        s_ddot = c + b * ps_ddot
        p_dddot = jerk(R, s, s_dot, w, w_dot, 0.0) + R[:, 0] * s_ddot
    else:
        qp, qR, qs, qs_dot, qw = pp.copy(), pR.copy(), ps, ps_dot, pw.copy()
        if predictor:
            for _ in range(age):
                qp, qR, qs, qs_dot, qw, _u, _t = step(
                    qp, qR, qs, qs_dot, qw, 0.0, 0.0, pw_dot, ps_ddot, 0.0, 0.0, dt
                )
        pp_dot, pp_ddot = velocity_and_acceleration(qR, qs, qs_dot, qw)
        pp_dddot = jerk(qR, qs, qs_dot, qw, pw_dot, ps_ddot)
        w_dot, u_LI_dot, theta_dot, q, q_dot, RT_r_dot, y, y_dot, s_ref, s_ref_dot, wl = twist_rate(
            qp, pp_dot, pp_ddot, p, R, s, w, u_LI, theta, l, VG
        )
        s_ddot = speed_rate(pp_ddot, pp_dddot, R, s, s_dot, w, l, w_dot, q, q_dot, RT_r_dot, y,
                            y_dot, s_ref, s_ref_dot, wl, VG)  # fmt: skip
        p_dddot = jerk(R, s, s_dot, w, w_dot, s_ddot)
    _pack(out, w_dot, s_ddot, u_LI_dot, theta_dot, R, s, s_dot, w, p_dddot)
    return out


@_jit
def head_layer(p, R, s, s_dot, w, u_LI, theta, s_ref, u, u_dot, eta, chain_form, VG):
    """The VNF layer of the forefront VNF N_1 from the operator input u_user = u and its rate
    (model.forefront.leader_update with the scales eta = (eta1, eta2, eta3)); its jerk takes
    the chain form jerk(w_dot, 0) + R e1 s_ddot if ``chain_form``. Returns the output array with
    s_ref_dot = eta1 u1 last."""
    k1, gamma2, k2 = VG[6], VG[7], VG[8]
    s_ref_dot = eta[0] * u[0]
    s_ref_ddot = eta[0] * u_dot[0]
    w_ref = np.empty(3)  # (u_LI, -eta3 u3, -eta2 u2)
    w_ref[0], w_ref[1], w_ref[2] = 0.0, -eta[2] * u[2], -eta[1] * u[1]
    w_ref_dot = np.empty(3)
    w_ref_dot[1], w_ref_dot[2] = -eta[2] * u_dot[2], -eta[1] * u_dot[1]
    u_LI_dot, theta_dot = roll_law(w_ref, s_ref, R, u_LI, theta, VG)  # (11)-(12)
    w_ref[0] = u_LI
    w_ref_dot[0] = u_LI_dot
    w_dot = w_ref_dot - k1 * (w - w_ref)
    s_ddot = s_ref_ddot - (k1 + k2) * (s_dot - s_ref_dot) - (k1 * k2 + gamma2) * (s - s_ref)
    if chain_form:
        p_dddot = jerk(R, s, s_dot, w, w_dot, 0.0) + R[:, 0] * s_ddot
    else:
        p_dddot = jerk(R, s, s_dot, w, w_dot, s_ddot)
    out = np.zeros(OUT_SIZE)
    _pack(out, w_dot, s_ddot, u_LI_dot, theta_dot, R, s, s_dot, w, p_dddot)
    out[15] = s_ref_dot
    return out


# ---------------------------------------------------------------------------------------------
# The local layer (model/local_control.py)


@_jit
def aero_jacobian(v, LG):
    """d f_v / d v with the estimated coefficients (erratum E4; model.airframe.aero_jacobian)."""
    k = 0.5 * LG[9] * LG[10]
    C0_Z, Ca_Z, Cb_Y, C0_X, CA_X = LG[11], LG[12], LG[13], LG[14], LG[15]
    speed = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    u = v / speed
    wz = C0_Z * speed + Ca_Z * v[2]
    dwz = C0_Z * u
    dwz[2] += Ca_Z
    J = np.empty((3, 3))
    J[0, :] = (-2.0 * k * C0_X) * v - (2.0 * k * CA_X) * wz * dwz
    J[1, :] = (-k * Cb_Y) * v[1] * u
    J[1, 1] -= (k * Cb_Y) * speed
    J[2, :] = -k * (wz * u + speed * dwz)
    return J


@_jit
def _hat(x):
    S = np.zeros((3, 3))
    S[0, 1], S[0, 2] = -x[2], x[1]
    S[1, 0], S[1, 2] = x[2], -x[0]
    S[2, 0], S[2, 1] = -x[1], x[0]
    return S


@_jit
def _det3(a00, a01, a02, a10, a11, a12, a20, a21, a22):
    return (
        a00 * (a11 * a22 - a12 * a21)
        - a01 * (a10 * a22 - a12 * a20)
        + a02 * (a10 * a21 - a11 * a20)
    )


@_jit
def _minor(G, a, b, c):
    """det of the columns a, b, c of the 3 x 4 G."""
    return _det3(G[0, a], G[0, b], G[0, c], G[1, a], G[1, b], G[1, c], G[2, a], G[2, b], G[2, c])


@_jit
def _null_vector(G):
    """n_i = (-1)^i det(G without column i): G n = 0, |n|^2 = det(G G^T)."""
    nv = np.empty(4)
    nv[0] = _minor(G, 1, 2, 3)
    nv[1] = -_minor(G, 0, 2, 3)
    nv[2] = _minor(G, 0, 1, 3)
    nv[3] = -_minor(G, 0, 1, 2)
    return nv


@_jit
def local_layer(p_N, p_dot_N, p_ddot_N, p_dddot_N, R_N, w_N,
                p_B, R_B, p_dot, p_ddot, v_w, v_w_dot, LG):  # fmt: skip
    """The local control layer (21)-(27) of one UAV (model.local_control.local_control):
    returns (ok, u) with u = (f_t_dot, omega_B). ``ok`` is False when G1 is not well
    conditioned (RANK3_MIN): the caller then runs the numpy code's SVD form of (27)."""
    b_a, k_a, eps, gamma, k = LG[0], LG[1], LG[2], LG[3], LG[4]
    k_r, k_s, m, g = LG[5], LG[6], LG[7], LG[8]
    e = p_B - p_N
    e_dot = p_dot - p_dot_N
    e_ddot = p_ddot - p_ddot_N
    a_des = p_ddot_N - b_a * e_dot - k_a * e
    nu_a = a_des - p_ddot
    a_des_dot = p_dddot_N - b_a * e_ddot - k_a * e_dot
    u_nua = -k * nu_a + gamma * (e_dot + eps * e)  # (23)
    v = _rot_T(R_B, p_dot - v_w)  # relative wind in {B}
    gravity = np.zeros(3)
    gravity[2] = g
    f = m * _rot_T(R_B, p_ddot - gravity)  # measured body force
    body_acc = _rot_T(R_B, p_ddot - v_w_dot)
    body_jerk = _rot_T(R_B, a_des_dot - u_nua)
    J = aero_jacobian(v, LG)
    G1 = np.zeros((3, 4))
    G1[0, 0] = 1.0
    G1[:, 1:] = _matmul(J, _hat(v)) - _hat(f)  # (24)
    d1 = -_matvec(J, body_acc) + m * body_jerk  # (24)
    R_BN = _matmul(R_B.T, R_N)
    RwN = _matmul(R_BN, _hat(w_N))
    d2 = RwN[:, 1].copy()  # (25)
    d3 = RwN[:, 0].copy()  # (26), erratum E3
    d2[0] -= k_r * (0.0 - R_BN[0, 1])
    d2[1] -= k_r * (1.0 - R_BN[1, 1])
    d2[2] -= k_r * (0.0 - R_BN[2, 1])
    d3[0] -= k_s * (1.0 - R_BN[0, 0])
    d3[1] -= k_s * (0.0 - R_BN[1, 0])
    d3[2] -= k_s * (0.0 - R_BN[2, 0])

    # (27) with rank(G1) = 3 (model.local_control._hierarchy_rank3)
    nv = _null_vector(G1)
    M = _matmul(G1, G1.T)
    det = nv[0] * nv[0] + nv[1] * nv[1] + nv[2] * nv[2] + nv[3] * nv[3]
    tr = M[0, 0] + M[1, 1] + M[2, 2]
    e2 = 0.5 * (tr * tr - np.sum(M * M))
    u = np.zeros(4)
    if not det > RANK3_MIN * tr * e2:
        return False, u
    u1 = _matvec(G1.T, _solve3(M, d1))  # G1^T M^-1 d1
    nv = nv / math.sqrt(det)
    # G2 = [0, -e2^], G3 = [0, -e1^] act on the body-rate part (n1, n2, n3) = nv[1:]
    a_2 = np.empty(3)  # -e2 x (n1, n2, n3) = (-n3, 0, n1)
    a_2[0], a_2[1], a_2[2] = -nv[3], 0.0, nv[1]
    a_3 = np.empty(3)  # -e1 x (n1, n2, n3) = (0, n3, -n2)
    a_3[0], a_3[1], a_3[2] = 0.0, nv[3], -nv[2]
    r_2 = d2.copy()  # d2 - G2 u1
    r_2[0] -= -u1[3]
    r_2[2] -= u1[1]
    r_3 = d3.copy()  # d3 - G3 u1
    r_3[1] -= u1[3]
    r_3[2] -= -u1[2]
    n2 = _dot(a_2, a_2)
    n3 = _dot(a_3, a_3)
    if n2 > PINV_ATOL * PINV_ATOL:  # level 2 acts on the null direction
        gain = _dot(a_2, r_2) / n2
    elif n3 > PINV_ATOL * PINV_ATOL:  # it cannot: level 3 does
        gain = _dot(a_3, r_3) / n3
    else:
        gain = 0.0
    for i in range(4):
        u[i] = u1[i] + nv[i] * gain
    return True, u
