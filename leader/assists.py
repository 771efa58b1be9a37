"""The operator assists of Sec. IV ("haptic feedback to assist the user: 1) preventing a crash to
the ground; 2) leveling the flight path; and 3) ensuring sufficient forward velocities"), as
command shaping: pure functions of the operator's stick target and the leader VNF's state that
return the target actually sent to the stick filter (leader/stick.py), so the published u_dot
stays the filter's exact derivative.

The leader VNF {N1} flies v_N = s e1 (constraint (2)), so its flight-path angle gamma (climb > 0,
NED e3 down) and its rate are exact functions of the attitude R_N and the body rate:

    sin(gamma) = -e3^T R e1
    cos(gamma) gamma_dot = R32 w2 - R31 w3            (R31 = R[2, 1], R32 = R[2, 2], 0-based)

and the forefront law (model/forefront.py) sets w2 = -eta3 u3, w3 = -eta2 u2 as references, so a
wanted gamma_dot gives the pitch command

    u3 = (R31 eta2 u2 - cos(gamma) gamma_dot) / (R32 eta3)     (needs R32 > R32_MIN: bank < ~72 deg)

The assists, applied in this order, each a setting (frozen dataclass) that can be switched off:

    level          the pitch stick released (u3 target exactly 0): gamma_dot = -k_gamma gamma, so
                   the flight path levels at k_gamma (1/s) instead of holding its angle.
    ground-floor   a sink-rate barrier: the flight path may not be steeper than gamma_min with
                   s sin(gamma_min) = -k_alt (altitude - floor), so the altitude can approach the
                   floor no faster than exp(-k_alt t); the pitch command is raised to
                   gamma_dot >= k_gamma (gamma_min - gamma) whenever the operator's (or the level
                   assist's) is lower. Below the floor gamma_min > 0: it climbs back.
    speed-floor    the reference speed may fall no faster than k_speed (s - min_speed):
                   u1 >= -k_speed (s - min_speed) / eta1 (s_ref_dot = eta1 u1); below the
                   minimum it accelerates back.

An assist is *active* at a tick when it changed the target by more than ACTIVE_TOL; the station
shows the active ones on its status line and publishes each activation and release as an
EventMsg(kind="assist"). Commands an assist makes are clipped to max_pitch_rate / max_accel.

Settings can come from a TOML file of this layout (leader/assists.toml has the defaults), loaded
strictly (an unknown key is an error naming it)::

    [ground_floor]  enabled, floor, k_alt, k_gamma
    [level]         enabled, k_gamma
    [speed_floor]   enabled, min_speed, k_speed
    [limits]        max_pitch_rate, max_accel
"""

from __future__ import annotations

import dataclasses
import math
import os
import tomllib
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from platoon.model.gains import OperatorScale

GROUND_FLOOR, LEVEL, SPEED_FLOOR = "ground-floor", "level", "speed-floor"
ASSIST_NAMES = (LEVEL, GROUND_FLOOR, SPEED_FLOOR)
ACTIVE_TOL = 1e-3  # |change of a target| above which an assist counts as acting
R32_MIN = 0.3  # below this the pitch axis hardly moves the flight path (steep bank, inverted)
MIN_SPEED_FOR_GAMMA = 1.0  # [m/s] speed used in the sink-rate barrier at least


@dataclass(frozen=True, slots=True, kw_only=True)
class GroundFloor:
    """Never fly the leader below ``floor``."""

    enabled: bool = True
    floor: float = 30.0  # lowest altitude above the ground (NED p3 = 0) [m]
    k_alt: float = 0.2  # the altitude approaches the floor no faster than exp(-k_alt t) [1/s]
    k_gamma: float = 1.0  # flight-path angle brought to the limit at this rate [1/s]


@dataclass(frozen=True, slots=True, kw_only=True)
class Level:
    """Level the flight path when the pitch stick is released."""

    enabled: bool = True
    k_gamma: float = 0.5  # [1/s]


@dataclass(frozen=True, slots=True, kw_only=True)
class SpeedFloor:
    """Keep the forward speed above ``min_speed``."""

    enabled: bool = True
    min_speed: float = 10.0  # [m/s]
    k_speed: float = 0.5  # the speed approaches the minimum no faster than exp(-k_speed t) [1/s]


