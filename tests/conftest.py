"""Session set-up: numba's cache of the compiled law (model/law.py) and of the simulation's
multi-tick loop (model/chunk.py) is filled once, before any test starts agent processes or test
workers, so that they load it instead of compiling it at once.

Under pytest-xdist (``./dev fast``) this runs in the controlling process before it starts its
workers (xdist starts them in its own, last, sessionstart hook), and again in each worker, which
then only loads the cache."""

from __future__ import annotations

import pytest
from platoon.agent import core
from platoon.model.scenario import load_scenario
from platoon.tools.simulation import run


def pytest_sessionstart(session: pytest.Session) -> None:
    core.compile_all()
    # the simulation's compiled chunk, which compile_all does not reach: a clean clone compiles
    # it here once, not in the first test (or each worker) that runs platoon sim
    run(load_scenario("paper", ["n_uavs=2", "duration=0.05"]), record=False)
