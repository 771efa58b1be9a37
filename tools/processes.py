"""The processes of a distributed run: each role is ``sys.executable -m <module>`` in its own
process group (session), its stdout read for the ``READY`` line and copied, with its stderr, to
``<log dir>/<role>.log``; restarts on failure under a policy; signals; stopping a group of them
within ``STOP_BOUND_S``. ``platoon run`` (tools/supervisor.py) and ``platoon agents``
(tools/agents.py) build on these.

CPUs (``ManagedProcess.cpus``): a process pinned to one CPU is pinned before it starts any
thread, so every thread it creates (its main thread, Zenoh's runtime threads, Rerun's in the
monitor) inherits the set and hands every message to the others on one CPU: no inter-processor
wake-up, no migration, warm caches. A restart keeps the set.

Stopping (``ProcessGroup.stop``): SIGINT to every process group, the router last, SIGKILL to
whatever is left after the grace; an ``atexit`` hook SIGKILLs any group still alive if the
owner leaves by another path.
"""

from __future__ import annotations

import atexit
import contextlib
import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from platoon.agent import core as agent_core
from platoon.common.lifeline import SUPERVISOR_PID_ENV

log = logging.getLogger("platoon.supervisor")

ROOT = Path(__file__).resolve().parents[1]
STOP_GRACE_S = 2.0  # SIGINT -> SIGKILL for the roles
ROUTER_GRACE_S = 1.0  # then as long again for the router
STOP_MARGIN_S = 0.5  # of STOP_BOUND_S, for reaping
STOP_BOUND_S = 5.0  # everything reaped within this
CHILD_ENV = {
    "PYTHONUNBUFFERED": "1",
    # one BLAS / OpenMP thread per process: the roles of a run share a few cores
    "OMP_NUM_THREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
}


@dataclass(frozen=True, slots=True, kw_only=True)
class RestartPolicy:
    """On-failure restarts: a process that exits non-zero (or by a signal) is started again after
    ``backoff_s * factor**n`` seconds (n = restarts so far, capped at ``max_backoff_s``), at most
    ``max_restarts`` times; an exit with status 0 is never restarted."""

    max_restarts: int = 3
    backoff_s: float = 0.2
    factor: float = 2.0
    max_backoff_s: float = 5.0

    def delay(self, n: int) -> float:
        return min(self.max_backoff_s, self.backoff_s * self.factor**n)


@dataclass(frozen=True, slots=True, kw_only=True)
class ProcessSpec:
    """One role to run: ``python -m <argv>``; ``rejoin_argv`` is appended on a restart."""

    role: str  # "world", "agent/3", ...
    argv: tuple[str, ...]  # after "python -m"
    restart: bool = False  # on-failure restarts
    rejoin_argv: tuple[str, ...] = ()
    from_spare: bool = False  # a restart becomes a warm spare of an agent (tools/spare.py)


