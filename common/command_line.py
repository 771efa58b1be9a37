"""The command line of the process roles (world, leader, agent, monitor): the common arguments,
the scenario and the faults file, logging, signals, and the Zenoh session.

Every role is ``main(config, bus, *, ready=None, stop=None)``: ``ready()`` is called once its
subscriptions, publishers and liveliness token are declared (the command line prints ``READY``
on stdout then), and ``stop`` (a threading.Event) ends it cleanly within about
common.roles.POLL_S seconds. :func:`run_role` turns SIGINT and SIGTERM into ``stop``.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import sys
import threading
from collections.abc import Callable
from pathlib import Path
from typing import NoReturn

from platoon.common import keys
from platoon.common.bus import Bus, BusError
from platoon.common.credentials import CredentialsError, load_credentials
from platoon.common.lifeline import tie_to_supervisor
from platoon.common.stopping import stop_event_on_signals
from platoon.model.faults import Faults, load_faults
from platoon.model.scenario import (
    Scenario,
    ScenarioError,
    load_scenario,
    shipped_names,
    shipped_path,
)
from platoon.model.tick import make_context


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
        "--credentials",
        metavar="FILE",
        help="this process's Zenoh user and password (and TLS identity), a JSON file of mode "
        "0600 (common/credentials.py); needed by a router with authentication",
    )
    parser.add_argument(
        "--log-level",
        default="INFO",
        type=str.upper,
        choices=["DEBUG", "INFO", "WARNING", "ERROR"],
        help="logging level on stderr (default INFO)",
    )


def add_faults_argument(parser: argparse.ArgumentParser) -> None:
    """--faults FILE (a shipped name such as ``delay2-loss20``, or a path)."""
    parser.add_argument(
        "--faults",
        metavar="NAME_OR_PATH",
        help="fault scenario (model/faults.py): a shipped name from model/fault_plans or a .toml "
        "path; the link faults and the receiver policy apply to this process's receiving links "
        "(process faults are the supervisor's). Without it the process runs as without faults.",
    )


def index_arg(text: str) -> int:
    """An argparse ``type``: an integer >= 1 (a UAV index)."""
    try:
        j = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}") from None
    if j < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {j}")
    return j


def number_arg(*, zero: bool) -> Callable[[str], float]:
    """An argparse ``type``: a finite number > 0, or >= 0 with ``zero``."""

    def parse(text: str) -> float:
        try:
            x = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        if not (0 <= x < float("inf") if zero else 0 < x < float("inf")):
            raise argparse.ArgumentTypeError(f"must be {'>=' if zero else '>'} 0, got {text!r}")
        return x

    return parse


def pace_arg(text: str) -> float | None:
    """:func:`parse_pace` as an argparse ``type``: its ValueError as argparse's error."""
    try:
        return parse_pace(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def parse_pace(text: str) -> float | None:
    """``max`` -> None (as fast as possible), ``realtime`` -> 1.0, ``<float>x`` -> that factor
    (> 0); ValueError otherwise."""
    t = text.strip().lower()
    if t == "max":
        return None
    if t in ("realtime", "real-time", "1x"):
        return 1.0
    if t.endswith("x"):
        with contextlib.suppress(ValueError):
            factor = float(t[:-1])
            if 0 < factor < float("inf"):
                return factor
    raise ValueError(f"pace must be max, realtime or a positive factor like 2x, got {text!r}")


def shipped_faults() -> list[str]:
    """Names of the fault scenarios shipped in model/fault_plans, sorted."""
    return shipped_names("fault_plans")


def resolve_faults_path(name_or_path: str | os.PathLike[str]) -> Path:
    """A bare name ("delay2-loss20") -> the shipped model/fault_plans/delay2-loss20.toml; anything
    else is a path. ScenarioError for an unknown name."""
    text = os.fspath(name_or_path)
    shipped = shipped_path("fault_plans", "faults", "fault scenario", text)
    return shipped if shipped is not None else Path(text)


def faults_for(scenario: Scenario, name_or_path: str | None) -> tuple[Faults | None, Path | None]:
    """The faults file of ``--faults`` (None: no faults), checked against the scenario (VNF-link
    faults need a stale-tolerant pattern; model.tick.make_context); ScenarioError."""
    if name_or_path is None:
        return None, None
    path = resolve_faults_path(name_or_path)
    faults = load_faults(path)
    make_context(scenario, faults)  # the simulation's rules for a faulty run
    return faults, path


def faults_from_args(
    parser: argparse.ArgumentParser, args: argparse.Namespace, scenario: Scenario
) -> Faults | None:
    """The faults of ``--faults``; a bad file is an argparse error (exit status 2)."""
    try:
        return faults_for(scenario, args.faults)[0]
    except ScenarioError as exc:
        parser.error(str(exc))  # exits with status 2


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
        parser.error(str(exc))  # exits with status 2


def setup_logging(level: str, role: str) -> None:
    """Log records to stderr as ``time role level message``."""
    logging.basicConfig(
        level=level,
        stream=sys.stderr,
        format=f"%(asctime)s {role} %(levelname)s %(name)s: %(message)s",
        force=True,
    )


def exit_process(code: int | None) -> NoReturn:
    """Leave a role's process with ``code`` (None: 0, as for ``sys.exit``) once its bus is closed
    (``run_role`` has returned): logs and stdio flushed, then ``os._exit``, without the
    interpreter's finalisation, in which the Zenoh runtime of a closed session can hang the
    process for seconds when every role of a run stops at once. Only the ``__main__`` of a role
    process calls it, never code run in-process."""
    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    os._exit(0 if code is None else int(code))


def run_role(
    role: str,
    log_level: str,
    connect: str,
    body: Callable[[Bus, Callable[[], None], threading.Event], int],
    *,
    lower_tx: bool = False,
    credentials: str | None = None,
) -> int:
    """The shell of every role: logging, signals, a Zenoh client session in a ``with`` block
    (with ``lower_tx``, its tx threads at niceness ``common.zenoh_bus.TX_NICE``: see
    ``lower_tx_priority``), then body(bus, ready, stop), whose value is the exit status (0
    also after a signal); 1 on a bus failure, 2 for a bad ``credentials`` file."""
    setup_logging(log_level, role)
    log = logging.getLogger(f"platoon.{role.split('/')[0]}")
    stop = stop_event_on_signals(logging.getLogger("platoon.roles"))  # common/stopping.py
    tie_to_supervisor()
    from platoon.common.zenoh_bus import (  # noqa: PLC0415 (zenoh loads only in a process)
        ZenohBus,
        lower_tx_priority,
    )

    try:
        cred = None if credentials is None else load_credentials(credentials)
    except CredentialsError as exc:
        log.error("%s", exc)
        return 2
    try:
        with ZenohBus(connect, stop=stop, credentials=cred) as bus:
            if lower_tx:
                lower_tx_priority()
            return body(bus, lambda: print("READY", flush=True), stop)
    except BusError as exc:
        if stop.is_set():  # the session went away while stopping
            return 0
        log.error("%s", exc)
        return 1
