"""Delay compensation of a follower's stale predecessor message that stays string-stable.

A follower N_j+1 whose predecessor's message is ``a`` ticks old (``information.link_delay_ticks``,
the ``previous-tick`` pattern, a faulty link) carries it forward by its age with the sender's own
Euler kinematics and its rates held (``model.tick.propagate``, the predictor). That removes the
bias a stale message puts on the gap (``V a dt``, 0.15 m at one tick). It then feeds the
follower's laws (16)-(18) the predecessor's kinematics p, p_dot, p_ddot and its jerk
p_dddot = jerk(w_dot, s_ddot), and the jerk is what breaks the string:

    information.compensation = "rates"   (the predictor as the paper's chain uses it) the jerk
        from the message's rates, ``a`` ticks old. In the chain (zero delay) the predecessor's
        jerk enters the speed law (18) with gain ~1 (model.vnf.chain_coefficient), which is what
        makes each follower replay its predecessor exactly; a jerk ``a`` ticks late, fed forward
        with the same gain, adds its delay at every link, and the transients grow down the string
        (bench/delay_compensation.py measures it on the paper's mission).
    information.compensation = "state"   the state propagated by its age exactly as above (so the
        bias is removed: in steady flight, straight or turning, the rates are zero and the
        propagated state is the predecessor's own), but no stale jerk fed forward: the follower's
        own feedback (16), (18) takes up the predecessor's changes of acceleration. Bounded down
        the 25-UAV string to 10 ticks of delay (0.1 s); unstable from about 15 ticks
        (STABLE_UP_TO_TICKS, measured with bench/delay_compensation.py).

Both are the same pure function of the message: :func:`fed_forward_rates` gives the rates whose
jerk the follower feeds forward, the propagation is model.tick.propagate.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np
from platoon.model.states import VnfRates


class Information(Protocol):
    """What :func:`information_warning` reads of model.scenario.InformationConfig (which
    imports this module, so it is not imported here)."""

    pattern: str
    predictor: bool
    link_delay_ticks: int
    compensation: str


COMPENSATIONS = ("rates", "state")
"""The values of ``information.compensation`` (module docstring)."""

STABLE_UP_TO_TICKS = {"rates": 2, "state": 10}
"""The largest link age [ticks] at which each compensation was measured bounded down the paper's
25-UAV string (bench/delay_compensation.py: max |e| after 5 s under 1 m, no divergence); the
next measured delays (5 and 15 ticks) grow down the string or diverge."""


def fed_forward_rates(rates: VnfRates, ages: np.ndarray | int, compensation: str) -> VnfRates:
    """The predecessor's rates whose jerk p_dddot = jerk(w_dot, s_ddot) a follower feeds forward
    into (16)-(18), for messages ``ages`` ticks old (n,) or one age.

    "rates": the message's own. "state": w_dot and s_ddot zero in every row whose message is
    stale (age > 0), so no jerk older than the tick is fed forward; a same-tick row keeps its
    own. u_LI_dot and theta_dot are kept (the follower's laws do not read them)."""
    if compensation == "rates":
        return rates
    if compensation != "state":
        raise ValueError(
            f"information.compensation: must be one of {', '.join(map(repr, COMPENSATIONS))} "
            f"(got {compensation!r})"
        )
    stale = np.broadcast_to(np.asarray(ages) > 0, rates.s_ddot.shape)
    return VnfRates(
        w_dot=np.where(stale[:, None], 0.0, rates.w_dot),
        s_ddot=np.where(stale, 0.0, rates.s_ddot),
        u_LI_dot=rates.u_LI_dot,
        theta_dot=rates.theta_dot,
    )


def information_warning(info: Information) -> str | None:
    """:func:`delay_warning` for a scenario's ``information`` (model.scenario.InformationConfig):
    its links are ``link_delay_ticks`` old, one more with the ``previous-tick`` pattern."""
    lag = (1 if info.pattern == "previous-tick" else 0) + info.link_delay_ticks
    return delay_warning(lag, info.predictor, info.compensation)


def delay_warning(lag: int, predictor: bool, compensation: str) -> str | None:
    """A one-line warning if followers compensate messages ``lag`` ticks old with a
    compensation that was measured to become string-unstable below that age; else None."""
    limit = STABLE_UP_TO_TICKS.get(compensation)
    if not predictor or lag <= 1 or limit is None or lag <= limit:
        return None
    better = [c for c, n in STABLE_UP_TO_TICKS.items() if n >= lag]
    hint = (
        f"; information.compensation = {better[0]!r} holds to {STABLE_UP_TO_TICKS[better[0]]}"
        if better
        else "; no compensation here was measured to hold at this delay"
    )
    return (
        f"warning: information.compensation = {compensation!r} with links {lag} ticks old: "
        f"measured string-stable only up to {limit} ticks (model/delay_compensation.py), "
        f"transients may grow down the platoon{hint}"
    )
