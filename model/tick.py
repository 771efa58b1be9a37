"""The per-tick model of the whole platoon: its state (SimState), its fixed context (Context), its
initial state, and one tick (step) of every VNF, controller and airframe of a scenario: the VNF
and local layers through the compiled law's loops over the UAVs (model/law.py, the functions the
agents run for their one row), the airframes (model/dynamics.py) and the wind (model/wind.py)
through their compiled row functions. The roles step their rows of it; the in-process simulation
(tools/simulation.py) steps it where model/chunk.py, the same functions in one compiled loop over
many ticks, does not apply (faults on the state or command links, saturation, a live driver).

One tick k (dt seconds), all derivatives at the tick-k state, then explicit Euler (Sec. IV):
    1. the operator command u_user(t_k) and its derivative; the leader VNF's rates;
    2. the followers' rates in the chosen information pattern (below);
    3. each VNF's acceleration and jerk; the world's measurement of each airframe; the local
       controllers' commands;
    4. Euler steps of the VNFs, the leader's reference speed, the airframes and the wind.

Information patterns (``scenario.information``; docs/CONVENTIONS.md, "Information patterns"):
    chain          follower j+1 uses its predecessor's same-tick outputs: law.chain_layers runs
                   down the string, the predecessor's s_ddot entering the speed law (18)
                   affinely, s_ddot_j+1 = c_j+1 + b_j+1 s_ddot_j (law.follower_layer, age 0).
    previous-tick  follower j+1 uses its predecessor's message of tick k-1 (what a distributed
                   agent has without waiting), optionally propagated by its age with the
                   predecessor's own kinematics and rates (``predictor``).
    link_delay_ticks adds that many ticks of age to every link, in either pattern. At start-up a
    link carries the tick-0 message until an older-enough one exists (tick 0 is always a chain).
"""

from __future__ import annotations

import zipfile
from collections import Counter
from dataclasses import dataclass, replace
from pathlib import Path
from typing import BinaryIO, TypeVar

import numpy as np
from platoon.model import law
from platoon.model.dynamics import measure, trim_thrust_x_balance
from platoon.model.dynamics import step as airframe_step
from platoon.model.envelope import limit_command
from platoon.model.faults import NO_FAULTS, Faults
from platoon.model.links import Links, advance, make_links, oldest_needed
from platoon.model.operator import ScriptedOperator, TraceOperator, operator_from_config
from platoon.model.operator import command as operator_command
from platoon.model.scenario import Scenario, ScenarioError, load_scenario
from platoon.model.so3 import rotate_T
from platoon.model.states import (
    AirframeCommand,
    AirframeMeasurement,
    AirframeState,
    VnfRates,
    VnfState,
    check_rotations,
)
from platoon.model.vnf import arrays, rates_of
from platoon.model.vnf import step as vnf_step
from platoon.model.wind import WindModel, WindState, wind_initial, wind_step, wind_velocity


@dataclass(frozen=True, slots=True, kw_only=True)
class VnfMessage:
    """What every VNF publishes at a tick: its state and its rates (the wire's VnfMsg)."""

    tick: int
    state: VnfState  # (N)
    rates: VnfRates  # (N)


@dataclass(frozen=True, slots=True, kw_only=True)
class SimState:
    """Everything that evolves in a simulation, at the start of tick ``tick``."""

    tick: int
    vnf: VnfState  # (N), row 0 is the leader N_1
    s_ref: np.ndarray  # (1,) the leader's reference forward speed [m/s]
    uav: AirframeState  # (N)
    wind: WindState
    history: tuple[VnfMessage, ...]  # the VNF messages followers may still read, oldest first
    vnf_links: Links  # vnf/j -> follower j+1
    leader_link: Links  # leader/cmd -> agent 1
    state_links: Links  # uav/j/state: world -> agent j
    cmd_links: Links  # uav/j/cmd: agent j -> world
    meas_history: tuple[tuple[int, AirframeMeasurement], ...]  # only with faulty state links
    cmd_history: tuple[tuple[int, AirframeCommand], ...]  # only with faulty command links
    counters: FaultCounters


@dataclass(frozen=True, slots=True, kw_only=True)
class TickOutput:
    """What one tick computed, for recording (all at tick k, before the Euler step)."""

    rates: VnfRates
    f_t_dot: np.ndarray
    omega_B: np.ndarray
    h: np.ndarray  # (N-1, 3) true formation errors
    e: np.ndarray  # (N, 3)
    v_body: np.ndarray  # (N, 3) R_B^T p_B_dot
    v_air: np.ndarray  # (N, 3) relative wind in {B}


