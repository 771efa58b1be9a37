"""The local control layer: the jerk law (24) against the true physics, the null-space hierarchy
(27) and its pseudo-inverse cutoff, and Prop. 2 (exponential convergence with exact aerodynamics,
boundedness with the paper's uncertainty)."""

from __future__ import annotations

import numpy as np
import pytest
from platoon.model.airframe import ESTIMATED_AERO, TRUE_AERO, Airframe
from platoon.model.dynamics import acceleration, level_trim, measure
from platoon.model.dynamics import step as airframe_step
from platoon.model.gains import LocalGains
from platoon.model.so3 import exp
from platoon.model.states import AirframeCommand, AirframeState, VnfRates, VnfState
from reference_law import (
    _hierarchy_rank3,
    _hierarchy_svd,
    _null_vector,
    kinematics,
    local_control,
    objectives,
    pinv,
    solve_hierarchy,
)
from reference_law import step as vnf_step

AIRFRAME = Airframe()
GAINS = LocalGains()


def random_uav(rng, n):
    alpha, f_t = level_trim(15.0, AIRFRAME, TRUE_AERO)
    R = exp(rng.normal(size=(n, 3)) * 0.2)
    v_body = np.array([15 * np.cos(alpha), 0.0, 15 * np.sin(alpha)]) + rng.normal(size=(n, 3))
    return AirframeState(
        p=rng.normal(size=(n, 3)),
        R=R,
        p_dot=(R @ v_body[..., None])[..., 0],
        f_t=f_t + rng.normal(size=n),
    )


def random_vnf(rng, n):
    x = VnfState(
        p=rng.normal(size=(n, 3)),
        R=exp(rng.normal(size=(n, 3)) * 0.2),
        s=15 + rng.normal(size=n),
        s_dot=rng.normal(size=n) * 0.3,
        w=rng.normal(size=(n, 3)) * 0.3,
        u_LI=np.zeros(n),
        theta=np.zeros(n),
    )
    r = VnfRates(
        w_dot=rng.normal(size=(n, 3)) * 0.3,
        s_ddot=rng.normal(size=n) * 0.3,
        u_LI_dot=np.zeros(n),
        theta_dot=np.zeros(n),
    )
    return x, r


def random_states(seed: int, n: int):
    """n random VNF states, their rates and the measurements of n random UAVs (no wind)."""
    rng = np.random.default_rng(seed)
    uav = random_uav(rng, n)
    x, r = random_vnf(rng, n)
    return x, r, measure(uav, np.zeros(3), np.zeros(3), AIRFRAME, TRUE_AERO)


def test_jerk_law_24_is_met_by_the_true_physics_with_exact_aerodynamics():
    """d/dt p_B_ddot of the world's (19)-(20) under the command equals a_des_dot - u_nua: the
    Jacobian (E4) and every sign of (24) checked against the physics by finite differences."""
    rng = np.random.default_rng(2)
    n = 6
    uav = random_uav(rng, n)
    x, r = random_vnf(rng, n)
    v_w = np.array([1.0, -2.0, 0.3])
    meas = measure(uav, v_w, np.zeros(3), AIRFRAME, TRUE_AERO)
    o = objectives(kinematics(x, r), x.R, x.w, meas, GAINS, AIRFRAME, TRUE_AERO)
    u, _, _ = solve_hierarchy(o.G1, o.d1, o.G2, o.d2, o.G3, o.d3)

    def p_ddot(d):
        moved = AirframeState(
            p=uav.p + d * uav.p_dot,
            R=uav.R @ exp(d * u[:, 1:]),
            p_dot=uav.p_dot + d * meas.p_ddot,
            f_t=uav.f_t + d * u[:, 0],
        )
        return acceleration(moved, v_w, AIRFRAME, TRUE_AERO)

    d = 1e-5
    fd = (p_ddot(d) - p_ddot(-d)) / (2 * d)
    np.testing.assert_allclose(
        fd, o.jerk_target, rtol=1e-6, atol=1e-6 * np.abs(o.jerk_target).max()
    )


def test_pinv_matches_numpy_when_well_conditioned():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(20, 3, 4))
    np.testing.assert_allclose(pinv(A), np.linalg.pinv(A), atol=1e-12)


