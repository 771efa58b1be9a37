"""Benchmark of the in-process simulation: real-time factor and cost per UAV-step.

    python bench/sim_speed.py [--n 25 100 1000 10000] [--seconds 80] [--repeat 3]
                              [--pattern chain|previous-tick] [--predictor]

Runs the paper scenario (no recording: the numbers are the control law, the physics and the
per-tick statistics) for each N and prints the median over the repeats. Runs of more than 100
UAVs simulate at most 10 s, of more than 1000 at most 2 s. The compiled law is loaded (or
compiled, on a machine's first run) before the clock starts.
"""

from __future__ import annotations

import argparse
import statistics
import time

from platoon.model.scenario import load_scenario
from platoon.model.tick import warm_up
from platoon.tools.simulation import run


def measure(n: int, seconds: float, pattern: str, predictor: bool) -> float:
    sc = load_scenario(
        "paper",
        [
            f"n_uavs={n}",
            f"duration={seconds}",
            f'information.pattern="{pattern}"',
            f"information.predictor={str(predictor).lower()}",
        ],
    )
    t0 = time.perf_counter()
    run(sc, record=False)
    return time.perf_counter() - t0


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--n", type=int, nargs="+", default=[25, 100, 1000, 10000])
    p.add_argument("--seconds", type=float, default=80.0, help="simulated seconds per run")
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--pattern", default="chain", choices=["chain", "previous-tick"])
    p.add_argument("--predictor", action="store_true", help="propagate stale messages by age")
    args = p.parse_args()
    warm_up()
    print(f"{'N':>6} {'sim s':>6} {'wall s (median)':>16} {'real-time x':>12} {'us/UAV-step':>12}")
    for n in args.n:
        seconds = args.seconds if n <= 100 else min(args.seconds, 10.0 if n <= 1000 else 2.0)
        walls = [measure(n, seconds, args.pattern, args.predictor) for _ in range(args.repeat)]
        wall = statistics.median(walls)
        steps = n * (round(seconds / 0.01) + 1)
        print(
            f"{n:6d} {seconds:6.0f} {wall:16.2f} {seconds / wall:12.1f} {wall / steps * 1e6:12.1f}",
            flush=True,
        )


if __name__ == "__main__":
    main()
