"""Wind: a constant wind plus seeded Dryden turbulence, batched over n UAVs.

The paper assumes the wind velocity v_w in {O} is measured ([18], after (20)); the world computes
it here and hands v_w and its rate to each agent (``model.dynamics.measure``).

Dryden spectra in the MIL-F-8785C form, with three simplifications (stated, not hidden):
  * one intensity ``sigma`` [m/s] and one length scale ``length`` L [m] on all three axes;
  * the axes are the inertial N, E, D axes of {O} (u -> north, v -> east, w -> down), not the
    body or mean-wind axes, so the filters do not depend on the attitude;
  * each UAV has its own independent turbulence (no spatial correlation along the platoon).

    H_u(s)   = sigma sqrt(2 L / (pi V)) / (1 + tau s)                      tau = L / V
    H_v,w(s) = sigma sqrt(L / (pi V)) (1 + sqrt(3) tau s) / (1 + tau s)^2

V [m/s] is the nominal airspeed. These are written for a one-sided spectrum,
sigma^2 = int_0^inf |H(j w)|^2 dw; for the output to have standard deviation ``sigma`` the driving
white noise must have two-sided intensity pi (E n(t) n(t') = pi delta(t - t')). Unit intensity
would give sigma / sqrt(pi).

Realisation (both strictly proper, D = 0, so v_w_dot is finite):
    u:    x_dot = -x / tau + n / tau,                  y = K_u x
    v, w: x_dot = [[0, 1], [-1/tau^2, -2/tau]] x + [0, 1]^T n,
          y = [K / tau^2, sqrt(3) K / tau] x
    with K_u = sigma sqrt(2 L / (pi V)), K = sigma sqrt(L / (pi V)).

Discrete time: over tick k the noise is held (zero-order hold) at n_k ~ N(0, pi/dt) per axis,
and the state is propagated exactly, x_k+1 = Ad x_k + Bd n_k with [Ad Bd] from expm of the
augmented matrix [[A, B], [0, 0]] dt (computed once, in ``WindModel``). At the start of tick k

    v_w     = C x_k + constant                 (D = 0)
    v_w_dot = C (A x_k + B n_k)                exact derivative of the held-input response.

v_w_dot contains C B n_k, so it is noisy: its standard deviation grows like 1/sqrt(dt) (white-noise
driven turbulence has no derivative in the limit); this is the rate of the v_w that the world
actually applies during the tick.

Determinism: n_k is a pure function of (seed, k, n): ``np.random.default_rng([seed, k])`` drawing an
(n, 3) array in C order, so a seed replays identically in any process, and UAV i's noise does not
depend on how many UAVs follow it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from platoon.model import law

N_STATES = 5  # u: 1, v: 2, w: 2


@dataclass(frozen=True, slots=True, kw_only=True)
class WindModel:
    """Parameters of the wind and the discretised Dryden filters (derived fields computed once)."""

    constant: tuple[float, float, float] = (0.0, 0.0, 0.0)  # mean wind in {O} [m/s]
    sigma: float = 0.0  # turbulence intensity (std of each axis) [m/s]
    length: float = 200.0  # Dryden length scale L [m]
    airspeed: float = 15.0  # nominal airspeed V [m/s]
    dt: float = 0.01  # tick [s]
    seed: int = 0

    # Derived (not compared, not in repr).
    A: np.ndarray = field(init=False, repr=False, compare=False)  # (5, 5) continuous
    B: np.ndarray = field(init=False, repr=False, compare=False)  # (5, 3)
    C: np.ndarray = field(init=False, repr=False, compare=False)  # (3, 5)
    Ad: np.ndarray = field(init=False, repr=False, compare=False)  # (5, 5) exact ZOH
    Bd: np.ndarray = field(init=False, repr=False, compare=False)  # (5, 3)
    noise_std: float = field(init=False, repr=False, compare=False)  # sqrt(pi / dt)
    v_const: np.ndarray = field(init=False, repr=False, compare=False)  # (3,)

    def __post_init__(self) -> None:
        const = tuple(float(c) for c in self.constant)
        if len(const) != 3 or not all(np.isfinite(const)):
            raise ValueError(f"wind constant must be 3 finite numbers, got {self.constant!r}")
        if not (self.sigma >= 0.0 and np.isfinite(self.sigma)):
            raise ValueError(f"wind sigma must be finite and >= 0, got {self.sigma!r}")
        for name in ("length", "airspeed", "dt"):
            val = getattr(self, name)
            if not (val > 0.0 and np.isfinite(val)):
                raise ValueError(f"wind {name} must be finite and > 0, got {val!r}")
        sa = object.__setattr__
        sa(self, "constant", const)
        v_const = np.array(const)
        v_const.flags.writeable = False
        sa(self, "v_const", v_const)

        L, V, s = float(self.length), float(self.airspeed), float(self.sigma)
        tau = L / V
        K_u = s * np.sqrt(2.0 * L / (np.pi * V))
        K = s * np.sqrt(L / (np.pi * V))
        A = np.zeros((N_STATES, N_STATES))
        B = np.zeros((N_STATES, 3))
        C = np.zeros((3, N_STATES))
        # u (north): K_u / (1 + tau s)
        A[0, 0] = -1.0 / tau
        B[0, 0] = 1.0 / tau
        C[0, 0] = K_u
        # v (east) and w (down): K (1 + sqrt(3) tau s) / (1 + tau s)^2, controllable canonical form
        for axis, i in ((1, 1), (2, 3)):
            A[i, i + 1] = 1.0
            A[i + 1, i] = -1.0 / tau**2
            A[i + 1, i + 1] = -2.0 / tau
            B[i + 1, axis] = 1.0
            C[axis, i] = K / tau**2
            C[axis, i + 1] = np.sqrt(3.0) * K / tau
        M = np.zeros((N_STATES + 3, N_STATES + 3))
        M[:N_STATES, :N_STATES] = A
        M[:N_STATES, N_STATES:] = B
        import scipy.linalg  # noqa: PLC0415 (only a turbulent wind needs it; not every role's start)

        E = scipy.linalg.expm(M * self.dt)
        Ad, Bd = E[:N_STATES, :N_STATES].copy(), E[:N_STATES, N_STATES:].copy()
        for name, val in (("A", A), ("B", B), ("C", C), ("Ad", Ad), ("Bd", Bd)):
            val.flags.writeable = False
            sa(self, name, val)
        sa(self, "noise_std", float(np.sqrt(np.pi / self.dt)))


@dataclass(frozen=True, slots=True, kw_only=True)
class WindState:
    """Turbulence filter states of n UAVs at the start of tick ``tick``."""

    x: np.ndarray  # (n, N_STATES)
    tick: int


def wind_initial(model: WindModel, n: int) -> WindState:
    """Filters at rest (x = 0) at tick 0, for n UAVs."""
    return WindState(x=np.zeros((n, N_STATES)), tick=0)


def tick_noise(model: WindModel, n: int, tick: int) -> np.ndarray:
    """Held white noise n_k of tick k, shape (n, 3), variance pi/dt: a pure function of
    (seed, tick, n), and row i does not depend on n."""
    rng = np.random.default_rng([model.seed, tick])
    return model.noise_std * rng.standard_normal((n, 3))


@law._jit
def _affine(
    X: np.ndarray, i: int, noise: np.ndarray, M: np.ndarray, N: np.ndarray, z: np.ndarray
) -> None:
    """z = M x + N n for UAV i's filters x = X[i] and held noise n = noise[i] (in this order)."""
    for s in range(N_STATES):
        acc = 0.0
        for r in range(N_STATES):
            acc += X[i, r] * M[s, r]
        acc2 = 0.0
        for b in range(3):
            acc2 += noise[i, b] * N[s, b]
        z[s] = acc + acc2