class ManagedProcess:
    """One role's OS process (and its restarts): its own session / process group, stdout read
    for ``READY`` (and copied to the log), stderr to the log file (or inherited)."""

    def __init__(self, spec: ProcessSpec, log_dir: Path | None, env: dict[str, str]) -> None:
        self.spec = spec
        log_name = spec.role.replace("/", "-") + ".log"  # agent/3 -> agent-3.log
        self.log_path = None if log_dir is None else Path(log_dir) / log_name
        self.env = env
        self.popen: subprocess.Popen | None = None
        self.pids: list[int] = []
        self.ready = threading.Event()
        self.ready_at: float | None = None
        self.started_at: float | None = None
        self.started_wall: float | None = None  # time.time() of the incarnation's start
        self._ended: dict[int, tuple[float, float]] = {}  # pid -> (monotonic, wall) of its exit
        self.returncode: int | None = None
        self.exits: list[dict[str, Any]] = []
        self.restarts: list[dict[str, Any]] = []
        self.restart_due: float | None = None  # monotonic time of a scheduled restart
        self.gave_up = False
        self.cpu_s = 0.0  # user + system CPU of every incarnation reaped so far
        self.cpus: frozenset[int] | None = None  # CPUs it runs on (every incarnation); None: any
        self._reader: threading.Thread | None = None
        self._log = None

    @property
    def role(self) -> str:
        return self.spec.role

    @property
    def pid(self) -> int | None:
        return self.popen.pid if self.popen is not None else None

    @property
    def running(self) -> bool:
        return self.popen is not None and self.returncode is None

    def start(self, *, rejoin: bool = False, spare: subprocess.Popen | None = None) -> None:
        """Start the process (``rejoin``: with the spec's rejoin arguments); with a ``spare``
        (tools/spare.py), the spare becomes it, else a new process is started."""
        argv = [sys.executable, "-m", *self.spec.argv, *(self.spec.rejoin_argv if rejoin else ())]
        if self.log_path is not None:
            self.log_path.parent.mkdir(parents=True, exist_ok=True)
            self._log = open(self.log_path, "a", encoding="utf-8", buffering=1)  # noqa: SIM115
            how = "start" if spare is None else f"start (spare pid {spare.pid})"
            self._log.write(f"--- {time.strftime('%H:%M:%S')} {how}: {' '.join(argv)}\n")
        self.ready.clear()
        self.ready_at = None
        self.returncode = None
        self.started_at = time.monotonic()
        if spare is None or not self._hand_over(spare, argv[2:]):
            self.popen = subprocess.Popen(
                argv,
                cwd=os.getcwd(),
                env=self.env,
                stdin=subprocess.DEVNULL,
                stdout=subprocess.PIPE,
                stderr=self._log if self._log is not None else None,
                text=True,
                start_new_session=True,  # own process group: signals reach it only from us
            )
        self.pids.append(self.popen.pid)
        self.started_wall = time.time()
        _watch_exit(self.popen.pid, self._ended)
        if self.cpus:
            # before the child starts any thread (Zenoh's start when it opens its session):
            # every thread it creates inherits the set; OSError: gone already, or CPUs not
            # ours: it runs anywhere
            with contextlib.suppress(OSError):
                os.sched_setaffinity(self.popen.pid, self.cpus)
        self._reader = threading.Thread(
            target=self._read, args=(self.popen,), name=f"stdout-{self.role}", daemon=True
        )
        self._reader.start()

    def _hand_over(self, spare: subprocess.Popen, argv: list[str]) -> bool:
        """Tell the spare what to become; False if it is gone."""
        log = None if self.log_path is None else str(self.log_path)
        assert spare.stdin is not None
        try:
            spare.stdin.write(json.dumps({"argv": argv, "log": log}) + "\n")
            spare.stdin.close()
        except (BrokenPipeError, ValueError):
            return False
        self.popen = spare
        return True

    def _read(self, popen: subprocess.Popen) -> None:
        assert popen.stdout is not None
        for line in popen.stdout:
            line = line.rstrip("\n")
            if line.startswith("READY") and not self.ready.is_set():
                self.ready_at = time.monotonic()
                self.ready.set()
            if self._log is not None and not self._log.closed:
                with contextlib.suppress(ValueError):  # closed meanwhile
                    self._log.write(f"stdout: {line}\n")

    def poll(self) -> int | None:
        """The exit status once the process has ended (reaped here with wait4, which also gives
        its CPU time); None while it runs. Negative: killed by that signal."""
        if self.popen is None or self.returncode is not None:
            return self.returncode
        try:
            pid, status, usage = os.wait4(self.popen.pid, os.WNOHANG)
        except ChildProcessError:  # reaped elsewhere
            pid, status, usage = self.popen.pid, 0, None
        if pid == 0:
            return None
        code = os.waitstatus_to_exitcode(status)
        self.popen.returncode = code  # keep Popen consistent (no second wait)
        self.returncode = code
        cpu = (usage.ru_utime + usage.ru_stime) if usage is not None else 0.0
        self.cpu_s += cpu
        ended_mono, ended_wall = self._ended.get(pid) or (time.monotonic(), time.time())
        wall = ended_mono - (self.started_at or ended_mono)  # to its exit, not to its reaping
        self.exits.append({
            "pid": pid,
            "code": code,
            "started": _iso(self.started_wall),
            "ended": _iso(ended_wall),
            "wall_s": round(wall, 3),
            "cpu_s": cpu,
        })  # fmt: skip
        if self._reader is not None:
            self._reader.join(1.0)
        if self.popen.stdout is not None:
            self.popen.stdout.close()
        if self._log is not None:
            self._log.write(f"--- exit {code}\n")
            self._log.close()
        return code

    def signal(self, sig: int) -> None:
        """Send sig to the process group (the process and anything it started)."""
        if self.popen is None:
            return
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(self.popen.pid, sig)

    def wait(self, timeout: float) -> int | None:
        deadline = time.monotonic() + timeout
        while self.poll() is None:
            if time.monotonic() >= deadline:
                return None
            time.sleep(0.01)
        return self.returncode

    def summary(self) -> dict[str, Any]:
        return {
            "role": self.role,
            "argv": [sys.executable, "-m", *self.spec.argv],
            "pid": self.pid,
            "pids": self.pids,
            "ready_s": None
            if self.ready_at is None or self.started_at is None
            else round(self.ready_at - self.started_at, 3),
            "started": _iso(self.started_wall),
            "exit_code": self.returncode,
            "exits": self.exits,
            "restarts": self.restarts,
            "gave_up": self.gave_up,
            "cpu_s": round(self.cpu_s, 3),
            "cpus": None if self.cpus is None else sorted(self.cpus),
            "log": None if self.log_path is None else str(self.log_path),
        }


