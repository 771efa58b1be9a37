"""``python -m platoon.leader``: the leader role's command line (leader/main.py has the
behaviour)."""

from __future__ import annotations

import argparse
import contextlib
import functools
import sys
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from platoon.common.bus import Bus
from platoon.common.command_line import (
    add_common_arguments,
    exit_process,
    pace_arg,
    run_role,
    scenario_from_args,
)
from platoon.leader.assists import ASSIST_NAMES, Assists, load_assists, with_overrides
from platoon.leader.gamepad import GamepadInput, GamepadUnavailable, open_gamepad
from platoon.leader.keyboard import HELP, KeyboardInput, KeyMap, TerminalError, TerminalKeys
from platoon.leader.main import (
    DEFAULT_BLOCK_TICKS,
    DEFAULT_LOOKAHEAD_TICKS,
    GAMEPAD,
    KEYBOARD,
    LIVE,
    PACED_LOOKAHEAD_TICKS,
    SCRIPT,
    InputSource,
    LeaderConfig,
    main,
)
from platoon.leader.stick import StickFilter


def operator_arg(text: str) -> tuple[str, str | None]:
    """``keyboard``, ``gamepad``, ``script`` or ``trace:FILE`` -> (kind, FILE or None)."""
    if text in (KEYBOARD, GAMEPAD, SCRIPT):
        return text, None
    if text.startswith("trace:") and len(text) > len("trace:"):
        return "trace", text[len("trace:") :]
    raise argparse.ArgumentTypeError(
        f"expected keyboard, gamepad, script or trace:FILE, got {text!r}"
    )


def trace_overrides(path: str) -> list[str]:
    """The scenario overrides that replace its operator by the trace at ``path``."""
    return ["operator.kind=trace", f"operator.file={path}", "operator.segments=[]"]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m platoon.leader",
        description="The operator station: answers every world tick with the operator's "
        "command on platoon/<run>/leader/cmd: the scenario's scripted mission or recorded trace, "
        "or a person at the keyboard or a gamepad (with assists, a status line, and the session "
        "recorded as a trace). Prints READY once its bus is open.",
    )
    add_common_arguments(parser)
    parser.add_argument(
        "--operator",
        type=operator_arg,
        default=(SCRIPT, None),
        metavar="KIND",
        help="script (the scenario's operator, default), trace:FILE (replay a recorded trace), "
        "keyboard (this terminal), gamepad (SDL via pygame)",
    )
    parser.add_argument(
        "--record",
        metavar="FILE",
        help="write the published commands as a trace CSV t,u1,u2,u3 (keyboard and gamepad: "
        "always; default runs/operator-<run>-<time>.csv)",
    )
    parser.add_argument(
        "--tty", default="/dev/tty", metavar="PATH", help="the keyboard station's terminal"
    )
    parser.add_argument("--assists", metavar="FILE", help="assist settings (leader/assists.toml)")
    parser.add_argument("--assist-floor", type=float, metavar="M", help="ground floor [m]")
    parser.add_argument("--assist-min-speed", type=float, metavar="V", help="speed floor [m/s]")
    parser.add_argument(
        "--no-assist",
        action="append",
        default=[],
        choices=ASSIST_NAMES,
        help="switch an assist off (repeatable)",
    )
    parser.add_argument(
        "--stick-omega",
        type=float,
        default=StickFilter().omega,
        metavar="W",
        help="natural frequency of the stick filter [rad/s] (default %(default)s)",
    )
    parser.add_argument(
        "--key-hold",
        type=float,
        default=None,
        metavar="S",
        help="a key's axis centres this long after its last press [s] (default 0.6)",
    )
    parser.add_argument(
        "--gamepad-index", type=int, default=0, metavar="I", help="which joystick (default 0)"
    )
    parser.add_argument(
        "--lookahead",
        type=int,
        default=None,
        metavar="TICKS",
        help="script and trace: publish the commands this many ticks ahead of the world, so "
        f"the agents can run their VNF layers ahead (default {DEFAULT_LOOKAHEAD_TICKS} at pace "
        f"max, {PACED_LOOKAHEAD_TICKS} at a paced run; live operators: 0)",
    )
    parser.add_argument(
        "--block",
        type=int,
        default=None,
        metavar="TICKS",
        help="script and trace: publish the commands in blocks of at least this many ticks, "
        f"1 to lookahead + 1 (default at pace max: min({DEFAULT_BLOCK_TICKS}, lookahead + 1); "
        "at a paced run and for live operators: 1)",
    )
    parser.add_argument(
        "--pace",
        type=pace_arg,
        default=None,
        metavar="max|realtime|Nx",
        help="the world's pace (default max); only sets the defaults of --lookahead and --block",
    )
    parser.add_argument(
        "--no-watch",
        action="store_true",
        help="do not watch vnf/* and uav/*/state (no |h|, |e| on the status line)",
    )
    return parser


