"""Virtual frame layer, follower VNF N_j+1 (Sec. II of Lee & Lee).

Every function is pure and batched over a leading axis of n followers: follower i uses the
kinematics of its own predecessor in row i of ``FrameKinematics``.

Symbols (NED inertial frame {O}, e3 down; see model/states.py):
    h       formation error h_j,j+1 = p_Nj - p_Nj+1 - R_Nj+1 l_j in {O} [m]            (5)
    l       l_j, the desired position of N_j seen from N_j+1, in {N_j+1}, l(1) > 0     (5)
    q       R_Nj+1^T (p_Nj_dot + k_h h), the compact form of (10) with (14) (docs/CONVENTIONS.md):
            v_ref = e1 (l . q) / l1,  w_ref = (e1 x q) / l1 + (l / l1) u_LI
    s_ref   e1^T v_ref, the reference forward speed [m/s]
    w_ref   omega_ref_Nj+1, the reference body rate [rad/s]
    w_bar   w_ref - (l / l1) u_LI, the part of w_ref independent of the roll input
    a_g     w_bar x v_ref - g R^T e3, the "sum of accelerations" of the roll law [m/s^2]
    phi     bank-angle error atan2(a_g(2), -a_g(3)) [rad]

Errata (docs/ERRATA.md, with their derivations), implemented corrected:
    E1: (14) is u_C = K_h D(2,1,1) R_Nj^T h (transpose), so h_dot = -k_h h.
    E2: (18) has + gamma1 D(1,0,0)(d/dt(R^T h) + k2 R^T h).
    E5: (11) is u_LI_dot = -b_w u_LI + k_w theta.

Constraint (2) holds by construction: a VNF's body velocity is s e1, never anything else.

The follower update splits in two stages because in the zero-delay ("chain") pattern the
predecessor's jerk, which needs its own s_ddot, enters only the speed law (18):
    stage A ``twist_rate``: h, the reference twist and its first derivative, w_dot (16), the roll
        law (11)-(12); needs the predecessor's p, p_dot, p_ddot only.
    stage B ``speed_rate``: v_ref_ddot and s_ddot (18); needs the predecessor's p_dddot, in which
        s_ddot_j enters affinely: s_ddot_j+1 = c + b s_ddot_j with b from ``chain_coefficient``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from platoon.model.gains import VnfGains
from platoon.model.so3 import cross, exp, hat, rotate, rotate_T
from platoon.model.states import VnfRates, VnfState

E1 = np.array([1.0, 0.0, 0.0])
_E1_CROSS_T = hat(E1).T  # q @ _E1_CROSS_T = e1 x q, row by row


@dataclass(frozen=True, slots=True, kw_only=True)
class FrameKinematics:
    """Position and its first three time derivatives of n frames, all in {O}."""

    p: np.ndarray  # (n, 3) [m]
    p_dot: np.ndarray  # (n, 3) [m/s]
    p_ddot: np.ndarray  # (n, 3) [m/s^2]
    p_dddot: np.ndarray  # (n, 3) [m/s^3]


def velocity_and_acceleration(x: VnfState) -> tuple[np.ndarray, np.ndarray]:
    """p_dot = R s e1 (1)-(2) and p_ddot = R (v_dot + w x v) with v = s e1 (after (18)).

    With w x e1 = (0, w3, -w2): p_ddot = R_col1 s_dot + s (w3 R_col2 - w2 R_col3).
    """
    R, s = x.R, x.s[:, None]
    p_dot = R[:, :, 0] * s
    p_ddot = R[:, :, 0] * x.s_dot[:, None] + s * (
        R[:, :, 1] * x.w[:, 2:3] - R[:, :, 2] * x.w[:, 1:2]
    )
    return p_dot, p_ddot


def jerk(x: VnfState, w_dot: np.ndarray, s_ddot: np.ndarray) -> np.ndarray:
    """p_dddot = R (v_ddot + 2 w x v_dot + w_dot x v + w x (w x v)) (after (18)), shape (n, 3).

    With v = s e1: 2 w x v_dot + w_dot x v = t x e1 for t = 2 s_dot w + s w_dot, t x e1 =
    (0, t3, -t2); and w x (w x e1) = w1 w - |w|^2 e1.
    """
    w, s = x.w, x.s
    t = 2.0 * x.s_dot[:, None] * w + s[:, None] * w_dot
    body = (s * w[:, 0])[:, None] * w
    body[:, 0] += s_ddot - s * np.einsum("ni,ni->n", w, w)
    body[:, 1] += t[:, 2]
    body[:, 2] -= t[:, 1]
    return rotate(x.R, body)


def kinematics(x: VnfState, rates: VnfRates) -> FrameKinematics:
    """All the frame kinematics a follower or the local layer needs, from a state and its rates."""
    p_dot, p_ddot = velocity_and_acceleration(x)
    return FrameKinematics(
        p=x.p, p_dot=p_dot, p_ddot=p_ddot, p_dddot=jerk(x, rates.w_dot, rates.s_ddot)
    )


def formation_error(p_pred: np.ndarray, x: VnfState, l: np.ndarray) -> np.ndarray:
    """h_j,j+1 = p_Nj - p_Nj+1 - R_Nj+1 l_j (5), in {O}, shape (n, 3)."""
    return p_pred - x.p - rotate(x.R, l)


def roll_law(
    w_bar: np.ndarray,
    s_ref: np.ndarray,
    x: VnfState,
    gains: VnfGains,
    g: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Roll motion of a VNF, (11)-(12): returns (u_LI_dot, theta_dot), each (n,).

    a_g = w_bar x v_ref - g R^T e3 with v_ref = s_ref e1; phi = atan2(a_g(2), -a_g(3));
    u_LI_dot = -b_w u_LI + k_w theta                                        (11), erratum E5
    theta_dot = -u_LI - b_theta theta + k_theta phi tanh(|D(0,1,1) a_g| / g)   (12)
    """
    # w_bar x (s_ref e1) = s_ref (0, w_bar3, -w_bar2); R^T e3 is the third row of R.
    a2 = s_ref * w_bar[:, 2] - g * x.R[:, 2, 1]
    a3 = -s_ref * w_bar[:, 1] - g * x.R[:, 2, 2]
    phi = np.arctan2(a2, -a3)
    u_LI_dot = -gains.b_w * x.u_LI + gains.k_w * x.theta  # (11)
    theta_dot = (
        -x.u_LI - gains.b_theta * x.theta + gains.k_theta * phi * np.tanh(np.hypot(a2, a3) / g)
    )  # (12)
    return u_LI_dot, theta_dot


