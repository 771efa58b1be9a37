"""The compiled law (model/law.py) on batches of VNFs held as model.states records: the glue that
unpacks a VnfState into the law's arrays and packs its outputs back. No arithmetic of the law
lives here."""

from __future__ import annotations

import numpy as np
from platoon.model import law
from platoon.model.states import VnfRates, VnfState


def arrays(x: VnfState) -> tuple[np.ndarray, ...]:
    """x as the law's row arrays (p, R, s, s_dot, w, u_LI, theta), each C-contiguous."""
    return tuple(np.ascontiguousarray(getattr(x, f), dtype=float) for f in VnfState.__slots__)


def rates_of(layer: np.ndarray) -> VnfRates:
    """The rates in the rows of a VNF layer's output (model/law.py, OUT_SIZE)."""
    return VnfRates(
        w_dot=layer[:, 0:3], s_ddot=layer[:, 3], u_LI_dot=layer[:, 4], theta_dot=layer[:, 5]
    )


def layer_of(rates: VnfRates) -> np.ndarray:
    """A VNF layer's output with these rates (the kinematics columns zero)."""
    layer = np.zeros((len(rates.s_ddot), law.OUT_SIZE))
    layer[:, 0:3] = rates.w_dot
    layer[:, 3], layer[:, 4], layer[:, 5] = rates.s_ddot, rates.u_LI_dot, rates.theta_dot
    return layer


def step(x: VnfState, rates: VnfRates | np.ndarray, dt: float, ticks: int = 1) -> VnfState:
    """``ticks`` explicit-Euler steps of every VNF with its rates held (law.step); ``rates``
    also as a VNF layer's output rows."""
    layer = rates if isinstance(rates, np.ndarray) else layer_of(rates)
    moved = law.steps(*arrays(x), layer, dt, ticks)
    return VnfState(**dict(zip(VnfState.__slots__, moved, strict=True)))


def velocity_and_acceleration(x: VnfState) -> tuple[np.ndarray, np.ndarray]:
    """p_dot and p_ddot of every VNF (law.velocity_and_acceleration), (n, 3) each."""
    rows = [law.velocity_and_acceleration(*r) for r in zip(x.R, x.s, x.s_dot, x.w, strict=True)]
    return np.array([r[0] for r in rows]), np.array([r[1] for r in rows])