@dataclass(frozen=True, slots=True, kw_only=True)
class Context:
    """Scenario-derived constants of a run."""

    scenario: Scenario
    offsets: np.ndarray  # (N-1, 3) l_j
    lag: int  # ticks of age of every link message (0 = chain within the tick)
    wind: WindModel
    operator: ScriptedOperator | TraceOperator
    faults: Faults
    propagate: bool  # receiver policy: propagate stale messages by their age (else hold)
    staleness_ticks: int  # older predecessor data than this: safe flight
    vnf_law: law.VnfLaw  # the VNF layer's gains, g, the operator scales (model/law.py)
    local_law: law.LocalLaw  # the local layer's gains, airframe, estimated coefficients


@dataclass(frozen=True, slots=True, kw_only=True)
class FaultCounters:
    """What the faults did so far (all zero without faults)."""

    refused: tuple[tuple[str, int], ...] = ()  # (reason, count)
    safe_flight_ticks: int = 0  # follower-ticks flown in safe flight
    max_age_ticks: int = 0  # oldest predecessor data any follower used

    def add(self, refusals: list[tuple[str, str, int]], safe: int, age: int) -> FaultCounters:
        counts = Counter(dict(self.refused)) + Counter(reason for _, reason, _ in refusals)
        return FaultCounters(
            refused=tuple(sorted(counts.items())),
            safe_flight_ticks=self.safe_flight_ticks + safe,
            max_age_ticks=max(self.max_age_ticks, age),
        )


def make_context(scenario: Scenario, faults: Faults = NO_FAULTS) -> Context:
    """The constants of a run of ``scenario`` with ``faults`` (model/faults.py)."""
    info = scenario.information
    lag = (1 if info.pattern == "previous-tick" else 0) + info.link_delay_ticks
    if lag == 0 and any(faults.for_link(f"vnf/{j}") for j in range(1, scenario.n_uavs)):
        raise ScenarioError(
            "information.pattern: faults on VNF links need a stale-tolerant pattern "
            "('previous-tick' or link_delay_ticks >= 1): a zero-delay chain cannot lose a message"
        )
    receiver = faults.receiver
    w = scenario.wind
    wind = WindModel(
        constant=w.constant,
        sigma=w.turbulence_sigma,
        length=w.turbulence_length,
        airspeed=scenario.initial.speed,
        dt=scenario.dt,
        seed=scenario.wind_seed,
    )
    offsets = np.asarray(scenario.offsets, dtype=float).reshape(-1, 3)
    return Context(
        scenario=scenario,
        offsets=offsets,
        lag=lag,
        wind=wind,
        operator=operator_from_config(scenario.operator),
        faults=faults,
        propagate=info.predictor if receiver is None else receiver.policy == "propagate",
        staleness_ticks=10**9 if receiver is None else receiver.staleness_ticks,
        vnf_law=law.vnf_law(scenario.vnf_gains, scenario.airframe.g, scenario.operator.scale),
        local_law=law.local_law(scenario.local_gains, scenario.airframe, scenario.estimated_aero),
    )


INITIAL_STATE_KEYS = {
    "vnf_p": (3,),
    "vnf_R": (3, 3),
    "vnf_s": (),
    "vnf_s_dot": (),
    "vnf_w": (3,),
    "vnf_u_LI": (),
    "vnf_theta": (),
    "uav_p": (3,),
    "uav_R": (3, 3),
    "uav_p_dot": (3,),
    "uav_f_t": (),
}


