"""model/law.py, the compiled control law, against tests/reference_law.py (the paper's equations
in numpy, itself checked by test_vnf.py, test_forefront.py, test_local_control.py): every entry
point at random, distinct gains, states and inputs (hypothesis), near-singular (27) included;
finite-difference checks of the compiled derivatives; and a mutation check that a kernel reading
any gain of a layer in place of another is seen."""

from __future__ import annotations

import itertools
from dataclasses import replace

import numpy as np
import pytest
import reference_law as ref
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from platoon.agent.core import (
    agent_params,
    agent_step,
    initial_agent_state,
    kernel_warm_up,
    rejoin_state,
    vnf_message,
)
from platoon.common.wire import LeaderCmdMsg, UavStateMsg, decode, encode
from platoon.model import law
from platoon.model.airframe import ESTIMATED_AERO, TRUE_AERO, AeroCoefficients, Airframe, aero_force
from platoon.model.delay_compensation import fed_forward_rates
from platoon.model.dynamics import acceleration
from platoon.model.dynamics import step as airframe_step
from platoon.model.envelope import EnvelopeLimits, EnvelopeTally, tally_update
from platoon.model.faults import NO_FAULTS, faults_from_dict, load_faults
from platoon.model.gains import LocalGains, OperatorScale, VnfGains
from platoon.model.scenario import load_scenario
from platoon.model.so3 import exp
from platoon.model.states import (
    AirframeCommand,
    AirframeMeasurement,
    AirframeState,
    VnfRates,
    VnfState,
)
from platoon.model.tick import initial_state, make_context
from platoon.model.tick_stats import STATS, bounds, env_array, env_tally, stats_rows
from platoon.model.wind import WindModel, WindState, tick_noise, wind_output, wind_step
from platoon.tools import simulation

RTOL = 1e-10  # round-off of a few hundred operations, libm's and LAPACK's last bits
HYPOTHESIS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
VNF_FIELDS = law.VnfLaw._fields
LOCAL_FIELDS = law.LocalLaw._fields
_PAPER_LOCAL = law.local_law(LocalGains(), Airframe(), ESTIMATED_AERO)


# ---------------------------------------------------------------------------------------------
# Random gains, states and inputs


def random_vnf_law(rng) -> law.VnfLaw:
    """Distinct gains of the VNF layer (no two fields equal: a mix-up of two cannot hide)."""
    values = rng.permutation(np.linspace(0.3, 4.0, len(VNF_FIELDS))) + rng.uniform(0, 0.02)
    G = law.VnfLaw(*values)
    return G._replace(g=9.0 + rng.uniform(0, 1.5))


def random_local_law(rng) -> law.LocalLaw:
    """Distinct local gains, and the airframe and estimates each scaled by a distinct factor."""
    gains = rng.permutation(np.linspace(0.5, 6.0, 7)) + rng.uniform(0, 0.05)
    gains[4] *= 8.0  # k: the nu_a gain, large as in the paper (48)
    factors = 1.0 + rng.permutation(np.linspace(-0.3, 0.3, len(LOCAL_FIELDS) - 7))
    physics = np.array(_PAPER_LOCAL[7:]) * factors
    return law.LocalLaw(*gains, *physics)


def reference_gains(G: law.VnfLaw) -> tuple[VnfGains, float, OperatorScale]:
    d = G._asdict()
    scale = OperatorScale(eta1=d.pop("eta1"), eta2=d.pop("eta2"), eta3=d.pop("eta3"))
    g = d.pop("g")
    return VnfGains(**d), g, scale


def reference_local(L: law.LocalLaw) -> tuple[LocalGains, Airframe, AeroCoefficients]:
    d = L._asdict()
    airframe = Airframe(**{k: d.pop(k) for k in ("mass", "g", "rho", "wing_area")})
    aero = AeroCoefficients(**{k: d.pop(k) for k in ("C0_Z", "Ca_Z", "Cb_Y", "C0_X", "CA_X")})
    return LocalGains(**d), airframe, aero


def random_vnf(rng, n=1, scale=1.0) -> tuple[VnfState, VnfRates]:
    x = VnfState(
        p=rng.normal(size=(n, 3)) * 20,
        R=exp(rng.normal(size=(n, 3)) * 0.7),
        s=15 + rng.normal(size=n),
        s_dot=rng.normal(size=n) * 0.5,
        w=rng.normal(size=(n, 3)) * 0.3 * scale,
        u_LI=rng.normal(size=n) * 0.2,
        theta=rng.normal(size=n) * 0.2,
    )
    r = VnfRates(
        w_dot=rng.normal(size=(n, 3)) * 0.3,
        s_ddot=rng.normal(size=n) * 0.3,
        u_LI_dot=rng.normal(size=n) * 0.1,
        theta_dot=rng.normal(size=n) * 0.1,
    )
    return x, r


def near(rng, x: VnfState) -> VnfState:
    """A predecessor a few metres ahead of x."""
    return replace(x, p=x.p + np.array([[8.0, 3.0, -1.0]]) + rng.normal(size=(1, 3)))


