"""The operator command u_user(t) of the forefront VNF {N1} and its exact time derivative (Sec. IV).

u_user = (u1, u2, u3) is the 3-DOF operator input: in the paper, the Cartesian position of a
haptic device. The leader VNF maps it (Sec. IV; docs/CONVENTIONS.md, "The leader VNF") to

    e1^T v_ref_dot = eta1 u1,   e3^T w_ref = -eta2 u2,   e2^T w_ref = -eta3 u3,

so u1 is a forward acceleration, u2 a yaw rate (u2 > 0 turns left in NED) and u3 a pitch rate
(u3 > 0 lowers the nose). The scales eta live in OperatorConfig.scale and are applied by the VNF,
not here. The VNF's update law differentiates w_ref, so it needs u_user_dot, and both must be
smooth; two sources are provided:

- ScriptedOperator: a sum of smooth trapezoids (model.scenario.Segment). Each is zero before
  `start`, rises over `ramp` seconds with the quintic smoothstep S(x) = 10x^3 - 15x^4 + 6x^5
  (C^2: S, S', S'' are 0/1, 0, 0 at both ends), holds `u`, and falls over the last `ramp`
  seconds to zero at `end`. Its time integral is u (end - start - ramp).
- TraceOperator: a recorded command (CSV "t,u1,u2,u3") interpolated by a clamped cubic spline
  (u_dot = 0 at both ends), holding the first/last sample outside the recorded interval.
"""

from __future__ import annotations

import csv
import math
import os
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, TextIO

import numpy as np
from platoon.model.scenario import OperatorConfig, Segment

if TYPE_CHECKING:  # scipy.interpolate is imported where a trace is read: not every role's start
    from scipy.interpolate import CubicSpline

TRACE_HEADER = ("t", "u1", "u2", "u3")
# A trace may also carry the derivative of u_user at each sample (what the operator station
# publishes): then it is replayed by a cubic Hermite interpolant, exact in u and u_dot at the
# samples, so a flight recorded at every tick replays to the same trajectory.
TRACE_HEADER_WITH_RATES = (*TRACE_HEADER, "du1", "du2", "du3")


@dataclass(frozen=True, slots=True, kw_only=True)
class ScriptedOperator:
    """u_user(t) as a sum of smooth trapezoids."""

    segments: tuple[Segment, ...]


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class TraceOperator:
    """u_user(t) interpolated from samples u[i] at strictly increasing times t[i]."""

    t: np.ndarray  # (T,) [s], T >= 2
    u: np.ndarray  # (T, 3)
    u_dot: np.ndarray | None = None  # (T, 3) recorded derivative: Hermite replay, else a spline
    spline: CubicSpline = field(init=False, repr=False)  # clamped: u_dot(t[0]) = u_dot(t[-1]) = 0

    def __post_init__(self) -> None:
        t = np.array(self.t, dtype=float)
        u = np.array(self.u, dtype=float)
        if t.ndim != 1 or t.size < 2:
            raise ValueError(f"trace: need at least 2 samples of t, got shape {t.shape}")
        if u.shape != (t.size, 3):
            raise ValueError(f"trace: u must have shape ({t.size}, 3), got {u.shape}")
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(u))):
            raise ValueError("trace: t and u must be finite")
        if not np.all(np.diff(t) > 0.0):
            raise ValueError("trace: t must be strictly increasing")
        t.setflags(write=False)
        u.setflags(write=False)
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "u", u)
        from scipy.interpolate import CubicHermiteSpline, CubicSpline  # noqa: PLC0415 (above)

        if self.u_dot is None:
            spline = CubicSpline(t, u, axis=0, bc_type="clamped")
        else:
            du = np.array(self.u_dot, dtype=float)
            if du.shape != u.shape or not np.all(np.isfinite(du)):
                raise ValueError(f"trace: u_dot must be finite with shape {u.shape}")
            du.setflags(write=False)
            object.__setattr__(self, "u_dot", du)
            spline = CubicHermiteSpline(t, u, du, axis=0)
        object.__setattr__(self, "spline", spline)


Operator = ScriptedOperator | TraceOperator