@dataclass(frozen=True, slots=True, kw_only=True)
class TwistStage:
    """Everything stage A computes; stage B and the diagnostics read it."""

    h: np.ndarray  # (n, 3) formation error in {O} (5)
    h_dot: np.ndarray  # (n, 3)
    q: np.ndarray  # (n, 3) R^T (p_j_dot + k_h h), in {N_j+1}
    q_dot: np.ndarray  # (n, 3) its time derivative (of the coordinates)
    RT_r_dot: np.ndarray  # (n, 3) R^T d/dt (p_j_dot + k_h h)
    y: np.ndarray  # (n, 3) R_Nj+1^T h
    y_dot: np.ndarray  # (n, 3) d/dt (R_Nj+1^T h) = -w x y + R^T h_dot
    s_ref: np.ndarray  # (n,) reference speed (10)
    s_ref_dot: np.ndarray  # (n,)
    w_ref: np.ndarray  # (n, 3) reference body rate (10)
    w_ref_dot: np.ndarray  # (n, 3)
    w_dot: np.ndarray  # (n, 3) twist update (16)
    u_LI_dot: np.ndarray  # (n,) (11)
    theta_dot: np.ndarray  # (n,) (12)
    wl: np.ndarray  # (n, 3) w x l, in {N_j+1}


