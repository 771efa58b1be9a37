"""Link faults at the transport seam: a bus that wraps the real one and runs every receiving
link through its seeded transform (model/faults.py), in the receiver's ticks.

A role subscribes through a :class:`FaultyBus` and drives each subscription with the tick it is
at: ``release(k)`` makes receivable what the link delivers by tick k, and ``horizon(key)`` is
the newest source tick the link has physically received on a key. Everything else (publishers,
tokens, queries) is the wrapped bus's.

Without a faults file (``faults=None``) every subscription is a :class:`LiveSubscription`: the
wrapped queue as it is, which delivers every sample when it arrives and vouches for no tick
(``horizon`` None: what the role has received is all it knows).

With a faults file every subscription to a link's key is a :class:`FaultySubscription`, the
transport-side twin of model/links.py. Every physically received payload is decoded (a batch
into its messages), checked (sender, physical order: garbage and duplicates on the wire are
refused as without faults) and sent into its link's seeded transform, in tick order. At
``release(k)`` the transform decides what is delivered: the accepted deliveries are queued as
single-message samples, in delivery order; a delivery the transform marks corrupt is really
corrupted (:func:`corrupt_payload`) and refused by :func:`common.wire.decode` (CRC32); the
transform's duplicates and reorderings are refused. Every refusal goes to the role's
:class:`common.refusals.Refusals`. Until its first accepted delivery a link holds the sender's
tick-0 message (both ends know the initial state), so that one is delivered at the first release
it is in. A link no rule matches is ideal, as in model/links.py: at tick k it delivers the
messages up to tick max(k - base_delay, 0), without running the transform. Because a role
releases tick k only once the sender's physical messages up to tick k - base_delay are in (or it
gives up waiting), a faulty run is the simulation's run.
"""

from __future__ import annotations

from collections import deque
from typing import Any, Protocol, Self, runtime_checkable

import numpy as np
from platoon.common import keys
from platoon.common.bus import (
    Bus,
    Publisher,
    Queryable,
    QueryHandler,
    Sample,
    Subscription,
    Token,
    incoming,
)
from platoon.common.link_guard import LinkGuard
from platoon.common.refusals import Refusals
from platoon.common.wire import (
    DecodeError,
    LeaderCmdMsg,
    UavCmdMsg,
    UavStateMsg,
    VnfMsg,
    decode,
    decode_many,
    encode,
)
from platoon.model.faults import Faults, LinkReceiver, link_seed

CORRUPT_EXTRA_BYTES = 3  # bytes flipped besides the first one after the map header
NO_AGE_LIMIT = 2**62  # a link's physical guard: every age is the transform's to judge

# the message class and the sender of a link's key, by key kind
_CLASSES: dict[str, type] = {
    keys.VNF: VnfMsg,
    keys.UAV_STATE: UavStateMsg,
    keys.UAV_CMD: UavCmdMsg,
    keys.LEADER_CMD: LeaderCmdMsg,
}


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


@runtime_checkable
class LinkSubscription(Subscription, Protocol):
    """A subscription driven by the receiver's tick."""

    def release(self, tick: int) -> None:
        """Make receivable what the link delivers by the receiver's tick ``tick``."""
        ...

    def horizon(self, key: str) -> int | None:
        """The newest source tick physically received on ``key`` (None: not known)."""
        ...


class LiveSubscription:
    """A live link: the wrapped queue, which delivers every sample as it arrives."""

    def __init__(self, sub: Subscription) -> None:
        self.key_expr = sub.key_expr
        self.recv = sub.recv
        self.try_recv = sub.try_recv
        self.drain = sub.drain
        self.close = sub.close

    def release(self, tick: int) -> None:
        """Nothing is held back."""

    def horizon(self, key: str) -> int | None:
        """A live link vouches for no tick."""
        return None