def row(x: VnfState, i: int = 0) -> tuple:
    return (x.p[i], x.R[i], float(x.s[i]), float(x.s_dot[i]), x.w[i], float(x.u_LI[i]),
            float(x.theta[i]))  # fmt: skip


def random_measurement(rng, x: VnfState, singular: float | None, L: law.LocalLaw):
    """A UAV near VNF x. ``singular``: instead, the rank-2 G1 of relative wind v = s e1 and
    measured body force f = c e1 (c = -k s^2 Ca_Z with the estimates: the columns of G1 are e1,
    0, a multiple of e1 and one of e2), perturbed by ``singular``."""
    if singular is None:
        R = exp(rng.normal(size=3) * 0.2) @ x.R[0]
        p_dot = R @ np.array([15.0, 0.0, 0.8]) + rng.normal(size=3)
        return AirframeMeasurement(
            p=x.p + rng.normal(size=(1, 3)),
            R=R[None],
            p_dot=p_dot[None],
            p_ddot=rng.normal(size=(1, 3)) * 2,
            f_t=np.array([2.6]),
            v_w=rng.normal(size=(1, 3)),
            v_w_dot=rng.normal(size=(1, 3)) * 0.1,
        )
    s = 15.0
    c = -0.5 * L.rho * L.wing_area * s * s * L.Ca_Z
    d = singular * rng.normal(size=3)
    return AirframeMeasurement(
        p=x.p + 0.5,
        R=np.eye(3)[None],
        p_dot=np.array([[s, 0.0, 0.0]]) + d,
        p_ddot=np.array([[c / L.mass, 0.0, L.g]]) + d,
        f_t=np.array([2.6]),
        v_w=np.zeros((1, 3)),
        v_w_dot=np.zeros((1, 3)),
    )


# ---------------------------------------------------------------------------------------------
# Each entry point and its reference: (kernel value, reference value) pairs


def follower_case(
    rng, G_kernel: law.VnfLaw, G: law.VnfLaw, age: int, predictor: bool, stale_jerk: bool = True
):
    gains, g, _ = reference_gains(G)
    x, _ = random_vnf(rng)
    px, pr = random_vnf(rng)
    px = near(rng, x)
    l = np.array([rng.uniform(1.0, 5.0), rng.normal(), rng.normal()])
    out = law.follower_layer(*row(x), *row(px)[:5], pr.w_dot[0], float(pr.s_ddot[0]), age,
                             predictor, stale_jerk, 0.01, l, G_kernel)  # fmt: skip
    L1 = l[None]
    if age == 0:
        p_dot, p_ddot = ref.velocity_and_acceleration(px)
        a = ref.twist_rate(px.p, p_dot, p_ddot, x, L1, gains, g)
        c = ref.speed_rate(a, p_ddot, ref.jerk(px, pr.w_dot, np.zeros(1)), x, L1, gains)
        s_ddot = c + ref.chain_coefficient(px.R, x, L1) * pr.s_ddot
        rates = VnfRates(w_dot=a.w_dot, s_ddot=s_ddot, u_LI_dot=a.u_LI_dot, theta_dot=a.theta_dot)
        p_dddot = ref.jerk(x, a.w_dot, np.zeros(1)) + x.R[:, :, 0] * s_ddot[:, None]
    else:
        held = VnfRates(w_dot=pr.w_dot, s_ddot=pr.s_ddot, u_LI_dot=np.zeros(1),
                        theta_dot=np.zeros(1))  # fmt: skip
        for _ in range(age if predictor else 0):
            px = ref.step(px, held, 0.01)
        if predictor:  # the jerk fed forward: the message's, or none (compensation "state")
            held = fed_forward_rates(held, age, "rates" if stale_jerk else "state")
        rates, _ = ref.follower_update(ref.kinematics(px, held), x, L1, gains, g)
        p_dddot = ref.jerk(x, rates.w_dot, rates.s_ddot)
    return out, expected(x, rates, p_dddot)


def expected(x: VnfState, rates: VnfRates, p_dddot: np.ndarray, s_ref_dot: float = 0.0):
    """The layer output (model/law.py, OUT_SIZE) the reference computes."""
    p_dot, p_ddot = ref.velocity_and_acceleration(x)
    rows = (rates.w_dot[0], rates.s_ddot, rates.u_LI_dot, rates.theta_dot, p_dot[0], p_ddot[0])
    return np.concatenate((*rows, p_dddot[0], [s_ref_dot]))


def head_case(rng, G_kernel: law.VnfLaw, G: law.VnfLaw, chain_form: bool):
    gains, g, scale = reference_gains(G)
    x, _ = random_vnf(rng)
    s_ref = 15 + rng.normal()
    u, u_dot = rng.normal(size=3) * 0.3, rng.normal(size=3)
    out = law.head_layer(*row(x), s_ref, u, u_dot, chain_form, G_kernel)
    rates, s_ref_dot = ref.leader_update(x, np.array([s_ref]), u, u_dot, scale, gains, g)
    if chain_form:
        p_dddot = ref.jerk(x, rates.w_dot, np.zeros(1)) + x.R[:, :, 0] * rates.s_ddot[:, None]
    else:
        p_dddot = ref.jerk(x, rates.w_dot, rates.s_ddot)
    return out, expected(x, rates, p_dddot, float(s_ref_dot[0]))


