"""``platoon sim SCENARIO --pace realtime|Nx [--operator ...] [--web | --viewer]``: the live
flight's shell (tools/live_sim.py is the driver): the operator's device, the viewer, the run
folder and the summary.

The web viewer (``--web``) is ``rerun --serve-web`` on 127.0.0.1 (monitor/viewer.py); its URL is
printed before the run starts. After the run the recording is complete in the viewer and in
``monitor.rrd``; the viewer keeps serving until Enter or Ctrl-C, and the exit status is the
run's outcome (tools/metrics.judge, common/roles.EXIT_STATUS_HELP): 0 (the run completed, or the
operator quit), 3-5 (diverged, by kind), 2 (bad arguments, no terminal or gamepad), 130
(stopped by Ctrl-C).
"""

from __future__ import annotations

import argparse
import contextlib
import select
import signal
import sys
import threading
from collections.abc import Callable
from pathlib import Path

from platoon.leader.assists import Assists, load_assists
from platoon.leader.gamepad import GamepadInput, GamepadUnavailable, open_gamepad
from platoon.leader.keyboard import HELP, KeyboardInput, TerminalError, TerminalKeys
from platoon.model.faults import NO_FAULTS, Faults
from platoon.model.scenario import Scenario
from platoon.tools.live_sim import (
    GAMEPAD,
    KEYBOARD,
    LIVE_OPERATORS,
    TRACE,
    TRACE_NAME,
    LiveOptions,
    LiveResult,
    fly,
    open_dashboard,
    stderr_status,
    summary_line,
)

EXIT_USAGE = 2


def cmd_live(
    args: argparse.Namespace,
    scenario: Scenario,
    faults: Faults | None,
    faults_path: Path | None,
    out: Path,
    write_outputs: Callable[..., dict],
) -> int:
    """Fly ``scenario`` live as ``args`` ask (tools/cli.py parsed them; ``faults``: the faults
    file's, None without one); write the run folder with ``write_outputs`` (tools/cli.py's,
    which prints the summary of platoon sim)."""
    kind = args.operator[0]
    operator = TRACE if kind == "trace" else kind
    live = operator in LIVE_OPERATORS
    try:
        assists = load_assists(args.assists) if args.assists else Assists()
        options = LiveOptions(
            pace=args.pace if args.pace is not None or not live else 1.0,
            operator=operator,
            record=out / TRACE_NAME if live else None,
            assists=assists,
        )
    except ValueError as exc:
        print(f"platoon sim: {exc}", file=sys.stderr)
        return EXIT_USAGE
    out.mkdir(parents=True, exist_ok=True)
    with contextlib.ExitStack() as stack:
        source = None
        try:
            if operator == KEYBOARD:
                term = stack.enter_context(TerminalKeys(args.tty))
                term.write(HELP + "\r\n")
                source = KeyboardInput(term)
            elif operator == GAMEPAD:
                pad = stack.enter_context(open_gamepad(0))
                term = None
                with contextlib.suppress(TerminalError):  # the gamepad flies without one
                    term = stack.enter_context(TerminalKeys(args.tty))
                    term.write(f"gamepad {pad.name}: sticks fly, A levels, Start or q quits\r\n")
                source = GamepadInput(pad, term=term)
        except (TerminalError, GamepadUnavailable) as exc:  # no terminal, or no gamepad
            print(f"platoon sim: {exc}", file=sys.stderr)
            return EXIT_USAGE
        viewer, grpc_url = _start_viewer(args, out)
        if viewer is not None:
            stack.callback(viewer.close)
        dash = None
        if args.web or args.viewer:
            dash = open_dashboard(scenario, out, grpc_url, options)
            stack.callback(dash.close)
        show = None if (args.quiet or live) else stderr_status()
        result = fly(
            scenario,
            options,
            out=out,
            faults=faults or NO_FAULTS,
            source=source,
            dashboard=dash,
            show=show,
        )
        if show is not None:
            sys.stderr.write("\n")
        if dash is not None:
            dash.close()
    metrics = write_outputs(
        args, scenario, result.result, out, faults_path, faults is not None,
        live=_live_metrics(result, options),
    )  # fmt: skip
    print(f"live: {_ended(result, scenario)}; {summary_line(result.pacing)}")
    if options.record is not None:
        print(f"operator trace: {options.record} (replay: --operator trace:{options.record})")
    if dash is not None:
        _finish_recording(out)
    if viewer is not None and args.web:
        _serve_until_done(viewer.url)
        viewer.close()
    return int(metrics["outcome"]["exit_status"])  # tools/metrics.judge, as the batch run's


def _live_metrics(result: LiveResult, options: LiveOptions) -> dict:
    return {
        **result.pacing,
        "operator": options.operator,
        "ended": result.ended,
        "last_tick": result.last_tick,
    }


def _ended(result: LiveResult, scenario: Scenario) -> str:
    t = result.last_tick * scenario.dt
    return {
        "completed": f"completed at t={t:.2f} s",
        "quit": f"quit by the operator at t={t:.2f} s",
        "stopped": f"stopped by the user at t={t:.2f} s",
        "diverged": f"diverged at t={t:.2f} s",
    }[result.ended]


def _start_viewer(args: argparse.Namespace, out: Path):
    """(the viewer of --web or --viewer, the gRPC URL the dashboard streams to), or (None,
    None); the web viewer's URL is printed at once."""
    from platoon.monitor.viewer import NativeViewer, WebViewer, has_display  # noqa: PLC0415

    if args.web:
        viewer = WebViewer(log_path=out / "monitor-web.log")
        print(f"web viewer: {viewer.url}", flush=True)
        return viewer, viewer.grpc_url
    if args.viewer:
        if has_display():
            native = NativeViewer()
            return native, native.grpc_url
        print(
            "platoon sim: --viewer: no display here (DISPLAY unset); saving only", file=sys.stderr
        )
    return None, None


def _finish_recording(out: Path) -> None:
    from platoon.monitor.viewer import optimize_rrd  # noqa: PLC0415

    rrd = out / "monitor.rrd"
    optimize_rrd(rrd)
    print(f"recording: {rrd}  (open it with: rerun {rrd})")


def _serve_until_done(url: str) -> None:
    """Keep the web viewer up until Enter (a terminal's stdin), end of stdin or Ctrl-C."""
    print(f"serving {url} until Enter or Ctrl-C", flush=True)
    done = threading.Event()
    saved = signal.signal(signal.SIGINT, lambda *_: done.set())
    try:
        while not done.is_set():
            try:
                ready = select.select([sys.stdin], [], [], 0.2)[0]
            except (OSError, ValueError):  # no stdin
                done.wait(0.2)
                continue
            if ready and not sys.stdin.readline().strip("\r\n\t "):
                break
    finally:
        signal.signal(signal.SIGINT, saved)
