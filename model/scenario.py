"""Scenario configuration: a strict TOML file (stdlib ``tomllib``) loaded into frozen dataclasses.

A scenario fixes everything a run needs: the platoon size and formation offsets ``l_j`` (Sec. II,
(5), expressed in the follower's frame {N_j+1}: docs/CONVENTIONS.md, "Notation"), both
layers' gains, the airframe and the true/estimated aerodynamics (Sec. IV), wind, the initial
errors, the operator's command, the information pattern between followers and the output rate.

Strictness (STYLE.md "Strict config"): an unknown key at any level, a wrong type, a NaN/inf or an
out-of-range value raises :class:`ScenarioError` whose message starts with the offending key path,
e.g. ``formation.offset: l_j(1) must be > 0 (got -1.0)``. ``--set KEY=VALUE`` overrides are applied
to the raw TOML tables before validation, so they are checked by the same rules.

TOML layout (every table optional; ``name, n_uavs, dt, duration, seed`` required)::

    name, description, n_uavs, dt, duration, seed
    [formation]        offset = [3.0, 0.0, 0.0]  or  offsets = [[...], ...] (n_uavs - 1 of them)
    [vnf_gains]        model.gains.VnfGains fields
    [local_gains]      model.gains.LocalGains fields
    [airframe]         model.airframe.Airframe fields
    [aero.true]        AeroCoefficients fields (default TRUE_AERO)
    [aero.estimated]   AeroCoefficients fields (default ESTIMATED_AERO)
    [wind]             WindConfig fields
    [initial]          InitialConfig fields
    [operator]         kind, file; [operator.scale] eta1..eta3; [[operator.segments]] start, end,
                       ramp, u
    [information]      InformationConfig fields
    [output]           OutputConfig fields
    [envelope]         model.envelope.EnvelopeLimits fields (the airframe's flight envelope)
    [limits]           model.envelope.LimitsConfig fields (what the world saturates; off)

TOML has no null: an optional field (``= None`` below) is simply left out.
"""

from __future__ import annotations

import copy
import dataclasses
import difflib
import functools
import math
import os
import tomllib
import types
import typing
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

from platoon.model.airframe import ESTIMATED_AERO, TRUE_AERO, AeroCoefficients, Airframe
from platoon.model.delay_compensation import COMPENSATIONS
from platoon.model.envelope import EnvelopeLimits, LimitsConfig
from platoon.model.gains import LocalGains, OperatorScale, VnfGains

MAX_DT = 0.02  # [s] docs/CONVENTIONS.md, "The time step"
PATTERNS = ("chain", "previous-tick")
OPERATOR_KINDS = ("script", "trace")


class ScenarioError(ValueError):
    """A scenario file or override is invalid; the message starts with the offending key path."""


# ----------------------------------------------------------------------------------------------
# The configuration dataclasses


@dataclass(frozen=True, slots=True, kw_only=True)
class WindConfig:
    """Wind in the inertial NED frame {O}: a constant part plus Dryden turbulence."""

    constant: tuple[float, float, float] = (0.0, 0.0, 0.0)  # mean wind v_w in {O} [m/s]
    turbulence_sigma: float = 0.0  # Dryden intensity [m/s]; 0 = no turbulence
    turbulence_length: float = 200.0  # Dryden length scale [m]
    seed: int | None = None  # turbulence seed; None -> the scenario seed


@dataclass(frozen=True, slots=True, kw_only=True)
class InitialConfig:
    """Initial condition of the platoon (Sec. IV: 15 m/s, random 1 m errors)."""

    speed: float = 15.0  # initial forward speed of VNFs and UAVs [m/s]
    formation_error: float = 1.0  # magnitude of each random h_j(0) [m]
    tracking_error: float = 1.0  # magnitude of each random e_j(0) [m]
    altitude: float = 100.0  # leader height above ground [m]; NED p3 = -altitude
    thrust: float | None = None  # initial f_t [N]; None = balance true-aero drag at the start
    file: str | None = None  # initial-state .npz, stored as an absolute path


@dataclass(frozen=True, slots=True, kw_only=True)
class Segment:
    """One smooth trapezoid of the scripted operator command u_user (model/operator.py)."""

    start: float  # [s] the command leaves zero
    end: float  # [s] the command is back at zero
    ramp: float  # [s] duration of each quintic-smoothstep edge
    u: tuple[float, float, float]  # plateau value of (u1, u2, u3)