def safe_case(rng, G_kernel: law.VnfLaw, G: law.VnfLaw):
    gains, g, _ = reference_gains(G)
    x, _ = random_vnf(rng)
    out = law.safe_layer(*row(x)[1:], G_kernel)
    rates = ref.safe_flight_update(x, gains, g)
    return out, expected(x, rates, ref.jerk(x, rates.w_dot, rates.s_ddot))


def local_case(rng, L_kernel: law.LocalLaw, L: law.LocalLaw, singular: float | None):
    gains, airframe, aero = reference_local(L)
    x, r = random_vnf(rng)
    p_dot, p_ddot = ref.velocity_and_acceleration(x)
    p_dddot = rng.normal(size=(1, 3))
    m = random_measurement(rng, x, singular, L)
    u = law.local_layer(x.p[0], p_dot[0], p_ddot[0], p_dddot[0], x.R[0], x.w[0], m.p[0], m.R[0],
                        m.p_dot[0], m.p_ddot[0], m.v_w[0], m.v_w_dot[0], L_kernel)  # fmt: skip
    own = ref.FrameKinematics(p=x.p, p_dot=p_dot, p_ddot=p_ddot, p_dddot=p_dddot)
    cmd = ref.local_control(own, x.R, x.w, m, gains, airframe, aero)
    return u, np.concatenate((cmd.f_t_dot, cmd.omega_B[0]))


def step_case(rng, scale: float):
    x, r = random_vnf(rng, scale=scale * 10)
    phi = rng.normal(size=3) * scale
    moved = law.step(*row(x), r.w_dot[0], float(r.s_ddot[0]), float(r.u_LI_dot[0]),
                     float(r.theta_dot[0]), 0.1)  # fmt: skip
    want = ref.step(x, r, 0.1)
    got = np.concatenate([np.ravel(v) for v in (*moved, law.exp_so3(phi))])
    return got, np.concatenate([np.ravel(v) for v in (*row(want), exp(phi))])


def assert_agrees(got, want, rtol=RTOL):
    got, want = np.asarray(got, dtype=float), np.asarray(want, dtype=float)
    assert got.shape == want.shape
    if got.size == 0:
        return
    err = error((got, want))
    assert err <= rtol, (err, got, want)


def error(pair) -> float:
    got, want = pair
    return float(np.abs(got - want).max() / max(1.0, float(np.abs(want).max())))


# ---------------------------------------------------------------------------------------------
# Every entry point at random gains, states and inputs


@HYPOTHESIS
@given(
    seed=st.integers(0, 2**32 - 1),
    age=st.integers(0, 4),
    predictor=st.booleans(),
    stale_jerk=st.booleans(),
)
def test_the_follower_layer_is_the_reference(seed, age, predictor, stale_jerk):
    rng = np.random.default_rng(seed)
    G = random_vnf_law(rng)
    assert_agrees(*follower_case(rng, G, G, age, predictor, stale_jerk))


@HYPOTHESIS
@given(seed=st.integers(0, 2**32 - 1), chain_form=st.booleans())
def test_the_head_layer_is_the_reference(seed, chain_form):
    rng = np.random.default_rng(seed)
    G = random_vnf_law(rng)
    assert_agrees(*head_case(rng, G, G, chain_form))


@HYPOTHESIS
@given(seed=st.integers(0, 2**32 - 1))
def test_the_safe_layer_is_the_reference(seed):
    rng = np.random.default_rng(seed)
    G = random_vnf_law(rng)
    assert_agrees(*safe_case(rng, G, G))


@HYPOTHESIS
@given(
    seed=st.integers(0, 2**32 - 1),
    singular=st.sampled_from([None, None, 0.0, 1e-12, 1e-9, 1e-3, 1e-2]),
)
def test_the_local_layer_is_the_reference(seed, singular):
    """Near-singular (27) included: G1 of rank 2 exactly, and perturbed so that its smallest
    singular value is below the cutoff (1e-12), just above it (1e-9) or about 1e-2 .. 1e-1
    (1e-3, 1e-2), where the closed form of rank 3 hands over to the SVD form. (Between, near
    1e-6, (27) is ill-posed: the reference's own result moves by O(1) when G1 moves by 1e-22.)"""
    rng = np.random.default_rng(seed)
    L = random_local_law(rng)
    got, want = local_case(rng, L, L, singular)
    assert np.all(np.isfinite(got))
    # at a near-singular G1 both compute the same (27), but its conditioning amplifies round-off
    assert_agrees(got, want, RTOL if singular is None else 1e-6)


