"""The Zenoh implementation of :class:`platoon.common.bus.Bus` (with common/router.py, the only
modules that import zenoh).

A :class:`ZenohBus` is a Zenoh 1.x session, by default in client mode connected to one router
endpoint such as ``tcp/127.0.0.1:7447``: clients of one router keep one socket each, where peers
would gossip into a full mesh. Multicast scouting is off; endpoints are loopback unless a
deployment across hosts says otherwise (docs/DISTRIBUTED.md, "Security").

* Publishers are declared reliable with ``CongestionControl.BLOCK``: the default DROP silently
  loses messages under load.
* A data subscription is a :class:`platoon.common.bus.QueueSubscription` fed by a callback
  that never waits: drop-oldest with a ``capacity``, or refused beyond a byte ``budget``
  (``common.bus.SUBSCRIPTION_BUDGET`` unless another is given), counted and logged, never
  silent. A reader that falls behind (an observer, the recorder, the monitor, the supervisor)
  costs only its own memory, within the budget.
* A role's own links (``fifo=True``: the agents', the world's commands, the station's) are
  read by the role's own thread straight from a Zenoh FIFO channel (:class:`ZenohSubscription`):
  no Python callback, whose thread of its own and hand-over cost 25-35 us of CPU a sample. The
  channel holds at most ``FIFO_CAPACITY`` samples (allocated as it fills) of at most
  ``RX_MAX_MESSAGE`` bytes, ``common.bus.SUBSCRIPTION_BUDGET`` in all, and never drops: a full
  one makes the session's receiving thread wait, and every other subscription of the session
  with it, and the router holds back the senders. So such a role never waits on one
  subscription without bound: every wait ends within ``common.roles.POLL_S``, and the role
  then takes what its other subscriptions hold (``AgentLoop.idle``, the world's wait for
  commands, the station between ticks). A channel full for longer than the link lease closes
  the session's link (no keep-alive is read meanwhile), and what was in flight on it is lost.
  A legitimate run never fills one (a predecessor runs at most 65 ticks ahead, the world's
  commands are one a UAV a tick); a flood by a key's owner, the only one who may put it
  (``common/access.py``), is slowed to the pace the receiver refuses it at. A ``recv`` whose
  timeout expires is woken by a doorbell that one alarm thread a bus rings (:class:`_Alarms`):
  a session-local put (``Locality.SESSION_LOCAL``: it never leaves the process, and no full
  channel holds it) on a key of the subscription, marked by the bus's random attachment token
  and never handed to the role.
* Liveliness changes take the byte budget too.
* Receive limits: every session and router drops a message above ``RX_MAX_MESSAGE`` (Zenoh's
  ``transport/link/rx/max_message_size``), and shared memory is off (it would carry a large
  payload past that limit into the receiver's mappings).
* A received sample carries its Zenoh timestamp as ``Sample.timestamp`` (seconds since the
  epoch): a Zenoh router stamps every sample it routes (``timestamping`` is on for routers by
  default), so every sample of a run has a time on the router's one clock.
* Liveliness: :meth:`ZenohBus.liveliness_token` declares a token; :meth:`ZenohBus.alive` asks
  the network (a liveliness ``get``, bounded by ``alive_timeout``); :meth:`subscribe_alive`
  streams PUT / DELETE changes, de-duplicated (Zenoh 1.10 repeats a token's PUT to a
  history=True liveliness subscriber when its session runs liveliness gets). The bus holds
  every token it declared: Zenoh undeclares a token whose Python object is dropped.
* Queries: :meth:`ZenohBus.queryable` declares a Zenoh queryable whose callback replies with a
  :data:`platoon.common.bus.QueryHandler`'s (key, payload) pairs (a reply that does not intersect
  the query is dropped: Zenoh would refuse it); :meth:`ZenohBus.get` collects every reply of a
  one-shot ``get`` (consolidation off: Zenoh's default keeps only the newest reply per key),
  bounded by its timeout.
* The link lease (``transport/link/tx/lease``, default here 1000 ms instead of Zenoh's 10 s)
  bounds how long a frozen peer or a partition goes unnoticed; a killed process is noticed at
  once (its socket closes).
* The session is always closed: ``close()`` is idempotent, the bus is a context manager, and a
  finaliser closes a forgotten bus when it is collected or at interpreter exit, before Python
  joins its threads (an unclosed session with a callback subscriber hangs the process at exit).
* :func:`lower_tx_priority` runs the process's Zenoh tx threads at niceness ``TX_NICE``: a
  ``put`` wakes the tx thread, which otherwise preempts the thread that put at once (two
  context switches a message, and the putter's caches evicted); at lower priority it ships what
  was put when that thread blocks, in fewer batches, and later. That trades latency for
  throughput, so only the world and the agents in stale patterns do it, and only at pace max
  (``run_role(lower_tx=...)``): an agent in ``chain`` would make its command wait behind the VNF
  ticks it runs ahead, and a paced run would have more late commands (docs/PERFORMANCE.md).
* Zenoh's runtime keeps its default threads (``ZENOH_RUNTIME`` unset; docs/PERFORMANCE.md,
  "Not kept").
"""

