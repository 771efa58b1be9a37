"""Fault injection as data: seeded, pure link-fault transforms and the receiving end of a link.

A *link* is the directed stream of one key's messages from its sender to one receiver, named by
its key relative to the run prefix: ``vnf/12`` (VNF 12 -> agent 13), ``uav/3/state`` (world ->
agent 3), ``uav/3/cmd`` (agent 3 -> world), ``leader/cmd``. A ``LinkFault`` applies to every link
whose name matches its ``links`` key expression (``vnf/*``, ``vnf/12``, ``uav/*/cmd``, ``**``).

The fate of the message of tick k on a link is drawn from a generator seeded by (seed, link, k)
alone, so it is the same in the in-process simulation and over Zenoh, in any process, in any
order of evaluation (only the Gilbert-Elliott channel state carries over from message to
message, in tick order):

    loss           Bernoulli drop with this probability
    ge_*           Gilbert-Elliott bursts: a good/bad Markov channel with its own loss in each
    delay_ticks    fixed delay, plus a uniform 0..jitter_ticks
    reorder        probability that the message is held back one extra tick (its successor
                   overtakes it; the receiver then refuses the older one as out of order)
    duplicate      probability that a second copy arrives one tick later
    corrupt        probability that its bytes are flipped in transit (the receiver's checksum
                   refuses it)
    freeze_from/freeze_until (s)   in this window the link keeps delivering the message of the
                   window's first tick instead of the new ones

Faults act in lockstep ticks at the receiving end of the transport: every message physically
arrives (Zenoh is reliable), then the link's transform decides what the receiver gets and when.
That keeps a faulty run deterministic and identical between the simulation and the distributed
runtime. Real network faults (nftables loss, a delay proxy) come on top and are not seeded.

``LinkReceiver`` is the receiving end: pending deliveries, the newest accepted message, and
counted refusals (``corrupt``, ``duplicate``, ``out-of-order``).
"""

from __future__ import annotations

import math
import tomllib
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
from platoon.model.keyexpr import includes
from platoon.model.scenario import ScenarioError, _at_least, _build, _check_keys


@dataclass(frozen=True, slots=True, kw_only=True)
class LinkFault:
    """One fault rule for the links matching ``links`` (times in seconds of simulation)."""

    links: str = "vnf/*"
    start: float = 0.0  # active from [s]
    end: float = math.inf  # active until [s]
    loss: float = 0.0
    ge_good_to_bad: float = 0.0  # Gilbert-Elliott P(good -> bad) per message
    ge_bad_to_good: float = 1.0  # P(bad -> good) per message
    ge_loss_bad: float = 1.0  # loss probability in the bad state
    delay_ticks: int = 0
    jitter_ticks: int = 0
    reorder: float = 0.0
    duplicate: float = 0.0
    corrupt: float = 0.0
    freeze_from: float = math.inf  # [s]
    freeze_until: float = math.inf  # [s]


@dataclass(frozen=True, slots=True, kw_only=True)
class ProcessFault:
    """A fault of a whole process (runtime; the simulation models ``kill`` as an outage)."""

    kind: str  # "kill" | "freeze" | "slow"
    target: str  # "agent/<j>" | "leader"
    at: float  # [s] of simulation time
    duration: float = 0.0  # freeze / slow: for how long; kill: restarted no sooner [s, simulated]
    slow_ms: float = 0.0  # slow: extra compute time per tick [ms]


@dataclass(frozen=True, slots=True, kw_only=True)
class ReceiverPolicy:
    """What a follower does with missing or late predecessor data."""

    policy: str = "hold"  # "hold": use the newest message as is; "propagate": by its age
    staleness_ticks: int = 100  # beyond this age: safe flight until data returns


@dataclass(frozen=True, slots=True, kw_only=True)
class Faults:
    """A fault scenario (``platoon sim|run SCENARIO --faults FAULTS.toml``)."""

    seed: int = 0
    links: tuple[LinkFault, ...] = ()
    processes: tuple[ProcessFault, ...] = ()
    receiver: ReceiverPolicy | None = None  # None: the scenario's information.predictor

    def for_link(self, link: str) -> tuple[LinkFault, ...]:
        """The rules that apply to a link name such as ``vnf/12``."""
        return tuple(f for f in self.links if includes(f.links, link))


NO_FAULTS = Faults()
T = TypeVar("T")

_PROBABILITIES = ("loss", "ge_good_to_bad", "ge_bad_to_good", "ge_loss_bad", "reorder",
                  "duplicate", "corrupt")  # fmt: skip


