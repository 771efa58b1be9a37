"""The transport seam: a ``Bus`` protocol, a queue-based subscription and an in-memory bus.

Roles talk only through a :class:`Bus`. Two implementations:

* :class:`InMemoryBus` (here): buses sharing one :class:`InMemoryHub` in one process; a put is
  delivered synchronously, in order, to every matching subscription (of every bus on the hub,
  the publishing one included, as Zenoh does). Thread-safe. Used by most tests to run the whole
  platoon in one process.
* ``common.zenoh_bus.ZenohBus``: the same over a real Zenoh session (client of a router).

Key expressions follow Zenoh's rules (``/``-separated non-empty chunks; ``*`` is exactly one
chunk, ``**`` zero or more; ``#``, ``?`` and ``$`` refused; canonical form only, so ``**/**`` and
``**/*`` are refused as Zenoh does). Publishers and liveliness tokens need concrete keys (no
wildcard); subscriptions and :meth:`Bus.alive` take key expressions.

A subscription is a queue: the transport pushes :class:`Sample` objects, the role pulls them with
``recv(timeout)``, ``try_recv()`` or ``drain()``. No sample is dropped silently: in memory the
queue is unbounded unless a ``capacity`` or a ``budget`` is given; over Zenoh it has the budget
``SUBSCRIPTION_BUDGET`` unless another bound is given, and a role's own link read at least every
common.roles.POLL_S may ask for ``fifo`` (common/zenoh_bus.py: less work a sample, and a sender
held back once it holds a bounded number). With a ``capacity`` [samples] each
overflow drops the oldest sample and is counted in ``overflowed``. With a ``budget`` [bytes] a
sample that would take the queue's bytes (:func:`sample_bytes`: payload, key and the objects'
overhead) past it is refused: dropped on arrival, never blocking the transport (no backpressure:
a full queue that made its sender wait closed cycles through the one router and stalled a
25-agent run), counted per key in ``refused`` and logged (the first LOG_FIRST of a key, then
every 1000th). ``SUBSCRIPTION_BUDGET`` is the budget of the roles' wide subscriptions (the
recorder, the monitor, the supervisor: every key of a run, or the events key that every role
may put) and of every Zenoh subscription that names no other bound.

One-shot queries: :meth:`Bus.queryable` answers :meth:`Bus.get` with the replies of a handler
(``handler(query_key_expr) -> [(key, payload), ...]``; a reply must match both the query and
the queryable's key expression, else it is dropped). :class:`LastValueCache` is such a queryable
holding the latest payloads of every key under a key expression (as the recorder's
tools/recorder.LastValues does for a run, so that an agent that rejoins can fetch its own).

Every bus records, in declaration order, ``declared_publications``, ``declared_subscriptions``
and ``declared_tokens`` (key strings), so a test can show a role declares exactly the keys it
should.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from typing import Protocol, Self, runtime_checkable

from platoon.model.keyexpr import check_key, check_key_expr, includes

PUT = "put"
DELETE = "delete"

OVER_BUDGET = "over-budget"  # the refusal reason of a sample beyond its queue's byte budget
# [bytes] the budget of a role's wide subscription: 25 agents at pace max put about 1.5 MB/s
# (75 messages a tick of 0.2-2 kB, about 50 ticks/s), so this is 20 s and more of lag behind the
# run, which no role of a legitimate run comes near; a flood beyond it is refused.
SUBSCRIPTION_BUDGET = 32 << 20
# samples one receive (:func:`incoming`) takes at most before its caller looks at its stop flag
# and its other links again (a flood that arrives as fast as it is refused would otherwise keep
# it in one loop); 53 ticks of a 25-UAV run's traffic
TAKE_LIMIT = 4096
SAMPLE_OVERHEAD = 200  # [bytes] a Sample and its bytes and str objects, besides their contents
LOG_FIRST = 5  # refusals of one key logged in full before rate limiting

log = logging.getLogger("platoon.bus")


def sample_bytes(sample: Sample) -> int:
    """What a queued sample holds in memory [bytes]: payload, key and SAMPLE_OVERHEAD."""
    return len(sample.payload) + len(sample.key) + SAMPLE_OVERHEAD


def check_bounds(capacity: int | None, budget: int | None, fifo: bool) -> None:
    """Refuse a FIFO subscription with a bound of its own (Bus.subscribe)."""
    if fifo and (capacity is not None or budget is not None):
        raise ValueError("a FIFO subscription takes neither a capacity nor a budget")


class BusError(RuntimeError):
    """A transport failure: cannot connect, or use of a closed bus."""


@dataclass(frozen=True, slots=True)
class Sample:
    """One received sample: the concrete key it was put on and its payload.

    For liveliness subscriptions ``kind`` is PUT when the token appears and DELETE when it
    goes away (payload empty); for data it is always PUT. ``timestamp``: when the network
    received it [s since the epoch, time.time()'s clock], one clock for every sample of a run:
    over Zenoh the router's timestamp (a Zenoh router stamps every sample it routes), in memory
    the hub's delivery; None if the transport gave none.
    """

    key: str
    payload: bytes
    kind: str = PUT
    timestamp: float | None = field(default=None, compare=False)  # not part of the content


# ---------------------------------------------------------------------------------------------
# Protocols


@runtime_checkable
class Publisher(Protocol):
    """Puts payloads on one concrete key."""

    key: str

    def put(self, payload: bytes) -> None: ...

    def has_subscribers(self) -> bool:
        """True if some subscription currently matches the key (as far as the bus knows)."""
        ...


@runtime_checkable
class Subscription(Protocol):
    """A queue of samples received on a key expression."""

    key_expr: str

    def recv(self, timeout: float | None = None) -> Sample | None:
        """The next sample, waiting up to timeout seconds (None: forever); None on timeout or
        once the subscription is closed and empty."""
        ...

    def try_recv(self) -> Sample | None:
        """The next sample if one is queued, else None (never waits)."""
        ...

    def drain(self) -> list[Sample]:
        """Every queued sample, oldest first (never waits)."""
        ...

    def close(self) -> None: ...


@runtime_checkable
class Token(Protocol):
    """A liveliness token: alive until undeclared or its bus (process) goes away."""

    key: str

    def undeclare(self) -> None: ...


QueryHandler = Callable[[str], Iterable[tuple[str, bytes]]]
"""Answers a query on a key expression with (concrete key, payload) replies."""


@runtime_checkable
class Queryable(Protocol):
    """Answers :meth:`Bus.get` queries on a key expression until undeclared (or its bus closes)."""

    key_expr: str

    def undeclare(self) -> None: ...


@runtime_checkable
class Bus(Protocol):
    """The one seam for transport. Use as a context manager; close() is idempotent."""

    declared_publications: list[str]
    declared_subscriptions: list[str]
    declared_tokens: list[str]

    def publisher(self, key: str) -> Publisher: ...

    def subscribe(
        self,
        key_expr: str,
        *,
        capacity: int | None = None,
        budget: int | None = None,
        fifo: bool = False,
    ) -> Subscription:
        """Samples put on keys matching key_expr, in a queue (module docstring): with a
        ``capacity`` drop-oldest, with a ``budget`` refused beyond it. ``fifo``: the caller
        reads it at least every common.roles.POLL_S (a role's own link), and a transport may
        then hand samples over with less work and make their sender wait once it holds a
        bounded number (common/zenoh_bus.py); a reader that may fall behind leaves it off."""
        ...

    def liveliness_token(self, key: str) -> Token: ...

    def alive(self, key_expr: str) -> set[str]:
        """The keys of the liveliness tokens currently alive that match key_expr."""
        ...

    def subscribe_alive(self, key_expr: str, *, history: bool = True) -> Subscription:
        """Liveliness changes matching key_expr: PUT when a token appears, DELETE when it goes.
        With history, the tokens alive now are reported first as PUTs."""
        ...

    def get(self, key_expr: str, timeout: float = 1.0) -> list[Sample]:
        """One-shot query: the replies of every queryable matching key_expr, waiting at most
        timeout seconds; an empty list if there is none."""
        ...

    def queryable(self, key_expr: str, handler: QueryHandler) -> Queryable:
        """Answer queries intersecting key_expr with handler(query_key_expr)."""
        ...

    def close(self) -> None: ...

    def __enter__(self) -> Self: ...

    def __exit__(self, *exc: object) -> None: ...


def incoming(sub: Subscription, timeout: float | None) -> Iterator[Sample]:
    """What ``sub`` delivers, oldest first: the first sample waited for up to ``timeout`` (0:
    none), then what is queued, TAKE_LIMIT samples at most (the rest stays for the next call)."""
    sample = sub.recv(timeout=timeout)
    taken = 0
    while sample is not None:
        yield sample
        taken += 1
        if taken == TAKE_LIMIT:
            return
        sample = sub.try_recv()


# ---------------------------------------------------------------------------------------------
# The queue behind every subscription


class QueueSubscription:
    """Thread-safe FIFO of samples; the transport calls :meth:`push`, the role pulls.

    ``capacity`` None: no bound in samples; otherwise a push onto a full queue drops the oldest
    sample and counts it in ``overflowed``. ``budget`` None: no bound in bytes; otherwise a push
    that would take ``held_bytes`` past it is refused (module docstring), counted per key in
    ``refused`` and logged; a push never waits. ``received`` counts every sample queued;
    ``duplicates`` counts what a transport suppressed before pushing (repeated liveliness
    reports).
    """

    def __init__(
        self,
        key_expr: str,
        *,
        capacity: int | None = None,
        budget: int | None = None,
        on_close: Callable[[QueueSubscription], None] | None = None,
    ) -> None:
        if capacity is not None and capacity < 1:
            raise ValueError(f"capacity must be >= 1 or None, got {capacity}")
        if budget is not None and budget < 1:
            raise ValueError(f"budget must be >= 1 byte or None, got {budget}")
        self.key_expr = key_expr
        self.capacity = capacity
        self.budget = budget
        self.received = 0
        self.overflowed = 0
        self.duplicates = 0
        self.held_bytes = 0  # what the queued samples hold (sample_bytes)
        self.peak_bytes = 0
        self.refused: dict[str, int] = {}  # key -> samples refused beyond the budget
        self._items: deque[Sample] = deque()
        self._cond = threading.Condition(threading.Lock())
        self._closed = False
        self._on_close = on_close

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def refused_total(self) -> int:
        return sum(self.refused.values())

    def push(self, sample: Sample) -> None:
        """Enqueue a sample (ignored once closed; refused beyond the budget)."""
        size = sample_bytes(sample)
        with self._cond:
            if self._closed:
                return
            if self.budget is not None and self.held_bytes + size > self.budget:
                n = self.refused[sample.key] = self.refused.get(sample.key, 0) + 1
                held = self.held_bytes
            else:
                n = 0
                if self.capacity is not None and len(self._items) >= self.capacity:
                    self.held_bytes -= sample_bytes(self._items.popleft())
                    self.overflowed += 1
                self._items.append(sample)
                self.held_bytes += size
                self.peak_bytes = max(self.peak_bytes, self.held_bytes)
                self.received += 1
                self._cond.notify()
        if n and (n <= LOG_FIRST or n % 1000 == 0):  # outside the lock: never holds a pusher
            log.warning("refused (%s, #%d): %s: %d bytes, %d of the %d-byte budget of %s held",
                        OVER_BUDGET, n, sample.key, size, held, self.budget,
                        self.key_expr)  # fmt: skip

    def _pop(self) -> Sample:
        s = self._items.popleft()
        self.held_bytes -= sample_bytes(s)
        return s

    def recv(self, timeout: float | None = None) -> Sample | None:
        with self._cond:
            self._cond.wait_for(lambda: self._items or self._closed, timeout)
            return self._pop() if self._items else None

    def try_recv(self) -> Sample | None:
        with self._cond:
            return self._pop() if self._items else None

    def drain(self) -> list[Sample]:
        with self._cond:
            out = list(self._items)
            self._items.clear()
            self.held_bytes = 0
            return out

    def __len__(self) -> int:
        with self._cond:
            return len(self._items)

    def close(self) -> None:
        """Stop receiving; samples already queued can still be pulled. Idempotent."""
        with self._cond:
            if self._closed:
                return
            self._closed = True
            self._cond.notify_all()
        if self._on_close is not None:
            self._on_close(self)


# ---------------------------------------------------------------------------------------------
# In-memory implementation


class InMemoryHub:
    """The shared 'network' of several :class:`InMemoryBus` instances in one process."""

    def __init__(self) -> None:
        self._lock = threading.RLock()
        self._subs: list[QueueSubscription] = []
        self._live_subs: list[QueueSubscription] = []
        self._tokens: dict[str, int] = {}  # key -> number of live tokens on it
        self._route_cache: dict[str, list[QueueSubscription]] = {}
        self._queryables: list[InMemoryQueryable] = []

    def bus(self, name: str = "") -> InMemoryBus:
        """A new bus on this hub; name is for diagnostics (e.g. "agent/3")."""
        return InMemoryBus(self, name)

    # --- data
    def _add_sub(self, sub: QueueSubscription) -> None:
        with self._lock:
            self._subs.append(sub)
            self._route_cache.clear()

    def _remove_sub(self, sub: QueueSubscription) -> None:
        with self._lock:
            if sub in self._subs:
                self._subs.remove(sub)
                self._route_cache.clear()

    def _routes(self, key: str) -> list[QueueSubscription]:
        route = self._route_cache.get(key)
        if route is None:
            route = [s for s in self._subs if includes(s.key_expr, key)]
            self._route_cache[key] = route
        return route

    def deliver(self, key: str, payload: bytes) -> None:
        """Push one sample to every matching subscription, in subscription order."""
        with self._lock:
            routes = self._routes(key)
            if routes:
                sample = Sample(key, payload, PUT, time.time())
                for sub in routes:
                    sub.push(sample)

    def has_subscribers(self, key: str) -> bool:
        with self._lock:
            return bool(self._routes(key))

    # --- liveliness
    def _add_token(self, key: str) -> None:
        with self._lock:
            self._tokens[key] = self._tokens.get(key, 0) + 1
            if self._tokens[key] == 1:
                self._live_event(key, PUT)

    def _remove_token(self, key: str) -> None:
        """Called once per token added (InMemoryToken.undeclare)."""
        with self._lock:
            self._tokens[key] -= 1
            if self._tokens[key] == 0:
                del self._tokens[key]
                self._live_event(key, DELETE)

    def _live_event(self, key: str, kind: str) -> None:
        sample = Sample(key, b"", kind)
        for sub in self._live_subs:
            if includes(sub.key_expr, key):
                sub.push(sample)

    def _add_live_sub(self, sub: QueueSubscription, history: bool) -> None:
        with self._lock:
            if history:
                for key in sorted(self._tokens):
                    if includes(sub.key_expr, key):
                        sub.push(Sample(key, b"", PUT))
            self._live_subs.append(sub)

    def _remove_live_sub(self, sub: QueueSubscription) -> None:
        with self._lock:
            if sub in self._live_subs:
                self._live_subs.remove(sub)

    def alive(self, key_expr: str) -> set[str]:
        with self._lock:
            return {k for k in self._tokens if includes(key_expr, k)}

    # --- queries
    def _add_queryable(self, q: InMemoryQueryable) -> None:
        with self._lock:
            self._queryables.append(q)

    def _remove_queryable(self, q: InMemoryQueryable) -> None:
        with self._lock:
            if q in self._queryables:
                self._queryables.remove(q)

    def query(self, key_expr: str) -> list[Sample]:
        """Every reply of every live queryable to a query on key_expr (the handlers run in the
        caller's thread, outside the hub's lock). Replies that do not match both the query and
        the queryable's key expression are dropped, as Zenoh refuses them."""
        with self._lock:
            live = [q for q in self._queryables if q.live]
        out: list[Sample] = []
        for q in live:
            for key, payload in q.handler(key_expr):
                try:
                    check_key(key)
                except ValueError:
                    continue
                if includes(key_expr, key) and includes(q.key_expr, key):
                    out.append(Sample(key, bytes(payload)))
        return out


class InMemoryQueryable:
    """Queryable of an :class:`InMemoryBus`; dead once undeclared or its bus is closed."""

    def __init__(self, bus: InMemoryBus, key_expr: str, handler: QueryHandler) -> None:
        self.key_expr = key_expr
        self.handler = handler
        self._bus = bus
        self._declared = True
        bus.hub._add_queryable(self)

    @property
    def live(self) -> bool:
        return self._declared and not self._bus.closed

    def undeclare(self) -> None:
        """Stop answering. Idempotent."""
        self._declared = False
        self._bus.hub._remove_queryable(self)


class InMemoryPublisher:
    """Publisher of an :class:`InMemoryBus`."""

    def __init__(self, bus: InMemoryBus, key: str) -> None:
        self.key = key
        self._bus = bus

    def put(self, payload: bytes) -> None:
        self._bus._check_open()
        self._bus.hub.deliver(self.key, bytes(payload))

    def has_subscribers(self) -> bool:
        return self._bus.hub.has_subscribers(self.key)


class InMemoryToken:
    """Liveliness token of an :class:`InMemoryBus`."""

    def __init__(self, bus: InMemoryBus, key: str) -> None:
        self.key = key
        self._bus = bus
        self._alive = True
        bus.hub._add_token(key)

    def undeclare(self) -> None:
        """Withdraw the token. Idempotent."""
        with self._bus.hub._lock:
            if self._alive:
                self._alive = False
                self._bus.hub._remove_token(self.key)


class InMemoryBus:
    """A :class:`Bus` on an :class:`InMemoryHub`. ``close()`` withdraws its tokens and closes
    its subscriptions, like a process leaving the network."""

    def __init__(self, hub: InMemoryHub, name: str = "") -> None:
        self.hub = hub
        self.name = name
        self.declared_publications: list[str] = []
        self.declared_subscriptions: list[str] = []
        self.declared_tokens: list[str] = []
        self._subs: list[QueueSubscription] = []
        self._tokens: list[InMemoryToken] = []
        self._closed = False
        self._lock = threading.Lock()

    def _check_open(self) -> None:
        if self._closed:
            raise BusError(f"bus {self.name!r} is closed")

    def publisher(self, key: str) -> InMemoryPublisher:
        check_key(key)
        with self._lock:
            self._check_open()
            self.declared_publications.append(key)
            return InMemoryPublisher(self, key)

    def subscribe(
        self,
        key_expr: str,
        *,
        capacity: int | None = None,
        budget: int | None = None,
        fifo: bool = False,
    ) -> QueueSubscription:
        """A queue on this hub (``fifo`` changes nothing here: a put is pushed as it is made)."""
        check_key_expr(key_expr)
        check_bounds(capacity, budget, fifo)
        with self._lock:
            self._check_open()
            sub = QueueSubscription(
                key_expr, capacity=capacity, budget=budget, on_close=self.hub._remove_sub
            )
            self.declared_subscriptions.append(key_expr)
            self._subs.append(sub)
            self.hub._add_sub(sub)
            return sub

    def subscribe_alive(self, key_expr: str, *, history: bool = True) -> QueueSubscription:
        check_key_expr(key_expr)
        with self._lock:
            self._check_open()
            sub = QueueSubscription(key_expr, on_close=self.hub._remove_live_sub)
            self._subs.append(sub)
            self.hub._add_live_sub(sub, history)
            return sub

    def liveliness_token(self, key: str) -> InMemoryToken:
        check_key(key)
        with self._lock:
            self._check_open()
            token = InMemoryToken(self, key)
            self.declared_tokens.append(key)
            self._tokens.append(token)
            return token

    def alive(self, key_expr: str) -> set[str]:
        check_key_expr(key_expr)
        self._check_open()
        return self.hub.alive(key_expr)

    def get(self, key_expr: str, timeout: float = 1.0) -> list[Sample]:
        """The replies of every queryable on the hub to key_expr (answered synchronously, so
        timeout is not needed here)."""
        check_key_expr(key_expr)
        self._check_open()
        return self.hub.query(key_expr)

    def queryable(self, key_expr: str, handler: QueryHandler) -> InMemoryQueryable:
        check_key_expr(key_expr)
        with self._lock:
            self._check_open()
            return InMemoryQueryable(self, key_expr, handler)

    def close(self) -> None:
        """Withdraw this bus's tokens, close its subscriptions. Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            tokens, subs = self._tokens, self._subs
            self._tokens, self._subs = [], []
        for token in tokens:
            token.undeclare()
        for sub in subs:
            sub.close()

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ---------------------------------------------------------------------------------------------
# A last-value cache


# Payloads per key a run's last-value cache keeps (this one, and tools/recorder.LastValues): a
# restarted agent rejoins from its own and its predecessor's recent messages, which run up to
# the leader's lookahead (50 ticks) ahead of the world (agent/main.py, "Rejoin").
REJOIN_HISTORY = 128
# [bytes] what a last-value cache keeps of one key at most: REJOIN_HISTORY payloads of 16 KiB (a
# batch of 64 VnfMsgs, the largest frame a legitimate run puts, is about 14 KiB); beyond it the
# oldest payloads go first. The keys themselves are the run's concrete keys that someone may put
# (common/access.py), so a cache's memory is bounded by both.
CACHE_KEY_BYTES = REJOIN_HISTORY * (16 << 10)


class LastPayloads:
    """The latest payloads of every key, per key at most ``depth`` of them and
    CACHE_KEY_BYTES (the oldest go first); not thread-safe (its owner locks)."""

    def __init__(self, depth: int = REJOIN_HISTORY, key_bytes: int = CACHE_KEY_BYTES) -> None:
        self.depth = depth
        self.key_bytes = key_bytes
        self.held: dict[str, deque[bytes]] = {}
        self._bytes: dict[str, int] = {}
        self.evicted = 0  # payloads dropped for the byte bound (not the depth)

    def add(self, key: str, payload: bytes) -> None:
        held = self.held.get(key)
        if held is None:
            held = self.held[key] = deque()
            self._bytes[key] = 0
        held.append(payload)
        size = self._bytes[key] + len(payload)
        if len(held) > self.depth:
            size -= len(held.popleft())
        while size > self.key_bytes and len(held) > 1:
            size -= len(held.popleft())
            self.evicted += 1
        self._bytes[key] = size

    def total_bytes(self) -> int:
        return sum(self._bytes.values())


class LastValueCache:
    """Holds the latest ``depth`` payloads of every key under ``key_expr`` (at most
    CACHE_KEY_BYTES of each: :class:`LastPayloads`) and answers :meth:`Bus.get`.

    It subscribes to key_expr and declares a queryable on it; a daemon thread moves received
    samples into a dict (key -> its latest payloads, oldest first). A query on a key expression
    is answered with the cached payloads of every key it matches, oldest first. Use as a
    context manager or call :meth:`close`; closing the bus also stops it. Any bus works (in
    memory or Zenoh).

    Keys listed in ``exclude`` (key expressions) are not cached (e.g. high-rate keys nobody
    needs to recover).
    """

    def __init__(
        self, bus: Bus, key_expr: str, *, exclude: Iterable[str] = (), depth: int = REJOIN_HISTORY
    ) -> None:
        check_key_expr(key_expr)
        if isinstance(depth, bool) or not isinstance(depth, int) or depth < 1:
            raise ValueError(f"depth must be an int >= 1, got {depth!r}")
        self.key_expr = key_expr
        self.exclude = tuple(check_key_expr(e) for e in exclude)
        self.depth = depth
        self._latest = LastPayloads(depth)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._sub = bus.subscribe(key_expr)
        self._queryable = bus.queryable(key_expr, self._answer)
        self._thread = threading.Thread(target=self._pump, name="last-value-cache", daemon=True)
        self._thread.start()

    def _pump(self) -> None:
        while not self._stop.is_set():
            sample = self._sub.recv(timeout=0.1)
            if sample is None:
                if getattr(self._sub, "closed", False):
                    return
                continue
            self._store(sample)
            for more in self._sub.drain():
                self._store(more)

    def _store(self, sample: Sample) -> None:
        if sample.kind != PUT or any(includes(e, sample.key) for e in self.exclude):
            return
        with self._lock:
            self._latest.add(sample.key, sample.payload)

    def _answer(self, query_key_expr: str) -> list[tuple[str, bytes]]:
        # Only the pump thread pops samples (two poppers could store an older payload last), so
        # a sample put a moment ago may not be cached yet.
        with self._lock:
            return [
                (k, v)
                for k, held in self._latest.held.items()
                if includes(query_key_expr, k)
                for v in held
            ]

    def latest(self, key: str) -> bytes | None:
        """The latest payload cached for a concrete key, or None."""
        with self._lock:
            held = self._latest.held.get(key)
            return held[-1] if held else None

    def __len__(self) -> int:
        with self._lock:
            return len(self._latest.held)

    def close(self) -> None:
        """Stop caching and answering. Idempotent."""
        self._stop.set()
        try:
            self._queryable.undeclare()
        finally:
            self._sub.close()
        if threading.current_thread() is not self._thread:
            self._thread.join(1.0)

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