from __future__ import annotations

import atexit
import contextlib
import heapq
import itertools
import json
import logging
import os
import secrets
import threading
import time
import weakref
from collections.abc import Callable, Sequence
from typing import Any, Self

import zenoh
from platoon.common.bus import (
    DELETE,
    PUT,
    SUBSCRIPTION_BUDGET,
    BusError,
    QueryHandler,
    QueueSubscription,
    Sample,
    check_bounds,
    check_key,
    check_key_expr,
    incoming,
)
from platoon.common.credentials import Credentials, client_config
from platoon.common.sizes import MAX_PAYLOAD

DEFAULT_LEASE_MS = 1000
# Zenoh's defragmentation limit [bytes] (``transport/link/rx/max_message_size``, default 1 GiB):
# a message larger than this is dropped by the first hop that receives it (the router), never
# reassembled; twice the largest payload the wire accepts (common.sizes.MAX_PAYLOAD), so that
# every frame a receiver could accept passes, key and attachment included.
RX_MAX_MESSAGE = 2 * MAX_PAYLOAD
# samples a data subscription's channel holds before Zenoh waits: 256, so that it buffers at most
# SUBSCRIPTION_BUDGET (32 MiB) of samples of at most RX_MAX_MESSAGE bytes
FIFO_CAPACITY = SUBSCRIPTION_BUDGET // RX_MAX_MESSAGE
TX_NICE = 10  # niceness of a role's Zenoh tx threads (lower_tx_priority)
ALARMS_JOIN_S = 2.0  # how long close() waits for a doorbell ring in progress
BELL_CHUNK = "_wake"  # a doorbell's key: the subscription's key with each wildcard this chunk


def make_config(
    mode: str,
    *,
    connect: Sequence[str] = (),
    listen: Sequence[str] = (),
    lease_ms: int = DEFAULT_LEASE_MS,
    extra: dict[str, Any] | None = None,
) -> zenoh.Config:
    """A Zenoh config: mode, endpoints, multicast scouting off, link lease; ``extra`` maps
    config paths (``"transport/link/tx/keep_alive"``) to JSON-able values."""
    if mode not in ("client", "peer", "router"):
        raise ValueError(f"mode must be client, peer or router, got {mode!r}")
    if lease_ms < 1:
        raise ValueError(f"lease_ms must be >= 1, got {lease_ms}")
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if listen or mode != "client":
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    conf.insert_json5("transport/link/tx/lease", json.dumps(int(lease_ms)))
    conf.insert_json5("transport/link/rx/max_message_size", json.dumps(RX_MAX_MESSAGE))
    # shared memory would carry every payload of 3 KB and more past that limit (on one host),
    # in buffers mapped into the receiver
    conf.insert_json5("transport/shared_memory/enabled", "false")
    for path, value in (extra or {}).items():
        conf.insert_json5(path, json.dumps(value))
    return conf


