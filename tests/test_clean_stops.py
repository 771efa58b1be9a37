"""Clean stops (issue 15, item 4): the router's signal handling cannot deadlock, and a supervisor
killed outright leaves no process behind.

* 100 routers, each sent a burst of SIGTERMs, SIGINTs or a mix right after READY, all exit 0
  (started ten at a time: each start costs most of a second of imports).
* 50 minimal supervisors (each starting a router as tools/processes.py starts a role: its own
  session, the supervisor's pid in its environment) are SIGKILLed at staggered points
  of the router's start; no process that names one of them as its supervisor outlives it.
* The stop event of common/stopping.py in one process: 100 signals in bursts set it, nothing
  hangs, and the process exits 0.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from platoon.common.lifeline import SUPERVISOR_PID_ENV
from platoon.common.router import free_port

from tests.waiting import wait_until

T, I = signal.SIGTERM, signal.SIGINT
PATTERNS = [[T], [I], [T, T], [I, I], [T, I], [I, T], [T, I] * 5, [I, T, T, I, I, T], [I] * 10]
EXIT_BOUND_S = 15.0  # a bound on a hang (the routers share two busy cores), not a measurement


def _router(port: int, env: dict[str, str] | None = None) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "platoon.common.router", "--listen", f"tcp/127.0.0.1:{port}"],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
        env=env,
    )


@pytest.mark.integration
@pytest.mark.slow
def test_router_signal_storm_never_hangs() -> None:
    codes: list[object] = []
    for batch in range(10):
        procs = [_router(free_port()) for _ in range(10)]
        for p in procs:
            assert p.stdout is not None
            assert p.stdout.readline().startswith("READY")
        for n, p in enumerate(procs):
            for sig in PATTERNS[(batch * 10 + n) % len(PATTERNS)]:
                os.kill(p.pid, sig)
        for p in procs:
            assert p.stdout is not None
            p.stdout.close()
            try:
                codes.append(p.wait(EXIT_BOUND_S))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
                codes.append("hung")
    assert codes == [0] * 100


def test_stop_event_survives_signal_bursts() -> None:
    script = textwrap.dedent(
        """
        import os, signal, sys, threading
        from platoon.common.stopping import stop_event_on_signals
        stop = stop_event_on_signals()
        sigs = [signal.SIGTERM, signal.SIGINT] * 50
        def fire():
            for s in sigs:
                os.kill(os.getpid(), s)
        t = threading.Thread(target=fire)
        t.start()
        n = 0
        while not (stop.is_set() and not t.is_alive()):
            stop.wait(0.0001)  # the main thread inside Event.wait as the signals land
            n += 1
        t.join()
        print("stopped", n)
        """
    )
    p = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=EXIT_BOUND_S
    )
    assert p.returncode == 0, p.stderr
    assert p.stdout.startswith("stopped")


MINI_SUPERVISOR = textwrap.dedent(
    """
    import os, subprocess, sys, time
    from platoon.common.lifeline import SUPERVISOR_PID_ENV
    # as tools/processes.py starts a role: its own session, the supervisor's pid in its env
    env = dict(os.environ) | {SUPERVISOR_PID_ENV: str(os.getpid())}
    argv = [sys.executable, "-m", "platoon.common.router", "--listen",
            f"tcp/127.0.0.1:{sys.argv[1]}"]
    router = subprocess.Popen(argv, env=env, start_new_session=True,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    print("STARTED", router.pid, flush=True)
    time.sleep(60)
    """
)


def _children_of(supervisor: int) -> list[int]:
    """Live processes whose environment names ``supervisor`` as theirs (common/lifeline.py)."""
    tag = f"{SUPERVISOR_PID_ENV}={supervisor}".encode()
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            env = (entry / "environ").read_bytes()
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        if tag in env.split(b"\0") and stat.rsplit(")", 1)[1].split()[0] != "Z":
            found.append(int(entry.name))
    return found


@pytest.mark.integration
@pytest.mark.slow
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_supervisor_sigkill_leaves_no_process() -> None:
    left: dict[int, list[int]] = {}
    for batch in range(5):
        sups = []
        for n in range(10):
            sup = subprocess.Popen(
                [sys.executable, "-c", MINI_SUPERVISOR, str(free_port())],
                stdout=subprocess.PIPE,
                text=True,
            )
            assert sup.stdout is not None
            sup.stdout.readline()  # the router is started (not yet READY)
            sups.append((sup, 0.08 * ((batch * 10 + n) % 12)))  # 0 .. 0.9 s into its start
        for sup, delay in sups:
            try:
                sup.wait(delay)  # the kill point, not a synchronisation
            except subprocess.TimeoutExpired:
                pass
            sup.kill()
            sup.wait()
            assert sup.stdout is not None
            sup.stdout.close()
        for sup, _ in sups:
            try:
                wait_until(lambda s=sup: not _children_of(s.pid), EXIT_BOUND_S, "no orphan")
            except AssertionError:
                left[sup.pid] = _children_of(sup.pid)
                for pid in left[sup.pid]:
                    os.kill(pid, signal.SIGKILL)
    assert left == {}
