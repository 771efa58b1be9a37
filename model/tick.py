"""The per-tick model of the whole platoon: its state (SimState), its fixed context (Context), its
initial state, and one tick (step) of every VNF, controller and airframe of a scenario, vectorised
across UAVs. The in-process simulation (tools/simulation.py) steps it; the roles step their rows
of it.

One tick k (dt seconds), all derivatives at the tick-k state, then explicit Euler (Sec. IV):
    1. the operator command u_user(t_k) and its derivative; the leader VNF's rates;
    2. the followers' rates in the chosen information pattern (below);
    3. each VNF's acceleration and jerk; the world's measurement of each airframe; the local
       controllers' commands;
    4. Euler steps of the VNFs, the leader's reference speed, the airframes and the wind.

Information patterns (``scenario.information``; docs/CONVENTIONS.md, "Information patterns"):
    chain          follower j+1 uses its predecessor's same-tick outputs. Stage A of every follower
                   runs in parallel; the predecessors' jerk then enters the speed law (18)
                   affinely, s_ddot_j+1 = c_j+1 + b_j+1 s_ddot_j, resolved by a scan down the chain.
    previous-tick  follower j+1 uses its predecessor's message of tick k-1 (what a distributed
                   agent has without waiting), optionally propagated by its age with the
                   predecessor's own kinematics and rates (``predictor``).
    link_delay_ticks adds that many ticks of age to every link, in either pattern. At start-up a
    link carries the tick-0 message until an older-enough one exists (tick 0 is always a chain).
"""

from __future__ import annotations

import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO, TypeVar

import numpy as np
from platoon.model.dynamics import measure, trim_thrust_x_balance
from platoon.model.dynamics import step as airframe_step
from platoon.model.faults import NO_FAULTS, Faults
from platoon.model.forefront import leader_update
from platoon.model.links import Links, advance, make_links, oldest_needed
from platoon.model.local_control import local_control
from platoon.model.operator import ScriptedOperator, TraceOperator, operator_from_config
from platoon.model.operator import command as operator_command
from platoon.model.safe_flight import safe_flight_update
from platoon.model.scenario import Scenario, ScenarioError
from platoon.model.so3 import rotate_T
from platoon.model.states import (
    AirframeCommand,
    AirframeMeasurement,
    AirframeState,
    VnfRates,
    VnfState,
    check_rotations,
)
from platoon.model.vnf import (
    FrameKinematics,
    chain_coefficient,
    follower_update,
    formation_error,
    jerk,
    kinematics,
    speed_rate,
    twist_rate,
    velocity_and_acceleration,
)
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


@dataclass(frozen=True, slots=True, kw_only=True)
class FaultCounters:
    """What the faults did so far (all zero without faults)."""

    refused: tuple[tuple[str, int], ...] = ()  # (reason, count)
    safe_flight_ticks: int = 0  # follower-ticks flown in safe flight
    max_age_ticks: int = 0  # oldest predecessor data any follower used

    def add(self, refusals: list[tuple[str, str, int]], safe: int, age: int) -> FaultCounters:
        counts = dict(self.refused)
        for _, reason, _ in refusals:
            counts[reason] = counts.get(reason, 0) + 1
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
    Euler kinematics with its rates held. One tick reproduces the sender's next state exactly."""
    for _ in range(ticks):
        state = vnf_step(state, rates, dt)
    return state


def propagate_by_age(state: VnfState, rates: VnfRates, ages: np.ndarray, dt: float) -> VnfState:
    """``propagate`` for n messages of different ages (n,): row i is stepped ages[i] times."""
    ages = np.asarray(ages)
    if np.all(ages == ages[0]):
        return propagate(state, rates, int(ages[0]), dt)
    for a in range(1, int(ages.max()) + 1):
        moved = vnf_step(state, rates, dt)
        keep = ages < a
        state = VnfState(
            **{
                f: np.where(_bcast(keep, getattr(moved, f)), getattr(state, f), getattr(moved, f))
                for f in VnfState.__slots__
            }
        )
    return state


def _bcast(mask: np.ndarray, like: np.ndarray) -> np.ndarray:
    return mask.reshape(mask.shape + (1,) * (like.ndim - 1))


def _concat_rates(a: VnfRates, b: VnfRates) -> VnfRates:
    return VnfRates(
        **{f: np.concatenate((getattr(a, f), getattr(b, f))) for f in VnfRates.__slots__}
    )