class ZenohPublisher:
    """A reliable, blocking (CongestionControl.BLOCK) Zenoh publisher on one key."""

    def __init__(self, bus: ZenohBus, key: str, pub: Any) -> None:
        self.key = key
        self._bus = bus
        self._pub = pub

    def put(self, payload: bytes) -> None:
        if self._bus.closed:
            raise BusError(f"bus closed, cannot put on {self.key}")
        try:
            self._pub.put(payload)
        except zenoh.ZError as exc:
            raise BusError(f"put on {self.key} failed: {exc}") from None

    def has_subscribers(self) -> bool:
        """True if Zenoh reports a matching subscriber (for a client: known via the router)."""
        return not self._bus.closed and bool(self._pub.matching_status.matching)

    def wait_matched(self, timeout: float) -> bool:
        """Wait up to timeout seconds for a matching subscriber; True if there is one."""
        deadline = time.monotonic() + timeout
        while not self.has_subscribers():
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.01)
        return True


class ZenohToken:
    """A Zenoh liveliness token."""

    def __init__(self, bus: ZenohBus, key: str, token: Any) -> None:
        self.key = key
        self._bus = bus
        self._handle = [token]

    def undeclare(self) -> None:
        """Withdraw the token. Idempotent; a no-op once the bus is closed."""
        self._bus._forget(self)
        self._bus._undeclare(self._handle)


class ZenohQueryable:
    """A Zenoh queryable answering with a QueryHandler."""

    def __init__(self, bus: ZenohBus, key_expr: str, handle: Any) -> None:
        self.key_expr = key_expr
        self._bus = bus
        self._handle = [handle]

    def undeclare(self) -> None:
        """Stop answering. Idempotent; a no-op once the bus is closed."""
        self._bus._undeclare(self._handle)


def _query_callback(handler: QueryHandler):
    def on_query(query: Any) -> None:
        query_ke = query.key_expr
        try:
            replies = list(handler(str(query_ke)))
        except Exception:  # a handler bug must not kill Zenoh's callback thread
            logging.getLogger("platoon.zenoh_bus").exception("queryable handler failed")
            return
        for key, payload in replies:
            with contextlib.suppress(zenoh.ZError, ValueError, TypeError):
                if query_ke.intersects(zenoh.KeyExpr(key)):
                    query.reply(key, bytes(payload))

    return on_query


def _data_callback(sub: QueueSubscription, bell: bytes):
    push = sub.push

    def on_sample(s: Any) -> None:
        att = s.attachment
        if att is not None and att.to_bytes() == bell:
            return  # a doorbell of this session's FIFO subscriptions
        push(Sample(str(s.key_expr), s.payload.to_bytes(), PUT, _seconds(s.timestamp)))

    return on_sample


def _seconds(ts: Any) -> float | None:
    """A Zenoh timestamp as seconds since the epoch (None: no timestamp)."""
    return None if ts is None else ts.get_time_as_ntp64().as_secs_f64()


def bell_key(key_expr: str) -> str:
    """A concrete key that ``key_expr`` matches: each ``*`` / ``**`` chunk made BELL_CHUNK."""
    return "/".join(BELL_CHUNK if c in ("*", "**") else c for c in key_expr.split("/"))