@dataclass(frozen=True, slots=True, kw_only=True)
class OperatorConfig:
    """The operator's 3-DOF command u_user driving the forefront VNF {N1} (Sec. IV)."""

    kind: str = "script"  # "script" (segments) | "trace" (CSV file)
    segments: tuple[Segment, ...] = ()
    file: str | None = None  # trace CSV "t,u1,u2,u3", stored as an absolute path
    scale: OperatorScale = OperatorScale()  # eta1..eta3 of Sec. IV


@dataclass(frozen=True, slots=True, kw_only=True)
class InformationConfig:
    """What each follower knows of its predecessor, and when (docs/CONVENTIONS.md, "Information
    patterns")."""

    pattern: str = "chain"  # "chain" (same tick, sequential) | "previous-tick"
    predictor: bool = False  # propagate stale predecessor messages forward by their age
    link_delay_ticks: int = 0  # extra link delay on top of the pattern [ticks]
    # with the predictor, the stale jerk fed forward: "rates" (the message's), "state" (none,
    # string-stable to 10 ticks; model/delay_compensation.py)
    compensation: str = "rates"


@dataclass(frozen=True, slots=True, kw_only=True)
class OutputConfig:
    """What a run writes."""

    record_every: int = 1  # decimation of the saved time series [ticks]


@dataclass(frozen=True, slots=True, kw_only=True)
class Scenario:
    """A fully resolved, validated scenario."""

    name: str
    description: str = ""
    n_uavs: int
    dt: float  # [s]
    duration: float  # [s]
    seed: int
    offsets: tuple[tuple[float, float, float], ...]  # l_j for link j -> j+1, in {N_j+1} [m]
    vnf_gains: VnfGains = VnfGains()
    local_gains: LocalGains = LocalGains()
    airframe: Airframe = Airframe()
    true_aero: AeroCoefficients = TRUE_AERO
    estimated_aero: AeroCoefficients = ESTIMATED_AERO
    wind: WindConfig = WindConfig()
    initial: InitialConfig = InitialConfig()
    operator: OperatorConfig = OperatorConfig()
    information: InformationConfig = InformationConfig()
    output: OutputConfig = OutputConfig()
    envelope: EnvelopeLimits = EnvelopeLimits()
    limits: LimitsConfig = LimitsConfig()

    @property
    def n_ticks(self) -> int:
        """Number of simulation ticks."""
        return int(round(self.duration / self.dt))

    @property
    def wind_seed(self) -> int:
        """Seed of the turbulence generator (wind.seed, else the scenario seed)."""
        return self.seed if self.wind.seed is None else self.wind.seed


# ----------------------------------------------------------------------------------------------
# Finding scenario files

_TOP_KEYS = ("name", "description", "n_uavs", "dt", "duration", "seed", "formation", "vnf_gains",
             "local_gains", "airframe", "aero", "wind", "initial", "operator", "information",
             "output", "envelope", "limits")  # fmt: skip
_REQUIRED_TOP = ("name", "n_uavs", "dt", "duration", "seed")
_PATH_KEYS = ("initial.file", "operator.file")


def shipped_names(folder: str) -> list[str]:
    """Names of the TOML files shipped in model/<folder> (scenarios, fault_plans), sorted."""
    return sorted(p.stem for p in _shipped_dir(folder).glob("*.toml"))


def shipped_path(folder: str, key: str, noun: str, text: str) -> Path | None:
    """The shipped model/<folder>/<text>.toml if ``text`` is a bare name (no separator, no
    .toml); None if it is a path. ScenarioError, naming ``key`` and ``noun``, for an unknown
    name."""
    if not text or os.sep in text or "/" in text or text.endswith(".toml"):
        return None
    path = _shipped_dir(folder) / f"{text}.toml"
    if not path.is_file():
        raise ScenarioError(
            f"{key}: unknown {noun} {text!r}; shipped: {', '.join(shipped_names(folder))} "
            "(or give a path to a .toml file)"
        )
    return path


def _shipped_dir(folder: str) -> Path:
    return Path(str(resources.files("platoon.model").joinpath(folder)))