class _Link:
    """The receiving end of one key's link: its physical guard, its stored payloads and its
    transform (None: the ideal link)."""

    def __init__(self, name: str, cls: type, sender: int | None, rx: LinkReceiver) -> None:
        self.name = name
        self.cls = cls
        self.guard = LinkGuard(sender=sender, max_age_ticks=NO_AGE_LIMIT)
        self.rx = rx if rx.rules else None
        self.base_delay = rx.base_delay
        self.store: dict[int, bytes] = {}  # source tick -> its single-message payload
        self.delivered = -1  # the newest source tick delivered to the role
        self.newest: int | None = None  # the newest source tick physically received

    def take(self, msg: Any, payload: bytes, dt: float) -> None:
        """A physically received message, checked by the guard: store it, plan its fate."""
        self.store[msg.tick] = payload
        self.newest = msg.tick
        if self.rx is not None:
            self.rx = self.rx.send(msg.tick, dt)

    def release(self, k: int) -> tuple[list[int], tuple[tuple[str, int], ...]]:
        """The source ticks delivered at tick k, and the transform's refusals (reason, tick)."""
        if self.rx is None:  # ideal: every message up to max(k - base_delay, 0), in order
            last = max(k - self.base_delay, 0)
            out = sorted(t for t in self.store if self.delivered < t <= last)
            self._deliver(out)
            return out, ()
        first = self.rx.latest_tick < 0
        self.rx, accepted, refused = self.rx.release(k)
        out = list(accepted)
        if first and 0 in self.store and 0 not in out:  # held until the first acceptance
            out.insert(0, 0)
        out = [t for t in out if t > self.delivered]
        self._deliver(out)
        return out, refused

    def _deliver(self, ticks: list[int]) -> None:
        if ticks:
            self.delivered = ticks[-1]

    def trim(self) -> None:
        """Forget the payloads the transform can no longer deliver."""
        if self.rx is None:  # the ideal link: what it has not delivered yet
            self.store = {t: p for t, p in self.store.items() if t > self.delivered}
            return
        keep = {d.source_tick for d in self.rx.pending}
        if self.rx.channel.frozen_tick is not None:
            keep.add(self.rx.channel.frozen_tick)
        if self.rx.latest_tick < 0:
            keep.add(0)
        self.store = {t: p for t, p in self.store.items() if t in keep}


class FaultySubscription:
    """A subscription whose links run their seeded transforms (module docstring). Samples on
    keys that are not links of the run pass through as they arrive."""

    def __init__(self, sub: Subscription, bus: FaultyBus) -> None:
        self.key_expr = sub.key_expr
        self._sub = sub
        self._bus = bus
        self._links: dict[str, _Link] = {}
        self._out: deque[Sample] = deque()
        self._now = 0  # the newest released tick (the time of physical refusals)
        self._released = False  # a tick released: from then on the jump-ahead bound holds

    # -- the queue of delivered samples

    def recv(self, timeout: float | None = None) -> Sample | None:
        """The next delivered sample; if there is none, take in what physically arrives within
        timeout (a sample a release may then deliver) and look again."""
        if not self._out:
            for sample in incoming(self._sub, timeout):
                self._arrive(sample)
        return self._out.popleft() if self._out else None

    def try_recv(self) -> Sample | None:
        return self.recv(timeout=0.0)

    def drain(self) -> list[Sample]:
        for sample in incoming(self._sub, 0.0):
            self._arrive(sample)
        out = list(self._out)
        self._out.clear()
        return out

    def close(self) -> None:
        self._sub.close()

    # -- the receiver's tick

    def release(self, tick: int) -> None:
        """Take in what has arrived, then deliver what every link delivers by ``tick``."""
        self._now = tick
        self._released = True
        for sample in incoming(self._sub, 0.0):
            self._arrive(sample)
        for key, link in self._links.items():
            ticks, refused = link.release(tick)
            for source in ticks:
                self._out.append(Sample(key=key, payload=link.store[source]))
            for reason, source in refused:
                self._refuse_delivery(key, link, reason, source, tick)
            link.trim()

    def horizon(self, key: str) -> int | None:
        link = self._links.get(key)
        return None if link is None else link.newest

    # -- physical arrivals

    def _arrive(self, sample: Sample) -> None:
        link = self._links.get(sample.key) or self._bus.link_for(sample.key)
        if link is None:  # not a link of the run: as it came
            self._out.append(sample)
            return
        self._links[sample.key] = link
        try:
            msgs = decode_many(sample.payload, link.cls)
        except DecodeError as exc:
            self._refuse(sample.key, exc.reason, str(exc))
            return
        one = len(msgs) == 1
        for msg in msgs:
            # a tick far ahead of the receiver's (a forgery) must not move the link's tick
            # order on (every later genuine message would be out of order): the guard's
            # max_ahead from the first release on (a rejoining receiver's first tick is unknown)
            reason = link.guard.accept(msg, self._now if self._released else msg.tick)
            if reason is not None:
                self._refuse(sample.key, reason, f"j={getattr(msg, 'j', '-')} tick {msg.tick}")
                continue
            link.take(msg, bytes(sample.payload) if one else encode(msg), self._bus.dt)

    def _refuse(self, key: str, reason: str, detail: str) -> None:
        k = self._now
        self._bus.refusals.refuse(key, reason, detail, k, k * self._bus.dt)

    def _refuse_delivery(self, key: str, link: _Link, reason: str, source: int, k: int) -> None:
        where = f"tick {source} delivered at tick {k}"
        if reason != "corrupt":
            self._refuse(key, reason, where)
            return
        bad = corrupt_payload(link.store[source], self._bus.faults.seed, link.name, source, k)
        try:
            decode(bad, link.cls)
        except DecodeError as exc:
            self._refuse(key, exc.reason, f"{where} with flipped bytes: {exc}")
        else:  # a CRC32 collision (2^-32): refused all the same, as the transform says
            self._bus.refusals.log.error("%s: corrupted tick %d passed the checksum", key, source)
            self._refuse(key, "corrupt", f"tick {source}: undetected, refused")


