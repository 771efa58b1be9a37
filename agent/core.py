"""Agent j's per-tick mathematics: VNF N_j (Sec. II; agent 1: the forefront VNF N_1 of Sec. IV)
and UAV j's local controller (Sec. III), as pure functions of explicit state.

The numbers are those of the per-tick model, model/tick.py, computed for one row:
the same functions (``leader_update``, ``twist_rate`` / ``speed_rate`` / ``chain_coefficient``,
``follower_update``, ``jerk``, ``local_control``, ``model.vnf.step``) in the same order and the
same arithmetic form, so an agent reproduces the simulation's VNF and the command of its UAV.
Not always to the last bit: numpy's batched linear algebra in ``local_control`` (N rows in the
simulation, one here) can differ by an ulp, which the closed loop carries to about 1e-11 after
a few hundred ticks (tests/test_roles.py checks 1e-9).

Information pattern (``scenario.information``; docs/CONVENTIONS.md, "Information patterns";
model/tick.py docstring). ``lag = (1 if previous-tick else 0) + link_delay_ticks``. At tick
k follower j uses its predecessor's VnfMsg of tick ``needed = max(k - lag, 0)``:

    age 0 (chain, and tick 0 of every pattern)
        the simulation's chain: stage A (twist_rate) with the predecessor's same-tick p, p_dot,
        p_ddot, stage B as c + b s_ddot_pred with c from speed_rate on the predecessor's jerk
        without its s_ddot term and b = chain_coefficient; own jerk = jerk(w_dot, 0) + R e1 s_ddot.
    age >= 1
        follower_update on the predecessor's kinematics, propagated by its age with its own rates
        (model.tick.propagate) if ``predictor``; own jerk = jerk(w_dot, s_ddot).

Agent 1 uses the leader's LeaderCmdMsg of the same tick (the operator command is never stale);
its own jerk takes the chain form when the simulation's does (lag 0 or tick 0, n_uavs > 1).

Predecessor messages wait in ``AgentState.inbox`` (ascending tick; of those older than the
current ``needed`` tick only the newest stays). Receiver policy (agent/main.py "Gaps" and
"Faults"): the input of tick k is whatever the link holds at k (with a faults file, its seeded
transform: common/faulty_bus.py; :func:`held_input`), of any tick <= k: its age k - tick enters
exactly as above (age 0: the chain form; else follower_update, propagated by its age if the
policy is ``propagate``: model.tick.make_context sets ``predictor``), and past
``staleness_ticks`` the follower flies safe flight (model/safe_flight.py) as the simulation's
``vnf_rates`` does: :func:`held_vnf_update`. Agent 1 then uses the held leader command of its
tick (u_user of that time, as the simulation's agent 1 holds it), or safe flight if the leader
is gone (agent/main.py decides, from the physical age of its newest command).

A VnfMsg carries the sender's w_dot and s_ddot but not u_LI_dot, theta_dot: the follower never
needs the predecessor's roll-law states (only p, R, s, s_dot, w and their rates), so they are
propagated with zero rates, which leaves every quantity the follower uses exact.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np
from platoon.common.wire import LeaderCmdMsg, UavCmdMsg, UavStateMsg, VnfMsg, decode, encode
from platoon.model import law
from platoon.model.faults import Faults
from platoon.model.scenario import Scenario, load_scenario
from platoon.model.states import VnfRates, VnfState
from platoon.model.tick import SimState, initial_state, make_context, propagate
from platoon.model.tick import warm_up as tick_warm_up
from platoon.model.vnf import rates_of

INBOX_CAPACITY = 1024  # predecessor messages held at most; beyond, the oldest is dropped
HOLD_TICKS = 10  # over a gap, a VNF's rates are held this long, then its twist (coast)

PredecessorMsg = VnfMsg | LeaderCmdMsg


@dataclass(frozen=True, slots=True, kw_only=True)
class AgentParams:
    """The scenario-derived constants of agent j."""

    j: int  # UAV / VNF index, 1 = head
    n_uavs: int
    n_ticks: int  # the run's last tick
    dt: float  # [s]
    lag: int  # age in ticks of the predecessor message a follower uses (0: same tick)
    predictor: bool  # propagate a stale predecessor message by its age
    compensation: str = "rates"  # the stale jerk fed forward (model/delay_compensation.py)
    l: np.ndarray  # (1, 3) l_j-1, the predecessor's place seen from N_j in {N_j} [m] (followers)
    G: law.VnfLaw  # the VNF layer's gains, g, the operator scales
    L: law.LocalLaw  # the local layer's gains, the airframe, the estimated coefficients
    staleness_ticks: int = 10**9  # older predecessor data than this: safe flight

    @property
    def is_head(self) -> bool:
        return self.j == 1


def agent_params(scenario: Scenario, j: int, faults: Faults | None = None) -> AgentParams:
    """The constants of agent j (1 <= j <= n_uavs, else ValueError). With ``faults`` the
    receiver policy is the simulation's (model.tick.make_context: the faults file's
    ``[receiver]``, else ``information.predictor``), and a faults file the simulation refuses
    for this scenario is a ScenarioError here too."""
    if isinstance(j, bool) or not isinstance(j, int) or not 1 <= j <= scenario.n_uavs:
        raise ValueError(f"agent index must be in 1..{scenario.n_uavs}, got {j!r}")
    info = scenario.information
    offsets = np.asarray(scenario.offsets, dtype=float).reshape(-1, 3)
    predictor, staleness = info.predictor, 10**9
    if faults is not None:
        ctx = make_context(scenario, faults)
        predictor, staleness = ctx.propagate, ctx.staleness_ticks
    return AgentParams(
        j=j,
        n_uavs=scenario.n_uavs,
        n_ticks=scenario.n_ticks,
        dt=scenario.dt,
        lag=(1 if info.pattern == "previous-tick" else 0) + info.link_delay_ticks,
        predictor=predictor,
        compensation=info.compensation,
        staleness_ticks=staleness,
        l=offsets[j - 2 : j - 1].copy() if j >= 2 else np.zeros((1, 3)),
        G=law.vnf_law(scenario.vnf_gains, scenario.airframe.g, scenario.operator.scale),
        L=law.local_law(scenario.local_gains, scenario.airframe, scenario.estimated_aero),
    )


@dataclass(frozen=True, slots=True, kw_only=True)
class AgentState:
    """Everything agent j carries from one tick to the next, at the start of tick ``tick``."""

    tick: int
    vnf: VnfState  # (1) N_j
    s_ref: np.ndarray | None  # (1,) the leader's reference forward speed [m/s]; agent 1 only
    inbox: tuple[PredecessorMsg, ...]  # accepted predecessor messages not yet used, by tick
    rates: VnfRates | None  # (1) rates of the last computed tick (propagation over a gap)


def initial_agent_state(params: AgentParams, platoon: SimState) -> AgentState:
    """Agent j's rows of the platoon's initial state (model.tick.initial_state)."""
    i = params.j - 1
    return AgentState(
        tick=platoon.tick,
        vnf=platoon.vnf.take(slice(i, i + 1)),
        s_ref=platoon.s_ref.copy() if params.is_head else None,
        inbox=(),
        rates=None,
    )


def initial_agent_state_of(scenario: Scenario, j: int) -> AgentState:
    """:func:`initial_agent_state` straight from a scenario."""
    return initial_agent_state(
        agent_params(scenario, j), initial_state(scenario, make_context(scenario))
    )


# ---------------------------------------------------------------------------------------------
# Wire <-> state


def vnf_state_of(msg: VnfMsg) -> VnfState:
    """The (1)-row VnfState a VnfMsg carries, in arrays of its own (a decoded message's are
    read-only views; an agent state built from them, at a rejoin, would hand agent.kernel a
    read-only array type it has not compiled for, and compiling it then stalls the agent)."""
    return _vnf_row(msg.p, msg.R, msg.s, msg.s_dot, msg.w, msg.u_LI, msg.theta)


def _vnf_row(
    p: np.ndarray, R: np.ndarray, s: float, s_dot: float, w: np.ndarray, u_LI: float, theta: float
) -> VnfState:
    """A (1)-row VnfState of one VNF's values, in new arrays."""
    return VnfState(
        p=np.array(p, dtype=float).reshape(1, 3),
        R=np.array(R, dtype=float).reshape(1, 3, 3),
        s=np.array([s], dtype=float),
        s_dot=np.array([s_dot], dtype=float),
        w=np.array(w, dtype=float).reshape(1, 3),
        u_LI=np.array([u_LI], dtype=float),
        theta=np.array([theta], dtype=float),
    )