def config_from_args(parser: argparse.ArgumentParser, args: argparse.Namespace) -> LeaderConfig:
    """The leader's config from its command line; exits through ``parser.error`` on a bad one."""
    kind, trace = args.operator
    if trace is not None:
        args.set = [*args.set, *trace_overrides(trace)]
    scenario = scenario_from_args(parser, args)
    operator = SCRIPT if kind == "trace" else kind
    try:
        assists = load_assists(args.assists) if args.assists else Assists()
        assists = with_overrides(
            assists,
            floor=args.assist_floor,
            min_speed=args.assist_min_speed,
            disabled=tuple(args.no_assist),
        )
        stick = StickFilter(omega=args.stick_omega)
    except ValueError as exc:
        parser.error(str(exc))
    try:  # --lookahead and --block as LeaderConfig checks them
        LeaderConfig(
            scenario=scenario,
            run=args.run,
            lookahead=args.lookahead,
            block=args.block,
            pace=args.pace,
        )
    except ValueError as exc:
        parser.error(f"--{exc}")
    record = Path(args.record) if args.record else None
    if record is None and operator in LIVE:
        record = Path("runs") / f"operator-{args.run}-{time.strftime('%Y%m%d-%H%M%S')}.csv"
    return LeaderConfig(
        scenario=scenario,
        run=args.run,
        operator=operator,
        record=record,
        assists=assists,
        stick=stick,
        watch=not args.no_watch,
        lookahead=0 if operator in LIVE else args.lookahead,
        block=1 if operator in LIVE else args.block,
        pace=args.pace,
    )


def cli(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    config = config_from_args(parser, args)
    if config.operator == KEYBOARD:
        return _keyboard(config, args)
    if config.operator == GAMEPAD:
        return _gamepad(config, args)
    return _run(config, args, None)


def _run(config: LeaderConfig, args: argparse.Namespace, source: InputSource | None) -> int:
    body = functools.partial(_serve, config, source)
    return run_role("leader", args.log_level, args.connect, body, credentials=args.credentials)


def _serve(
    config: LeaderConfig,
    source: InputSource | None,
    bus: Bus,
    ready: Callable[[], None],
    stop: threading.Event,
) -> int:
    """The role on an open bus: 0 once it answered the last tick, the operator quit or it was
    stopped; a live station also says where its trace is."""
    result = main(config, bus, ready=ready, stop=stop, source=source)
    if source is not None and result.record:
        print(f"operator trace: {result.record} ({result.commands} commands)", file=sys.stderr)
    return 0 if result.completed or result.quit or stop.is_set() else 1


def _keyboard(config: LeaderConfig, args: argparse.Namespace) -> int:
    try:
        keymap = KeyMap() if args.key_hold is None else KeyMap(hold_s=args.key_hold)
    except ValueError as exc:
        print(f"python -m platoon.leader: --key-hold: {exc}", file=sys.stderr)
        return 2
    with contextlib.ExitStack() as stack:
        try:  # the terminal first: without one, fail before opening the bus
            term = stack.enter_context(TerminalKeys(args.tty))
        except TerminalError as exc:
            print(f"python -m platoon.leader: {exc}", file=sys.stderr)
            return 2
        term.write(HELP + "\r\n")
        return _run(config, args, KeyboardInput(term, keymap))


def _gamepad(config: LeaderConfig, args: argparse.Namespace) -> int:
    with contextlib.ExitStack() as stack:
        try:
            pad = stack.enter_context(open_gamepad(args.gamepad_index))
        except GamepadUnavailable as exc:
            print(f"python -m platoon.leader: {exc}", file=sys.stderr)
            return 2
        try:
            term = stack.enter_context(TerminalKeys(args.tty))
            term.write(f"gamepad {pad.name}: sticks fly, A levels, Start or q quits\r\n")
        except TerminalError:
            term = None  # no terminal: no status line, the pad alone
        return _run(config, args, GamepadInput(pad, term=term))


if __name__ == "__main__":
    exit_process(cli())