class _Alarms:
    """One daemon thread that rings doorbells at deadlines: ``arm(deadline, key)`` (a
    time.monotonic() instant) returns an entry; ``cancel(entry)`` before it is due and it never
    rings. The thread is woken only when an arm is earlier than what it sleeps towards, so the
    steady case (every wait's data arrives, each wait armed later than the last) costs a heap
    push and wakes it once per expiry period, not once per wait."""

    def __init__(self, ring: Callable[[str], None]) -> None:
        self._ring = ring
        self._heap: list[list[Any]] = []  # [deadline, seq, key, live]
        self._seq = itertools.count()
        self._cond = threading.Condition(threading.Lock())
        self._target = float("inf")  # the deadline the thread sleeps towards
        self._thread: threading.Thread | None = None
        self._closed = False

    def arm(self, deadline: float, key: str) -> list[Any]:
        entry = [deadline, next(self._seq), key, True]
        with self._cond:
            if self._closed:
                return entry
            heapq.heappush(self._heap, entry)
            if self._thread is None:
                self._thread = threading.Thread(
                    target=self._run, name="zenoh-bus-alarms", daemon=True
                )
                self._thread.start()
            elif deadline < self._target:
                self._cond.notify()
        return entry

    @staticmethod
    def cancel(entry: list[Any]) -> None:
        entry[3] = False

    def _run(self) -> None:
        heap, cond = self._heap, self._cond
        with cond:
            while not self._closed:
                while heap and not heap[0][3]:  # cancelled: drop without waiting for it
                    heapq.heappop(heap)
                if not heap:
                    self._target = float("inf")
                    cond.wait()
                    continue
                now = time.monotonic()
                if heap[0][0] > now:
                    self._target = heap[0][0]
                    cond.wait(self._target - now)
                    continue
                entry = heapq.heappop(heap)
                cond.release()
                try:  # an exception: a closing session, whose close wakes every waiter
                    with contextlib.suppress(Exception):
                        self._ring(entry[2])
                finally:
                    cond.acquire()

    def close(self) -> None:
        """Stop ringing, and wait (bounded) for a ring in progress: the session must outlive
        it. A daemon thread still inside a Zenoh call when Python finalises is torn down with
        a forced unwind that pyo3 catches, and the process aborts ("FATAL: exception not
        rethrown", SIGABRT at exit)."""
        with self._cond:
            self._closed = True
            self._heap.clear()
            self._cond.notify()
            thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(ALARMS_JOIN_S)
            if thread.is_alive():
                logging.getLogger("platoon.zenoh_bus").warning(
                    "doorbell thread still ringing %.1f s after close", ALARMS_JOIN_S
                )


