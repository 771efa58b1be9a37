"""The Zenoh implementation of :class:`common.bus.Bus` (with common/router.py, the only modules
that import zenoh).

A :class:`ZenohBus` is a Zenoh 1.x session, by default in client mode connected to one router
endpoint such as ``tcp/127.0.0.1:7447`` (clients through a router keep one socket each:
/work/shared/PLATFORM.md). Multicast scouting is off; only loopback endpoints are expected here.

* Publishers are declared reliable with ``CongestionControl.BLOCK``: the default DROP silently
  loses messages under load.
* Subscribers use a Python callback that pushes into a :class:`common.bus.QueueSubscription`
  (unbounded unless a capacity is given; overflow is counted, never silent).
* Liveliness: :meth:`ZenohBus.liveliness_token` declares a token; :meth:`ZenohBus.alive` asks
  the network (a liveliness ``get``, bounded by ``alive_timeout``); :meth:`subscribe_alive`
  streams PUT / DELETE changes, de-duplicated (Zenoh 1.10 repeats a token's PUT to a
  history=True liveliness subscriber when its session runs liveliness gets). The bus holds
  every token it declared: Zenoh undeclares a token whose Python object is dropped.
* Queries: :meth:`ZenohBus.queryable` declares a Zenoh queryable whose callback replies with a
  :data:`common.bus.QueryHandler`'s (key, payload) pairs (a reply that does not intersect the
  query is dropped: Zenoh would refuse it); :meth:`ZenohBus.get` collects the replies of a
  one-shot ``get``, bounded by its timeout.
* The link lease (``transport/link/tx/lease``, default here 1000 ms instead of Zenoh's 10 s)
  bounds how long a frozen peer or a partition goes unnoticed; a killed process is noticed at
  once (its socket closes).
* The session is always closed: ``close()`` is idempotent, the bus is a context manager, and a
  finaliser closes a forgotten bus when it is collected or at interpreter exit, before Python
  joins its threads (an unclosed session with a callback subscriber hangs the process at exit).
"""

from __future__ import annotations

import atexit
import json
import logging
import threading
import time
import weakref
from collections.abc import Callable, Sequence
from typing import Any, Self

import zenoh

from common.bus import (
    DELETE,
    PUT,
    BusError,
    QueryHandler,
    QueueSubscription,
    Sample,
    check_key,
    check_key_expr,
)

DEFAULT_LEASE_MS = 1000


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
        if self._bus.closed:
            return False
        return bool(self._pub.matching_status.matching)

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
        self._token: Any = token

    def undeclare(self) -> None:
        """Withdraw the token. Idempotent; a no-op once the bus is closed."""
        token, self._token = self._token, None
        if token is None:
            return
        self._bus._forget(self)
        if not self._bus.closed:
            try:
                token.undeclare()
            except zenoh.ZError:
                pass

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.undeclare()


class ZenohQueryable:
    """A Zenoh queryable answering with a QueryHandler."""

    def __init__(self, bus: ZenohBus, key_expr: str, handle: Any) -> None:
        self.key_expr = key_expr
        self._bus = bus
        self._handle: Any = handle

    def undeclare(self) -> None:
        """Stop answering. Idempotent; a no-op once the bus is closed."""
        handle, self._handle = self._handle, None
        if handle is not None and not self._bus.closed:
            try:
                handle.undeclare()
            except zenoh.ZError:
                pass


def _query_callback(handler: QueryHandler):
    def on_query(query: Any) -> None:
        query_ke = query.key_expr
        try:
            replies = list(handler(str(query_ke)))
        except Exception:  # a handler bug must not kill Zenoh's callback thread
            logging.getLogger("platoon.zenoh_bus").exception("queryable handler failed")
            return
        for key, payload in replies:
            try:
                if query_ke.intersects(zenoh.KeyExpr(key)):
                    query.reply(key, bytes(payload))
            except (zenoh.ZError, ValueError, TypeError):
                continue

    return on_query


def _data_callback(sub: QueueSubscription):
    push = sub.push

    def on_sample(s: Any) -> None:
        push(Sample(str(s.key_expr), s.payload.to_bytes()))

    return on_sample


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


def _open(conf: zenoh.Config, endpoints: Sequence[str], open_timeout: float) -> zenoh.Session:
    """zenoh.open, retried every 50 ms for up to open_timeout s (a client cannot open before its
    router listens)."""
    deadline = time.monotonic() + open_timeout
    while True:
        try:
            return zenoh.open(conf)
        except zenoh.ZError as exc:
            if time.monotonic() >= deadline:
                raise BusError(f"cannot open a Zenoh session to {list(endpoints)}: {exc}") from None
        time.sleep(0.05)


