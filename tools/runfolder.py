"""The run folder every run writes: the resolved config, the time series, metrics and plots.

config.toml         the fully resolved scenario (loadable by ``platoon sim``)
initial_state.npz   every VNF's and UAV's initial state (scenario key ``initial.file``)
timeseries.parquet  one row per recorded tick and UAV (tools/timeseries.py)
metrics.json        windowed formation/tracking errors and run figures (tools/metrics.py); with
                    faults also a ``faults`` section (:func:`fault_metrics`)
faults.toml         the faults file of the run, copied as given (runs with ``--faults`` only)
h.png, e.png, v_side.png, trajectory.png, states.png   (tools/plots.py)
"""

from __future__ import annotations

import shutil
from pathlib import Path

from platoon.model.scenario import Scenario, scenario_to_toml
from platoon.model.tick import FaultCounters, save_initial_state
from platoon.tools.metrics import compute_metrics, judge, write_metrics
from platoon.tools.plots import plot_run
from platoon.tools.simulation import SimResult
from platoon.tools.timeseries import write_timeseries


def fault_metrics(counters: FaultCounters) -> dict:
    """The ``faults`` section of metrics.json: what the faults did over the whole run.

    refused            refused deliveries per reason (corrupt, duplicate, out-of-order)
    refused_total      their sum
    safe_flight_ticks  follower-ticks flown in safe flight (past the staleness limit)
    max_age_ticks      the oldest predecessor data any follower used, in ticks
    """
    refused = {reason: int(n) for reason, n in sorted(counters.refused)}
    return {
        "refused": refused,
        "refused_total": sum(refused.values()),
        "safe_flight_ticks": int(counters.safe_flight_ticks),
        "max_age_ticks": int(counters.max_age_ticks),
    }


def write_run_folder(
    out: Path,
    scenario: Scenario,
    result: SimResult,
    *,
    plots: bool = True,
    faults_path: Path | None = None,
    fault_counters: FaultCounters | None = None,
) -> dict:
    """Write every output of a finished run into ``out`` (created); returns the metrics.
    ``faults_path``: the run's faults file, copied as faults.toml; ``fault_counters`` (the
    simulation's ``result.final.counters``): the ``faults`` section of metrics.json."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.toml").write_text(scenario_to_toml(scenario))
    if faults_path is not None:
        shutil.copyfile(faults_path, out / "faults.toml")
    save_initial_state(out / "initial_state.npz", result.initial)
    metrics = compute_metrics(result.stats, duration=scenario.duration, wall_s=result.wall_s)
    outcome = judge(result.stats, getattr(result, "recording", None), n_ticks=scenario.n_ticks)
    metrics["outcome"] = outcome  # tools/metrics.judge: checked at every tick
    metrics["diverged"] = outcome["outcome"] in ("non-finite", "limit", "vnf-speed")
    if fault_counters is not None:
        metrics["faults"] = fault_metrics(fault_counters)
    write_metrics(out / "metrics.json", metrics)
    if result.recording is not None:
        write_timeseries(out / "timeseries.parquet", result.recording)
        if plots:
            plot_run(result.recording, result.stats, out)
    return metrics