def vnf_rates_of(msg: VnfMsg) -> VnfRates:
    """The rates a VnfMsg carries; u_LI_dot and theta_dot are not on the wire (zero here)."""
    return VnfRates(
        w_dot=np.asarray(msg.w_dot, dtype=float).reshape(1, 3),
        s_ddot=np.array([msg.s_ddot]),
        u_LI_dot=np.zeros(1),
        theta_dot=np.zeros(1),
    )


def vnf_message(j: int, tick: int, dt: float, x: VnfState, rates: VnfRates) -> VnfMsg:
    """VnfMsg of VNF j at a tick: its state and its rates."""
    return VnfMsg(
        j=j,
        tick=tick,
        t=tick * dt,
        p=x.p[0],
        R=x.R[0],
        s=float(x.s[0]),
        s_dot=float(x.s_dot[0]),
        w=x.w[0],
        w_dot=rates.w_dot[0],
        s_ddot=float(rates.s_ddot[0]),
        u_LI=float(x.u_LI[0]),
        theta=float(x.theta[0]),
    )


# ---------------------------------------------------------------------------------------------
# The inbox of predecessor messages


def needed_tick(params: AgentParams, k: int) -> int:
    """Tick of the predecessor message agent j uses at tick k: k for agent 1 (the operator),
    max(k - lag, 0) for a follower."""
    return k if params.is_head else max(k - params.lag, 0)