class FaultyBus:
    """A :class:`common.bus.Bus` whose subscriptions are links in the receiver's ticks (module
    docstring). ``vnf_delay``: the base delay of the VNF links (the information pattern's lag;
    every other link has none). ``refusals`` counts what the links refuse."""

    def __init__(
        self,
        bus: Bus,
        *,
        faults: Faults | None,
        run: str,
        dt: float,
        refusals: Refusals,
        vnf_delay: int = 0,
    ) -> None:
        self.bus = bus
        self.faults = faults
        self.run = run
        self.dt = dt
        self.refusals = refusals
        self.vnf_delay = vnf_delay
        self.declared_publications = bus.declared_publications
        self.declared_subscriptions = bus.declared_subscriptions
        self.declared_tokens = bus.declared_tokens

    def link_for(self, key: str) -> _Link | None:
        """A new receiving end for a link's key (None: not a link of this run)."""
        assert self.faults is not None
        try:
            kind, j = keys.parse(key)
            name = link_name(self.run, key)
        except ValueError:
            return None
        cls = _CLASSES.get(kind)
        if cls is None:
            return None
        base = self.vnf_delay if kind == keys.VNF else 0
        rx = LinkReceiver(
            link=name, rules=self.faults.for_link(name), seed=self.faults.seed, base_delay=base
        )
        return _Link(name, cls, None if kind == keys.LEADER_CMD else j, rx)

    def subscribe(
        self,
        key_expr: str,
        *,
        capacity: int | None = None,
        budget: int | None = None,
        fifo: bool = False,
    ) -> LiveSubscription | FaultySubscription:
        sub = self.bus.subscribe(key_expr, capacity=capacity, budget=budget, fifo=fifo)
        return LiveSubscription(sub) if self.faults is None else FaultySubscription(sub, self)

    def publisher(self, key: str) -> Publisher:
        return self.bus.publisher(key)

    def liveliness_token(self, key: str) -> Token:
        return self.bus.liveliness_token(key)

    def alive(self, key_expr: str) -> set[str]:
        return self.bus.alive(key_expr)

    def subscribe_alive(self, key_expr: str, *, history: bool = True) -> Subscription:
        return self.bus.subscribe_alive(key_expr, history=history)

    def get(self, key_expr: str, timeout: float = 1.0) -> list[Sample]:
        return self.bus.get(key_expr, timeout=timeout)

    def queryable(self, key_expr: str, handler: QueryHandler) -> Queryable:
        return self.bus.queryable(key_expr, handler)

    def close(self) -> None:
        self.bus.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
