"""The live operator station (issue 6): the stick filter's exact derivative and bounds, the key
and pad mappings, the assists in closed loop with the forefront law, the station role on an
in-memory bus with a fake world and agent 1 (its recorded trace replays to the same leader
trajectory in tools.simulation.run), and the keyboard station driven under tmux against the real
roles over real Zenoh."""

from __future__ import annotations

import importlib.util
import json
import math
import os
import re
import shutil
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from platoon.agent.core import vnf_message
from platoon.common import keys, wire
from platoon.common.bus import InMemoryHub
from platoon.common.roles import world_tick_key
from platoon.common.router import free_port
from platoon.common.zenoh_bus import ZenohBus
from platoon.leader.__main__ import build_parser, operator_arg, trace_overrides
from platoon.leader.assists import (
    ASSIST_NAMES,
    GROUND_FLOOR,
    LEVEL,
    NO_ASSISTS,
    SPEED_FLOOR,
    Assists,
    GroundFloor,
    Level,
    SpeedFloor,
    assist_changes,
    assists_from_dict,
    gamma_rate,
    leader_view,
    load_assists,
    pitch_for,
    shape,
    with_overrides,
)
from platoon.leader.gamepad import (
    GamepadInput,
    GamepadMap,
    GamepadUnavailable,
    axes_targets,
    deadzone,
    open_gamepad,
)
from platoon.leader.keyboard import (
    DOWN,
    FASTER,
    LEFT,
    QUIT,
    RIGHT,
    SLOWER,
    UP,
    KeyboardInput,
    KeyMap,
    KeyState,
    key_targets,
    parse_keys,
    press,
)
from platoon.leader.keyboard import LEVEL as LEVEL_KEY
from platoon.leader.main import KEYBOARD, LeaderConfig, commands_due
from platoon.leader.main import main as leader_main
from platoon.leader.station import (
    LinkHealth,
    LiveState,
    StationParams,
    Status,
    format_status,
    live_step,
    platoon_errors,
    real_time_factor,
    reported_assists,
    station_tick,
    world_pace,
)
from platoon.leader.stick import StickFilter, StickState, stick_bounds, stick_rest, stick_step
from platoon.model.forefront import leader_update
from platoon.model.gains import OperatorScale, VnfGains
from platoon.model.operator import ScriptedOperator, command, load_trace
from platoon.model.scenario import load_scenario
from platoon.model.so3 import exp
from platoon.model.states import VnfState
from platoon.model.tick import initial_state, make_context
from platoon.model.vnf import step as vnf_step
from platoon.tools.simulation import run as simulate
from test_monitor import Proc
from waiting import wait_until

ROOT = Path(__file__).resolve().parents[1]
G = 9.81
GAINS = VnfGains()
SCALE = OperatorScale()
RUN = "station"


# ---------------------------------------------------------------------------------------------
# The stick filter


def random_state(rng) -> StickState:
    return StickState(u=rng.normal(size=3), u_dot=rng.normal(size=3))


def test_stick_step_is_exact_for_any_step():
    """The closed form is the filter's flow: 64 steps of dt/64 equal one step of dt (an Euler or
    any approximate discretisation fails this by orders of magnitude)."""
    rng = np.random.default_rng(1)
    filt = StickFilter(omega=5.0)
    for _ in range(20):
        x, r, dt = random_state(rng), rng.normal(size=3), rng.uniform(0.001, 0.5)
        one = stick_step(x, r, dt, filt)
        many = x
        for _ in range(64):
            many = stick_step(many, r, dt / 64, filt)
        np.testing.assert_allclose(many.u, one.u, rtol=0, atol=1e-12)
        np.testing.assert_allclose(many.u_dot, one.u_dot, rtol=0, atol=1e-12)
    x = random_state(rng)
    same = stick_step(x, np.zeros(3), 0.0, filt)
    np.testing.assert_array_equal(same.u, x.u)
    np.testing.assert_array_equal(same.u_dot, x.u_dot)


def test_stick_filter_solves_its_ode_and_u_dot_is_the_derivative_of_u():
    """Central differences along the flow: du/dt = u_dot and
    d(u_dot)/dt = omega^2 (r - u) - 2 omega u_dot."""
    rng = np.random.default_rng(2)
    filt = StickFilter(omega=4.0)
    h = 1e-5
    for _ in range(20):
        x, r = random_state(rng), rng.normal(size=3)
        fwd = stick_step(x, r, h, filt)
        # the flow backwards in time is the same closed form with -h
        a = filt.omega
        e0, c = x.u - r, x.u_dot + a * x.u - a * r
        back_u = r + (e0 - c * h) * math.exp(a * h)
        back_u_dot = (x.u_dot + a * h * c) * math.exp(a * h)
        np.testing.assert_allclose((fwd.u - back_u) / (2 * h), x.u_dot, rtol=0, atol=1e-8)
        u_ddot = a * a * (r - x.u) - 2 * a * x.u_dot
        np.testing.assert_allclose((fwd.u_dot - back_u_dot) / (2 * h), u_ddot, rtol=0, atol=1e-7)


def key_session_targets(n: int, dt: float, rng) -> np.ndarray:
    """Targets of a random key session: every axis jumps between -A, 0 and +A at random."""
    full = KeyMap().full
    out = np.zeros((n, 3))
    level = np.zeros(3)
    for k in range(n):
        flip = rng.random(3) < 2 * dt  # about two key events per second and axis
        level = np.where(flip, rng.integers(-1, 2, size=3), level)
        out[k] = level * full
    return out


