"""``platoon run``: its options, their checks, and the summary it prints (the run itself is
tools/supervisor.py)."""

from __future__ import annotations

import argparse
import math
import re
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from platoon.common.keys import check_run
from platoon.common.roles import OUTCOME_TEXT

# Light at import (the options and their checks): the run model, the supervisor and zenoh are
# imported where a run needs them (noqa: PLC0415), after its refusals (tools/cli.py)
if TYPE_CHECKING:
    from platoon.tools.supervisor import RunConfig, Supervisor

DEFAULT_MAX_RESTARTS = 3  # tools/processes.RestartPolicy's (tests/test_supervisor.py checks)


def summary_lines(code: int, sup: Supervisor) -> list[str]:
    """The final summary printed by ``platoon run``."""
    from platoon.model.envelope import summary_line as envelope_summary_line  # noqa: PLC0415

    m = sup.result.get("metrics") or {}
    d = m.get("distributed") or {}
    lat = d.get("tick_latency_ms") or {}
    outcome = sup.outcome or {}
    if outcome.get("outcome") == "user":
        return [f"run folder: {sup.out}  (run {sup.run_id}): {OUTCOME_TEXT['user']}"]
    lines = [f"run folder: {sup.out}  (run {sup.run_id}): {sup.status}"]
    world = d.get("world") or sup.world_end or {}
    lag = world.get("lag_s") or {}
    rtf = f"real-time factor {fmt(world.get('real_time_factor'))}x"
    rtf += f" (lag p99 {fmt(lag.get('p99'))} s)" if lag else ""
    restarts = f"restarts {sum(len(p.restarts) for p in sup.group.procs)}"
    if m.get("recorded") is False or not sup.config.record:  # --no-record
        lines += [
            "nothing recorded (--no-record): no time series, plots or h and e; the outcome is "
            "the world's end and what the supervisor saw",
            f"world ticks {world.get('ticks', 'n/a')}  {rtf}  deadline misses "
            f"{sup.deadline_misses}  {restarts}",
        ]
    elif m:
        man, fin = m.get("manoeuvres") or {}, m.get("final") or {}
        lines += [
            f"diverged={m.get('diverged')}  {rtf}  "
            f"tick latency p50 {fmt(lat.get('p50'))} ms p99 {fmt(lat.get('p99'))} ms  "
            f"deadline misses {d.get('deadline_misses')}  {restarts}",
            f"manoeuvres h_max={fmt(man.get('h_max'))} e_max={fmt(man.get('e_max'))}  "
            f"final h_max={fmt(fin.get('h_max'))} e_max={fmt(fin.get('e_max'))} m",
        ]
        if m.get("envelope"):
            lines.append(envelope_summary_line(m["envelope"]))
    if sup.overload is not None:
        lines.append(f"overload at {sup.overload}")
    if (chk := sup.result.get("check_against_sim")) is not None:
        lines.append(
            f"check against sim: max |diff| {chk['max_abs_diff']:.3g} over "
            f"{chk['ticks_compared']} ticks ({chk['worst_field']}) -> "
            f"{'PASS' if chk['passed'] else 'FAIL'} (tolerance {chk['tolerance']:g})"
        )
    return lines


def fmt(x) -> str:
    """A figure of the summary, 3 significant digits (n/a for None)."""
    return "n/a" if x is None else f"{x:.3g}"


