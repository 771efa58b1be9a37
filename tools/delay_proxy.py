"""A userspace TCP delay proxy: real network delay where ``tc netem`` is unavailable.

    python -m platoon.tools.delay_proxy --listen 127.1.0.3:7448 --to 127.1.0.1:7447 --delay-ms 20

Every connection accepted on ``--listen`` is forwarded to ``--to``; bytes flow both ways and
each chunk read from one side is written to the other ``--delay-ms`` after it was read (a fixed
one-way delay per direction, order kept, no loss; throughput is not limited). Prints
``READY <host>:<port>`` on stdout once listening. SIGINT/SIGTERM close the listener and every
connection, and the process exits with status 0.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import signal
import sys
import time
from collections.abc import Sequence

from platoon.common.command_line import number_arg

log = logging.getLogger("delay_proxy")

CHUNK = 65536


def _addr(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT, got {text!r}")
    return host, int(port)


async def _pump(
    reader: asyncio.StreamReader, writer: asyncio.StreamWriter, delay_s: float, name: str
) -> int:
    """Copy reader -> writer, each chunk released delay_s after it was read. Returns bytes."""
    queue: asyncio.Queue[tuple[float, bytes]] = asyncio.Queue()
    total = 0

    async def release() -> None:
        while True:
            due, data = await queue.get()
            if not data:  # EOF marker
                break
            wait = due - time.monotonic()
            if wait > 0:
                await asyncio.sleep(wait)
            writer.write(data)
            await writer.drain()
        with contextlib.suppress(OSError, RuntimeError):
            if writer.can_write_eof():
                writer.write_eof()

    sender = asyncio.create_task(release())
    try:
        while True:
            data = await reader.read(CHUNK)
            now = time.monotonic()
            if not data:
                break
            total += len(data)
            queue.put_nowait((now + delay_s, data))
    except (ConnectionError, OSError) as err:
        log.debug("%s: read ended: %s", name, err)
    finally:
        queue.put_nowait((0.0, b""))
    try:
        await sender
    except (ConnectionError, OSError) as err:
        log.debug("%s: write ended: %s", name, err)
    finally:
        sender.cancel()  # cancelled from outside (shutdown): stop the writer too
    return total


class DelayProxy:
    def __init__(self, listen: tuple[str, int], to: tuple[str, int], delay_ms: float) -> None:
        self.listen, self.to, self.delay_s = listen, to, delay_ms / 1e3
        self.server: asyncio.AbstractServer | None = None
        self.tasks: set[asyncio.Task] = set()
        self.n = 0

    async def start(self) -> None:
        self.server = await asyncio.start_server(self._handle, *self.listen, reuse_address=True)

    async def _handle(self, c_reader: asyncio.StreamReader, c_writer: asyncio.StreamWriter):
        self.n += 1
        name = f"conn {self.n} {c_writer.get_extra_info('peername')}"
        task = asyncio.current_task()
        self.tasks.add(task)
        u_writer = None
        try:
            try:
                u_reader, u_writer = await asyncio.open_connection(*self.to)
            except OSError as err:
                log.warning("%s: cannot reach %s:%d: %s", name, *self.to, err)
                return
            log.info("%s: open -> %s:%d", name, *self.to)
            up, down = await asyncio.gather(
                _pump(c_reader, u_writer, self.delay_s, f"{name} up"),
                _pump(u_reader, c_writer, self.delay_s, f"{name} down"),
            )
            log.info("%s: closed (%d bytes up, %d down)", name, up, down)
        except asyncio.CancelledError:
            log.info("%s: closed at shutdown", name)
        finally:
            for w in (c_writer, u_writer):
                if w is not None:
                    w.close()
                    with contextlib.suppress(Exception):
                        await w.wait_closed()
            self.tasks.discard(task)

    async def close(self) -> None:
        if self.server is not None:
            self.server.close()
        for t in list(self.tasks):
            t.cancel()
        await asyncio.gather(*self.tasks, return_exceptions=True)
        if self.server is not None:
            with contextlib.suppress(Exception):
                await asyncio.wait_for(self.server.wait_closed(), 2.0)


async def serve(listen: tuple[str, int], to: tuple[str, int], delay_ms: float) -> None:
    proxy = DelayProxy(listen, to, delay_ms)
    await proxy.start()
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    log.info("listening on %s:%d -> %s:%d, delay %g ms", *listen, *to, delay_ms)
    print(f"READY {listen[0]}:{listen[1]}", flush=True)
    await stop.wait()
    log.info("stopping: %d connection(s) open", len(proxy.tasks))
    await proxy.close()


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m platoon.tools.delay_proxy",
        description="TCP proxy adding a fixed delay to every chunk, both directions "
        "(a stand-in for tc netem). Prints READY once listening; SIGINT exits cleanly.",
    )
    p.add_argument("--listen", type=_addr, required=True, metavar="HOST:PORT")
    p.add_argument("--to", type=_addr, required=True, metavar="HOST:PORT", help="upstream")
    p.add_argument(
        "--delay-ms", type=number_arg(zero=True), required=True, metavar="D", help="one-way delay"
    )
    p.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=args.log_level, stream=sys.stderr, format="%(asctime)s %(name)s %(message)s"
    )
    try:
        asyncio.run(serve(args.listen, args.to, args.delay_ms))
    except OSError as err:
        log.error("%s", err)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
