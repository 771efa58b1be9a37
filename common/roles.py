"""Plumbing shared by the process roles (world, leader, agent): command-line arguments, the
scenario, logging, signals, the bus, refusal accounting, and the key of the world's tick.

Every role is ``main(config, bus, *, ready=None, stop=None)``: ``ready()`` is called once its
subscriptions, publishers and liveliness token are declared (the command line prints ``READY``
on stdout then), and ``stop`` (a threading.Event) ends it cleanly within about POLL_S seconds.
The command-line shell (:func:`run_role`) turns SIGINT and SIGTERM into ``stop``.

Keys used besides common/keys.py:

    platoon/<run>/world/tick   TickMsg   world -> leader (and any observer): tick k has started

The fault shell (``--faults FILE``, model/faults.py). A role given a faults file runs each of
its receiving links through :class:`FaultyLink`, the transport-side twin of model/links.py:
every physically received message of tick m is decoded, checked and handed to the link's seeded
transform (``LinkReceiver.send(m)``, in tick order); at tick k the role calls
``release(k)`` and uses the message the link is ``holding``. Because a role releases tick k only
once the sender's physical messages up to tick k - base_delay are in (the transform decides what
is delivered, the transport only has to be complete), a faulty run is the simulation's run.
A delivery the transform marks corrupt is really corrupted (:func:`corrupt_payload`) and
refused by :func:`common.wire.decode` (reason ``corrupt``, from the CRC32 trailer). Every
refusal of the shell is logged and published as an EventMsg(kind="refused").
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
from platoon.common import keys
from platoon.common.bus import Bus, BusError, Publisher
from platoon.common.lifeline import tie_to_supervisor
from platoon.common.wire import (
    MAX_LONG_TEXT,
    DecodeError,
    EncodeError,
    EventMsg,
    LinkGuard,
    decode,
    encode,
)
from platoon.model.faults import Faults, LinkReceiver, link_seed, load_faults
from platoon.model.scenario import Scenario, ScenarioError, load_scenario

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


def add_faults_argument(parser: argparse.ArgumentParser) -> None:
    """--faults FILE (a shipped name such as ``delay2-loss20``, or a path)."""
    parser.add_argument(
        "--faults",
        metavar="NAME_OR_PATH",
        help="fault scenario (model/faults.py): a shipped name from model/fault_plans or a .toml "
        "path; the link faults and the receiver policy apply to this process's receiving links "
        "(process faults are the supervisor's). Without it the process runs as without faults.",
    )


def parse_pace(text: str) -> float | None:
    """``max`` -> None (as fast as possible), ``realtime`` -> 1.0, ``<float>x`` -> that factor
    (> 0); ValueError otherwise."""
    t = text.strip().lower()
    if t == "max":
        return None
    if t in ("realtime", "real-time", "1x"):
        return 1.0
    if t.endswith("x"):
        try:
            factor = float(t[:-1])
        except ValueError:
            factor = float("nan")
        if factor > 0 and factor < float("inf"):
            return factor
    raise ValueError(f"pace must be max, realtime or a positive factor like 2x, got {text!r}")


def _faults_dir() -> Path:
    return Path(str(resources.files("platoon.model").joinpath("fault_plans")))


def shipped_faults() -> list[str]:
    """Names of the fault scenarios shipped in model/fault_plans, sorted."""
    return sorted(p.stem for p in _faults_dir().glob("*.toml"))


def resolve_faults_path(name_or_path: str | os.PathLike[str]) -> Path:
    """A bare name ("delay2-loss20") -> the shipped model/fault_plans/delay2-loss20.toml; anything
    else is a path. ScenarioError for an unknown name."""
    text = os.fspath(name_or_path)
    if text and os.sep not in text and "/" not in text and not text.endswith(".toml"):
        path = _faults_dir() / f"{text}.toml"
        if path.is_file():
            return path
        raise ScenarioError(
            f"faults: unknown fault scenario {text!r}; shipped: {', '.join(shipped_faults())} "
            "(or give a path to a .toml file)"
        )
    return Path(text)


def faults_for(scenario: Scenario, name_or_path: str | None) -> tuple[Faults | None, Path | None]:
    """The faults file of ``--faults`` (None: no faults), checked against the scenario (VNF-link
    faults need a stale-tolerant pattern; model.tick.make_context); ScenarioError."""
    if name_or_path is None:
        return None, None
    path = resolve_faults_path(name_or_path)
    faults = load_faults(path)
    from platoon.model.tick import make_context  # the simulation's rules for a faulty run

    make_context(scenario, faults)
    return faults, path


def faults_from_args(
    parser: argparse.ArgumentParser, args: argparse.Namespace, scenario: Scenario
) -> Faults | None:
    """The faults of ``--faults``; a bad file is an argparse error (exit status 2)."""
    try:
        return faults_for(scenario, args.faults)[0]
    except ScenarioError as exc:
        parser.error(str(exc))
        raise  # unreachable: parser.error exits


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
    *,
    lower_tx: bool = False,
) -> int:
    """The shell of every role: logging, signals, a Zenoh client session in a ``with`` block
    (with ``lower_tx``, its tx threads at niceness ``common.zenoh_bus.TX_NICE``: see
    ``lower_tx_priority``), then body(bus, ready, stop), whose value is the exit status (0
    also after a signal); 1 on a bus failure."""
    setup_logging(log_level, role)
    log = logging.getLogger(f"platoon.{role.split('/')[0]}")
    stop = install_stop_signals()
    tie_to_supervisor()
    from platoon.common.zenoh_bus import (  # the one module importing zenoh
        ZenohBus,
        lower_tx_priority,
    )

    try:
        with ZenohBus(connect, stop=stop) as bus:
            if lower_tx:
                lower_tx_priority()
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
    publish_every: bool = False  # log (DEBUG beyond the first) and publish every refusal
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
        loud = n <= self.log_first or n % self.log_every == 0
        if loud:
            self.log.warning("refused on %s (%s, #%d): %s", link, reason, n, detail)
        elif self.publish_every:
            self.log.debug("refused on %s (%s, #%d): %s", link, reason, n, detail)
        if loud or self.publish_every:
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


# ---------------------------------------------------------------------------------------------
# The fault shell: one receiving link through its seeded transform

CORRUPT_EXTRA_BYTES = 3  # bytes flipped besides the first one after the map header


def link_name(run: str, key: str) -> str:
    """A link's name for model/faults.py: its key relative to the run prefix
    (``platoon/r/vnf/12`` -> ``vnf/12``)."""
    prefix = keys.run_prefix(run) + "/"
    if not key.startswith(prefix):
        raise ValueError(f"{key!r} is not a key of run {run!r}")
    return key[len(prefix) :]


def corrupt_payload(payload: bytes, seed: int, link: str, source_tick: int, tick: int) -> bytes:
    """The bytes of a delivery the transform marked corrupt, as a bit-flipping channel would hand
    them over: the first byte after the msgpack map header XOR 0xFF, and CORRUPT_EXTRA_BYTES more
    at positions >= 2 XOR non-zero masks, drawn from (seed, link, source tick, delivery tick)
    alone, so every process corrupts a delivery the same way. Always differs from ``payload``."""
    if len(payload) < 3:
        raise ValueError("a payload of fewer than 3 bytes cannot be corrupted this way")
    rng = np.random.default_rng([link_seed(seed, link), source_tick, tick, 0xC0])
    out = bytearray(payload)
    out[1] ^= 0xFF
    positions = rng.integers(2, len(out), size=CORRUPT_EXTRA_BYTES)
    masks = rng.integers(1, 256, size=CORRUPT_EXTRA_BYTES)
    for i, m in zip(positions.tolist(), masks.tolist(), strict=True):
        out[i] ^= m
    return bytes(out)


class FaultyLink:
    """The receiving end of one link in a role with a faults file.

    ``receive`` takes every physically received payload: decode, a LinkGuard for the sender and
    the physical order (garbage and duplicates on the wire are refused as without faults), then
    the message is stored and its deliveries planned (``LinkReceiver.send``). ``release(k)``
    delivers what is due at tick k; refusals (corrupt, duplicate, out-of-order) are counted in
    ``refusals`` and published, a corrupt delivery after really flipping its bytes and watching
    decode refuse it. ``holding()`` is the message the receiver uses at that tick: the newest
    accepted delivery (until the first: the sender's tick-0 message), or None if that message
    was never physically received (a late joiner). Only the messages the transform may still
    deliver or hold are stored. A link no rule matches is ideal, as in model/links.py: it
    holds the message of tick max(k - base_delay, 0), without running the transform.
    """

    def __init__(
        self,
        *,
        run: str,
        key: str,
        cls: type,
        faults: Faults,
        base_delay: int,
        dt: float,
        sender: int | None,
        refusals: Refusals,
    ) -> None:
        self.key = key
        self.name = link_name(run, key)
        self.cls = cls
        self.dt = dt
        self.seed = faults.seed
        self.refusals = refusals
        self.rx = LinkReceiver(
            link=self.name,
            rules=faults.for_link(self.name),
            seed=faults.seed,
            base_delay=base_delay,
        )
        # a link without rules is ideal, as in model/links.py: at tick k it holds the
        # message of tick max(k - base_delay, 0) (in a complete run; else the newest one due),
        # what the transform without an active rule gives, without running it
        self.ideal = not self.rx.rules
        self._ideal_tick = 0
        self.guard = LinkGuard(sender=sender, max_age_ticks=2**62)
        self.store: dict[int, tuple[Any, bytes]] = {}
        self.newest: int | None = None  # newest physically received tick
        self.silent = False  # an input deadline expired and nothing has come since

    @property
    def base_delay(self) -> int:
        return self.rx.base_delay

    def has_through(self, tick: int) -> bool:
        """True once the physical messages up to ``tick`` are in (they arrive in order)."""
        return self.newest is not None and self.newest >= tick

    def receive(self, payload: bytes, now: int, *, max_tick: int | None = None) -> Any | None:
        """One physically received payload at the receiver's tick ``now``: the message, stored
        and sent into the transform, or None if refused (counted). ``max_tick``: newer ticks
        are refused as FUTURE (the sender cannot have them yet)."""
        t = now * self.dt
        try:
            msg = decode(payload, self.cls)
        except DecodeError as exc:
            self.refusals.refuse(self.key, exc.reason, str(exc), now, t)
            return None
        if max_tick is not None and msg.tick > max_tick:
            self.refusals.refuse(self.key, FUTURE, f"tick {msg.tick} while at tick {now}", now, t)
            return None
        reason = self.guard.accept(msg, now)
        if reason is not None:
            sender = getattr(msg, "j", "-")
            self.refusals.refuse(self.key, reason, f"j={sender} tick {msg.tick}", now, t)
            return None
        self.store[msg.tick] = (msg, bytes(payload))
        if not self.ideal:
            self.rx = self.rx.send(msg.tick, self.dt)
        self.newest = msg.tick
        return msg

    def release(self, k: int) -> tuple[tuple[str, int], ...]:
        """Deliver what is due at tick k; returns the transform's refusals (reason, source)."""
        if self.ideal:  # the newest message due by now (all of them arrive on time)
            due = [t for t in self.store if t <= k - self.rx.base_delay]
            if due:
                self._ideal_tick = max(due)
                for tick in [t for t in self.store if t < self._ideal_tick]:
                    del self.store[tick]
            return ()
        self.rx, _, refused = self.rx.release(k)
        t = k * self.dt
        for reason, src in refused:
            if reason == "corrupt":
                self._refuse_corrupt(src, k)
            else:
                self.refusals.refuse(self.key, reason, f"tick {src} delivered at tick {k}", k, t)
        self._trim()
        return refused

    def _refuse_corrupt(self, src: int, k: int) -> None:
        t = k * self.dt
        bad = corrupt_payload(self.store[src][1], self.seed, self.name, src, k)
        try:
            decode(bad, self.cls)
        except DecodeError as exc:
            detail = f"tick {src} delivered at tick {k} with flipped bytes: {exc}"
            self.refusals.refuse(self.key, exc.reason, detail, k, t)
        else:  # a CRC32 collision (2^-32): refused all the same, as the transform says
            self.refusals.log.error("%s: corrupted tick %d passed the checksum", self.key, src)
            self.refusals.refuse(self.key, "corrupt", f"tick {src}: undetected, refused", k, t)

    def _trim(self) -> None:
        rx = self.rx
        keep = {rx.holding, *(d.source_tick for d in rx.pending)}
        if rx.channel.frozen_tick is not None:
            keep.add(rx.channel.frozen_tick)
        for tick in [t for t in self.store if t not in keep]:
            del self.store[tick]

    @property
    def held_tick(self) -> int:
        """The source tick the receiver holds after its last release."""
        return self._ideal_tick if self.ideal else self.rx.holding

    def holding(self) -> Any | None:
        """The message the receiver uses now (see the class docstring)."""
        entry = self.store.get(self.held_tick)
        return None if entry is None else entry[0]

    def newest_message(self, at_most: int) -> Any | None:
        """The newest stored physical message of a tick <= at_most (a fallback for late
        joiners whose held tick never arrived)."""
        ticks = [t for t in self.store if t <= at_most]
        return self.store[max(ticks)][0] if ticks else None

    @property
    def refused(self) -> tuple[int, int, int]:
        return self.rx.refused
