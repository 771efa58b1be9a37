"""Airframe physics of the local control layer, Sec. III-A, (19)-(20), batched over n UAVs.

    m p_B_ddot = R_B f + m g e3                                               (19)
    R_B_dot    = R_B hat(omega_B)                                             (20)
    f = f_t e1 + f_v(rho, v),   v = R_B^T (p_B_dot - v_w)

Frames (docs/CONVENTIONS.md): inertial NED {O} (e3 down), body {B} (e1 forward, e2 along
the right wing, e3 down). ``p_B``, ``p_B_dot``, ``v_w`` are in {O}; ``v``, ``f``, ``omega_B`` in
{B}. Units SI: m, s, N, rad.

The world integrates these with the true aerodynamic coefficients (``model.airframe.TRUE_AERO``)
by explicit Euler, as the paper does, with the attitude stepped on SO(3) by the exponential map
(``model.so3.lie_euler``). Every function is pure; shapes carry a leading batch axis n.
"""

from __future__ import annotations

import numpy as np
from platoon.model.airframe import AeroCoefficients, Airframe, aero_force
from platoon.model.so3 import lie_euler
from platoon.model.states import AirframeCommand, AirframeMeasurement, AirframeState


def relative_wind(state: AirframeState, v_w: np.ndarray) -> np.ndarray:
    """Relative wind velocity v = R_B^T (p_B_dot - v_w) in {B} [m/s], shape (n, 3).

    ``v_w`` is the wind velocity in {O} [m/s], shape (n, 3) or (3,). Note the sign: this is the
    airframe's velocity through the air mass, so straight flight gives v ~ V e1 and a positive
    angle of attack has v3 > 0.
    """
    d = state.p_dot - v_w
    # Row vector times R_B is R_B^T d; faster than einsum for small n (benchmarked).
    return (d[:, None, :] @ state.R)[:, 0, :]


def body_force(
    state: AirframeState, v_w: np.ndarray, airframe: Airframe, aero: AeroCoefficients
) -> np.ndarray:
    """Total non-gravitational force f = f_t e1 + f_v(rho, v) in {B} [N], shape (n, 3).

    Defined after (20); ``v_w`` [m/s] in {O}, shape (n, 3) or (3,).
    """
    f = aero_force(relative_wind(state, v_w), aero, airframe)  # a fresh array
    f[:, 0] += state.f_t
    return f


def acceleration(
    state: AirframeState, v_w: np.ndarray, airframe: Airframe, aero: AeroCoefficients
) -> np.ndarray:
    """Inertial acceleration p_B_ddot = (R_B f + m g e3) / m in {O} [m/s^2], shape (n, 3), (19)."""
    f = body_force(state, v_w, airframe, aero)
    a = (state.R @ f[:, :, None])[:, :, 0] / airframe.mass  # (19)
    a[:, 2] += airframe.g  # + g e3 (NED, e3 down)
    return a


def measure(
    state: AirframeState,
    v_w: np.ndarray,
    v_w_dot: np.ndarray,
    airframe: Airframe,
    aero: AeroCoefficients,
) -> AirframeMeasurement:
    """What an agent receives about its airframe at a tick (Sec. IV).

    The accelerometer is ideal: ``p_ddot`` is exactly (19) with the true aerodynamics at this
    state. The wind ``v_w`` [m/s] and its rate ``v_w_dot`` [m/s^2] (both in {O}) are measured, as
    the paper assumes ([18]); they are broadcast to (n, 3).
    """
    n = state.p.shape[0]
    return AirframeMeasurement(
        p=state.p,
        R=state.R,
        p_dot=state.p_dot,
        p_ddot=acceleration(state, v_w, airframe, aero),
        f_t=state.f_t,
        v_w=v_w if np.shape(v_w) == (n, 3) else np.broadcast_to(v_w, (n, 3)).copy(),
        v_w_dot=v_w_dot if np.shape(v_w_dot) == (n, 3) else np.broadcast_to(v_w_dot, (n, 3)).copy(),
    )


def step(
    state: AirframeState,
    cmd: AirframeCommand,
    v_w: np.ndarray,
    dt: float,
    airframe: Airframe,
    aero: AeroCoefficients,
    p_ddot: np.ndarray | None = None,
) -> AirframeState:
    """One explicit-Euler step of (19)-(20) over dt [s], all right-hand sides at the tick's start.

        p_B     <- p_B + dt p_B_dot
        p_B_dot <- p_B_dot + dt p_B_ddot(state, v_w)                              (19)
        f_t     <- f_t + dt f_t_dot
        R_B     <- R_B expm(dt hat(omega_B))          (20), Lie-Euler: stays on SO(3)

    ``cmd.f_t_dot`` [N/s] (n,), ``cmd.omega_B`` [rad/s] (n, 3) in {B}; ``v_w`` [m/s] in {O} is the
    wind held over the tick. ``p_ddot``: the acceleration (19) at this state if the caller has
    already computed it (the measurement's), else it is computed here.
    """
    if p_ddot is None:
        p_ddot = acceleration(state, v_w, airframe, aero)
    return AirframeState(
        p=state.p + dt * state.p_dot,
        R=lie_euler(state.R, cmd.omega_B, dt),  # (20)
        p_dot=state.p_dot + dt * p_ddot,  # (19)
        f_t=state.f_t + dt * cmd.f_t_dot,
    )


def trim_thrust_x_balance(v0_body: np.ndarray, airframe: Airframe, aero: AeroCoefficients) -> float:
    """Thrust [N] that cancels the body-x aerodynamic force: f_t = -e1^T f_v(rho, v0).

    ``v0_body`` is the relative wind in {B} [m/s], shape (3,). This is the default initial thrust;
    it is the level-flight trim thrust only at zero angle of attack. At a pitch equal to the angle
    of attack alpha, level trim needs ``m g sin(alpha)`` more (see ``level_trim``).
    """
    v = np.asarray(v0_body, dtype=float).reshape(1, 3)
    return float(-aero_force(v, aero, airframe)[0, 0])


def level_trim(speed: float, airframe: Airframe, aero: AeroCoefficients) -> tuple[float, float]:
    """Straight, level, wings-level trim at airspeed ``speed`` [m/s] in still air.

    With R_B = rot_y(alpha) (pitch equal to the angle of attack, zero flight-path angle) and
    v = speed (cos alpha, 0, sin alpha), (19) with p_B_ddot = 0 reads in {B}

        f_Z(v) + m g cos(alpha) = 0,     f_t + f_X(v) - m g sin(alpha) = 0.

    The first is solved for alpha by bracketing on (-pi/4, pi/4) (brentq); returns
    (alpha [rad], f_t [N]). About (0.061 rad, 2.62 N) for the Sec. IV airframe at 15 m/s.
    """
    m_g = airframe.mass * airframe.g

    def v_of(alpha: float) -> np.ndarray:
        return speed * np.array([[np.cos(alpha), 0.0, np.sin(alpha)]])

    def lift_residual(alpha: float) -> float:
        return float(aero_force(v_of(alpha), aero, airframe)[0, 2] + m_g * np.cos(alpha))

    from scipy.optimize import brentq  # noqa: PLC0415 (scipy.optimize: a second of every role's start)

    alpha = brentq(lift_residual, -np.pi / 4, np.pi / 4, xtol=1e-15, rtol=1e-15)
    f_t = trim_thrust_x_balance(v_of(alpha)[0], airframe, aero) + m_g * np.sin(alpha)
    return float(alpha), float(f_t)
