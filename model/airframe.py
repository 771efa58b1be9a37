"""Airframe parameters and the aerodynamic force model of Sec. IV (from [19] of the paper).

    f_v(rho, v) = -0.5 rho A |v|^2 (C_X, C_Y, C_Z)^T                      (Sec. IV)
    C_Z = C0_Z + Ca_Z sin(alpha),  C_Y = Cb_Y sin(beta),  C_X = C0_X + CA_X C_Z^2
    alpha = asin(v3 / |v|) (angle of attack),  beta = asin(v2 / |v|) (sideslip)

``v`` is the relative wind velocity in the body frame {B}: v = R_B^T (p_B_dot - v_w). With
sin(alpha) = v3/|v| and sin(beta) = v2/|v| the force is a smooth function of v away from v = 0:

    f_X = -k (C0_X |v|^2 + CA_X (C0_Z |v| + Ca_Z v3)^2)
    f_Y = -k Cb_Y |v| v2
    f_Z = -k (C0_Z |v|^2 + Ca_Z |v| v3),          k = 0.5 rho A

The world uses the true coefficients; the local controller uses the estimated ones only in the
Jacobian d f_v / d v of (24) (docs/CONVENTIONS.md, "The body force in G1").
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

GRAVITY = 9.81  # g [m/s^2]


@dataclass(frozen=True, slots=True, kw_only=True)
class AeroCoefficients:
    """Dimensionless aerodynamic coefficients of Sec. IV."""

    C0_Z: float
    Ca_Z: float
    Cb_Y: float
    C0_X: float
    CA_X: float


# Sec. IV, true values ("C0_X = 0.01602": the extracted text splits it as "0.01 602"; it gives the
# level trim thrust of about 2.6 N at 15 m/s: docs/CONVENTIONS.md, "The aerodynamic coefficients").
TRUE_AERO = AeroCoefficients(C0_Z=0.1601, Ca_Z=4.4851, Cb_Y=0.7076, C0_X=0.01602, CA_X=0.1347)
# Sec. IV, the controller's estimates.
ESTIMATED_AERO = AeroCoefficients(C0_Z=0.15, Ca_Z=4.5, Cb_Y=0.7, C0_X=0.015, CA_X=0.15)


@dataclass(frozen=True, slots=True, kw_only=True)
class Airframe:
    """Physical parameters of one fixed-wing UAV (Sec. IV)."""

    mass: float = 1.72  # m_j [kg]
    wing_area: float = 0.285  # A_j [m^2]
    rho: float = 1.22  # air density [kg/m^3]
    g: float = GRAVITY  # [m/s^2]


def aero_force(v: np.ndarray, c: AeroCoefficients, airframe: Airframe) -> np.ndarray:
    """Aerodynamic force f_v(rho, v) in {B} [N], v shape (..., 3) [m/s] -> (..., 3)."""
    k = 0.5 * airframe.rho * airframe.wing_area
    speed = np.linalg.norm(v, axis=-1)
    v2, v3 = v[..., 1], v[..., 2]
    wz = c.C0_Z * speed + c.Ca_Z * v3  # |v| C_Z
    fx = -k * (c.C0_X * speed * speed + c.CA_X * wz * wz)
    fy = -k * c.Cb_Y * speed * v2
    fz = -k * speed * wz
    f = np.empty(v.shape)
    f[..., 0], f[..., 1], f[..., 2] = fx, fy, fz
    return f


def aero_jacobian(v: np.ndarray, c: AeroCoefficients, airframe: Airframe) -> np.ndarray:
    """Exact Jacobian d f_v / d v [N s/m], shape (..., 3) -> (..., 3, 3) (erratum E4)."""
    k = 0.5 * airframe.rho * airframe.wing_area
    speed = np.linalg.norm(v, axis=-1)
    u = v / speed[..., None]  # d|v|/dv
    v2, v3 = v[..., 1:2], v[..., 2]
    wz = (c.C0_Z * speed + c.Ca_Z * v3)[..., None]
    dwz = c.C0_Z * u  # d wz / dv = C0_Z u + Ca_Z e3
    dwz[..., 2] += c.Ca_Z
    J = np.empty(v.shape[:-1] + (3, 3))
    J[..., 0, :] = (-2.0 * k * c.C0_X) * v - (2.0 * k * c.CA_X) * wz * dwz  # d fx / dv
    J[..., 1, :] = (-k * c.Cb_Y) * v2 * u  # d fy / dv = -k Cb_Y (v2 u + |v| e2)
    J[..., 1, 1] -= (k * c.Cb_Y) * speed
    J[..., 2, :] = -k * (wz * u + speed[..., None] * dwz)  # d fz / dv
    return J


def angle_of_attack(v: np.ndarray) -> np.ndarray:
    """alpha = asin(v3 / |v|) [rad], v shape (..., 3) in {B}."""
    return np.arcsin(np.clip(v[..., 2] / np.linalg.norm(v, axis=-1), -1.0, 1.0))


def sideslip(v: np.ndarray) -> np.ndarray:
    """beta = asin(v2 / |v|) [rad], v shape (..., 3) in {B}."""
    return np.arcsin(np.clip(v[..., 1] / np.linalg.norm(v, axis=-1), -1.0, 1.0))