def twist_rate(
    p: np.ndarray,
    p_dot: np.ndarray,
    p_ddot: np.ndarray,
    x: VnfState,
    l: np.ndarray,
    gains: VnfGains,
    g: float,
) -> TwistStage:
    """Stage A of the follower update: reference twist (10) with u_C from (14, corrected, E1) and
    u_LI from (11)-(12), its exact derivative, and the angular update law (16).

    p, p_dot, p_ddot: the predecessor N_j's position, velocity, acceleration in {O}, (n, 3).
    x: the followers N_j+1; l: l_j in {N_j+1}, (n, 3).

        h_dot  = p_j_dot - R (v + w x l),  v = s e1
        q      = R^T (p_j_dot + k_h h),    q_dot = -w x q + R^T (p_j_ddot + k_h h_dot)
        w_ref  = (e1 x q)/l1 + (l/l1) u_LI,    w_ref_dot = (e1 x q_dot)/l1 + (l/l1) u_LI_dot
        w_dot  = w_ref_dot - k1 (w - w_ref) + gamma1 l x y,   y = R^T h            (16)
    """
    k_h = gains.k_h
    l1 = l[:, 0]
    n = len(x.s)
    v = np.zeros((n, 3))
    v[:, 0] = x.s
    h = formation_error(p, x, l)  # (5)
    wl = cross(x.w, l)
    h_dot = p_dot - rotate(x.R, v + wl)
    r_dot = p_ddot + k_h * h_dot
    # the four vectors stage A and B need in {N_j+1}, rotated in one batched product:
    # row i of (V R) is (R^T V_i)^T
    body = np.empty((n, 4, 3))
    body[:, 0], body[:, 1], body[:, 2], body[:, 3] = p_dot + k_h * h, r_dot, h, h_dot
    body = body @ x.R
    q, RT_r_dot, y, RT_h_dot = body[:, 0], body[:, 1], body[:, 2], body[:, 3]
    q_dot = RT_r_dot - cross(x.w, q)

    s_ref = np.einsum("ni,ni->n", l, q) / l1  # (10), first row
    s_ref_dot = np.einsum("ni,ni->n", l, q_dot) / l1
    w_bar = (q @ _E1_CROSS_T) / l1[:, None]  # (e1 x q) / l1, e1 x q = (0, -q3, q2)
    w_bar_dot = (q_dot @ _E1_CROSS_T) / l1[:, None]
    u_LI_dot, theta_dot = roll_law(w_bar, s_ref, x, gains, g)
    w_ref = w_bar + l * (x.u_LI / l1)[:, None]  # (10), second row
    w_ref_dot = w_bar_dot + l * (u_LI_dot / l1)[:, None]

    w_dot = w_ref_dot - gains.k1 * (x.w - w_ref) + gains.gamma1 * cross(l, y)  # (16)
    return TwistStage(
        h=h,
        h_dot=h_dot,
        q=q,
        q_dot=q_dot,
        RT_r_dot=RT_r_dot,
        y=y,
        y_dot=RT_h_dot - cross(x.w, y),
        wl=wl,
        s_ref=s_ref,
        s_ref_dot=s_ref_dot,
        w_ref=w_ref,
        w_ref_dot=w_ref_dot,
        w_dot=w_dot,
        u_LI_dot=u_LI_dot,
        theta_dot=theta_dot,
    )


def reference_speed_ddot(
    a: TwistStage,
    p_ddot: np.ndarray,
    p_dddot: np.ndarray,
    x: VnfState,
    l: np.ndarray,
    k_h: float,
    own_p_ddot: np.ndarray | None = None,
) -> np.ndarray:
    """s_ref_ddot = l . q_ddot / l1 (second derivative of the first row of (10)), shape (n,).

        h_ddot = p_j_ddot - p_Nj+1_ddot - R (w x (w x l) + w_dot x l)
        q_ddot = -w_dot x q - w x q_dot - w x (R^T r_dot) + R^T (p_j_dddot + k_h h_ddot)
    with w_dot the follower's own update (16), already in ``a``; own_p_ddot: p_Nj+1_ddot when
    the caller has it already (``velocity_and_acceleration(x)[1]``).
    """
    p_f_ddot = velocity_and_acceleration(x)[1] if own_p_ddot is None else own_p_ddot
    h_ddot = p_ddot - p_f_ddot - rotate(x.R, cross(x.w, a.wl) + cross(a.w_dot, l))
    q_ddot = (
        rotate_T(x.R, p_dddot + k_h * h_ddot)
        - cross(a.w_dot, a.q)
        - cross(x.w, a.q_dot + a.RT_r_dot)  # w x q_dot + w x (R^T r_dot)
    )
    return np.einsum("ni,ni->n", l, q_ddot) / l[:, 0]