def add_run_arguments(p) -> None:
    """The ``platoon run`` options (tools/cli.py)."""
    p.add_argument("scenario", help="shipped scenario name or path to a scenario TOML file")
    p.add_argument("--agents", type=int, metavar="N", help="number of agents (sets n_uavs)")
    p.add_argument(
        "--pace",
        default=None,
        help="max (as fast as possible), realtime, or a multiple of real time such as 2x",
    )
    p.add_argument("--out", help="run folder (default: runs/<name>-dist-<timestamp>)")
    p.add_argument(
        "--no-durable-recording",
        action="store_true",
        help="the recorder writes the run folder at the end only: no segments as the run goes, "
        "no replay for a restarted recorder (a crash of the recorder loses the run)",
    )
    p.add_argument(
        "--no-record",
        action="store_true",
        help="no recorder: nothing recorded (no time series, metrics of h and e, or plots; the "
        "monitor only with --web, for the live view), the memory and CPU of long or large "
        "runs; the outcome and exit status are the world's end and what the supervisor sees "
        "(lost or diverged agents, Ctrl-C), metrics.json says recorded false",
    )
    p.add_argument(
        "--no-size-check",
        action="store_true",
        help="start even if the estimate of memory and processes exceeds this machine's",
    )
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="clear a non-empty --out first (without it a non-empty folder is refused)",
    )
    p.add_argument(
        "--connect", metavar="ENDPOINT", help="join this Zenoh router instead of starting one"
    )
    p.add_argument(
        "--credentials",
        metavar="DIR",
        help="with --connect: the run's credentials folder (python -m platoon.common.credentials "
        "--run ID ...: one 0600 <role>.json per role), for a router with authentication",
    )
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument(
        "--check-against-sim",
        action="store_true",
        help="compare every recorded state with the in-process simulation (pass: <= 1e-9)",
    )
    p.add_argument(
        "--deadline-ms",
        type=float,
        metavar="MS",
        help="a hard per-tick command deadline for the world (implies --hard-deadline)",
    )
    p.add_argument(
        "--hard-deadline",
        action="store_true",
        help="the world holds every command that misses its tick's deadline (2000 ms at pace "
        "max, one paced tick otherwise): for experiments on deadlines. Default: elastic, the "
        "world waits for every live agent (an overloaded platoon falls behind the pace instead "
        "of opening its loops) and holds only the commands of agents gone or stalled",
    )
    p.add_argument(
        "--stall-ms",
        type=float,
        metavar="MS",
        help="elastic runs: an agent from which nothing came for this long is stalled, its "
        "commands held and its follower flying on without it (default 1000 at a paced run, "
        "2000 at pace max)",
    )
    p.add_argument(
        "--on-lost",
        choices=("stop", "continue"),
        default="stop",
        help="an agent lost for good (restarts used up): stop the run at once (default) or "
        "continue without it (its follower flies safe flight); the outcome is 'lost' either way",
    )
    p.add_argument("--run-id", help="run id (default: <name>-<random>)")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument(
        "--max-restarts",
        type=int,
        default=DEFAULT_MAX_RESTARTS,
        help=f"restarts of a failed process before it is lost (default {DEFAULT_MAX_RESTARTS})",
    )
    p.add_argument("--start-timeout", type=float, default=120.0, metavar="S")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.add_argument(
        "--faults",
        metavar="FAULTS",
        help="fault scenario (a shipped name from model/fault_plans or a TOML path): link faults "
        "for every role, process faults (kill, freeze, slow) executed by the supervisor",
    )
    p.add_argument("--no-monitor", action="store_true", help="do not start the Rerun monitor")
    p.add_argument(
        "--no-pin",
        action="store_true",
        help="let every process run on any CPU (default: each on one, round-robin)",
    )
    p.add_argument("--web", action="store_true", help="the monitor serves the web viewer")
    p.add_argument(
        "--operator",
        default="script",
        metavar="KIND",
        help="script (the scenario's mission), trace:FILE, keyboard or gamepad (a person in "
        "the loop: the pace defaults to realtime)",
    )