def _iso(wall: float | None) -> str | None:
    """A wall time as ISO 8601 UTC to the millisecond (processes.json)."""
    if wall is None:
        return None
    return time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(wall)) + f".{int(wall % 1 * 1000):03d}Z"


def _watch_exit(pid: int, ended: dict[int, tuple[float, float]]) -> None:
    """Note when child ``pid`` exits (a daemon thread blocked in waitid with WNOWAIT: the exit
    is seen at once and the child left for ``ManagedProcess.poll`` to reap, with its status and
    CPU time), so that processes.json gives its true end, not the moment it was reaped."""

    def wait() -> None:
        try:
            os.waitid(os.P_PID, pid, os.WEXITED | os.WNOWAIT)
        except (ChildProcessError, OSError):
            return
        ended[pid] = (time.monotonic(), time.time())

    threading.Thread(target=wait, name=f"exit-{pid}", daemon=True).start()


def child_env() -> dict[str, str]:
    """The environment of every role: ours, the repo importable, one BLAS thread, our pid."""
    env = dict(os.environ) | CHILD_ENV
    env[SUPERVISOR_PID_ENV] = str(os.getpid())  # each child stops when we die (common/lifeline.py)
    path = env.get("PYTHONPATH")
    env["PYTHONPATH"] = str(ROOT) if not path else f"{ROOT}{os.pathsep}{path}"
    return env


