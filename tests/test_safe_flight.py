"""Safe flight levels a banked, climbing VNF and holds its speed."""

from __future__ import annotations

import numpy as np
from platoon.model.gains import VnfGains
from platoon.model.safe_flight import safe_flight_update
from platoon.model.so3 import exp, rot_x, rot_y, rot_z
from platoon.model.states import VnfState
from platoon.model.vnf import step, velocity_and_acceleration


def test_safe_flight_levels_the_flight_path_and_holds_speed():
    R = rot_z(0.7) @ rot_y(0.4) @ rot_x(0.6)  # heading 40 deg, climbing 23 deg, banked 34 deg
    x = VnfState(
        p=np.zeros((1, 3)),
        R=R[None],
        s=np.array([15.0]),
        s_dot=np.array([0.5]),
        w=np.array([[0.1, 0.2, -0.1]]),
        u_LI=np.zeros(1),
        theta=np.zeros(1),
    )
    gains = VnfGains()
    for _ in range(3000):  # 30 s
        x = step(x, safe_flight_update(x, gains, 9.81), 0.01)
    p_dot, _ = velocity_and_acceleration(x)
    climb = -p_dot[0, 2] / np.linalg.norm(p_dot[0])
    bank = np.arctan2(x.R[0, 2, 1], x.R[0, 2, 2])
    assert abs(climb) < 1e-3 and abs(bank) < 1e-3
    assert abs(x.s[0] - 15.05) < 0.01  # the speed is held where s_dot damped out
    assert np.linalg.norm(x.w) < 1e-3


def test_safe_flight_rate_is_exact():
    """w_ref_dot uses the exact gamma_dot: e_w decays as exp(-k1 t) (finite differences)."""
    rng = np.random.default_rng(3)
    x = VnfState(
        p=np.zeros((1, 3)),
        R=exp(rng.normal(size=(1, 3)) * 0.5),
        s=np.array([15.0]),
        s_dot=np.array([0.2]),
        w=rng.normal(size=(1, 3)) * 0.3,
        u_LI=np.array([0.1]),
        theta=np.array([0.2]),
    )
    gains = VnfGains()
    r = safe_flight_update(x, gains, 9.81)

    def e_w(d):
        moved = VnfState(
            p=x.p,
            R=x.R @ exp(d * x.w),
            s=x.s,
            s_dot=x.s_dot,
            w=x.w + d * r.w_dot,
            u_LI=x.u_LI + d * r.u_LI_dot,
            theta=x.theta + d * r.theta_dot,
        )
        gamma = np.arcsin(-moved.R[0, 2, 0])
        w_ref = np.array([moved.u_LI[0], -0.5 * gamma, 0.0])
        return moved.w[0] - w_ref

    d = 1e-6
    np.testing.assert_allclose(
        (e_w(d) - e_w(-d)) / (2 * d), -gains.k1 * e_w(0), rtol=1e-5, atol=1e-8
    )
