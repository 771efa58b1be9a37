"""The forefront VNF (Sec. IV): twist errors obey the designed linear dynamics along the flow
driven by a smooth operator command, checked by finite differences."""

from __future__ import annotations

import numpy as np
from platoon.model.gains import OperatorScale, VnfGains
from platoon.model.so3 import exp
from platoon.model.states import VnfState
from reference_law import leader_update

G = 9.81
GAINS = VnfGains()
SCALE = OperatorScale(eta1=0.7, eta2=1.3, eta3=0.9)


def u_of(t):
    """A smooth operator command and its exact derivative."""
    u = np.array([0.3 * np.sin(t), 0.5 * np.cos(0.7 * t), -0.2 * np.sin(1.3 * t)])
    du = np.array([0.3 * np.cos(t), -0.35 * np.sin(0.7 * t), -0.26 * np.cos(1.3 * t)])
    return u, du


def w_ref(x, u):
    """(u_LI, -eta3 u3, -eta2 u2): the leader's reference rate (Sec. IV)."""
    return np.array([x.u_LI[0], -SCALE.eta3 * u[2], -SCALE.eta2 * u[1]])


def state_at(x, s_ref, t, d):
    """The leader VNF and its s_ref moved along its own flow for a time d (first order)."""
    u, du = u_of(t)
    rates, s_ref_dot = leader_update(x, s_ref, u, du, SCALE, GAINS, G)
    moved = VnfState(
        p=x.p,
        R=x.R @ exp(d * x.w),
        s=x.s + d * x.s_dot,
        s_dot=x.s_dot + d * rates.s_ddot,
        w=x.w + d * rates.w_dot,
        u_LI=x.u_LI + d * rates.u_LI_dot,
        theta=x.theta + d * rates.theta_dot,
    )
    return moved, s_ref + d * s_ref_dot


def test_leader_twist_errors_follow_the_designed_dynamics():
    """e_w_dot = -k1 e_w and e_v_ddot = -(k1 + k2) e_v_dot - (k1 k2 + gamma2) e_v."""
    rng = np.random.default_rng(4)
    x = VnfState(
        p=np.zeros((1, 3)),
        R=exp(rng.normal(size=(1, 3))),
        s=np.array([14.0]),
        s_dot=np.array([0.4]),
        w=rng.normal(size=(1, 3)) * 0.3,
        u_LI=np.array([0.1]),
        theta=np.array([-0.2]),
    )
    s_ref = np.array([15.0])
    t, d = 1.7, 1e-6

    def e_w(dd):
        xm, _ = state_at(x, s_ref, t, dd)
        return xm.w[0] - w_ref(xm, u_of(t + dd)[0])

    e_w_dot = (e_w(d) - e_w(-d)) / (2 * d)
    np.testing.assert_allclose(e_w_dot, -GAINS.k1 * e_w(0.0), rtol=1e-6, atol=1e-8)

    def e_v_and_rate(dd):
        xm, sr = state_at(x, s_ref, t, dd)
        return xm.s[0] - sr[0], xm.s_dot[0] - SCALE.eta1 * u_of(t + dd)[0][0]

    e_v, e_v_dot = e_v_and_rate(0.0)
    e_v_ddot = (e_v_and_rate(d)[1] - e_v_and_rate(-d)[1]) / (2 * d)
    expected = -(GAINS.k1 + GAINS.k2) * e_v_dot - (GAINS.k1 * GAINS.k2 + GAINS.gamma2) * e_v
    np.testing.assert_allclose(e_v_ddot, expected, rtol=1e-6, atol=1e-8)
