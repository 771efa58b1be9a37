"""What the world's saturations (model/envelope.py, scenario table ``[limits]``) do to a mission:
the scenario run without limits, with thrust saturated to [thrust_min, thrust_max], with the body
rate bounded, and with both; per run its formation and tracking errors and its envelope.

    python bench/envelope_limits.py [SCENARIO] [--set KEY=VALUE ...]     (default: paper)

Deterministic (in-process simulation, no timing in the figures); about four runs' wall time.
"""

from __future__ import annotations

import argparse

from platoon.model.envelope import CHECKS
from platoon.model.envelope import report as envelope_report
from platoon.model.scenario import load_scenario
from platoon.tools.metrics import compute_metrics
from platoon.tools.simulation import run

CASES = {
    "no limits": (),
    "thrust": ("limits.thrust=true",),
    "body rate": ("limits.body_rate=true",),
    "both": ("limits.thrust=true", "limits.body_rate=true"),
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("scenario", nargs="?", default="paper")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = parser.parse_args()
    head = ["limits", "diverged", "man h_max", "man e_max", "fin h_max", "fin e_max", "thrust"]
    head += [f"{c} out (>5 s)" for c in CHECKS]
    print(" | ".join(head))
    for name, sets in CASES.items():
        sc = load_scenario(args.scenario, [*args.set, *sets])
        res = run(sc, record=False)
        m = compute_metrics(res.stats, duration=sc.duration, wall_s=res.wall_s)
        env = envelope_report(res.envelope, sc.envelope, sc.dt)
        man, fin = m["manoeuvres"], m["final"]

        def f(x) -> str:
            return "n/a" if x is None else f"{x:.3g}"

        cells = [name, str(m["diverged"]), f(man["h_max"]), f(man["e_max"]), f(fin["h_max"])]
        cells += [f(fin["e_max"]), f"[{f(m['thrust_min'])}, {f(m['thrust_max'])}]"]
        for c in CHECKS:
            a = env["after"][c]
            worst = f" (worst {f(a['worst_value'])})" if a["count"] else ""
            cells.append(f"{a['count']}{worst}")
        print(" | ".join(cells), flush=True)


if __name__ == "__main__":
    main()