@dataclass(frozen=True, slots=True, kw_only=True)
class Limits:
    """Largest commands an assist makes."""

    max_pitch_rate: float = 0.5  # |u3| [rad/s per eta3]
    max_accel: float = 2.0  # |u1| [m/s^2 per eta1]


@dataclass(frozen=True, slots=True, kw_only=True)
class Assists:
    """Every assist's setting."""

    ground_floor: GroundFloor = GroundFloor()
    level: Level = Level()
    speed_floor: SpeedFloor = SpeedFloor()
    limits: Limits = Limits()

    def __post_init__(self) -> None:
        for table in dataclasses.fields(self):
            obj = getattr(self, table.name)
            for f in dataclasses.fields(obj):
                v = getattr(obj, f.name)
                if f.name == "enabled" or f.name == "floor":
                    continue
                if not (math.isfinite(v) and v > 0.0):
                    raise ValueError(f"{table.name}.{f.name}: must be > 0 (got {v})")
        if not math.isfinite(self.ground_floor.floor):
            raise ValueError(f"ground_floor.floor: must be finite (got {self.ground_floor.floor})")

    @property
    def enabled(self) -> tuple[str, ...]:
        """Names of the assists switched on."""
        on = {
            LEVEL: self.level.enabled,
            GROUND_FLOOR: self.ground_floor.enabled,
            SPEED_FLOOR: self.speed_floor.enabled,
        }
        return tuple(name for name in ASSIST_NAMES if on[name])


NO_ASSISTS = Assists(
    ground_floor=GroundFloor(enabled=False),
    level=Level(enabled=False),
    speed_floor=SpeedFloor(enabled=False),
)


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class LeaderView:
    """What the assists need of the leader VNF {N1} (from its VnfMsg on platoon/<run>/vnf/1)."""

    tick: int
    altitude: float  # -p3 [m]
    speed: float  # s [m/s]
    gamma: float  # flight-path angle, climb > 0 [rad]
    R: np.ndarray  # (3, 3) R_N1


def leader_view(tick: int, p: np.ndarray, R: np.ndarray, s: float) -> LeaderView:
    """The view of a leader VNF at position p (3,) [m], attitude R (3, 3), speed s [m/s]."""
    R = np.asarray(R, dtype=float).reshape(3, 3)
    return LeaderView(
        tick=int(tick),
        altitude=-float(np.asarray(p, dtype=float).reshape(3)[2]),
        speed=float(s),
        gamma=math.asin(max(-1.0, min(1.0, -float(R[2, 0])))),
        R=R,
    )


def leader_view_of(msg) -> LeaderView:
    """The view of a common.wire.VnfMsg."""
    return leader_view(msg.tick, msg.p, msg.R, msg.s)


def gamma_rate(view: LeaderView, u: np.ndarray, scale: OperatorScale) -> float:
    """gamma_dot [rad/s] the reference rates of u_user = u would give (module docstring)."""
    R = view.R
    w2, w3 = -scale.eta3 * u[2], -scale.eta2 * u[1]
    return (R[2, 2] * w2 - R[2, 1] * w3) / max(math.cos(view.gamma), 1e-6)


def pitch_for(view: LeaderView, u2: float, gamma_dot: float, scale: OperatorScale) -> float | None:
    """u3 that gives gamma_dot with yaw command u2, or None if the pitch axis cannot (bank)."""
    R = view.R
    if R[2, 2] < R32_MIN:
        return None
    return (R[2, 1] * scale.eta2 * u2 - math.cos(view.gamma) * gamma_dot) / (R[2, 2] * scale.eta3)