def test_stick_output_is_smooth_bounded_and_consistent_under_key_steps():
    """From rest under step targets |r| <= A: |u| <= A, |u_dot| <= 2 omega A (continuous: its
    change per tick is at most 4 omega^2 A dt), and the published u_dot integrates to u: the
    trapezoid rule of u_dot over a tick equals the change of u within max|u_ddot| dt^2 / 4."""
    rng = np.random.default_rng(3)
    dt, n = 0.01, 3000
    filt = StickFilter()
    targets = key_session_targets(n, dt, rng)
    A = KeyMap().full
    v_max, a_max = stick_bounds(1.0, filt)
    x = stick_rest()
    us, vs = [x.u], [x.u_dot]
    for k in range(n):
        x = stick_step(x, targets[k], dt, filt)
        us.append(x.u)
        vs.append(x.u_dot)
    u, v = np.array(us), np.array(vs)
    assert np.all(np.abs(u) <= A * (1 + 1e-12))
    assert np.all(np.abs(v) <= v_max * A)
    assert np.all(np.abs(np.diff(v, axis=0)) <= a_max * A * dt)
    trapezoid = 0.5 * (v[1:] + v[:-1])
    assert np.all(np.abs(np.diff(u, axis=0) / dt - trapezoid) <= a_max * A * dt / 4)
    # the session did move the stick: the bounds are not vacuous
    assert np.all(np.abs(v).max(axis=0) > 0.3 * v_max * A)


# ---------------------------------------------------------------------------------------------
# Keys and the pad


def test_parse_keys_maps_arrows_wasd_and_commands():
    text = "\x1b[A\x1b[B\x1b[C\x1b[D\x1bOA\x1bODwasdWASD+=-_ qQ\x03x\x1b[15~Z"
    got, rest = parse_keys(text)
    assert rest == ""
    arrows = [UP, DOWN, RIGHT, LEFT, UP, LEFT]  # CSI and SS3 sequences
    wasd = [UP, LEFT, DOWN, RIGHT] * 2  # either case
    commands = [FASTER, FASTER, SLOWER, SLOWER, LEVEL_KEY, QUIT, QUIT, QUIT]
    assert got == arrows + wasd + commands
    # an escape sequence split across two reads is completed by the next one
    got, rest = parse_keys("a\x1b[")
    assert got == [LEFT] and rest == "\x1b["
    got, rest = parse_keys(rest + "D")
    assert got == [LEFT] and rest == ""


def test_key_targets_signs_and_spring_back():
    km = KeyMap(hold_s=0.5)
    st = KeyState()
    np.testing.assert_array_equal(key_targets(st, 0.0, km), 0.0)
    st = press(st, LEFT, 1.0)  # u2 > 0 turns left
    np.testing.assert_array_equal(key_targets(st, 1.2, km), [0.0, km.yaw_rate, 0.0])
    st = press(st, RIGHT, 1.3)  # the opposite key replaces it at once
    np.testing.assert_array_equal(key_targets(st, 1.3, km), [0.0, -km.yaw_rate, 0.0])
    st = press(st, UP, 1.4)  # nose up: u3 < 0
    st = press(st, FASTER, 1.4)
    np.testing.assert_array_equal(
        key_targets(st, 1.5, km), [km.accel, -km.yaw_rate, -km.pitch_rate]
    )
    # 0.5 s after the last press an axis centres; the others still held
    np.testing.assert_array_equal(key_targets(st, 1.85, km), [km.accel, 0.0, -km.pitch_rate])
    np.testing.assert_array_equal(key_targets(st, 1.95, km), 0.0)
    st = press(press(st, DOWN, 2.0), SLOWER, 2.0)
    np.testing.assert_array_equal(key_targets(st, 2.1, km), [-km.accel, 0.0, km.pitch_rate])
    st = press(st, LEVEL_KEY, 2.2)  # space: everything centred at once
    np.testing.assert_array_equal(key_targets(st, 2.2, km), 0.0)
    assert not st.quit and press(st, QUIT, 2.3).quit


class FakeTerminal:
    def __init__(self) -> None:
        self.pending = ""
        self.lines: list[str] = []

    def read(self) -> str:
        out, self.pending = self.pending, ""
        return out

    def status(self, line: str) -> None:
        self.lines.append(line)


def test_keyboard_input_reads_keys_from_its_terminal():
    term, clock = FakeTerminal(), [10.0]
    kb = KeyboardInput(term, KeyMap(hold_s=0.5), clock=lambda: clock[0])
    np.testing.assert_array_equal(kb.poll(0, 0.0)[0], 0.0)
    term.pending = "\x1b[D\x1b"  # left, and half an escape sequence
    target, quit_ = kb.poll(1, 0.01)
    assert target[1] > 0 and not quit_
    term.pending = "[A"
    target, _ = kb.poll(2, 0.02)
    assert target[2] < 0 and target[1] > 0
    clock[0] = 10.6
    np.testing.assert_array_equal(kb.poll(3, 0.03)[0], 0.0)
    term.pending = "q"
    assert kb.poll(4, 0.04)[1]
    kb.show("status")
    assert term.lines == ["status"]


def test_gamepad_axes_to_targets():
    gm = GamepadMap(deadzone=0.1)
    assert deadzone(0.05, 0.1) == 0.0 and deadzone(1.0, 0.1) == 1.0 and deadzone(-1.0, 0.1) == -1
    assert abs(deadzone(0.1 + 1e-9, 0.1)) < 1e-8  # continuous at the edge of the dead zone
    centred, quit_ = axes_targets([0.05, -0.02, 0.0, 0.08], [False] * 8, gm)
    assert np.all(centred == 0.0) and not np.signbit(centred).any() and not quit_
    # left stick left and forward, right stick forward: turn left, nose down, accelerate
    t, _ = axes_targets([-1.0, -1.0, 0.0, -1.0], [False] * 8, gm)
    np.testing.assert_allclose(t, [gm.accel, gm.yaw_rate, gm.pitch_rate])
    level = [i == gm.level_button for i in range(8)]
    assert np.all(axes_targets([-1.0, -1.0, 0.0, -1.0], level, gm)[0] == 0.0)
    quit_buttons = [i == gm.quit_button for i in range(8)]
    assert axes_targets([0.0, 0.0], quit_buttons, gm)[1]  # missing axes read as centred


class FakePad:
    def __init__(self) -> None:
        self.axes, self.buttons = [0.0] * 4, [False] * 8

    def read(self):
        return self.axes, self.buttons


