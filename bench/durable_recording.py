"""The cost of durable recording: the distributed run's real-time factor with the recorder's
segments and the supervisor's replay (the default) and without them (``--no-durable-recording``:
the run folder written at the end only), interleaved so that both see the same machine.

    python bench/durable_recording.py [--agents 25] [--seconds 20] [--repeat 3]

Each repeat runs ``platoon run paper --agents N --pace max --no-monitor --no-plots`` once in each
mode (alternating which goes first) and reads ``distributed.real_time_factor`` of metrics.json;
prints every figure, the medians and the load average (1 min) before and after: the figures
are only comparable on a quiet machine. Bounded: each run is given ``--max-wall`` seconds.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path


def one(agents: int, seconds: float, durable: bool, out: Path, max_wall: float) -> float | None:
    argv = [sys.executable, "-m", "platoon.tools", "run", "paper", "--agents", str(agents),
            "--pace", "max", "--set", f"duration={seconds:g}", "--no-monitor", "--no-plots",
            "-q", "--out", str(out), "--overwrite"]  # fmt: skip
    if not durable:
        argv.append("--no-durable-recording")
    try:
        subprocess.run(argv, capture_output=True, timeout=max_wall, check=False)
    except subprocess.TimeoutExpired:
        return None
    try:
        d = json.loads((out / "metrics.json").read_text())["distributed"]
    except (OSError, ValueError, KeyError):
        return None
    return d.get("real_time_factor")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--agents", type=int, default=25)
    p.add_argument("--seconds", type=float, default=20.0, help="simulated seconds per run")
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--max-wall", type=float, default=600.0, help="bound per run [s]")
    args = p.parse_args()
    got: dict[bool, list[float]] = {True: [], False: []}
    print(f"load average before: {os.getloadavg()[0]:.2f} ({os.cpu_count()} CPUs)", flush=True)
    with tempfile.TemporaryDirectory(prefix="bench-durable-") as tmp:
        for i in range(args.repeat):
            for durable in (True, False) if i % 2 == 0 else (False, True):
                rtf = one(args.agents, args.seconds, durable, Path(tmp) / "run", args.max_wall)
                label = "durable" if durable else "at-end "
                print(f"repeat {i + 1} {label} RTF {rtf if rtf is None else f'{rtf:.3f}'}",
                      flush=True)  # fmt: skip
                if rtf is not None:
                    got[durable].append(rtf)
    for durable, label in ((True, "durable (segments + replay)"), (False, "at the end only")):
        vals = got[durable]
        med = f"{statistics.median(vals):.3f}" if vals else "n/a"
        print(f"{label:28s} median RTF {med} over {len(vals)} runs", flush=True)
    print(f"load average after: {os.getloadavg()[0]:.2f}", flush=True)
    if got[True] and got[False]:
        ratio = statistics.median(got[True]) / statistics.median(got[False])
        print(f"durable / at-end: {ratio:.3f}", flush=True)


if __name__ == "__main__":
    main()
