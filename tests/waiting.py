"""Synchronising a test with what it waits for: poll a condition, never sleep for a guess.

``wait_until(pred, timeout, what)`` returns as soon as ``pred()`` is true and fails the test,
naming ``what``, if it is still false after ``timeout`` seconds. The timeout is a bound on a
hang, not a measurement: nothing is asserted about how long the wait took."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TypeVar

T = TypeVar("T")


def wait_until(
    pred: Callable[[], T], timeout: float, what: str = "the condition", step: float = 0.01
) -> T:
    """Poll ``pred`` every ``step`` seconds until it returns something truthy; return that."""
    deadline = time.monotonic() + timeout
    while True:
        got = pred()
        if got:
            return got
        if time.monotonic() >= deadline:
            raise AssertionError(f"timed out after {timeout:g} s waiting for {what}")
        time.sleep(step)
