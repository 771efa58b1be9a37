"""The run folder every run writes: the resolved config, the time series, metrics and plots.

config.toml         the fully resolved scenario (loadable by ``platoon sim``)
initial_state.npz   every VNF's and UAV's initial state (scenario key ``initial.file``)
timeseries.parquet  one row per recorded tick and UAV (tools/timeseries.py)
metrics.json        windowed formation/tracking errors and run figures (tools/metrics.py)
h.png, e.png, v_side.png, trajectory.png, states.png   (tools/plots.py)
"""

from __future__ import annotations

from pathlib import Path

from common.scenario import Scenario, scenario_to_toml
from tools.metrics import compute_metrics, write_metrics
from tools.plots import plot_run
from tools.simulation import SimResult, save_initial_state
from tools.timeseries import write_timeseries


def write_run_folder(
    out: Path, scenario: Scenario, result: SimResult, *, plots: bool = True
) -> dict:
    """Write every output of a finished run into ``out`` (created); returns the metrics."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.toml").write_text(scenario_to_toml(scenario))
    save_initial_state(out / "initial_state.npz", result.initial)
    metrics = compute_metrics(result.stats, duration=scenario.duration, wall_s=result.wall_s)
    write_metrics(out / "metrics.json", metrics)
    if result.recording is not None:
        write_timeseries(out / "timeseries.parquet", result.recording)
        if plots:
            plot_run(result.recording, result.stats, out)
    return metrics