@HYPOTHESIS
@given(seed=st.integers(0, 2**32 - 1), scale=st.sampled_from([1e-3, 0.05, 0.5, 2.0]))
def test_the_euler_step_and_exp_are_the_reference(seed, scale):
    """Both branches of exp (the series below |phi|^2 = 0.01, sin and cos above)."""
    assert_agrees(*step_case(np.random.default_rng(seed), scale))


@HYPOTHESIS
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 6), stale=st.booleans())
def test_the_string_loops_are_their_rows(seed, n, stale):
    """chain_layers, stale_layers (ages, predictor, safe rows), local_layers, steps and
    formation_errors: row i is the one-UAV entry point on row i's inputs."""
    rng = np.random.default_rng(seed)
    G, L = random_vnf_law(rng), random_local_law(rng)
    x, r = random_vnf(rng, n)
    X = [np.ascontiguousarray(a) for a in row_arrays(x)]
    offsets = np.column_stack(
        (rng.uniform(1, 5, n - 1), rng.normal(size=n - 1), rng.normal(size=n - 1))
    )
    s_ref, u, u_dot = 15.0, rng.normal(size=3), rng.normal(size=3)
    if stale:
        q, qr = random_vnf(rng, max(n - 1, 1))
        ages = rng.integers(1, 4, size=n - 1)
        safe = rng.random(n - 1) < 0.3
        Q = row_arrays(q)[:5]
        layer = law.stale_layers(*X, s_ref, u, u_dot, *(a[: n - 1] for a in Q),
                                 qr.w_dot[: n - 1], qr.s_ddot[: n - 1], ages, safe, True, True,
                                 0.01, offsets, G)  # fmt: skip
        want = [law.head_layer(*row(x), s_ref, u, u_dot, False, G)]
        for i in range(1, n):
            if safe[i - 1]:
                want.append(law.safe_layer(*row(x, i)[1:], G))
            else:
                want.append(law.follower_layer(*row(x, i), *row(q, i - 1)[:5], qr.w_dot[i - 1],
                                               float(qr.s_ddot[i - 1]), int(ages[i - 1]), True,
                                               True, 0.01, offsets[i - 1], G))  # fmt: skip
    else:
        layer = law.chain_layers(*X, s_ref, u, u_dot, offsets, G)
        want = [law.head_layer(*row(x), s_ref, u, u_dot, n > 1, G)]
        for i in range(1, n):
            prev = want[-1]
            want.append(law.follower_layer(*row(x, i), *row(x, i - 1)[:5], prev[0:3], prev[3],
                                           0, False, True, 0.0, offsets[i - 1], G))  # fmt: skip
    np.testing.assert_array_equal(layer, np.array(want))
    m = random_measurement(rng, x, None, L)
    meas = [np.ascontiguousarray(np.broadcast_to(a, (n, *a.shape[1:])))
            for a in (m.p, m.R, m.p_dot, m.p_ddot, m.v_w, m.v_w_dot)]  # fmt: skip
    u_B = law.local_layers(X[0], X[1], X[4], layer, *meas, L)
    for i in range(n):
        one = law.local_layer(X[0][i], layer[i, 6:9], layer[i, 9:12], layer[i, 12:15], X[1][i],
                              X[4][i], *(a[i] for a in meas), L)  # fmt: skip
        np.testing.assert_array_equal(u_B[i], one)
    moved = law.steps(*X, layer, 0.01, 2)
    for i in range(n):
        once = law.step(*row(x, i), layer[i, 0:3], layer[i, 3], layer[i, 4], layer[i, 5], 0.01)
        twice = law.step(*once, layer[i, 0:3], layer[i, 3], layer[i, 4], layer[i, 5], 0.01)
        for got, w in zip(moved, twice, strict=True):
            np.testing.assert_array_equal(got[i], w)
    h = law.formation_errors(X[0], X[1], offsets)
    assert_agrees(h, ref.formation_error(x.p[:-1], x.take(slice(1, None)), offsets))


def row_arrays(x: VnfState) -> list[np.ndarray]:
    return [getattr(x, f) for f in VnfState.__slots__]


# ---------------------------------------------------------------------------------------------
# Finite differences on the compiled code


DELTA = 1e-5


def flow(x: VnfState, r: VnfRates, d: float) -> VnfState:
    """A curve through x with the given first derivatives (rotation on the manifold)."""
    v = np.zeros((len(x.s), 3))
    v[:, 0] = x.s
    return VnfState(
        p=x.p + d * (x.R @ v[..., None])[..., 0],
        R=x.R @ exp(d * x.w),
        s=x.s + d * x.s_dot,
        s_dot=x.s_dot + d * r.s_ddot,
        w=x.w + d * r.w_dot,
        u_LI=x.u_LI + d * r.u_LI_dot,
        theta=x.theta + d * r.theta_dot,
    )


def central(f):
    return (np.asarray(f(DELTA)) - np.asarray(f(-DELTA))) / (2 * DELTA)