def shipped_scenarios() -> list[str]:
    """Names of the scenarios shipped in model/scenarios, sorted."""
    return shipped_names("scenarios")


def resolve_scenario_path(name_or_path: str | os.PathLike[str]) -> Path:
    """A bare name ("paper") -> the shipped model/scenarios/paper.toml; anything else is a path."""
    text = os.fspath(name_or_path)
    shipped = shipped_path("scenarios", "scenario", "scenario", text)
    if shipped is not None:
        return shipped
    path = Path(text).expanduser()
    if not path.is_file():
        raise ScenarioError(
            f"scenario: no such file {text!r}; shipped: {', '.join(shipped_scenarios())}"
        )
    return path.resolve()


# ----------------------------------------------------------------------------------------------
# Loading


def load_scenario(name_or_path: str | os.PathLike[str], overrides: Sequence[str] = ()) -> Scenario:
    """Load, override (``KEY=VALUE`` strings) and validate a scenario; see the module docstring."""
    path = resolve_scenario_path(name_or_path)
    try:
        raw = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"scenario: {path} is not valid TOML: {exc}") from exc
    raw = apply_overrides(raw, overrides)
    return scenario_from_dict(raw, base_dir=path.parent)


def parse_override(text: str) -> tuple[list[str], Any]:
    """``"a.b=VALUE"`` -> (["a", "b"], value); VALUE is a TOML value, else a bare string."""
    if "=" not in text:
        raise ScenarioError(f"--set {text!r}: expected KEY=VALUE")
    key, value_text = text.split("=", 1)
    parts = [p.strip() for p in key.split(".")]
    if not all(parts):
        raise ScenarioError(f"--set {text!r}: empty key (expected KEY=VALUE, e.g. n_uavs=5)")
    value_text = value_text.strip()
    try:
        parsed = tomllib.loads(f"v = {value_text}")
        value = parsed["v"] if set(parsed) == {"v"} else value_text
    except tomllib.TOMLDecodeError:
        value = value_text
    if ".".join(parts) in _PATH_KEYS and isinstance(value, str) and value:
        # A path typed on the command line is relative to the working directory.
        value = str(Path(value).expanduser().resolve())
    return parts, value


def apply_overrides(raw: Mapping[str, Any], overrides: Sequence[str]) -> dict[str, Any]:
    """A deep copy of the raw TOML tables with the ``KEY=VALUE`` overrides applied in order.

    Setting ``formation.offset`` drops a file's ``formation.offsets`` and vice versa.
    """
    out = copy.deepcopy(dict(raw))
    for text in overrides:
        parts, value = parse_override(text)
        node = out
        for i, part in enumerate(parts[:-1]):
            child = node.setdefault(part, {})
            if not isinstance(child, dict):
                where = ".".join(parts[: i + 1])
                raise ScenarioError(f"{'.'.join(parts)}: {where} is not a table")
            node = child
        node[parts[-1]] = value
        if parts[:-1] == ["formation"] and parts[-1] in ("offset", "offsets"):
            node.pop("offsets" if parts[-1] == "offset" else "offset", None)
    return out