def test_pinv_absolute_cutoff_ignores_round_off():
    """A matrix that is zero up to round-off has pseudo-inverse 0 (a relative cutoff inverts the
    round-off: docs/CONVENTIONS.md)."""
    A = np.full((1, 3, 4), 1e-17)
    A[0, 1, 2] = -3e-17
    assert np.abs(pinv(A)).max() == 0.0
    assert np.abs(np.linalg.pinv(A)).max() > 1e15  # the trap the cutoff avoids


def test_hierarchy_priorities():
    """G1 u = d1 exactly when G1 has full rank; the lower objectives never disturb the higher:
    G1 u = G1 u1 and G2 u = G2 u2; the projectors are idempotent null-space projectors."""
    x, r, meas = random_states(5, 50)
    o = objectives(kinematics(x, r), x.R, x.w, meas, GAINS, AIRFRAME, ESTIMATED_AERO)
    u, u1, u2 = solve_hierarchy(o.G1, o.d1, o.G2, o.d2, o.G3, o.d3)
    mv = lambda G, v: (G @ v[..., None])[..., 0]  # noqa: E731
    np.testing.assert_allclose(mv(o.G1, u), o.d1, atol=1e-9 * np.abs(o.d1).max())
    np.testing.assert_allclose(mv(o.G1, u), mv(o.G1, u1), atol=1e-9 * np.abs(o.d1).max())
    np.testing.assert_allclose(mv(o.G2, u), mv(o.G2, u2), atol=1e-9 * max(np.abs(o.d2).max(), 1))
    # rank([G1; G2]) = 4 almost always, so the third objective is (correctly) inactive
    np.testing.assert_allclose(u, u2, atol=1e-9 * np.abs(u).max())
    G1p = pinv(o.G1)
    P1 = np.eye(4) - G1p @ o.G1
    np.testing.assert_allclose(P1 @ P1, P1, atol=1e-12)
    np.testing.assert_allclose(o.G1 @ P1, 0, atol=1e-10)


def test_third_objective_acts_when_the_first_two_leave_room():
    """With d1 reachable by thrust alone and G2 rank-deficient in the null space, the heading
    vector objective (26) is used, without touching the first two."""
    G1 = np.zeros((1, 3, 4))
    G1[0, 0, 0] = 1.0  # only thrust matters to objective 1
    G2 = np.zeros((1, 3, 4))
    G2[0, 2, 3] = 1.0  # objective 2 only constrains the yaw rate
    G3 = np.zeros((1, 3, 4))
    G3[0, :, 1:] = np.eye(3)  # objective 3 asks for a body rate
    d1, d2, d3 = np.array([[2.0, 0, 0]]), np.array([[0, 0, 0.5]]), np.array([[0.1, 0.2, 0.3]])
    u, u1, u2 = solve_hierarchy(G1, d1, G2, d2, G3, d3)
    np.testing.assert_allclose(u[0], [2.0, 0.1, 0.2, 0.5], atol=1e-12)


def track(aero_estimate, seconds=6.0, dt=1e-3, e0=1.0):
    """One UAV tracking a VNF that turns and climbs; returns W2 of (22), |e| and |omega_B|.
    From e0 = 1 m (exact aerodynamics), W2 falls below 1e-6 of its start within 5 s and |e|
    below 1e-3 m within 6 s."""
    rng = np.random.default_rng(11)
    alpha, f_t = level_trim(15.0, AIRFRAME, TRUE_AERO)
    x = VnfState(
        p=np.zeros((1, 3)),
        R=np.eye(3)[None],
        s=np.array([15.0]),
        s_dot=np.zeros(1),
        w=np.array([[0.1, -0.05, 0.2]]),
        u_LI=np.zeros(1),
        theta=np.zeros(1),
    )
    r = VnfRates(
        w_dot=np.zeros((1, 3)), s_ddot=np.zeros(1), u_LI_dot=np.zeros(1), theta_dot=np.zeros(1)
    )
    d = rng.normal(size=3)
    uav = AirframeState(
        p=x.p + e0 * d / np.linalg.norm(d),
        R=np.eye(3)[None],
        p_dot=np.array([[15.0, 0, 0]]),
        f_t=np.array([f_t]),
    )
    g = GAINS
    P = np.kron(np.array([[1, g.eps], [g.eps, g.k_a + g.eps * g.b_a]]), np.eye(3))
    W2, e_norm, rate = [], [], []
    for _ in range(int(round(seconds / dt))):
        kin = kinematics(x, r)
        meas = measure(uav, np.zeros(3), np.zeros(3), AIRFRAME, TRUE_AERO)
        o = objectives(kin, x.R, x.w, meas, g, AIRFRAME, aero_estimate)
        cmd = local_control(kin, x.R, x.w, meas, g, AIRFRAME, aero_estimate)
        zeta = np.concatenate((o.e_dot[0], o.e[0]))
        W2.append(0.5 * zeta @ P @ zeta + 0.5 / g.gamma * o.nu_a[0] @ o.nu_a[0])
        e_norm.append(np.linalg.norm(o.e[0]))
        rate.append(np.linalg.norm(cmd.omega_B[0]))
        uav = airframe_step(uav, cmd, np.zeros(3), dt, AIRFRAME, TRUE_AERO)
        x = vnf_step(x, r, dt)
    return np.array(W2), np.array(e_norm), np.array(rate), dt