class ProcessGroup:
    """The processes of one supervisor, stopped together, and never left behind."""

    def __init__(self) -> None:
        self.procs: list[ManagedProcess] = []
        self._lock = threading.Lock()
        atexit.register(self.kill_all)

    def add(self, proc: ManagedProcess) -> ManagedProcess:
        with self._lock:
            self.procs.append(proc)
        return proc

    def stop(
        self,
        procs: Sequence[ManagedProcess] | None = None,
        *,
        grace_s: float = STOP_GRACE_S,
        last: Sequence[ManagedProcess] = (),
        abort: threading.Event | None = None,
    ) -> None:
        """SIGINT to ``procs`` (default: all but ``last``), SIGKILL after grace_s (at once when
        ``abort`` is set, e.g. by a Ctrl-C during a long grace); then the same for ``last``
        (the router). Reaps everything."""
        first = [p for p in (procs if procs is not None else self.procs) if p not in last]
        for batch, grace in ((first, grace_s), (list(last), ROUTER_GRACE_S)):
            live = [p for p in batch if p.poll() is None and p.popen is not None]
            for p in live:
                p.signal(signal.SIGINT)
            deadline = time.monotonic() + grace
            while time.monotonic() < deadline and any(p.poll() is None for p in live):
                if abort is not None and abort.is_set():
                    deadline = min(deadline, time.monotonic() + STOP_GRACE_S)
                    abort = None
                time.sleep(0.02)
            for p in live:
                if p.poll() is None:
                    log.warning("%s did not stop on SIGINT within %.1f s: SIGKILL", p.role, grace)
                    p.signal(signal.SIGKILL)
            for p in live:
                if p.wait(1.0) is None:
                    log.error("%s (pid %s) survived SIGKILL", p.role, p.pid)

    def kill_all(self) -> None:
        """SIGKILL every live process group and reap (the atexit safety net)."""
        for p in self.procs:
            if p.popen is not None and p.poll() is None:
                p.signal(signal.SIGKILL)
        for p in self.procs:
            if p.popen is not None:
                p.wait(1.0)


def wait_ready(
    procs: Sequence[ManagedProcess], timeout: float, stop: threading.Event | None = None
) -> list[ManagedProcess]:
    """Wait until every process printed READY; returns those that did not (exited, or timeout)."""
    deadline = time.monotonic() + timeout
    pending = list(procs)
    while pending and time.monotonic() < deadline:
        if stop is not None and stop.is_set():
            break
        pending = [p for p in pending if not p.ready.is_set()]
        for p in pending:
            if p.poll() is not None and not p.ready.is_set():
                return [p]
        time.sleep(0.02)
    return [p for p in pending if not p.ready.is_set()]


@dataclass(frozen=True, slots=True)
class Restarter:
    """Applies a RestartPolicy to the processes of one group (``platoon run``, ``platoon
    agents``): ``exited(proc)`` schedules a restart or gives up; ``due()`` starts the due ones."""

    policy: RestartPolicy
    on_restart: Callable[[ManagedProcess, dict[str, Any]], None]
    spares: Spares

    def exited(self, proc: ManagedProcess, code: int) -> bool:
        """True if a restart was scheduled for proc (which exited with code)."""
        if not proc.spec.restart or code == 0:
            return False
        n = len(proc.restarts)
        if n >= self.policy.max_restarts:
            proc.gave_up = True
            log.error("%s exited %d: restart limit %d reached", proc.role, code, n)
            return False
        delay = self.policy.delay(n)
        proc.restart_due = time.monotonic() + delay
        log.warning("%s exited %d: restart %d in %.2f s", proc.role, code, n + 1, delay)
        proc.restarts.append({"after_exit": code, "delay_s": delay, "pid": None})
        return True

    def due(self, procs: Sequence[ManagedProcess]) -> None:
        now = time.monotonic()
        for p in procs:
            if p.restart_due is not None and now >= p.restart_due:
                p.restart_due = None
                spare = self.spares.take() if p.spec.from_spare else None
                p.start(rejoin=True, spare=spare)
                entry = p.restarts[-1]
                entry["pid"] = p.pid
                entry["at"] = time.strftime("%Y-%m-%dT%H:%M:%S")
                log.info("%s restarted (pid %d, --rejoin)", p.role, p.pid)
                self.on_restart(p, entry)