def scenario_from_dict(
    raw: Mapping[str, Any], *, base_dir: str | os.PathLike[str] = "."
) -> Scenario:
    """Validate raw TOML tables into a Scenario; relative file paths resolve against base_dir."""
    base = Path(base_dir).expanduser().resolve()
    _check_keys(raw, _TOP_KEYS, "")
    for key in _REQUIRED_TOP:
        if key not in raw:
            raise ScenarioError(f"{key}: missing (required: {', '.join(_REQUIRED_TOP)})")

    name = _convert(raw["name"], str, "name")
    if not name.strip():
        raise ScenarioError("name: must not be empty")
    description = _convert(raw.get("description", ""), str, "description")
    n_uavs = _convert(raw["n_uavs"], int, "n_uavs")
    _at_least(n_uavs, 1, "n_uavs")
    dt = _convert(raw["dt"], float, "dt")
    if not 0.0 < dt <= MAX_DT:
        raise ScenarioError(
            f"dt: must be in (0, {MAX_DT}] s (got {dt}): explicit Euler of the local layer is "
            "unstable for dt >= 0.042 s and rings above 0.021 s (the fastest closed-loop mode is "
            "about -47.6 1/s; docs/CONVENTIONS.md, 'The time step')"
        )
    duration = _convert(raw["duration"], float, "duration")
    if duration <= 0.0:
        raise ScenarioError(f"duration: must be > 0 s (got {duration})")
    if round(duration / dt) < 1:
        raise ScenarioError(f"duration: shorter than one tick (dt = {dt} s, got {duration})")
    seed = _convert(raw["seed"], int, "seed")
    _at_least(seed, 0, "seed")

    offsets = _formation(_table(raw, "formation", ""), n_uavs)

    vnf_gains = _build(VnfGains, _table(raw, "vnf_gains", ""), "vnf_gains")
    _all_positive(vnf_gains, "vnf_gains")
    local_gains = _build(LocalGains, _table(raw, "local_gains", ""), "local_gains")
    _all_positive(local_gains, "local_gains")
    if not local_gains.eps < local_gains.b_a:
        raise ScenarioError(
            f"local_gains.eps: must be < local_gains.b_a = {local_gains.b_a} for P, Q of (21) "
            f"to be positive definite (got {local_gains.eps})"
        )
    airframe = _build(Airframe, _table(raw, "airframe", ""), "airframe")
    _all_positive(airframe, "airframe")

    aero = _table(raw, "aero", "")
    _check_keys(aero, ("true", "estimated"), "aero")
    true_aero = _build(AeroCoefficients, _table(aero, "true", "aero"), "aero.true", TRUE_AERO)
    estimated_aero = _build(
        AeroCoefficients, _table(aero, "estimated", "aero"), "aero.estimated", ESTIMATED_AERO
    )

    wind = _build(WindConfig, _table(raw, "wind", ""), "wind")
    _at_least(wind.turbulence_sigma, 0.0, "wind.turbulence_sigma")
    _positive(wind.turbulence_length, "wind.turbulence_length")
    if wind.seed is not None:
        _at_least(wind.seed, 0, "wind.seed")

    initial = _build(InitialConfig, _table(raw, "initial", ""), "initial")
    _positive(initial.speed, "initial.speed")
    _at_least(initial.formation_error, 0.0, "initial.formation_error")
    _at_least(initial.tracking_error, 0.0, "initial.tracking_error")
    if initial.file is not None:
        initial = dataclasses.replace(initial, file=_existing_file(initial.file, base, "initial"))

    operator = _operator(_table(raw, "operator", ""), base)

    information = _build(InformationConfig, _table(raw, "information", ""), "information")
    _one_of(information.pattern, PATTERNS, "information.pattern")
    _at_least(information.link_delay_ticks, 0, "information.link_delay_ticks")
    _one_of(information.compensation, COMPENSATIONS, "information.compensation")

    output = _build(OutputConfig, _table(raw, "output", ""), "output")
    _at_least(output.record_every, 1, "output.record_every")

    envelope = _envelope(_table(raw, "envelope", ""))
    limits = _build(LimitsConfig, _table(raw, "limits", ""), "limits")

    return Scenario(
        name=name,
        description=description,
        n_uavs=n_uavs,
        dt=dt,
        duration=duration,
        seed=seed,
        offsets=offsets,
        vnf_gains=vnf_gains,
        local_gains=local_gains,
        airframe=airframe,
        true_aero=true_aero,
        estimated_aero=estimated_aero,
        wind=wind,
        initial=initial,
        operator=operator,
        information=information,
        output=output,
        envelope=envelope,
        limits=limits,
    )


def _envelope(raw: Mapping[str, Any]) -> EnvelopeLimits:
    env = _build(EnvelopeLimits, raw, "envelope")
    _at_least(env.stall_airspeed, 0.0, "envelope.stall_airspeed")
    if not -90.0 <= env.alpha_min_deg < env.alpha_max_deg <= 90.0:
        raise ScenarioError(
            f"envelope.alpha_max_deg: need -90 <= alpha_min_deg < alpha_max_deg <= 90 "
            f"(got {env.alpha_min_deg}, {env.alpha_max_deg})"
        )
    if not 0.0 < env.beta_max_deg <= 90.0:
        raise ScenarioError(f"envelope.beta_max_deg: must be in (0, 90] (got {env.beta_max_deg})")
    if not env.thrust_min < env.thrust_max:
        raise ScenarioError(
            f"envelope.thrust_max: must be > envelope.thrust_min = {env.thrust_min} "
            f"(got {env.thrust_max})"
        )
    _positive(env.body_rate_max, "envelope.body_rate_max")
    return env


