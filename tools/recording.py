"""What a simulation run records: cheap per-tick statistics and the decimated full state.

The engine fills two preallocated builders (no list appends in the loop) and freezes them at the
end of the run:

* ``TickStats``: one entry per simulated tick (full rate). Scalars only: what ``tools.metrics``
  needs to score a run.
* ``Recording``: the full state at every k-th tick, for the time-series file
  (``tools.timeseries``) and the plots (``tools.plots``).

Symbols (model/states.py; NED inertial frame {O}, e1 north, e2 east, e3 down):
    p_N, R_N   VNF position in {O} [m] and attitude (body -> {O})
    s, s_dot   VNF forward speed [m/s] (v_N = s e1, constraint (2)) and its rate [m/s^2]
    w          VNF body rate omega_N [rad/s]
    u_LI       roll-law state of (11) [rad/s]; theta the filtered bank-angle error of (12) [rad]
    p_B, R_B   UAV position in {O} [m] and attitude (body -> {O}); p_B_dot its velocity in {O}
    f_t        thrust along the body e1 [N]; the command is (f_t_dot, omega_B) of (24)-(27)
    h          formation error h_j,j+1 of link j -> j+1, in {O} [m] (Sec. III, (5))
    e          tracking error e_j = p_B - p_N of UAV j, in {O} [m]
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Generic, TypeVar

import numpy as np

_F = np.float64
T = TypeVar("T")  # the frozen result: TickStats or Recording


@dataclass(frozen=True, slots=True, kw_only=True)
class TickStats:
    """Per-tick statistics of a run, T entries (every simulated tick).

    Fields, all shape (T,) float64 unless stated:
        t              simulation time [s]
        h_max          max over links of |h_j,j+1| [m]; 0 for a single UAV (no links)
        h_ms           mean over links of |h_j,j+1|^2 [m^2]; 0 for a single UAV
        e_max          max over UAVs of |e_j| = |p_B - p_N| [m]
        e_ms           mean over UAVs of |e_j|^2 [m^2]
        v_side_max     max over UAVs of |v(2)| = |e2^T R_B^T (p_B_dot - v_w)|, the sideways
                       air-relative velocity, which defines sideslip [m/s]
        thrust_min     min over UAVs of f_t [N]
        thrust_max     max over UAVs of f_t [N]
        alpha_max      max over UAVs of |angle of attack| [rad]
        body_rate_max  max over UAVs of |omega_B| [rad/s]
        finite         (T,) bool: every state of every UAV and VNF is finite at that tick
    """

    t: np.ndarray
    h_max: np.ndarray
    h_ms: np.ndarray
    e_max: np.ndarray
    e_ms: np.ndarray
    v_side_max: np.ndarray
    thrust_min: np.ndarray
    thrust_max: np.ndarray
    alpha_max: np.ndarray
    body_rate_max: np.ndarray
    finite: np.ndarray

    @staticmethod
    def field_specs() -> dict[str, tuple[tuple[int, ...], np.dtype]]:
        """Trailing shape (after the tick axis) and dtype of each field, in field order."""
        specs = {f.name: ((), np.dtype(_F)) for f in fields(TickStats)}
        specs["finite"] = ((), np.dtype(bool))
        return specs

    @property
    def n_ticks(self) -> int:
        return self.t.shape[0]

    def __post_init__(self) -> None:
        _validate(self, self.field_specs(), "TickStats")


@dataclass(frozen=True, slots=True, kw_only=True)
class Recording:
    """Decimated full state of a run: T' rows (recorded ticks), N UAVs (and N VNFs).

    Row r is simulation tick ``tick[r]``. Index j along the UAV axis is UAV j+1 (the leader is
    index 0). All float fields are float64.

    Fields:
        tick       (T',) int64     index of the simulated tick
        t          (T',)           simulation time [s]
        vnf_p      (T', N, 3)      p_N, VNF position in {O} (NED) [m]
        vnf_R      (T', N, 3, 3)   R_N, VNF attitude, body {N} -> {O}
        vnf_s      (T', N)         s, VNF forward speed, v_N = s e1 in {N} [m/s]
        vnf_s_dot  (T', N)         s_dot [m/s^2]
        vnf_w      (T', N, 3)      w = omega_N, VNF body rate in {N} [rad/s]
        vnf_u_LI   (T', N)         u_LI, roll-law state of (11) [rad/s]
        vnf_theta  (T', N)         theta, filtered bank-angle error of (12) [rad]
        uav_p      (T', N, 3)      p_B, UAV position in {O} (NED) [m]
        uav_R      (T', N, 3, 3)   R_B, UAV attitude, body {B} -> {O}
        uav_p_dot  (T', N, 3)      p_B_dot, UAV velocity in {O} [m/s]
        uav_f_t    (T', N)         f_t, thrust along body e1 [N]
        f_t_dot    (T', N)         thrust-rate command applied at that tick [N/s]
        omega_B    (T', N, 3)      body-rate command applied at that tick, in {B} [rad/s]
        v_air      (T', N, 3)      v = R_B^T (p_B_dot - v_w), air-relative velocity in {B}: what
                                   the aerodynamics see, defines alpha, beta, airspeed [m/s]
        v_body     (T', N, 3)      v_B = R_B^T p_B_dot, inertial velocity in {B} [m/s]
        h          (T', N-1, 3)    h_j,j+1, formation error of link j -> j+1 (index j-1), in {O}
                                   [m]
        e          (T', N, 3)      e_j = p_B - p_N, tracking error in {O} [m]
        v_side     (T', N)         v(2) = e2^T R_B^T (p_B_dot - v_w), sideways air-relative
                                   velocity (sideslip: beta = asin(v(2) / |v|)) [m/s]
        alpha      (T', N)         angle of attack [rad]
        beta       (T', N)         sideslip angle [rad]
        airspeed   (T', N)         |air-relative velocity| [m/s]
    """

    tick: np.ndarray
    t: np.ndarray
    vnf_p: np.ndarray
    vnf_R: np.ndarray
    vnf_s: np.ndarray
    vnf_s_dot: np.ndarray
    vnf_w: np.ndarray
    vnf_u_LI: np.ndarray
    vnf_theta: np.ndarray
    uav_p: np.ndarray
    uav_R: np.ndarray
    uav_p_dot: np.ndarray
    uav_f_t: np.ndarray
    f_t_dot: np.ndarray
    omega_B: np.ndarray
    v_air: np.ndarray
    v_body: np.ndarray
    h: np.ndarray
    e: np.ndarray
    v_side: np.ndarray
    alpha: np.ndarray
    beta: np.ndarray
    airspeed: np.ndarray

    @staticmethod
    def field_specs(n_uavs: int) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
        """Trailing shape (after the row axis) and dtype of each field, in field order."""
        if n_uavs < 1:
            raise ValueError(f"n_uavs must be >= 1, got {n_uavs}")
        n = n_uavs
        f64 = np.dtype(_F)
        shapes: dict[str, tuple[int, ...]] = {
            "tick": (),
            "t": (),
            "vnf_p": (n, 3),
            "vnf_R": (n, 3, 3),
            "vnf_s": (n,),
            "vnf_s_dot": (n,),
            "vnf_w": (n, 3),
            "vnf_u_LI": (n,),
            "vnf_theta": (n,),
            "uav_p": (n, 3),
            "uav_R": (n, 3, 3),
            "uav_p_dot": (n, 3),
            "uav_f_t": (n,),
            "f_t_dot": (n,),
            "omega_B": (n, 3),
            "v_air": (n, 3),
            "v_body": (n, 3),
            "h": (n - 1, 3),
            "e": (n, 3),
            "v_side": (n,),
            "alpha": (n,),
            "beta": (n,),
            "airspeed": (n,),
        }
        specs = {k: (v, f64) for k, v in shapes.items()}
        specs["tick"] = ((), np.dtype(np.int64))
        return specs

    @property
    def n_rows(self) -> int:
        return self.t.shape[0]

    @property
    def n_uavs(self) -> int:
        return self.vnf_p.shape[1]

    def __post_init__(self) -> None:
        if np.ndim(self.vnf_p) != 3:
            raise ValueError(f"Recording.vnf_p must be (T', N, 3), got {np.shape(self.vnf_p)}")
        _validate(self, self.field_specs(self.vnf_p.shape[1]), "Recording")


def _validate(obj, specs: dict[str, tuple[tuple[int, ...], np.dtype]], what: str) -> None:
    """Every field an ndarray of the spec's dtype and shape (T, *trailing), one common T."""
    n_rows = None
    for name, (trailing, dtype) in specs.items():
        a = getattr(obj, name)
        if not isinstance(a, np.ndarray):
            raise TypeError(f"{what}.{name} must be a numpy array, got {type(a).__name__}")
        if a.dtype != dtype:
            raise TypeError(f"{what}.{name} must have dtype {dtype}, got {a.dtype}")
        if n_rows is None and a.ndim >= 1:
            n_rows = a.shape[0]
        if a.shape != (n_rows, *trailing):
            raise ValueError(f"{what}.{name} must have shape {(n_rows, *trailing)}, got {a.shape}")


class _Builder(Generic[T]):
    """Preallocated arrays of a known capacity filled one row at a time.

    ``set(i, **arrays)`` writes row i of the named fields (any subset per call; each value must
    have exactly the field's trailing shape). ``build()`` returns the frozen result with the rows
    0 .. n-1, where n is one past the highest row set (a run that stops early, e.g. on divergence,
    gives a shorter result); every field of each of those rows must have been set. The arrays are
    handed over read-only, and the builder cannot be used afterwards.
    """

    def __init__(self, cls: type[T], capacity: int, specs) -> None:
        if capacity < 0:
            raise ValueError(f"capacity must be >= 0, got {capacity}")
        self._cls = cls
        self._capacity = capacity
        self._specs = specs
        self._arrays = {
            name: np.full((capacity, *trailing), np.nan if dtype.kind == "f" else 0, dtype=dtype)
            for name, (trailing, dtype) in specs.items()
        }
        self._filled = {name: np.zeros(capacity, dtype=bool) for name in specs}
        self._n_set = 0
        self._built = False

    def _trailing(self, name: str) -> tuple[int, ...]:
        spec = self._specs.get(name)
        if spec is None:
            raise KeyError(f"unknown field {name!r} of {self._cls.__name__}")
        return spec[0]

    def set(self, i: int, **arrays) -> None:
        if self._built:
            raise RuntimeError("set() after build()")
        if not 0 <= i < self._capacity:
            raise IndexError(f"row {i} out of range 0..{self._capacity - 1}")
        for name, value in arrays.items():
            trailing = self._trailing(name)
            if np.shape(value) != trailing:
                raise ValueError(
                    f"{self._cls.__name__}.{name}: row must have shape {trailing}, "
                    f"got {np.shape(value)}"
                )
            self._arrays[name][i] = value
            self._filled[name][i] = True
        self._n_set = max(self._n_set, i + 1)

    def set_rows(self, start: int, **arrays) -> None:
        """Write rows start .. start + m - 1 of the named fields from (m, *trailing) arrays."""
        if self._built:
            raise RuntimeError("set_rows() after build()")
        for name, value in arrays.items():
            trailing = self._trailing(name)
            value = np.asarray(value)
            m = len(value)
            if value.shape[1:] != trailing or not 0 <= start <= start + m <= self._capacity:
                raise ValueError(
                    f"{self._cls.__name__}.{name}: rows {start}..{start + m - 1} of shape "
                    f"{trailing} do not fit (got {value.shape})"
                )
            self._arrays[name][start : start + m] = value
            self._filled[name][start : start + m] = True
            self._n_set = max(self._n_set, start + m)

    def build(self) -> T:
        if self._built:
            raise RuntimeError("build() called twice")
        n = self._n_set
        missing = [name for name, f in self._filled.items() if not f[:n].all()]
        if missing:
            raise ValueError(
                f"{self._cls.__name__}: rows < {n} not set for fields {', '.join(missing)}"
            )
        out = {name: a[:n] for name, a in self._arrays.items()}
        for view in out.values():
            view.flags.writeable = False
        self._built = True
        return self._cls(**out)


class TickStatsBuilder(_Builder[TickStats]):
    """Fills a ``TickStats`` of at most ``n_ticks`` entries (see ``_Builder``)."""

    def __init__(self, n_ticks: int) -> None:
        super().__init__(TickStats, n_ticks, TickStats.field_specs())


class RecordingBuilder(_Builder[Recording]):
    """Fills a ``Recording`` of at most ``n_rows`` rows for ``n_uavs`` UAVs (see ``_Builder``)."""

    def __init__(self, n_rows: int, n_uavs: int) -> None:
        super().__init__(Recording, n_rows, Recording.field_specs(n_uavs))
