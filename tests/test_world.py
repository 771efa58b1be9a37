"""Tests of the world's physics: the airframe (19)-(20) and the wind (Dryden turbulence)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from platoon.model import so3
from platoon.model.airframe import TRUE_AERO, Airframe, aero_force, aero_jacobian, angle_of_attack
from platoon.model.dynamics import (
    acceleration,
    body_force,
    level_trim,
    measure,
    relative_wind,
    step,
    trim_thrust_x_balance,
)
from platoon.model.states import AirframeCommand, AirframeState
from platoon.model.wind import (
    WindModel,
    WindState,
    tick_noise,
    wind_initial,
    wind_output,
    wind_step,
    wind_tick,
    wind_velocity,
)
from platoon.tools.cli import main as cli_main
from platoon.world.main import PaceKeeper, StallWatch
from scipy.optimize import brentq

AF = Airframe()


def random_state(rng: np.random.Generator, n: int) -> AirframeState:
    return AirframeState(
        p=rng.normal(scale=50.0, size=(n, 3)),
        R=so3.exp(rng.normal(scale=2.0, size=(n, 3))),
        p_dot=rng.normal(scale=3.0, size=(n, 3)) + np.array([15.0, 0.0, 0.0]),
        f_t=rng.uniform(-5.0, 5.0, size=n),
    )


# ---------------------------------------------------------------- airframe (19)-(20)


def test_acceleration_is_zero_at_level_trim():
    V = 15.0
    m_g = AF.mass * AF.g

    # Solve the trim independently of model.dynamics: pitch = alpha, flight path level.
    def v_body(a):
        return V * np.array([[np.cos(a), 0.0, np.sin(a)]])

    alpha = brentq(
        lambda a: aero_force(v_body(a), TRUE_AERO, AF)[0, 2] + m_g * np.cos(a), -0.5, 0.5
    )
    f_t = -aero_force(v_body(alpha), TRUE_AERO, AF)[0, 0] + m_g * np.sin(alpha)
    state = AirframeState(
        p=np.zeros((1, 3)),
        R=so3.rot_y(alpha)[None],
        p_dot=np.array([[V, 0.0, 0.0]]),
        f_t=np.array([f_t]),
    )
    v = relative_wind(state, np.zeros((1, 3)))
    np.testing.assert_allclose(angle_of_attack(v), [alpha], atol=1e-12)
    np.testing.assert_allclose(acceleration(state, np.zeros((1, 3)), AF, TRUE_AERO), 0.0, atol=1e-9)

    # The same with a constant wind: the airframe moves with the air mass plus its airspeed.
    v_w = np.array([[3.0, -4.0, 0.5]])
    windy = AirframeState(p=state.p, R=state.R, p_dot=state.p_dot + v_w, f_t=state.f_t)
    np.testing.assert_allclose(acceleration(windy, v_w, AF, TRUE_AERO), 0.0, atol=1e-9)

    # The helper in model.dynamics agrees, and matches docs/CONVENTIONS.md (trim about 2.6 N).
    alpha_h, f_t_h = level_trim(V, AF, TRUE_AERO)
    assert alpha_h == pytest.approx(alpha, abs=1e-10)
    assert f_t_h == pytest.approx(f_t, abs=1e-9)
    assert f_t == pytest.approx(2.62, abs=0.01)
    # The x-balance thrust cancels f_v,X only; it is level trim only up to m g sin(alpha).
    x_bal = trim_thrust_x_balance(v_body(alpha)[0], AF, TRUE_AERO)
    assert x_bal == pytest.approx(f_t - m_g * np.sin(alpha), abs=1e-12)
    level = AirframeState(p=state.p, R=np.eye(3)[None], p_dot=v_body(alpha), f_t=np.array([x_bal]))
    f = body_force(level, np.zeros(3), AF, TRUE_AERO)
    assert abs(f[0, 0]) < 1e-12


def test_acceleration_matches_equation_19_at_random_states():
    rng = np.random.default_rng(1)
    n = 7
    state = random_state(rng, n)
    v_w = rng.normal(size=(n, 3))
    a = acceleration(state, v_w, AF, TRUE_AERO)
    for i in range(n):
        v = state.R[i].T @ (state.p_dot[i] - v_w[i])
        f = aero_force(v[None], TRUE_AERO, AF)[0] + np.array([state.f_t[i], 0.0, 0.0])
        expected = (state.R[i] @ f + AF.mass * AF.g * np.array([0.0, 0.0, 1.0])) / AF.mass
        np.testing.assert_allclose(a[i], expected, rtol=1e-13, atol=1e-12)


def test_step_is_explicit_euler_exactly():
    rng = np.random.default_rng(2)
    n = 5
    state = random_state(rng, n)
    cmd = AirframeCommand(f_t_dot=rng.normal(size=n), omega_B=rng.normal(size=(n, 3)))
    v_w = rng.normal(size=(n, 3))
    dt = 0.01
    nxt = step(state, cmd, v_w, dt, AF, TRUE_AERO)
    a = acceleration(state, v_w, AF, TRUE_AERO)
    np.testing.assert_array_equal(nxt.p, state.p + dt * state.p_dot)
    np.testing.assert_array_equal(nxt.p_dot, state.p_dot + dt * a)
    np.testing.assert_array_equal(nxt.f_t, state.f_t + dt * cmd.f_t_dot)
    np.testing.assert_allclose(nxt.R, state.R @ so3.exp(dt * cmd.omega_B), atol=1e-15)
    # The input state is untouched (pure function).
    assert not np.shares_memory(nxt.p_dot, state.p_dot)


def test_step_keeps_R_on_SO3_with_large_rates():
    rng = np.random.default_rng(3)
    n = 10
    state = random_state(rng, n)
    omega = rng.normal(scale=10.0, size=(n, 3))  # ~10 rad/s, 0.1 rad per tick
    cmd = AirframeCommand(f_t_dot=np.zeros(n), omega_B=omega)
    for _ in range(1000):
        state = step(state, cmd, np.zeros(3), 0.01, AF, TRUE_AERO)
    R = state.R
    np.testing.assert_allclose(
        R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape), atol=1e-12
    )
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)


def test_aero_jacobian_matches_central_differences():
    rng = np.random.default_rng(4)
    # Random directions over the whole sphere (alpha, beta up to +-90 deg) and a range of speeds.
    d = rng.normal(size=(200, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    v = d * rng.uniform(2.0, 40.0, size=(200, 1))
    v[:3] = [
        [15.0, 0.0, 0.0],
        [1.0, 0.0, 14.0],
        [1.0, -14.0, 0.5],
    ]  # level, alpha ~ 86, beta ~ -86 deg
    J = aero_jacobian(v, TRUE_AERO, AF)
    h = 1e-6 * np.linalg.norm(v, axis=1, keepdims=True)
    J_fd = np.empty_like(J)
    for j in range(3):
        dv = h * np.eye(3)[j]
        fp, fm = aero_force(v + dv, TRUE_AERO, AF), aero_force(v - dv, TRUE_AERO, AF)
        J_fd[:, :, j] = (fp - fm) / (2.0 * h)
    for i in range(v.shape[0]):
        np.testing.assert_allclose(J[i], J_fd[i], rtol=1e-6, atol=1e-6 * np.abs(J_fd[i]).max())


def test_measure_reports_the_true_acceleration():
    rng = np.random.default_rng(5)
    n = 4
    state = random_state(rng, n)
    v_w = rng.normal(size=(n, 3))
    v_w_dot = rng.normal(size=(n, 3))
    m = measure(state, v_w, v_w_dot, AF, TRUE_AERO)
    np.testing.assert_array_equal(m.p_ddot, acceleration(state, v_w, AF, TRUE_AERO))
    for name in ("p", "R", "p_dot", "f_t"):
        np.testing.assert_array_equal(getattr(m, name), getattr(state, name))
    np.testing.assert_array_equal(m.v_w, v_w)
    np.testing.assert_array_equal(m.v_w_dot, v_w_dot)
    # A single (3,) wind is broadcast to every UAV.
    m1 = measure(state, np.array([1.0, 2.0, 3.0]), np.zeros(3), AF, TRUE_AERO)
    assert m1.v_w.shape == (n, 3) and m1.v_w_dot.shape == (n, 3)


# ---------------------------------------------------------------- wind


def test_zero_sigma_is_the_constant_wind():
    model = WindModel(constant=(2.0, -1.0, 0.3), sigma=0.0, seed=7)
    state = wind_initial(model, 6)
    for _ in range(5):
        v_w, v_w_dot = wind_velocity(model, state)
        np.testing.assert_array_equal(v_w, np.tile([2.0, -1.0, 0.3], (6, 1)))
        np.testing.assert_array_equal(v_w_dot, 0.0)
        state = wind_step(model, state)
    assert state.tick == 5
    np.testing.assert_array_equal(state.x, 0.0)


def run_wind(model: WindModel, n: int, ticks: int) -> tuple[np.ndarray, np.ndarray]:
    state = wind_initial(model, n)
    vs, vds = [], []
    for _ in range(ticks):
        v_w, v_w_dot, state = wind_tick(model, state)
        vs.append(v_w)
        vds.append(v_w_dot)
    return np.array(vs), np.array(vds)


def test_same_seed_replays_different_seed_differs():
    kw = dict(constant=(1.0, 0.0, 0.0), sigma=1.5, length=50.0, airspeed=15.0, dt=0.01)
    a, ad = run_wind(WindModel(seed=11, **kw), 3, 50)
    b, bd = run_wind(WindModel(seed=11, **kw), 3, 50)
    c, _ = run_wind(WindModel(seed=12, **kw), 3, 50)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(ad, bd)
    assert np.abs(a - c).max() > 1e-3
    # Separate calls agree with the combined one, and noise of UAV i does not depend on n.
    model = WindModel(seed=11, **kw)
    s = wind_initial(model, 3)
    for k in range(3):
        v_w, v_w_dot = wind_velocity(model, s)
        np.testing.assert_array_equal(v_w, a[k])
        np.testing.assert_array_equal(v_w_dot, ad[k])
        s = wind_step(model, s)
    np.testing.assert_array_equal(tick_noise(model, 5, 9)[:3], tick_noise(model, 3, 9))


def test_turbulence_std_matches_sigma():
    sigma = 2.0
    # tau = L / V = 0.2 s, so 200k ticks of 0.01 s span 10^4 correlation times.
    model = WindModel(
        constant=(5.0, 0.0, 0.0), sigma=sigma, length=3.0, airspeed=15.0, dt=0.01, seed=3
    )
    ticks = 200_000
    x = np.zeros((1, 5))
    v = np.empty((ticks, 3))
    # Same recursion as wind_step, with the noise drawn in one go for speed; the first ticks are
    # checked against wind_tick below so this cannot drift from the real code.
    noise = model.noise_std * np.random.default_rng(0).standard_normal((ticks, 3))
    for k in range(ticks):
        v[k] = x[0] @ model.C.T
        x = x @ model.Ad.T + noise[k] @ model.Bd.T
    std = v[1000:].std(axis=0)
    np.testing.assert_allclose(std, sigma, rtol=0.1)
    # The output is zero-mean turbulence about the constant wind.
    np.testing.assert_allclose(v[1000:].mean(axis=0), 0.0, atol=0.1 * sigma)

    state = WindState(x=np.zeros((1, 5)), tick=0)
    x = np.zeros((1, 5))
    for k in range(20):
        v_w, _, state = wind_tick(model, state)
        np.testing.assert_allclose(v_w[0], x[0] @ model.C.T + [5.0, 0.0, 0.0], atol=1e-14)
        x = x @ model.Ad.T + tick_noise(model, 1, k) @ model.Bd.T
    np.testing.assert_allclose(state.x, x, atol=1e-14)


def test_wind_rate_is_the_derivative_of_the_continuous_response():
    rng = np.random.default_rng(8)
    dt = 1e-5
    model = WindModel(
        constant=(0.0, 1.0, 0.0), sigma=1.0, length=30.0, airspeed=15.0, dt=dt, seed=5
    )
    x0 = rng.normal(size=(4, 5))

    # Noise-free response from a nonzero state: v(t) = C expm(A t) x0.
    v0, vd0 = wind_output(model, x0, np.zeros((4, 3)))
    v1, _ = wind_output(model, x0 @ model.Ad.T, np.zeros((4, 3)))
    np.testing.assert_allclose(vd0, (v1 - v0) / dt, rtol=1e-4)

    # With the held noise of the tick, through the public functions.
    state = WindState(x=x0, tick=17)
    v_a, vd_a, nxt = wind_tick(model, state)
    v_b, _ = wind_velocity(model, nxt)
    np.testing.assert_allclose(vd_a, (v_b - v_a) / dt, rtol=1e-4)
    assert np.abs(vd_a - vd0).max() > 1.0  # the noise term C B n_k really is in v_w_dot


def test_wind_model_rejects_bad_parameters():
    with pytest.raises(ValueError, match="length"):
        WindModel(sigma=1.0, length=0.0)
    with pytest.raises(ValueError, match="sigma"):
        WindModel(sigma=-1.0)
    with pytest.raises(ValueError, match="constant"):
        WindModel(constant=(1.0, 2.0))


# The world's elastic clock and stall watch (world/main.py), and the outcome judge


def test_an_elastic_pace_never_bursts_to_catch_up_and_measures_its_lag():
    clock = PaceKeeper(period=0.01, dt=0.01, elastic=True)
    clock.start(100.0)
    assert clock.wait_s(1, 100.0) == pytest.approx(0.01)
    assert clock.released(1, 100.5) == pytest.approx(0.49)  # 0.5 s late: the lag
    assert clock.wait_s(2, 100.5) == pytest.approx(0.01)  # the next one period later, no burst
    assert clock.released(2, 100.51) == pytest.approx(0.49)
    hard = PaceKeeper(period=0.01, dt=0.01, elastic=False)
    hard.start(100.0)
    hard.released(1, 100.5)
    assert hard.wait_s(2, 100.5) < 0  # the hard clock catches up


def test_a_stalled_agent_is_waited_for_again_once_anything_arrives():
    w = StallWatch()
    w.owes(2, 10.0)
    assert not w.is_stalled(2, 10.9, seen=9.0, bound=1.0)
    assert w.is_stalled(2, 11.1, seen=9.0, bound=1.0)
    assert w.is_stalled(2, 20.0, seen=9.0, bound=1.0)  # still owed: no 1 s wait every tick
    assert not w.is_stalled(2, 20.0, seen=19.5, bound=1.0)  # back from a freeze
    w.paid(2)
    assert not w.is_stalled(2, 30.0, seen=9.0, bound=1.0)  # owes nothing since now


def test_an_operator_command_of_1e308_is_judged_not_finite(tmp_path, capsys):
    seg = "operator.segments=[{start=0.2, end=30.0, ramp=0.1, u=[1e308, 0.0, 0.0]}]"
    out = tmp_path / "run"
    code = cli_main(["sim", "paper", "--set", "n_uavs=2", "--set", "duration=3", "--set", seg,
                     "--no-plots", "-q", "--out", str(out)])  # fmt: skip
    outcome = json.loads((out / "metrics.json").read_text())["outcome"]
    assert code == 3 == outcome["exit_status"] and outcome["outcome"] == "non-finite"
    assert outcome["tick"] is not None and outcome["uav"] == 1
    assert "not finite at tick" in capsys.readouterr().out