def test_gamepad_input_with_the_terminal_keys():
    pad, term = FakePad(), FakeTerminal()
    gp = GamepadInput(pad, GamepadMap(), term=term)
    pad.axes = [1.0, 0.0, 0.0, 0.0]  # full right
    target, quit_ = gp.poll(0, 0.0)
    assert target[1] == -GamepadMap().yaw_rate and not quit_
    term.pending = " "  # space levels
    assert np.all(gp.poll(1, 0.01)[0] == 0.0)
    term.pending = "q"
    assert gp.poll(2, 0.02)[1]


def test_gamepad_without_pygame_or_joystick_says_so():
    if importlib.util.find_spec("pygame") is None:
        with pytest.raises(GamepadUnavailable, match="pip install"):
            open_gamepad()
        return
    with pytest.raises(GamepadUnavailable, match="no joystick"):
        open_gamepad(index=99)


# ---------------------------------------------------------------------------------------------
# The assists in closed loop with the forefront law


def level_leader(altitude: float = 100.0, speed: float = 15.0) -> tuple[VnfState, np.ndarray]:
    x = VnfState(
        p=np.array([[0.0, 0.0, -altitude]]),
        R=np.eye(3)[None],
        s=np.array([speed]),
        s_dot=np.zeros(1),
        w=np.zeros((1, 3)),
        u_LI=np.zeros(1),
        theta=np.zeros(1),
    )
    return x, np.array([speed])


def fly(target_of, assists: Assists, duration: float, altitude: float = 100.0, dt: float = 0.01):
    """The station (leader/station.live_step) flying the leader VNF (leader_update + vnf.step)
    in the same lockstep as the distributed roles: the command of tick k is the stick moved from
    k-1 under the target shaped with the leader's state of tick k-1. Returns rows of
    (t, altitude, speed, gamma, u1, u2, u3) per tick and the set of assists that acted."""
    x, s_ref = level_leader(altitude)
    params = StationParams(dt=dt, scale=SCALE, assists=assists)
    stick, rows, acted = stick_rest(), [], set()
    for k in range(int(round(duration / dt)) + 1):
        if k > 0:
            view = leader_view(k - 1, x.p[0], x.R[0], x.s[0])
            stick, _, active = live_step(stick, target_of((k - 1) * dt), view, params)
            acted |= set(active)
        rates, s_ref_dot = leader_update(x, s_ref, stick.u, stick.u_dot, SCALE, GAINS, G)
        rows.append((k * dt, -x.p[0, 2], x.s[0], math.asin(-x.R[0, 2, 0]), *stick.u))
        x, s_ref = vnf_step(x, rates, dt), s_ref + dt * s_ref_dot
    return np.array(rows), acted


def test_ground_floor_stops_a_commanded_dive_above_the_floor():
    """Nose-down held for 40 s from 100 m: without the assist the leader dives through the
    floor (and on, into the ground); with it the dive is stopped and the leader flies level just
    above the floor."""
    floor = 60.0
    dive = lambda t: np.array([0.0, 0.0, KeyMap().pitch_rate])  # noqa: E731
    free, acted = fly(dive, NO_ASSISTS, 40.0)
    assert free[:, 1].min() < 0.0 and not acted  # the test can fail: the dive is real
    on = Assists(ground_floor=GroundFloor(floor=floor), level=Level(enabled=False))
    rows, acted = fly(dive, on, 40.0)
    assert acted == {GROUND_FLOOR}
    assert rows[:, 1].min() >= floor - 0.01
    assert rows[-1, 1] < floor + 1.0  # it did dive, down to the floor
    assert abs(math.degrees(rows[-1, 3])) < 0.5  # and levels off there
    # a steeper dive (full assist pitch rate) from higher up is stopped too
    steep, _ = fly(lambda t: np.array([0.0, 0.0, 0.5]), on, 40.0, altitude=200.0)
    assert math.degrees(steep[:, 3].min()) < -80.0
    assert steep[:, 1].min() >= floor - 0.1


def test_releasing_the_stick_levels_the_flight_path():
    """Nose up for 2 s, then the stick released: with the level assist the flight path returns
    to level (and the assist says so); without it the climb angle is held."""
    climb = lambda t: np.array([0.0, 0.0, -KeyMap().pitch_rate if t < 2.0 else 0.0])  # noqa: E731
    free, _ = fly(climb, NO_ASSISTS, 20.0)
    assert math.degrees(free[-1, 3]) > 10.0  # the test can fail
    rows, acted = fly(climb, Assists(), 20.0)
    assert LEVEL in acted
    after = rows[rows[:, 0] >= 2.5]
    assert math.degrees(after[0, 3]) > 10.0  # it had climbed
    assert abs(math.degrees(rows[-1, 3])) < 0.1
    # monotone return: no overshoot through level of more than 0.5 deg
    assert math.degrees(after[:, 3].min()) > -0.5
    # and in a turn: yaw held, pitch released, the flight path still levels
    turn = lambda t: np.array([0.0, KeyMap().yaw_rate, -0.15 if t < 2.0 else 0.0])  # noqa: E731
    rows, _ = fly(turn, Assists(), 20.0)
    assert abs(math.degrees(rows[-1, 3])) < 0.5


def test_speed_floor_holds():
    """Full deceleration held: without the assist the speed falls through the minimum; with it
    the speed settles on the minimum and never goes below it."""
    slow = lambda t: np.array([-KeyMap().accel, 0.0, 0.0])  # noqa: E731
    free, _ = fly(slow, NO_ASSISTS, 8.0)
    assert free[:, 2].min() < 8.0
    rows, acted = fly(slow, Assists(speed_floor=SpeedFloor(min_speed=10.0)), 30.0)
    assert SPEED_FLOOR in acted
    assert rows[:, 2].min() >= 10.0 - 1e-3
    assert abs(rows[-1, 2] - 10.0) < 0.05