def faults_from_dict(raw: dict[str, Any]) -> Faults:
    """Validate a parsed faults file; every error names its key."""
    _check_keys(raw, ["seed", "link", "process", "receiver"], "")
    seed = raw.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ScenarioError(f"seed: expected an integer >= 0, got {seed!r}")
    links = _array_of_tables(raw, "link", _link_fault)
    processes = _array_of_tables(raw, "process", _process_fault)
    receiver = _receiver_policy(raw["receiver"]) if "receiver" in raw else None
    return Faults(seed=seed, links=links, processes=processes, receiver=receiver)


def _link_fault(item: dict[str, Any], path: str) -> LinkFault:
    f = _build(LinkFault, item, path)
    for name in _PROBABILITIES:
        p = getattr(f, name)
        if not 0.0 <= p <= 1.0:
            raise ScenarioError(f"{path}.{name}: a probability in [0, 1] (got {p})")
    for name in ("delay_ticks", "jitter_ticks"):
        _at_least(getattr(f, name), 0, f"{path}.{name}")
    if not f.end > f.start:
        raise ScenarioError(f"{path}.end: must be after start ({f.end} <= {f.start})")
    if f.freeze_until < f.freeze_from:
        raise ScenarioError(f"{path}.freeze_until: before freeze_from")
    try:
        includes(f.links, "vnf/1")
    except ValueError as err:
        raise ScenarioError(f"{path}.links: {err}") from err
    return f


def _process_fault(item: dict[str, Any], path: str) -> ProcessFault:
    p = _build(ProcessFault, item, path)
    if p.kind not in ("kill", "freeze", "slow"):
        raise ScenarioError(f"{path}.kind: one of kill, freeze, slow (got {p.kind!r})")
    head, _, tail = p.target.partition("/")
    if not (p.target == "leader" or (head == "agent" and tail.isdigit() and int(tail) >= 1)):
        raise ScenarioError(f"{path}.target: 'leader' or 'agent/<j>' (got {p.target!r})")
    if p.at < 0 or p.duration < 0 or p.slow_ms < 0:
        raise ScenarioError(f"{path}: at, duration and slow_ms must be >= 0")
    return p


def _receiver_policy(raw: object) -> ReceiverPolicy:
    if not isinstance(raw, dict):
        raise ScenarioError("receiver: expected a table")
    receiver = _build(ReceiverPolicy, raw, "receiver")
    if receiver.policy not in ("hold", "propagate"):
        raise ScenarioError(f"receiver.policy: 'hold' or 'propagate' (got {receiver.policy!r})")
    if receiver.staleness_ticks < 1:
        raise ScenarioError("receiver.staleness_ticks: must be >= 1")
    return receiver


def load_faults(path: str | Path) -> Faults:
    """Read and validate a faults TOML file."""
    try:
        raw = tomllib.loads(Path(path).read_text(encoding="utf-8"))
    except OSError as err:
        raise ScenarioError(f"faults: cannot read {path}: {err.strerror or err}") from err
    except UnicodeDecodeError as err:
        raise ScenarioError(f"faults: {path} is not UTF-8 text ({err.reason})") from err
    except tomllib.TOMLDecodeError as err:
        raise ScenarioError(f"faults: {path} is not valid TOML: {err}") from err
    try:
        return faults_from_dict(raw)
    except ScenarioError as err:  # the key's error, named with its file
        raise ScenarioError(f"faults file {path}: {err}") from err


def _array_of_tables(
    raw: dict[str, Any], key: str, parse: Callable[[dict[str, Any], str], T]
) -> tuple[T, ...]:
    """Each table of the array ``key`` ([[key]]) parsed, its path ``key[i]``."""
    items = raw.get(key, [])
    if not isinstance(items, list) or not all(isinstance(x, dict) for x in items):
        raise ScenarioError(f"{key}: expected an array of tables ([[{key}]])")
    return tuple(parse(item, f"{key}[{i}]") for i, item in enumerate(items))


# ----------------------------------------------------------------------------------------------
# The transform of one link


@dataclass(frozen=True, slots=True)
class Delivery:
    """One arrival at the receiver: the message of ``source_tick`` arrives at ``deliver_tick``."""

    deliver_tick: int
    source_tick: int
    corrupt: bool = False
    late: bool = False  # held back (reorder): arrives after the others due the same tick


def link_seed(seed: int, link: str) -> int:
    """A stable 32-bit number for a link name (zlib.crc32, the same in every process)."""
    return zlib.crc32(f"{seed}:{link}".encode())


@dataclass(frozen=True, slots=True, kw_only=True)
class LinkChannel:
    """The evolving part of a link's transform: the Gilbert-Elliott state and a frozen message."""

    bad: bool = False
    frozen_tick: int | None = None


