"""Delay compensation down the string: for each link delay, the platoon flown without
compensation, with the predictor feeding the message's stale rates forward ("rates", the
predictor as it was), and with the string-stable compensation ("state",
model/delay_compensation.py).

    python bench/delay_compensation.py [--scenario paper] [--delays 0,1,2,5,10,20]
                                       [--duration 80] [--jobs 2] [--set KEY=VALUE ...]

Each delay d is ``information.link_delay_ticks = d`` on the scenario's chain (d = 0: the paper's
zero-delay chain, the same run in every column). Each cell: final |h| (max over links at the end)
[m], max |e| after 5 s [m], the thrust range [N], the UAV-ticks outside the flight envelope
after 5 s (model/envelope.py, summed over its checks), and the amplification of the disturbance
per link: (max_t>=5 |h_N-1,N| / max_t>=5 |h_1,2|)^(1 / (N - 2)), the geometric mean over the
string of the growth of the worst formation error from one link to the next (< 1 shrinks,
> 1 grows). A run that diverges says when. Deterministic: in-process simulations, no timing in
the figures; a few minutes on two cores for the default grid.
"""

from __future__ import annotations

import argparse
from concurrent.futures import ProcessPoolExecutor

import numpy as np
from platoon.model.envelope import report as envelope_report
from platoon.model.scenario import load_scenario
from platoon.tools.metrics import compute_metrics
from platoon.tools.simulation import run

COLUMNS = {
    "none": ("information.predictor=false",),
    "predictor (rates)": ("information.predictor=true", 'information.compensation="rates"'),
    "new (state)": ("information.predictor=true", 'information.compensation="state"'),
}


def cell(job: tuple[str, int, str, float, tuple[str, ...]]) -> tuple[int, str, dict]:
    scenario, d, column, duration, sets = job
    sc = load_scenario(
        scenario,
        [
            *sets,
            f"duration={duration}",
            f"information.link_delay_ticks={d}",
            "output.record_every=5",
            *COLUMNS[column],
        ],
    )
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        res = run(sc)
    m = compute_metrics(res.stats, duration=sc.duration, wall_s=res.wall_s)
    env = envelope_report(res.envelope, sc.envelope, sc.dt)
    rec = res.recording
    h = np.linalg.norm(rec.h, axis=-1)
    late = rec.t >= 5.0
    out = {
        "diverged_at": m["diverged_at_s"] if m["diverged"] else None,
        "final_h": float(h[-1].max()) if h.size else 0.0,
        "e_after": _max_after(res.stats),
        "thrust": (m["thrust_min"], m["thrust_max"]),
        "envelope": sum(c["count"] for c in env["after"].values()),
        "amp": None,
    }
    if late.any() and h.shape[1] >= 2:
        per_link = h[late].max(axis=0)
        if np.all(np.isfinite(per_link)) and per_link[0] > 0:
            out["amp"] = float((per_link[-1] / per_link[0]) ** (1.0 / (h.shape[1] - 1)))
    return d, column, out


def _max_after(stats) -> float | None:
    sel = stats.t >= 5.0
    return float(np.max(stats.e_max[sel])) if sel.any() else None


def _fmt(x) -> str:
    return "n/a" if x is None else f"{x:.3g}"


def text(out: dict) -> str:
    lo, hi = out["thrust"]
    s = (
        f"|h| {_fmt(out['final_h'])}, |e|>5s {_fmt(out['e_after'])}, "
        f"f_t [{_fmt(lo)}, {_fmt(hi)}], env {out['envelope']}, amp {_fmt(out['amp'])}"
    )
    if out["diverged_at"] is not None:
        s = f"DIVERGED at {out['diverged_at']:.2f} s; " + s
    return s


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenario", default="paper")
    parser.add_argument("--delays", default="0,1,2,5,10,20")
    parser.add_argument("--duration", type=float, default=80.0)
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = parser.parse_args()
    delays = [int(d) for d in args.delays.split(",")]
    jobs = [
        (args.scenario, d, c, args.duration, tuple(args.set))
        for d in delays
        for c in COLUMNS
        if d > 0 or c == "none"
    ]
    results: dict[tuple[int, str], dict] = {}
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        for d, c, out in pool.map(cell, jobs):
            results[d, c] = out
            print(f"delay {d:2d} {c:18s} {text(out)}", flush=True)
    print()
    print("| delay [ticks] | " + " | ".join(COLUMNS) + " |")
    print("|---" * (len(COLUMNS) + 1) + "|")
    for d in delays:
        row = [text(results[d, c]) if (d, c) in results else "(as none)" for c in COLUMNS]
        print(f"| {d} | " + " | ".join(row) + " |")


if __name__ == "__main__":
    main()