def operator_from_config(cfg: OperatorConfig) -> ScriptedOperator | TraceOperator:
    """The operator a scenario asks for (cfg.file is already resolved and checked to exist)."""
    if cfg.kind == "script":
        return ScriptedOperator(segments=cfg.segments)
    if cfg.kind == "trace":
        if cfg.file is None:
            raise ValueError('operator.file: required with operator.kind = "trace"')
        return load_trace(cfg.file)
    raise ValueError(f"operator.kind: unknown kind {cfg.kind!r}")


def smoothstep(x: float) -> tuple[float, float]:
    """Quintic smoothstep S(x) = 10x^3 - 15x^4 + 6x^5 on [0, 1] (clamped outside) and S'(x)."""
    if x <= 0.0:
        return 0.0, 0.0
    if x >= 1.0:
        return 1.0, 0.0
    x2 = x * x
    return x2 * x * (10.0 + x * (-15.0 + 6.0 * x)), 30.0 * x2 * (1.0 - x) ** 2


def segment_profile(seg: Segment, t: float) -> tuple[float, float]:
    """Shape of one trapezoid at time t: (p, dp/dt) with p in [0, 1]; u_user = sum p u."""
    if t <= seg.start or t >= seg.end:
        return 0.0, 0.0
    if t < seg.start + seg.ramp:
        s, ds = smoothstep((t - seg.start) / seg.ramp)
        return s, ds / seg.ramp
    if t > seg.end - seg.ramp:
        s, ds = smoothstep((seg.end - t) / seg.ramp)
        return s, -ds / seg.ramp
    return 1.0, 0.0


def command(op: ScriptedOperator | TraceOperator, t: float) -> tuple[np.ndarray, np.ndarray]:
    """(u_user (3,), u_user_dot (3,)) at time t [s]; the derivative is exact (analytic)."""
    t = float(t)
    if not math.isfinite(t):
        raise ValueError(f"command: t must be finite (got {t})")
    if isinstance(op, ScriptedOperator):
        u = np.zeros(3)
        u_dot = np.zeros(3)
        for seg in op.segments:
            p, dp = segment_profile(seg, t)
            if p != 0.0 or dp != 0.0:
                a = np.asarray(seg.u, dtype=float)
                u += p * a
                u_dot += dp * a
        return u, u_dot
    i = int(np.searchsorted(op.t, t))
    if op.u_dot is not None and i < len(op.t) and op.t[i] == t:
        return op.u[i].copy(), op.u_dot[i].copy()  # a recorded sample: exactly what was flown
    if t <= op.t[0]:
        return op.u[0].copy(), np.zeros(3)
    if t >= op.t[-1]:
        return op.u[-1].copy(), np.zeros(3)
    return np.asarray(op.spline(t), dtype=float), np.asarray(op.spline(t, 1), dtype=float)


def load_trace(path: str | os.PathLike[str]) -> TraceOperator:
    """Read a CSV trace with header "t,u1,u2,u3" (optionally ",du1,du2,du3": the recorded
    derivative); ValueError naming the file and line if bad."""
    name = os.fspath(path)
    try:
        fh = open(name, newline="", encoding="utf-8")  # noqa: SIM115 (closed below)
    except OSError as err:
        raise ValueError(f"{name}: cannot read the trace: {err.strerror or err}") from None
    try:
        return _read_trace(name, fh)
    except UnicodeDecodeError as err:
        raise ValueError(f"{name}: not UTF-8 text ({err.reason})") from None
    except csv.Error as err:
        raise ValueError(f"{name}: not a CSV trace ({err})") from None
    finally:
        fh.close()


