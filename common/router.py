"""An embedded Zenoh router: a Python Zenoh session opened with ``mode: "router"``.

A Python router session routes, timestamps and enforces access control as zenohd does (Zenoh
1.10), so a run needs no ``zenohd`` binary; across hosts, compose.yaml runs the official
``eclipse/zenoh`` router instead. Multicast scouting is off and the router listens only on the
endpoints given: loopback (127.0.0.0/8) unless ``start_router(allow_non_loopback=True)``; the
command line is loopback only.

    python -m platoon.common.router --listen tcp/127.0.0.1:7447

runs until SIGINT or SIGTERM and exits with status 0 well within a second. Once listening it
prints one line ``READY <endpoint> ...`` on stdout (flushed), which launchers and tests wait for.
"""

from __future__ import annotations

import argparse
import ipaddress
import logging
import socket
import sys
import threading
from collections.abc import Sequence
from typing import Any, Self

import zenoh
from platoon.common.credentials import load_router_security
from platoon.common.lifeline import tie_to_supervisor
from platoon.common.stopping import ignore_stop_signals, stop_event_on_signals
from platoon.common.zenoh_bus import DEFAULT_LEASE_MS, at_thread_exit, make_config

log = logging.getLogger("platoon.router")


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port free on host right now (the OS picks it; another process may take it later)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def check_loopback_endpoint(endpoint: str) -> str:
    """endpoint itself if it is ``tcp/<127.x.y.z>:<port>`` (or udp, tls), else ValueError."""
    proto, sep, addr = endpoint.partition("/")
    host, colon, port = addr.rpartition(":")
    if not sep or proto not in ("tcp", "udp", "tls") or not colon or not port.isdigit():
        raise ValueError(f"endpoint must look like tcp/127.0.0.1:7447, got {endpoint!r}")
    try:
        ip = ipaddress.ip_address(host)
    except ValueError:
        raise ValueError(f"endpoint host must be a 127.x.y.z address, got {host!r}") from None
    if ip.version != 4 or not ip.is_loopback:
        raise ValueError(f"endpoint must be on loopback 127.0.0.0/8, got {endpoint!r}")
    if not 0 < int(port) < 65536:
        raise ValueError(f"bad port in {endpoint!r}")
    return endpoint


class Router:
    """A running router session; ``close()`` is idempotent, also a context manager."""

    def __init__(self, session: zenoh.Session) -> None:
        self.session = session
        self._closed = False
        self._lock = threading.Lock()
        at_thread_exit(self.close)  # never hang at exit with a forgotten router

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def zid(self) -> str:
        return str(self.session.info.zid())

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
        self.session.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def start_router(
    listen: str | Sequence[str],
    *,
    lease_ms: int = DEFAULT_LEASE_MS,
    allow_non_loopback: bool = False,
    extra_config: dict[str, Any] | None = None,
) -> Router:
    """Open a router session listening on the endpoint(s); raises ValueError for a
    non-loopback endpoint (unless allowed) and RuntimeError if Zenoh cannot listen."""
    endpoints = [listen] if isinstance(listen, str) else list(listen)
    if not endpoints:
        raise ValueError("a router needs at least one listen endpoint")
    if not allow_non_loopback:
        for ep in endpoints:
            check_loopback_endpoint(ep)
    conf = make_config("router", listen=endpoints, lease_ms=lease_ms, extra=extra_config)
    try:
        session = zenoh.open(conf)
    except zenoh.ZError as exc:
        raise RuntimeError(f"router cannot listen on {endpoints}: {exc}") from None
    return Router(session)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m platoon.common.router",
        description="Run an embedded Zenoh router (Python session in router mode) until "
        "SIGINT/SIGTERM. Prints 'READY <endpoints>' on stdout once listening.",
    )
    parser.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help="endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable; default that one)",
    )
    parser.add_argument(
        "--lease-ms", type=int, default=DEFAULT_LEASE_MS, help="link lease in ms (default 1000)"
    )
    parser.add_argument(
        "--security",
        metavar="FILE",
        help="authenticate every client and apply access control: a router security file "
        "(0600; common/credentials.py); without it any client may connect",
    )
    parser.add_argument(
        "--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"]
    )
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=args.log_level, format="%(asctime)s %(name)s %(levelname)s %(message)s"
    )
    listen = args.listen or ["tcp/127.0.0.1:7447"]

    stop = stop_event_on_signals(log)  # a handler that cannot deadlock (common/stopping.py)
    tie_to_supervisor()
    try:
        security = None if args.security is None else load_router_security(args.security)
        router = start_router(listen, lease_ms=args.lease_ms, extra_config=security)
    except (ValueError, RuntimeError) as exc:
        log.error("%s", exc)
        return 2
    with router:
        log.info("router %s listening on %s (lease %d ms)", router.zid, listen, args.lease_ms)
        print("READY " + " ".join(listen), flush=True)
        stop.wait()
        ignore_stop_signals()
    log.info("router stopped")
    return 0


if __name__ == "__main__":
    sys.exit(main())