def _formation(raw: Mapping[str, Any], n_uavs: int) -> tuple[tuple[float, float, float], ...]:
    _check_keys(raw, ("offset", "offsets"), "formation")
    if "offset" in raw and "offsets" in raw:
        raise ScenarioError("formation.offsets: give either formation.offset or offsets, not both")
    vec3 = tuple[float, float, float]
    if "offsets" in raw:
        items = raw["offsets"]
        if not isinstance(items, list):
            raise ScenarioError(
                f"formation.offsets: expected an array of [x, y, z] arrays, got {_describe(items)}"
            )
        if len(items) != n_uavs - 1:
            raise ScenarioError(
                f"formation.offsets: need exactly n_uavs - 1 = {n_uavs - 1} offsets, one per link "
                f"(got {len(items)}); use formation.offset for the same l_j on every link"
            )
        offsets = tuple(_convert(v, vec3, f"formation.offsets[{i}]") for i, v in enumerate(items))
        keys = [f"formation.offsets[{i}]" for i in range(len(offsets))]
    else:
        one = _convert(raw.get("offset", [3.0, 0.0, 0.0]), vec3, "formation.offset")
        offsets = (one,) * (n_uavs - 1)
        keys = ["formation.offset"] * len(offsets)
    for key, l_j in zip(keys, offsets, strict=True):
        if not l_j[0] > 0.0:
            # (5): the trailing condition l_j(1) > 0 keeps the predecessor ahead of the follower.
            raise ScenarioError(f"{key}: l_j(1) must be > 0 (got {l_j[0]})")
    return offsets


def _operator(raw: Mapping[str, Any], base: Path) -> OperatorConfig:
    _check_keys(raw, ("kind", "segments", "file", "scale"), "operator")
    kind = _convert(raw.get("kind", "script"), str, "operator.kind")
    _one_of(kind, OPERATOR_KINDS, "operator.kind")
    scale = _build(OperatorScale, _table(raw, "scale", "operator"), "operator.scale")
    _all_positive(scale, "operator.scale")  # Sec. IV: eta1, eta2, eta3 > 0

    items = raw.get("segments", [])
    if not isinstance(items, list):
        raise ScenarioError(
            f"operator.segments: expected an array of tables, got {_describe(items)}"
        )
    segments = []
    for i, item in enumerate(items):
        key = f"operator.segments[{i}]"
        if not isinstance(item, Mapping):
            raise ScenarioError(f"{key}: expected a table, got {_describe(item)}")
        seg = _build(Segment, item, key)
        if not seg.end > seg.start:
            raise ScenarioError(f"{key}.end: must be > start = {seg.start} (got {seg.end})")
        if not seg.ramp > 0.0:
            raise ScenarioError(f"{key}.ramp: must be > 0 s (got {seg.ramp})")
        if 2.0 * seg.ramp > seg.end - seg.start:
            raise ScenarioError(
                f"{key}.ramp: 2 * ramp must be <= end - start = {seg.end - seg.start} "
                f"(got ramp = {seg.ramp})"
            )
        segments.append(seg)

    file = raw.get("file")
    if kind == "trace":
        if file is None:
            raise ScenarioError('operator.file: required with operator.kind = "trace"')
        if segments:
            raise ScenarioError(
                'operator.segments: only used with operator.kind = "script" '
                "(set operator.segments = [] to drop them)"
            )
        file = _existing_file(file, base, "operator")
    elif file is not None:
        raise ScenarioError(
            f'operator.file: only used with operator.kind = "trace" (operator.kind is {kind!r})'
        )
    return OperatorConfig(kind=kind, segments=tuple(segments), file=file, scale=scale)