def random_initial_state(
    scenario: Scenario, ctx: Context
) -> tuple[VnfState, np.ndarray, AirframeState]:
    """Sec. IV initial conditions: identical level attitudes, speed along north, random initial
    formation errors h_j,j+1(0) and tracking errors e_j(0) of the configured magnitudes, drawn
    from the scenario seed."""
    n = scenario.n_uavs
    init = scenario.initial
    rng = np.random.default_rng(scenario.seed)

    def unit(k: int) -> np.ndarray:
        d = rng.normal(size=(k, 3))
        return d / np.linalg.norm(d, axis=1, keepdims=True)

    h0 = init.formation_error * unit(max(n - 1, 0))
    e0 = init.tracking_error * unit(n)
    R = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
    p = np.zeros((n, 3))
    p[0] = (0.0, 0.0, -init.altitude)
    for j in range(1, n):  # h = p_j - p_j+1 - R_j+1 l_j  =>  p_j+1 = p_j - R l - h
        p[j] = p[j - 1] - R[j] @ ctx.offsets[j - 1] - h0[j - 1]
    vnf = VnfState(
        p=p,
        R=R,
        s=np.full(n, init.speed),
        s_dot=np.zeros(n),
        w=np.zeros((n, 3)),
        u_LI=np.zeros(n),
        theta=np.zeros(n),
    )
    v0 = np.array([init.speed, 0.0, 0.0])
    f_t0 = (
        trim_thrust_x_balance(v0 - ctx.wind.constant, scenario.airframe, scenario.true_aero)
        if init.thrust is None
        else init.thrust
    )
    uav = AirframeState(
        p=p + e0,
        R=R.copy(),
        p_dot=np.broadcast_to(v0, (n, 3)).copy(),
        f_t=np.full(n, float(f_t0)),
    )
    return vnf, np.array([init.speed]), uav


def _read_initial_arrays(path: str | Path, fh: BinaryIO, n: int) -> dict[str, np.ndarray]:
    """The arrays of an initial-state file open as ``fh``, each checked for shape and
    finiteness (ValueError naming the file and the array)."""
    try:
        data = np.load(fh, allow_pickle=False)
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as err:
        raise ValueError(f"initial.file: {path} is not a readable .npz file ({err})") from None
    if not isinstance(data, np.lib.npyio.NpzFile):
        raise ValueError(f"initial.file: {path} is not an .npz archive of arrays")
    arrays = {}
    with data:
        for key, shape in {**INITIAL_STATE_KEYS, "s_ref": ()}.items():
            if key not in data:
                raise ValueError(f"initial.file: {path} has no array {key!r}")
            try:
                a = np.asarray(data[key], dtype=float)
            except (OSError, ValueError, EOFError, zipfile.BadZipFile) as err:
                raise ValueError(f"initial.file: {path}: array {key}: unreadable ({err})") from None
            want = (1,) if key == "s_ref" else (n, *shape)
            if a.shape != want:
                raise ValueError(
                    f"initial.file: {path}: array {key} has shape {a.shape}, expected {want}"
                )
            if not np.all(np.isfinite(a)):
                raise ValueError(f"initial.file: {path}: array {key} has non-finite values")
            arrays[key] = a
    return arrays


def load_initial_state(path: str | Path, n: int) -> tuple[VnfState, np.ndarray, AirframeState]:
    """Read an initial-state file (.npz with the arrays of INITIAL_STATE_KEYS and ``s_ref``)."""
    try:
        with open(path, "rb") as fh:  # closed also when numpy gives up on a broken file
            arrays = _read_initial_arrays(path, fh, n)
    except OSError as err:
        raise ValueError(f"initial.file: cannot read {path}: {err.strerror or err}") from None
    for key in ("vnf_R", "uav_R"):  # attitudes must be rotations (model/states.py)
        check_rotations(f"initial.file: {path}", key, arrays[key])
    vnf = VnfState(**{k[4:]: arrays[k] for k in INITIAL_STATE_KEYS if k.startswith("vnf_")})
    uav = AirframeState(**{k[4:]: arrays[k] for k in INITIAL_STATE_KEYS if k.startswith("uav_")})
    return vnf, arrays["s_ref"], uav


def save_initial_state(path: str | Path, state: SimState) -> None:
    """Write a state in the initial-state format, so a run can be restarted from it."""
    arrays = {f"vnf_{f}": getattr(state.vnf, f) for f in VnfState.__slots__}
    arrays |= {f"uav_{f}": getattr(state.uav, f) for f in AirframeState.__slots__}
    np.savez(path, s_ref=state.s_ref, **arrays)