@pytest.mark.parametrize("seed", range(5))
def test_compiled_velocity_acceleration_jerk_match_finite_differences(seed):
    rng = np.random.default_rng(seed)
    x, r = random_vnf(rng)

    def kin(d):
        y = flow(x, r, d)
        return law.velocity_and_acceleration(y.R[0], y.s[0], y.s_dot[0], y.w[0])

    p_dot, p_ddot = kin(0.0)
    assert_agrees(p_dot, central(lambda d: flow(x, r, d).p[0]), 1e-7)
    assert_agrees(p_ddot, central(lambda d: kin(d)[0]), 1e-7)
    j = law.jerk(x.R[0], x.s[0], x.s_dot[0], x.w[0], r.w_dot[0], r.s_ddot[0])
    assert_agrees(j, central(lambda d: kin(d)[1]), 1e-7)


@pytest.mark.parametrize("seed", range(5))
def test_compiled_twist_and_speed_laws_match_finite_differences(seed):
    """Along the joint curve of a predecessor (constant jerk) and a follower moving with its own
    compiled rates: q_dot, y_dot and s_ref_dot of stage A are the derivatives of q, y and s_ref,
    and stage B's s_ddot is (18) with s_ref_ddot the derivative of s_ref_dot, at random gains."""
    rng = np.random.default_rng(100 + seed)
    G = random_vnf_law(rng)
    x, _ = random_vnf(rng)
    px, pr = random_vnf(rng)
    px = near(rng, x)
    l = np.array([rng.uniform(1.0, 5.0), rng.normal(), rng.normal()])
    pp_dot, pp_ddot = ref.velocity_and_acceleration(px)
    pp_dddot = ref.jerk(px, pr.w_dot, pr.s_ddot)
    out = law.follower_layer(*row(x), *row(px)[:5], pr.w_dot[0], float(pr.s_ddot[0]), 1, False,
                             True, 0.01, l, G)  # fmt: skip
    rates = VnfRates(w_dot=out[None, 0:3], s_ddot=out[3:4], u_LI_dot=out[4:5],
                     theta_dot=out[5:6])  # fmt: skip

    def stage_a(d):
        p = px.p[0] + d * pp_dot[0] + d * d / 2 * pp_ddot[0] + d**3 / 6 * pp_dddot[0]
        v = pp_dot[0] + d * pp_ddot[0] + d * d / 2 * pp_dddot[0]
        a = pp_ddot[0] + d * pp_dddot[0]
        y = flow(x, rates, d)
        return law.twist_rate(p, v, a, *row(y)[:2], y.s[0], y.w[0], y.u_LI[0], y.theta[0], l, G)

    w_dot, u_LI_dot, theta_dot, q, q_dot, _, y, y_dot, s_ref, s_ref_dot, _ = stage_a(0.0)
    assert_agrees(w_dot, out[0:3], 1e-12)
    assert_agrees(q_dot, central(lambda d: stage_a(d)[3]), 1e-7)
    assert_agrees(y_dot, central(lambda d: stage_a(d)[6]), 1e-7)
    assert_agrees(s_ref_dot, central(lambda d: stage_a(d)[8]), 1e-7)
    s_ref_ddot = central(lambda d: stage_a(d)[9])
    s, s_dot = x.s[0], x.s_dot[0]
    law_18 = (
        s_ref_ddot
        - (G.k1 + G.k2) * (s_dot - s_ref_dot)
        - (G.k1 * G.k2 + G.gamma2) * (s - s_ref)
        + G.gamma1 * (y_dot[0] + G.k2 * y[0])
    )  # (18), erratum E2
    assert_agrees(out[3], law_18, 1e-6)


# ---------------------------------------------------------------------------------------------
# A swapped gain is seen


def vnf_comparisons(G_kernel: law.VnfLaw, G: law.VnfLaw, seed: int) -> float:
    rng = np.random.default_rng(seed)
    cases = [follower_case(rng, G_kernel, G, age, pred) for age, pred in ((0, False), (2, True))]
    cases += [head_case(rng, G_kernel, G, form) for form in (False, True)]
    cases.append(safe_case(rng, G_kernel, G))
    return max(error(c) for c in cases)


def local_comparisons(L_kernel: law.LocalLaw, L: law.LocalLaw, seed: int) -> float:
    return error(local_case(np.random.default_rng(seed), L_kernel, L, None))


def swapped(record, a: str, b: str):
    return record._replace(**{a: getattr(record, b), b: getattr(record, a)})


