"""The virtual frame layer: exact derivatives against finite differences along the flow (rotations
perturbed on SO(3)), the Lyapunov identity of Prop. 1 with the corrected (18), the designed decay
of h, and the affine chain dependence."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from platoon.model.gains import VnfGains
from platoon.model.so3 import exp, rotate_T
from platoon.model.states import VnfRates, VnfState
from reference_law import (
    FrameKinematics,
    chain_coefficient,
    follower_update,
    jerk,
    kinematics,
    reference_speed_ddot,
    speed_rate,
    twist_rate,
    velocity_and_acceleration,
)
from reference_law import step as vnf_step

G = 9.81
GAINS = VnfGains()
DELTA = 1e-5


def random_vnf(rng, n=4) -> VnfState:
    return VnfState(
        p=rng.normal(size=(n, 3)) * 5,
        R=exp(rng.normal(size=(n, 3))),
        s=15 + rng.normal(size=n),
        s_dot=rng.normal(size=n),
        w=rng.normal(size=(n, 3)) * 0.5,
        u_LI=rng.normal(size=n) * 0.3,
        theta=rng.normal(size=n) * 0.3,
    )


def random_rates(rng, n=4) -> VnfRates:
    return VnfRates(
        w_dot=rng.normal(size=(n, 3)),
        s_ddot=rng.normal(size=n),
        u_LI_dot=rng.normal(size=n),
        theta_dot=rng.normal(size=n),
    )


def flow(x: VnfState, r: VnfRates, d: float) -> VnfState:
    """A curve through x with the given first derivatives (rotation on the manifold)."""
    n = len(x.s)
    v = np.zeros((n, 3))
    v[:, 0] = x.s
    return VnfState(
        p=x.p + d * (x.R @ v[..., None])[..., 0],
        R=x.R @ exp(d * x.w),
        s=x.s + d * x.s_dot,
        s_dot=x.s_dot + d * r.s_ddot,
        w=x.w + d * r.w_dot,
        u_LI=x.u_LI + d * r.u_LI_dot,
        theta=x.theta + d * r.theta_dot,
    )


def central(f, d=DELTA):
    return (f(d) - f(-d)) / (2 * d)


def assert_close(exact, fd, rtol=1e-6):
    scale = max(np.abs(exact).max(), 1.0)
    assert np.abs(exact - fd).max() <= rtol * scale, (exact, fd)


def test_velocity_acceleration_jerk_match_finite_differences():
    rng = np.random.default_rng(1)
    x, r = random_vnf(rng), random_rates(rng)
    p_dot, p_ddot = velocity_and_acceleration(x)
    assert_close(p_dot, central(lambda d: flow(x, r, d).p))
    assert_close(p_ddot, central(lambda d: velocity_and_acceleration(flow(x, r, d))[0]))
    assert_close(
        jerk(x, r.w_dot, r.s_ddot),
        central(lambda d: velocity_and_acceleration(flow(x, r, d))[1]),
    )


def pred_flow(pred: FrameKinematics, d: float) -> FrameKinematics:
    """Predecessor kinematics along a Taylor curve with a constant jerk."""
    return FrameKinematics(
        p=pred.p + d * pred.p_dot + d * d / 2 * pred.p_ddot,
        p_dot=pred.p_dot + d * pred.p_ddot + d * d / 2 * pred.p_dddot,
        p_ddot=pred.p_ddot + d * pred.p_dddot,
        p_dddot=pred.p_dddot,
    )


@pytest.fixture
def pair():
    rng = np.random.default_rng(7)
    n = 5
    pred_state, pred_rates = random_vnf(rng, n), random_rates(rng, n)
    pred = kinematics(pred_state, pred_rates)
    x = random_vnf(rng, n)
    l = np.column_stack((rng.uniform(1, 4, n), rng.normal(size=n), rng.normal(size=n)))
    return pred, x, l


def follower_flow(pred, x, l, d):
    """The joint curve of predecessor and follower, the follower moving with its own laws."""
    rates, _ = follower_update(pred, x, l, GAINS, G)
    return pred_flow(pred, d), flow(x, rates, d)


def test_reference_twist_first_derivatives(pair):
    pred, x, l = pair
    a = twist_rate(pred.p, pred.p_dot, pred.p_ddot, x, l, GAINS, G)

    def at(d):
        pk, xk = follower_flow(pred, x, l, d)
        return twist_rate(pk.p, pk.p_dot, pk.p_ddot, xk, l, GAINS, G)

    assert_close(a.h_dot, central(lambda d: at(d).h))
    assert_close(a.q_dot, central(lambda d: at(d).q))
    assert_close(a.s_ref_dot, central(lambda d: at(d).s_ref))
    assert_close(a.w_ref_dot, central(lambda d: at(d).w_ref))


def test_reference_speed_second_derivative(pair):
    pred, x, l = pair
    a = twist_rate(pred.p, pred.p_dot, pred.p_ddot, x, l, GAINS, G)
    exact = reference_speed_ddot(a, pred.p_ddot, pred.p_dddot, x, l, GAINS.k_h)

    def s_ref_dot(d):
        pk, xk = follower_flow(pred, x, l, d)
        return twist_rate(pk.p, pk.p_dot, pk.p_ddot, xk, l, GAINS, G).s_ref_dot

    assert_close(exact, central(s_ref_dot))


def test_constraint_2_holds_by_construction(pair):
    """A VNF's inertial velocity is always along its own e1: the sideways body velocity is 0."""
    pred, x, l = pair
    rates, _ = follower_update(pred, x, l, GAINS, G)
    for _ in range(50):
        x = vnf_step(x, rates, 0.01)
    p_dot, _ = velocity_and_acceleration(x)
    v_body = rotate_T(x.R, p_dot)
    assert np.abs(v_body[:, 1:]).max() < 1e-12
    np.testing.assert_allclose(v_body[:, 0], x.s, rtol=1e-12)