def initial_state(scenario: Scenario, ctx: Context | None = None) -> SimState:
    ctx = ctx or make_context(scenario)
    if scenario.initial.file:
        vnf, s_ref, uav = load_initial_state(scenario.initial.file, scenario.n_uavs)
    else:
        vnf, s_ref, uav = random_initial_state(scenario, ctx)
    n = scenario.n_uavs
    f = ctx.faults
    return SimState(
        tick=0,
        vnf=vnf,
        s_ref=s_ref,
        uav=uav,
        wind=wind_initial(ctx.wind, n),
        history=(),
        vnf_links=make_links(tuple(f"vnf/{j}" for j in range(1, n)), ctx.lag, f),
        leader_link=make_links(("leader/cmd",), 0, f),
        state_links=make_links(tuple(f"uav/{j}/state" for j in range(1, n + 1)), 0, f),
        cmd_links=make_links(tuple(f"uav/{j}/cmd" for j in range(1, n + 1)), 0, f),
        meas_history=(),
        cmd_history=(),
        counters=FaultCounters(),
    )


def propagate(state: VnfState, rates: VnfRates, ticks: int, dt: float) -> VnfState:
    """The predictor: a stale VNF message carried forward by its age, replaying the sender's own
    Euler kinematics with its rates held. One tick reproduces the sender's next state exactly.
    (In the per-tick model and the agents' tick the predictor runs inside law.follower_layer,
    the same steps.)"""
    return vnf_step(state, rates, dt, ticks)


def vnf_layer(
    state: SimState, ctx: Context, u: np.ndarray, u_dot: np.ndarray, vnf_links: Links
) -> np.ndarray:
    """The VNF layer of every VNF at this tick (model/law.py's output rows: rates, velocity,
    acceleration, jerk; the head's s_ref_dot), in the scenario's information pattern, for the
    operator command u_user = u and its derivative u_dot; vnf_links: the followers' links after
    this tick's deliveries (stale-tolerant patterns)."""
    sc = ctx.scenario
    k = state.tick
    x = arrays(state.vnf)
    s_ref = float(state.s_ref[0])
    if sc.n_uavs == 1 or ctx.lag == 0 or k == 0:
        return law.chain_layers(*x, s_ref, u, u_dot, ctx.offsets, ctx.vnf_law)
    # stale-tolerant: each follower reads the newest message its link delivered
    latest = vnf_links.latest
    pred_state, pred_rates = _gather(state.history, latest, sc.n_uavs - 1)
    ages = k - np.asarray(latest, dtype=np.int64)
    return law.stale_layers(
        *x, s_ref, u, u_dot, *arrays(pred_state)[:5], np.ascontiguousarray(pred_rates.w_dot),
        np.ascontiguousarray(pred_rates.s_ddot), ages, ages > ctx.staleness_ticks,
        ctx.propagate, sc.information.compensation == "rates", sc.dt, ctx.offsets, ctx.vnf_law,
    )  # fmt: skip


Row = TypeVar("Row", AirframeMeasurement, AirframeCommand, VnfState, VnfRates)


def _trim(history: tuple[tuple[int, Row], ...], oldest: int) -> tuple[tuple[int, Row], ...]:
    return tuple(item for item in history if item[0] >= oldest)


def _rows(by_tick: dict[int, Row], latest: tuple[int, ...], cls: type[Row]) -> Row:
    """A ``cls`` whose row i comes from the stored item of tick latest[i]."""
    if len(set(latest)) == 1:  # the usual case: every link delivered the same tick
        return by_tick[latest[0]]
    src = np.asarray(latest)
    fields = {}
    for f in cls.__slots__:
        out = np.array(getattr(by_tick[latest[0]], f), copy=True)
        for t in set(latest):
            sel = src == t
            out[sel] = getattr(by_tick[t], f)[sel]
        fields[f] = out
    return cls(**fields)


def _gather(
    history: tuple[VnfMessage, ...], latest: tuple[int, ...], n: int
) -> tuple[VnfState, VnfRates]:
    """Row i of the message of tick latest[i] (sender i), for each follower i < n."""
    ticks = set(latest)
    held = [m for m in history if m.tick in ticks]
    states = {m.tick: m.state.take(slice(0, n)) for m in held}
    rates = {
        m.tick: VnfRates(**{f: getattr(m.rates, f)[:n] for f in VnfRates.__slots__}) for m in held
    }
    return _rows(states, latest, VnfState), _rows(rates, latest, VnfRates)