def buffer_input(state: AgentState, msg: PredecessorMsg) -> tuple[AgentState, int]:
    """The state with an accepted predecessor message appended to the inbox (the caller's
    LinkGuard has checked sender and order), and how many old messages the capacity dropped."""
    inbox = state.inbox + (msg,)
    dropped = max(len(inbox) - INBOX_CAPACITY, 0)
    return replace(state, inbox=inbox[dropped:]), dropped


def held_input(state: AgentState, params: AgentParams) -> PredecessorMsg | None:
    """The message the link holds at tick ``state.tick``: the newest delivered one not after
    the tick the pattern needs, or None."""
    held, lo = None, needed_tick(params, state.tick)
    for msg in state.inbox:
        if msg.tick > lo:
            break
        held = msg
    return held


def _prune(inbox: tuple[PredecessorMsg, ...], keep_from: int) -> tuple[PredecessorMsg, ...]:
    """The inbox without the messages older than ``keep_from`` but the newest of them (it is
    what the link holds until a newer one is delivered)."""
    newer = tuple(m for m in inbox if m.tick >= keep_from)
    older = [m for m in inbox if m.tick < keep_from]
    return tuple(older[-1:]) + newer


# ---------------------------------------------------------------------------------------------
# One tick


@dataclass(frozen=True, slots=True, kw_only=True)
class VnfUpdate:
    """What the VNF layer computes at tick k; the local layer and the Euler step use it."""

    msg: VnfMsg  # the VnfMsg of tick k (state and rates)
    rates: VnfRates  # (1)
    p_dot: np.ndarray  # (1, 3) the VNF's velocity
    p_ddot: np.ndarray  # (1, 3) its acceleration
    p_dddot: np.ndarray  # (1, 3) its jerk
    s_ref_next: np.ndarray | None  # (1,) agent 1's reference speed at tick k + 1


def vnf_update(state: AgentState, pred: PredecessorMsg, params: AgentParams) -> VnfUpdate:
    """The VNF layer of tick ``state.tick``: the rates of N_j (Sec. II; agent 1: Sec. IV) from
    the predecessor input of the tick the pattern needs (agent 1: the leader's command of this
    tick), and its kinematics. Needs no measurement, so an agent publishes its VnfMsg (what its
    follower waits for) before it runs the local layer."""
    k = state.tick
    if not needed_tick(params, k) <= pred.tick <= k:
        raise ValueError(f"agent {params.j} at tick {k} cannot use a predecessor tick {pred.tick}")
    return _vnf_update(state, pred, params)