class Spares:
    """One warm spare of an agent (tools/spare.py) for restarts to take; the next one is started
    once the restarted process is ready. An agent's cold start costs it a second or so of CPU,
    which on a busy machine takes many seconds of wall time (and at pace max many ticks of the
    world)."""

    def __init__(self, env: dict[str, str], log_dir: Path | None) -> None:
        self.env = env
        self.log_path = None if log_dir is None else Path(log_dir) / "spare.log"
        self._spare: subprocess.Popen | None = None

    def start(self) -> None:
        """Start a spare (if none is waiting)."""
        if self._spare is not None and self._spare.poll() is None:
            return
        err = None
        if self.log_path is not None:
            self.log_path.parent.mkdir(parents=True, exist_ok=True)
            err = open(self.log_path, "a", encoding="utf-8")  # noqa: SIM115 (the child's now)
        try:
            self._spare = subprocess.Popen(
                [sys.executable, "-m", "platoon.tools.spare"],
                cwd=os.getcwd(),
                env=self.env,
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                stderr=err,
                text=True,
                start_new_session=True,
            )
        finally:
            if err is not None:
                err.close()

    def take(self) -> subprocess.Popen | None:
        """The waiting spare (None if there is none or it died); ``refill`` starts the next."""
        spare, self._spare = self._spare, None
        return spare if spare is not None and spare.poll() is None else None

    def refill(self, procs: Sequence[ManagedProcess]) -> None:
        """Start the next spare once every running process of ``procs`` is READY again (not
        while a restarted one rejoins: the spare's loading would compete with it)."""
        if self._spare is None and all(p.ready.is_set() for p in procs if p.running):
            self.start()

    def release(self) -> None:
        """Tell the waiting spare to leave (the end of its input), without waiting for it."""
        spare = self._spare
        if spare is not None and spare.stdin is not None and not spare.stdin.closed:
            with contextlib.suppress(OSError):
                spare.stdin.close()

    def close(self, grace_s: float = STOP_GRACE_S) -> None:
        """End the waiting spare: the end of its input, on which it exits by itself (status 0;
        tools/spare.py), reaped; SIGINT, then SIGKILL, only if it is still there after the
        grace (logged)."""
        self.release()
        spare, self._spare = self._spare, None
        if spare is None:
            return
        for sig in (signal.SIGINT, signal.SIGKILL):
            try:
                spare.wait(timeout=grace_s)
                break
            except subprocess.TimeoutExpired:
                log.warning("the warm spare did not leave within %.1f s: %s", grace_s, sig.name)
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(spare.pid, sig)
        spare.wait()
        if spare.stdout is not None:
            spare.stdout.close()


class StopSignal:
    """SIGINT / SIGTERM set an event (the supervisor's loop then stops everything)."""

    def __init__(self) -> None:
        self.event = threading.Event()
        self.signum: int | None = None
        self._old: dict[int, Any] = {}

    def install(self) -> None:
        for sig in (signal.SIGINT, signal.SIGTERM):
            self._old[sig] = signal.signal(sig, self._handle)

    def _handle(self, signum: int, _frame: object) -> None:
        if self.signum is None:
            self.signum = signum
            log.warning("%s: stopping every process", signal.Signals(signum).name)
        self.event.set()

    def restore(self) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)
        self._old.clear()


def prepare_kernel() -> None:
    """Fill numba's cache of the compiled law (model/law.py) before the agents start, so
    that they load it instead of each compiling it at once."""
    took = agent_core.compile_all()
    if took > 1.0:
        log.info("compiled the agents' kernel in %.1f s (cached for later runs)", took)


def not_ready(missing: Sequence[ManagedProcess], timeout: float) -> str:
    """Why a group did not start: a role that exited (with its log's last line: a bad argument,
    a traceback), or the roles still not READY after ``timeout`` s."""
    exited = [p for p in missing if p.returncode is not None]
    if not exited:
        return f"not ready within {timeout:g} s: {role_names(missing)}"
    p = exited[0]
    last = ""
    if p.log_path is not None and p.log_path.exists():
        lines = [
            line
            for line in p.log_path.read_text(errors="replace").splitlines()
            if line.strip() and not line.startswith("---")
        ]
        last = f": {lines[-1].strip()}" if lines else ""
    return f"{p.role} exited {p.returncode} before it was ready (logs/{p.log_path.name}{last})"


def role_names(procs: Sequence[ManagedProcess]) -> str:
    """The roles of ``procs``, the first eight named."""
    names = [p.role for p in procs]
    return ", ".join(names[:8]) + (f" (+{len(names) - 8})" if len(names) > 8 else "")