def test_shaping_only_acts_when_it_must():
    x, _ = level_leader()
    view = leader_view(0, x.p[0], x.R[0], x.s[0])
    target = np.array([0.5, 0.2, -0.1])
    u, active = shape(target, view, Assists(), SCALE)  # climbing, fast, high: nothing to do
    np.testing.assert_array_equal(u, target)
    assert active == ()
    assert shape(target, None, Assists(), SCALE) == (pytest.approx(target), ())
    # the pitch the assists solve for gives the wanted flight-path rate
    rng = np.random.default_rng(5)
    for _ in range(20):
        R = exp(rng.normal(size=3) * 0.5)
        v = leader_view(0, np.zeros(3), R, 15.0)
        u2, gd = rng.normal() * 0.3, rng.normal() * 0.3
        u3 = pitch_for(v, u2, gd, SCALE)
        if u3 is not None:
            assert gamma_rate(v, np.array([0.0, u2, u3]), SCALE) == pytest.approx(gd, abs=1e-12)
    assert assist_changes((LEVEL,), (GROUND_FLOOR,)) == [(GROUND_FLOOR, True), (LEVEL, False)]
    # reported from the first tick an assist acts until hold_ticks after the last
    last = {SPEED_FLOOR: 100, LEVEL: 140}
    assert reported_assists(last, 150, 50) == (LEVEL, SPEED_FLOOR)
    assert reported_assists(last, 151, 50) == (LEVEL,)
    assert reported_assists(last, 191, 50) == ()


def test_assist_settings_file_and_command_line():
    shipped = load_assists(ROOT / "leader" / "assists.toml")
    assert shipped == Assists()  # the file documents the defaults, and stays in step
    a = assists_from_dict({"ground_floor": {"floor": 50}, "level": {"enabled": False}})
    assert a.ground_floor.floor == 50.0 and not a.level.enabled and a.speed_floor.enabled
    with pytest.raises(ValueError, match="ground_floor.flor: unknown key"):
        assists_from_dict({"ground_floor": {"flor": 50}})
    with pytest.raises(ValueError, match="k_alt: must be > 0"):
        assists_from_dict({"ground_floor": {"k_alt": 0}})
    with pytest.raises(ValueError, match="expected true or false"):
        assists_from_dict({"level": {"enabled": 1}})
    b = with_overrides(Assists(), floor=12.0, min_speed=8.0, disabled=(LEVEL,))
    assert (b.ground_floor.floor, b.speed_floor.min_speed) == (12.0, 8.0)
    assert b.enabled == (GROUND_FLOOR, SPEED_FLOOR)
    assert NO_ASSISTS.enabled == () and Assists().enabled == ASSIST_NAMES
    args = build_parser().parse_args(
        ["--scenario", "paper", "--run", "r", "--connect", "tcp/x:1", "--operator", "trace:a.csv"]
    )
    assert args.operator == ("trace", "a.csv")
    assert operator_arg("keyboard") == ("keyboard", None)
    with pytest.raises(Exception, match="trace:FILE"):
        operator_arg("joystick")


def test_station_tick_counts_skipped_ticks_and_holds_an_assist():
    """The first tick answers with the stick at rest; over a gap of ticks the stick moves the
    whole gap at once and the gap is counted; an assist that acted is reported for hold_ticks
    after it last did, then not."""
    params = StationParams(dt=0.01, scale=SCALE, hold_s=0.05)
    assert params.hold_ticks == 5
    slow = leader_view(0, np.array([0.0, 0.0, -100.0]), np.eye(3), 5.0)  # below min_speed
    fast = leader_view(0, np.array([0.0, 0.0, -100.0]), np.eye(3), 15.0)
    target = np.array([0.0, 0.2, 0.0])
    st = station_tick(LiveState(view=slow), 3, target, params)
    assert (st.last_k, st.skipped, st.active) == (3, 0, ())
    np.testing.assert_array_equal(st.stick.u, np.zeros(3))
    st = station_tick(st, 6, target, params)  # ticks 4 and 5 never came
    assert st.skipped == 2 and st.active == (SPEED_FLOOR,)
    shaped, _ = shape(target, slow, params.assists, SCALE)
    want = stick_step(stick_rest(), shaped, 3 * params.dt, params.filt)
    np.testing.assert_array_equal(st.stick.u, want.u)
    np.testing.assert_array_equal(st.stick.u_dot, want.u_dot)
    st = station_tick(replace(st, view=fast), 11, target, params)  # fast: the floor is idle
    assert st.active == (SPEED_FLOOR,)  # held: it acted at tick 6
    st = station_tick(st, 12, target, params)
    assert st.active == () and st.last_acted == {SPEED_FLOOR: 6}
    assert real_time_factor([(0.0, 0)], 0.01) is None
    assert real_time_factor([(1.0, 0), (3.0, 100)], 0.01) == pytest.approx(0.5)


def test_scripted_commands_go_out_a_block_at_a_time_ahead_of_the_world():
    sc = load_scenario("paper", ["n_uavs=2", "duration=1.0"])
    last = sc.n_ticks
    cfg = LeaderConfig(scenario=sc, run=RUN, lookahead=10, block=4)
    assert list(commands_due(-1, 0, cfg)) == list(range(0, 11))  # the whole lookahead
    assert list(commands_due(10, 1, cfg)) == []  # 9 ahead: less than a block is due
    assert list(commands_due(10, 4, cfg)) == list(range(11, 15))  # a block of 4
    assert list(commands_due(10, 30, cfg)) == list(range(30, 41))  # the world ahead: from its tick
    assert list(commands_due(last - 1, last - 5, cfg)) == [last]  # up to the last tick only
    assert list(commands_due(last, last, cfg)) == []