class ZenohBus:
    """A :class:`common.bus.Bus` over a Zenoh session.

    ``connect``: a router endpoint (or several) such as ``tcp/127.0.0.1:7447``. ``mode``:
    "client" (default) or "peer". ``lease_ms``: link lease. ``open_timeout``: how long to keep
    retrying while the router is not up yet. ``alive_timeout``: bound of :meth:`alive`.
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
    ) -> None:
        endpoints = [connect] if isinstance(connect, str) else list(connect)
        if mode not in ("client", "peer"):
            raise ValueError(f"ZenohBus mode must be client or peer, got {mode!r}")
        if mode == "client" and not endpoints:
            raise ValueError("a client needs at least one router endpoint to connect to")
        self.endpoints = endpoints
        self.mode = mode
        self.alive_timeout = alive_timeout
        self.declared_publications: list[str] = []
        self.declared_subscriptions: list[str] = []
        self.declared_tokens: list[str] = []
        self._lock = threading.Lock()
        self._closed = False
        self._subs: list[QueueSubscription] = []
        # Zenoh undeclares a token when its Python object is dropped: the bus holds every token
        # until it is undeclared or the bus closes (as InMemoryBus does).
        self._tokens: list[ZenohToken] = []
        self._queryables: list[ZenohQueryable] = []
        conf = make_config(
            mode, connect=endpoints, listen=listen, lease_ms=lease_ms, extra=extra_config
        )
        self._session = _open(conf, endpoints, open_timeout)
        self._liveliness = self._session.liveliness()
        # Safety net for a forgotten close(): the session is closed when the bus is garbage
        # collected, and at interpreter exit *before* threading waits for its threads (a
        # callback subscriber leaves a zenoh-created Python thread that threading._shutdown
        # would join forever, before plain atexit handlers ever run).
        self._finalizer = weakref.finalize(self, _close_session, self._session)
        at_thread_exit(self._finalizer)

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def zid(self) -> str:
        """This session's Zenoh id."""
        return str(self._session.info.zid())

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

    def subscribe(self, key_expr: str, *, capacity: int | None = None) -> QueueSubscription:
        check_key_expr(key_expr)
        with self._lock:
            self._check_open()
            handle: list[Any] = []
            sub = QueueSubscription(
                key_expr, capacity=capacity, on_close=lambda _s: self._undeclare(handle)
            )
            handle.append(self._session.declare_subscriber(key_expr, _data_callback(sub)))
            self.declared_subscriptions.append(key_expr)
            self._subs.append(sub)
            return sub

    def subscribe_alive(self, key_expr: str, *, history: bool = True) -> QueueSubscription:
        check_key_expr(key_expr)
        with self._lock:
            self._check_open()
            handle: list[Any] = []
            sub = QueueSubscription(key_expr, on_close=lambda _s: self._undeclare(handle))
            handle.append(
                self._liveliness.declare_subscriber(key_expr, _live_callback(sub), history=history)
            )
            self._subs.append(sub)
            return sub

    def _undeclare(self, handle: list[Any]) -> None:
        if handle and not self._closed:
            try:
                handle.pop().undeclare()
            except zenoh.ZError:
                pass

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
        out: set[str] = set()
        for reply in replies:
            if reply.ok is not None:
                out.add(str(reply.ok.key_expr))
        return out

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
        """A one-shot Zenoh get: every ok reply (key, payload), waiting at most timeout s."""
        check_key_expr(key_expr)
        self._check_open()
        try:
            replies = self._session.get(key_expr, timeout=timeout)
            out = []
            for reply in replies:
                if reply.ok is not None:
                    out.append(Sample(str(reply.ok.key_expr), reply.ok.payload.to_bytes()))
        except zenoh.ZError as exc:
            raise BusError(f"get on {key_expr} failed: {exc}") from None
        return out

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
        self._finalizer()  # closes the session, once

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def at_thread_exit(fn: Callable[[], Any]) -> None:
    """Call fn at interpreter exit before non-daemon threads are joined (what
    concurrent.futures does); falls back to atexit where that hook does not exist."""
    register = getattr(threading, "_register_atexit", None)
    try:
        if register is not None:
            register(fn)
        else:
            atexit.register(fn)
    except RuntimeError:  # interpreter already shutting down
        pass


def _close_session(session: zenoh.Session) -> None:
    try:
        session.close()
    except zenoh.ZError:
        pass
