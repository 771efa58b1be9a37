"""common/lifeline.py: a child tied to its supervisor stops when the supervisor is gone.

The whole path (SIGKILL of a real supervisor, every child gone within 5 s) is
tests/test_supervisor.py::test_a_killed_supervisor_leaves_no_process_behind."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
from platoon.common.lifeline import SUPERVISOR_PID_ENV, tie_to_supervisor

CHILD = """
import signal, sys, time
signal.signal(signal.SIGTERM, lambda *_: sys.exit(7))
from platoon.common.lifeline import tie_to_supervisor
print(tie_to_supervisor(), flush=True)
time.sleep(0.5)  # the scenario: a child that lives on for its watch to act (or not)
"""


def _child(env_value: str | None) -> subprocess.CompletedProcess:
    env = dict(os.environ)
    env.pop(SUPERVISOR_PID_ENV, None)
    if env_value is not None:
        env[SUPERVISOR_PID_ENV] = env_value
    return subprocess.run(
        [sys.executable, "-c", CHILD], env=env, capture_output=True, text=True, timeout=30
    )


def test_a_child_whose_supervisor_is_gone_stops_at_once():
    # "supervisor" 1 is not its parent: the supervisor that started it is gone
    r = _child("1")
    assert r.returncode == 7 and "supervisor 1 is gone" in r.stderr, r  # its SIGTERM handler ran


@pytest.mark.slow  # real child processes that must outlive a wait (about 1.6 s)
def test_a_child_of_its_supervisor_runs_on_and_untied_children_are_left_alone():
    r = _child(str(os.getpid()))  # we are its parent
    assert r.returncode == 0 and r.stdout.strip() == "True", r
    r = _child(None)
    assert r.returncode == 0 and r.stdout.strip() == "False", r
    r = _child("not-a-pid")
    assert r.returncode == 0 and r.stdout.strip() == "False", r
    assert tie_to_supervisor({}) is False
