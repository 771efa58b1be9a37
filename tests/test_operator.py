"""The operator command: exact derivatives, C^2 edges, trace round trip, bad traces refused."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from platoon.model.operator import (
    ScriptedOperator,
    TraceOperator,
    command,
    load_trace,
    operator_from_config,
    save_trace,
    segment_profile,
    smoothstep,
)
from platoon.model.scenario import OperatorConfig, Segment, load_scenario

SEG_A = Segment(start=1.0, end=4.0, ramp=0.8, u=(0.5, -1.0, 2.0))
SEG_B = Segment(start=2.0, end=3.0, ramp=0.5, u=(-0.2, 0.3, 0.0))  # 2 ramp = length: no plateau
SCRIPT = ScriptedOperator(segments=(SEG_A, SEG_B))


def fd(op, t: float, h: float = 1e-5) -> np.ndarray:
    return (command(op, t + h)[0] - command(op, t - h)[0]) / (2.0 * h)


def assert_derivative(op, times, scale: float) -> None:
    for t in times:
        _, u_dot = command(op, t)
        np.testing.assert_allclose(u_dot, fd(op, t), rtol=1e-6, atol=1e-6 * scale, err_msg=f"{t}")


def test_smoothstep_values():
    assert smoothstep(0.0) == (0.0, 0.0)
    assert smoothstep(1.0) == (1.0, 0.0)
    assert smoothstep(0.5) == (0.5, 1.875)
    assert smoothstep(-1.0) == (0.0, 0.0) and smoothstep(2.0) == (1.0, 0.0)


def test_script_derivative_matches_finite_differences():
    rng = np.random.default_rng(0)
    times = np.concatenate([rng.uniform(0.0, 5.0, 200), [1.4, 2.25, 2.5, 3.6]])
    assert_derivative(SCRIPT, times, scale=5.0)


def test_script_values():
    u, u_dot = command(SCRIPT, 0.5)
    assert np.all(u == 0.0) and np.all(u_dot == 0.0)
    u, u_dot = command(SCRIPT, 1.9)  # plateau of A only
    np.testing.assert_array_equal(u, SEG_A.u)
    np.testing.assert_array_equal(u_dot, 0.0)
    u, _ = command(SCRIPT, 2.5)  # A's plateau plus B's peak (smoothstep(1) = 1)
    np.testing.assert_allclose(u, np.add(SEG_A.u, SEG_B.u), rtol=0, atol=1e-15)
    u, _ = command(SCRIPT, 1.0 + 0.4)  # half way up A's ramp
    np.testing.assert_allclose(u, 0.5 * np.array(SEG_A.u), rtol=1e-15)
    u, _ = command(SCRIPT, 4.0 - 0.4)  # half way down
    np.testing.assert_allclose(u, 0.5 * np.array(SEG_A.u), rtol=1e-15)
    u, u_dot = command(ScriptedOperator(segments=()), 3.0)
    assert u.shape == (3,) and u_dot.shape == (3,) and not u.any() and not u_dot.any()


@pytest.mark.parametrize("edge", [1.0, 1.8, 3.2, 4.0])
def test_script_is_c2_at_segment_edges(edge):
    """u, u_dot and u_ddot agree on both sides of every edge of a trapezoid."""
    op = ScriptedOperator(segments=(SEG_A,))
    d = 1e-7
    (u_l, du_l), (u_r, du_r) = command(op, edge - d), command(op, edge + d)
    np.testing.assert_allclose(u_l, u_r, atol=1e-9)
    np.testing.assert_allclose(du_l, du_r, atol=1e-9)
    # Second derivative from one-sided differences of the exact u_dot, left and right.
    h = 1e-6  # the one-sided difference is O(h): 30 h u / ramp^3 here; a C^1 edge would jump
    dd_l = (command(op, edge)[1] - command(op, edge - h)[1]) / h
    dd_r = (command(op, edge + h)[1] - command(op, edge)[1]) / h
    np.testing.assert_allclose(dd_l, dd_r, atol=1e-3)
    assert np.max(np.abs(dd_l)) < 1e-3  # u_ddot = 0 at every edge of the smoothstep


def test_profile_integral_is_u_times_length_minus_ramp():
    t = np.linspace(0.0, 5.0, 50001)
    p = np.array([segment_profile(SEG_A, ti)[0] for ti in t])
    area = np.sum((p[1:] + p[:-1]) * np.diff(t)) / 2.0
    assert area == pytest.approx(SEG_A.end - SEG_A.start - SEG_A.ramp, rel=1e-7)


def test_paper_script_yaw_integral_is_a_full_turn():
    op = operator_from_config(load_scenario("paper").operator)
    assert isinstance(op, ScriptedOperator)
    t = np.linspace(4.0, 17.0, 26001)
    u2 = np.array([command(op, ti)[0][1] for ti in t])
    assert np.sum((u2[1:] + u2[:-1]) * np.diff(t)) / 2.0 == pytest.approx(2 * math.pi, rel=1e-7)


# ---------------------------------------------------------------------------------------------
# Trace


def make_trace() -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(1)
    t = np.cumsum(rng.uniform(0.05, 0.2, 40)) + 0.1234567
    u = np.stack([np.sin(t), np.cos(2.0 * t), 0.1 * t], axis=1) + rng.normal(0.0, 1e-3, (40, 3))
    return t, u


def test_trace_round_trip_exact_at_knots(tmp_path):
    t, u = make_trace()
    path = tmp_path / "pilot.csv"
    save_trace(path, t, u)
    op = load_trace(path)
    np.testing.assert_array_equal(op.t, t)
    np.testing.assert_array_equal(op.u, u)
    for ti, ui in zip(t, u, strict=True):
        np.testing.assert_array_equal(command(op, ti)[0], ui)


def test_trace_derivative_matches_finite_differences():
    t, u = make_trace()
    op = TraceOperator(t=t, u=u)
    times = np.linspace(t[0] + 1e-3, t[-1] - 1e-3, 157)
    assert_derivative(op, times, scale=10.0)


def test_trace_holds_outside_and_is_clamped():
    t, u = make_trace()
    op = TraceOperator(t=t, u=u)
    for tq, ui in ((t[0] - 5.0, u[0]), (t[0], u[0]), (t[-1], u[-1]), (t[-1] + 5.0, u[-1])):
        v, v_dot = command(op, tq)
        np.testing.assert_array_equal(v, ui)
        np.testing.assert_array_equal(v_dot, 0.0)
    # Clamped: the spline's own derivative is zero at the ends, so u_dot is continuous there.
    np.testing.assert_allclose(command(op, t[0] + 1e-7)[1], 0.0, atol=1e-4)
    np.testing.assert_allclose(command(op, t[-1] - 1e-7)[1], 0.0, atol=1e-4)


def test_trace_from_config(tmp_path):
    t, u = make_trace()
    save_trace(tmp_path / "p.csv", t, u)
    op = operator_from_config(OperatorConfig(kind="trace", file=str(tmp_path / "p.csv")))
    assert isinstance(op, TraceOperator)
    np.testing.assert_array_equal(op.u, u)


def test_trace_two_rows_is_enough(tmp_path):
    path = tmp_path / "p.csv"
    path.write_text("t,u1,u2,u3\n0,0,0,0\n2,1,2,3\n")
    op = load_trace(path)
    np.testing.assert_allclose(command(op, 1.0)[0], [0.5, 1.0, 1.5])


BAD_TRACES = [
    ("t,u1,u2,u3\n0,0,0,0\n", 2, "at least 2 samples"),
    ("t,u1,u2,u3\n", 1, "at least 2 samples"),
    ("", 1, "empty file"),
    ("t,u1,u2\n0,0,0\n1,0,0\n", 1, "expected the header"),
    ("t,u1,u2,u3\n0,0,0,0\n1,0,0\n", 3, "expected 4 columns"),
    ("t,u1,u2,u3\n0,0,0,0\n1,0,0,0,0\n", 3, "expected 4 columns"),
    ("t,u1,u2,u3\n0,0,0,0\n1,0,nan,0\n", 3, "NaN"),
    ("t,u1,u2,u3\n0,0,0,0\n1,0,inf,0\n", 3, "NaN or infinite"),
    ("t,u1,u2,u3\n0,0,0,0\n1,0,x,0\n", 3, "not a number"),
    ("t,u1,u2,u3\n0,0,0,0\n2,0,0,0\n1,0,0,0\n", 4, "strictly increasing"),
    ("t,u1,u2,u3\n0,0,0,0\n0,0,0,0\n", 3, "strictly increasing"),
]


@pytest.mark.parametrize(("text", "line", "message"), BAD_TRACES)
def test_bad_trace_refused(tmp_path, text, line, message):
    path: Path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(ValueError) as info:
        load_trace(path)
    assert f"{path}:{line}:" in str(info.value)
    assert message in str(info.value)


@pytest.mark.parametrize(
    ("t", "u"),
    [
        (np.array([0.0]), np.zeros((1, 3))),
        (np.array([0.0, 1.0]), np.zeros((2, 2))),
        (np.array([1.0, 0.0]), np.zeros((2, 3))),
        (np.array([0.0, 1.0]), np.array([[0.0, 0.0, 0.0], [np.nan, 0.0, 0.0]])),
    ],
)
def test_save_trace_refuses_bad_arrays(tmp_path, t, u):
    with pytest.raises(ValueError, match="trace:"):
        save_trace(tmp_path / "x.csv", t, u)
    assert not (tmp_path / "x.csv").exists()


def test_command_refuses_non_finite_time():
    with pytest.raises(ValueError, match="finite"):
        command(SCRIPT, float("nan"))
