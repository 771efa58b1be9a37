"""The operator's stick: discrete inputs (keys, a digital pad) smoothed into u_user and its exact
time derivative u_user_dot, as the forefront VNF needs them (Sec. IV: "u_user_dot, which is
provided by the device and smooth enough"; model/forefront.py differentiates w_ref with it).

Each axis of u_user = (u1, u2, u3) is a critically damped second-order filter of its target r
(a step function of time: a key pressed, a stick released, an assist's shaped command):

    u_ddot = omega^2 (r - u) - 2 omega u_dot

u and u_dot are the filter's states, so u is C^1 and the published u_dot is its exact
derivative. The filter is the cascade of two first-order lags, y_dot = omega (r - y),
u_dot = omega (y - u) with y = u + u_dot / omega, which gives the bounds used in the tests: from
rest, with every target |r| <= A, |y| <= A and |u| <= A at all times, so

    |u_dot| <= 2 omega A,    |u_ddot| <= 4 omega^2 A.

:func:`stick_step` advances the filter over dt with r held constant, by the closed-form solution
(exact for any dt, so n steps of dt/n equal one step of dt). With e = u - r, v = u_dot, a = omega:

    e(dt) = (e0 + (v0 + a e0) dt) exp(-a dt)
    v(dt) = (v0 - a dt (v0 + a e0)) exp(-a dt)
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, slots=True, kw_only=True)
class StickFilter:
    """The smoothing filter of every axis."""

    omega: float = 4.0  # natural frequency [rad/s]; a step settles to 1 % in about 6.6 / omega

    def __post_init__(self) -> None:
        if not (math.isfinite(self.omega) and self.omega > 0.0):
            raise ValueError(f"stick filter: omega must be > 0 rad/s (got {self.omega})")


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class StickState:
    """The filter's states: the published u_user and its time derivative."""

    u: np.ndarray  # (3,) u_user = (u1, u2, u3)
    u_dot: np.ndarray  # (3,) [1/s]


def stick_rest(u: np.ndarray | None = None) -> StickState:
    """The stick at rest, at u (default centred: zero)."""
    u0 = np.zeros(3) if u is None else np.array(u, dtype=float).reshape(3)
    return StickState(u=u0, u_dot=np.zeros(3))


def stick_step(
    state: StickState, target: np.ndarray, dt: float, filt: StickFilter = StickFilter()
) -> StickState:
    """The filter state dt seconds later, the target (3,) held constant meanwhile (exact)."""
    if not (math.isfinite(dt) and dt >= 0.0):
        raise ValueError(f"stick_step: dt must be >= 0 (got {dt})")
    r = np.asarray(target, dtype=float).reshape(3)
    if not np.all(np.isfinite(r)):
        raise ValueError(f"stick_step: target must be finite (got {r})")
    a = filt.omega
    decay = math.exp(-a * dt)
    e0 = state.u - r
    c = state.u_dot + a * e0
    return StickState(
        u=r + (e0 + c * dt) * decay,
        u_dot=(state.u_dot - a * dt * c) * decay,
    )


def stick_bounds(amplitude: float, filt: StickFilter = StickFilter()) -> tuple[float, float]:
    """(max |u_dot|, max |u_ddot|) from rest for targets bounded by amplitude (module docstring)."""
    return 2.0 * filt.omega * amplitude, 4.0 * filt.omega**2 * amplitude
