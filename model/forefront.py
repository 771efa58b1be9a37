"""The forefront (leader) VNF N_1, driven by the operator (Sec. IV of Lee & Lee).

The 3-DOF operator input u_user = (u1, u2, u3) sets the reference twist of N_1:
    e1^T v_ref_dot = eta1 u1      (forward acceleration; s_ref is an integrated state)
    e3^T w_ref     = -eta2 u2     (yaw rate: u2 > 0 turns left)
    e2^T w_ref     = -eta3 u3     (pitch rate: u3 > 0 pitches the nose down)
    e1^T w_ref     = u_LI         (roll rate from the roll law (11)-(12))
and the twist update law reuses the gains of (16), (18):
    w_dot  = w_ref_dot - k1 e_w
    s_ddot = s_ref_ddot - (k1 + k2) e_v_dot - (k1 k2 + gamma2) e_v
with e_w = w - w_ref, e_v = s - s_ref. w_ref_dot and s_ref_ddot need u_user_dot, which the
operator provides (model/operator.py makes every command smooth).
"""

from __future__ import annotations

import numpy as np
from platoon.model.gains import OperatorScale, VnfGains
from platoon.model.states import VnfRates, VnfState
from platoon.model.vnf import roll_law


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