def _existing_file(value: Any, base: Path, table: str) -> str:
    key = f"{table}.file"
    text = _convert(value, str, key)
    if not text:
        raise ScenarioError(f"{key}: must not be empty")
    path = Path(text).expanduser()
    if not path.is_absolute():
        path = base / path
    path = path.resolve()
    if not path.is_file():
        raise ScenarioError(
            f"{key}: no such file {str(path)!r} (relative paths are resolved "
            f"against the scenario file's folder {str(base)!r})"
        )
    return str(path)


# ----------------------------------------------------------------------------------------------
# Typed conversion of flat tables


def _table(raw: Mapping[str, Any], key: str, parent: str) -> Mapping[str, Any]:
    path = f"{parent}.{key}" if parent else key
    value = raw.get(key, {})
    if not isinstance(value, Mapping):
        raise ScenarioError(f"{path}: expected a table, got {_describe(value)}")
    return value


def _check_keys(raw: Mapping[str, Any], allowed: Sequence[str], parent: str) -> None:
    for key in raw:
        if key not in allowed:
            path = f"{parent}.{key}" if parent else key
            close = difflib.get_close_matches(str(key), allowed, n=1, cutoff=0.5)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise ScenarioError(
                f"{path}: unknown key{hint}; valid keys{' of ' + parent if parent else ''}: "
                f"{', '.join(allowed)}"
            )


_hints = functools.cache(typing.get_type_hints)


def _build(cls: type, raw: Mapping[str, Any], path: str, defaults: Any = None) -> Any:
    """cls(**raw) with every value type-checked; absent keys take cls's (or defaults') values."""
    names = [f.name for f in dataclasses.fields(cls) if f.init]
    _check_keys(raw, names, path)
    hints = _hints(cls)
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name in raw:
            kwargs[f.name] = _convert(raw[f.name], hints[f.name], f"{path}.{f.name}")
        elif defaults is not None:
            kwargs[f.name] = getattr(defaults, f.name)
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise ScenarioError(f"{path}.{f.name}: missing (required in {path})")
    return cls(**kwargs)


def _describe(value: Any) -> str:
    kinds: dict[type, str] = {
        bool: "a boolean",
        int: "an integer",
        float: "a float",
        str: "a string",
        list: "an array",
        dict: "a table",
    }
    kind = kinds.get(type(value), type(value).__name__)
    return f"{kind} {value!r}" if not isinstance(value, dict | list) else kind


_EXPECTED = {int: "an integer", bool: "true or false", str: "a string"}


def _convert(value: Any, typ: Any, path: str) -> Any:
    """Check one TOML value against a field type (float, int, bool, str, tuple, X | None)."""
    origin = typing.get_origin(typ)
    if origin in (typing.Union, types.UnionType):
        (inner,) = [a for a in typing.get_args(typ) if a is not type(None)]
        return _convert(value, inner, path)
    if typ is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ScenarioError(f"{path}: expected a number, got {_describe(value)}")
        x = float(value)
        if not math.isfinite(x):
            raise ScenarioError(f"{path}: must be finite (got {x})")
        return x
    if typ in _EXPECTED:  # int, bool, str (a bool is not an integer here)
        if not isinstance(value, typ) or (typ is int and isinstance(value, bool)):
            raise ScenarioError(f"{path}: expected {_EXPECTED[typ]}, got {_describe(value)}")
        return value
    if origin is tuple:
        args = typing.get_args(typ)
        if not isinstance(value, list) or len(value) != len(args):
            raise ScenarioError(
                f"{path}: expected an array of {len(args)} numbers, got {_describe(value)}"
            )
        pairs = enumerate(zip(value, args, strict=True))
        return tuple(_convert(v, a, f"{path}[{i}]") for i, (v, a) in pairs)
    raise TypeError(f"{path}: unsupported field type {typ!r}")  # a bug here, not in the file


def _positive(x: float, path: str) -> None:
    if not x > 0:
        raise ScenarioError(f"{path}: must be > 0 (got {x})")


def _at_least(x: float, lo: float, path: str) -> None:
    if not x >= lo:
        raise ScenarioError(f"{path}: must be >= {lo} (got {x})")


def _one_of(value: str, choices: Sequence[str], path: str) -> None:
    if value not in choices:
        names = ", ".join(map(repr, choices))
        raise ScenarioError(f"{path}: must be one of {names} (got {value!r})")


def _all_positive(obj: Any, path: str) -> None:
    for f in dataclasses.fields(obj):
        _positive(getattr(obj, f.name), f"{path}.{f.name}")