class ZenohSubscription:
    """A data subscription read from its Zenoh FIFO channel by the caller's thread (module
    docstring). Implements :class:`common.bus.Subscription`; ``received`` counts the samples
    handed out, ``overflowed`` stays 0 (a full channel blocks the sender, it never drops)."""

    def __init__(
        self, key_expr: str, sub: Any, bell: bytes, alarms: _Alarms, on_close: Callable[[], None]
    ) -> None:
        self.key_expr = key_expr
        self.received = 0
        self.overflowed = 0
        self.duplicates = 0
        self._sub = sub
        self._handler = sub.handler
        self._bell = bell
        self._bell_key = bell_key(key_expr)
        self._alarms = alarms
        self._on_close = on_close
        self._closed = False

    @property
    def closed(self) -> bool:
        return self._closed

    def _sample(self, s: Any) -> Sample | None:
        """The Sample of a received zenoh sample, None for a doorbell."""
        att = s.attachment
        if att is not None and att.to_bytes() == self._bell:
            return None
        self.received += 1
        return Sample(str(s.key_expr), s.payload.to_bytes(), PUT, _seconds(s.timestamp))

    def try_recv(self) -> Sample | None:
        try_recv = self._handler.try_recv
        with contextlib.suppress(zenoh.ZError):  # undeclared (closed) and empty
            while (s := try_recv()) is not None:
                sample = self._sample(s)
                if sample is not None:
                    return sample
        return None

    def recv(self, timeout: float | None = None) -> Sample | None:
        sample = self.try_recv()
        if sample is not None or self._closed:
            return sample
        if timeout is not None:
            if timeout <= 0.0:
                return None
            deadline = time.monotonic() + timeout
            alarm = self._alarms.arm(deadline, self._bell_key)
        try:
            while True:
                try:
                    s = self._handler.recv()  # releases the GIL while it waits
                except zenoh.ZError:  # undeclared (closed) and empty
                    return None
                sample = self._sample(s)
                if sample is not None:
                    return sample
                # a doorbell: this wait's, an earlier wait's, or a sibling subscription's
                if self._closed or (timeout is not None and time.monotonic() >= deadline):
                    return None
        finally:
            if timeout is not None:
                self._alarms.cancel(alarm)

    def drain(self) -> list[Sample]:
        """What is queued, oldest first, at most ``common.bus.TAKE_LIMIT`` samples (the rest
        stays for the next call): a drain racing a flood would otherwise not return while it
        lasts, and the caller would neither check its stop nor bound what it copies."""
        return list(incoming(self, 0.0))

    def close(self) -> None:
        """Stop receiving; samples already queued can still be pulled. Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._on_close()


def _live_callback(sub: QueueSubscription):
    """Pushes liveliness changes, only on a change: Zenoh can report a token's PUT twice (seen
    with history=True: the history reply and the live declaration both arrive)."""
    push = sub.push
    delete = zenoh.SampleKind.DELETE
    last: dict[str, str] = {}
    lock = threading.Lock()

    def on_sample(s: Any) -> None:
        key = str(s.key_expr)
        kind = DELETE if s.kind == delete else PUT
        with lock:
            if last.get(key) == kind:
                sub.duplicates += 1
                return
            last[key] = kind
            push(Sample(key, b"", kind))

    return on_sample


def _open(
    conf: zenoh.Config,
    endpoints: Sequence[str],
    open_timeout: float,
    stop: threading.Event | None = None,
) -> zenoh.Session:
    """zenoh.open, retried every 50 ms for up to open_timeout s (a client cannot open before its
    router listens), and no longer once ``stop`` is set (a role told to stop while its router is
    gone, with the supervisor that started both, must not keep trying)."""
    deadline = time.monotonic() + open_timeout
    if stop is None:
        stop = threading.Event()  # never set: retried until the deadline
    while True:
        try:
            return zenoh.open(conf)
        except zenoh.ZError as exc:
            if stop.is_set():
                raise BusError(f"stopped while opening a Zenoh session: {exc}") from None
            if time.monotonic() >= deadline:
                raise BusError(f"cannot open a Zenoh session to {list(endpoints)}: {exc}") from None
        stop.wait(0.05)


class ZenohBus:
    """A :class:`platoon.common.bus.Bus` over a Zenoh session.

    ``connect``: a router endpoint (or several) such as ``tcp/127.0.0.1:7447``. ``mode``:
    "client" (default) or "peer". ``lease_ms``: link lease. ``open_timeout``: how long to keep
    retrying while the router is not up yet (``stop``: until it is set, if sooner).
    ``alive_timeout``: bound of :meth:`alive`. ``credentials``: the user, password and
    optionally the TLS identity the router authenticates (common/credentials.py); a router
    with authentication refuses a session without them (the open fails as with no router).
    """

    def __init__(
        self,
        connect: str | Sequence[str],
        mode: str = "client",
        *,
        listen: Sequence[str] = (),
        lease_ms: int = DEFAULT_LEASE_MS,
        open_timeout: float = 5.0,
        alive_timeout: float = 1.0,
        extra_config: dict[str, Any] | None = None,
        stop: threading.Event | None = None,
        credentials: Credentials | None = None,
    ) -> None:
        endpoints = [connect] if isinstance(connect, str) else list(connect)
        if mode not in ("client", "peer"):
            raise ValueError(f"ZenohBus mode must be client or peer, got {mode!r}")
        if mode == "client" and not endpoints:
            raise ValueError("a client needs at least one router endpoint to connect to")
        self.alive_timeout = alive_timeout
        self.declared_publications: list[str] = []
        self.declared_subscriptions: list[str] = []
        self.declared_tokens: list[str] = []
        self._lock = threading.Lock()
        self._closed = False
        self._subs: list[ZenohSubscription | QueueSubscription] = []
        # Zenoh undeclares a token when its Python object is dropped: the bus holds every token
        # until it is undeclared or the bus closes (as InMemoryBus does).
        self._tokens: list[ZenohToken] = []
        self._queryables: list[ZenohQueryable] = []
        extra = dict(extra_config or {})
        if credentials is not None:
            extra |= client_config(credentials)
        conf = make_config(mode, connect=endpoints, listen=listen, lease_ms=lease_ms, extra=extra)
        self._session = _open(conf, endpoints, open_timeout, stop)
        self._liveliness = self._session.liveliness()
        self._bell = secrets.token_bytes(16)  # marks this session's doorbells
        self._alarms = _Alarms(_ringer(self._session, self._bell))
        # Safety net for a forgotten close(): the session is closed when the bus is garbage
        # collected, and at interpreter exit *before* threading waits for its threads (a
        # callback subscriber leaves a zenoh-created Python thread that threading._shutdown
        # would join forever, before plain atexit handlers ever run).
        self._finalizer = weakref.finalize(self, _close_session, self._session, self._alarms)
        at_thread_exit(self._finalizer)

    @property
    def closed(self) -> bool:
        return self._closed

    def _check_open(self) -> None:
        if self._closed:
            raise BusError("bus is closed")

    def publisher(self, key: str) -> ZenohPublisher:
        check_key(key)
        with self._lock:
            self._check_open()
            pub = self._session.declare_publisher(
                key,
                congestion_control=zenoh.CongestionControl.BLOCK,
                reliability=zenoh.Reliability.RELIABLE,
            )
            self.declared_publications.append(key)
            return ZenohPublisher(self, key, pub)

    def subscribe(
        self,
        key_expr: str,
        *,
        capacity: int | None = None,
        budget: int | None = None,
        fifo: bool = False,
    ) -> ZenohSubscription | QueueSubscription:
        """A subscription on key_expr (module docstring): with ``fifo`` read from a Zenoh FIFO
        channel of FIFO_CAPACITY samples, else a common.bus.QueueSubscription fed by a callback
        that never waits, bounded by the ``capacity`` or ``budget`` given, by default the budget
        common.bus.SUBSCRIPTION_BUDGET."""
        check_key_expr(key_expr)
        check_bounds(capacity, budget, fifo)
        with self._lock:
            self._check_open()
            handle: list[Any] = []
            if fifo:
                handle.append(
                    self._session.declare_subscriber(
                        key_expr, zenoh.handlers.FifoChannel(FIFO_CAPACITY)
                    )
                )
                sub: ZenohSubscription | QueueSubscription = ZenohSubscription(
                    key_expr, handle[0], self._bell, self._alarms, lambda: self._undeclare(handle)
                )
            else:
                sub = QueueSubscription(
                    key_expr,
                    capacity=capacity,
                    budget=SUBSCRIPTION_BUDGET if capacity is None and budget is None else budget,
                    on_close=lambda _s: self._undeclare(handle),
                )
                handle.append(
                    self._session.declare_subscriber(key_expr, _data_callback(sub, self._bell))
                )
            self.declared_subscriptions.append(key_expr)
            self._subs.append(sub)
            return sub

    def subscribe_alive(self, key_expr: str, *, history: bool = True) -> QueueSubscription:
        check_key_expr(key_expr)
        with self._lock:
            self._check_open()
            handle: list[Any] = []
            sub = QueueSubscription(
                key_expr, budget=SUBSCRIPTION_BUDGET, on_close=lambda _s: self._undeclare(handle)
            )
            handle.append(
                self._liveliness.declare_subscriber(key_expr, _live_callback(sub), history=history)
            )
            self._subs.append(sub)
            return sub

    def _undeclare(self, handle: list[Any]) -> None:
        """Undeclare what ``handle`` holds, if anything, unless the bus is closed."""
        if handle and not self._closed:
            with contextlib.suppress(zenoh.ZError):
                handle.pop().undeclare()

    def liveliness_token(self, key: str) -> ZenohToken:
        check_key(key)
        with self._lock:
            self._check_open()
            token = ZenohToken(self, key, self._liveliness.declare_token(key))
            self.declared_tokens.append(key)
            self._tokens.append(token)
            return token

    def _forget(self, token: ZenohToken) -> None:
        with self._lock:
            if token in self._tokens:
                self._tokens.remove(token)

    def alive(self, key_expr: str, timeout: float | None = None) -> set[str]:
        """Keys of the live tokens matching key_expr, asked of the network (bounded wait)."""
        check_key_expr(key_expr)
        self._check_open()
        replies = self._liveliness.get(
            key_expr, timeout=self.alive_timeout if timeout is None else timeout
        )
        return {str(reply.ok.key_expr) for reply in replies if reply.ok is not None}

    def queryable(self, key_expr: str, handler: QueryHandler) -> ZenohQueryable:
        """Answer queries intersecting key_expr with handler(query_key_expr)."""
        check_key_expr(key_expr)
        with self._lock:
            self._check_open()
            handle = self._session.declare_queryable(key_expr, _query_callback(handler))
            q = ZenohQueryable(self, key_expr, handle)
            self._queryables.append(q)  # a dropped handle would undeclare it
            return q

    def get(self, key_expr: str, timeout: float = 1.0) -> list[Sample]:
        """A one-shot Zenoh get: every ok reply (key, payload), in the order they came, waiting at
        most timeout s. Without consolidation: Zenoh's default (AUTO, that is LATEST here) keeps
        only the newest reply per key, and a last-value cache answers with several of a key."""
        check_key_expr(key_expr)
        self._check_open()
        try:
            replies = self._session.get(
                key_expr, timeout=timeout, consolidation=zenoh.ConsolidationMode.NONE
            )
            return [
                Sample(str(reply.ok.key_expr), reply.ok.payload.to_bytes())
                for reply in replies
                if reply.ok is not None
            ]
        except zenoh.ZError as exc:
            raise BusError(f"get on {key_expr} failed: {exc}") from None

    def close(self) -> None:
        """Close the session (withdraws tokens, undeclares everything). Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            subs, self._subs = self._subs, []
            self._tokens = []
        for sub in subs:
            sub.close()
        self._finalizer()  # closes the alarms, then the session, once (a FIFO recv returns None)

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def lower_tx_priority(nice: int = TX_NICE, wait_s: float = 1.0) -> int:
    """Set the niceness of this process's Zenoh tx threads (named ``tx-<n>``) to ``nice``
    (module docstring); the other threads keep theirs. Zenoh may start its tx thread just after
    a session has opened: this waits up to ``wait_s`` for one. Returns how many were changed: 0
    where there is no /proc (not Linux) or none started within ``wait_s``. Raising niceness
    needs no privilege; a thread that is gone or refuses is skipped."""
    if isinstance(nice, bool) or not isinstance(nice, int) or not 0 <= nice <= 19:
        raise ValueError(f"nice must be an int in 0..19, got {nice!r}")
    deadline = time.monotonic() + wait_s
    while True:
        changed = _renice_tx_threads(nice)
        if changed or time.monotonic() >= deadline:
            return changed
        time.sleep(0.005)