def _vnf_update(state: AgentState, pred: PredecessorMsg, params: AgentParams) -> VnfUpdate:
    k = state.tick
    x = state.vnf
    s_ref = state.s_ref
    if params.is_head:
        if not isinstance(pred, LeaderCmdMsg) or s_ref is None:
            raise TypeError("agent 1 needs the leader's LeaderCmdMsg and its s_ref")
        chain_form = params.n_uavs > 1 and (params.lag == 0 or k == 0)  # the simulation's
        out = law.head_layer(*_vnf_args(x), float(s_ref[0]), pred.u, pred.u_dot, chain_form,
                             params.G)  # fmt: skip
        s_ref = s_ref + params.dt * out[15:16]
    elif not isinstance(pred, VnfMsg):
        raise TypeError(f"agent {params.j} needs its predecessor's VnfMsg")
    else:
        out = law.follower_layer(
            *_vnf_args(x), pred.p, pred.R, pred.s, pred.s_dot, pred.w, pred.w_dot, pred.s_ddot,
            k - pred.tick, params.predictor, params.compensation == "rates", params.dt,
            params.l[0], params.G,
        )  # fmt: skip
    return _update(params, k, x, out, s_ref)


def _update(
    params: AgentParams, k: int, x: VnfState, out: np.ndarray, s_ref: np.ndarray | None
) -> VnfUpdate:
    rates = rates_of(out[None])
    return VnfUpdate(
        msg=vnf_message(params.j, k, params.dt, x, rates),
        rates=rates,
        p_dot=out[6:9],
        p_ddot=out[9:12],
        p_dddot=out[12:15],
        s_ref_next=s_ref,
    )


def _vnf_args(x: VnfState) -> tuple:
    """VNF x (one row) as the law takes it: p, R, s, s_dot, w, u_LI, theta."""
    return (x.p[0], x.R[0], float(x.s[0]), float(x.s_dot[0]), x.w[0], float(x.u_LI[0]),
            float(x.theta[0]))  # fmt: skip


def held_vnf_update(
    state: AgentState, pred: PredecessorMsg | None, params: AgentParams, *, safe: bool
) -> VnfUpdate:
    """The VNF layer of tick ``state.tick`` under a receiver policy (a faults file): ``pred`` is
    the message the link holds, of any tick <= k (None: nothing usable), used at its age
    exactly as the simulation does (:func:`vnf_update`'s arithmetic); ``safe`` (or no ``pred``)
    flies safe flight instead (model.safe_flight.safe_flight_update: level, constant speed),
    the simulation's fallback past the staleness limit. Agent 1 in safe flight holds s_ref."""
    k = state.tick
    if pred is not None and not pred.tick <= k:
        raise ValueError(f"agent {params.j} at tick {k} cannot use a predecessor tick {pred.tick}")
    if pred is None or safe:  # law.safe_layer: the simulation's fallback rows
        out = law.safe_layer(*_vnf_args(state.vnf)[1:], params.G)
        return _update(params, k, state.vnf, out, state.s_ref)
    return _vnf_update(state, pred, params)


def follower_safe(params: AgentParams, k: int, pred: PredecessorMsg | None) -> bool:
    """A follower flies safe flight at tick k if its held predecessor data is older than the
    staleness limit (or it has none), as model.tick.vnf_rates decides."""
    return pred is None or k - pred.tick > params.staleness_ticks


