"""Sideslip as the air sees it: the recorded ``v_side`` is the sideways component of the
air-relative velocity v = R_B^T (p_B_dot - v_w), the one the aerodynamics act on; the inertial
body velocity v_B = R_B^T p_B_dot is recorded beside it (``v_body``)."""

from __future__ import annotations

import numpy as np
from platoon.model.dynamics import body_force
from platoon.model.scenario import load_scenario
from platoon.model.states import AirframeState
from platoon.model.tick import make_context
from platoon.model.wind import wind_initial, wind_step, wind_velocity
from platoon.tools.simulation import run


def test_air_relative_side_velocity_is_the_one_the_aerodynamics_see():
    """In a 3 m/s crosswind with turbulence, v_side equals the v2 that the airframe's own side
    force f_Y = -0.5 rho A Cb_Y |v| v2 (Sec. IV) was computed from, at every tick and UAV; the
    inertial body velocity's side component is not it."""
    sc = load_scenario(
        "paper",
        [
            "n_uavs=3",
            "duration=4.0",
            "wind.constant=[0.0, 3.0, 0.0]",
            "wind.turbulence_sigma=1.0",
            "operator.segments=[{start=0.5, end=4.0, ramp=1.0, u=[0.0, 0.4, 0.0]}]",
        ],
    )
    rec = run(sc).recording
    ctx = make_context(sc)
    wind = wind_initial(ctx.wind, sc.n_uavs)
    af, aero = sc.airframe, sc.true_aero
    k_side = 0.5 * af.rho * af.wing_area * aero.Cb_Y
    gap = 0.0
    for r in range(rec.n_rows):  # the world's wind at tick r: its own sequence, from the seed
        v_w, _ = wind_velocity(ctx.wind, wind)
        wind = wind_step(ctx.wind, wind)
        state = AirframeState(
            p=rec.uav_p[r], R=rec.uav_R[r], p_dot=rec.uav_p_dot[r], f_t=rec.uav_f_t[r]
        )
        f_Y = body_force(state, v_w, af, aero)[:, 1]  # f_t acts along e1 only: this is aero
        v2 = -f_Y / (k_side * rec.airspeed[r])
        np.testing.assert_allclose(rec.v_side[r], v2, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(rec.v_air[r][:, 1], rec.v_side[r], rtol=0, atol=0)
        np.testing.assert_allclose(
            rec.v_body[r], np.einsum("nji,nj->ni", rec.uav_R[r], rec.uav_p_dot[r]), atol=1e-12
        )
        gap = max(gap, float(np.abs(rec.v_body[r][:, 1] - v2).max()))
    assert gap > 1.0  # a 3 m/s crosswind: the inertial side velocity is another quantity
    np.testing.assert_allclose(np.sin(rec.beta), rec.v_side / rec.airspeed, atol=1e-12)


def test_no_sideslip_in_steady_straight_flight_with_the_wind_on_the_nose():
    """A single UAV flying north into a 5 m/s headwind (v_w = (-5, 0, 0) in NED), no command:
    once the initial errors have decayed, its air-relative velocity is straight along e1 (at
    15 + 5 m/s through the air) and v_side is zero."""
    sc = load_scenario(
        "paper",
        ["n_uavs=1", "duration=25.0", "wind.constant=[-5.0, 0.0, 0.0]", "operator.segments=[]"],
    )
    rec = run(sc).recording
    late = rec.t >= 20.0
    assert np.abs(rec.v_side[late]).max() < 1e-4
    assert np.abs(rec.beta[late]).max() < 1e-5
    assert np.abs(rec.airspeed[late] - 20.0).max() < 0.05
    assert np.abs(rec.v_body[late][..., 0] - 15.0).max() < 0.05
