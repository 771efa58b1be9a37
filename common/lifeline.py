"""A process the supervisor started stops when the supervisor dies, however it dies.

On Ctrl-C or SIGTERM the supervisor stops its processes itself (tools/supervisor.py). If it is
killed outright (SIGKILL, the OOM killer, a crash), nothing of it runs any more, so each child
asks the kernel instead: ``prctl(PR_SET_PDEATHSIG, SIGTERM)`` sends it SIGTERM when its parent
dies, which every role turns into its clean stop (the Zenoh session closed, the logs flushed).
The supervisor puts its pid in ``PLATOON_SUPERVISOR_PID``; a child that finds another parent has
lost its supervisor before the request could take effect, and stops the same way at once.

Linux only (elsewhere, or for a process started by hand without the variable, nothing happens).
The kernel ties the signal to the parent *thread* that started the child: the supervisor starts
and restarts its processes from its main thread, which lives as long as it does.
"""

from __future__ import annotations

import ctypes
import logging
import os
import signal
import sys

SUPERVISOR_PID_ENV = "PLATOON_SUPERVISOR_PID"
_PR_SET_PDEATHSIG = 1  # <linux/prctl.h>

log = logging.getLogger("platoon.lifeline")


def tie_to_supervisor(environ: dict[str, str] | None = None) -> bool:
    """Ask for SIGTERM when the supervisor named in the environment dies; send it to ourselves
    now if it is gone already. Call it after the SIGTERM handler is installed. True if tied."""
    value = (os.environ if environ is None else environ).get(SUPERVISOR_PID_ENV)
    if not value or not sys.platform.startswith("linux"):
        return False
    try:
        supervisor = int(value)
    except ValueError:
        log.warning("%s=%r is not a pid: not tied to a supervisor", SUPERVISOR_PID_ENV, value)
        return False
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0) != 0:
        log.warning("prctl(PR_SET_PDEATHSIG) failed: %s", os.strerror(ctypes.get_errno()))
        return False
    if os.getppid() != supervisor:  # it died before the request took effect
        log.warning("supervisor %d is gone: stopping", supervisor)
        os.kill(os.getpid(), signal.SIGTERM)
    return True
