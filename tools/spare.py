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
End of input without a line: the spare exits with status 0 (what the supervisor's close asks).
"""

from __future__ import annotations

import json
import os
import queue
import runpy
import sys
import threading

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
    """Load, then become the process of the line that comes; the end of input, even while it
    still loads, ends it at once with status 0 (the supervisor's close)."""
    tie_to_supervisor()
    lines: queue.Queue[str] = queue.Queue()

    def read() -> None:
        line = sys.stdin.readline()
        if not line:
            os._exit(0)  # no task will come: leave now, loaded or not (nothing to flush)
        lines.put(line)

    threading.Thread(target=read, name="task", daemon=True).start()
    # the warm-up, once the end of input can end it: importing the agent's code (and zenoh,
    # which its command line loads in the process), then loading its compiled kernel
    import platoon.agent.__main__  # noqa: F401, PLC0415
    import platoon.common.zenoh_bus  # noqa: F401, PLC0415
    from platoon.agent import core  # noqa: PLC0415

    core.compile_all()
    task = json.loads(lines.get())
    become(task["argv"], task.get("log"))
    return 0


if __name__ == "__main__":
    code = main()
    from platoon.common.command_line import exit_process  # noqa: PLC0415

    exit_process(code)  # as a role leaves: no interpreter finalisation (common/command_line)