def _renice_tx_threads(nice: int) -> int:
    try:
        tids = os.listdir("/proc/self/task")
    except OSError:
        return 0
    changed = 0
    for tid in tids:
        with contextlib.suppress(OSError, ValueError):
            with open(f"/proc/self/task/{tid}/comm", encoding="utf-8") as f:
                name = f.read().strip()
            if name.startswith("tx-"):
                os.setpriority(os.PRIO_PROCESS, int(tid), nice)
                changed += 1
    return changed


def at_thread_exit(fn: Callable[[], Any]) -> None:
    """Call fn at interpreter exit before non-daemon threads are joined (what
    concurrent.futures does); falls back to atexit where that hook does not exist."""
    register = getattr(threading, "_register_atexit", atexit.register)
    with contextlib.suppress(RuntimeError):  # the interpreter is already shutting down
        register(fn)


def _ringer(session: zenoh.Session, bell: bytes) -> Callable[[str], None]:
    """Puts a doorbell on a key: session-local only (never on the network), marked by ``bell``."""
    local = zenoh.Locality.SESSION_LOCAL

    def ring(key: str) -> None:
        session.put(key, b"", attachment=bell, allowed_destination=local)

    return ring


def _close_session(session: zenoh.Session, alarms: _Alarms) -> None:
    alarms.close()  # first: a doorbell ring is a put on the session
    with contextlib.suppress(zenoh.ZError):
        session.close()