def local_command(
    state: AgentState,
    update: VnfUpdate,
    meas_msg: UavStateMsg,
    params: AgentParams,
    *,
    held: bool = False,
) -> UavCmdMsg:
    """The local control layer (21)-(27) of UAV j at tick ``state.tick``: its command from its
    measurement and its VNF's kinematics. ``held``: the measurement may be an older one (the
    one a faulty state link holds), as the simulation's agents control with it."""
    k = state.tick
    if meas_msg.j != params.j or (meas_msg.tick > k if held else meas_msg.tick != k):
        raise ValueError(
            f"agent {params.j} at tick {k} got the state of {meas_msg.j}@{meas_msg.tick}"
        )
    x, m = state.vnf, meas_msg
    u = law.local_layer(
        x.p[0], update.p_dot, update.p_ddot, update.p_dddot, x.R[0], x.w[0],
        m.p, m.R, m.p_dot, m.p_ddot, m.v_w, m.v_w_dot, params.L,
    )  # fmt: skip
    return UavCmdMsg(j=params.j, tick=k, f_t_dot=float(u[0]), omega_B=u[1:])


def advance(state: AgentState, update: VnfUpdate, params: AgentParams) -> AgentState:
    """The Euler step of the VNF (model.vnf.step) and of s_ref: the state of tick k + 1."""
    k = state.tick
    return AgentState(
        tick=k + 1,
        vnf=_step(state.vnf, update.rates, params),
        s_ref=update.s_ref_next,
        inbox=_prune(state.inbox, needed_tick(params, k + 1)),
        rates=update.rates,
    )


def _step(x: VnfState, rates: VnfRates, params: AgentParams) -> VnfState:
    """model.vnf.step of the one row (law.step)."""
    return _vnf_row(*law.step(
        *_vnf_args(x), rates.w_dot[0], float(rates.s_ddot[0]), float(rates.u_LI_dot[0]),
        float(rates.theta_dot[0]), params.dt,
    ))  # fmt: skip


def agent_step(
    state: AgentState, meas_msg: UavStateMsg, pred: PredecessorMsg, params: AgentParams
) -> tuple[VnfMsg, UavCmdMsg, AgentState]:
    """Tick ``state.tick`` of agent j: :func:`vnf_update`, :func:`local_command`,
    :func:`advance`. Returns (VnfMsg, UavCmdMsg, next state)."""
    update = vnf_update(state, pred, params)
    cmd = local_command(state, update, meas_msg, params)
    return update.msg, cmd, advance(state, update, params)


def warm_up(params: AgentParams, state: AgentState) -> None:
    """Throw-away ticks on made-up inputs (both forms of the update), so that first-call costs
    are paid before tick 0 instead of in it (the kernel's compilation or cache load included:
    the inputs go through the wire, so they have the types a run's messages have). Pure:
    nothing is kept."""
    x = state.vnf
    meas = UavStateMsg(
        j=params.j,
        tick=0,
        t=0.0,
        p=x.p[0],
        R=x.R[0],
        p_dot=x.R[0][:, 0] * x.s[0],
        p_ddot=np.zeros(3),
        f_t=0.0,
        v_w=np.zeros(3),
        v_w_dot=np.zeros(3),
    )
    meas = decode(encode(meas))
    if params.is_head:
        cmd = decode(encode(LeaderCmdMsg(tick=0, t=0.0, u=np.zeros(3), u_dot=np.zeros(3))))
        agent_step(replace(state, tick=0, s_ref=x.s[:1].copy()), meas, cmd, params)
        return
    pred = decode(encode(vnf_message(params.j - 1, 0, params.dt, x, _zero_rates())))
    agent_step(replace(state, tick=0), meas, pred, params)  # age 0: the chain form
    one = replace(meas, tick=1)
    agent_step(replace(state, tick=1), one, pred, replace(params, lag=1))  # age 1
    agent_step(replace(state, tick=1), one, pred, replace(params, lag=1, predictor=True))


def kernel_warm_up() -> None:
    """Compile model/law.py's entry points, or load them from numba's cache, on the argument
    types of a run: :func:`warm_up` of a head and of a follower of the paper scenario, and a few
    ticks of the per-tick model in both information patterns (model.tick.warm_up)."""
    sc = load_scenario("paper")
    platoon = initial_state(sc, make_context(sc))
    for j in (1, 2):
        params = agent_params(sc, j)
        warm_up(params, initial_agent_state(params, platoon))
    tick_warm_up()