def vnf_rates(
    state: SimState,
    ctx: Context,
    u: np.ndarray,
    u_dot: np.ndarray,
    p_dot: np.ndarray,
    p_ddot: np.ndarray,
    vnf_links: Links,
) -> tuple[VnfRates, np.ndarray]:
    """The rates of every VNF at this tick, in the scenario's information pattern, for the
    operator command u_user = u and its derivative u_dot; and every VNF's jerk p_dddot (N, 3).
    p_dot, p_ddot: every VNF's velocity and acceleration (``velocity_and_acceleration``);
    vnf_links: the followers' links after this tick's deliveries (stale-tolerant patterns)."""
    sc = ctx.scenario
    k = state.tick
    x = state.vnf
    gains, g = sc.vnf_gains, sc.airframe.g
    lead_rates, _ = leader_update(
        x.take(slice(0, 1)), state.s_ref, u, u_dot, sc.operator.scale, gains, g
    )
    if sc.n_uavs == 1:
        return lead_rates, jerk(x, lead_rates.w_dot, lead_rates.s_ddot)
    fol = x.take(slice(1, None))
    l = ctx.offsets
    if ctx.lag == 0 or k == 0:
        # chain: stage A in parallel, then the affine scan of the speed law down the string
        a = twist_rate(x.p[:-1], p_dot[:-1], p_ddot[:-1], fol, l, gains, g)
        w_dot = np.concatenate((lead_rates.w_dot, a.w_dot))
        jerk0 = jerk(x, w_dot, np.zeros(sc.n_uavs))  # every jerk but the s_ddot term
        c = speed_rate(a, p_ddot[:-1], jerk0[:-1], fol, l, gains, own_p_ddot=p_ddot[1:])
        b = chain_coefficient(x.R[:-1], fol, l)
        chain = [float(lead_rates.s_ddot[0])]
        for c_j, b_j in zip(c.tolist(), b.tolist(), strict=True):
            chain.append(c_j + b_j * chain[-1])  # s_ddot_j+1 = c_j+1 + b_j+1 s_ddot_j
        s_ddot = np.array(chain)
        rates = VnfRates(
            w_dot=w_dot,
            s_ddot=s_ddot,
            u_LI_dot=np.concatenate((lead_rates.u_LI_dot, a.u_LI_dot)),
            theta_dot=np.concatenate((lead_rates.theta_dot, a.theta_dot)),
        )
        return rates, jerk0 + x.R[:, :, 0] * s_ddot[:, None]  # p_dddot: + R e1 s_ddot
    # stale-tolerant: each follower reads the newest message its link delivered
    latest = vnf_links.latest
    pred_state, pred_rates = _gather(state.history, latest, sc.n_uavs - 1)
    ages = k - np.asarray(latest)
    if ctx.propagate:
        pred_state = propagate_by_age(pred_state, pred_rates, ages, sc.dt)
    follower_rates, _ = follower_update(kinematics(pred_state, pred_rates), fol, l, gains, g)
    safe = ages > ctx.staleness_ticks
    if safe.any():
        fallback = safe_flight_update(fol.take(safe), gains, g)
        follower_rates = VnfRates(
            **{
                f: _where_rows(safe, getattr(fallback, f), getattr(follower_rates, f))
                for f in VnfRates.__slots__
            }
        )
    rates = _concat_rates(lead_rates, follower_rates)
    return rates, jerk(x, rates.w_dot, rates.s_ddot)


Row = TypeVar("Row", AirframeMeasurement, AirframeCommand)


def _trim(history: tuple[tuple[int, Row], ...], oldest: int) -> tuple[tuple[int, Row], ...]:
    return tuple(item for item in history if item[0] >= oldest)


def _rows(history: tuple[tuple[int, Row], ...], latest: tuple[int, ...], cls: type[Row]) -> Row:
    """A ``cls`` whose row i comes from the stored item of tick latest[i]."""
    by_tick = dict(history)
    if len(set(latest)) == 1:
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


def _where_rows(mask: np.ndarray, subset: np.ndarray, full: np.ndarray) -> np.ndarray:
    out = full.copy()
    out[mask] = subset
    return out


def _gather(
    history: tuple[VnfMessage, ...], latest: tuple[int, ...], n: int
) -> tuple[VnfState, VnfRates]:
    """Row i of the message of tick latest[i] (sender i), for each follower i < n."""
    by_tick = {m.tick: m for m in history}
    ticks = set(latest)
    if len(ticks) == 1:  # the usual case: every link delivered the same tick
        m = by_tick[latest[0]]
        head = VnfRates(**{f: getattr(m.rates, f)[:n] for f in VnfRates.__slots__})
        return m.state.take(slice(0, n)), head
    rows = np.arange(n)
    src = np.asarray(latest)
    state = {f: np.empty_like(getattr(history[0].state, f)[:n]) for f in VnfState.__slots__}
    rates = {f: np.empty_like(getattr(history[0].rates, f)[:n]) for f in VnfRates.__slots__}
    for t in ticks:
        sel = rows[src == t]
        m = by_tick[t]
        for f in state:
            state[f][sel] = getattr(m.state, f)[sel]
        for f in rates:
            rates[f][sel] = getattr(m.rates, f)[sel]
    return VnfState(**state), VnfRates(**rates)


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
    p_dot, p_ddot = velocity_and_acceleration(x)
    rates, p_dddot = vnf_rates(state, ctx, u, u_dot, p_dot, p_ddot, vnf_links)
    s_ref_dot = sc.operator.scale.eta1 * np.asarray(u, dtype=float)[:1]
    own = FrameKinematics(p=x.p, p_dot=p_dot, p_ddot=p_ddot, p_dddot=p_dddot)
    v_w, v_w_dot = wind_velocity(ctx.wind, state.wind)
    meas = measure(state.uav, v_w, v_w_dot, sc.airframe, sc.true_aero)
    meas_history = state.meas_history
    seen = meas
    if state_links.faulty:  # each agent controls with the newest measurement it received
        meas_history = _trim(meas_history + ((k, meas),), min(state_links.latest))
        seen = _rows(meas_history, state_links.latest, AirframeMeasurement)
    cmd = local_control(own, x.R, x.w, seen, sc.local_gains, sc.airframe, sc.estimated_aero)
    cmd_history = state.cmd_history
    applied = cmd
    if cmd_links.faulty:  # the world applies the newest command it received from each agent
        cmd_history = _trim(cmd_history + ((k, cmd),), min(cmd_links.latest))
        applied = _rows(cmd_history, cmd_links.latest, AirframeCommand)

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
        vnf=vnf_step(x, rates, dt),
        s_ref=state.s_ref + dt * s_ref_dot,
        uav=airframe_step(
            state.uav, applied, v_w, dt, sc.airframe, sc.true_aero, p_ddot=meas.p_ddot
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
    h = (
        formation_error(x.p[:-1], x.take(slice(1, None)), ctx.offsets)
        if sc.n_uavs > 1
        else np.zeros((0, 3))
    )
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
