"""``python -m platoon.monitor``: the monitor role's command line (see monitor/main.py).

    python -m platoon.monitor --run RUN --connect ENDPOINT --out DIR [--web] [--viewer]
                              [--scenario NAME_OR_PATH] [--set KEY=VALUE ...]
                              [--max-wait-ticks K] [--log-level LEVEL]

The scenario (N, dt, the offsets l_j) comes from --scenario/--set, as the other roles get it from
the supervisor, or else from DIR/config.toml (waited for up to --config-timeout s). Prints
``READY`` on stdout once subscribed (what the supervisor waits for); with --web first a line
``WEB <url>``, also written to DIR/viewer-url.txt (monitor/viewer.py), which ``platoon run``
prints. Without --web or --viewer it saves DIR/monitor.rrd and says how to open it.

--web      serves the web viewer on 127.0.0.1 (``rerun --serve-web --bind 127.0.0.1``); after
           the run's end it keeps serving until SIGINT/SIGTERM (the recording is complete).
--viewer   spawns the native viewer where a display exists; without one it only saves.
--max-wait-ticks K   a tick still missing messages is shown once the world's newest tick (its
           newest UavStateMsg) is K ahead (monitor/ticks.py; default 25): a small K shows a late
           link at once, as link age and drops, and leaves its late messages out of the
           recording.
Exit status: 0 (end of run or a signal), 1 (bus or viewer failure), 2 (bad arguments).
"""

from __future__ import annotations

import argparse
import functools
import logging
import os
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

from platoon.common import keys
from platoon.common.bus import Bus
from platoon.common.command_line import exit_process, run_role
from platoon.model.scenario import Scenario, ScenarioError, load_scenario
from platoon.monitor.main import RRD_NAME, MonitorConfig, _ms, config_from_scenario
from platoon.monitor.main import main as monitor_main
from platoon.monitor.viewer import NativeViewer, WebViewer, has_display, write_url

log = logging.getLogger("platoon.monitor")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m platoon.monitor",
        description="Observe a run on the bus and stream it to a Rerun dashboard; always saves "
        "OUT/monitor.rrd and OUT/monitor.json.",
    )
    p.add_argument("--run", required=True, help="run id: the key prefix platoon/<run>")
    p.add_argument(
        "--connect", required=True, metavar="ENDPOINT", help="Zenoh router, e.g. tcp/127.0.0.1:7447"
    )
    p.add_argument(
        "--credentials", metavar="FILE", help="Zenoh credentials file (0600, common/credentials.py)"
    )
    p.add_argument("--out", required=True, metavar="DIR", help="the run folder")
    p.add_argument(
        "--scenario", metavar="NAME_OR_PATH", help="the run's scenario (default: OUT/config.toml)"
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="scenario override (repeatable)",
    )
    p.add_argument(
        "--web", action="store_true", help="serve the web viewer on 127.0.0.1 and print its URL"
    )
    p.add_argument(
        "--viewer", action="store_true", help="spawn the native viewer (needs a display)"
    )
    p.add_argument(
        "--bind",
        default="127.0.0.1",
        help="address the viewer servers listen on (default 127.0.0.1)",
    )
    p.add_argument(
        "--web-port", type=int, default=None, help="web viewer HTTP port (default: a free one)"
    )
    p.add_argument(
        "--grpc-port", type=int, default=None, help="viewer gRPC port (default: a free one)"
    )
    p.add_argument(
        "--flush-s", type=float, default=0.1, help="wall seconds between batches to Rerun"
    )
    p.add_argument("--pose-every", type=int, default=10, help="ticks between 3D poses (default 10)")
    p.add_argument(
        "--max-wait-ticks",
        type=int,
        default=None,
        metavar="K",
        help="show an incomplete tick once the world's newest tick is K ahead (default 25)",
    )
    p.add_argument(
        "--config-timeout", type=float, default=30.0, help="wait this long for OUT/config.toml"
    )
    p.add_argument(
        "--no-exit-on-end", action="store_true", help="keep observing after the world's end event"
    )
    p.add_argument(
        "--log-level", default="INFO", type=str.upper, choices=["DEBUG", "INFO", "WARNING", "ERROR"]
    )
    return p