# ----------------------------------------------------------------------------------------------
# Writing the resolved config


def scenario_to_dict(s: Scenario) -> dict[str, Any]:
    """The scenario as raw TOML tables (the inverse of scenario_from_dict; None fields left out)."""

    def flat(obj: Any) -> dict[str, Any]:
        out = {}
        for f in dataclasses.fields(obj):
            v = getattr(obj, f.name)
            if v is not None:
                out[f.name] = list(v) if isinstance(v, tuple) else v
        return out

    if len(s.offsets) >= 1 and all(l_j == s.offsets[0] for l_j in s.offsets):
        formation: dict[str, Any] = {"offset": list(s.offsets[0])}
    else:
        formation = {"offsets": [list(l_j) for l_j in s.offsets]}
    operator: dict[str, Any] = {"kind": s.operator.kind}
    if s.operator.file is not None:
        operator["file"] = s.operator.file
    operator["scale"] = flat(s.operator.scale)
    operator["segments"] = [flat(seg) for seg in s.operator.segments]
    return {
        "name": s.name,
        "description": s.description,
        "n_uavs": s.n_uavs,
        "dt": s.dt,
        "duration": s.duration,
        "seed": s.seed,
        "formation": formation,
        "vnf_gains": flat(s.vnf_gains),
        "local_gains": flat(s.local_gains),
        "airframe": flat(s.airframe),
        "aero": {"true": flat(s.true_aero), "estimated": flat(s.estimated_aero)},
        "wind": flat(s.wind),
        "initial": flat(s.initial),
        "operator": operator,
        "information": flat(s.information),
        "output": flat(s.output),
        "envelope": flat(s.envelope),
        "limits": flat(s.limits),
    }


def scenario_to_toml(s: Scenario) -> str:
    """The fully resolved scenario as TOML; load_scenario of it gives an equal Scenario."""
    header = f"# Resolved scenario {s.name!r}: every value, as the run used it.\n"
    return header + dumps_toml(scenario_to_dict(s))


def dumps_toml(table: Mapping[str, Any]) -> str:
    """A small TOML writer for str/int/float/bool, arrays, tables and arrays of tables."""
    lines: list[str] = []
    _write_table(table, [], lines)
    return "\n".join(lines).strip("\n") + "\n"


def _is_table_array(v: Any) -> bool:
    return isinstance(v, list) and bool(v) and all(isinstance(x, Mapping) for x in v)


def _write_table(table: Mapping[str, Any], path: list[str], lines: list[str]) -> None:
    def scalar(v: Any) -> bool:
        return not isinstance(v, Mapping) and not _is_table_array(v)

    for k, v in table.items():
        if scalar(v):
            lines.append(f"{_key(k)} = {_toml_value(v)}")
    for k, v in table.items():
        if isinstance(v, Mapping):
            sub = path + [k]
            if not v or any(scalar(x) for x in v.values()):
                lines += ["", f"[{'.'.join(map(_key, sub))}]"]
            _write_table(v, sub, lines)
    for k, v in table.items():
        if _is_table_array(v):
            sub = path + [k]
            for item in v:
                lines += ["", f"[[{'.'.join(map(_key, sub))}]]"]
                _write_table(item, sub, lines)


def _key(k: str) -> str:
    if k and all(c.isascii() and (c.isalnum() or c in "_-") for c in k):
        return k
    return _toml_string(k)


_ESCAPES = {'"': '\\"', "\\": "\\\\", "\n": "\\n", "\t": "\\t", "\r": "\\r"}


def _toml_string(s: str) -> str:
    def escape(c: str) -> str:
        if c in _ESCAPES:
            return _ESCAPES[c]
        return f"\\u{ord(c):04X}" if ord(c) < 0x20 or ord(c) == 0x7F else c

    return '"' + "".join(map(escape, s)) + '"'


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise ValueError(f"cannot write non-finite float {v}")
        return repr(v)  # shortest round-tripping form; always has '.' or 'e'
    if isinstance(v, str):
        return _toml_string(v)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, Mapping):
        return "{" + ", ".join(f"{_key(k)} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(f"cannot write {type(v).__name__} {v!r} as TOML")
