"""The ``platoon`` command line (``platoon --help``, the commands' lines in HELP): ``sim`` here
(flown live with ``--pace``, a live operator, ``--web`` or ``--viewer``: tools/live_sim.py),
``run`` (tools/run_cli.py, tools/supervisor.py), ``agents`` (tools/agents.py), ``sweep``
(tools/sweep.py), ``check`` (tools/check_folder.py) and ``scenarios``."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path
from typing import Any

from platoon.common.roles import EXIT_STATUS_HELP, OUTCOME_EXIT

# The command line imports light: numba, numpy, scipy, matplotlib, pyarrow and zenoh come with
# the subcommand that needs them (imported in its function, each marked noqa: PLC0415), so
# that ``platoon --help`` and a refusal (tools/sizing.py) come back at once.

log = logging.getLogger("platoon")


def _is_live(args: argparse.Namespace) -> bool:
    kind = args.operator[0]
    return args.pace is not None or kind in ("keyboard", "gamepad") or args.web or args.viewer


def cmd_sim(args: argparse.Namespace) -> int:
    # the run model and its inputs (numpy, numba, scipy), the run folder (pyarrow): this command's
    from platoon.common.command_line import faults_for  # noqa: PLC0415
    from platoon.leader.__main__ import trace_overrides  # noqa: PLC0415
    from platoon.model.delay_compensation import information_warning  # noqa: PLC0415
    from platoon.model.scenario import ScenarioError, load_scenario  # noqa: PLC0415
    from platoon.tools.runfolder import RunFolderError, prepare_out, require_complete  # noqa: PLC0415
    from platoon.tools.sizing import SizeError, check_inputs, check_segmented_size, check_sim_size  # noqa: PLC0415
    from platoon.tools.supervisor import default_out  # noqa: PLC0415

    kind, trace = args.operator
    overrides = tuple(args.set or ())
    if trace:
        overrides += tuple(trace_overrides(str(Path(trace).resolve())))
    try:
        scenario = load_scenario(args.scenario, overrides)
        faults, faults_path = faults_for(scenario, args.faults)
    except ScenarioError as err:
        print(f"platoon sim: {err}", file=sys.stderr)
        return 2
    if warning := information_warning(scenario.information):  # model/delay_compensation.py
        print(f"platoon sim: {warning}", file=sys.stderr)
    if args.web and args.viewer:
        print("platoon sim: --web or --viewer, not both", file=sys.stderr)
        return 2
    if faults is not None and faults.processes:
        print(
            f"platoon sim: {len(faults.processes)} process fault(s) in {faults_path} are applied "
            "by 'platoon run' only; the simulation runs the link faults",
            file=sys.stderr,
        )
    if Path(args.scenario).name == "config.toml":  # a run folder's config: is that run whole?
        warn = lambda text: print(text, file=sys.stderr)  # noqa: E731
        require_complete(Path(args.scenario).parent, what="platoon sim", warn=warn)
    out = Path(args.out) if args.out else default_out(scenario.name)
    live, record = _is_live(args), not args.no_record
    if args.durable and live:
        print("platoon sim: --durable is for a run not flown live", file=sys.stderr)
        return 2
    durable = args.durable
    try:
        if not args.no_size_check:  # before any array is allocated (tools/sizing.py)
            try:
                if durable:
                    check_segmented_size(scenario, out, record=record)
                else:
                    check_sim_size(scenario, record=record)
            except SizeError as err:
                if live or durable:
                    raise
                check_segmented_size(scenario, out, record=record)  # SizeError: not even so
                print(f"platoon sim: {str(err).split('; ')[0]} in memory: it runs in segments "
                      "instead (--durable: bounded memory, no plots)", file=sys.stderr)  # fmt: skip
                durable = True
        check_inputs(scenario)
        prepare_out(out, overwrite=args.overwrite)
    except (RunFolderError, SizeError, ValueError) as err:
        print(f"platoon sim: {err}", file=sys.stderr)
        return 2
    if live:
        from platoon.tools.live_cli import cmd_live  # noqa: PLC0415 (the live driver's devices)

        return cmd_live(args, scenario, faults, faults_path, out, write_outputs)
    return _fly(args, scenario, faults, faults_path, out, durable=durable)


class _StopOnSignal:
    """SIGINT and SIGTERM recorded for the run loop (tools/simulation.run's ``stop``), which
    ends after the tick (the compiled chunk) it is in: the handler only records the signal (no
    lock taken: common/stopping.py says why), and the folder is written (``aborted at tick
    k``)."""

    def __init__(self) -> None:
        self.signals: list[int] = []
        self._before: dict = {}

    def install(self) -> None:
        import signal  # noqa: PLC0415
        import threading  # noqa: PLC0415

        if threading.current_thread() is not threading.main_thread():
            return  # (a caller's thread: its signals are not ours)
        for sig in (signal.SIGINT, signal.SIGTERM):
            self._before[sig] = signal.signal(sig, lambda signum, _: self.signals.append(signum))

    def restore(self) -> None:
        import signal  # noqa: PLC0415

        for sig, handler in self._before.items():
            signal.signal(sig, handler)
        self._before = {}

    def stopped(self) -> bool:
        return bool(self.signals)


def _fly(args, scenario, faults, faults_path, out: Path, *, durable: bool) -> int:
    """The in-process run of ``platoon sim`` (not live), in memory or in segments
    (tools/segmented.py), and its folder; SIGINT / SIGTERM end it at its tick."""
    from platoon.common.stopping import ignore_stop_signals  # noqa: PLC0415
    from platoon.model.faults import NO_FAULTS  # noqa: PLC0415 (numpy)
    from platoon.model.tick import initial_state, make_context  # noqa: PLC0415 (numba)
    from platoon.tools.runfolder import FINISHED  # noqa: PLC0415
    from platoon.tools.segmented import SimSegments, open_segmented_folder  # noqa: PLC0415
    from platoon.tools.simulation import run  # noqa: PLC0415 (numba)
    from tqdm import tqdm  # noqa: PLC0415

    record = not args.no_record
    segments = None
    if durable:
        segments = SimSegments(out, scenario, record=record)
        initial = initial_state(scenario, make_context(scenario, faults or NO_FAULTS))
        open_segmented_folder(out, scenario, initial, faults_path)
    stopper = _StopOnSignal()
    stopper.install()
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

        result = run(
            scenario,
            progress=progress,
            faults=faults or NO_FAULTS,
            record=record,
            stop=stopper.stopped,
            sinks=segments.sinks if segments is not None else None,
            # in segments: the engine's passes are the segments' (a kill loses at most one)
            **({"chunk_ticks": segments.size} if segments is not None else {}),
        )
    if stopper.signals:
        ignore_stop_signals()  # a second signal must not cut the folder's write short
    else:
        stopper.restore()
    # a run cut short by a signal is aborted (one that diverged ran as it should: finished)
    ticks = segments.next_tick if segments is not None else result.stats.n_ticks
    outcome = (
        FINISHED if ticks == n_ticks + 1 or not stopper.signals else f"aborted at tick {ticks - 1}"
    )
    metrics = write_outputs(args, scenario, result, out, faults_path, faults is not None,
                            folder_outcome=outcome, segments=segments,
                            signum=stopper.signals[0] if stopper.signals else None)  # fmt: skip
    return int(metrics["outcome"]["exit_status"])


def write_outputs(
    args: argparse.Namespace,
    scenario,
    result,
    out: Path,
    faults_path: Path | None,
    faulty: bool,
    live: dict | None = None,
    *,
    folder_outcome: str = "finished",
    segments=None,
    signum: int | None = None,
) -> dict:
    """The run folder of a finished ``platoon sim`` (``live``: the live run's figures, in
    metrics.json as ``live``; ``segments``: a run in segments, tools/segmented.py;
    ``folder_outcome``: the folder's, finished or aborted at tick k; ``signum``: the signal
    that ended the run), and its summary on stdout; returns the metrics."""
    from platoon.model.envelope import summary_line as envelope_summary_line  # noqa: PLC0415
    from platoon.tools.metrics import outcome_reason  # noqa: PLC0415 (numpy)
    from platoon.tools.run_cli import fmt  # noqa: PLC0415
    from platoon.tools.runfolder import refresh_marker, update_json, write_run_folder  # noqa: PLC0415

    counters = result.final.counters if faulty else None
    if segments is not None:
        from platoon.tools.segmented import write_segmented_folder  # noqa: PLC0415

        metrics = write_segmented_folder(
            out, scenario, result, segments, outcome=folder_outcome, fault_counters=counters
        )
    else:
        metrics = write_run_folder(
            out,
            scenario,
            result,
            plots=not args.no_plots and folder_outcome == "finished",
            faults_path=faults_path,
            fault_counters=counters,
            outcome=folder_outcome,
        )
    if live is not None:
        metrics["live"] = live
        update_json(out, "metrics.json", lambda doc: doc.update(live=live))  # the marker kept
    fin, man = metrics["final"], metrics["manoeuvres"]
    print(f"run folder: {out}")
    if args.rrd and result.recording is not None:
        # rerun (through the dashboard) is a heavy import only --rrd needs
        from platoon.tools.rrd_export import write_rrd  # noqa: PLC0415

        rrd = write_rrd(out / "sim.rrd", result.recording, result.stats, name=out.name)
        refresh_marker(out, rrd.name)
        print(f"recording: {rrd}")
    print(
        f"diverged={metrics['diverged']}  real-time factor {metrics['real_time_factor']:.1f}x  "
        f"manoeuvres h_max={fmt(man['h_max'])} e_max={fmt(man['e_max'])}  "
        f"final h_max={fmt(fin['h_max'])} e_max={fmt(fin['e_max'])} m"
    )
    if "envelope" in metrics:
        print(envelope_summary_line(metrics["envelope"]))
    if "faults" in metrics:
        f = metrics["faults"]
        print(
            f"faults: refused {f['refused_total']} {f['refused']}  safe flight "
            f"{f['safe_flight_ticks']} follower-ticks  oldest data {f['max_age_ticks']} ticks"
        )
    if segments is not None:
        print(f"segments: {segments.written} of {segments.size} ticks each, merged into the folder")
    outcome = metrics["outcome"]  # tools/metrics.judge
    ended = None if live is None else live.get("ended")
    # stopped short without diverging: by Ctrl-C or SIGTERM, or a live run by the operator's q
    if outcome["outcome"] == "stopped" and (signum is not None or ended in LIVE_ENDS):
        kind = "user" if signum is not None else LIVE_ENDS[ended]
        status = 128 + signum if signum is not None else OUTCOME_EXIT[kind]
        outcome = outcome | {"outcome": kind, "exit_status": status}
        outcome["reason"] = outcome_reason(outcome)
        metrics["outcome"] = outcome
        update_json(out, "metrics.json", lambda doc: doc.update(outcome=outcome))
    print(f"outcome: {outcome['reason']}")
    return metrics


LIVE_ENDS = {"quit": "operator", "stopped": "user"}
"""The outcome of a live flight that ended before its last tick (tools/live_sim.fly's
``ended``) without diverging: the operator's q, or Ctrl-C."""


def cmd_scenarios(args: argparse.Namespace) -> int:
    from platoon.model.scenario import load_scenario, shipped_scenarios  # noqa: PLC0415

    for name in shipped_scenarios():
        sc = load_scenario(name)
        print(f"{name:10s} {sc.n_uavs:4d} UAVs  {sc.duration:5.0f} s  {sc.description}")
    return 0


def _add_sim(sub) -> None:
    """The ``platoon sim`` command."""
    s = sub.add_parser(
        "sim",
        help=HELP["sim"],
        description="Run SCENARIO (a shipped name such as 'paper', or a path to a TOML file) in "
        "one process. Writes the resolved config, the time series (Parquet), metrics.json, the "
        "initial state and PNG plots to the run folder.",
        epilog=EXIT_STATUS_HELP,
    )
    s.add_argument("scenario", help="shipped scenario name or path to a scenario TOML file")
    s.add_argument("--out", help="run folder (default: runs/<name>-<timestamp>)")
    s.add_argument(
        "--set",
        action="append",
        metavar="KEY=VALUE",
        help="override a config value, e.g. --set n_uavs=5 --set information.pattern=previous-tick",
    )
    s.add_argument(
        "--faults",
        metavar="FAULTS",
        help="fault scenario: a shipped name from model/fault_plans (e.g. delay2-loss20) or a path "
        "to a faults TOML file (model/faults.py); copied into the run folder as faults.toml, "
        "its effect summarised under 'faults' in metrics.json",
    )
    s.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    s.add_argument(
        "--no-record",
        action="store_true",
        help="no time series (metrics, config and initial state only): the memory of long runs",
    )
    s.add_argument(
        "--durable",
        action="store_true",
        help="write the run in segments of 2 s as it goes (a crash or kill loses at most the "
        "last one; the folder then says 'aborted at tick k'), with memory bounded whatever the "
        "duration, no plots; a run that does not fit in memory runs so without asking",
    )
    s.add_argument(
        "--no-size-check",
        action="store_true",
        help="run even if the estimate of its memory exceeds what this machine has",
    )
    s.add_argument(
        "--overwrite",
        action="store_true",
        help="clear a non-empty --out first (without it a non-empty folder is refused)",
    )
    s.add_argument(
        "--rrd", action="store_true", help="also write sim.rrd, the Rerun recording (rerun sim.rrd)"
    )
    s.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    live = s.add_argument_group(
        "live flight",
        "With --pace, a live operator, --web or --viewer the simulation flies live: paced to the "
        "wall clock, flown by the operator station, with a status line and (--web, --viewer) "
        "the dashboard of 'platoon run', saved as monitor.rrd. A tick whose work overruns its "
        "wall-clock slot is counted as late (summary, metrics.json 'live', the dashboard): the "
        "simulated clock then falls behind. q or Ctrl-C ends the run at its tick and writes the "
        "run folder. Exit status 0 (completed, or q), 1 (diverged), 2 (bad arguments, no "
        "terminal or gamepad), 130 (Ctrl-C).",
    )
    live.add_argument(
        "--pace",
        type=_pace_arg,
        default=None,
        metavar="max|realtime|Nx",
        help="fly paced: realtime, or N times real time (default: max, not live; realtime with "
        "a live operator)",
    )
    live.add_argument(
        "--operator",
        type=_operator_arg,
        default=("script", None),
        metavar="KIND",
        help="script (the scenario's mission), trace:FILE (a recorded trace), keyboard or "
        "gamepad (a person in the loop, leader/station.py; the session is recorded as "
        "operator_trace.csv in the run folder)",
    )
    live.add_argument(
        "--web",
        action="store_true",
        help="serve the live dashboard in the web viewer on 127.0.0.1 and print its URL; after "
        "the run it keeps serving until Enter or Ctrl-C",
    )
    live.add_argument(
        "--viewer", action="store_true", help="stream the live dashboard to the native viewer"
    )
    live.add_argument("--assists", metavar="FILE", help="assist settings (leader/assists.toml)")
    live.add_argument(
        "--tty", default="/dev/tty", help="the keyboard's terminal (default /dev/tty)"
    )
    s.set_defaults(func=cmd_sim)


def _pace_arg(text: str):
    """common.command_line.pace_arg, imported when an argument is parsed."""
    from platoon.common.command_line import pace_arg  # noqa: PLC0415 (the run model: numba)

    return pace_arg(text)


def _operator_arg(text: str):
    """leader.__main__.operator_arg, imported when an argument is parsed."""
    from platoon.leader.__main__ import operator_arg  # noqa: PLC0415 (the station: numba)

    return operator_arg(text)


def _add_run(sub) -> None:
    from platoon.tools.run_cli import add_run_arguments, cmd_run  # noqa: PLC0415 (light)

    r = sub.add_parser(
        "run",
        help=HELP["run"],
        description="Run SCENARIO as OS processes talking over Zenoh: an embedded router (unless "
        "--connect), the recorder, the world, the leader and one agent per UAV. Writes the same "
        "run folder as 'platoon sim', plus processes.json and logs/. Ctrl-C or SIGTERM stops "
        "every process within 5 s; a crashed agent is restarted with --rejoin.",
        epilog=EXIT_STATUS_HELP,
    )
    add_run_arguments(r)
    r.set_defaults(func=cmd_run)


def _add_agents(sub) -> None:
    from platoon.tools.agents import add_agents_arguments, cmd_agents  # noqa: PLC0415 (zenoh)

    a = sub.add_parser(
        "agents",
        help=HELP["agents"],
        description="Launch agents --ids A-B (e.g. 1-12, or 1,3,5-7) of run RUN as processes on "
        "this host, connected to the router ENDPOINT, and supervise them (restart on failure "
        "with --rejoin). Prints READY once every agent is ready; exits when they have all left.",
    )
    add_agents_arguments(a)
    a.set_defaults(func=cmd_agents)


def _add_sweep(sub) -> None:
    from platoon.tools.sweep import build_parser as sweep_parser  # noqa: PLC0415 (matplotlib)
    from platoon.tools.sweep import cmd_sweep  # noqa: PLC0415

    template = sweep_parser()
    w = sub.add_parser(
        "sweep",
        parents=[template],
        add_help=False,
        help=HELP["sweep"],
        description=template.description,
        epilog=template.epilog,
        formatter_class=template.formatter_class,
    )
    w.set_defaults(func=cmd_sweep)


def _add_check(sub) -> None:
    from platoon.tools.check_folder import add_check_arguments, cmd_check  # noqa: PLC0415 (pyarrow)

    c = sub.add_parser(
        "check",
        help=HELP["check"],
        description="Check run folders or files: the completion marker and the files it lists "
        "(size and SHA-256), the time series, the initial state, the Rerun recordings. One line "
        "per problem; exit status 2 if there is any, 3 if all is whole but a folder is an "
        "aborted run (marked so, or killed while recording with its segments whole).",
    )
    add_check_arguments(c)
    c.set_defaults(func=cmd_check)


def _add_scenarios(sub) -> None:
    sc = sub.add_parser("scenarios", help=HELP["scenarios"])
    sc.set_defaults(func=cmd_scenarios)


HELP = {
    "sim": "run a scenario in one process and write a run folder",
    "run": "run a scenario distributed (one process per UAV over Zenoh), write a run folder",
    "agents": "run a range of agents on this host (multi-host deployments)",
    "sweep": "run a grid of fault/parameter combinations in parallel: table and heatmaps",
    "check": "is a run folder (or its .parquet, .rrd, .npz) whole and readable?",
    "scenarios": "list the shipped scenarios",
}
COMMANDS: dict[str, Any] = {
    "sim": _add_sim,
    "run": _add_run,
    "agents": _add_agents,
    "sweep": _add_sweep,
    "check": _add_check,
    "scenarios": _add_scenarios,
}
ALL = frozenset(COMMANDS)


def build_parser(full: frozenset[str] | set[str] = ALL) -> argparse.ArgumentParser:
    """The ``platoon`` parser. The commands in ``full`` get their options (importing what
    they need, tools/sweep.py's matplotlib for one); the others only their line in
    ``platoon --help`` (main builds the one command it is given)."""
    p = argparse.ArgumentParser(
        prog="platoon",
        description="Teleoperated platooning of fixed-wing UAVs (Lee & Lee), simulated.",
    )
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, add in COMMANDS.items():
        if name in full:
            add(sub)
        else:  # listed only: never parsed (main builds the command it is given in full)
            sub.add_parser(name, help=HELP[name], add_help=False)
    return p


def _command_of(argv: list[str]) -> str | None:
    """The command of a ``platoon`` command line (its first word that names one), if any."""
    for word in argv:
        if word in COMMANDS:
            return word
        if not word.startswith("-"):
            return None
    return None


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    command = _command_of(argv)
    args = build_parser(frozenset({command}) if command else frozenset()).parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
    )
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
