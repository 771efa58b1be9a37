"""The messages an in-process simulation would put on the bus, tick by tick: what the world,
the leader and the agents of a distributed run publish (common/keys.py, common/wire.py), made
from model/tick.py so a test or benchmark can drive the monitor without the real roles and
compare its recording with the simulation's own Recording.

Per tick k, in the order the roles publish: the world's TickMsg and every UavStateMsg j (the
measurement of model.tick.step), the leader's LeaderCmdMsg, every VnfMsg j (state at tick k and
its rates) and every UavCmdMsg j; after the last tick the world's ``end`` event.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np
from platoon.common import keys, wire
from platoon.common.roles import world_ended_key, world_tick_key
from platoon.model.dynamics import measure
from platoon.model.operator import command as operator_command
from platoon.model.scenario import Scenario
from platoon.model.states import VnfRates, VnfState
from platoon.model.tick import SimState, TickOutput, initial_state, make_context, step
from platoon.model.wind import wind_velocity

Payloads = list[tuple[str, bytes]]


@dataclass(frozen=True, slots=True, kw_only=True)
class TickMessages:
    tick: int
    t: float
    messages: Payloads  # (key, encoded message), in publishing order


def sim_messages(
    scenario: Scenario, run: str, *, n_ticks: int | None = None
) -> Iterator[TickMessages]:
    """The messages of ticks 0 .. n_ticks (default the scenario's last tick), one TickMessages
    per tick, then a final TickMessages (tick = last + 1) holding only the world's end event."""
    sc = scenario
    ctx = make_context(sc)
    state: SimState = initial_state(sc, ctx)
    last = sc.n_ticks if n_ticks is None else min(n_ticks, sc.n_ticks)
    for k in range(last + 1):
        t = k * sc.dt
        u, u_dot = operator_command(ctx.operator, t)
        v_w, v_w_dot = wind_velocity(ctx.wind, state.wind)
        meas = measure(state.uav, v_w, v_w_dot, sc.airframe, sc.true_aero)
        nxt, out = step(state, ctx)
        leader = wire.LeaderCmdMsg(
            tick=k, t=t, u=np.asarray(u, float), u_dot=np.asarray(u_dot, float)
        )
        msgs: Payloads = [(world_tick_key(run), wire.encode(wire.TickMsg(tick=k, t=t)))]
        msgs += _keyed(keys.uav_state, run, wire.state_messages(meas, k, t))
        msgs.append((keys.leader_cmd(run), wire.encode(leader)))
        msgs += _keyed(keys.vnf, run, _vnfs(k, t, state.vnf, out.rates))
        msgs += _keyed(keys.uav_cmd, run, _commands(k, out))
        yield TickMessages(tick=k, t=t, messages=msgs)
        state = nxt
    end = wire.EventMsg(
        tick=last, t=last * sc.dt, source="world", kind="end", detail=f"tick {last} was the last"
    )
    yield TickMessages(
        tick=last + 1, t=(last + 1) * sc.dt, messages=[(world_ended_key(run), wire.encode(end))]
    )


def _keyed(key: Callable[[str, int], str], run: str, msgs: list) -> Payloads:
    """(the key of each message's UAV j, the encoded message)."""
    return [(key(run, m.j), wire.encode(m)) for m in msgs]


def _vnfs(k: int, t: float, x: VnfState, r: VnfRates) -> list[wire.VnfMsg]:
    """Agent j's VnfMsg of tick k: the VNF's state at k and its rates."""
    return [
        wire.VnfMsg(
            j=i + 1,
            tick=k,
            t=t,
            p=x.p[i],
            R=x.R[i],
            s=float(x.s[i]),
            s_dot=float(x.s_dot[i]),
            w=x.w[i],
            w_dot=r.w_dot[i],
            s_ddot=float(r.s_ddot[i]),
            u_LI=float(x.u_LI[i]),
            theta=float(x.theta[i]),
        )
        for i in range(len(x.p))
    ]


def _commands(k: int, out: TickOutput) -> list[wire.UavCmdMsg]:
    """Agent j's UavCmdMsg of tick k."""
    return [
        wire.UavCmdMsg(j=i + 1, tick=k, f_t_dot=float(out.f_t_dot[i]), omega_B=out.omega_B[i])
        for i in range(len(out.omega_B))
    ]
