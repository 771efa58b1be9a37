"""Does the in-process simulation still compute what it did? Runs nine `platoon sim` cases into a
folder and compares two such folders: every number of metrics.json and every column of every
time series (Parquet), printing the largest absolute difference per case.

    python bench/sim_agreement.py run DIR        # the nine runs (80 s, 25 UAVs, no plots)
    python bench/sim_agreement.py compare A B    # max |difference| per case and overall

The cases: paper in the chain, in previous-tick, in previous-tick with the predictor; paper in
previous-tick with the shipped fault plans delay2-loss20, delay2-loss20-propagate and
kill-agent12 (a process fault: the simulation runs its receiver policy only); the east,
echelon and v scenarios. Run it from one checkout, then from another, then compare.
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

PT = 'information.pattern="previous-tick"'
CASES: dict[str, list[str]] = {
    "paper-chain": ["paper"],
    "paper-previous-tick": ["paper", "--set", PT],
    "paper-predictor": ["paper", "--set", PT, "--set", "information.predictor=true"],
    "fault-delay2-loss20": ["paper", "--set", PT, "--faults", "delay2-loss20"],
    "fault-delay2-loss20-propagate": ["paper", "--set", PT, "--faults", "delay2-loss20-propagate"],
    "fault-kill-agent12": ["paper", "--set", PT, "--faults", "kill-agent12"],
    "east": ["east"],
    "echelon": ["echelon"],
    "v": ["v"],
}
SKIP_KEYS = {"wall_s", "real_time_factor", "created", "started", "finished", "git", "host"}


def run_all(out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    for name, args in CASES.items():
        folder = out / name
        cmd = [sys.executable, "-m", "platoon.tools", "sim", *args, "--out", str(folder),
               "--no-plots", "--overwrite", "-q"]  # fmt: skip
        done = subprocess.run(cmd, capture_output=True, text=True)
        print(f"{name}: exit {done.returncode}", flush=True)


def _leaves(doc: object, prefix: str = "") -> dict[str, object]:
    if isinstance(doc, dict):
        items = [(k, v) for k, v in doc.items() if k not in SKIP_KEYS]
    elif isinstance(doc, list):
        items = list(enumerate(doc))
    else:
        return {prefix.rstrip("."): doc}
    out: dict[str, object] = {}
    for k, v in items:
        out |= _leaves(v, f"{prefix}{k}.")
    return out


def _diff(a: object, b: object) -> float:
    """|a - b| for numbers (0 for equal non-numbers and for two NaNs, inf for a mismatch)."""
    if isinstance(a, bool) or isinstance(b, bool) or not isinstance(a, int | float):
        return 0.0 if a == b else math.inf
    if not isinstance(b, int | float):
        return math.inf
    if math.isnan(a) and math.isnan(b):
        return 0.0
    return abs(float(a) - float(b)) if a != b else 0.0


def compare_case(a: Path, b: Path) -> tuple[float, str]:
    worst, where = 0.0, "-"
    ma = _leaves(json.loads((a / "metrics.json").read_text()))
    mb = _leaves(json.loads((b / "metrics.json").read_text()))
    for key in sorted(set(ma) | set(mb)):
        if "wall" in key or "elapsed" in key or key.endswith("_per_s"):
            continue
        d = _diff(ma.get(key), mb.get(key)) if key in ma and key in mb else math.inf
        if d > worst:
            worst, where = d, f"metrics {key}"
    for fa in sorted(a.glob("*.parquet")):
        fb = b / fa.name
        if not fb.exists():
            return math.inf, f"{fa.name} missing"
        ta, tb = pq.read_table(fa), pq.read_table(fb)
        if ta.column_names != tb.column_names or ta.num_rows != tb.num_rows:
            return math.inf, f"{fa.name}: columns or rows differ"
        for col in ta.column_names:
            xa = np.asarray(ta.column(col).to_numpy(zero_copy_only=False))
            xb = np.asarray(tb.column(col).to_numpy(zero_copy_only=False))
            if xa.dtype == object:
                xa, xb = np.stack(list(xa)), np.stack(list(xb))
            if not np.issubdtype(xa.dtype, np.number) and xa.dtype != bool:
                d = 0.0 if np.array_equal(xa, xb) else math.inf
            else:
                xa, xb = xa.astype(float), xb.astype(float)
                same = (xa == xb) | (np.isnan(xa) & np.isnan(xb))
                d = float(np.abs(np.where(same, 0.0, xa - xb)).max(initial=0.0))
            if d > worst:
                worst, where = d, f"{fa.name}:{col}"
    return worst, where


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run")
    r.add_argument("out", type=Path)
    c = sub.add_parser("compare")
    c.add_argument("a", type=Path)
    c.add_argument("b", type=Path)
    args = p.parse_args()
    if args.cmd == "run":
        run_all(args.out)
        return
    overall = 0.0
    for name in CASES:
        d, where = compare_case(args.a / name, args.b / name)
        overall = max(overall, d)
        print(f"{name:32s} max |difference| {d:.3g}  ({where})")
    print(f"overall max |difference| {overall:.3g}")
    sys.exit(0 if overall <= 1e-9 else 1)


if __name__ == "__main__":
    main()
