"""agent/kernel.py, the compiled tick, against the numpy code it repeats (model/vnf.py,
model/forefront.py, model/local_control.py, model/so3.py): every entry point on random states,
every branch (chain form, stale and propagated predecessors, the head's two jerk forms, the
ill-conditioned G1 that falls back to the SVD form), to round-off."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from platoon.agent import kernel
from platoon.agent.core import (
    AgentParams,
    agent_params,
    agent_step,
    initial_agent_state,
    kernel_warm_up,
    rejoin_state,
    vnf_message,
)
from platoon.common.wire import LeaderCmdMsg, UavStateMsg, decode, encode
from platoon.model.airframe import ESTIMATED_AERO, Airframe
from platoon.model.gains import LocalGains, VnfGains
from platoon.model.local_control import local_control
from platoon.model.scenario import load_scenario
from platoon.model.so3 import exp
from platoon.model.states import AirframeMeasurement, VnfRates, VnfState
from platoon.model.tick import initial_state, make_context
from platoon.model.vnf import FrameKinematics, velocity_and_acceleration
from platoon.model.vnf import step as vnf_step

pytestmark = pytest.mark.skipif(not kernel.AVAILABLE, reason="numba is not installed")

RTOL = 1e-11  # round-off of a few dozen operations, BLAS and libm's last bits
SAMPLES = 40


def close(a, b, scale=1.0):
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    tol = RTOL * max(scale, float(np.max(np.abs(b))))
    assert a.shape == b.shape
    assert np.max(np.abs(a - b)) <= tol, (a, b)


def random_vnf(rng) -> tuple[VnfState, VnfRates]:
    x = VnfState(
        p=rng.normal(size=(1, 3)) * 20,
        R=exp(rng.normal(size=(1, 3)) * 0.5),
        s=15 + rng.normal(size=1),
        s_dot=rng.normal(size=1) * 0.5,
        w=rng.normal(size=(1, 3)) * 0.3,
        u_LI=rng.normal(size=1) * 0.1,
        theta=rng.normal(size=1) * 0.1,
    )
    r = VnfRates(
        w_dot=rng.normal(size=(1, 3)) * 0.3,
        s_ddot=rng.normal(size=1) * 0.3,
        u_LI_dot=rng.normal(size=1) * 0.1,
        theta_dot=rng.normal(size=1) * 0.1,
    )
    return x, r


def random_measurement(rng, x: VnfState, tick: int, j: int) -> UavStateMsg:
    R = exp(rng.normal(size=3) * 0.2) @ x.R[0]
    return decode(
        encode(
            UavStateMsg(
                j=j,
                tick=tick,
                t=0.0,
                p=x.p[0] + rng.normal(size=3),
                R=R,
                p_dot=R @ np.array([15.0, 0.0, 0.8]) + rng.normal(size=3),
                p_ddot=rng.normal(size=3) * 2,
                f_t=2.6,
                v_w=rng.normal(size=3),
                v_w_dot=rng.normal(size=3) * 0.1,
            )
        )
    )


@pytest.fixture(scope="module")
def paper():
    sc = load_scenario("paper")
    return sc, initial_state(sc, make_context(sc))


def both(sc, j, **changes) -> tuple[AgentParams, AgentParams]:
    numpy_p = replace(agent_params(sc, j, compiled=False), **changes)
    return numpy_p, replace(numpy_p, compiled=True)


def assert_same_step(numpy_out, compiled_out):
    (m0, c0, s0), (m1, c1, s1) = numpy_out, compiled_out
    for f in ("p", "R", "s", "s_dot", "w", "w_dot", "s_ddot", "u_LI", "theta"):
        close(getattr(m1, f), getattr(m0, f))
    close(c1.f_t_dot, c0.f_t_dot, scale=10.0)
    close(c1.omega_B, c0.omega_B)
    for f in ("p", "R", "s", "s_dot", "w", "u_LI", "theta"):
        close(getattr(s1.vnf, f), getattr(s0.vnf, f))
    if s0.s_ref is not None:
        close(s1.s_ref, s0.s_ref)


@pytest.mark.parametrize(
    "lag, predictor",
    [(0, False), (1, False), (1, True), (3, True), (3, False)],
    ids=["chain", "stale", "stale+predictor", "age3+predictor", "age3"],
)
def test_a_follower_tick_is_the_numpy_tick(paper, lag, predictor):
    sc, platoon = paper
    rng = np.random.default_rng(lag * 10 + predictor)
    numpy_p, compiled_p = both(sc, 5, lag=lag, predictor=predictor)
    state = initial_agent_state(numpy_p, platoon)
    for _ in range(SAMPLES):
        x, _ = random_vnf(rng)
        pred_x, pred_r = random_vnf(rng)
        pred_x = replace(pred_x, p=x.p + rng.normal(size=(1, 3)) + np.array([[8.0, 3.0, 0.0]]))
        k = 10
        s = replace(state, tick=k, vnf=x)
        pred = decode(encode(vnf_message(4, k - lag, sc.dt, pred_x, pred_r)))
        meas = random_measurement(rng, x, k, 5)
        assert_same_step(agent_step(s, meas, pred, numpy_p), agent_step(s, meas, pred, compiled_p))


@pytest.mark.parametrize("lag", [0, 1], ids=["chain-form jerk", "stale-pattern jerk"])
def test_the_head_tick_is_the_numpy_tick(paper, lag):
    sc, platoon = paper
    rng = np.random.default_rng(7 + lag)
    numpy_p, compiled_p = both(sc, 1, lag=lag)
    state = initial_agent_state(numpy_p, platoon)
    for _ in range(SAMPLES):
        x, _ = random_vnf(rng)
        s = replace(state, tick=5, vnf=x, s_ref=15 + rng.normal(size=1))
        cmd = decode(encode(LeaderCmdMsg(tick=5, t=0.05, u=rng.normal(size=3) * 0.3,
                                         u_dot=rng.normal(size=3))))  # fmt: skip
        meas = random_measurement(rng, x, 5, 1)
        assert_same_step(agent_step(s, meas, cmd, numpy_p), agent_step(s, meas, cmd, compiled_p))


def test_the_local_layer_is_the_numpy_one():
    rng = np.random.default_rng(11)
    gains, airframe = LocalGains(), Airframe()
    LG = kernel.local_gains(gains, airframe, ESTIMATED_AERO)
    for _ in range(SAMPLES):
        x, r = random_vnf(rng)
        p_dot, p_ddot = velocity_and_acceleration(x)
        p_dddot = rng.normal(size=(1, 3))
        m = random_measurement(rng, x, 0, 1)
        ok, u = kernel.local_layer(
            x.p[0], p_dot[0], p_ddot[0], p_dddot[0], x.R[0], x.w[0],
            m.p, m.R, m.p_dot, m.p_ddot, m.v_w, m.v_w_dot, LG,
        )  # fmt: skip
        meas = AirframeMeasurement(
            p=m.p[None], R=m.R[None], p_dot=m.p_dot[None], p_ddot=m.p_ddot[None],
            f_t=np.array([m.f_t]), v_w=m.v_w[None], v_w_dot=m.v_w_dot[None],
        )  # fmt: skip
        own = FrameKinematics(p=x.p, p_dot=p_dot, p_ddot=p_ddot, p_dddot=p_dddot)
        ref = local_control(own, x.R, x.w, meas, gains, airframe, ESTIMATED_AERO)
        assert ok
        close(u[0], ref.f_t_dot[0], scale=10.0)
        close(u[1:], ref.omega_B[0])


def test_an_ill_conditioned_G1_falls_back_to_the_svd_form(paper):
    """rank(G1) = 2: with the relative wind v = s e1 and the measured body force f = c e1,
    c = -k s^2 Ca_Z (k = rho A / 2, the estimates), the columns of G1 = [e1, J v^ - f^] are e1,
    0, a multiple of e1 and one of e2. The kernel says so (ok False), and the agent's command is
    then the numpy code's SVD form of (27)."""
    sc, platoon = paper
    numpy_p, compiled_p = both(sc, 3, lag=1)
    state = replace(initial_agent_state(numpy_p, platoon), tick=1)
    x = state.vnf
    s, af = 15.0, sc.airframe
    c = -0.5 * af.rho * af.wing_area * s * s * sc.estimated_aero.Ca_Z
    meas = decode(encode(UavStateMsg(
        j=3, tick=1, t=0.01, p=x.p[0] + 0.5, R=np.eye(3), p_dot=np.array([s, 0.0, 0.0]),
        p_ddot=np.array([c / af.mass, 0.0, af.g]),  # f = m R^T (p_ddot - g e3) = c e1
        f_t=2.6, v_w=np.zeros(3), v_w_dot=np.zeros(3),
    )))  # fmt: skip
    p_dot, p_ddot = velocity_and_acceleration(x)
    ok, _ = kernel.local_layer(
        x.p[0], p_dot[0], p_ddot[0], np.zeros(3), x.R[0], x.w[0],
        meas.p, meas.R, meas.p_dot, meas.p_ddot, meas.v_w, meas.v_w_dot, compiled_p.LG,
    )  # fmt: skip
    assert not ok
    pred = decode(encode(vnf_message(2, 0, sc.dt, replace(x, p=x.p + 8.0), _rates())))
    numpy_out = agent_step(state, meas, pred, numpy_p)
    compiled_out = agent_step(state, meas, pred, compiled_p)
    assert np.all(np.isfinite(compiled_out[1].omega_B))
    assert_same_step(numpy_out, compiled_out)


