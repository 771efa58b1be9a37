"""The achieved real-time factor and the lag of the distributed platoon (docs/PERFORMANCE.md).

    python bench/live_pace.py [--agents 6,12,18,25] [--patterns chain,previous-tick]
                              [--pace realtime] [--duration 10] [--repeat 1]
                              [--hard-deadline]

runs ``platoon run paper --agents N --pace P --set duration=D`` for every N and pattern (no
monitor, no plots) and prints, per case, the median over the repeats of the world's achieved
real-time factor (``metrics.json`` ``distributed.world.real_time_factor``: simulated time over
the world's wall time), its p99 and largest lag behind the pace [s], the commands held (deadline
misses) and the outcome. At ``--pace max`` the lag is not defined and only the factor is
printed. With ``--hard-deadline`` the world holds every command that misses its tick (the
experiment's mode, ``platoon run --hard-deadline``) and the held column counts them. Each run is
bounded by the supervisor (``--start-timeout``) and by ``--timeout``.

To compare two commits (the lead's check of pace max), run it from each checkout in turn,
interleaved, on a quiet machine:

    for i in 1 2 3; do for wt in OLD NEW; do (cd $wt &&
        .venv/bin/python bench/live_pace.py --pace max --agents 25 --duration 20); done; done

(an older checkout without this script runs the same ``platoon run`` command and reads
``distributed.real_time_factor`` instead).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def one_run(
    n: int, pattern: str, pace: str, duration: float, timeout: float, hard: bool = False
) -> dict:
    with tempfile.TemporaryDirectory(prefix="live-pace-") as tmp:
        out = Path(tmp) / "run"
        argv = [sys.executable, "-m", "platoon.tools.cli", "run", "paper", "--agents", str(n),
                "--pace", pace, "--set", f"duration={duration:g}", "--set",
                f"information.pattern={pattern}", "--no-monitor", "--no-plots", "-q",
                "--out", str(out), *(["--hard-deadline"] if hard else [])]  # fmt: skip
        t0 = time.monotonic()
        proc = subprocess.run(argv, capture_output=True, text=True, timeout=timeout, check=False)
        wall = time.monotonic() - t0
        path = out / "metrics.json"
        if not path.exists():
            return {"code": proc.returncode, "wall": wall, "rtf": None, "lag": {}, "misses": None,
                    "outcome": "no metrics"}  # fmt: skip
        m = json.loads(path.read_text())
        d = m.get("distributed") or {}
        world = d.get("world") or {}
        return {
            "code": proc.returncode,
            "wall": wall,
            "rtf": world.get("real_time_factor", d.get("real_time_factor")),
            "lag": world.get("lag_s") or {},
            "misses": d.get("deadline_misses"),
            "outcome": (m.get("outcome") or {}).get("reason", "n/a"),
        }


def median(xs: list) -> float | None:
    xs = [x for x in xs if x is not None]
    return statistics.median(xs) if xs else None


def fmt(x: float | None, spec: str = ".3f") -> str:
    return "n/a" if x is None else format(x, spec)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--agents", default="6,12,18,25")
    p.add_argument("--patterns", default="chain,previous-tick")
    p.add_argument("--pace", default="realtime")
    p.add_argument("--duration", type=float, default=10.0, help="simulated seconds per run")
    p.add_argument("--repeat", type=int, default=1)
    p.add_argument("--timeout", type=float, default=600.0, help="per run [s]")
    p.add_argument("--hard-deadline", action="store_true", help="hold every late command")
    args = p.parse_args()
    mode = "hard deadline" if args.hard_deadline else "elastic"
    print(f"pace {args.pace} ({mode}), {args.duration:g} s simulated, median of {args.repeat}")
    print(f"{'agents':>6} {'pattern':>14} {'rtf':>7} {'lag p99 s':>9} {'lag max s':>9} "
          f"{'held':>6}  outcome")  # fmt: skip
    for n in [int(x) for x in args.agents.split(",")]:
        for pattern in args.patterns.split(","):
            runs = [one_run(n, pattern, args.pace, args.duration, args.timeout,
                            args.hard_deadline) for _ in range(args.repeat)]  # fmt: skip
            rtf = median([r["rtf"] for r in runs])
            p99 = median([r["lag"].get("p99") for r in runs])
            lmax = median([r["lag"].get("max") for r in runs])
            held = median([r["misses"] for r in runs])
            print(f"{n:>6} {pattern:>14} {fmt(rtf):>7} {fmt(p99):>9} {fmt(lmax):>9} "
                  f"{fmt(held, '.0f'):>6}  {runs[-1]['outcome']}", flush=True)  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