@law._jit
def wind_rows(
    X: np.ndarray,
    noise: np.ndarray,
    A: np.ndarray,
    B: np.ndarray,
    C: np.ndarray,
    v_const: np.ndarray,
    V_w: np.ndarray,
    V_w_dot: np.ndarray,
) -> None:
    """v_w = C x + constant and v_w_dot = C (A x + B n) of every UAV's filters x (n, N_STATES)
    with the held noise n (n, 3), into V_w and V_w_dot (n, 3) (``wind_output``)."""
    z = np.empty(N_STATES)
    for i in range(len(X)):
        _affine(X, i, noise, A, B, z)
        for a in range(3):
            acc = 0.0
            acc_dot = 0.0
            for s in range(N_STATES):
                acc += X[i, s] * C[a, s]
                acc_dot += z[s] * C[a, s]
            V_w[i, a] = acc + v_const[a]
            V_w_dot[i, a] = acc_dot


@law._jit
def wind_next(X: np.ndarray, noise: np.ndarray, Ad: np.ndarray, Bd: np.ndarray) -> None:
    """x <- Ad x + Bd n of every UAV's filters, in place (``wind_step``)."""
    z = np.empty(N_STATES)
    for i in range(len(X)):
        _affine(X, i, noise, Ad, Bd, z)
        for s in range(N_STATES):
            X[i, s] = z[s]


def wind_output(
    model: WindModel, x: np.ndarray, noise: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(v_w, v_w_dot) in {O} [m/s, m/s^2], shapes (n, 3), at filter state x (n, 5) with the held
    input ``noise`` (n, 3): v_w = C x + constant, v_w_dot = C (A x + B noise)."""
    n = x.shape[0]
    v_w, v_w_dot = np.empty((n, 3)), np.empty((n, 3))
    wind_rows(np.ascontiguousarray(x, dtype=float), np.ascontiguousarray(noise, dtype=float),
              model.A, model.B, model.C, model.v_const, v_w, v_w_dot)  # fmt: skip
    return v_w, v_w_dot


def wind_velocity(model: WindModel, state: WindState) -> tuple[np.ndarray, np.ndarray]:
    """(v_w, v_w_dot) in {O}, shapes (n, 3), at the start of tick ``state.tick``.

    With sigma = 0 this is exactly the constant wind with zero rate (no random numbers drawn).
    """
    n = state.x.shape[0]
    if model.sigma == 0.0:
        return np.tile(model.v_const, (n, 1)), np.zeros((n, 3))
    return wind_output(model, state.x, tick_noise(model, n, state.tick))


def wind_step(model: WindModel, state: WindState) -> WindState:
    """Advance the filters over one tick with that tick's held noise: x <- Ad x + Bd n_k."""
    if model.sigma == 0.0:
        return WindState(x=state.x, tick=state.tick + 1)
    noise = tick_noise(model, state.x.shape[0], state.tick)
    x = np.array(state.x, dtype=float, order="C")
    wind_next(x, noise, model.Ad, model.Bd)  # x <- Ad x + Bd n
    return WindState(x=x, tick=state.tick + 1)


def wind_tick(model: WindModel, state: WindState) -> tuple[np.ndarray, np.ndarray, WindState]:
    """``wind_velocity`` and ``wind_step`` together: returns (v_w, v_w_dot, next_state)."""
    v_w, v_w_dot = wind_velocity(model, state)
    return v_w, v_w_dot, wind_step(model, state)