def _scenario(args: argparse.Namespace, parser: argparse.ArgumentParser) -> Scenario:
    source = args.scenario
    if source is None:
        path = Path(args.out) / "config.toml"
        deadline = time.monotonic() + args.config_timeout
        while not path.exists():  # the supervisor writes it
            if time.monotonic() > deadline:
                parser.error(f"no --scenario and no {path} after {args.config_timeout:g} s")
            time.sleep(0.1)
        source = str(path)
    try:
        return load_scenario(source, args.set)
    except ScenarioError as exc:
        parser.error(str(exc))
        raise


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        keys.check_run(args.run)
    except ValueError as exc:
        parser.error(str(exc))
    if args.max_wait_ticks is not None and args.max_wait_ticks < 1:
        parser.error(f"--max-wait-ticks must be >= 1, got {args.max_wait_ticks}")
    scenario = _scenario(args, parser)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    body = functools.partial(_observe, args, scenario, out)
    return run_role("monitor", args.log_level, args.connect, body, credentials=args.credentials)


def _observe(
    args: argparse.Namespace,
    scenario: Scenario,
    out: Path,
    bus: Bus,
    ready: Callable[[], None],
    stop: threading.Event,
) -> None:
    """The role on an open bus: the viewer asked for, the monitor to the run's end, a report;
    a web viewer then keeps serving until stopped."""
    viewer, grpc_url = _start_viewer(args, out)
    try:
        summary = monitor_main(_config(args, scenario, out, grpc_url), bus, ready=ready, stop=stop)
        lag = summary.lag_s
        _say(
            f"monitor: {summary.ticks_logged} ticks, lag p50 {_ms(lag['p50'])} ms, "
            f"p99 {_ms(lag['p99'])} ms, {sum(summary.refused.values())} refused"
        )
        rrd = out / RRD_NAME
        _say(f"recording: {rrd}  (open it with: rerun {rrd})")
        if isinstance(viewer, WebViewer) and not stop.is_set():
            _say(f"serving {viewer.url} until stopped (Ctrl-C)")
            while not stop.wait(0.2):  # a bounded wait, so the signal handler gets its turn
                pass
    finally:
        if viewer is not None:
            viewer.close()


def _start_viewer(
    args: argparse.Namespace, out: Path
) -> tuple[WebViewer | NativeViewer | None, str | None]:
    """(the viewer of --web or --viewer, the gRPC URL the monitor streams to), or (None, None)."""
    if args.web:
        viewer = WebViewer(
            bind=args.bind,
            grpc_port=args.grpc_port,
            web_port=args.web_port,
            log_path=out / "monitor-web.log",
        )
        write_url(out, viewer.url)  # platoon run prints it from there (before READY)
        print(f"WEB {viewer.url}", flush=True)
        log.info("web viewer: %s", viewer.url)
        return viewer, viewer.grpc_url
    if args.viewer:
        if has_display():
            native = NativeViewer(bind=args.bind, grpc_port=args.grpc_port)
            return native, native.grpc_url
        log.warning("--viewer: no display here (DISPLAY unset); saving only")
    return None, None


def _config(
    args: argparse.Namespace, scenario: Scenario, out: Path, grpc_url: str | None
) -> MonitorConfig:
    waits = {} if args.max_wait_ticks is None else {"max_wait_ticks": args.max_wait_ticks}
    return config_from_scenario(
        scenario,
        run=args.run,
        out=out,
        grpc_url=grpc_url,
        flush_s=args.flush_s,
        pose_every=args.pose_every,
        exit_on_end=not args.no_exit_on_end,
        **waits,
    )


def _say(line: str) -> None:
    """A line on stdout for whoever started the monitor; logged instead once that reader is
    gone (a supervisor killed: the pipe is broken, and the monitor still exits cleanly)."""
    try:
        print(line, flush=True)
    except (BrokenPipeError, ValueError):  # ValueError: stdout already closed after a failure
        logging.getLogger("platoon.monitor").info("stdout gone: %s", line)
        try:  # what is still buffered must not fail again at exit (Python's own recipe)
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        except (OSError, ValueError):
            pass


if __name__ == "__main__":
    exit_process(main())