def compile_all() -> float:
    """Compile (or load from the cache) every entry point on the argument types an agent and the
    simulation pass them (:func:`kernel_warm_up`), unless the law runs uncompiled
    (NUMBA_DISABLE_JIT=1). A supervisor calls it before it starts its agents: the first run on a
    machine compiles for about 20 s here, later runs load the cache in well under a second.
    Returns the seconds it took."""
    if law.jit_disabled():
        return 0.0
    t0 = time.perf_counter()
    kernel_warm_up()
    return time.perf_counter() - t0


# ---------------------------------------------------------------------------------------------
# Gaps and rejoining


def _zero_rates() -> VnfRates:
    return VnfRates(
        w_dot=np.zeros((1, 3)), s_ddot=np.zeros(1), u_LI_dot=np.zeros(1), theta_dot=np.zeros(1)
    )


def coast(x: VnfState, rates: VnfRates | None, ticks: int, dt: float) -> VnfState:
    """A VNF carried over a gap of ``ticks`` ticks without inputs: Euler steps with its own
    ``rates`` held for the first HOLD_TICKS ticks (model.tick.propagate, the short-delay
    predictor: its first tick is exactly the step the VNF would have taken), then with zero
    rates, holding its twist (w, s_dot) instead. Held rates are the better guess for a few
    ticks, but over a long gap they let w drift by w_dot per second; coasting keeps the frames
    of a stalled string together (agent/main.py, "Rejoin"). No rates: coast from the start."""
    held = min(ticks, HOLD_TICKS) if rates is not None else 0
    if held > 0:
        x = propagate(x, rates, held, dt)
    return propagate(x, _zero_rates(), max(ticks - held, 0), dt)


def vnf_from_measurement(meas_msg: UavStateMsg) -> VnfState:
    """A VNF placed on its UAV: p_N = p_B, speed s = |p_B_dot|, R_N with e1 along p_B_dot and e2
    the UAV's right wing made orthogonal to it (so e = 0 and e_dot = 0 at once; constraint (2)
    holds), no rates, roll-law states zero."""
    v = np.asarray(meas_msg.p_dot, dtype=float)
    speed = float(np.linalg.norm(v))
    R_B = np.asarray(meas_msg.R, dtype=float)
    if speed < 1e-6:
        R = R_B.copy()
    else:
        e1 = v / speed
        e2 = R_B[:, 1] - (R_B[:, 1] @ e1) * e1
        n2 = float(np.linalg.norm(e2))
        if n2 < 1e-6:  # flying along the wing: any e2 orthogonal to e1
            e2 = np.cross(e1, R_B[:, 2])
            n2 = float(np.linalg.norm(e2))
        e2 = e2 / n2
        R = np.stack((e1, e2, np.cross(e1, e2)), axis=1)
    return _vnf_row(meas_msg.p, R, speed, 0.0, np.zeros(3), 0.0, 0.0)


def rejoin_state(
    params: AgentParams,
    meas_msg: UavStateMsg,
    last: VnfMsg | None,
    max_age_ticks: int,
) -> tuple[AgentState, str]:
    """The state of an agent restarting at the tick of its first airframe state ``meas_msg``.

    ``last``: the agent's own last VnfMsg before it went down (from the last-value cache), if
    any. If it is older than the current tick by at most ``max_age_ticks``, the VNF continues
    from it, carried to the current tick by :func:`coast`, so the followers see a continuous
    predecessor; otherwise it starts on the UAV (:func:`vnf_from_measurement`). Agent 1's s_ref
    starts at the VNF's speed (s_ref is not on the wire). Returns (state, how)."""
    k = meas_msg.tick
    if last is not None and last.j == params.j and 0 <= k - last.tick <= max_age_ticks:
        rates = vnf_rates_of(last)
        vnf = coast(vnf_state_of(last), rates, k - last.tick, params.dt)
        how = f"continued from its VnfMsg of tick {last.tick} ({k - last.tick} ticks old)"
    else:
        vnf, rates = vnf_from_measurement(meas_msg), None
        why = "none cached" if last is None else f"the cached one is of tick {last.tick}"
        how = f"placed on its UAV ({why})"
    state = AgentState(
        tick=k,
        vnf=vnf,
        s_ref=vnf.s[:1].copy() if params.is_head else None,
        inbox=(),
        rates=rates,
    )
    return state, how