def test_status_line_and_platoon_errors():
    st = Status(
        tick=1234,
        t=12.34,
        view=leader_view(0, np.array([0.0, 0.0, -101.25]), np.eye(3), 15.04),
        h_max=0.0123,
        e_max=None,
        rtf=0.998,
        link=LinkHealth(vnf1_age=1, agents_alive=5, n_agents=5, world_alive=True),
        active=(GROUND_FLOOR,),
        enabled=ASSIST_NAMES,
        u=np.array([0.0, 0.3, -0.15]),
    )
    line = format_status(st)
    parts = ["t   12.34 s", "V 15.0 m/s", "alt 101.2 m", "|h| 0.012", "|e| - m", "1.00x"]
    parts += ["link ok 5/5 agents", "ASSIST ground-floor", "u +0.00 +0.30 -0.15"]
    for part in parts:
        assert part in line, (part, line)
    bad = LinkHealth(vnf1_age=40, agents_alive=4, n_agents=5, world_alive=True, refused=2)
    assert bad.text() == "BAD 4/5 agents, vnf/1 40 ticks old, 2 refused"
    # |h| and |e| from messages of the same tick only
    l = np.array([[3.0, 0.0, 0.0]])

    def vnf(j, tick, p):
        zero = dict(s_dot=0.0, w=np.zeros(3), w_dot=np.zeros(3), s_ddot=0.0, u_LI=0.0, theta=0.0)
        return wire.VnfMsg(j=j, tick=tick, t=0.0, p=np.array(p, float), R=np.eye(3), s=15.0, **zero)

    class S:
        def __init__(self, tick, p):
            self.tick, self.p = tick, np.array(p, float)

    h, e = platoon_errors(
        {1: vnf(1, 5, [3.5, 0, 0]), 2: vnf(2, 5, [0, 0, 0])},
        {1: S(5, [3.5, 0, 0.2]), 2: S(4, [9, 9, 9])},
        l,
    )
    assert h == pytest.approx(0.5) and e == pytest.approx(0.2)
    assert platoon_errors({1: vnf(1, 5, [0, 0, 0]), 2: vnf(2, 6, [0, 0, 0])}, {}, l) == (None, None)


def test_the_status_line_shows_the_worlds_pace_not_the_stations():
    """The status line's real-time factor and lag are the world's (its ``pace`` events), not
    the rate at which the station answers ticks: a station that answers 100 ticks in a wall
    second would say 1.00x; the world says it flew 0.84x and is 1.5 s behind."""
    from platoon.leader.main import _StatusLine  # noqa: PLC0415 (the shell under test)

    def pace(tick, rtf, lag, source="world"):
        detail = json.dumps({"rtf": rtf, "tick": tick, "lag_s": lag})
        return wire.EventMsg(tick=tick, t=tick * 0.01, source=source, kind="pace", detail=detail)

    # the pure part: newest world report wins; others, older or malformed ones leave it
    p = world_pace(pace(100, 0.84, 1.5), None)
    assert (p.tick, p.rtf, p.lag_s) == (100, 0.84, 1.5)
    assert world_pace(pace(50, 2.0, 0.0), p) is p
    assert world_pace(pace(200, 2.0, 0.0, source="agent/1"), p) is p
    bad = wire.EventMsg(tick=300, t=3.0, source="world", kind="pace", detail="{not json")
    assert world_pace(bad, p) is p
    at_max = world_pace(pace(300, 3.2, None), p)
    assert (at_max.rtf, at_max.lag_s) == (3.2, None)
    # the shell: the line on the device, from a world's event on the bus
    hub = InMemoryHub()
    sc = station_scenario(2.0)
    source = ScriptedKeys({}, KeyMap())
    config = LeaderConfig(scenario=sc, run=RUN, operator=KEYBOARD, status_period_s=0.0)
    with hub.bus("leader") as bus, hub.bus("world") as world:
        line = _StatusLine(bus, config, source)
        params = StationParams(dt=sc.dt, scale=sc.operator.scale)
        state = LiveState()
        for k in range(101):  # the station answers 100 ticks at once: its own rate is high
            state = station_tick(state, k, np.zeros(3), params)
        line.show(state, 0)
        assert "-x" in source.lines[-1], source.lines[-1]  # no report yet: not known
        world.publisher(keys.events(RUN)).put(wire.encode(pace(100, 0.84, 1.5)))
        line.show(state, 0)
    assert "0.84x lag 1.50 s" in source.lines[-1], source.lines[-1]


# ---------------------------------------------------------------------------------------------
# The station role on an in-memory bus: fake world and agent 1, recording, replay


class ScriptedKeys:
    """Key presses at given ticks (a scripted session), as the station's input source; the
    spring-back clock is the simulation time."""

    name = "scripted-keys"

    def __init__(self, presses: dict[int, list[str]], keymap: KeyMap) -> None:
        self.presses, self.keymap, self.state = presses, keymap, KeyState()
        self.lines: list[str] = []

    def poll(self, tick: int, t: float):
        for key in self.presses.get(tick, []):
            self.state = press(self.state, key, t)
        return key_targets(self.state, t, self.keymap), self.state.quit

    def show(self, line: str) -> None:
        self.lines.append(line)


def session_presses(dt: float) -> dict[int, list[str]]:
    """15 s of flying: a left turn, a dive onto the floor, a climb released (level), a
    deceleration onto the speed floor, a right turn, accelerate, and quiet flight at the end.
    Each key is held from start to end [s]: pressed every 0.05 s (a terminal's auto-repeat)."""
    holds = [(LEFT, 0.5, 3.0), (DOWN, 3.0, 7.0), (UP, 7.5, 8.5), (SLOWER, 8.0, 11.0)]
    holds += [(RIGHT, 9.0, 10.5), (FASTER, 11.5, 12.0)]
    presses: dict[int, list[str]] = {}
    for key, start, end in holds:
        for k in np.arange(round(start / dt), round(end / dt), max(1, round(0.05 / dt))):
            presses.setdefault(int(k), []).append(key)
    return presses


SESSION_ASSISTS = Assists(
    ground_floor=GroundFloor(floor=92.0), speed_floor=SpeedFloor(min_speed=13.5)
)


def station_scenario(duration: float, *extra: str):
    return load_scenario(
        "paper", ["n_uavs=3", f"duration={duration}", "operator.segments=[]", *extra]
    )


def leader_start(sc) -> tuple[VnfState, np.ndarray]:
    """The scenario's initial leader VNF and s_ref."""
    st0 = initial_state(sc, make_context(sc))
    return st0.vnf.take(slice(0, 1)), st0.s_ref


