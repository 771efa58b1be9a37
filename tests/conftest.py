"""Session set-up: numba's cache of the agents' compiled tick (agent/kernel.py) is filled once,
before any test starts agent processes, so that they load it instead of compiling it at once."""

from __future__ import annotations


def pytest_sessionstart(session) -> None:
    from platoon.agent import core

    core.compile_all()
