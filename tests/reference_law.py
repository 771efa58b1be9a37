"""The test reference of the control law: the paper's equations transcribed in numpy, batched
over a leading axis of n rows, independently of model/law.py (the compiled law the product
runs). tests/test_vnf.py, test_forefront.py, test_local_control.py and test_so3.py check this
transcription against the paper (finite differences, the Lyapunov identity, the convergence
rates, the hierarchy's properties); tests/test_kernel.py checks every entry point of the
compiled law against it at random gains and states.

Sections: the VNF layer (Sec. II, (5)-(18), errata E1, E2, E5), the forefront VNF (Sec. IV),
safe flight (model/law.py, safe_layer), the local layer (Sec. III, (21)-(27), errata E3, E4).
"""

from __future__ import annotations

import functools
import itertools
from dataclasses import dataclass

import numpy as np
from platoon.model.airframe import AeroCoefficients, Airframe, aero_jacobian
from platoon.model.gains import LocalGains, OperatorScale, VnfGains
from platoon.model.so3 import cross, exp, hat, rotate, rotate_T
from platoon.model.states import AirframeCommand, AirframeMeasurement, VnfRates, VnfState

# ---------------------------------------------------------------------------------------------
# The VNF layer (Sec. II)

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


# ---------------------------------------------------------------------------------------------
# The forefront VNF (Sec. IV)


def leader_update(
    x: VnfState,
    s_ref: np.ndarray,
    u: np.ndarray,
    u_dot: np.ndarray,
    scale: OperatorScale,
    gains: VnfGains,
    g: float,
) -> tuple[VnfRates, np.ndarray]:
    """Rates of the leader VNF(s) x (n = 1 normally) and of its reference speed s_ref (n,).

    u, u_dot: operator input u_user and its time derivative, (3,) or (n, 3).
    Returns (rates, s_ref_dot).
    """
    n = len(x.s)
    u = np.asarray(u, dtype=float).reshape(-1, 3)
    u_dot = np.asarray(u_dot, dtype=float).reshape(-1, 3)
    s_ref_dot = scale.eta1 * u[:, 0]
    s_ref_ddot = scale.eta1 * u_dot[:, 0]
    w_ref = np.empty((n, 3))  # (u_LI, -eta3 u3, -eta2 u2)
    w_ref[:, 1] = -scale.eta3 * u[:, 2]
    w_ref[:, 2] = -scale.eta2 * u[:, 1]
    w_ref_dot = np.empty((n, 3))
    w_ref_dot[:, 1] = -scale.eta3 * u_dot[:, 2]
    w_ref_dot[:, 2] = -scale.eta2 * u_dot[:, 1]
    w_ref[:, 0] = 0.0  # w_bar: the roll-independent part, for the roll law
    u_LI_dot, theta_dot = roll_law(w_ref, s_ref, x, gains, g)  # (11)-(12)
    w_ref[:, 0] = x.u_LI
    w_ref_dot[:, 0] = u_LI_dot
    w_dot = w_ref_dot - gains.k1 * (x.w - w_ref)
    e_v = x.s - s_ref
    e_v_dot = x.s_dot - s_ref_dot
    s_ddot = (
        s_ref_ddot - (gains.k1 + gains.k2) * e_v_dot - (gains.k1 * gains.k2 + gains.gamma2) * e_v
    )
    rates = VnfRates(w_dot=w_dot, s_ddot=s_ddot, u_LI_dot=u_LI_dot, theta_dot=theta_dot)
    return rates, s_ref_dot


# ---------------------------------------------------------------------------------------------
# Safe flight

K_LEVEL = 0.5  # [1/s] flight-path levelling rate


def safe_flight_update(
    x: VnfState, gains: VnfGains, g: float, k_level: float = K_LEVEL
) -> VnfRates:
    """Rates of n VNFs in safe flight (level flight path, constant speed)."""
    n = len(x.s)
    R = x.R
    sin_gamma = np.clip(-R[:, 2, 0], -1.0, 1.0)
    cos_gamma = np.sqrt(np.maximum(1.0 - sin_gamma * sin_gamma, 1e-12))
    gamma = np.arcsin(sin_gamma)
    gamma_dot = -(R[:, 2, 1] * x.w[:, 2] - R[:, 2, 2] * x.w[:, 1]) / cos_gamma
    w_bar = np.zeros((n, 3))
    w_bar[:, 1] = -k_level * gamma
    u_LI_dot, theta_dot = roll_law(w_bar, x.s, x, gains, g)  # (11)-(12), v_ref = s e1
    w_ref = w_bar.copy()
    w_ref[:, 0] = x.u_LI
    w_ref_dot = np.zeros((n, 3))
    w_ref_dot[:, 0] = u_LI_dot
    w_ref_dot[:, 1] = -k_level * gamma_dot
    w_dot = w_ref_dot - gains.k1 * (x.w - w_ref)
    s_ddot = -(gains.k1 + gains.k2) * x.s_dot  # s_ref = s: e_v = 0, e_v_dot = s_dot
    return VnfRates(w_dot=w_dot, s_ddot=s_ddot, u_LI_dot=u_LI_dot, theta_dot=theta_dot)