def leader_tick(sc, x: VnfState, s_ref: np.ndarray, u: np.ndarray, u_dot: np.ndarray):
    """One tick of agent 1's VNF layer (leader_update + vnf.step) on the command (u, u_dot):
    the rates of tick k, and the VNF and s_ref of tick k + 1."""
    rates, s_ref_dot = leader_update(
        x, s_ref, u, u_dot, sc.operator.scale, sc.vnf_gains, sc.airframe.g
    )
    return rates, vnf_step(x, rates, sc.dt), s_ref + sc.dt * s_ref_dot


def run_station_with_fake_agent(sc, presses, assists, record: Path):
    """The station role (leader.main.main, keyboard kind, scripted keys) against a fake world
    (TickMsg k) and a fake agent 1 (the forefront law on the LeaderCmdMsg of tick k, then its
    VnfMsg of tick k), in lockstep as the real roles. Returns the commands, the leader VNF state
    of every tick, the events and the station's result."""
    hub = InMemoryHub()
    source = ScriptedKeys(presses, KeyMap())
    config = LeaderConfig(
        scenario=sc, run=RUN, operator=KEYBOARD, record=record, assists=assists, status_period_s=0.0
    )
    out: dict = {}
    stop = threading.Event()

    def station() -> None:
        with hub.bus("leader") as bus:
            out["result"] = leader_main(config, bus, stop=stop, source=source)

    me = hub.bus("world+agent1")
    cmds = me.subscribe(keys.leader_cmd(RUN))
    events = me.subscribe(keys.events(RUN))
    alive = me.subscribe_alive(keys.alive(RUN, "leader"))
    me.liveliness_token(keys.alive(RUN, "world"))
    for j in range(1, sc.n_uavs + 1):
        me.liveliness_token(keys.alive(RUN, keys.agent_role(j)))
    tick_pub = me.publisher(world_tick_key(RUN))
    vnf_pub = me.publisher(keys.vnf(RUN, 1))
    thread = threading.Thread(target=station, daemon=True)
    thread.start()
    try:
        assert alive.recv(timeout=10.0) is not None, "the station did not come up"
        x, s_ref = leader_start(sc)
        states, got = [], []
        for k in range(sc.n_ticks + 1):
            tick_pub.put(wire.encode(wire.TickMsg(tick=k, t=k * sc.dt)))
            sample = cmds.recv(timeout=10.0)
            assert sample is not None, f"no command for tick {k}"
            cmd = wire.decode(sample.payload, wire.LeaderCmdMsg)
            assert cmd.tick == k
            got.append(cmd)
            states.append(x)
            rates, nxt, s_ref = leader_tick(sc, x, s_ref, cmd.u, cmd.u_dot)
            vnf_pub.put(wire.encode(vnf_message(1, k, sc.dt, x, rates)))  # as agent 1 does
            x = nxt
        thread.join(10.0)
        assert not thread.is_alive(), "the station did not finish after the last tick"
    finally:
        stop.set()
        thread.join(5.0)
        me.close()
    evs = [wire.decode(s.payload, wire.EventMsg) for s in events.drain()]
    return got, states, evs, out["result"], source


@pytest.mark.slow  # a whole flight through the station and its replay (about 3 s)
def test_the_station_flies_the_leader_records_and_the_trace_replays_in_the_simulation(tmp_path):
    """A scripted key session through the station role, with every assist acting: the command
    stream is the filter's (u_dot its exact derivative), assist activations are events, the
    recorded trace is what was published, and tools.simulation.run of the trace (loaded with
    platoon sim's --set overrides) flies the leader VNF along the same trajectory.

    Tolerance. The station records u and its derivative u_dot at every tick (the trace's
    du1..du3 columns), and the trace operator returns exactly the recorded pair at a recorded
    sample (a cubic Hermite interpolant between samples), so the replay is the flown trajectory
    to float tolerance (1e-9); a trace one tick late fails it by orders of magnitude."""
    dt = 0.01
    sc = station_scenario(15.0)
    record = tmp_path / "session.csv"
    presses = session_presses(dt)
    cmds, states, events, result, source = run_station_with_fake_agent(
        sc, presses, SESSION_ASSISTS, record
    )
    assert result.completed and result.commands == sc.n_ticks + 1
    # the stream: u_user starts at rest, moves smoothly, u_dot bounded and consistent with u
    u = np.array([c.u for c in cmds])
    u_dot = np.array([c.u_dot for c in cmds])
    assert np.all(u[0] == 0.0) and np.all(u_dot[0] == 0.0)
    assert np.abs(u[:, 1]).max() > 0.25 and np.abs(u[:, 2]).max() > 0.1
    filt = StickFilter()
    v_max, a_max = stick_bounds(float(np.max(SESSION_ASSISTS.limits.max_pitch_rate)), filt)
    assert np.all(np.abs(np.diff(u_dot, axis=0)) <= a_max * 2.0 * dt)
    trapezoid = 0.5 * (u_dot[1:] + u_dot[:-1])
    assert np.all(np.abs(np.diff(u, axis=0) / dt - trapezoid) <= a_max * 2.0 * dt / 4)
    # every assist acted, and each activation was published as an event
    kinds = [(e.source, e.kind) for e in events]
    assert ("leader", "assist") in kinds
    on = {e.detail.split()[0] for e in events if e.kind == "assist" and " on" in e.detail}
    assert on == {LEVEL, GROUND_FLOOR, SPEED_FLOOR}, [e.detail for e in events]
    assert result.assist_events == sum(1 for e in events if e.kind == "assist")
    assert result.assist_events <= 12  # an on and an off per manoeuvre: no flicker
    assert any("ASSIST" in line for line in source.lines)
    alt = np.array([-s.p[0, 2] for s in states])
    assert alt.min() >= SESSION_ASSISTS.ground_floor.floor - 0.01
    assert np.array([s.s[0] for s in states]).min() >= 13.5 - 1e-3
    # the trace is what was published
    trace = load_trace(record)
    np.testing.assert_array_equal(trace.t, np.arange(sc.n_ticks + 1) * dt)
    np.testing.assert_array_equal(trace.u, u)
    # replay it as `platoon sim paper --set operator.kind=trace --set operator.file=FILE
    # --set operator.segments=[]` would
    replay_sc = station_scenario(15.0, *trace_overrides(str(record)))
    assert replay_sc.operator.kind == "trace" and replay_sc.operator.file == str(record)
    rec = simulate(replay_sc, record=True).recording
    p = np.array([s.p[0] for s in states])
    R = np.array([s.R[0] for s in states])
    speed = np.array([s.s[0] for s in states])
    dev_p = np.abs(rec.vnf_p[:, 0] - p).max()
    dev_R = np.abs(rec.vnf_R[:, 0] - R).max()
    dev_s = np.abs(rec.vnf_s[:, 0] - speed).max()
    print(f"\nreplay: max |dp| {dev_p:.2e} m, |dR| {dev_R:.2e}, |ds| {dev_s:.2e} m/s")
    assert dev_p <= 1e-9 and dev_R <= 1e-9 and dev_s <= 1e-9
    # at the samples the replayed command is the published one, u and u_dot, bit for bit
    replayed = [command(trace, k * dt) for k in range(sc.n_ticks + 1)]
    np.testing.assert_array_equal(np.array([c[0] for c in replayed]), u)
    np.testing.assert_array_equal(np.array([c[1] for c in replayed]), u_dot)
    # the replay is exactly the reference loop (the fake agent 1) fed with the spline's command
    x, s_ref = leader_start(sc)
    for k, (u_k, u_dot_k) in enumerate(replayed):
        np.testing.assert_array_equal(rec.vnf_p[k, 0], x.p[0])
        _, x, s_ref = leader_tick(sc, x, s_ref, u_k, u_dot_k)
    # the tolerance discriminates: the same trace one tick late is far off
    late = tmp_path / "late.csv"
    with late.open("w") as fh:
        fh.write("t,u1,u2,u3\n0.0,0.0,0.0,0.0\n")
        for t, row in zip(trace.t, trace.u, strict=True):
            fh.write(",".join(repr(float(x)) for x in (t + dt, *row)) + "\n")
    rec_late = simulate(station_scenario(15.0, *trace_overrides(str(late))), record=True).recording
    assert np.abs(rec_late.vnf_p[:, 0] - p).max() > 1e-3


