"""The ``platoon`` command line: ``platoon sim SCENARIO`` runs a scenario in one process and
writes a run folder; ``platoon scenarios`` lists the shipped scenarios. See ``platoon --help``."""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

log = logging.getLogger("platoon")


def _default_out(name: str) -> Path:
    return Path("runs") / f"{name}-{time.strftime('%Y%m%d-%H%M%S')}"


def cmd_sim(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from common.scenario import ScenarioError, load_scenario
    from tools.runfolder import write_run_folder
    from tools.simulation import run

    try:
        scenario = load_scenario(args.scenario, args.set or ())
    except ScenarioError as err:
        print(f"platoon sim: {err}", file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else _default_out(scenario.name)
    n_ticks = scenario.n_ticks
    with tqdm(
        total=n_ticks + 1,
        desc=f"{scenario.name} ({scenario.n_uavs} UAVs)",
        unit="tick",
        disable=args.quiet,
        mininterval=0.5,
    ) as bar:

        def progress(k: int) -> None:
            bar.update(k + 1 - bar.n)  # tqdm redraws at most every mininterval

        result = run(scenario, progress=progress)
    metrics = write_run_folder(out, scenario, result, plots=not args.no_plots)
    fin, man = metrics["final"], metrics["manoeuvres"]
    print(f"run folder: {out}")
    print(
        f"diverged={metrics['diverged']}  real-time factor {metrics['real_time_factor']:.1f}x  "
        f"manoeuvres h_max={_fmt(man['h_max'])} e_max={_fmt(man['e_max'])}  "
        f"final h_max={_fmt(fin['h_max'])} e_max={_fmt(fin['e_max'])} m"
    )
    return 1 if metrics["diverged"] else 0


def _fmt(x) -> str:
    return "n/a" if x is None else f"{x:.3g}"


def cmd_scenarios(args: argparse.Namespace) -> int:
    from common.scenario import load_scenario, shipped_scenarios

    for name in shipped_scenarios():
        sc = load_scenario(name)
        print(f"{name:10s} {sc.n_uavs:4d} UAVs  {sc.duration:5.0f} s  {sc.description}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="platoon",
        description="Teleoperated platooning of fixed-wing UAVs (Lee & Lee), simulated.",
    )
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    s = sub.add_parser(
        "sim",
        help="run a scenario in one process and write a run folder",
        description="Run SCENARIO (a shipped name such as 'paper', or a path to a TOML file) in "
        "one process. Writes the resolved config, the time series (Parquet), metrics.json, the "
        "initial state and PNG plots to the run folder.",
    )
    s.add_argument("scenario", help="shipped scenario name or path to a scenario TOML file")
    s.add_argument("--out", help="run folder (default: runs/<name>-<timestamp>)")
    s.add_argument(
        "--set",
        action="append",
        metavar="KEY=VALUE",
        help="override a config value, e.g. --set n_uavs=5 --set information.pattern=previous-tick",
    )
    s.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    s.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    s.set_defaults(func=cmd_sim)

    sc = sub.add_parser("scenarios", help="list the shipped scenarios")
    sc.set_defaults(func=cmd_scenarios)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
    )
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
