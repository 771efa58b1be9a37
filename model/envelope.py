"""The flight envelope of the airframe: what each UAV flies, checked against the limits of a real
airframe of the paper's size, and the optional saturation of its commands.

The paper's model (Sec. III-A, IV) has linear aerodynamics and no limit on thrust or body rate, so
a run can "converge" while a UAV flies at 2 m/s with 88 deg angle of attack, or commands negative
thrust. This module says so. Per UAV and tick it computes

    airspeed  |v|,                v = R_B^T (p_B_dot - v_w)  the air-relative velocity in {B} [m/s]
    alpha     asin(v3 / |v|)      angle of attack [rad] (model.airframe.angle_of_attack)
    beta      asin(v2 / |v|)      sideslip [rad] (model.airframe.sideslip)
    f_t       thrust along e1 [N]
    |omega_B| body-rate magnitude [rad/s] of the command the agent sent (with limits.body_rate
              on the airframe flies it saturated: the check says what the law asked for)

and checks them against :class:`EnvelopeLimits` (scenario table ``[envelope]``). A violation is
reported per check: how many UAV-ticks, the first (tick, UAV, value) and the worst (tick, UAV,
value). Leaving the envelope is not divergence: the run goes on, and its outputs say where.

Saturation (:func:`limit_command`, scenario table ``[limits]``, off by default so the paper run is
unchanged): the world clips the thrust rate so that f_t stays in [thrust_min, thrust_max], and
scales the body rate down to |omega_B| <= body_rate_max. Every function is pure.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from platoon.model.airframe import angle_of_attack, sideslip
from platoon.model.states import AirframeCommand


@dataclass(frozen=True, slots=True, kw_only=True)
class EnvelopeLimits:
    """Limits of the airframe (scenario table ``[envelope]``). The defaults are for the paper's
    1.72 kg airframe (A = 0.285 m^2, rho = 1.22 kg/m^3, true coefficients of Sec. IV); where each
    comes from is on its line."""

    # Linear aerodynamics: C_Z = C0_Z + Ca_Z sin(alpha) is a thin-airfoil lift curve, which real
    # airfoils follow only up to about 10-15 deg before the flow separates (Anderson, Fundamentals
    # of Aerodynamics, Sec. 4.3; Beard & McLain, Small Unmanned Aircraft, Sec. 4.2, blend to a flat
    # plate past the stall angle). Nose down the linear range ends earlier on a cambered wing.
    alpha_min_deg: float = -10.0  # [deg]
    alpha_max_deg: float = 12.0  # [deg]
    # 1 g level stall speed sqrt(2 m g / (rho A C_L(alpha_max))) with the true C_Z of Sec. IV:
    # C_L(12 deg) = 0.1601 + 4.4851 sin(12 deg) = 1.093 -> 9.42 m/s.
    stall_airspeed: float = 9.4  # [m/s]
    # The side-force law C_Y = Cb_Y sin(beta) is linear: fits of small fixed wings hold to about
    # 15 deg of sideslip (Beard & McLain, Sec. 4.2, linear lateral coefficients about beta = 0).
    beta_max_deg: float = 15.0  # [deg]
    # A propeller pushes, it does not pull back: f_t >= 0. The largest thrust: a thrust-to-weight
    # ratio of 1 (m g = 1.72 * 9.81 = 16.9 N), the top of the 0.5-1 range of electric fixed wings
    # of this mass.
    thrust_min: float = 0.0  # [N]
    thrust_max: float = 16.9  # [N]
    # PX4's fixed-wing rate controller by default commands at most 90, 90 and 45 deg/s about the
    # body x, y and z axes (FW_ACRO_X_MAX, FW_ACRO_Y_MAX, FW_ACRO_Z_MAX, docs.px4.io, Acro mode);
    # the magnitude of that vector is 135 deg/s = 2.36 rad/s.
    body_rate_max: float = 2.36  # [rad/s]


@dataclass(frozen=True, slots=True, kw_only=True)
class LimitsConfig:
    """What the world enforces (scenario table ``[limits]``; both off by default)."""

    thrust: bool = False  # saturate f_t to [envelope.thrust_min, envelope.thrust_max]
    body_rate: bool = False  # scale omega_B down to |omega_B| <= envelope.body_rate_max


CHECKS = ("stall", "alpha", "beta", "thrust", "body_rate")
"""The envelope checks, in report order: airspeed below stall, angle of attack outside the linear
range, |sideslip| above its bound, thrust outside its range, body-rate magnitude above its bound."""

AFTER_S = 5.0
"""[s] The envelope is reported over the whole run and from here on: the end of the initial
transient (tools/metrics.py's ``transient`` window, 0-5 s)."""


def after_tick(dt: float) -> int:
    """The first tick of the ``after`` tally: t >= AFTER_S."""
    return int(round(AFTER_S / dt))


EXCESS_TOLERANCE = 1e-9
"""A value counts as outside its limit only beyond this (in the check's unit): a saturated
command lands on its bound to round-off (|omega_B| = 2.3600000000000003 for 2.36)."""

UNITS = {"stall": "m/s", "alpha": "deg", "beta": "deg", "thrust": "N", "body_rate": "rad/s"}


@dataclass(frozen=True, slots=True, kw_only=True)
class CheckTally:
    """The violations of one check over a run so far (UAV-ticks; UAVs numbered j = 1..N).

    ``first_*``: the earliest violating tick (its lowest UAV); ``worst_*``: the violation farthest
    outside the limit. Values in the check's unit (UNITS); the ticks are -1 and the values NaN
    while ``count`` is 0."""

    count: int = 0
    first_tick: int = -1
    first_uav: int = 0
    first_value: float = math.nan
    worst_tick: int = -1
    worst_uav: int = 0
    worst_value: float = math.nan
    worst_excess: float = -math.inf  # how far outside the limit (in the unit), for merging


NO_VIOLATION = CheckTally()


@dataclass(frozen=True, slots=True, kw_only=True)
class EnvelopeTally:
    """Every check's tally (CHECKS order) over all ticks, and over the ticks from ``from_tick``
    on (the run after its initial transient)."""

    from_tick: int
    run: tuple[CheckTally, ...] = (NO_VIOLATION,) * len(CHECKS)
    after: tuple[CheckTally, ...] = (NO_VIOLATION,) * len(CHECKS)


def envelope_quantities(
    v_air: np.ndarray, f_t: np.ndarray, omega_B: np.ndarray
) -> dict[str, np.ndarray]:
    """Per UAV (and tick) what the envelope checks, in CHECKS order and UNITS: airspeed [m/s],
    alpha and beta [deg], f_t [N], |omega_B| [rad/s]. ``v_air`` (..., 3) is the air-relative
    velocity R_B^T (p_B_dot - v_w) in {B}; ``f_t`` (...); ``omega_B`` (..., 3) in {B}."""
    return {
        "stall": np.linalg.norm(v_air, axis=-1),
        "alpha": np.degrees(angle_of_attack(v_air)),
        "beta": np.degrees(sideslip(v_air)),
        "thrust": np.asarray(f_t, dtype=float),
        "body_rate": np.linalg.norm(omega_B, axis=-1),
    }


def excess(name: str, value: np.ndarray, limits: EnvelopeLimits) -> np.ndarray:
    """How far ``value`` is outside the limit of check ``name`` (> 0: a violation), same shape.
    NaN values (a blown-up state) count as no violation here: divergence reports them."""
    lim = limits
    if name == "stall":
        out = lim.stall_airspeed - value
    elif name == "alpha":
        out = np.maximum(value - lim.alpha_max_deg, lim.alpha_min_deg - value)
    elif name == "beta":
        out = np.abs(value) - lim.beta_max_deg
    elif name == "thrust":
        out = np.maximum(value - lim.thrust_max, lim.thrust_min - value)
    else:  # body_rate
        out = value - lim.body_rate_max
    return np.where(np.isnan(out), -np.inf, out)


def tally_chunk(tick0: int, value: np.ndarray, over: np.ndarray) -> CheckTally:
    """The tally of one check over ticks tick0.. of a (T, N) chunk: ``value`` the quantity,
    ``over`` its excess (> 0 violates)."""
    bad = over > EXCESS_TOLERANCE
    count = int(bad.sum())
    if count == 0:
        return NO_VIOLATION
    n = value.shape[1]
    first = int(np.argmax(bad.reshape(-1)))  # row-major: the earliest tick, then the lowest UAV
    worst = int(np.argmax(over.reshape(-1)))
    return CheckTally(
        count=count,
        first_tick=tick0 + first // n,
        first_uav=first % n + 1,
        first_value=float(value.reshape(-1)[first]),
        worst_tick=tick0 + worst // n,
        worst_uav=worst % n + 1,
        worst_value=float(value.reshape(-1)[worst]),
        worst_excess=float(over.reshape(-1)[worst]),
    )


def merge(a: CheckTally, b: CheckTally) -> CheckTally:
    """The tally of a's ticks followed by b's (b's ticks all later than a's)."""
    if b.count == 0:
        return a
    if a.count == 0:
        return b
    w = b if b.worst_excess > a.worst_excess else a
    return replace(
        w,
        count=a.count + b.count,
        first_tick=a.first_tick,
        first_uav=a.first_uav,
        first_value=a.first_value,
    )


def tally_update(
    tally: EnvelopeTally,
    tick0: int,
    v_air: np.ndarray,
    f_t: np.ndarray,
    omega_B: np.ndarray,
    limits: EnvelopeLimits,
) -> EnvelopeTally:
    """The tally after ticks tick0 .. tick0 + T - 1: ``v_air`` (T, N, 3) [m/s] in {B}, ``f_t``
    (T, N) [N] and ``omega_B`` (T, N, 3) [rad/s] of every UAV at each of them."""
    q = envelope_quantities(v_air, f_t, omega_B)
    skip = min(max(tally.from_tick - tick0, 0), v_air.shape[0])
    run, after = [], []
    for i, name in enumerate(CHECKS):
        over = excess(name, q[name], limits)
        run.append(merge(tally.run[i], tally_chunk(tick0, q[name], over)))
        late = tally_chunk(tick0 + skip, q[name][skip:], over[skip:])
        after.append(merge(tally.after[i], late))
    return EnvelopeTally(from_tick=tally.from_tick, run=tuple(run), after=tuple(after))


def envelope_of_run(
    v_air: np.ndarray,
    f_t: np.ndarray,
    omega_B: np.ndarray,
    limits: EnvelopeLimits,
    from_tick: int,
) -> EnvelopeTally:
    """The tally of a whole run given every tick's (T, N) arrays at once (see tally_update)."""
    return tally_update(EnvelopeTally(from_tick=from_tick), 0, v_air, f_t, omega_B, limits)


def limit_command(
    cmd: AirframeCommand, f_t: np.ndarray, dt: float, limits: EnvelopeLimits, on: LimitsConfig
) -> AirframeCommand:
    """The command the world applies with the saturations ``on`` (the command itself if none).

    Thrust: f_t_dot is clipped to [(thrust_min - f_t) / dt, (thrust_max - f_t) / dt], so the
    Euler step f_t + dt f_t_dot stays in [thrust_min, thrust_max] (a thrust already outside the
    range is brought back to it in one tick). Body rate: omega_B is scaled by
    min(1, body_rate_max / |omega_B|), its direction kept. ``f_t`` (n,) [N] is the airframe's
    thrust at this tick; ``dt`` [s]."""
    if not (on.thrust or on.body_rate):
        return cmd
    f_t_dot, omega_B = cmd.f_t_dot, cmd.omega_B
    if on.thrust:
        lo = (limits.thrust_min - f_t) / dt
        hi = (limits.thrust_max - f_t) / dt
        f_t_dot = np.minimum(np.maximum(f_t_dot, lo), hi)
    if on.body_rate:
        norm = np.linalg.norm(omega_B, axis=-1, keepdims=True)
        scale = np.minimum(1.0, limits.body_rate_max / np.maximum(norm, 1e-300))
        omega_B = omega_B * scale
    return AirframeCommand(f_t_dot=f_t_dot, omega_B=omega_B)


def report(tally: EnvelopeTally, limits: EnvelopeLimits, dt: float) -> dict:
    """The ``envelope`` section of metrics.json: the limits, and per check over the whole run
    (``run``) and from ``from_s`` on (``after``): count (UAV-ticks), first_t [s], first_uav,
    first_value, worst_t, worst_uav, worst_value (UNITS); ``inside`` is true if no check fired."""

    def one(t: CheckTally) -> dict:
        if t.count == 0:
            return {"count": 0}
        return {
            "count": t.count,
            "first_t": round(t.first_tick * dt, 9),
            "first_uav": t.first_uav,
            "first_value": _finite(t.first_value),
            "worst_t": round(t.worst_tick * dt, 9),
            "worst_uav": t.worst_uav,
            "worst_value": _finite(t.worst_value),
        }

    return {
        "limits": {f: getattr(limits, f) for f in EnvelopeLimits.__slots__},
        "from_s": round(tally.from_tick * dt, 9),
        "inside": all(t.count == 0 for t in tally.run),
        "inside_after": all(t.count == 0 for t in tally.after),
        "run": {name: one(t) for name, t in zip(CHECKS, tally.run, strict=True)},
        "after": {name: one(t) for name, t in zip(CHECKS, tally.after, strict=True)},
    }


def _finite(x: float) -> float | None:
    return x if math.isfinite(x) else None


def summary_line(section: dict) -> str:
    """One line for a run summary from the metrics' ``envelope`` section: inside, or where the
    run first left the envelope and how often each check fired."""
    run = section["run"]
    fired = [(name, run[name]) for name in CHECKS if run[name]["count"]]
    if not fired:
        return "envelope: inside the airframe's envelope at every tick"
    name, first = min(fired, key=lambda item: (item[1]["first_t"], CHECKS.index(item[0])))
    counts = ", ".join(f"{n} {c['count']}" for n, c in fired)
    worst = "; ".join(
        f"{n} worst {_fmt(c['worst_value'])} {UNITS[n]} "
        f"(UAV {c['worst_uav']}, {c['worst_t']:.2f} s)"
        for n, c in fired
    )
    return (
        f"envelope: LEFT it at t={first['first_t']:.2f} s, UAV {first['first_uav']} "
        f"({name} {_fmt(first['first_value'])} {UNITS[name]}); UAV-ticks outside: {counts}; "
        f"{worst}"
    )


def _fmt(x: float | None) -> str:
    return "n/a" if x is None else f"{x:.3g}"