def test_the_reference_leader_loop_is_the_simulations():
    """The fake agent 1 above (leader_update + vnf.step on the published command) is exactly the
    simulation's leader: checked with a scripted operator, whose command both evaluate."""
    seg = "operator.segments=[{start=0.5, end=3.5, ramp=0.8, u=[0.4, 0.3, -0.1]}]"
    sc = load_scenario("paper", ["n_uavs=3", "duration=4.0", seg])
    op = ScriptedOperator(segments=sc.operator.segments)
    x, s_ref = leader_start(sc)
    rec = simulate(sc, record=True).recording
    worst = 0.0
    for k in range(sc.n_ticks + 1):
        worst = max(worst, np.abs(rec.vnf_p[k, 0] - x.p[0]).max())
        _, x, s_ref = leader_tick(sc, x, s_ref, *command(op, k * sc.dt))
    assert worst <= 1e-9


def test_the_scripted_operator_is_unchanged_and_can_be_recorded(tmp_path):
    """--operator script keeps its contract (the scenario's command at k dt, stateless) and with
    --record writes it as a trace."""
    sc = load_scenario("paper", ["n_uavs=2", "duration=0.5"])
    op = ScriptedOperator(segments=sc.operator.segments)
    hub = InMemoryHub()
    record = tmp_path / "script.csv"
    cfg = LeaderConfig(scenario=sc, run=RUN, record=record)
    res: dict = {}
    me = hub.bus("world")
    sub = me.subscribe(keys.leader_cmd(RUN))
    alive = me.subscribe_alive(keys.alive(RUN, "leader"))

    def role() -> None:
        with hub.bus("leader") as bus:
            res["r"] = leader_main(cfg, bus)

    th = threading.Thread(target=role, daemon=True)
    th.start()
    assert alive.recv(timeout=10.0) is not None
    pub = me.publisher(world_tick_key(RUN))
    for k in range(sc.n_ticks + 1):
        pub.put(wire.encode(wire.TickMsg(tick=k, t=k * sc.dt)))
    th.join(10.0)
    assert not th.is_alive() and res["r"].completed
    got = [wire.decode(s.payload, wire.LeaderCmdMsg) for s in sub.drain()]
    assert [c.tick for c in got] == list(range(sc.n_ticks + 1))
    for c in got:
        u, u_dot = command(op, c.tick * sc.dt)
        np.testing.assert_array_equal(c.u, u)
        np.testing.assert_array_equal(c.u_dot, u_dot)
    np.testing.assert_array_equal(load_trace(record).u, [c.u for c in got])


def test_a_live_station_needs_an_input_source():
    sc = load_scenario("paper", ["n_uavs=2", "duration=0.5"])
    with InMemoryHub().bus("x") as bus, pytest.raises(ValueError, match="input source"):
        leader_main(LeaderConfig(scenario=sc, run=RUN, operator=KEYBOARD), bus)
    with pytest.raises(ValueError, match="operator"):
        LeaderConfig(scenario=sc, run=RUN, operator="joystick")
    assert replace(LeaderConfig(scenario=sc, run=RUN), operator=KEYBOARD).operator == KEYBOARD


# ---------------------------------------------------------------------------------------------
# The keyboard station in a terminal (tmux), against the real roles over real Zenoh