# ---------------------------------------------------------------------------------------------
# The local layer (Sec. III)

# Absolute singular-value floor of the pseudo-inverses of (27) (docs/CONVENTIONS.md): values below
# max(PINV_RTOL * s_max, PINV_ATOL) count as zero. A purely relative cutoff inverts the round-off
# of G3 P2 when rank([G1; G2]) = 4 and the roll rate explodes.
PINV_RTOL = 1e-9
PINV_ATOL = 1e-9

E2 = np.array([0.0, 1.0, 0.0])
E3 = np.array([0.0, 0.0, 1.0])
_G2 = np.zeros((3, 4))
_G2[:, 1:] = -hat(E2)  # G2 = [0, -e2^] (25)
_G3 = np.zeros((3, 4))
_G3[:, 1:] = -hat(E1)  # G3 = [0, -e1^] (26)


@functools.lru_cache(maxsize=16)
def _constant_objectives(n: int) -> tuple[np.ndarray, np.ndarray]:
    """G2 and G3 of (25)-(26) for n UAVs: constants, built once per batch size (read-only)."""
    return np.broadcast_to(_G2, (n, 3, 4)), np.broadcast_to(_G3, (n, 3, 4))


def pinv(A: np.ndarray) -> np.ndarray:
    """Moore-Penrose pseudo-inverse of a batch (n, r, c) with the absolute cutoff above."""
    U, S, Vt = np.linalg.svd(A, full_matrices=False)
    cutoff = np.maximum(PINV_RTOL * S[..., :1], PINV_ATOL)
    S_inv = np.where(S > cutoff, 1.0 / np.where(S > cutoff, S, 1.0), 0.0)
    return np.swapaxes(Vt, -1, -2) @ (S_inv[..., :, None] * np.swapaxes(U, -1, -2))


