"""How steadily this machine runs a fixed piece of work: the host's stalls of the CPU.

    python bench/host_stalls.py [--seconds 10] [--sleep-ms 8]

Runs the same pure-Python loop (a few ms) again and again, with a sleep between runs as a paced
live run has, for ``--seconds``. It prints the median, p99 and largest wall time of the loop,
how many runs took over 3x the median, and the largest run's thread CPU time. On a virtual machine
whose host stalls the virtual CPU, the slow runs take that much longer in CPU time too: the
guest counts the stall as the thread's own time and cannot tell it from work. Such a stall makes
a paced tick late whatever the program does (tests/test_live_sim.py).
"""

from __future__ import annotations

import argparse
import time


def work() -> int:
    s = 0
    for i in range(20_000):
        s += i * i
    return s


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--sleep-ms", type=float, default=8.0)
    args = p.parse_args()
    runs: list[tuple[float, float]] = []
    end = time.perf_counter() + args.seconds
    while time.perf_counter() < end:
        t, c = time.perf_counter(), time.thread_time()
        work()
        runs.append((time.perf_counter() - t, time.thread_time() - c))
        time.sleep(args.sleep_ms / 1e3)
    runs.sort()
    n, median = len(runs), runs[len(runs) // 2][0]
    p99, (worst, worst_cpu) = runs[int(0.99 * n)][0], runs[-1]
    slow = sum(w > 3 * median for w, _ in runs)
    print(f"{n} runs: wall p50 {1e3 * median:.2f} ms, p99 {1e3 * p99:.2f} ms, max {1e3 * worst:.2f}"
          f" ms (its CPU time {1e3 * worst_cpu:.2f} ms); {slow} over 3x the median")  # fmt: skip


if __name__ == "__main__":
    main()
