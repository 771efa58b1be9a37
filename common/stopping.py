"""SIGINT / SIGTERM turned into a ``threading.Event`` without doing anything in the handler.

A Python signal handler runs in the main thread between two bytecodes, wherever that thread is:
also inside ``Event.wait`` holding the event's (non-reentrant) lock, or inside a ``logging``
call writing to stderr. A handler that calls ``event.set()`` or logs can then wait forever on a
lock its own thread holds: two signals in a row hung a process that way. Here the handler does
nothing; the interpreter's C-level handler writes the signal number to a pipe
(``signal.set_wakeup_fd``, async-signal-safe), and a watcher thread reads it, logs it and sets
the event, from a thread that holds no lock of the main one.

    stop = stop_event_on_signals(log)   # main thread only
    while not stop.wait(0.1): ...
"""

from __future__ import annotations

import logging
import os
import signal
import threading

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def _ignore(_signum: int, _frame: object) -> None:
    """The Python-level handler: nothing (the wake-up pipe carries the signal)."""


def stop_event_on_signals(log: logging.Logger | None = None) -> threading.Event:
    """An event set once SIGINT or SIGTERM arrives (any number of them, in any order); the first
    of each is logged on ``log`` from the watcher thread. Call from the main thread."""
    stop = threading.Event()
    r, w = os.pipe()
    os.set_blocking(w, False)  # the C handler must never block
    signal.set_wakeup_fd(w, warn_on_full_buffer=False)
    for sig in STOP_SIGNALS:
        signal.signal(sig, _ignore)

    def watch() -> None:
        seen: set[int] = set()
        while True:
            try:
                data = os.read(r, 64)
            except OSError:
                return
            if not data:
                return
            for signum in data:
                if signum in seen or signum not in STOP_SIGNALS:
                    continue
                seen.add(signum)
                if log is not None:
                    log.info("%s: stopping", signal.Signals(signum).name)
            if seen:
                stop.set()

    threading.Thread(target=watch, name="stop-signals", daemon=True).start()
    return stop


def ignore_stop_signals() -> None:
    """Once stopping: further SIGINTs and SIGTERMs are ignored (main thread only). Without it a
    signal that lands while the interpreter finalizes, which restores the default action of a
    signal with a Python handler, kills the process (status -15) instead of its exit 0; what
    must end a stopping process is SIGKILL, which the supervisor sends after its grace."""
    for sig in STOP_SIGNALS:
        signal.signal(sig, signal.SIG_IGN)