def config_from_args(args) -> RunConfig:
    from platoon.leader.__main__ import operator_arg, trace_overrides  # noqa: PLC0415 (numba)
    from platoon.tools.processes import RestartPolicy  # noqa: PLC0415
    from platoon.tools.supervisor import RunConfig  # noqa: PLC0415 (zenoh)

    kind, trace = operator_arg(args.operator)  # argparse.ArgumentTypeError on a bad value
    live = kind in ("keyboard", "gamepad")
    overrides = tuple(args.set or ())
    if trace:
        overrides += tuple(trace_overrides(str(Path(trace).resolve())))
    return RunConfig(
        scenario=args.scenario,
        overrides=overrides,
        agents=args.agents,
        pace=args.pace or ("realtime" if live else "max"),
        out=Path(args.out) if args.out else None,
        connect=args.connect,
        credentials=Path(args.credentials) if args.credentials else None,
        deadline_ms=args.deadline_ms,
        check_against_sim=args.check_against_sim,
        quiet=args.quiet,
        plots=not args.no_plots,
        run_id=args.run_id,
        restart=RestartPolicy(max_restarts=args.max_restarts),
        start_timeout_s=args.start_timeout,
        faults=args.faults,
        monitor=not args.no_monitor and (args.web or not args.no_record),
        record=not args.no_record,
        pin=not args.no_pin,
        web=args.web,
        operator=args.operator,
        hard_deadline=args.hard_deadline,
        stall_ms=args.stall_ms,
        on_lost=args.on_lost,
        overwrite=args.overwrite,
        durable=not args.no_durable_recording,
    )


def cmd_run(args) -> int:
    """``platoon run``."""
    from platoon.model.delay_compensation import information_warning  # noqa: PLC0415
    from platoon.model.scenario import ScenarioError, load_scenario  # noqa: PLC0415 (numpy)
    from platoon.tools.sizing import check_inputs, check_run_size  # noqa: PLC0415

    if args.agents is not None and args.agents < 1:
        return _refuse("--agents must be >= 1")
    if args.no_record and args.check_against_sim:
        return _refuse("--check-against-sim compares the recording: not with --no-record")
    if args.pace is not None and not _valid_pace(args.pace):
        return _refuse(f"--pace must be max, realtime or Nx, got {args.pace!r}")
    for flag, value, least in (
        ("--deadline-ms", args.deadline_ms, None),
        ("--stall-ms", args.stall_ms, None),
        ("--start-timeout", args.start_timeout, None),
        ("--max-restarts", args.max_restarts, 0),
    ):
        if value is None:
            continue
        if not math.isfinite(value) or (value <= 0 if least is None else value < least):
            need = "> 0" if least is None else f">= {least}"
            return _refuse(f"{flag} must be {need}, got {value:g}")
    try:
        if args.run_id:
            check_run(args.run_id)
        agents = [f"n_uavs={args.agents}"] if args.agents else []
        if not args.no_size_check:  # tools/sizing.py, first: a refusal comes back at once
            # (the operator's trace changes neither the UAVs nor the ticks: not needed here)
            check_run_size(
                load_scenario(args.scenario, [*(args.set or ()), *agents]),
                start_timeout_s=args.start_timeout,
                check_against_sim=args.check_against_sim,
                record=not args.no_record,
            )
        config = config_from_args(args)
        scenario = load_scenario(config.scenario, [*config.overrides, *agents])
        check_inputs(scenario)  # a bad trace or initial state: refused before anything starts
        if warning := information_warning(scenario.information):  # model/delay_compensation.py
            print(f"platoon run: {warning}", file=sys.stderr)
        from platoon.tools.supervisor import run_supervised  # noqa: PLC0415 (zenoh, numba)

        code, sup = run_supervised(config)
    except (ScenarioError, ValueError, argparse.ArgumentTypeError) as err:
        return _refuse(str(err))
    for line in summary_lines(code, sup):
        print(line)
    return code


def _refuse(why: str) -> int:
    """A refusal of ``platoon run``'s arguments: said on stderr, exit status 2."""
    print(f"platoon run: {why}", file=sys.stderr)
    return 2


def _valid_pace(pace: str) -> bool:
    if pace in ("max", "realtime"):
        return True
    m = re.fullmatch(r"(\d+(\.\d*)?|\.\d+)x", pace)
    return m is not None and float(pace[:-1]) > 0