def plan(
    rules: tuple[LinkFault, ...],
    seed: int,
    link: str,
    tick: int,
    dt: float,
    base_delay: int,
    channel: LinkChannel,
) -> tuple[tuple[Delivery, ...], LinkChannel]:
    """The deliveries of the message of ``tick`` on a link, and the channel after it.

    ``base_delay`` is the link's delay without faults (the information pattern's lag). Rules
    active at t = tick * dt apply in order; a dropped message gives no delivery.
    """
    t = tick * dt
    active = [r for r in rules if r.start <= t < r.end]
    if not active:
        return (Delivery(tick + base_delay, tick),), replace(channel, frozen_tick=None)
    rng = np.random.default_rng([link_seed(seed, link), tick])
    # one fixed set of draws per message, whatever the rules, so seeds stay comparable
    draws = rng.random(8)
    jitter_draw = rng.random(len(active))
    delay, source, frozen = base_delay, tick, channel.frozen_tick
    lost = duplicate = corrupt = held_back = False
    bad = channel.bad
    for i, r in enumerate(active):
        if r.ge_good_to_bad > 0.0:
            bad = draws[0] < (r.ge_good_to_bad if not bad else 1.0 - r.ge_bad_to_good)
            lost |= bad and draws[1] < r.ge_loss_bad
        lost |= draws[2] < r.loss
        delay += r.delay_ticks + int(jitter_draw[i] * (r.jitter_ticks + 1))
        held_back = bool(draws[3] < r.reorder)
        delay += int(held_back)
        duplicate |= draws[4] < r.duplicate
        corrupt |= draws[5] < r.corrupt
    if any(r.freeze_from <= t < r.freeze_until for r in active):
        frozen = tick if frozen is None else frozen  # the first frozen tick's message, again
        source = frozen
    else:
        frozen = None
    channel = LinkChannel(bad=bad, frozen_tick=frozen)
    if lost:
        return (), channel
    out = [Delivery(tick + delay, source, corrupt, held_back)]
    if duplicate:
        out.append(Delivery(tick + delay + 1, source, corrupt, held_back))
    return tuple(out), channel


# ----------------------------------------------------------------------------------------------
# The receiving end of a link


REFUSALS = ("corrupt", "duplicate", "out-of-order")


@dataclass(frozen=True, slots=True, kw_only=True)
class LinkReceiver:
    """Pure state of a link's receiving end. ``latest_tick`` is the newest accepted source tick
    (-1: none yet); until then the receiver holds the sender's tick-0 message (both ends know
    the initial state): ``holding`` is the tick of the message it uses."""

    link: str
    rules: tuple[LinkFault, ...] = ()
    seed: int = 0
    base_delay: int = 0
    channel: LinkChannel = field(default_factory=LinkChannel)
    pending: tuple[Delivery, ...] = ()
    latest_tick: int = -1
    delivered: int = 0  # deliveries that reached the receiver (accepted or refused)
    refused: tuple[int, ...] = (0, 0, 0)  # counts per REFUSALS reason

    def send(self, tick: int, dt: float) -> LinkReceiver:
        """The sender published its message of ``tick``: plan its deliveries."""
        new, channel = plan(self.rules, self.seed, self.link, tick, dt, self.base_delay,
                            self.channel)  # fmt: skip
        pending = tuple(sorted(self.pending + new, key=lambda d: (d.deliver_tick, d.late)))
        return replace(self, channel=channel, pending=pending)

    def release(
        self, now: int
    ) -> tuple[LinkReceiver, tuple[int, ...], tuple[tuple[str, int], ...]]:
        """Deliver everything due by tick ``now``. Returns the receiver, the accepted source
        ticks and the refusals (reason, source tick), both in delivery order."""
        due = [d for d in self.pending if d.deliver_tick <= now]
        if not due:
            return self, (), ()
        latest, accepted, refusals = self.latest_tick, [], []
        for d in due:
            if d.corrupt:
                refusals.append(("corrupt", d.source_tick))
            elif d.source_tick == latest:
                refusals.append(("duplicate", d.source_tick))
            elif d.source_tick < latest:
                refusals.append(("out-of-order", d.source_tick))
            else:
                latest = d.source_tick
                accepted.append(d.source_tick)
        counts = tuple(c + sum(r == name for r, _ in refusals)
                       for c, name in zip(self.refused, REFUSALS, strict=True))  # fmt: skip
        rx = replace(
            self,
            pending=tuple(d for d in self.pending if d.deliver_tick > now),
            latest_tick=latest,
            delivered=self.delivered + len(due),
            refused=counts,
        )
        return rx, tuple(accepted), tuple(refusals)

    @property
    def holding(self) -> int:
        return max(self.latest_tick, 0)

    def oldest_needed(self) -> int:
        """The oldest source tick this receiver may still need (for history trimming)."""
        return min([self.holding, *(d.source_tick for d in self.pending)])
