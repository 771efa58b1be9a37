"""Session set-up: numba's cache of the compiled law (model/law.py) is filled once,
before any test starts agent processes, so that they load it instead of compiling it at once."""

from __future__ import annotations

import pytest
from platoon.agent import core


def pytest_sessionstart(session: pytest.Session) -> None:
    core.compile_all()