def solve_hierarchy(
    G1: np.ndarray, d1: np.ndarray, G2: np.ndarray, d2: np.ndarray, G3: np.ndarray, d3: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Null-space hierarchical control (27), batched: G_i (n, 3, 4), d_i (n, 3).

        u1 = G1^+ d1
        u2 = u1 + P1 (G2 P1)^+ (d2 - G2 u1),    P1 = I - G1^+ G1
        u  = u2 + P2 (G3 P2)^+ (d3 - G3 u2),    P2 = P1 - (G2 P1)^+ G2 P1
    Returns (u, u1, u2), each (n, 4).

    Rows where G1 is well conditioned (the normal case) take ``_hierarchy_rank3``, the same
    formulas specialised to rank(G1) = 3; the others take the literal SVD form.
    """
    nv = _null_vector(G1)
    M = G1 @ np.swapaxes(G1, -1, -2)
    fast = _well_conditioned(M, np.einsum("ni,ni->n", nv, nv))  # Cauchy-Binet: |n|^2 = det M
    if fast.all():
        return _hierarchy_rank3(G1, d1, G2, d2, G3, d3, nv, M)
    out = _hierarchy_svd(G1, d1, G2, d2, G3, d3)
    if fast.any():
        f = fast
        quick = _hierarchy_rank3(G1[f], d1[f], G2[f], d2[f], G3[f], d3[f], nv[f], M[f])
        for full, part in zip(out, quick, strict=True):
            full[fast] = part
    return out


def _hierarchy_svd(
    G1: np.ndarray, d1: np.ndarray, G2: np.ndarray, d2: np.ndarray, G3: np.ndarray, d3: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(27) literally, with the absolute-cutoff pseudo-inverse."""
    G1p = pinv(G1)
    u1 = (G1p @ d1[..., None])[..., 0]
    P1 = np.eye(4) - G1p @ G1
    G2P1 = G2 @ P1
    G2P1p = pinv(G2P1)
    u2 = u1 + (P1 @ (G2P1p @ (d2 - (G2 @ u1[..., None])[..., 0])[..., None]))[..., 0]
    P2 = P1 - G2P1p @ G2P1
    G3P2p = pinv(G3 @ P2)
    u = u2 + (P2 @ (G3P2p @ (d3 - (G3 @ u2[..., None])[..., 0])[..., None]))[..., 0]
    return u, u1, u2


# G1 counts as well conditioned when lambda_min(M) >= RANK3_MIN * tr(M) with M = G1 G1^T, which
# bounds its condition number by 1/sqrt(RANK3_MIN) = 1000, so the normal equations below lose at
# most ~1e-10 relative accuracy. lambda_min is bounded below without an eigen-solver by
# det(M) / e2(M), e2 = (tr(M)^2 - |M|_F^2) / 2 = sum of the pairwise eigenvalue products
# >= lambda_max lambda_mid. (In the paper scenario cond(G1) is about 150-200.)
RANK3_MIN = 1e-6


def _levi_civita_4() -> np.ndarray:
    """The 4D Levi-Civita symbol eps_ijkl arranged (jkl, i) so that, for the rows r1, r2, r3 of
    G, (r1 (x) r2 (x) r3).reshape(64) @ _EPS4 = eps_ijkl r1_j r2_k r3_l."""
    eps = np.zeros((4, 4, 4, 4))
    for perm in itertools.permutations(range(4)):
        inversions = sum(perm[a] > perm[b] for a in range(4) for b in range(a + 1, 4))
        eps[perm] = (-1.0) ** inversions
    return eps.transpose(1, 2, 3, 0).reshape(64, 4).copy()


_EPS4 = _levi_civita_4()


def _null_vector(G: np.ndarray) -> np.ndarray:
    """n with G n = 0 for G (n, 3, 4): n_i = (-1)^i det(G without column i) = eps_ijkl G_1j G_2k
    G_3l (the generalised cross product of the three rows); |n|^2 = det(G G^T)."""
    r12 = (G[:, 0, :, None] * G[:, 1, None, :]).reshape(-1, 16)
    return (r12[:, :, None] * G[:, 2, None, :]).reshape(-1, 64) @ _EPS4


def _well_conditioned(M: np.ndarray, det: np.ndarray) -> np.ndarray:
    """Rows with M = G1 G1^T and det = det(M) that pass RANK3_MIN."""
    tr = np.einsum("nii->n", M)
    e2 = 0.5 * (tr * tr - np.einsum("nij,nij->n", M, M))
    return det > RANK3_MIN * tr * e2


def _hierarchy_rank3(
    G1: np.ndarray,
    d1: np.ndarray,
    G2: np.ndarray,
    d2: np.ndarray,
    G3: np.ndarray,
    d3: np.ndarray,
    nv: np.ndarray | None = None,
    M: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(27) when rank(G1) = 3. Then P1 = n n^T with n the unit null vector of G1, and
    G2 P1 = a n^T (a = G2 n) has the pseudo-inverse n a^T / |a|^2 (zero if |a| is below the
    absolute cutoff), so u2 = u1 + n a^T (d2 - G2 u1) / |a|^2 and P2 = 0 unless a = 0, in which
    case P2 = P1 and the third level is the same with b = G3 n. Exactly (27), without SVDs."""
    if M is None:
        M = G1 @ np.swapaxes(G1, -1, -2)
    if nv is None:
        nv = _null_vector(G1)
    u1 = (np.linalg.solve(M, d1[..., None])[..., 0][..., None, :] @ G1)[..., 0, :]  # G1^T M^-1 d1
    n_rows = len(d1)
    nv = nv / np.sqrt(np.einsum("ni,ni->n", nv, nv))[:, None]
    # both lower levels at once: a = G2 n, b = G3 n and their residuals at u1
    G23 = np.concatenate((G2, G3), axis=-2)  # (n, 6, 4)
    a = (G23 @ nv[:, :, None]).reshape(n_rows, 2, 3)  # [level, row]
    d23 = np.concatenate((d2, d3), axis=1).reshape(n_rows, 2, 3)
    res = d23 - (G23 @ u1[:, :, None]).reshape(n_rows, 2, 3)  # d - G u1, both levels
    a2 = np.einsum("nli,nli->nl", a, a)
    active = a2 > PINV_ATOL**2
    gain = np.where(active, np.einsum("nli,nli->nl", a, res) / np.where(active, a2, 1.0), 0.0)
    # level 2 acts if it can; otherwise level 3 acts on the same null direction
    g = np.where(active[:, 0], gain[:, 0], gain[:, 1])
    u = u1 + nv * g[:, None]
    u2 = u1 + nv * gain[:, :1]
    return u, u1, u2


@dataclass(frozen=True, slots=True, kw_only=True)
class Objectives:
    """The three prioritised objectives G_i u = d_i of (24)-(26), and the tracking diagnostics."""

    G1: np.ndarray  # (n, 3, 4)
    d1: np.ndarray  # (n, 3)
    G2: np.ndarray
    d2: np.ndarray
    G3: np.ndarray
    d3: np.ndarray
    e: np.ndarray  # (n, 3) p_B - p_N [m]
    e_dot: np.ndarray  # (n, 3) [m/s]
    nu_a: np.ndarray  # (n, 3) [m/s^2]
    jerk_target: np.ndarray  # (n, 3) a_des_dot - u_nua: the p_B_dddot that (24) imposes [m/s^3]


def objectives(
    vnf: FrameKinematics,
    R_N: np.ndarray,
    w_N: np.ndarray,
    meas: AirframeMeasurement,
    gains: LocalGains,
    airframe: Airframe,
    aero_estimate: AeroCoefficients,
) -> Objectives:
    """Build (24), (25), (26) for n UAVs from their VNFs' kinematics and their measurements."""
    m = airframe.mass
    e = meas.p - vnf.p
    e_dot = meas.p_dot - vnf.p_dot
    e_ddot = meas.p_ddot - vnf.p_ddot
    a_des = vnf.p_ddot - gains.b_a * e_dot - gains.k_a * e
    nu_a = a_des - meas.p_ddot
    a_des_dot = vnf.p_dddot - gains.b_a * e_ddot - gains.k_a * e_dot
    u_nua = -gains.k * nu_a + gains.gamma * (e_dot + gains.eps * e)  # (23)

    R_B = meas.R
    # the four {O} vectors the objectives need in {B}, rotated in one batched product
    n = len(e)
    body = np.empty((n, 4, 3))  # row i of (V R_B) is (R_B^T V_i)^T
    body[:, 0] = meas.p_dot - meas.v_w
    body[:, 1] = meas.p_ddot - airframe.g * E3
    body[:, 2] = meas.p_ddot - meas.v_w_dot
    body[:, 3] = a_des_dot - u_nua
    body = (body @ R_B).transpose(0, 2, 1)  # columns: the four vectors in {B}
    v, f = body[:, :, 0], m * body[:, :, 1]  # relative wind; measured body force
    J = aero_jacobian(v, aero_estimate, airframe)
    G1 = np.empty((n, 3, 4))
    G1[:, :, 0] = E1
    G1[:, :, 1:] = J @ hat(v) - hat(f)  # (24)
    d1 = -(J @ body[:, :, 2:3])[..., 0] + m * body[:, :, 3]  # (24)

    R_BN = np.swapaxes(R_B, -1, -2) @ R_N  # R_B^T R_N
    RwN = R_BN @ hat(w_N)  # columns: R_B^T R_N w_N^ e1, R_B^T R_N w_N^ e2, ...
    G2, G3 = _constant_objectives(n)
    d2 = RwN[:, :, 1] - gains.k_r * (E2 - R_BN[:, :, 1])  # (25)
    d3 = RwN[:, :, 0] - gains.k_s * (E1 - R_BN[:, :, 0])  # (26), erratum E3
    return Objectives(
        G1=G1,
        d1=d1,
        G2=G2,
        d2=d2,
        G3=G3,
        d3=d3,
        e=e,
        e_dot=e_dot,
        nu_a=nu_a,
        jerk_target=a_des_dot - u_nua,
    )


def local_control(
    vnf: FrameKinematics,
    R_N: np.ndarray,
    w_N: np.ndarray,
    meas: AirframeMeasurement,
    gains: LocalGains,
    airframe: Airframe,
    aero_estimate: AeroCoefficients,
) -> AirframeCommand:
    """The local control layer (21)-(27): the airframe command (f_t_dot, omega_B) of n UAVs."""
    o = objectives(vnf, R_N, w_N, meas, gains, airframe, aero_estimate)
    u, _, _ = solve_hierarchy(o.G1, o.d1, o.G2, o.d2, o.G3, o.d3)  # (27)
    return AirframeCommand(f_t_dot=u[:, 0], omega_B=u[:, 1:])