def _rates() -> VnfRates:
    return VnfRates(w_dot=np.zeros((1, 3)), s_ddot=np.zeros(1), u_LI_dot=np.zeros(1),
                    theta_dot=np.zeros(1))  # fmt: skip


@pytest.mark.parametrize("scale", [1e-3, 0.05, 0.5, 2.0], ids=str)
def test_the_euler_step_and_exp_are_the_numpy_ones(scale):
    """Both of exp's branches (its series below |phi|^2 = 0.01, sin and cos above)."""
    rng = np.random.default_rng(int(scale * 1000))
    for _ in range(SAMPLES):
        phi = rng.normal(size=3) * scale
        close(kernel.exp_so3(phi), exp(phi))
        x, r = random_vnf(rng)
        x = replace(x, w=x.w * scale * 10)
        ref = vnf_step(x, r, 0.1)
        out = kernel.step(
            x.p[0], x.R[0], float(x.s[0]), float(x.s_dot[0]), x.w[0], float(x.u_LI[0]),
            float(x.theta[0]), r.w_dot[0], float(r.s_ddot[0]), float(r.u_LI_dot[0]),
            float(r.theta_dot[0]), 0.1,
        )  # fmt: skip
        for got, f in zip(out, ("p", "R", "s", "s_dot", "w", "u_LI", "theta"), strict=True):
            close(got, getattr(ref, f)[0])