def test_speed_law_is_affine_in_predecessor_s_ddot(pair):
    """s_ddot_j+1 = c + b s_ddot_j with b from chain_coefficient (docs/CONVENTIONS.md)."""
    rng = np.random.default_rng(3)
    n = len(pair[1].s)
    pred_state, pred_rates = random_vnf(rng, n), random_rates(rng, n)
    x, l = pair[1], pair[2]
    p_dot, p_ddot = velocity_and_acceleration(pred_state)
    a = twist_rate(pred_state.p, p_dot, p_ddot, x, l, GAINS, G)
    c = speed_rate(a, p_ddot, jerk(pred_state, pred_rates.w_dot, np.zeros(n)), x, l, GAINS)
    full = speed_rate(a, p_ddot, jerk(pred_state, pred_rates.w_dot, pred_rates.s_ddot), x, l, GAINS)
    b = chain_coefficient(pred_state.R, x, l)
    np.testing.assert_allclose(full, c + b * pred_rates.s_ddot, rtol=1e-10, atol=1e-10)


def lyapunov_terms(pred: FrameKinematics, x: VnfState, l: np.ndarray, gains: VnfGains):
    """V3 of (17) and the right side of its identity, as functions of the joint state."""
    a = twist_rate(pred.p, pred.p_dot, pred.p_ddot, x, l, gains, G)
    y = rotate_T(x.R, a.h)
    e_s = x.s - a.s_ref
    e_w = x.w - a.w_ref
    nu1_sq = e_s**2 + np.einsum("ni,ni->n", e_w, e_w)
    nu2 = (x.s_dot - a.s_ref_dot) + gains.k1 * e_s - gains.gamma1 * y[:, 0]
    h_sq = np.einsum("ni,ni->n", a.h, a.h)
    V3 = 0.5 * h_sq + nu1_sq / (2 * gains.gamma1) + nu2**2 / (2 * gains.gamma1 * gains.gamma2)
    V3_dot = -gains.k_h * h_sq - gains.k1 / gains.gamma1 * nu1_sq
    V3_dot -= gains.k2 / (gains.gamma1 * gains.gamma2) * nu2**2
    return V3, V3_dot


def test_lyapunov_identity_of_prop_1(pair):
    """V3_dot = -k_h |h|^2 - (k1/gamma1)|nu1|^2 - (k2/(gamma1 gamma2)) nu2^2 along the flow of a
    pair under (16) and the corrected (18), at random states (erratum E2 breaks it)."""
    pred, x, l = pair
    gains = VnfGains(gamma1=0.7)  # a large gamma1 makes the sign of E2 visible
    rates, _ = follower_update(pred, x, l, gains, G)
    _, identity = lyapunov_terms(pred, x, l, gains)

    def V3(d):
        return lyapunov_terms(pred_flow(pred, d), flow(x, rates, d), l, gains)[0]

    fd = central(V3)
    np.testing.assert_allclose(fd, identity, rtol=1e-6, atol=1e-6 * np.abs(identity).max())
    assert np.all(identity < 0)


