"""Benchmark of the in-process simulation: real-time factor and cost per UAV-step.

    python bench/sim_speed.py [--n 25 100 1000 10000] [--seconds 80] [--repeat 3]
                              [--pattern chain|previous-tick] [--predictor] [--per-tick]

Runs the paper scenario (no recording: the numbers are the control law, the physics and the
per-tick statistics) for each N and prints the medians over the repeats of the wall time and of
the process's CPU time (time.process_time: on a shared machine the CPU time is disturbed less
by other work), the real-time factor (simulated over wall or CPU time) and the microseconds per
UAV-step, with the load average. Runs of more than 100 UAVs simulate at most 10 s, of more
than 1000 at most 2 s. The compiled code is loaded (or compiled, on a machine's first run)
before the clock starts. ``--per-tick``: the per-tick path (model/tick.step) instead of the
compiled chunks (model/chunk.py).
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

from platoon.model.scenario import load_scenario
from platoon.model.tick import warm_up
from platoon.tools.simulation import run


def measure(
    n: int, seconds: float, pattern: str, predictor: bool, fast: bool
) -> tuple[float, float]:
    sc = load_scenario(
        "paper",
        [
            f"n_uavs={n}",
            f"duration={seconds}",
            f'information.pattern="{pattern}"',
            f"information.predictor={str(predictor).lower()}",
        ],
    )
    t0, c0 = time.perf_counter(), time.process_time()
    run(sc, record=False, fast=fast)
    return time.perf_counter() - t0, time.process_time() - c0


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--n", type=int, nargs="+", default=[25, 100, 1000, 10000])
    p.add_argument("--seconds", type=float, default=80.0, help="simulated seconds per run")
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--pattern", default="chain", choices=["chain", "previous-tick"])
    p.add_argument("--predictor", action="store_true", help="propagate stale messages by age")
    p.add_argument("--per-tick", action="store_true", help="the per-tick path (model/tick.step)")
    args = p.parse_args()
    warm_up()
    tiny = ["n_uavs=3", "duration=0.05", f'information.pattern="{args.pattern}"',
            f"information.predictor={str(args.predictor).lower()}"]  # fmt: skip
    for fast in (True, False):  # the compiled chunk of the pattern too, on a tiny run
        run(load_scenario("paper", tiny), record=False, fast=fast)
    path = "per-tick path" if args.per_tick else "compiled chunks"
    print(f"{args.pattern}{' + predictor' if args.predictor else ''}, {path}, "
          f"medians of {args.repeat}")  # fmt: skip
    print(f"{'N':>6} {'sim s':>6} {'wall s':>8} {'x (wall)':>9} {'us/step':>8} "
          f"{'CPU s':>8} {'x (CPU)':>9} {'us/step':>8}  load")  # fmt: skip
    for n in args.n:
        seconds = args.seconds if n <= 100 else min(args.seconds, 10.0 if n <= 1000 else 2.0)
        runs = [measure(n, seconds, args.pattern, args.predictor, not args.per_tick)
                for _ in range(args.repeat)]  # fmt: skip
        wall = statistics.median(r[0] for r in runs)
        cpu = statistics.median(r[1] for r in runs)
        steps = n * (round(seconds / 0.01) + 1)
        print(
            f"{n:6d} {seconds:6.0f} {wall:8.2f} {seconds / wall:9.1f} {wall / steps * 1e6:8.2f} "
            f"{cpu:8.2f} {seconds / cpu:9.1f} {cpu / steps * 1e6:8.2f}  "
            f"{os.getloadavg()[0]:.1f}",
            flush=True,
        )


if __name__ == "__main__":
    main()
