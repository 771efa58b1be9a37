"""Airframe physics of the local control layer, Sec. III-A, (19)-(20), batched over n UAVs.

    m p_B_ddot = R_B f + m g e3                                               (19)
    R_B_dot    = R_B hat(omega_B)                                             (20)
    f = f_t e1 + f_v(rho, v),   v = R_B^T (p_B_dot - v_w)

Frames (docs/CONVENTIONS.md): inertial NED {O} (e3 down), body {B} (e1 forward, e2 along
the right wing, e3 down). ``p_B``, ``p_B_dot``, ``v_w`` are in {O}; ``v``, ``f``, ``omega_B`` in
{B}. Units SI: m, s, N, rad.

The world integrates these with the true aerodynamic coefficients (``model.airframe.TRUE_AERO``)
by explicit Euler, as the paper does, with the attitude stepped on SO(3) by the exponential map
(``model.law.lie_euler_into``). Every function on records is pure; shapes carry a leading batch
axis n.

The arithmetic is compiled (numba, model/law.py's ``_jit``) and has one source: ``accelerations``
(19) and ``euler_rows`` (19)-(20) on row arrays, which the world (world/core.py), the per-tick
model (model/tick.py) and the compiled multi-tick loop (model/chunk.py) all run, and
``aero_force_row``, the aerodynamics of Sec. IV they use. ``relative_wind`` and ``body_force``
are numpy forms kept for the tests (tests/test_world.py checks the compiled (19) against them).
"""

from __future__ import annotations

import math
from dataclasses import asdict
from typing import NamedTuple

import numpy as np
from platoon.model import law
from platoon.model.airframe import AeroCoefficients, Airframe, aero_force
from platoon.model.states import AirframeCommand, AirframeMeasurement, AirframeState


class Physics(NamedTuple):
    """What the airframe physics reads (numba reads NamedTuple fields by name): the airframe
    (model.airframe.Airframe) and the aerodynamic coefficients it flies with (the true ones)."""

    mass: float  # [kg]
    g: float  # [m/s^2]
    rho: float  # [kg/m^3]
    wing_area: float  # [m^2]
    C0_Z: float
    Ca_Z: float
    Cb_Y: float
    C0_X: float
    CA_X: float


def physics(airframe: Airframe, aero: AeroCoefficients) -> Physics:
    af = airframe
    return Physics(mass=af.mass, g=af.g, rho=af.rho, wing_area=af.wing_area, **asdict(aero))


@law._jit
def aero_force_row(v0: float, v1: float, v2: float, PH: Physics) -> tuple[float, float, float]:
    """f_v(rho, v) in {B} [N] of one relative wind v (model/airframe.py's aero_force, Sec. IV):
    f_X = -k (C0_X |v|^2 + CA_X wz^2), f_Y = -k Cb_Y |v| v2, f_Z = -k |v| wz,
    wz = C0_Z |v| + Ca_Z v3 = |v| C_Z, k = rho A / 2. Returns (f_X, f_Y, f_Z)."""
    k = 0.5 * PH.rho * PH.wing_area
    speed = math.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
    wz = PH.C0_Z * speed + PH.Ca_Z * v2  # |v| C_Z
    fx = -k * (PH.C0_X * speed * speed + PH.CA_X * wz * wz)
    fy = -k * PH.Cb_Y * speed * v1
    fz = -k * speed * wz
    return fx, fy, fz


@law._jit
def accelerations(
    R: np.ndarray,
    P_dot: np.ndarray,
    F_t: np.ndarray,
    V_w: np.ndarray,
    PH: Physics,
    out: np.ndarray,
) -> None:
    """p_B_ddot = (R_B f + m g e3) / m (19) of every airframe into ``out`` (n, 3), with
    f = f_t e1 + f_v(rho, v), v = R_B^T (p_B_dot - v_w) the relative wind in {B}."""
    for i in range(len(F_t)):
        d0 = P_dot[i, 0] - V_w[i, 0]
        d1 = P_dot[i, 1] - V_w[i, 1]
        d2 = P_dot[i, 2] - V_w[i, 2]
        v0 = d0 * R[i, 0, 0] + d1 * R[i, 1, 0] + d2 * R[i, 2, 0]  # R_B^T (p_B_dot - v_w)
        v1 = d0 * R[i, 0, 1] + d1 * R[i, 1, 1] + d2 * R[i, 2, 1]
        v2 = d0 * R[i, 0, 2] + d1 * R[i, 1, 2] + d2 * R[i, 2, 2]
        fx, fy, fz = aero_force_row(v0, v1, v2, PH)
        fx += F_t[i]  # f = f_t e1 + f_v
        for c in range(3):
            out[i, c] = (R[i, c, 0] * fx + R[i, c, 1] * fy + R[i, c, 2] * fz) / PH.mass  # (19)
        out[i, 2] += PH.g  # + g e3 (NED, e3 down)