def step(state: SimState, ctx: Context) -> tuple[SimState, TickOutput]:
    """One tick of the whole platoon."""
    sc = ctx.scenario
    k, dt = state.tick, sc.dt
    x = state.vnf
    # every link delivers what is due at tick k (model/faults.py; ideal links are arithmetic)
    vnf_links, r_vnf = advance(state.vnf_links, k, dt)
    leader_link, r_lead = advance(state.leader_link, k, dt)
    state_links, r_state = advance(state.state_links, k, dt)
    cmd_links, r_cmd = advance(state.cmd_links, k, dt)

    u, u_dot = operator_command(ctx.operator, leader_link.latest[0] * dt)  # agent 1 holds
    layer = vnf_layer(state, ctx, np.asarray(u, dtype=float), np.asarray(u_dot, dtype=float),
                      vnf_links)  # fmt: skip
    rates = rates_of(layer)
    v_w, v_w_dot = wind_velocity(ctx.wind, state.wind)
    meas = measure(state.uav, v_w, v_w_dot, sc.airframe, sc.true_aero)
    meas_history = state.meas_history
    seen = meas
    if state_links.faulty:  # each agent controls with the newest measurement it received
        meas_history = _trim(meas_history + ((k, meas),), min(state_links.latest))
        seen = _rows(dict(meas_history), state_links.latest, AirframeMeasurement)
    m = [np.ascontiguousarray(getattr(seen, f)) for f in ("p", "R", "p_dot", "p_ddot", "v_w",
                                                          "v_w_dot")]  # fmt: skip
    u_B = law.local_layers(x.p, x.R, x.w, layer, *m, ctx.local_law)  # (21)-(27)
    cmd = AirframeCommand(f_t_dot=u_B[:, 0], omega_B=u_B[:, 1:])
    cmd_history = state.cmd_history
    applied = cmd
    if cmd_links.faulty:  # the world applies the newest command it received from each agent
        cmd_history = _trim(cmd_history + ((k, cmd),), min(cmd_links.latest))
        applied = _rows(dict(cmd_history), cmd_links.latest, AirframeCommand)

    history: tuple[VnfMessage, ...] = ()
    if ctx.lag > 0:
        keep_from = min(k + 1 - ctx.lag, oldest_needed(vnf_links))
        history = tuple(m for m in state.history if m.tick >= keep_from)
        history += (VnfMessage(tick=k, state=x, rates=rates),)

    safe = age = 0
    if sc.n_uavs > 1 and ctx.lag > 0 and k > 0:
        ages = k - np.asarray(vnf_links.latest)
        safe, age = int((ages > ctx.staleness_ticks).sum()), int(ages.max())
    refusals = r_vnf + r_lead + r_state + r_cmd
    counters = state.counters
    if refusals or safe or age > counters.max_age_ticks:
        counters = counters.add(refusals, safe, age)

    nxt = SimState(
        tick=k + 1,
        vnf=vnf_step(x, layer, dt),
        s_ref=state.s_ref + dt * layer[:1, 15],
        uav=airframe_step(
            state.uav,
            # the world's saturations, if the scenario turns them on (model/envelope.py); the
            # recorded command stays the one the agent sent, as the distributed recorder sees it
            limit_command(applied, state.uav.f_t, dt, sc.envelope, sc.limits),
            v_w,
            dt,
            sc.airframe,
            sc.true_aero,
            p_ddot=meas.p_ddot,
        ),
        wind=wind_step(ctx.wind, state.wind),
        history=history,
        vnf_links=vnf_links,
        leader_link=leader_link,
        state_links=state_links,
        cmd_links=cmd_links,
        meas_history=meas_history,
        cmd_history=cmd_history,
        counters=counters,
    )
    h = law.formation_errors(x.p, x.R, ctx.offsets)
    out = TickOutput(
        rates=rates,
        f_t_dot=applied.f_t_dot,
        omega_B=applied.omega_B,
        h=h,
        e=meas.p - x.p,
        v_body=rotate_T(meas.R, meas.p_dot),
        v_air=rotate_T(meas.R, meas.p_dot - meas.v_w),
    )
    return nxt, out


def warm_up() -> None:
    """Compile model/law.py's loops (or load them from numba's cache) on the argument types the
    simulation passes: a few ticks of a 3-UAV paper scenario in the chain and in previous-tick
    with the predictor, and with safe-flight followers."""
    for pattern, staleness in (("chain", 10**9), ("previous-tick", 10**9), ("previous-tick", 0)):
        sc = load_scenario("paper", ["n_uavs=3", f'information.pattern="{pattern}"',
                                     "information.predictor=true"])  # fmt: skip
        ctx = make_context(sc)
        ctx = replace(ctx, staleness_ticks=staleness)
        state = initial_state(sc, ctx)
        for _ in range(3):
            state, _ = step(state, ctx)