def _read_trace(name: str, fh: TextIO) -> TraceOperator:
    """load_trace's reading of the open file ``fh``."""
    ts: list[float] = []
    us: list[list[float]] = []
    header: tuple[str, ...] | None = None
    rows = csv.reader(fh)
    for row in rows:
        line = rows.line_num
        cells = [c.strip() for c in row]
        if not any(cells):
            continue  # blank line
        if header is None:
            if tuple(cells) not in (TRACE_HEADER, TRACE_HEADER_WITH_RATES):
                want = min(  # the header it is nearest to
                    (TRACE_HEADER, TRACE_HEADER_WITH_RATES),
                    key=lambda h: len(set(h) ^ set(cells)),
                )
                missing = [c for c in want if c not in cells]
                extra = [c for c in cells if c not in want]
                which = "; ".join(
                    f"{what} column{'s' * (len(cols) > 1)} {','.join(cols)}"
                    for what, cols in (("missing", missing), ("extra", extra))
                    if cols
                )
                raise ValueError(
                    f"{name}:{line}: {which or 'columns out of order'}: expected the header "
                    f"{','.join(TRACE_HEADER)!r} (or {','.join(TRACE_HEADER_WITH_RATES)!r}), "
                    f"got {','.join(cells)!r}"
                )
            header = tuple(cells)
            continue
        if len(cells) != len(header):
            raise ValueError(
                f"{name}:{line}: expected {len(header)} columns "
                f"({','.join(header)}), got {len(cells)}"
            )
        try:
            values = [float(c) for c in cells]
        except ValueError:
            raise ValueError(f"{name}:{line}: not a number in {','.join(cells)!r}") from None
        bad = [c for c, v in zip(header, values, strict=True) if not math.isfinite(v)]
        if bad:
            raise ValueError(
                f"{name}:{line}: column {bad[0]}: NaN or infinite value in {','.join(cells)!r}"
            )
        if ts and not values[0] > ts[-1]:
            what = "duplicate t" if values[0] == ts[-1] else "t not sorted"
            raise ValueError(
                f"{name}:{line}: column t: {what}, it must be strictly increasing "
                f"(t = {values[0]!r} after {ts[-1]!r})"
            )
        ts.append(values[0])
        us.append(values[1:])
    last_line = rows.line_num
    if header is None:
        raise ValueError(f"{name}:1: empty file, expected the header {','.join(TRACE_HEADER)!r}")
    if len(ts) < 2:
        raise ValueError(f"{name}:{last_line}: need at least 2 samples, got {len(ts)}")
    samples = np.array(us)
    if header == TRACE_HEADER_WITH_RATES:
        return TraceOperator(t=np.array(ts), u=samples[:, :3], u_dot=samples[:, 3:])
    return TraceOperator(t=np.array(ts), u=samples)


def save_trace(path: str | os.PathLike[str], t: np.ndarray, u: np.ndarray) -> None:
    """Write a trace CSV that load_trace reads back bit for bit (shortest round-trip floats)."""
    trace = TraceOperator(t=t, u=u)  # validates shapes, finiteness and monotonicity
    with open(os.fspath(path), "w", newline="", encoding="utf-8") as fh:
        fh.write(",".join(TRACE_HEADER) + "\n")
        for ti, ui in zip(trace.t, trace.u, strict=True):
            fh.write(",".join(repr(float(x)) for x in (ti, *ui)) + "\n")


class TraceWriter:
    """Writes a trace CSV row by row as a flight goes (the format of save_trace, so load_trace
    reads it back bit for bit); line-buffered, so a killed writer leaves whole rows. Times must
    strictly increase."""

    def __init__(self, path: str | os.PathLike[str], *, rates: bool = False) -> None:
        self.path = os.fspath(path)
        self.rates = rates  # also write u_dot (du1..du3): exact replay (TRACE_HEADER_WITH_RATES)
        self.last_t: float | None = None
        self._fh = open(self.path, "w", newline="", encoding="utf-8", buffering=1)
        header = TRACE_HEADER_WITH_RATES if rates else TRACE_HEADER
        self._fh.write(",".join(header) + "\n")

    def write(self, t: float, u: np.ndarray, u_dot: np.ndarray | None = None) -> None:
        """Append the sample u_user(t) = u (3,) (and its derivative u_dot with ``rates``)."""
        values = [float(t), *(float(x) for x in np.asarray(u, dtype=float).reshape(3))]
        if self.rates:
            if u_dot is None:
                raise ValueError("trace: this writer records u_dot too")
            values += [float(x) for x in np.asarray(u_dot, dtype=float).reshape(3)]
        if not all(math.isfinite(v) for v in values):
            raise ValueError(f"trace: non-finite sample {values}")
        if self.last_t is not None and not values[0] > self.last_t:
            raise ValueError(f"trace: t must increase (t = {values[0]!r} after {self.last_t!r})")
        self._fh.write(",".join(repr(v) for v in values) + "\n")
        self.last_t = values[0]

    def close(self) -> None:
        self._fh.close()
