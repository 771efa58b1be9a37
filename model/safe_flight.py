"""Safe flight of a follower VNF that has lost its predecessor (fault handling, not in the paper).

When the predecessor's data is older than the staleness limit, the follower flies its VNF like a
forefront VNF (model/forefront.py) whose "operator" levels the flight path and holds the speed:

    w_ref  = (u_LI, -k_level gamma, 0)    pitch to level (gamma: flight-path angle, climb > 0),
                                          no yaw; the roll law (11)-(12) levels the wings
    s_ref  = s                            constant speed: s_ddot = -(k1 + k2) s_dot damps s_dot
    w_dot  = w_ref_dot - k1 (w - w_ref),  s_ddot as in the forefront law with e_v = 0

with gamma = asin(-e3^T R e1) and gamma_dot = -(R21 w3 - R22 w2) / cos(gamma) (NED, e3 down),
so w_ref_dot is exact. When fresh data returns the follower law (16), (18) takes over again.
"""

from __future__ import annotations

import numpy as np
from platoon.model.gains import VnfGains
from platoon.model.states import VnfRates, VnfState
from platoon.model.vnf import roll_law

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
