"""SO(3) helpers used by both control layers and the airframe physics.

Conventions (docs/CONVENTIONS.md): ``hat(x) @ y == cross(x, y)``; every function accepts
a leading batch shape ``(...)`` so the whole platoon is processed in one call.
"""

from __future__ import annotations

import math

import numpy as np
from platoon.model import law

# Levi-Civita symbol flattened so that (a x b) = (a outer b).reshape(9) @ _EPS: one multiply and
# one small matmul, 2x faster than np.cross on small batches and exact (the other terms are 0).
_EPS: np.ndarray = np.zeros((3, 3, 3))
_EPS[0, 1, 2] = _EPS[1, 2, 0] = _EPS[2, 0, 1] = 1.0
_EPS[0, 2, 1] = _EPS[2, 1, 0] = _EPS[1, 0, 2] = -1.0
_EPS = _EPS.reshape(9, 3)
_HAT = -_EPS.T.copy()  # (3, 9): hat(x).reshape(9) = x @ _HAT


def hat(x: np.ndarray) -> np.ndarray:
    """Skew matrix of x, shape (..., 3) -> (..., 3, 3), with hat(x) @ y = x x y."""
    x = np.asarray(x, dtype=float)
    return (x @ _HAT).reshape(x.shape[:-1] + (3, 3))


def vee(S: np.ndarray) -> np.ndarray:
    """Inverse of hat for a skew matrix, shape (..., 3, 3) -> (..., 3)."""
    return np.stack([S[..., 2, 1], S[..., 0, 2], S[..., 1, 0]], axis=-1)


# Taylor coefficients in t^2 of A = sin(t)/t and B = (1 - cos t)/t^2, to t^10: columns (A, B).
_SERIES_POWERS = np.arange(6)
_SERIES = np.array(
    [[(-1) ** k / math.factorial(2 * k + 1), (-1) ** k / math.factorial(2 * k + 2)]
     for k in range(6)]
)  # fmt: skip
_I9 = np.eye(3).reshape(9)


def exp(phi: np.ndarray) -> np.ndarray:
    """Exponential map so(3) -> SO(3) by Rodrigues' formula, shape (..., 3) -> (..., 3, 3):

        exp(hat(phi)) = cos(t) I + A hat(phi) + B phi phi^T,  t = |phi|,
        A = sin(t) / t,  B = (1 - cos t) / t^2,  cos t = 1 - B t^2.

    For t < 0.1 rad (nearly every step of a simulation: dt |omega| is a few hundredths) A, B come
    from their even Taylor series to t^10, exact to round-off (next term < 1e-16), evaluated as
    one product of the powers of t^2 with the coefficient table; otherwise from sin and cos, with
    the series below t = 1e-4.
    """
    phi = np.asarray(phi, dtype=float)
    batch = phi.shape[:-1]
    phi = phi.reshape(-1, 3)
    t2 = np.einsum("ni,ni->n", phi, phi)
    if t2.size and t2.max() < 0.01:
        A, B = ((t2[:, None] ** _SERIES_POWERS) @ _SERIES).T
    else:
        small = t2 < 1e-8
        ts = np.sqrt(np.where(small, 1.0, t2))
        A = np.where(small, 1.0 - t2 / 6.0, np.sin(ts) / ts)
        B = np.where(small, 0.5 - t2 / 24.0, (1.0 - np.cos(ts)) / (ts * ts))
    R = (phi[:, :, None] * phi[:, None, :]).reshape(-1, 9) * B[:, None]
    R += (phi @ _HAT) * A[:, None]
    R += _I9 * (1.0 - B * t2)[:, None]
    return R.reshape(batch + (3, 3))


def log(R: np.ndarray) -> np.ndarray:
    """Logarithm SO(3) -> so(3) as a vector with |phi| <= pi, shape (..., 3, 3) -> (..., 3)."""
    R = np.asarray(R, dtype=float)
    cos_t = np.clip((np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    t = np.arccos(cos_t)
    w = vee(R - np.swapaxes(R, -1, -2)) / 2.0  # sin(t) * axis
    small = t < 1e-6
    sin_t = np.sin(t)
    scale = np.where(small, 1.0 + t * t / 6.0, t / np.where(small, 1.0, sin_t))
    phi = scale[..., None] * w
    # Near pi, sin(t) ~ 0 and the skew part vanishes: recover the axis from R + I.
    near_pi = t > np.pi - 1e-3
    if np.any(near_pi):
        B = (R[near_pi] + np.eye(3)) / 2.0
        cols = np.argmax(np.diagonal(B, axis1=-2, axis2=-1), axis=-1)
        axis = B[np.arange(len(cols)), :, cols]
        axis = axis / np.linalg.norm(axis, axis=-1, keepdims=True)
        # Choose the sign consistent with the (small) skew part.
        sgn = np.where(np.einsum("...i,...i->...", axis, w[near_pi]) < 0, -1.0, 1.0)
        phi[near_pi] = (sgn * t[near_pi])[..., None] * axis
    return phi


def lie_euler(R: np.ndarray, omega: np.ndarray, dt: float) -> np.ndarray:
    """Explicit Euler on SO(3) (docs/CONVENTIONS.md): R <- R expm(dt hat(omega)), omega in {B},
    for (n, 3, 3) R and (n, 3) omega (compiled: model.law.lie_euler)."""
    R = np.ascontiguousarray(R, dtype=float)
    omega = np.ascontiguousarray(omega, dtype=float)
    return law.lie_euler(R.reshape(-1, 3, 3), omega.reshape(-1, 3), dt).reshape(R.shape)


def rot_x(a: float) -> np.ndarray:
    """Rotation by angle a (rad) about e1."""
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> np.ndarray:
    """Rotation by angle a (rad) about e2."""
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> np.ndarray:
    """Rotation by angle a (rad) about e3."""
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b over the last axis; the leading axes broadcast, e.g. (n, 1, 3) x (n, k, 3) ->
    (n, k, 3) crosses one vector with k others."""
    outer = a[..., :, None] * b[..., None, :]
    return outer.reshape(outer.shape[:-2] + (9,)) @ _EPS


def rotate(R: np.ndarray, x: np.ndarray) -> np.ndarray:
    """R x for batches: R (n, 3, 3), x (n, 3) -> (n, 3)."""
    return (R @ x[..., None])[..., 0]


def rotate_T(R: np.ndarray, x: np.ndarray) -> np.ndarray:
    """R^T x for batches: R (n, 3, 3), x (n, 3) -> (n, 3)."""
    return (x[..., None, :] @ R)[..., 0, :]
