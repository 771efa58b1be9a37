"""A warm spare of an agent process, to restart a failed agent from (tools/processes.py,
``Spares``).

    python -m platoon.tools.spare

imports the agent's code and loads its compiled law (model/law.py, from numba's cache),
then waits for one line on stdin, the JSON ``{"argv": [MODULE, ARG, ...], "log": PATH}`` of
the process it is to become. It sends its stderr to PATH (appending) and runs ``python -m
MODULE ARG ...`` in this process (runpy, with ``sys.argv`` as ``-m`` sets it), so the code that
runs is the one a new process would run, without the second or so of CPU that importing and
loading cost. That second matters on a busy machine: a new process gets its share of a CPU
behind every running role, and at pace max the world runs on while it starts, so a cold restart
can take more ticks than a follower holds its predecessor's data before it flies safe flight.
End of input without a line: the spare exits with status 0.
"""

from __future__ import annotations

import json
import os
import runpy
import sys

import platoon.agent.__main__  # noqa: F401  (importing the agent's code is the warm-up)
import platoon.common.zenoh_bus  # noqa: F401  (its command line loads it in the process)
from platoon.agent import core
from platoon.common.lifeline import tie_to_supervisor


def become(argv: list[str], log: str | None) -> None:
    """Run ``python -m argv[0] argv[1:]`` in this process, stderr appended to ``log``."""
    if log is not None:
        fd = os.open(log, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        os.dup2(fd, 2)
        os.close(fd)
    devnull = os.open(os.devnull, os.O_RDONLY)
    os.dup2(devnull, 0)  # as a process the supervisor starts: stdin from /dev/null
    os.close(devnull)
    sys.argv = ["", *argv[1:]]  # run_module sets argv[0] to the module's file, as -m does
    sys.modules.pop(f"{argv[0]}.__main__", None)  # imported by the warm-up: runs afresh
    runpy.run_module(argv[0], run_name="__main__", alter_sys=True)


def main() -> int:
    tie_to_supervisor()
    core.compile_all()
    line = sys.stdin.readline()
    if not line:
        return 0
    task = json.loads(line)
    become(task["argv"], task.get("log"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
