"""State and signal containers shared by the roles. Every field is batched over a leading axis of
length n (the UAVs or VNFs handled together); a single UAV is n = 1.

Symbols (frames in the names, NED inertial frame {O}, e3 down):
    p_N, R_N   VNF position in {O} [m] and attitude (body -> {O})
    s          VNF forward speed [m/s]; its body velocity is v_N = s e1 (constraint (2))
    s_dot      its rate [m/s^2] (a state: the backstepping (18) drives s_ddot)
    w          VNF body angular rate omega_N [rad/s] (a state: (16) drives w_dot)
    u_LI       roll-law state u_LI^ref of (11) [rad/s]
    theta      filtered bank-angle error vartheta of (12) [rad]
    p_B, R_B   UAV position in {O} [m] and attitude; p_B_dot its inertial velocity [m/s]
    f_t        thrust along the body e1 [N] (a state driven by f_t_dot)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, slots=True, kw_only=True)
class VnfState:
    """State of n virtual nonholonomic frames (Sec. II)."""

    p: np.ndarray  # (n, 3) p_N [m]
    R: np.ndarray  # (n, 3, 3) R_N
    s: np.ndarray  # (n,) forward speed [m/s]
    s_dot: np.ndarray  # (n,) [m/s^2]
    w: np.ndarray  # (n, 3) body rate [rad/s]
    u_LI: np.ndarray  # (n,) roll-law state of (11) [rad/s]
    theta: np.ndarray  # (n,) filtered bank-angle error of (12) [rad]

    def take(self, idx: int | slice | np.ndarray) -> VnfState:
        """The frames selected by an index or slice along the batch axis."""
        return VnfState(**{f: getattr(self, f)[idx] for f in self.__slots__})


@dataclass(frozen=True, slots=True, kw_only=True)
class VnfRates:
    """Outputs of a VNF update law at one tick: what its follower and its UAV need."""

    w_dot: np.ndarray  # (n, 3) omega_N_dot [rad/s^2], (16)
    s_ddot: np.ndarray  # (n,) s_ddot = e1^T v_N_ddot [m/s^3], (18)
    u_LI_dot: np.ndarray  # (n,) (11)
    theta_dot: np.ndarray  # (n,) (12)


@dataclass(frozen=True, slots=True, kw_only=True)
class AirframeState:
    """State of n airframes of (19)-(20)."""

    p: np.ndarray  # (n, 3) p_B [m]
    R: np.ndarray  # (n, 3, 3) R_B
    p_dot: np.ndarray  # (n, 3) [m/s]
    f_t: np.ndarray  # (n,) thrust [N]

    def take(self, idx: int | slice | np.ndarray) -> AirframeState:
        return AirframeState(**{f: getattr(self, f)[idx] for f in self.__slots__})


@dataclass(frozen=True, slots=True, kw_only=True)
class AirframeCommand:
    """UAV control input u_B = (f_t_dot; omega_B) of (24)-(27)."""

    f_t_dot: np.ndarray  # (n,) [N/s]
    omega_B: np.ndarray  # (n, 3) body rate [rad/s]


@dataclass(frozen=True, slots=True, kw_only=True)
class AirframeMeasurement:
    """What the world tells an agent about its airframe at a tick (Sec. IV: accelerometer and
    measured wind)."""

    p: np.ndarray  # (n, 3) p_B [m]
    R: np.ndarray  # (n, 3, 3) R_B
    p_dot: np.ndarray  # (n, 3) [m/s]
    p_ddot: np.ndarray  # (n, 3) measured acceleration from (19) with the true aerodynamics [m/s^2]
    f_t: np.ndarray  # (n,) [N]
    v_w: np.ndarray  # (n, 3) wind velocity in {O} [m/s]
    v_w_dot: np.ndarray  # (n, 3) its rate [m/s^2]


ROTATION_TOL = 1e-6  # |R^T R - I| and |det R - 1| an attitude may be off by (float round-off)


def check_rotations(where: str, name: str, R: np.ndarray) -> None:
    """ValueError naming ``where`` (a file), the array ``name`` and the first entry of the
    (n, 3, 3) stack ``R`` that is not a rotation matrix (orthonormal, det +1, to ROTATION_TOL)."""
    R = np.asarray(R, dtype=float)
    if R.ndim != 3 or R.shape[1:] != (3, 3):
        raise ValueError(f"{where}: array {name} has shape {R.shape}, expected (n, 3, 3)")
    gram = np.einsum("nki,nkj->nij", R, R) - np.eye(3)
    off = np.abs(gram).max(axis=(1, 2))
    det = np.linalg.det(R)
    bad = np.flatnonzero((off > ROTATION_TOL) | (np.abs(det - 1.0) > ROTATION_TOL))
    if bad.size:
        i = int(bad[0])
        raise ValueError(
            f"{where}: array {name}[{i}] is not a rotation matrix "
            f"(max |R^T R - I| = {off[i]:.3g}, det R = {det[i]:.3g})"
        )