def test_lyapunov_identity_fails_with_the_printed_sign_of_18(pair):
    """The printed (18), with - gamma1 D(1,0,0)(...), violates the identity (the test above can
    fail)."""
    pred, x, l = pair
    gains = VnfGains(gamma1=0.7)
    rates, a = follower_update(pred, x, l, gains, G)
    y = rotate_T(x.R, a.h)
    y_dot = -np.cross(x.w, y) + rotate_T(x.R, a.h_dot)
    printed = rates.s_ddot - 2 * gains.gamma1 * (y_dot[:, 0] + gains.k2 * y[:, 0])
    wrong = replace(rates, s_ddot=printed)
    _, identity = lyapunov_terms(pred, x, l, gains)
    fd = central(lambda d: lyapunov_terms(pred_flow(pred, d), flow(x, wrong, d), l, gains)[0])
    assert np.abs(fd - identity).max() > 1e-3 * np.abs(identity).max()


def simulate_pair_on_reference(gains: VnfGains, seconds: float, dt: float = 1e-3):
    """A follower started on its reference twist (nu1 = nu2 = 0) behind a predecessor that turns
    and accelerates; returns |h| and V3 at every step."""
    l = np.array([[3.0, 1.0, -0.5]])
    pred = VnfState(
        p=np.zeros((1, 3)),
        R=np.eye(3)[None],
        s=np.array([15.0]),
        s_dot=np.zeros(1),
        w=np.array([[0.0, 0.1, 0.3]]),
        u_LI=np.zeros(1),
        theta=np.zeros(1),
    )
    pred_rates = VnfRates(
        w_dot=np.array([[0.05, 0.0, -0.02]]),
        s_ddot=np.array([0.1]),
        u_LI_dot=np.zeros(1),
        theta_dot=np.zeros(1),
    )
    h0 = np.array([0.6, -0.5, 0.3])
    R_f = exp(np.array([[0.0, 0.05, -0.1]]))
    p_f = pred.p - (R_f @ l[..., None])[..., 0] - h0
    x = VnfState(
        p=p_f,
        R=R_f,
        s=np.array([15.0]),
        s_dot=np.zeros(1),
        w=np.zeros((1, 3)),
        u_LI=np.zeros(1),
        theta=np.zeros(1),
    )
    pk = kinematics(pred, pred_rates)
    a = twist_rate(pk.p, pk.p_dot, pk.p_ddot, x, l, gains, G)
    # s_ref and w_ref depend on the pose only; s_ref_dot also on s and w: set those first
    x = replace(x, s=a.s_ref, w=a.w_ref)
    a = twist_rate(pk.p, pk.p_dot, pk.p_ddot, x, l, gains, G)
    y = rotate_T(x.R, a.h)
    x = replace(x, s_dot=a.s_ref_dot + gains.gamma1 * y[:, 0])
    h_norm, V3 = [], []
    for _ in range(int(round(seconds / dt)) + 1):
        pk = kinematics(pred, pred_rates)
        rates, a = follower_update(pk, x, l, gains, G)
        h_norm.append(np.linalg.norm(a.h[0]))
        V3.append(lyapunov_terms(pk, x, l, gains)[0][0])
        x = vnf_step(x, rates, dt)
        pred = vnf_step(pred, pred_rates, dt)
    return np.array(h_norm), np.array(V3), np.arange(len(h_norm)) * dt


def test_h_decays_at_designed_rate_k_h():
    """With a weak backstepping coupling (gamma1 -> 0) h decays exactly as exp(-k_h t)."""
    gains = VnfGains(gamma1=1e-4)
    h, _, t = simulate_pair_on_reference(gains, 2.0)
    np.testing.assert_allclose(h, h[0] * np.exp(-gains.k_h * t), rtol=2e-3)


def test_paper_gains_V3_and_h_decay_at_least_at_the_designed_rate():
    """Prop. 1 with the paper's gains: V3(t) <= V3(0) exp(-2 min(k_h, k1, k2) t), and |h| decays
    at least as fast as exp(-k_h t) (the coupling through nu1 only helps)."""
    h, V3, t = simulate_pair_on_reference(GAINS, 3.0)
    c = 2 * min(GAINS.k_h, GAINS.k1, GAINS.k2)
    assert np.all(V3 <= V3[0] * np.exp(-c * t) * (1 + 1e-3))
    assert np.all(np.diff(V3) < 0)
    assert np.all(h <= h[0] * np.exp(-GAINS.k_h * t) * (1 + 1e-3))
    rate = np.log(h[0] / h[-1]) / t[-1]
    assert GAINS.k_h <= rate < 1.5 * GAINS.k_h