@pytest.mark.parametrize(
    "make, comparisons",
    [(random_vnf_law, vnf_comparisons), (random_local_law, local_comparisons)],
    ids=["VnfLaw", "LocalLaw"],
)
def test_every_swap_of_two_gains_is_seen(make, comparisons):
    """The kernel gets the gains record with two fields' values exchanged (as if it read one in
    place of the other), the reference the true one: for every pair of fields of each layer,
    some comparison of the suite above fails. VnfLaw: all 78 pairs. LocalLaw: 119 of its 120;
    rho and wing_area enter the law only as their product (the dynamic pressure's rho A / 2), so
    exchanging them is no error, and the test asserts that it changes nothing."""
    rng = np.random.default_rng(5)
    records = [make(rng) for _ in range(2)]
    assert all(comparisons(r, r, seed) <= RTOL for seed, r in enumerate(records))
    fields = records[0]._fields
    pairs = list(itertools.combinations(fields, 2))
    missed = [
        (a, b)
        for a, b in pairs
        if not any(comparisons(swapped(r, a, b), r, seed) > 1e-6 for seed, r in enumerate(records))
    ]
    equivalent = [("rho", "wing_area")] if "rho" in fields else []
    assert missed == equivalent, f"{len(pairs) - len(missed)} of {len(pairs)} swaps seen"
    for a, b in equivalent:
        assert all(comparisons(swapped(r, a, b), r, seed) <= RTOL for seed, r in enumerate(records))


# ---------------------------------------------------------------------------------------------
# The agents' use of it


def test_the_records_carry_the_scenarios_values():
    G = law.vnf_law(VnfGains(b_w=1.5, k_h=0.7), 9.8, OperatorScale(eta2=0.4))
    assert (G.b_w, G.k_h, G.g, G.eta2, G.k1) == (1.5, 0.7, 9.8, 0.4, VnfGains().k1)
    L = law.local_law(LocalGains(k_s=2.5), Airframe(mass=2.0), ESTIMATED_AERO)
    assert (L.k_s, L.mass, L.CA_X, L.k_r) == (2.5, 2.0, ESTIMATED_AERO.CA_X, LocalGains().k_r)


def random_state_msg(rng, x: VnfState, tick: int, j: int) -> UavStateMsg:
    m = random_measurement(rng, x, None, _PAPER_LOCAL)
    msg = UavStateMsg(j=j, tick=tick, t=0.0, p=m.p[0], R=m.R[0], p_dot=m.p_dot[0],
                      p_ddot=m.p_ddot[0], f_t=2.6, v_w=m.v_w[0], v_w_dot=m.v_w_dot[0])  # fmt: skip
    return decode(encode(msg))


def test_a_rejoined_agent_needs_no_new_compilation():
    """The warm-up compiles every argument type a run passes, the rejoin's too: a state built
    from a decoded (read-only) VnfMsg is another specialisation, which compiled mid-run would
    stall the rejoining agent for seconds in a fresh clone."""
    if law.jit_disabled():
        pytest.skip("the law runs uncompiled")
    sc = load_scenario("paper")
    kernel_warm_up()
    entries = (law.follower_layer, law.head_layer, law.local_layer, law.step)
    before = [len(f.signatures) for f in entries]
    rng = np.random.default_rng(3)
    platoon = initial_state(sc, make_context(sc))
    for j in (1, 4):
        params = agent_params(sc, j)
        initial_agent_state(params, platoon)
        x, r = random_vnf(rng)
        last = decode(encode(vnf_message(j, 9, sc.dt, x, r)))  # of the rejoin tick itself
        meas = random_state_msg(rng, x, 9, j)
        state, how = rejoin_state(params, meas, last, 500)
        assert how.startswith("continued")
        if j == 1:
            pred = decode(encode(LeaderCmdMsg(tick=9, t=0.09, u=np.zeros(3), u_dot=np.zeros(3))))
        else:
            pred = decode(encode(vnf_message(j - 1, 9, sc.dt, replace(x, p=x.p + 8.0), r)))
        agent_step(state, meas, pred, params)
    assert [len(f.signatures) for f in entries] == before


# ---------------------------------------------------------------------------------------------
# The in-process simulation's compiled chunks (model/chunk.py) against its per-tick path

DISTINCT_GAINS = [  # no two equal, none the paper's: a mix-up of two cannot hide
    "vnf_gains.b_w=2.7", "vnf_gains.k_w=1.3", "vnf_gains.b_theta=0.8", "vnf_gains.k_theta=1.15",
    "vnf_gains.k_h=0.55", "vnf_gains.gamma1=0.12", "vnf_gains.k1=9.0", "vnf_gains.gamma2=1.4",
    "vnf_gains.k2=0.9", "local_gains.b_a=4.3", "local_gains.k_a=3.6", "local_gains.eps=1.2",
    "local_gains.gamma=15.0", "local_gains.k=45.0", "local_gains.k_r=1.7", "local_gains.k_s=0.7",
    "operator.scale.eta1=1.1", "operator.scale.eta2=0.95", "operator.scale.eta3=1.05",
]  # fmt: skip
PT = 'information.pattern="previous-tick"'
FAULTS_FOR_CHUNKS = """seed = 4
[[link]]
links = "vnf/*"
delay_ticks = 1
jitter_ticks = 2
loss = 0.3
[receiver]
policy = "{policy}"
staleness_ticks = 3
"""