def speed_rate(
    a: TwistStage,
    p_ddot: np.ndarray,
    p_dddot: np.ndarray,
    x: VnfState,
    l: np.ndarray,
    gains: VnfGains,
    own_p_ddot: np.ndarray | None = None,
) -> np.ndarray:
    """Stage B: the speed update law (18), corrected sign (E2), returns s_ddot (n,).

        s_ddot = s_ref_ddot - (k1 + k2)(s_dot - s_ref_dot) - (k1 k2 + gamma2)(s - s_ref)
                 + gamma1 e1^T (d/dt(R^T h) + k2 R^T h)                                (18)
    with y = R^T h and its derivative y_dot from stage A.
    """
    k1, k2 = gains.k1, gains.k2
    s_ref_ddot = reference_speed_ddot(a, p_ddot, p_dddot, x, l, gains.k_h, own_p_ddot)
    return (
        s_ref_ddot
        - (k1 + k2) * (x.s_dot - a.s_ref_dot)
        - (k1 * k2 + gains.gamma2) * (x.s - a.s_ref)
        + gains.gamma1 * (a.y_dot[:, 0] + k2 * a.y[:, 0])
    )  # (18), erratum E2


def chain_coefficient(R_pred: np.ndarray, x: VnfState, l: np.ndarray) -> np.ndarray:
    """b_j+1 = l^T R_Nj+1^T R_Nj e1 / l1: d s_ddot_j+1 / d s_ddot_j (docs/CONVENTIONS.md,
    "Information patterns"), shape (n,). s_ddot_j enters p_j_dddot as R_Nj e1 s_ddot_j, and
    only through q_ddot."""
    return np.einsum("ni,ni->n", l, rotate_T(x.R, R_pred[:, :, 0])) / l[:, 0]


def follower_update(
    pred: FrameKinematics, x: VnfState, l: np.ndarray, gains: VnfGains, g: float
) -> tuple[VnfRates, TwistStage]:
    """The whole follower update for a known predecessor (its jerk included): (16), (18), (11),
    (12). Returns the rates and stage A's quantities (h, the reference twist) for diagnostics."""
    a = twist_rate(pred.p, pred.p_dot, pred.p_ddot, x, l, gains, g)
    s_ddot = speed_rate(a, pred.p_ddot, pred.p_dddot, x, l, gains)
    return VnfRates(w_dot=a.w_dot, s_ddot=s_ddot, u_LI_dot=a.u_LI_dot, theta_dot=a.theta_dot), a


def step(x: VnfState, rates: VnfRates, dt: float) -> VnfState:
    """Explicit Euler of the VNF kinematics (1) and its update laws, as in the paper (Sec. IV);
    the attitude by Lie-Euler R <- R expm(dt hat(w)) (docs/CONVENTIONS.md, "Euler on SO(3)").
    Derivatives at the old state."""
    n = len(x.s)
    v = np.zeros((n, 3))
    v[:, 0] = x.s
    return VnfState(
        p=x.p + dt * rotate(x.R, v),
        R=x.R @ exp(dt * x.w),
        s=x.s + dt * x.s_dot,
        s_dot=x.s_dot + dt * rates.s_ddot,
        w=x.w + dt * rates.w_dot,
        u_LI=x.u_LI + dt * rates.u_LI_dot,
        theta=x.theta + dt * rates.theta_dot,
    )
