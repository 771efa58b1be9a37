"""Local control layer: UAV j tracks its VNF N_j (Sec. III of Lee & Lee).

Pure and batched over n UAVs. Symbols (NED inertial {O}, body {B}; model/states.py):
    e       p_B - p_N, position tracking error in {O} [m]
    a_des   p_N_ddot - b_a e_dot - k_a e, desired acceleration [m/s^2]               (Sec. III-A)
    nu_a    a_des - p_B_ddot, acceleration error from the under-actuation [m/s^2]. Not an
            integrated state: the body acceleration is measured (Sec. IV), and (23) is imposed
            through the jerk law (24) (docs/CONVENTIONS.md, "nu_a is measured").
    u_nua   nu_a_dot = -k nu_a + gamma (e_dot + eps e)                                 (23)
    v       R_B^T (p_B_dot - v_w), relative wind in {B} [m/s]
    f       measured total body force m R_B^T (p_B_ddot - g e3) [N] (docs/CONVENTIONS.md)
    J       d f_v / d v with the *estimated* coefficients (erratum E4: a Jacobian, not f_v / v)
    r, s    (R_B - R_N) e2 and (R_B - R_N) e1, symmetric-plane and heading errors   (25), (26)

Control input u_B = (f_t_dot; omega_B) from the null-space hierarchy (27):
    G1 u = d1  position tracking (24)
        G1 = [e1, J v^ - f^],  d1 = -J R_B^T (p_B_ddot - v_w_dot) + m R_B^T (a_des_dot - u_nua)
    G2 u = d2  heading hold (25)
        G2 = [0, -e2^],  d2 = R_B^T R_N w_N^ e2 - k_r (I - R_B^T R_N) e2
    G3 u = d3  heading vector (26)
        G3 = [0, -e1^],  d3 = R_B^T R_N w_N^ e1 - k_s (I - R_B^T R_N) e1  (erratum E3: k_s, not k_r)
"""

from __future__ import annotations

import functools
import itertools
from dataclasses import dataclass

import numpy as np
from platoon.model.airframe import AeroCoefficients, Airframe, aero_jacobian
from platoon.model.gains import LocalGains
from platoon.model.so3 import hat
from platoon.model.states import AirframeCommand, AirframeMeasurement
from platoon.model.vnf import FrameKinematics

# Absolute singular-value floor of the pseudo-inverses of (27) (docs/CONVENTIONS.md): values below
# max(PINV_RTOL * s_max, PINV_ATOL) count as zero. A purely relative cutoff inverts the round-off
# of G3 P2 when rank([G1; G2]) = 4 and the roll rate explodes.
PINV_RTOL = 1e-9
PINV_ATOL = 1e-9

E1 = np.array([1.0, 0.0, 0.0])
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