def _same_run(a, b) -> None:
    """Every statistic, recorded field, envelope tally, final state and fault counter of two
    runs agree (1e-9, round-off of the summation orders)."""
    parts = {"stats": (a.stats, b.stats), "recording": (a.recording, b.recording)}
    parts |= {
        f"final.{p}": (getattr(a.final, p), getattr(b.final, p)) for p in ("vnf", "uav", "wind")
    }
    for part, (x, y) in parts.items():
        for name in x.__slots__:
            np.testing.assert_allclose(getattr(y, name), getattr(x, name), rtol=0, atol=1e-9,
                                       err_msg=f"{part}.{name}")  # fmt: skip
    assert b.envelope == a.envelope
    assert b.final.tick == a.final.tick
    assert b.final.counters == a.final.counters
    assert [m.tick for m in b.final.history] == [m.tick for m in a.final.history]
    assert b.final.vnf_links.latest == a.final.vnf_links.latest


@pytest.mark.parametrize(
    "overrides, policy",
    [
        (["n_uavs=5"], None),
        (
            [
                "n_uavs=4",
                PT,
                "information.predictor=true",
                "information.link_delay_ticks=1",
                "wind.turbulence_sigma=0.8",
                "wind.constant=[1.0, -2.0, 0.3]",
            ],
            None,
        ),
        (["n_uavs=4", PT, "information.predictor=true", 'information.compensation="state"'], None),
        (["n_uavs=5", PT], "hold"),
        (["n_uavs=4", PT], "propagate"),
    ],  # fmt: skip
    ids=[
        "chain",
        "predictor-delay-turbulence",
        "predictor-state",
        "faults-hold",
        "faults-propagate",
    ],  # fmt: skip
)
def test_the_compiled_chunks_are_the_per_tick_path(overrides, policy, tmp_path, monkeypatch):
    """tools.simulation.run on model/chunk.py (compiled chunks of ticks) against model/tick.step
    tick by tick, at distinct gains: array by array to 1e-9, with the recorded rows every 3rd
    tick, chunks of 64 ticks (the schedule of the faulty links crosses them), safe flight
    (staleness 3 ticks under 30 % loss with jitter) and turbulence."""

    sc = load_scenario("paper", [*DISTINCT_GAINS, "duration=1.5", "output.record_every=3",
                                 *overrides])  # fmt: skip
    faults = NO_FAULTS
    if policy is not None:
        (tmp_path / "f.toml").write_text(FAULTS_FOR_CHUNKS.format(policy=policy))
        faults = load_faults(tmp_path / "f.toml")
    slow = simulation.run(sc, faults=faults, fast=False)
    ctx = make_context(sc, faults)
    assert simulation.fast_path_applies(ctx)
    monkeypatch.setattr(simulation, "FAST_CHUNK_TICKS", 64)
    quick = simulation.run(sc, faults=faults)
    _same_run(slow, quick)
    if policy is not None:
        c = quick.final.counters
        assert c.safe_flight_ticks > 0 and c.refused and c.max_age_ticks > 3


def test_the_per_tick_path_takes_what_the_chunks_do_not():
    """Saturated commands and faults on the state or command links are the per-tick path's."""

    sc = load_scenario("paper", ["n_uavs=3"])
    assert simulation.fast_path_applies(make_context(sc))
    saturated = load_scenario("paper", ["n_uavs=3", "limits.thrust=true"])
    assert not simulation.fast_path_applies(make_context(saturated))
    lossy_cmd = faults_from_dict({"link": [{"links": "uav/2/cmd", "loss": 0.1}]})
    assert not simulation.fast_path_applies(make_context(sc, lossy_cmd))


@HYPOTHESIS
@given(seed=st.integers(0, 2**32 - 1), turbulent=st.booleans())
def test_the_compiled_wind_and_physics_are_their_formulas(seed, turbulent):
    """model/wind.py's filters and model/dynamics.py's (19)-(20), compiled, against their numpy
    formulas: v_w = C x + constant, v_w_dot = C (A x + B n), x' = Ad x + Bd n; p_B_ddot =
    (R_B (f_t e1 + f_v(v)) + m g e3) / m with model/airframe.py's aero_force; the Euler step."""

    rng = np.random.default_rng(seed)
    n = 4
    model = WindModel(constant=tuple(rng.normal(size=3)), sigma=1.3 if turbulent else 0.0,
                      length=150.0 + 100 * rng.uniform(), seed=seed % 1000)  # fmt: skip
    x, noise = rng.normal(size=(n, 5)), rng.normal(size=(n, 3))
    v_w, v_w_dot = wind_output(model, x, noise)
    assert_agrees(v_w, x @ model.C.T + model.v_const)
    assert_agrees(v_w_dot, (x @ model.A.T + noise @ model.B.T) @ model.C.T)
    if turbulent:
        nxt = wind_step(model, WindState(x=x, tick=7))
        assert_agrees(nxt.x, x @ model.Ad.T + tick_noise(model, n, 7) @ model.Bd.T)
    af = Airframe(mass=1.5 + rng.uniform(), wing_area=0.2 + 0.1 * rng.uniform())
    R = exp(rng.normal(scale=0.4, size=(n, 3)))
    state = AirframeState(p=rng.normal(size=(n, 3)), R=R,
                          p_dot=np.array([15.0, 0.0, 0.0]) + rng.normal(size=(n, 3)),
                          f_t=2.0 + rng.uniform(size=n))  # fmt: skip
    v = np.einsum("nij,ni->nj", R, state.p_dot - v_w)
    f = aero_force(v, TRUE_AERO, af)
    f[:, 0] += state.f_t
    a = acceleration(state, v_w, af, TRUE_AERO)
    assert_agrees(a, np.einsum("nij,nj->ni", R, f) / af.mass + np.array([0.0, 0.0, af.g]))
    cmd = AirframeCommand(f_t_dot=rng.normal(size=n), omega_B=rng.normal(size=(n, 3)))
    nxt_uav = airframe_step(state, cmd, v_w, 0.01, af, TRUE_AERO)
    assert_agrees(nxt_uav.p, state.p + 0.01 * state.p_dot)
    assert_agrees(nxt_uav.p_dot, state.p_dot + 0.01 * a)
    assert_agrees(nxt_uav.f_t, state.f_t + 0.01 * cmd.f_t_dot)
    assert_agrees(nxt_uav.R, R @ exp(0.01 * cmd.omega_B))


