"""The SO(3) helpers against their definitions: exp against scipy's matrix exponential on both of
its branches (series and sin/cos), log as its inverse, cross against numpy's, and the local
layer's null vector against the signed minors it is defined by."""

from __future__ import annotations

import numpy as np
import pytest
from platoon.model import so3
from reference_law import _null_vector
from scipy.linalg import expm


def _rodrigues_long_double(phi: np.ndarray) -> np.ndarray:
    """exp(hat(phi)) in long double by the closed form (accurate away from 0; scipy's expm
    loses ~1e-13 at angles of several radians)."""
    p = phi.astype(np.longdouble)
    t = np.sqrt((p * p).sum())
    K = np.array([[0, -p[2], p[1]], [p[2], 0, -p[0]], [-p[1], p[0], 0]], dtype=np.longdouble)
    return np.eye(3, dtype=np.longdouble) + np.sin(t) / t * K + (1 - np.cos(t)) / t**2 * (K @ K)


def _reference(phi: np.ndarray) -> np.ndarray:
    return expm(so3.hat(phi)) if np.linalg.norm(phi) < 0.5 else _rodrigues_long_double(phi)


@pytest.mark.parametrize("scale", [1e-9, 1e-5, 1e-3, 0.02, 0.05, 0.3, 1.0, 3.0])
def test_exp_is_the_matrix_exponential_of_hat(scale):
    rng = np.random.default_rng(int(scale * 1e9) % 2**32)
    phi = rng.normal(size=(40, 3)) * scale
    R = so3.exp(phi)
    for p, r in zip(phi, R, strict=True):
        np.testing.assert_allclose(r, _reference(p).astype(float), rtol=0, atol=2e-15)
    # one batch mixing both branches (a large angle switches off the series for all rows)
    mixed = np.concatenate((phi[:5], [[2.0, 0.0, 0.0]]))
    for p, r in zip(mixed, so3.exp(mixed), strict=True):
        np.testing.assert_allclose(r, _reference(p).astype(float), rtol=0, atol=2e-15)


def test_exp_keeps_batch_shapes_and_lands_on_so3():
    rng = np.random.default_rng(1)
    assert so3.exp(np.zeros(3)).shape == (3, 3)
    R = so3.exp(rng.normal(size=(2, 5, 3)))
    assert R.shape == (2, 5, 3, 3)
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape),
                               atol=1e-14)  # fmt: skip
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-14)


def test_log_inverts_exp():
    rng = np.random.default_rng(2)
    phi = rng.normal(size=(50, 3))
    phi *= (rng.uniform(0.0, 3.0, size=50) / np.linalg.norm(phi, axis=1))[:, None]
    np.testing.assert_allclose(so3.log(so3.exp(phi)), phi, atol=1e-12)


def test_cross_matches_numpy_and_broadcasts():
    rng = np.random.default_rng(3)
    a, b = rng.normal(size=(7, 3)), rng.normal(size=(7, 3))
    np.testing.assert_allclose(so3.cross(a, b), np.cross(a, b), atol=1e-15)
    many = rng.normal(size=(7, 4, 3))
    np.testing.assert_allclose(so3.cross(a[:, None], many), np.cross(a[:, None], many), atol=1e-15)


def test_null_vector_is_the_signed_minors_of_g():
    rng = np.random.default_rng(4)
    G = rng.normal(size=(30, 3, 4))
    n = _null_vector(G)
    for i in range(4):
        cols = [c for c in range(4) if c != i]
        np.testing.assert_allclose(n[:, i], (-1) ** i * np.linalg.det(G[:, :, cols]), atol=1e-12)
    np.testing.assert_allclose((G @ n[:, :, None])[..., 0], 0.0, atol=1e-12)
    np.testing.assert_allclose(np.einsum("ni,ni->n", n, n),
                               np.linalg.det(G @ np.swapaxes(G, 1, 2)), rtol=1e-10)  # fmt: skip