def test_prop2_exact_aerodynamics_converges_exponentially():
    W2, e, rate, dt = track(TRUE_AERO)
    g = GAINS
    P = np.array([[1, g.eps], [g.eps, g.k_a + g.eps * g.b_a]])
    Q = np.array([[g.b_a - g.eps, 0], [0, g.eps * g.k_a]])
    c = 2 * min(np.linalg.eigvalsh(Q).min() / np.linalg.eigvalsh(P).max(), g.k)
    t = np.arange(len(W2)) * dt
    # the Euler discretisation adds O(dt) to the continuous-time bound
    assert np.all(W2[1:] <= W2[1] * np.exp(-c * (t[1:] - t[1])) * 1.05)
    assert W2[-1] < 1e-6 * W2[1]
    assert e[-1] < 1e-3
    assert np.isfinite(rate).all()


def test_prop2_paper_uncertainty_stays_bounded():
    W2, e, rate, _ = track(ESTIMATED_AERO)
    assert np.isfinite(W2).all()
    assert e[-1] < 5e-3  # ultimately bounded: a small ball, not divergence
    assert rate[len(rate) // 2 :].max() < 2.0


@pytest.mark.parametrize("n", [1, 7])
def test_local_control_shapes(n):
    x, r, meas = random_states(n, n)
    cmd = local_control(kinematics(x, r), x.R, x.w, meas, GAINS, AIRFRAME, ESTIMATED_AERO)
    assert isinstance(cmd, AirframeCommand)
    assert cmd.f_t_dot.shape == (n,) and cmd.omega_B.shape == (n, 3)


def test_rank3_form_of_27_equals_the_literal_svd_form():
    """The fast path is exactly (27): compare with the literal SVD form on random states and on
    hand-made cases where the second objective is inactive."""
    x, r, meas = random_states(9, 200)
    o = objectives(kinematics(x, r), x.R, x.w, meas, GAINS, AIRFRAME, ESTIMATED_AERO)
    args = (o.G1, o.d1, o.G2, o.d2, o.G3, o.d3)
    for fast, slow in zip(_hierarchy_rank3(*args), _hierarchy_svd(*args), strict=True):
        np.testing.assert_allclose(fast, slow, rtol=1e-9, atol=1e-9 * np.abs(slow).max())
    nv = _null_vector(o.G1)
    np.testing.assert_allclose((o.G1 @ nv[..., None])[..., 0], 0, atol=1e-9 * np.abs(nv).max())
    # second objective blind to the null direction: the third must act, in both forms
    G1 = np.zeros((1, 3, 4))
    G1[0, :, :3] = np.eye(3)  # null vector e4: only the yaw rate is free
    G2 = np.zeros((1, 3, 4))
    G2[0, 0, 1] = 1.0  # sees only the roll rate
    G3 = np.zeros((1, 3, 4))
    G3[0, 2, 3] = 2.0
    d = np.array([[1.0, 2.0, 3.0]])
    for fast, slow in zip(
        _hierarchy_rank3(G1, d, G2, d, G3, d), _hierarchy_svd(G1, d, G2, d, G3, d), strict=True
    ):
        np.testing.assert_allclose(fast, slow, atol=1e-12)
    assert _hierarchy_rank3(G1, d, G2, d, G3, d)[0][0, 3] == pytest.approx(1.5)
