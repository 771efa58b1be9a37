"""``platoon sim`` written durably as it goes: the run in segments of SEGMENT_S of simulated time
(tools/recorder.SEGMENT_S, 200 ticks at 100 Hz), each in ``<out>/segments/seg-<k0>.npz``
through the writer the recorder uses (tools/runfolder.SegmentFiles: a temporary name,
fsynced, renamed), and the run folder made from them at the end with bounded memory.

A segment holds the per-tick statistics of its ticks [k0, k1) (``stats.<field>``,
tools/recording.TickStats) and the recorded rows of those ticks (``rec.<field>``,
tools/recording.Recording; none with ``--no-record``). The engine (tools/simulation.run) fills
:class:`SimSegments` through its ``sinks`` in place of its in-memory builders, so memory does
not grow with the duration. At the end (the last tick, a divergence, or SIGINT / SIGTERM, which
end the run at its tick) :func:`write_segmented_folder` streams the segments, one at a time,
into timeseries.parquet (a row group per segment), the metrics (:class:`StreamedMetrics`, equal
to tools/metrics.compute_metrics and judge of the whole run) and the marker, then removes the
segments. The folder's config.toml and initial_state.npz are written before the first tick,
with status.json saying ``recording``: a process killed outright (SIGKILL) leaves them and every
segment up to its last one, which ``platoon check`` reads as a run aborted at that tick
(tools/check_folder.py). No plots (they need the whole recording in memory).
"""

from __future__ import annotations

import contextlib
import json
import math
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from platoon.common.roles import OUTCOME_EXIT
from platoon.model.envelope import report as envelope_report
from platoon.model.scenario import Scenario
from platoon.tools.metrics import (
    WINDOW_TOLERANCE_S,
    diverged_ticks,
    judge,
    outcome_reason,
    window_bounds,
)
from platoon.tools.recording import Recording, TickStats
from platoon.tools.runfolder import (
    FINISHED,
    SegmentFiles,
    atomic_path,
    fault_metrics,
    mark_status,
    write_inputs,
    write_json,
)
from platoon.tools.timeseries import TimeseriesWriter

SEGMENT_S = 2.0  # [s of simulated time] per segment (as tools/recorder.SEGMENT_S)
SIM_SEGMENT = "sim"  # the ``kind`` of a simulation's segment (meta)


class _Stream:
    """Rows of one builder (statistics by tick, or recorded rows) received in chunks, kept
    until a segment takes them: ``base`` is the index of the first row held."""

    def __init__(self) -> None:
        self.base = 0
        self.arrays: dict[str, np.ndarray] | None = None
        self.end = 0  # rows < end received

    def take(self, start: int, arrays: dict[str, np.ndarray]) -> None:
        if start != self.end:
            raise ValueError(f"rows from {start}, expected {self.end} (in order, no gap)")
        m = len(next(iter(arrays.values())))
        if self.arrays is None:
            self.arrays = {k: np.array(v) for k, v in arrays.items()}
        else:
            self.arrays = {k: np.concatenate([self.arrays[k], arrays[k]]) for k in self.arrays}
        self.end += m

    def cut(self, stop: int) -> dict[str, np.ndarray]:
        """The rows base .. stop - 1, dropped from the stream."""
        if self.arrays is None:
            return {}
        i = stop - self.base
        out = {k: v[:i] for k, v in self.arrays.items()}
        self.arrays = {k: v[i:] for k, v in self.arrays.items()}
        self.base = stop
        return out


class _Sink:
    """What tools.simulation.run fills in place of a TickStatsBuilder / RecordingBuilder."""

    def __init__(self, owner: SimSegments, stream: _Stream) -> None:
        self._owner, self._stream = owner, stream

    def set_rows(self, start: int, **arrays) -> None:
        self._stream.take(start, arrays)
        self._owner.write_ready()

    def build(self) -> SimSegments:
        self._owner.write_ready(final=True)
        return self._owner


