"""Benchmark of a run folder's outputs: the Parquet time series and the PNG plots of a full run.

    python bench/outputs.py [--seconds 80] [--repeat 3]

Simulates the paper scenario in process (recorded every tick: 8001 rows x 25 UAVs for 80 s),
then writes its time series (tools/timeseries.py) and its plots (tools/plots.py) ``--repeat``
times each into a temporary folder and prints the median wall time of each.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

from platoon.model.scenario import load_scenario
from platoon.tools.plots import plot_run
from platoon.tools.simulation import run
from platoon.tools.timeseries import write_timeseries


def timed(fn) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--seconds", type=float, default=80.0, help="simulated seconds")
    p.add_argument("--repeat", type=int, default=3)
    args = p.parse_args()
    result = run(load_scenario("paper", [f"duration={args.seconds}"]))
    rec, stats = result.recording, result.stats
    print(f"paper scenario, {args.seconds:g} s: {len(rec.tick)} rows x {rec.vnf_p.shape[1]} UAVs")
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        write = [
            timed(lambda: write_timeseries(out / "ts.parquet", rec)) for _ in range(args.repeat)
        ]
        plots = [timed(lambda: plot_run(rec, stats, out / "plots")) for _ in range(args.repeat)]
    print(f"time series (Parquet): median {statistics.median(write):.2f} s of {args.repeat}")
    print(f"plots (5 PNG):         median {statistics.median(plots):.2f} s of {args.repeat}")


if __name__ == "__main__":
    main()
