"""The world's per-tick mathematics: every airframe (19)-(20) with the true aerodynamics and the
wind, as pure functions of explicit state, exactly as model.tick.step does it.

Tick k (model/tick.py): the wind (v_w, v_w_dot) at tick k, the measurement of every
airframe (model.dynamics.measure: the ideal accelerometer p_ddot of (19) at the tick-k state),
then, once the commands of tick k are known, the explicit-Euler airframe step with that measured
p_ddot and the wind step.

A command that did not arrive in time is replaced by the last one received from that UAV (zero
before the first): :func:`assemble_commands` keeps that hold as explicit state.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from platoon.common.wire import UavCmdMsg
from platoon.model.airframe import AeroCoefficients, Airframe
from platoon.model.dynamics import measure
from platoon.model.dynamics import step as airframe_step
from platoon.model.envelope import EnvelopeLimits, LimitsConfig, limit_command
from platoon.model.scenario import Scenario
from platoon.model.states import AirframeCommand, AirframeMeasurement, AirframeState
from platoon.model.tick import initial_state, make_context
from platoon.model.wind import WindModel, WindState, wind_step, wind_velocity


@dataclass(frozen=True, slots=True, kw_only=True)
class WorldParams:
    """The scenario-derived constants of the world."""

    n_uavs: int
    n_ticks: int  # the last tick (measured, not stepped)
    dt: float  # [s]
    airframe: Airframe
    true_aero: AeroCoefficients
    wind: WindModel
    envelope: EnvelopeLimits = EnvelopeLimits()  # the saturation bounds (model/envelope.py)
    limits: LimitsConfig = LimitsConfig()  # which saturations the world applies (default none)


def world_params(scenario: Scenario) -> WorldParams:
    return WorldParams(
        n_uavs=scenario.n_uavs,
        n_ticks=scenario.n_ticks,
        dt=scenario.dt,
        airframe=scenario.airframe,
        true_aero=scenario.true_aero,
        wind=make_context(scenario).wind,
        envelope=scenario.envelope,
        limits=scenario.limits,
    )


@dataclass(frozen=True, slots=True, kw_only=True)
class WorldState:
    """Every airframe and the wind at the start of tick ``tick``."""

    tick: int
    uav: AirframeState  # (N)
    wind: WindState


def initial_world_state_of(scenario: Scenario) -> WorldState:
    """The airframes and wind of the platoon's initial state (model.tick.initial_state)."""
    platoon = initial_state(scenario, make_context(scenario))
    return WorldState(tick=platoon.tick, uav=platoon.uav, wind=platoon.wind)


@dataclass(frozen=True, slots=True, kw_only=True)
class Measured:
    """What tick k measures: the airframes' measurement and the wind held over the tick."""

    meas: AirframeMeasurement  # (N)
    v_w: np.ndarray  # (N, 3) wind velocity in {O} [m/s]


def world_measure(state: WorldState, params: WorldParams) -> Measured:
    """The wind at tick k and the measurement of every airframe (model.dynamics.measure)."""
    v_w, v_w_dot = wind_velocity(params.wind, state.wind)
    meas = measure(state.uav, v_w, v_w_dot, params.airframe, params.true_aero)
    return Measured(meas=meas, v_w=v_w)


def world_step(
    state: WorldState, measured: Measured, cmd: AirframeCommand, params: WorldParams
) -> WorldState:
    """The Euler step of every airframe with the measured p_ddot, and of the wind; the command
    saturated first if the scenario asks (model.envelope.limit_command)."""
    cmd = limit_command(cmd, state.uav.f_t, params.dt, params.envelope, params.limits)
    return WorldState(
        tick=state.tick + 1,
        uav=airframe_step(
            state.uav,
            cmd,
            measured.v_w,
            params.dt,
            params.airframe,
            params.true_aero,
            p_ddot=measured.meas.p_ddot,
        ),
        wind=wind_step(params.wind, state.wind),
    )


@dataclass(frozen=True, slots=True, kw_only=True)
class CommandHold:
    """The last command received from every UAV (what a missed command is replaced by)."""

    f_t_dot: np.ndarray  # (N,) [N/s]
    omega_B: np.ndarray  # (N, 3) [rad/s]


def zero_hold(n: int) -> CommandHold:
    """No command received yet: zero thrust rate and body rate."""
    return CommandHold(f_t_dot=np.zeros(n), omega_B=np.zeros((n, 3)))


def assemble_commands(
    hold: CommandHold, received: Mapping[int, UavCmdMsg]
) -> tuple[AirframeCommand, tuple[int, ...], CommandHold]:
    """The commands of a tick from the ones received (j -> UavCmdMsg); every UAV without one
    keeps its held command. Returns (command, the UAVs j that missed, next hold)."""
    f_t_dot = hold.f_t_dot.copy()
    omega_B = hold.omega_B.copy()
    missed = []
    for i in range(len(f_t_dot)):
        msg = received.get(i + 1)
        if msg is None:
            missed.append(i + 1)
        else:
            f_t_dot[i] = msg.f_t_dot
            omega_B[i] = msg.omega_B
    nxt = CommandHold(f_t_dot=f_t_dot, omega_B=omega_B)
    return AirframeCommand(f_t_dot=f_t_dot, omega_B=omega_B), tuple(missed), nxt


# Overload: live agents whose commands keep missing the deadline


OVERLOAD_WINDOW_TICKS = 100  # ticks over which the late commands of live agents are counted
OVERLOAD_SHARE = 0.1  # more than this share of them late: the machine cannot keep the pace


@dataclass(frozen=True, slots=True)
class LateWindow:
    """The late commands of live agents over the last ``OVERLOAD_WINDOW_TICKS`` ticks: one count
    per tick (``late``) and the live agents then (``live``), oldest first."""

    late: tuple[int, ...] = ()
    live: tuple[int, ...] = ()

    def add(self, late: int, live: int) -> LateWindow:
        w = OVERLOAD_WINDOW_TICKS
        return LateWindow(late=(self.late + (late,))[-w:], live=(self.live + (live,))[-w:])

    @property
    def overloaded(self) -> bool:
        """A full window in which more than OVERLOAD_SHARE of the live agents' commands were
        late: the agents are there but cannot keep up (the machine is too slow for this pace,
        or a link too slow for this deadline), and the held commands open their loops."""
        full = len(self.late) == OVERLOAD_WINDOW_TICKS
        return full and sum(self.late) > OVERLOAD_SHARE * sum(self.live)