class SimSegments(SegmentFiles):
    """The segments of one in-process run (module docstring): ``sinks`` go to
    tools.simulation.run; ``written``, ``bytes`` and ``next_tick`` say what is durable."""

    def __init__(self, out: Path, scenario: Scenario, *, record: bool,
                 segment_s: float = SEGMENT_S) -> None:  # fmt: skip
        super().__init__(out, max(1, round(segment_s / scenario.dt)))  # ticks per segment
        self.n = scenario.n_uavs
        self.every = scenario.output.record_every
        self.record = record
        self.stats, self.rec = _Stream(), _Stream()
        self.paths: list[Path] = []

    @property
    def sinks(self) -> tuple[_Sink, _Sink | None]:
        return _Sink(self, self.stats), (_Sink(self, self.rec) if self.record else None)

    def _rows_before(self, k: int) -> int:
        """Recorded rows of ticks < k (row r is tick r * every)."""
        return -(-k // self.every)

    def write_ready(self, *, final: bool = False) -> None:
        """Write every whole segment received (``final``: also the last, partial one)."""
        while True:
            k0 = self.next_tick
            k1 = k0 + self.size
            if final:
                k1 = min(k1, self.stats.end)
            if k1 <= k0 or self.stats.end < k1:
                return
            if self.record and self.rec.end < self._rows_before(k1) and not final:
                return
            arrays = {f"stats.{k}": v for k, v in self.stats.cut(k1).items()}
            if self.record:
                arrays |= {f"rec.{k}": v for k, v in self.rec.cut(self._rows_before(k1)).items()}
            self.paths.append(self.write(k0, k1, arrays, {"kind": SIM_SEGMENT, "n_uavs": self.n}))

    def chunks(self) -> Iterator[tuple[int, TickStats, Recording | None]]:
        """(k0, statistics, recording) of every segment, one at a time, in tick order."""
        stats_names = list(TickStats.field_specs())
        rec_names = list(Recording.field_specs(self.n))
        for path in self.paths:
            with np.load(path, allow_pickle=False) as z:
                meta = json.loads(str(z["meta"]))
                stats = TickStats(**{k: z[f"stats.{k}"] for k in stats_names})
                rec = None
                if self.record:
                    rec = Recording(**{k: z[f"rec.{k}"] for k in rec_names})
            yield int(meta["k0"]), stats, rec


class StreamedMetrics:
    """tools.metrics.compute_metrics and judge of a run, from its statistics in chunks (in tick
    order): the windows' maxima and the mean squares' sums, the first tick that diverged, the
    extremes; ``judge`` the first chunk with an outcome other than done."""

    def __init__(self, duration: float) -> None:
        self.duration = duration
        self.bounds = window_bounds(duration)
        self.win = {name: {"h_max": None, "e_max": None, "v_side_max": None, "h_ms": 0.0,
                           "e_ms": 0.0, "n": 0} for name in self.bounds}  # fmt: skip
        self.ext: dict[str, float | None] = dict.fromkeys(
            ("thrust_min", "thrust_max", "alpha_max", "body_rate_max")
        )
        self.diverged_at: float | None = None
        self.ticks = 0
        self.sim_s = 0.0
        self.verdict: dict | None = None

    @staticmethod
    def _join(a: float | None, b: np.ndarray, how) -> float | None:
        if b.size == 0:
            return a
        v = float(how(b))  # NaN propagates, as np.max of the whole run
        return v if a is None else float(how(np.array([a, v])))

    def add(self, k0: int, stats: TickStats, rec: Recording | None) -> None:
        for name, (start, stop) in self.bounds.items():
            sel = (stats.t >= start - WINDOW_TOLERANCE_S) & (stats.t <= stop + WINDOW_TOLERANCE_S)
            w = self.win[name]
            for f in ("h_max", "e_max", "v_side_max"):
                w[f] = self._join(w[f], getattr(stats, f)[sel], np.max)
            w["h_ms"] += float(np.sum(stats.h_ms[sel]))
            w["e_ms"] += float(np.sum(stats.e_ms[sel]))
            w["n"] += int(sel.sum())
        for f, how in (("thrust_min", np.min), ("thrust_max", np.max),
                       ("alpha_max", np.max), ("body_rate_max", np.max)):  # fmt: skip
            self.ext[f] = self._join(self.ext[f], getattr(stats, f), how)
        bad = diverged_ticks(stats)
        if self.diverged_at is None and bad.any():
            self.diverged_at = float(stats.t[np.argmax(bad)])
        if self.verdict is None and stats.n_ticks:
            relative = rec
            if rec is not None:  # judge counts ticks from the chunk's first
                relative = Recording(**{f: getattr(rec, f) for f in rec.__slots__ if f != "tick"},
                                     tick=rec.tick - k0)  # fmt: skip
            v = judge(stats, relative, n_ticks=stats.n_ticks - 1)
            if v["outcome"] != "done":
                v["tick"] += k0
                v["reason"] = outcome_reason(v)
                self.verdict = v
        self.ticks += stats.n_ticks
        if stats.n_ticks:
            self.sim_s = float(stats.t[-1])

    def metrics(self, wall_s: float) -> dict:
        def num(x: float | None) -> float | None:
            return x if x is not None and math.isfinite(x) else None

        out: dict = {}
        for name, w in self.win.items():
            n = w["n"]
            out[name] = {
                "h_max": num(w["h_max"]),
                "h_rms": num(math.sqrt(w["h_ms"] / n)) if n else None,
                "e_max": num(w["e_max"]),
                "e_rms": num(math.sqrt(w["e_ms"] / n)) if n else None,
                "v_side_max": num(w["v_side_max"]),
            }
        alpha = num(self.ext["alpha_max"])
        out |= {
            "diverged": self.diverged_at is not None,
            "diverged_at_s": self.diverged_at,
            "thrust_min": num(self.ext["thrust_min"]),
            "thrust_max": num(self.ext["thrust_max"]),
            "alpha_max_deg": None if alpha is None else math.degrees(alpha),
            "body_rate_max": num(self.ext["body_rate_max"]),
            "wall_s": num(wall_s),
            "duration_s": num(self.duration),
            "sim_s": num(self.sim_s),
            "real_time_factor": num(self.sim_s / wall_s) if wall_s > 0 else None,
        }
        return out

    def judge(self, n_ticks: int) -> dict:
        """tools.metrics.judge of the whole run."""
        if self.verdict is not None:
            return self.verdict
        out: dict = {"outcome": "done", "tick": None, "t": None, "uav": None, "quantity": None,
                     "value": None}  # fmt: skip
        if self.ticks < n_ticks + 1:
            last = self.ticks - 1
            out |= {"outcome": "stopped", "tick": last, "t": self.sim_s if last >= 0 else None}
        out["reason"] = outcome_reason(out)
        out["exit_status"] = OUTCOME_EXIT[out["outcome"]]
        return out


def open_segmented_folder(out: Path, scenario: Scenario, initial, faults_path: Path | None):
    """Before the first tick: the marker says ``recording``; config.toml, faults.toml and
    initial_state.npz (``initial``: model.tick.SimState) in place."""
    out.mkdir(parents=True, exist_ok=True)
    mark_status(out, complete=False, outcome="recording")
    write_inputs(out, scenario, initial, faults_path)


def write_segmented_folder(out: Path, scenario: Scenario, result, segments: SimSegments, *,
                           outcome: str = FINISHED, fault_counters=None) -> dict:  # fmt: skip
    """The run folder from the segments (module docstring), the marker last; returns the
    metrics. ``result``: tools.simulation.SimResult of the run (its wall time and envelope)."""
    mark_status(out, complete=False, outcome="writing")
    streamed = StreamedMetrics(scenario.duration)
    with contextlib.ExitStack() as files:
        writer = None
        if segments.record:
            tmp = files.enter_context(atomic_path(out / "timeseries.parquet"))
            writer = files.enter_context(contextlib.closing(TimeseriesWriter(tmp, scenario.n_uavs)))
        for k0, stats, rec in segments.chunks():
            streamed.add(k0, stats, rec)
            if writer is not None:
                writer.write(rec)  # type: ignore[arg-type]
    metrics = streamed.metrics(result.wall_s)
    verdict = streamed.judge(scenario.n_ticks)
    metrics["outcome"] = verdict
    metrics["diverged"] = verdict["outcome"] in ("non-finite", "limit", "vnf-speed")
    if result.envelope is not None:
        metrics["envelope"] = envelope_report(result.envelope, scenario.envelope, scenario.dt)
    if fault_counters is not None:
        metrics["faults"] = fault_metrics(fault_counters)
    metrics["segments"] = segments.summary()
    complete = outcome == FINISHED
    metrics["run_status"] = {"complete": complete, "outcome": outcome}
    write_json(out / "metrics.json", metrics)
    mark_status(out, complete=complete, outcome=outcome)
    segments.remove()  # superseded by the folder's files, which are in place
    return metrics