class Tmux:
    """A private tmux server (its own socket) running one session; killed in finally."""

    def __init__(self, name: str) -> None:
        self.socket, self.name = name, name

    def run(self, *args: str) -> str:
        out = subprocess.run(
            ["tmux", "-L", self.socket, "-f", "/dev/null", *args],
            capture_output=True,
            text=True,
            timeout=10,
        )
        assert out.returncode == 0, out.stderr
        return out.stdout

    def start(self, command: str) -> None:
        self.run("new-session", "-d", "-s", self.name, "-x", "220", "-y", "40", command)

    def keys(self, *keys: str) -> None:
        self.run("send-keys", "-t", self.name, *keys)

    def screen(self) -> str:
        return self.run("capture-pane", "-p", "-J", "-t", self.name)

    def kill(self) -> None:
        subprocess.run(["tmux", "-L", self.socket, "kill-server"], capture_output=True, timeout=10)


def heading(R: np.ndarray) -> float:
    """Heading of a frame's e1 in NED [rad]: 0 north, +pi/2 east."""
    return math.atan2(R[1, 0], R[0, 0])


@pytest.mark.integration
def test_keyboard_station_under_tmux_flies_the_real_platoon(tmp_path):
    """python -m platoon.leader --operator keyboard in a tmux terminal, the world (real time)
    and three agents as processes over a real Zenoh router. Before any key the commands are
    exactly zero; after the left arrow (sent with tmux send-keys, held by repetition) the yaw
    command u2 > 0 appears and the whole platoon turns left (the heading of VNF 1 and VNF 3
    falls); the status line shows on the terminal; q quits with status 0; the trace the station
    recorded is the stream it published."""
    if shutil.which("tmux") is None:
        pytest.skip("tmux is not installed (apt-get install tmux)")
    n, run = 3, f"tmux-{os.getpid()}"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    sets = [f"n_uavs={n}", "duration=12.0", "operator.segments=[]"]
    common = ["--scenario", "paper", *[a for s in sets for a in ("--set", s)]]
    common += ["--run", run, "--connect", endpoint]
    record = tmp_path / "session.csv"
    procs: list[Proc] = []
    tmux = Tmux(f"platoon-station-{os.getpid()}")
    try:
        router = Proc(sys.executable, "-m", "platoon.common.router", "--listen", endpoint)
        procs.append(router)
        router.wait_for("READY", 15)
        with ZenohBus(endpoint) as observer:
            cmd_sub = observer.subscribe(keys.leader_cmd(run))
            vnf_sub = observer.subscribe(keys.all_vnfs(run))
            agent = [sys.executable, "-m", "platoon.agent", *common, "--id"]
            procs += [Proc(*agent, str(j)) for j in range(1, n + 1)]
            world = "-m platoon.world --pace realtime --deadline-ms 500 --start-timeout 40".split()
            procs.append(Proc(sys.executable, *world, *common))
            station = f"cd {ROOT} && env PYTHONPATH={ROOT} PYTHONUNBUFFERED=1 {sys.executable}"
            station += f" -m platoon.leader {' '.join(common)} --operator keyboard --record"
            station += f" {record} --log-level WARNING; echo STATION-EXIT=$?; sleep 60"
            tmux.start(station)
            cmds: dict[int, wire.LeaderCmdMsg] = {}
            vnfs: dict[int, dict[int, wire.VnfMsg]] = {j: {} for j in range(1, n + 1)}

            def collect(until: float, stop_when=lambda: False) -> None:
                while time.monotonic() < until and not stop_when():
                    s = cmd_sub.recv(timeout=0.05)
                    if s is not None:
                        c = wire.decode(s.payload, wire.LeaderCmdMsg)
                        cmds[c.tick] = c
                    for s in vnf_sub.drain():
                        for v in wire.decode_many(s.payload, wire.VnfMsg):
                            vnfs[v.j][v.tick] = v

            collect(time.monotonic() + 60, lambda: len(cmds) >= 150)
            assert len(cmds) >= 150, "the world did not start:\n" + tmux.screen()
            collect(time.monotonic() + 0.3)
            before = max(cmds)
            assert all(np.all(c.u == 0.0) and np.all(c.u_dot == 0.0) for c in cmds.values())
            psi0 = {j: heading(vnfs[j][max(vnfs[j])].R) for j in (1, n)}
            for _ in range(20):  # the left arrow held for 2 s (a terminal's auto-repeat)
                tmux.keys("Left")
                collect(time.monotonic() + 0.1)
            collect(time.monotonic() + 2.5)
            screen = tmux.screen()
            after = [c for k, c in sorted(cmds.items()) if k > before]
            assert max(c.u[1] for c in after) > 0.25, screen
            assert all(abs(c.u[0]) < 1e-12 for c in after), "no speed command was given"
            turned = {j: heading(vnfs[j][max(vnfs[j])].R) - psi0[j] for j in (1, n)}
            print(f"\nheading change after the left arrow: {np.degrees(list(turned.values()))}")
            # about 40 deg at real time; a loaded machine (real-time factor < 1) turns less
            assert turned[1] < -math.radians(10), (turned, screen)  # left = towards west
            assert turned[n] < -math.radians(5), (turned, screen)  # the tail follows
            print(screen.rstrip())
            for part in ("READY", "t ", " s | V ", "alt ", "|h| ", " | link ", "3/3 agents"):
                assert part in screen, (part, screen)
            # the world's pace (its pace events): the factor, and the lag behind real time
            assert re.search(r"(\d+\.\d\d|-)x( lag \d+\.\d\d s)? \| link ", screen), screen
            tmux.keys("q")

            def exited() -> str | None:
                shown = tmux.screen()
                return shown if "STATION-EXIT=" in shown else None

            screen = wait_until(exited, 10.0, "the station to exit", step=0.1)
            assert "STATION-EXIT=0" in screen, screen
            collect(time.monotonic() + 0.3)
        trace = load_trace(record)
        published = [cmds[k] for k in sorted(cmds)]
        assert len(trace.t) >= len(published) - 2  # the observer may miss the very first ones
        by_t = {round(t / 0.01): u for t, u in zip(trace.t, trace.u, strict=True)}
        for c in published:
            np.testing.assert_array_equal(by_t[c.tick], c.u)
    finally:
        tmux.kill()
        for p in reversed(procs):
            p.stop()