def test_the_packed_gains_are_the_scenarios():
    g = VnfGains(b_w=1.5, k_h=0.7, k2=3.0)
    VG = kernel.vnf_gains(g, 9.8)
    assert VG[0] == 1.5 and VG[4] == 0.7 and VG[8] == 3.0 and VG[9] == 9.8
    LG = kernel.local_gains(LocalGains(k_s=2.5), Airframe(mass=2.0), ESTIMATED_AERO)
    assert LG[6] == 2.5 and LG[7] == 2.0 and LG[15] == ESTIMATED_AERO.CA_X


def test_the_environment_chooses_the_kernel(monkeypatch, paper):
    sc, _ = paper
    monkeypatch.setenv(kernel.ENV, "numpy")
    assert not kernel.wanted() and not agent_params(sc, 2).compiled
    monkeypatch.setenv(kernel.ENV, "compiled")
    assert kernel.wanted() and agent_params(sc, 2).compiled
    monkeypatch.setenv(kernel.ENV, "fortran")
    with pytest.raises(ValueError, match="PLATOON_KERNEL must be"):
        kernel.wanted()


def test_a_rejoined_agent_needs_no_new_compilation(paper):
    """The warm-up compiles every argument type a run passes, the rejoin's too: a state built
    from a decoded (read-only) VnfMsg once made numba compile a new specialisation mid-run,
    which stalled the rejoining agent for seconds in a fresh clone."""
    sc, platoon = paper
    kernel_warm_up()
    entries = (kernel.follower_layer, kernel.head_layer, kernel.local_layer, kernel.step)
    before = [len(f.signatures) for f in entries]
    rng = np.random.default_rng(3)
    for j in (1, 4):
        params = agent_params(sc, j, compiled=True)
        x, r = random_vnf(rng)
        last = decode(encode(vnf_message(j, 9, sc.dt, x, r)))  # of the rejoin tick itself
        meas = random_measurement(rng, x, 9, j)
        state, how = rejoin_state(params, meas, last, 500)
        assert how.startswith("continued")
        if j == 1:
            pred = decode(encode(LeaderCmdMsg(tick=9, t=0.09, u=np.zeros(3), u_dot=np.zeros(3))))
        else:
            pred = decode(encode(vnf_message(j - 1, 9, sc.dt, replace(x, p=x.p + 8.0), r)))
        agent_step(state, meas, pred, params)
    assert [len(f.signatures) for f in entries] == before
