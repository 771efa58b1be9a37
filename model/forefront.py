"""The forefront (leader) VNF N_1, driven by the operator (Sec. IV of Lee & Lee), on VnfState
batches: law.head_layer (model/law.py) row by row. The 3-DOF operator input u_user = (u1, u2, u3)
sets the reference twist of N_1 (u1: forward acceleration, u2 > 0 turns left, u3 > 0 pitches the
nose down); the formulas and their signs are in law.head_layer's docstring."""

from __future__ import annotations

import numpy as np
from platoon.model import law
from platoon.model.gains import OperatorScale, VnfGains
from platoon.model.states import VnfRates, VnfState
from platoon.model.vnf import arrays, rates_of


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
    G = law.vnf_law(gains, g, scale)
    n = len(x.s)
    u = np.broadcast_to(np.asarray(u, dtype=float).reshape(-1, 3), (n, 3))
    u_dot = np.broadcast_to(np.asarray(u_dot, dtype=float).reshape(-1, 3), (n, 3))
    s_ref = np.asarray(s_ref, dtype=float)
    layer = np.array(
        [
            law.head_layer(*row, float(s_ref[i]), u[i].copy(), u_dot[i].copy(), False, G)
            for i, row in enumerate(zip(*arrays(x), strict=True))
        ]
    )
    return rates_of(layer), layer[:, 15]
