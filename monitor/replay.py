"""The messages an in-process simulation would put on the bus, tick by tick: what the world,
the leader and the agents of a distributed run publish (common/keys.py, common/wire.py), made
from model/tick.py so a test or benchmark can drive the monitor without the real roles and
compare its recording with the simulation's own Recording.

Per tick k, in the order the roles publish: the world's TickMsg (if the wire has it) and every
UavStateMsg j (the measurement of model.tick.step), the leader's LeaderCmdMsg, every
VnfMsg j (state at tick k and its rates) and every UavCmdMsg j; after the last tick the world's
``end`` event.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
from platoon.common import keys, wire
from platoon.model.dynamics import measure
from platoon.model.operator import command as operator_command
from platoon.model.scenario import Scenario
from platoon.model.tick import SimState, initial_state, make_context, step
from platoon.model.wind import wind_velocity

Payloads = list[tuple[str, bytes]]


def tick_key(run: str) -> str:
    """``platoon/<run>/world/tick`` (common.roles.world_tick_key)."""
    return f"{keys.run_prefix(run)}/world/tick"


@dataclass(frozen=True, slots=True, kw_only=True)
class TickMessages:
    tick: int
    t: float
    messages: Payloads  # (key, encoded message), in publishing order


def _f(x) -> float:
    return float(x)


def sim_messages(
    scenario: Scenario, run: str, *, n_ticks: int | None = None
) -> Iterator[TickMessages]:
    """The messages of ticks 0 .. n_ticks (default the scenario's last tick), one TickMessages
    per tick, then a final TickMessages (tick = last + 1) holding only the world's end event."""
    sc = scenario
    ctx = make_context(sc)
    state: SimState = initial_state(sc, ctx)
    last = sc.n_ticks if n_ticks is None else min(n_ticks, sc.n_ticks)
    tick_msg = getattr(wire, "TickMsg", None)
    n = sc.n_uavs
    for k in range(last + 1):
        t = k * sc.dt
        u, u_dot = operator_command(ctx.operator, t)
        v_w, v_w_dot = wind_velocity(ctx.wind, state.wind)
        meas = measure(state.uav, v_w, v_w_dot, sc.airframe, sc.true_aero)
        nxt, out = step(state, ctx)
        x, r = state.vnf, out.rates
        msgs: Payloads = []
        if tick_msg is not None:
            msgs.append((tick_key(run), wire.encode(tick_msg(tick=k, t=t))))
        for i in range(n):
            j = i + 1
            msgs.append(
                (
                    keys.uav_state(run, j),
                    wire.encode(
                        wire.UavStateMsg(
                            j=j,
                            tick=k,
                            t=t,
                            p=meas.p[i],
                            R=meas.R[i],
                            p_dot=meas.p_dot[i],
                            p_ddot=meas.p_ddot[i],
                            f_t=_f(meas.f_t[i]),
                            v_w=meas.v_w[i],
                            v_w_dot=meas.v_w_dot[i],
                        )
                    ),
                )
            )
        msgs.append(
            (
                keys.leader_cmd(run),
                wire.encode(
                    wire.LeaderCmdMsg(
                        tick=k, t=t, u=np.asarray(u, float), u_dot=np.asarray(u_dot, float)
                    )
                ),
            )
        )
        for i in range(n):
            j = i + 1
            msgs.append(
                (
                    keys.vnf(run, j),
                    wire.encode(
                        wire.VnfMsg(
                            j=j,
                            tick=k,
                            t=t,
                            p=x.p[i],
                            R=x.R[i],
                            s=_f(x.s[i]),
                            s_dot=_f(x.s_dot[i]),
                            w=x.w[i],
                            w_dot=r.w_dot[i],
                            s_ddot=_f(r.s_ddot[i]),
                            u_LI=_f(x.u_LI[i]),
                            theta=_f(x.theta[i]),
                        )
                    ),
                )
            )
        for i in range(n):
            j = i + 1
            msgs.append(
                (
                    keys.uav_cmd(run, j),
                    wire.encode(
                        wire.UavCmdMsg(
                            j=j, tick=k, f_t_dot=_f(out.f_t_dot[i]), omega_B=out.omega_B[i]
                        )
                    ),
                )
            )
        yield TickMessages(tick=k, t=t, messages=msgs)
        state = nxt
    end = wire.EventMsg(
        tick=last, t=last * sc.dt, source="world", kind="end", detail=f"tick {last} was the last"
    )
    yield TickMessages(
        tick=last + 1, t=(last + 1) * sc.dt, messages=[(keys.events(run), wire.encode(end))]
    )
