"""Plumbing shared by the process roles (world, leader, agent): command-line arguments, the
scenario, logging, signals, the bus, refusal accounting, and the key of the world's tick.

Every role is ``main(config, bus, *, ready=None, stop=None)``: ``ready()`` is called once its
subscriptions, publishers and liveliness token are declared (the command line prints ``READY``
on stdout then), and ``stop`` (a threading.Event) ends it cleanly within about POLL_S seconds.
The command-line shell (:func:`run_role`) turns SIGINT and SIGTERM into ``stop``.

Keys used besides common/keys.py:

    platoon/<run>/world/tick   TickMsg   world -> leader (and any observer): tick k has started
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
from collections.abc import Callable
from dataclasses import dataclass, field

from common import keys
from common.bus import Bus, BusError, Publisher
from common.scenario import Scenario, ScenarioError, load_scenario
from common.wire import MAX_LONG_TEXT, EncodeError, EventMsg, encode

POLL_S = 0.05  # [s] longest wait between checks of the stop flag

# Refusal reasons beyond common.wire.REASONS and GUARD_REASONS
FUTURE = "future"  # a tick the receiver cannot have asked for yet
BAD_KEY = "bad-key"  # a sample on a key outside the scheme


def world_tick_key(run: str) -> str:
    """``platoon/<run>/world/tick``: TickMsg, world -> leader (and observers)."""
    return f"{keys.run_prefix(run)}/world/tick"


# ---------------------------------------------------------------------------------------------
# Command line


def add_common_arguments(parser: argparse.ArgumentParser) -> None:
    """--scenario, --set, --run, --connect, --log-level (the supervisor's contract)."""
    parser.add_argument(
        "--scenario", required=True, metavar="NAME_OR_PATH", help="shipped name or a .toml path"
    )
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a scenario value (repeatable), e.g. --set n_uavs=5",
    )
    parser.add_argument(
        "--run", required=True, type=_run_id, help="run id: the key prefix platoon/<run>"
    )
    parser.add_argument(
        "--connect",
        required=True,
        metavar="ENDPOINT",
        help="Zenoh router endpoint, e.g. tcp/127.0.0.1:7447 (client mode)",
    )
    parser.add_argument(
        "--log-level",
        default="INFO",
        type=str.upper,
        choices=["DEBUG", "INFO", "WARNING", "ERROR"],
        help="logging level on stderr (default INFO)",
    )


def _run_id(text: str) -> str:
    try:
        return keys.check_run(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def scenario_from_args(parser: argparse.ArgumentParser, args: argparse.Namespace) -> Scenario:
    """The scenario of --scenario and --set; a bad one is an argparse error (exit status 2)."""
    try:
        return load_scenario(args.scenario, args.set)
    except ScenarioError as exc:
        parser.error(str(exc))
        raise  # unreachable: parser.error exits


def setup_logging(level: str, role: str) -> None:
    """Log records to stderr as ``time role level message``."""
    logging.basicConfig(
        level=level,
        stream=sys.stderr,
        format=f"%(asctime)s {role} %(levelname)s %(name)s: %(message)s",
        force=True,
    )


def install_stop_signals() -> threading.Event:
    """An event set by SIGINT or SIGTERM (main thread only)."""
    stop = threading.Event()

    def on_signal(signum: int, _frame: object) -> None:
        logging.getLogger("platoon.roles").info("%s: stopping", signal.Signals(signum).name)
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    return stop


def print_ready() -> None:
    print("READY", flush=True)


def run_role(
    role: str,
    log_level: str,
    connect: str,
    body: Callable[[Bus, Callable[[], None], threading.Event], int],
) -> int:
    """The shell of every role: logging, signals, a Zenoh client session in a ``with`` block,
    then body(bus, ready, stop), whose value is the exit status (0 also after a signal); 1 on a
    bus failure."""
    setup_logging(log_level, role)
    log = logging.getLogger(f"platoon.{role.split('/')[0]}")
    stop = install_stop_signals()
    from common.zenoh_bus import ZenohBus  # the one adapter module that imports zenoh

    try:
        with ZenohBus(connect) as bus:
            return body(bus, print_ready, stop)
    except BusError as exc:
        if stop.is_set():  # the session went away while stopping
            return 0
        log.error("%s", exc)
        return 1


# ---------------------------------------------------------------------------------------------
# Refusals


@dataclass(slots=True)
class Refusals:
    """Counts refused messages per (link, reason) and logs them without flooding: the first
    ``log_first`` of each pair, then every ``log_every``-th. If an events publisher is given, the
    logged ones are also published as EventMsg(kind="refused")."""

    source: str  # who refuses, e.g. "agent/3"
    log: logging.Logger
    events: Publisher | None = None
    log_first: int = 5
    log_every: int = 1000
    counts: dict[tuple[str, str], int] = field(default_factory=dict)

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    def by_reason(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for (_, reason), n in self.counts.items():
            out[reason] = out.get(reason, 0) + n
        return out

    def refuse(self, link: str, reason: str, detail: str, tick: int, t: float) -> None:
        n = self.counts.get((link, reason), 0) + 1
        self.counts[(link, reason)] = n
        if n <= self.log_first or n % self.log_every == 0:
            self.log.warning("refused on %s (%s, #%d): %s", link, reason, n, detail)
            publish_event(
                self.events, tick, t, self.source, "refused", f"{link}: {reason}: {detail}"
            )


def publish_event(
    pub: Publisher | None, tick: int, t: float, source: str, kind: str, detail: str
) -> None:
    """Put an EventMsg (detail cut to the wire's limit); never raises on a closed bus."""
    if pub is None:
        return
    try:
        pub.put(
            encode(
                EventMsg(tick=tick, t=t, source=source, kind=kind, detail=detail[:MAX_LONG_TEXT])
            )
        )
    except (BusError, EncodeError):
        pass
