"""Benchmark of authentication and access control: the real-time factor of ``platoon run`` with
and without them, interleaved.

    python bench/security.py [--agents 25] [--seconds 10] [--repeat 3]

"with": ``platoon run`` as shipped (its embedded router checks every client's user and password
and applies the run's deny-by-default access control, common/access.py). "without": the same
run joining (``--connect``) a router started here without ``--security``, where any client may
do anything. Each repeat runs both, alternating which goes first; it prints every run's
real-time factor (metrics.json ``distributed.real_time_factor``) and the medians.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from platoon.common.router import free_port

ROOT = Path(__file__).resolve().parents[1]


def one_run(agents: int, seconds: float, out: Path, connect: str | None) -> float:
    argv = [sys.executable, "-m", "platoon.tools", "run", "paper", "--agents", str(agents),
            "--pace", "max", "--set", f"duration={seconds}", "--out", str(out), "--no-monitor",
            "--no-plots", "-q"]  # fmt: skip
    if connect is not None:
        argv += ["--connect", connect]
    done = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=900)
    if done.returncode != 0:
        raise SystemExit(f"run failed ({done.returncode}): {done.stdout[-2000:]}")
    metrics = json.loads((out / "metrics.json").read_text())
    return float(metrics["distributed"]["real_time_factor"])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--agents", type=int, default=25)
    p.add_argument("--seconds", type=float, default=10.0, help="flight duration of each run")
    p.add_argument("--repeat", type=int, default=3)
    args = p.parse_args()
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = subprocess.Popen(
        [sys.executable, "-m", "platoon.common.router", "--listen", endpoint,
         "--log-level", "WARNING"],
        cwd=ROOT, stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    rtf: dict[str, list[float]] = {"with": [], "without": []}
    try:
        assert router.stdout is not None and router.stdout.readline().startswith("READY")
        with tempfile.TemporaryDirectory(prefix="bench-security-") as tmp:
            for i in range(args.repeat):
                order = ("with", "without") if i % 2 == 0 else ("without", "with")
                for kind in order:
                    out = Path(tmp) / f"{kind}-{i}"
                    value = one_run(
                        args.agents, args.seconds, out, None if kind == "with" else endpoint
                    )
                    rtf[kind].append(value)
                    print(f"repeat {i + 1} {kind:>7} auth+ACL: real-time factor {value:.3f}x")
    finally:
        router.terminate()
        router.wait(10)
    w, wo = statistics.median(rtf["with"]), statistics.median(rtf["without"])
    print(f"median real-time factor, {args.agents} agents, pace max, {args.seconds:g} s flight, "
          f"{args.repeat} repeats: with auth+ACL {w:.3f}x, without {wo:.3f}x "
          f"({100 * (w / wo - 1):+.1f} %)")  # fmt: skip


if __name__ == "__main__":
    main()