@law._jit
def euler_rows(
    P: np.ndarray,
    R: np.ndarray,
    P_dot: np.ndarray,
    F_t: np.ndarray,
    f_t_dot: np.ndarray,
    omega_B: np.ndarray,
    P_ddot: np.ndarray,
    dt: float,
) -> None:
    """One explicit-Euler step of (19)-(20) of every airframe, in place (``step``):
    p_B += dt p_B_dot, p_B_dot += dt p_B_ddot (19), f_t += dt f_t_dot,
    R_B <- R_B exp(dt hat(omega_B)) (20), Lie-Euler."""
    for i in range(len(F_t)):
        for c in range(3):
            P[i, c] = P[i, c] + dt * P_dot[i, c]
            P_dot[i, c] = P_dot[i, c] + dt * P_ddot[i, c]  # (19)
        F_t[i] = F_t[i] + dt * f_t_dot[i]
        law.lie_euler_into(R[i], law._row(omega_B, i), dt)  # (20)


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
    """Inertial acceleration p_B_ddot = (R_B f + m g e3) / m in {O} [m/s^2], shape (n, 3), (19)
    (compiled: ``accelerations``)."""
    n = state.p.shape[0]
    out = np.empty((n, 3))
    accelerations(
        np.ascontiguousarray(state.R, dtype=float),
        np.ascontiguousarray(state.p_dot, dtype=float),
        np.ascontiguousarray(state.f_t, dtype=float),
        np.ascontiguousarray(np.broadcast_to(v_w, (n, 3)), dtype=float),
        physics(airframe, aero),
        out,
    )  # (19)
    return out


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
    nxt = AirframeState(
        p=np.array(state.p, dtype=float, order="C"),
        R=np.array(state.R, dtype=float, order="C"),
        p_dot=np.array(state.p_dot, dtype=float, order="C"),
        f_t=np.array(state.f_t, dtype=float, order="C"),
    )
    euler_rows(
        nxt.p, nxt.R, nxt.p_dot, nxt.f_t,
        np.ascontiguousarray(cmd.f_t_dot, dtype=float),
        np.ascontiguousarray(cmd.omega_B, dtype=float),
        np.ascontiguousarray(p_ddot, dtype=float), dt,
    )  # fmt: skip  # (19)-(20)
    return nxt


def trim_thrust_x_balance(v0_body: np.ndarray, airframe: Airframe, aero: AeroCoefficients) -> float:
    """Thrust [N] that cancels the body-x aerodynamic force: f_t = -e1^T f_v(rho, v0).

    ``v0_body`` is the relative wind in {B} [m/s], shape (3,). This is the default initial thrust;
    it is the level-flight trim thrust only at zero angle of attack. At a pitch equal to the angle
    of attack alpha, level trim needs ``m g sin(alpha)`` more (see ``level_trim``).
    """
    v = np.asarray(v0_body, dtype=float).reshape(3)
    return float(-aero_force_row(v[0], v[1], v[2], physics(airframe, aero))[0])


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

    ph = physics(airframe, aero)

    def lift_residual(alpha: float) -> float:
        v = v_of(alpha)[0]
        return float(aero_force_row(v[0], v[1], v[2], ph)[2] + m_g * np.cos(alpha))

    from scipy.optimize import brentq  # noqa: PLC0415 (scipy.optimize: a second of every role's start)

    alpha = brentq(lift_residual, -np.pi / 4, np.pi / 4, xtol=1e-15, rtol=1e-15)
    f_t = trim_thrust_x_balance(v_of(alpha)[0], airframe, aero) + m_g * np.sin(alpha)
    return float(alpha), float(f_t)