def shape(
    target: np.ndarray, view: LeaderView | None, assists: Assists, scale: OperatorScale
) -> tuple[np.ndarray, tuple[str, ...]]:
    """(the shaped stick target (3,), the names of the assists that changed it)."""
    u = np.array(target, dtype=float).reshape(3)
    if view is None:
        return u, ()
    active: list[str] = []
    lim = assists.limits
    # pitch: level when released, then the floor's barrier
    gd = gamma_rate(view, u, scale)
    u3 = u[2]
    lv = assists.level
    if lv.enabled and u[2] == 0.0:
        pitch = pitch_for(view, u[1], -lv.k_gamma * view.gamma, scale)
        if pitch is not None:
            pitch = float(np.clip(pitch, -lim.max_pitch_rate, lim.max_pitch_rate))
            if abs(pitch) > ACTIVE_TOL:
                active.append(LEVEL)
            u3 = pitch
            gd = gamma_rate(view, np.array([u[0], u[1], u3]), scale)
    gf = assists.ground_floor
    if gf.enabled:
        s = max(view.speed, MIN_SPEED_FOR_GAMMA)
        sin_min = max(-1.0, min(1.0, -gf.k_alt * (view.altitude - gf.floor) / s))
        gd_min = gf.k_gamma * (math.asin(sin_min) - view.gamma)
        if gd < gd_min:
            pitch = pitch_for(view, u[1], gd_min, scale)
            if pitch is not None:
                pitch = float(np.clip(pitch, -lim.max_pitch_rate, lim.max_pitch_rate))
                if abs(pitch - u3) > ACTIVE_TOL:
                    active.append(GROUND_FLOOR)
                u3 = pitch
    u[2] = u3
    sf = assists.speed_floor
    if sf.enabled:
        u1_min = min(-sf.k_speed * (view.speed - sf.min_speed) / scale.eta1, lim.max_accel)
        if u[0] < u1_min:
            if u1_min - u[0] > ACTIVE_TOL:
                active.append(SPEED_FLOOR)
            u[0] = u1_min
    return u + 0.0, tuple(active)


def assist_changes(before: tuple[str, ...], now: tuple[str, ...]) -> list[tuple[str, bool]]:
    """(name, on) for every assist that started (True) or stopped (False) acting."""
    return [(n, True) for n in now if n not in before] + [
        (n, False) for n in before if n not in now
    ]


# ---------------------------------------------------------------------------------------------
# Settings from TOML and the command line


def assists_from_dict(raw: dict[str, Any], where: str = "assists") -> Assists:
    """Assists from raw TOML tables; ValueError naming the key for anything unknown or bad."""
    tables = {f.name: f.type for f in dataclasses.fields(Assists)}
    defaults = Assists()
    kwargs = {}
    for name, value in raw.items():
        if name not in tables:
            raise ValueError(f"{where}: {name}: unknown table; valid: {', '.join(tables)}")
        if not isinstance(value, dict):
            raise ValueError(f"{where}: {name}: expected a table")
        base = getattr(defaults, name)
        fields = {f.name: f for f in dataclasses.fields(base)}
        changes = {}
        for key, v in value.items():
            if key not in fields:
                raise ValueError(f"{where}: {name}.{key}: unknown key; valid: {', '.join(fields)}")
            want = type(getattr(base, key))
            if want is bool:
                if not isinstance(v, bool):
                    raise ValueError(f"{where}: {name}.{key}: expected true or false, got {v!r}")
            elif isinstance(v, bool) or not isinstance(v, int | float):
                raise ValueError(f"{where}: {name}.{key}: expected a number, got {v!r}")
            else:
                v = float(v)
            changes[key] = v
        kwargs[name] = replace(base, **changes)
    try:
        return Assists(**kwargs)
    except ValueError as exc:
        raise ValueError(f"{where}: {exc}") from None


def load_assists(path: str | os.PathLike[str]) -> Assists:
    """Assists from a TOML file (module docstring)."""
    name = os.fspath(path)
    try:
        with open(name, "rb") as fh:
            raw = tomllib.load(fh)
    except OSError as exc:
        raise ValueError(f"{name}: cannot read ({exc.strerror})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{name}: not valid TOML: {exc}") from None
    return assists_from_dict(raw, name)


def with_overrides(
    a: Assists,
    *,
    floor: float | None = None,
    min_speed: float | None = None,
    disabled: tuple[str, ...] = (),
) -> Assists:
    """The command line's --assist-floor, --assist-min-speed, --no-assist NAME on top of a."""
    unknown = [d for d in disabled if d not in ASSIST_NAMES]
    if unknown:
        raise ValueError(f"--no-assist: unknown {unknown}; known: {', '.join(ASSIST_NAMES)}")
    gf = replace(a.ground_floor, enabled=a.ground_floor.enabled and GROUND_FLOOR not in disabled)
    sf = replace(a.speed_floor, enabled=a.speed_floor.enabled and SPEED_FLOOR not in disabled)
    if floor is not None:
        gf = replace(gf, floor=float(floor))
    if min_speed is not None:
        sf = replace(sf, min_speed=float(min_speed))
    lv = replace(a.level, enabled=a.level.enabled and LEVEL not in disabled)
    return replace(a, ground_floor=gf, speed_floor=sf, level=lv)
