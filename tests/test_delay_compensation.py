"""Delay compensation (model/delay_compensation.py): the string-stable "state" compensation
holds a 25-UAV platoon at 10 ticks of delay inside the flight envelope, where the predictor that
feeds the stale rates forward ("rates") diverges; the one-tick bias is still removed."""

from __future__ import annotations

import numpy as np
import pytest
from platoon.model.delay_compensation import delay_warning, fed_forward_rates
from platoon.model.envelope import report
from platoon.model.scenario import ScenarioError, load_scenario
from platoon.model.states import VnfRates
from platoon.tools.metrics import compute_metrics
from platoon.tools.simulation import run


def _rates(n: int) -> VnfRates:
    rng = np.random.default_rng(0)
    return VnfRates(
        w_dot=rng.normal(size=(n, 3)),
        s_ddot=rng.normal(size=n),
        u_LI_dot=rng.normal(size=n),
        theta_dot=rng.normal(size=n),
    )


def test_state_compensation_feeds_no_stale_jerk_forward():
    r = _rates(3)
    assert fed_forward_rates(r, np.array([0, 2, 5]), "rates") is r
    out = fed_forward_rates(r, np.array([0, 2, 5]), "state")
    np.testing.assert_array_equal(out.w_dot[0], r.w_dot[0])  # a same-tick row keeps its own
    assert out.s_ddot[0] == r.s_ddot[0]
    assert not out.w_dot[1:].any() and not out.s_ddot[1:].any()
    np.testing.assert_array_equal(out.u_LI_dot, r.u_LI_dot)
    assert not fed_forward_rates(_rates(1), 3, "state").s_ddot.any()
    with pytest.raises(ValueError, match="information.compensation"):
        fed_forward_rates(r, 1, "bogus")
    with pytest.raises(ScenarioError, match=r"^information.compensation: must be one of"):
        load_scenario("paper", ['information.compensation="bogus"'])


def test_warning_beyond_the_measured_stable_delay():
    assert delay_warning(10, True, "state") is None
    assert delay_warning(1, True, "rates") is None
    assert delay_warning(20, False, "rates") is None  # no predictor: nothing compensated
    w = delay_warning(5, True, "rates")
    assert w is not None and "'state' holds to 10" in w
    assert "no compensation" in (delay_warning(15, True, "state") or "")


# 25 UAVs of the paper at 10 ticks (0.1 s) of delay on every link, 15 s: the random 1 m initial
# errors of Sec. IV, then a gentle level coordinated turn (heading rate 0.1 rad/s, 8.7 deg of
# bank) from 5 s on. At zero delay the mission is inside the flight envelope from 5 s on.
MISSION = [
    "duration=15.0",
    "operator.segments=[{start=5.0, end=15.0, ramp=2.0, u=[0.0, 0.09885, -0.01512]}]",
    "information.predictor=true",
]


def _flown(*overrides: str):
    sc = load_scenario("paper", [*MISSION, *overrides])
    with np.errstate(over="ignore", invalid="ignore"):
        res = run(sc, record=False)
    m = compute_metrics(res.stats, duration=sc.duration, wall_s=res.wall_s)
    late = res.stats.t >= 5.0
    e_after = float(res.stats.e_max[late].max()) if late.any() else None
    return m, report(res.envelope, sc.envelope, sc.dt), e_after


def test_state_compensation_holds_25_uavs_at_10_ticks_where_the_predictor_diverges():
    m, env, e_after = _flown("information.link_delay_ticks=10", 'information.compensation="state"')
    assert not m["diverged"]
    assert env["inside_after"], env["after"]
    assert e_after is not None and e_after < 1.0
    # the predictor as it was, same mission, same delay: the string blows up in the transient
    m, env, e_after = _flown("information.link_delay_ticks=10", 'information.compensation="rates"')
    assert m["diverged"] or not env["inside_after"] or not (e_after is not None and e_after < 1.0)
    assert m["diverged"] and m["diverged_at_s"] < 5.0


def test_state_compensation_still_removes_the_one_tick_bias():
    """Straight and level from an exact formation (no initial errors): the previous-tick pattern
    opens every gap towards V dt = 0.15 m without the predictor (at k_h = 0.5 1/s: 0.12 m by
    3 s); with it, not at all."""
    level = [
        "operator.segments=[]",
        "duration=3",
        "n_uavs=5",
        "initial.formation_error=0.0",
        "initial.tracking_error=0.0",
        "information.pattern=previous-tick",
    ]
    bare = load_scenario("paper", level)
    assert np.linalg.norm(run(bare).recording.h[-1], axis=1).min() > 0.05
    sc = load_scenario(
        "paper", [*level, "information.predictor=true", 'information.compensation="state"']
    )
    assert np.linalg.norm(run(sc).recording.h[-1], axis=1).max() < 1e-6