@HYPOTHESIS
@given(seed=st.integers(0, 2**32 - 1), n=st.sampled_from([1, 2, 5, 9, 25, 130, 300]),
       blown=st.booleans())  # fmt: skip
def test_the_compiled_tick_statistics_are_their_numpy_forms(seed, n, blown):
    """model/tick_stats.py (the statistics rows and the envelope tally the simulation computes
    in its compiled loop) against their numpy forms: the TickStats reductions over the UAVs and
    model/envelope.py's tally_update, on ticks with violations of every check, ties of the
    worst value, and (``blown``) NaN and inf entries as a diverging run has: the same bits
    (the distributed recorder computes them in numpy, tools/recorder.py)."""

    rng = np.random.default_rng(seed)
    m, limits = 7, EnvelopeLimits()
    h, e = rng.normal(size=(m, n - 1, 3)), rng.normal(size=(m, n, 3))
    v_air = np.array([14.0, 0.0, 0.0]) + rng.normal(scale=5.0, size=(m, n, 3))
    f_t, omega = rng.normal(3.0, 8.0, size=(m, n)), rng.normal(scale=1.5, size=(m, n, 3))
    f_t[2, :] = f_t[2, 0]  # equal worst values: the first one is the worst
    if blown:
        v_air[rng.integers(m), rng.integers(n)] = np.nan
        f_t[rng.integers(m), rng.integers(n)] = np.inf
        h[..., 0][rng.random(h.shape[:2]) < 0.2] = np.nan
    with np.errstate(invalid="ignore"):
        h_sq, e_sq = (np.einsum("kni,kni->kn", a, a) for a in (h, e))
        air_sq, w_sq = (np.einsum("kni,kni->kn", a, a) for a in (v_air, omega))
        want = {"h_max": np.sqrt(h_sq.max(1)) if n > 1 else np.zeros(m),
                "h_ms": h_sq.mean(1) if n > 1 else np.zeros(m),
                "e_max": np.sqrt(e_sq.max(1)), "e_ms": e_sq.mean(1),
                "v_side_max": np.abs(v_air[..., 1]).max(1), "thrust_min": f_t.min(1),
                "thrust_max": f_t.max(1),
                "alpha_max": np.arcsin(np.minimum(1.0, np.sqrt(
                    (v_air[..., 2] ** 2 / air_sq).max(1)))),
                "body_rate_max": np.sqrt(w_sq.max(1))}  # fmt: skip
        start = EnvelopeTally(from_tick=4)
        tally = tally_update(tally_update(start, 0, v_air[:3], f_t[:3], omega[:3], limits), 3,
                             v_air[3:], f_t[3:], omega[3:], limits)  # fmt: skip
    rows, env = np.empty((m, len(STATS))), env_array(start)
    stats_rows(0, h[:3], e[:3], v_air[:3], f_t[:3], omega[:3], 4, bounds(limits), env, rows[:3])
    stats_rows(3, h[3:], e[3:], v_air[3:], f_t[3:], omega[3:], 4, bounds(limits), env, rows[3:])
    for c, name in enumerate(STATS):  # the same bits (the distributed recorder's numpy)
        np.testing.assert_array_equal(rows[:, c], want[name], err_msg=name)
    got = env_tally(env, 4)
    assert any(t.count for t in got.run)
    for a, b in zip(got.run + got.after, tally.run + tally.after, strict=True):
        assert (a.count, a.first_tick, a.first_uav, a.worst_tick, a.worst_uav) == (
            b.count, b.first_tick, b.first_uav, b.worst_tick, b.worst_uav)  # fmt: skip
        values = [a.first_value, a.worst_value, a.worst_excess]
        np.testing.assert_array_equal(values, [b.first_value, b.worst_value, b.worst_excess])
