"""The supervisor: ``platoon run SCENARIO`` starts a distributed run as OS processes and writes
the same run folder as ``platoon sim`` (docs/DISTRIBUTED.md).

Processes, each ``sys.executable -m <module>`` in its own process group (session), stdout read
for the ``READY`` line, stderr to ``<out>/logs/<role>.log``:

    router      python -m common.router --listen tcp/127.0.0.1:<free port>  (not with --connect)
    recorder    python -m tools.recorder ... --serve-cache   (writes the run folder; serves the
                last-value cache a restarted agent rejoins from)
    leader      python -m leader ...
    agent j     python -m agent ... --id j        (j = 1..N)
    world       python -m world ... --pace P      (waits for the agents' and leader's tokens)

The router and the recorder are started (and READY) before the others, so that nothing of tick 0
goes unrecorded. A tqdm bar follows the world's TickMsg. The run ends when the world exits 0
(after its ``end`` event) and the recorder has written the folder; then the leader and agents are
given a moment to leave, and are stopped otherwise.

Failures: an agent that exits non-zero (or by a signal) while the world runs is restarted with
``--rejoin`` (policy on-failure: at most ``RestartPolicy.max_restarts`` restarts, exponential
backoff), each restart an EventMsg ``restart`` on ``platoon/<run>/events`` and an entry in
``processes.json``. A crash of the router, world or recorder ends the run with status 1.

CPUs (``RunConfig.pin``, default on; ``--no-pin``): each process, and every thread it starts, runs
on one CPU, assigned round-robin in start order over the CPUs the supervisor may use (its restarts
keep it). A process's threads (its main thread, Zenoh's runtime threads, Rerun's in the monitor)
then hand every message to each other on one CPU: no inter-processor wake-up, no migration, and
its caches stay warm. Measured on 2 cores, 25 agents at pace max, previous-tick: 1.26x the ticks
per second of the same code unpinned (real-time factor 0.43 against 0.34, medians of 2 runs in
one quiet session), the monitor's CPU per tick -40 %; chain unchanged (0.17, latency-bound).
Static placement cannot move away from other load on a CPU: on a machine busy with other work
pinned chain runs were slower. Off with a single CPU.

Stopping: on SIGINT or SIGTERM every process group gets SIGINT, the router last, and whatever is
left after ``STOP_GRACE_S`` gets SIGKILL; everything is reaped within ``STOP_BOUND_S`` (5 s).
An ``atexit`` hook SIGKILLs any group still alive if the supervisor leaves by another path.

``--check-against-sim`` runs tools.simulation.run on the same resolved scenario and compares every
recorded state of every UAV and VNF at every tick (``compare_recordings``); the result goes into
metrics.json as ``check_against_sim`` and passes when the max abs difference is <= 1e-9.
"""

from __future__ import annotations

import argparse
import atexit
import json
import logging
import math
import os
import re
import secrets
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from platoon.common.lifeline import SUPERVISOR_PID_ENV

log = logging.getLogger("platoon.supervisor")

ROOT = Path(__file__).resolve().parents[1]
STOP_GRACE_S = 2.0  # SIGINT -> SIGKILL for the roles
ROUTER_GRACE_S = 1.0  # then as long again for the router
STOP_MARGIN_S = 0.5  # of STOP_BOUND_S, for reaping
STOP_BOUND_S = 5.0  # everything reaped within this
RECORDER_WRITE_S = 30.0  # after a failure (not a signal): time for the recorder's partial folder
CHECK_TOLERANCE = 1e-9
SUPERVISE_PERIOD_S = 0.05  # the supervision loop's pause between its rounds
# A process fault due within this much simulated time: the loop waits on the world's tick
# messages, tick by tick, instead of pausing, so the fault lands on its tick (not up to a
# period late, 5-6 ticks at 1x real time).
FAULT_WATCH_S = 1.0
CHILD_ENV = {
    "PYTHONUNBUFFERED": "1",
    # one BLAS / OpenMP thread per process: 27 processes share 2 cores
    "OMP_NUM_THREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
}


# ---------------------------------------------------------------------------------------------
# Processes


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


def log_name(role: str) -> str:
    """``agent/3`` -> ``agent-3.log``."""
    return role.replace("/", "-") + ".log"


class ManagedProcess:
    """One role's OS process (and its restarts): its own session / process group, stdout read
    for ``READY`` (and copied to the log), stderr to the log file (or inherited)."""

    def __init__(self, spec: ProcessSpec, log_dir: Path | None, env: dict[str, str]) -> None:
        self.spec = spec
        self.log_path = None if log_dir is None else Path(log_dir) / log_name(spec.role)
        self.env = env
        self.popen: subprocess.Popen | None = None
        self.pids: list[int] = []
        self.ready = threading.Event()
        self.ready_at: float | None = None
        self.started_at: float | None = None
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

    def start(self, *, rejoin: bool = False) -> None:
        argv = [sys.executable, "-m", *self.spec.argv, *(self.spec.rejoin_argv if rejoin else ())]
        if self.log_path is not None:
            self.log_path.parent.mkdir(parents=True, exist_ok=True)
            self._log = open(self.log_path, "a", encoding="utf-8", buffering=1)  # noqa: SIM115
            self._log.write(f"--- {time.strftime('%H:%M:%S')} start: {' '.join(argv)}\n")
        self.ready.clear()
        self.ready_at = None
        self.returncode = None
        self.started_at = time.monotonic()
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
        if self.cpus:
            # before the child starts any thread (Zenoh's start when it opens its session):
            # every thread it creates inherits the set
            try:
                os.sched_setaffinity(self.popen.pid, self.cpus)
            except OSError:  # gone already, or CPUs not ours: it runs anywhere
                pass
        self._reader = threading.Thread(
            target=self._read, args=(self.popen,), name=f"stdout-{self.role}", daemon=True
        )
        self._reader.start()

    def _read(self, popen: subprocess.Popen) -> None:
        assert popen.stdout is not None
        for line in popen.stdout:
            line = line.rstrip("\n")
            if line.startswith("READY") and not self.ready.is_set():
                self.ready_at = time.monotonic()
                self.ready.set()
            if self._log is not None and not self._log.closed:
                try:
                    self._log.write(f"stdout: {line}\n")
                except ValueError:  # closed meanwhile
                    pass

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
        wall = time.monotonic() - (self.started_at or time.monotonic())
        self.exits.append({"pid": pid, "code": code, "wall_s": round(wall, 3), "cpu_s": cpu})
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
        try:
            os.killpg(self.popen.pid, sig)
        except (ProcessLookupError, PermissionError):
            pass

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
            "exit_code": self.returncode,
            "exits": self.exits,
            "restarts": self.restarts,
            "gave_up": self.gave_up,
            "cpu_s": round(self.cpu_s, 3),
            "cpus": None if self.cpus is None else sorted(self.cpus),
            "log": None if self.log_path is None else str(self.log_path),
        }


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

    def alive(self) -> list[ManagedProcess]:
        return [p for p in self.procs if p.poll() is None and p.popen is not None]

    def stop(
        self,
        procs: Sequence[ManagedProcess] | None = None,
        *,
        grace_s: float = STOP_GRACE_S,
        last: Sequence[ManagedProcess] = (),
        last_grace_s: float = ROUTER_GRACE_S,
        abort: threading.Event | None = None,
    ) -> None:
        """SIGINT to ``procs`` (default: all but ``last``), SIGKILL after grace_s (at once when
        ``abort`` is set, e.g. by a Ctrl-C during a long grace); then the same for ``last``
        (the router). Reaps everything."""
        first = [p for p in (procs if procs is not None else self.procs) if p not in last]
        for batch, grace in ((first, grace_s), (list(last), last_grace_s)):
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


class Restarter:
    """Applies a RestartPolicy to the processes of one group (``platoon run``, ``platoon
    agents``): ``exited(proc)`` schedules a restart or gives up; ``due()`` starts the due ones."""

    def __init__(
        self,
        policy: RestartPolicy,
        on_restart: Callable[[ManagedProcess, dict[str, Any]], None] | None = None,
    ) -> None:
        self.policy = policy
        self.on_restart = on_restart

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

    def due(self, procs: Sequence[ManagedProcess]) -> list[ManagedProcess]:
        now = time.monotonic()
        started = []
        for p in procs:
            if p.restart_due is not None and now >= p.restart_due:
                p.restart_due = None
                p.start(rejoin=True)
                entry = p.restarts[-1]
                entry["pid"] = p.pid
                entry["at"] = time.strftime("%Y-%m-%dT%H:%M:%S")
                log.info("%s restarted (pid %d, --rejoin)", p.role, p.pid)
                if self.on_restart is not None:
                    self.on_restart(p, entry)
                started.append(p)
        return started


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


# ---------------------------------------------------------------------------------------------
# The check against the in-process simulation

STATE_FIELDS = (
    "vnf_p",
    "vnf_R",
    "vnf_s",
    "vnf_s_dot",
    "vnf_w",
    "vnf_u_LI",
    "vnf_theta",
    "uav_p",
    "uav_R",
    "uav_p_dot",
    "uav_f_t",
)
OTHER_FIELDS = ("f_t_dot", "omega_B", "h", "e", "v_side", "alpha", "beta", "airspeed")


def compare_recordings(dist, ref, tolerance: float = CHECK_TOLERANCE) -> dict[str, Any]:
    """Max abs difference of every state of every UAV and VNF at every recorded tick between a
    distributed recording and the in-process one (both tools.recording.Recording).

    ``max_abs_diff`` is over STATE_FIELDS (VNF and airframe states); ``fields`` has each field's
    own maximum, the commands and derived signals included. Passes when both have the same ticks
    and ``max_abs_diff <= tolerance``.
    """
    same_ticks = dist.n_rows == ref.n_rows and bool(np.array_equal(dist.tick, ref.tick))
    n = min(dist.n_rows, ref.n_rows)
    per_field: dict[str, float] = {}
    worst_tick: dict[str, int] = {}
    for name in STATE_FIELDS + OTHER_FIELDS:
        a = np.asarray(getattr(dist, name))[:n]
        b = np.asarray(getattr(ref, name))[:n]
        if a.shape != b.shape:
            per_field[name] = float("inf")
            continue
        d = np.abs(a - b)
        d = np.where(np.isnan(a) & np.isnan(b), 0.0, d)
        d = np.where(np.isnan(d), np.inf, d)
        per_field[name] = float(d.max()) if d.size else 0.0
        if d.size:
            worst_tick[name] = int(np.asarray(dist.tick)[np.unravel_index(d.argmax(), d.shape)[0]])
    state_max = max(per_field[f] for f in STATE_FIELDS)
    worst = max(STATE_FIELDS, key=lambda f: per_field[f])
    return {
        "max_abs_diff": state_max,
        "tolerance": tolerance,
        "passed": bool(same_ticks and state_max <= tolerance),
        "ticks_compared": int(n),
        "ticks_distributed": int(dist.n_rows),
        "ticks_simulation": int(ref.n_rows),
        "worst_field": worst,
        "worst_tick": worst_tick.get(worst),
        "max_abs_diff_all_fields": max(per_field.values()),
        "fields": per_field,
    }


def check_against_sim(out: Path, scenario, faults=None) -> dict[str, Any]:
    """Run the in-process simulation of ``scenario`` (with the same link ``faults``) and compare
    it with the run folder's time series; stores the result in metrics.json
    (``check_against_sim``) and returns it. Process faults have no simulated counterpart."""
    from platoon.model.faults import NO_FAULTS
    from platoon.tools.metrics import write_metrics
    from platoon.tools.simulation import run as simulate
    from platoon.tools.timeseries import read_timeseries

    dist = read_timeseries(out / "timeseries.parquet")
    t0 = time.perf_counter()
    ref = simulate(
        scenario, record=True, stop_on_divergence=False, faults=faults or NO_FAULTS
    ).recording
    result = compare_recordings(dist, ref)
    result["simulation_wall_s"] = round(time.perf_counter() - t0, 3)
    path = out / "metrics.json"
    metrics = json.loads(path.read_text()) if path.exists() else {}
    metrics["check_against_sim"] = _json_safe(result)
    write_metrics(path, metrics)
    return result


def _json_safe(x):
    if isinstance(x, dict):
        return {k: _json_safe(v) for k, v in x.items()}
    if isinstance(x, float) and not np.isfinite(x):
        return None
    return x


# ---------------------------------------------------------------------------------------------
# platoon run


@dataclass(frozen=True, slots=True, kw_only=True)
class RunConfig:
    """Everything ``platoon run`` was asked."""

    scenario: str  # name or path, as given (every role loads it with the same overrides)
    overrides: tuple[str, ...] = ()
    agents: int | None = None  # overrides n_uavs
    pace: str = "max"
    out: Path | None = None
    connect: str | None = None  # an external router; None: start one
    deadline_ms: float | None = None
    check_against_sim: bool = False
    quiet: bool = False
    plots: bool = True
    run_id: str | None = None
    restart: RestartPolicy = field(default_factory=RestartPolicy)
    start_timeout_s: float = 120.0
    end_timeout_s: float = 300.0  # world ended -> recorder done
    max_wall_s: float | None = None  # give up (status 1) after this long
    role_log_level: str = "INFO"
    faults: str | None = None  # a faults file (name or path): link faults to every role,
    #                            process faults executed by the supervisor
    monitor: bool = True  # start the Rerun monitor (monitor.rrd in the run folder)
    pin: bool = True  # each role on one CPU, spread round-robin (module docstring, "CPUs")
    web: bool = False  # the monitor serves the web viewer on 127.0.0.1
    operator: str = "script"  # script | trace:FILE | keyboard | gamepad


def prepare_kernel() -> None:
    """Fill numba's cache of the agents' compiled tick (agent/kernel.py) before they start, so
    that they load it instead of each compiling it at once."""
    from platoon.agent import core

    took = core.compile_all()
    if took > 1.0:
        log.info("compiled the agents' kernel in %.1f s (cached for later runs)", took)


def make_run_id(name: str) -> str:
    """``<scenario name>-<6 hex>``, one key chunk ([A-Za-z0-9_-])."""
    base = re.sub(r"[^A-Za-z0-9_-]+", "-", name).strip("-") or "run"
    return f"{base[:40]}-{secrets.token_hex(3)}"


class Supervisor:
    """One ``platoon run``: see the module docstring. ``run()`` returns the exit status."""

    def __init__(self, config: RunConfig) -> None:
        from platoon.model.scenario import load_scenario

        self.config = config
        sets = list(config.overrides)
        if config.agents is not None:
            sets.append(f"n_uavs={int(config.agents)}")
        self.sets = tuple(sets)
        self.scenario = load_scenario(config.scenario, self.sets)  # ScenarioError on bad input
        from platoon.common.roles import faults_for

        self.faults, self.faults_path = faults_for(self.scenario, config.faults)
        self.pending_faults = list(self.faults.processes) if self.faults else []
        self.fault_log: list[dict[str, Any]] = []
        self.no_restart: set[str] = set()  # roles a fault killed for good (the leader)
        self.monitor: ManagedProcess | None = None
        self.run_id = config.run_id or make_run_id(self.scenario.name)
        self.out = Path(config.out) if config.out else _default_out(self.scenario.name)
        self.log_dir = self.out / "logs"
        self.group = ProcessGroup()
        self.stop = StopSignal()
        self.env = child_env()
        self.endpoint: str | None = config.connect
        self.router: ManagedProcess | None = None
        self.recorder: ManagedProcess | None = None
        self.world: ManagedProcess | None = None
        self.leader: ManagedProcess | None = None
        self.agents: list[ManagedProcess] = []
        self.bus = None
        self._events_pub = None
        self._tick_sub = None
        self._events_sub = None
        self.end_seen = False
        self.deadline_misses = 0
        self.overload: str | None = None  # the world's overload warning, if it gave one
        self.last_tick = -1
        self.status = "starting"
        self.started_wall = time.time()
        self.result: dict[str, Any] = {}
        self._cpus = sorted(os.sched_getaffinity(0)) if config.pin else []
        self._spawned = 0

    # --- specs
    def _common(self) -> list[str]:
        args = ["--scenario", self.config.scenario]
        for s in self.sets:
            args += ["--set", s]
        return args + ["--run", self.run_id, "--connect", self.endpoint or ""]

    def _spawn(self, spec: ProcessSpec) -> ManagedProcess:
        proc = self.group.add(ManagedProcess(spec, self.log_dir, self.env))
        if len(self._cpus) > 1:  # the next CPU, round-robin in start order
            proc.cpus = frozenset({self._cpus[self._spawned % len(self._cpus)]})
        self._spawned += 1
        proc.start()
        return proc

    def _faults_args(self) -> list[str]:
        return ["--faults", str(self.faults_path)] if self.faults_path else []

    def _live_operator(self) -> bool:
        return self.config.operator in ("keyboard", "gamepad")

    def _operator_args(self) -> list[str]:
        op = self.config.operator
        if op == "script" or op.startswith("trace:"):
            return []  # the trace is in the overrides every role sees
        if not sys.stdin.isatty():
            raise ValueError(f"--operator {op} needs a terminal")
        return ["--operator", op, "--record", str(self.out / "operator_trace.csv"),
                "--tty", os.ttyname(sys.stdin.fileno())]  # fmt: skip

    # --- process faults (model/faults.py ProcessFault), executed at the world's tick
    def _process_faults(self) -> None:
        if not self.pending_faults or self.last_tick < 0:
            return
        t = self.last_tick * self.scenario.dt
        for fault in [f for f in self.pending_faults if f.at <= t]:
            self.pending_faults.remove(fault)
            proc = self.leader if fault.target == "leader" else self._agent(fault.target)
            if proc is None or proc.pid is None:
                log.warning("fault %s: no running %s", fault.kind, fault.target)
                continue
            entry = {"kind": fault.kind, "target": fault.target, "at_s": round(t, 3),
                     "pid": proc.pid, "duration_s": fault.duration}  # fmt: skip
            log.info("fault: %s %s at t = %.2f s", fault.kind, fault.target, t)
            if fault.kind == "kill":
                if fault.target == "leader":
                    self.no_restart.add("leader")  # a killed operator station stays down
                proc.signal(signal.SIGKILL)
            elif fault.kind == "freeze":
                proc.signal(signal.SIGSTOP)
                threading.Timer(fault.duration, proc.signal, args=(signal.SIGCONT,)).start()
            elif fault.kind == "slow":  # stopped for slow_ms of every 50 ms: it misses deadlines
                threading.Thread(target=_slow_down, args=(proc, fault), daemon=True).start()
            self.fault_log.append(entry)
            self._publish_event("fault", f"{fault.kind} {fault.target} at t={t:.2f} s")

    def _agent(self, target: str) -> ManagedProcess | None:
        j = int(target.split("/")[1])
        return self.agents[j - 1] if 1 <= j <= len(self.agents) else None

    def _publish_event(self, kind: str, detail: str) -> None:
        if self._events_pub is None:
            return
        from platoon.common import wire

        tick = max(self.last_tick, 0)
        ev = wire.EventMsg(tick=tick, t=tick * self.scenario.dt, source="supervisor",
                           kind=kind, detail=detail)  # fmt: skip
        try:
            self._events_pub.put(wire.encode(ev))
        except Exception:  # the bus may be closing; the fault is logged anyway
            log.debug("could not publish the %s event", kind, exc_info=True)

    # --- the run
    def run(self) -> int:
        self.out.mkdir(parents=True, exist_ok=True)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        handler = logging.FileHandler(self.log_dir / "supervisor.log", encoding="utf-8")
        handler.setFormatter(logging.Formatter("%(asctime)s %(name)s %(levelname)s %(message)s"))
        logging.getLogger("platoon").addHandler(handler)
        self.stop.install()
        try:
            code = self._run()
        except Exception:
            log.exception("supervisor failed")
            code = 1
        finally:
            self._close_bus()
            self._stop_all()
            self.stop.restore()
            self._write_processes(code_hint=None)
            logging.getLogger("platoon").removeHandler(handler)
            handler.close()
        if self.stop.signum is not None:
            code = 128 + self.stop.signum
        self._write_processes(code_hint=code)
        return code

    def _stop_all(self) -> None:
        """Stop everything, the recorder last among the roles, so that it writes the run folder
        with the machine to itself. On Ctrl-C / SIGTERM within STOP_BOUND_S: the recorder gets
        what the others leave of it before the router's grace (writing took 2 s, and was
        SIGKILLed, when every process stopped at once on 2 loaded cores). After a failure it is
        given RECORDER_WRITE_S to write what it has (a partial run folder, metrics
        ``distributed.complete`` false)."""
        rec = self.recorder
        if rec is not None and rec.running:
            t0 = time.monotonic()
            others = [p for p in self.group.procs if p not in (rec, self.router)]
            self.group.stop(others)
            if self.stop.signum is None:
                self.group.stop([rec], grace_s=RECORDER_WRITE_S, abort=self.stop.event)
            else:
                left = STOP_BOUND_S - (time.monotonic() - t0) - ROUTER_GRACE_S - STOP_MARGIN_S
                self.group.stop([rec], grace_s=max(left, STOP_MARGIN_S))
        self.group.stop(last=[self.router] if self.router else ())

    def _run(self) -> int:
        cfg, sc = self.config, self.scenario
        stop = self.stop.event
        log.info(
            "run %s: %s, %d UAVs, %d ticks, %s, pace %s -> %s",
            self.run_id,
            sc.name,
            sc.n_uavs,
            sc.n_ticks,
            sc.information.pattern,
            cfg.pace,
            self.out,
        )
        prepare_kernel()
        if self.endpoint is None:
            from platoon.common.router import free_port

            self.endpoint = f"tcp/127.0.0.1:{free_port()}"
            self.router = self._spawn(
                ProcessSpec(
                    role="router",
                    argv=(
                        "platoon.common.router",
                        "--listen",
                        self.endpoint,
                        "--log-level",
                        "WARNING",
                    ),
                )
            )
            if wait_ready([self.router], 20.0, stop):
                return self._fail("the router did not start")
        self._open_bus()
        if stop.is_set():
            return 1
        self.recorder = self._spawn(
            ProcessSpec(
                role="recorder",
                argv=(
                    "platoon.tools.recorder",
                    *self._common(),
                    "--out",
                    str(self.out),
                    "--serve-cache",
                    *(() if cfg.plots else ("--no-plots",)),
                    "--log-level",
                    cfg.role_log_level,
                ),
            )
        )
        if wait_ready([self.recorder], 60.0, stop):
            return self._fail("the recorder did not start")
        level = ("--log-level", cfg.role_log_level)
        if cfg.monitor:
            web = ("--web",) if cfg.web else ()
            self.monitor = self._spawn(
                ProcessSpec(
                    role="monitor",
                    argv=("platoon.monitor", *self._common(), "--out", str(self.out), *web, *level),
                    restart=True,
                )
            )
            if wait_ready([self.monitor], 60.0, stop):
                return self._fail("the monitor did not start")
        self.leader = self._spawn(
            ProcessSpec(
                role="leader",
                argv=(
                    "platoon.leader",
                    *self._common(),
                    "--pace",
                    cfg.pace,
                    *self._operator_args(),
                    *level,
                ),
                restart=not self._live_operator(),
            )
        )
        for j in range(1, sc.n_uavs + 1):
            self.agents.append(
                self._spawn(
                    ProcessSpec(
                        role=f"agent/{j}",
                        argv=(
                            "platoon.agent",
                            *self._common(),
                            "--id",
                            str(j),
                            "--pace",
                            cfg.pace,
                            *self._faults_args(),
                            *level,
                        ),
                        restart=True,
                        rejoin_argv=("--rejoin",),
                    )
                )
            )
        world_args = [*self._common(), "--pace", cfg.pace, "--start-timeout"]
        world_args.append(f"{cfg.start_timeout_s:g}")
        if cfg.deadline_ms is not None:
            world_args += ["--deadline-ms", f"{cfg.deadline_ms:g}"]
        world_args += self._faults_args()
        self.world = self._spawn(
            ProcessSpec(role="world", argv=("platoon.world", *world_args, *level))
        )
        missing = wait_ready([self.leader, *self.agents, self.world], cfg.start_timeout_s, stop)
        if stop.is_set():
            return 1
        if missing:
            return self._fail(_not_ready(missing, cfg.start_timeout_s))
        log.info("all %d processes ready", len(self.group.procs))
        self.status = "running"
        return self._supervise()

    def _supervise(self) -> int:
        from tqdm import tqdm
        from tqdm.contrib.logging import logging_redirect_tqdm

        cfg, sc = self.config, self.scenario
        stop = self.stop.event
        restarter = Restarter(cfg.restart, self._announce_restart)
        restartable = [self.leader, *self.agents, *([self.monitor] if self.monitor else [])]
        t_start = time.monotonic()
        world_done_at: float | None = None
        with (
            tqdm(
                total=sc.n_ticks + 1,
                desc=f"{sc.name} ({sc.n_uavs} UAVs, {sc.information.pattern})",
                unit="tick",
                disable=cfg.quiet,
                mininterval=0.5,
                file=sys.stderr,
            ) as bar,
            logging_redirect_tqdm(),
        ):
            while not stop.is_set():
                self._progress(bar)
                self._events()
                self._process_faults()
                rc = self.router.poll() if self.router else None
                if rc is not None:
                    return self._fail(f"the router exited {rc}")
                rc = self.recorder.poll()
                if rc is not None:
                    if world_done_at is None:
                        return self._fail(f"the recorder exited {rc} before the world ended")
                    if rc != 0:
                        return self._fail(f"the recorder exited {rc}")
                    self.status = "done"
                    break
                if world_done_at is None:
                    rc = self.world.poll()
                    if rc is not None:
                        if rc != 0:
                            return self._fail(f"the world exited {rc}")
                        self._wait_end(1.0)
                        if not self.end_seen:
                            return self._fail("the world exited without its end event")
                        world_done_at = time.monotonic()
                        self.status = "ending"
                        bar.update(bar.total - bar.n)
                        log.info("the world ended; waiting for the recorder")
                    else:
                        for p in restartable:
                            if p.role in self.no_restart:
                                continue
                            if p.restart_due is None and p.popen is not None and p.running:
                                code = p.poll()
                                if code is not None:
                                    restarter.exited(p, code)
                        restarter.due(restartable)
                elif time.monotonic() - world_done_at > cfg.end_timeout_s:
                    return self._fail(f"the recorder did not finish in {cfg.end_timeout_s:g} s")
                if cfg.max_wall_s is not None and time.monotonic() - t_start > cfg.max_wall_s:
                    return self._fail(f"the run took longer than {cfg.max_wall_s:g} s")
                self._pause(SUPERVISE_PERIOD_S, bar)
        if stop.is_set():
            return 1
        # Done: the leader and agents leave on the end event; give them a moment.
        if self.monitor is not None:  # at pace max the monitor lags: let it finish its file
            end = time.monotonic() + cfg.end_timeout_s
            while self.monitor.poll() is None and time.monotonic() < end and not stop.is_set():
                time.sleep(0.1)
            self._merge_monitor_metrics()
        others = [p for p in (self.leader, *self.agents) if p is not None]
        deadline = time.monotonic() + 3.0
        while time.monotonic() < deadline and any(p.poll() is None for p in others):
            time.sleep(0.05)
        lingering = [p for p in others if p.poll() is None]
        if lingering:
            log.info("stopping %d processes still running: %s", len(lingering), _roles(lingering))
            self.group.stop(lingering)
        failed = [p for p in others if p.gave_up and p.role not in self.no_restart]
        self._write_fault_log()
        return 1 if failed else 0

    def _merge_monitor_metrics(self) -> None:
        """metrics.json gets the monitor's own figures (lag, cost per tick) under ``monitor``."""
        path, mon = self.out / "metrics.json", self.out / "monitor.json"
        if not (path.exists() and mon.exists()):
            return
        metrics = json.loads(path.read_text())
        metrics["monitor"] = json.loads(mon.read_text())
        path.write_text(json.dumps(metrics, indent=2) + "\n")

    def _write_fault_log(self) -> None:
        if self.faults_path is None:
            return
        shutil.copyfile(self.faults_path, self.out / "faults.toml")
        path = self.out / "metrics.json"
        if path.exists():
            metrics = json.loads(path.read_text())
            metrics["process_faults"] = self.fault_log
            path.write_text(json.dumps(metrics, indent=2) + "\n")

    def _events(self) -> None:
        """Watch the run's events: the world's end, deadline misses (counted), overload (the
        world's warning that live agents cannot keep the pace: shown, and kept for the summary)."""
        sub = self._events_sub
        if sub is None:
            return
        from platoon.common import wire

        for sample in sub.drain():
            try:
                ev = wire.decode(sample.payload, wire.EventMsg)
            except wire.DecodeError:
                continue
            if ev.kind == "end" and ev.source == "world":
                self.end_seen = True
            elif ev.kind == "deadline-miss":
                self.deadline_misses += 1
                if self.deadline_misses <= 3 or self.deadline_misses % 1000 == 0:
                    log.info("deadline miss #%d: %s", self.deadline_misses, ev.detail)
            elif ev.kind == "overload" and self.overload is None:
                self.overload = f"tick {ev.tick}: {ev.detail}"
                log.warning("overload at %s", self.overload)

    def _progress(self, bar) -> None:
        sub = self._tick_sub
        if sub is None:
            return
        samples = sub.drain()
        if samples:
            self._take_tick(samples[-1], bar)

    def _take_tick(self, sample, bar) -> None:
        """The world's tick message ``sample`` moves ``last_tick`` (and the bar) on."""
        from platoon.common import wire

        try:
            msg = wire.decode(sample.payload)
        except wire.DecodeError:
            return
        k = getattr(msg, "tick", None)
        if isinstance(k, int) and k > self.last_tick:
            self.last_tick = k
            bar.update(min(k + 1, bar.total) - bar.n)

    def _fault_near(self) -> bool:
        t = max(self.last_tick, 0) * self.scenario.dt
        return any(f.at - t <= FAULT_WATCH_S for f in self.pending_faults)

    def _pause(self, period: float, bar) -> None:
        """Pause the supervision loop for ``period`` s. With a process fault near, wait on the
        world's tick messages meanwhile and execute the fault as soon as its tick is seen."""
        sub = self._tick_sub
        if sub is None or not self._fault_near():
            time.sleep(period)
            return
        end = time.monotonic() + period
        while self.pending_faults and (left := end - time.monotonic()) > 0:
            sample = sub.recv(timeout=left)
            if sample is None:
                break
            self._take_tick(sample, bar)
            self._process_faults()
        left = end - time.monotonic()
        if left > 0:
            time.sleep(left)

    def _wait_end(self, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while not self.end_seen and time.monotonic() < deadline:
            self._events()
            time.sleep(0.02)

    def _announce_restart(self, proc: ManagedProcess, entry: dict[str, Any]) -> None:
        if self._events_pub is None:
            return
        from platoon.common import wire

        n = len(proc.restarts)
        detail = (
            f"{proc.role} exited {entry['after_exit']}; restart {n} of at most "
            f"{self.config.restart.max_restarts} after {entry['delay_s']:.2f} s, pid {proc.pid}, "
            "--rejoin"
        )
        msg = wire.EventMsg(
            tick=max(self.last_tick, 0),
            t=max(self.last_tick, 0) * self.scenario.dt,
            source="supervisor",
            kind="restart",
            detail=detail,
        )
        try:
            self._events_pub.put(wire.encode(msg))
        except Exception as exc:  # the event is informative; never fail the run for it
            log.warning("cannot publish the restart event: %s", exc)

    def _open_bus(self) -> None:
        from platoon.common import keys
        from platoon.common.roles import world_tick_key
        from platoon.common.zenoh_bus import ZenohBus

        self.bus = ZenohBus(self.endpoint, open_timeout=20.0)
        self._tick_sub = self.bus.subscribe(world_tick_key(self.run_id))
        self._events_sub = self.bus.subscribe(keys.events(self.run_id))
        self._events_pub = self.bus.publisher(keys.events(self.run_id))
        self.bus.liveliness_token(keys.alive(self.run_id, "supervisor"))

    def _close_bus(self) -> None:
        bus, self.bus = self.bus, None
        self._tick_sub = self._events_pub = self._events_sub = None
        if bus is not None:
            bus.close()

    def _fail(self, why: str) -> int:
        log.error("%s", why)
        self.status = f"failed: {why}"
        return 1

    def _write_processes(self, code_hint: int | None) -> None:
        if not self.out.exists():
            return
        doc = {
            "run": self.run_id,
            "scenario": self.scenario.name,
            "n_uavs": self.scenario.n_uavs,
            "pattern": self.scenario.information.pattern,
            "pace": self.config.pace,
            "router": self.endpoint,
            "router_embedded": self.router is not None,
            "status": self.status,
            "stopped_by": None
            if self.stop.signum is None
            else signal.Signals(self.stop.signum).name,
            "exit_code": code_hint,
            "restart_policy": {
                "max_restarts": self.config.restart.max_restarts,
                "backoff_s": self.config.restart.backoff_s,
                "factor": self.config.restart.factor,
                "max_backoff_s": self.config.restart.max_backoff_s,
            },
            "processes": [p.summary() for p in self.group.procs],
        }
        (self.out / "processes.json").write_text(json.dumps(doc, indent=2) + "\n")


def _slow_down(proc: ManagedProcess, fault) -> None:
    """A ``slow`` fault: the process is stopped for slow_ms of every 50 ms for the duration."""
    end = time.monotonic() + fault.duration
    pause = min(fault.slow_ms, 45.0) / 1000.0
    while time.monotonic() < end and proc.running:
        proc.signal(signal.SIGSTOP)
        time.sleep(pause)
        proc.signal(signal.SIGCONT)
        time.sleep(0.05 - pause)


def _not_ready(missing: Sequence[ManagedProcess], timeout: float) -> str:
    """Why the run did not start: a role that exited (with its log's last line: a bad argument,
    a traceback), or the roles still not READY after ``timeout`` s."""
    exited = [p for p in missing if p.returncode is not None]
    if not exited:
        return f"not ready within {timeout:g} s: {_roles(missing)}"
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


def _roles(procs: Sequence[ManagedProcess]) -> str:
    names = [p.role for p in procs]
    return ", ".join(names[:8]) + (f" (+{len(names) - 8})" if len(names) > 8 else "")


def _default_out(name: str) -> Path:
    return Path("runs") / f"{name}-dist-{time.strftime('%Y%m%d-%H%M%S')}"


def run_supervised(config: RunConfig) -> tuple[int, Supervisor]:
    """Run one distributed run (and its check); returns (exit status, the supervisor)."""
    sup = Supervisor(config)
    code = sup.run()
    metrics_path = sup.out / "metrics.json"
    if code == 0 and config.check_against_sim:
        if sup.faults is not None and sup.faults.processes:
            raise ValueError("--check-against-sim: process faults have no simulated counterpart")
        result = check_against_sim(sup.out, sup.scenario, sup.faults)
        sup.result["check_against_sim"] = result
        if not result["passed"]:
            code = 1
    if metrics_path.exists():
        sup.result["metrics"] = json.loads(metrics_path.read_text())
    return code, sup


def summary_lines(code: int, sup: Supervisor) -> list[str]:
    """The final summary printed by ``platoon run``."""
    m = sup.result.get("metrics") or {}
    d = m.get("distributed") or {}
    lat = d.get("tick_latency_ms") or {}
    lines = [f"run folder: {sup.out}  (run {sup.run_id}, status {sup.status})"]
    if m:
        man, fin = m.get("manoeuvres") or {}, m.get("final") or {}
        lines.append(
            f"diverged={m.get('diverged')}  real-time factor {_f(d.get('real_time_factor'))}x  "
            f"tick latency p50 {_f(lat.get('p50'))} ms p99 {_f(lat.get('p99'))} ms  "
            f"deadline misses {d.get('deadline_misses')}  "
            f"restarts {sum(len(p.restarts) for p in sup.group.procs)}"
        )
        lines.append(
            f"manoeuvres h_max={_f(man.get('h_max'))} e_max={_f(man.get('e_max'))}  "
            f"final h_max={_f(fin.get('h_max'))} e_max={_f(fin.get('e_max'))} m"
        )
    if sup.overload is not None:
        lines.append(f"overload at {sup.overload}")
    chk = sup.result.get("check_against_sim")
    if chk is not None:
        lines.append(
            f"check against sim: max |diff| {chk['max_abs_diff']:.3g} over "
            f"{chk['ticks_compared']} ticks ({chk['worst_field']}) -> "
            f"{'PASS' if chk['passed'] else 'FAIL'} (tolerance {chk['tolerance']:g})"
        )
    return lines


def _f(x) -> str:
    return "n/a" if x is None else f"{x:.3g}"


def add_run_arguments(p) -> None:
    """The ``platoon run`` options (tools/cli.py)."""
    p.add_argument("scenario", help="shipped scenario name or path to a scenario TOML file")
    p.add_argument("--agents", type=int, metavar="N", help="number of agents (sets n_uavs)")
    p.add_argument(
        "--pace",
        default=None,
        help="max (as fast as possible), realtime, or a multiple of real time such as 2x",
    )
    p.add_argument("--out", help="run folder (default: runs/<name>-dist-<timestamp>)")
    p.add_argument(
        "--connect", metavar="ENDPOINT", help="join this Zenoh router instead of starting one"
    )
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument(
        "--check-against-sim",
        action="store_true",
        help="compare every recorded state with the in-process simulation (pass: <= 1e-9)",
    )
    p.add_argument("--deadline-ms", type=float, metavar="MS", help="the world's command deadline")
    p.add_argument("--run-id", help="run id (default: <name>-<random>)")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument("--max-restarts", type=int, default=RestartPolicy().max_restarts)
    p.add_argument("--start-timeout", type=float, default=120.0, metavar="S")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.add_argument(
        "--faults",
        metavar="FAULTS",
        help="fault scenario (a shipped name from model/fault_plans or a TOML path): link faults "
        "for every role, process faults (kill, freeze, slow) executed by the supervisor",
    )
    p.add_argument("--no-monitor", action="store_true", help="do not start the Rerun monitor")
    p.add_argument(
        "--no-pin",
        action="store_true",
        help="let every process run on any CPU (default: each on one, round-robin)",
    )
    p.add_argument("--web", action="store_true", help="the monitor serves the web viewer")
    p.add_argument(
        "--operator",
        default="script",
        metavar="KIND",
        help="script (the scenario's mission), trace:FILE, keyboard or gamepad (a person in "
        "the loop: the pace defaults to realtime)",
    )


def config_from_args(args) -> RunConfig:
    from platoon.leader.__main__ import operator_arg, trace_overrides

    kind, trace = operator_arg(args.operator)  # argparse.ArgumentTypeError on a bad value
    live = kind in ("keyboard", "gamepad")
    overrides = tuple(args.set or ())
    if trace:
        overrides += tuple(trace_overrides(str(Path(trace).resolve())))
    return RunConfig(
        scenario=args.scenario,
        overrides=overrides,
        agents=args.agents,
        pace=args.pace or ("realtime" if live else "max"),
        out=Path(args.out) if args.out else None,
        connect=args.connect,
        deadline_ms=args.deadline_ms,
        check_against_sim=args.check_against_sim,
        quiet=args.quiet,
        plots=not args.no_plots,
        run_id=args.run_id,
        restart=RestartPolicy(max_restarts=args.max_restarts),
        start_timeout_s=args.start_timeout,
        faults=args.faults,
        monitor=not args.no_monitor,
        pin=not args.no_pin,
        web=args.web,
        operator=args.operator,
    )


def cmd_run(args) -> int:
    """``platoon run``."""
    from platoon.common.keys import check_run
    from platoon.model.scenario import ScenarioError

    if args.agents is not None and args.agents < 1:
        print("platoon run: --agents must be >= 1", file=sys.stderr)
        return 2
    if args.pace is not None and not _valid_pace(args.pace):
        print(
            f"platoon run: --pace must be max, realtime or Nx, got {args.pace!r}", file=sys.stderr
        )
        return 2
    for flag, value, least in (
        ("--deadline-ms", args.deadline_ms, None),
        ("--start-timeout", args.start_timeout, None),
        ("--max-restarts", args.max_restarts, 0),
    ):
        if value is None:
            continue
        if not math.isfinite(value) or (value <= 0 if least is None else value < least):
            need = "> 0" if least is None else f">= {least}"
            print(f"platoon run: {flag} must be {need}, got {value:g}", file=sys.stderr)
            return 2
    try:
        if args.run_id:
            check_run(args.run_id)
        code, sup = run_supervised(config_from_args(args))
    except (ScenarioError, ValueError, argparse.ArgumentTypeError) as err:
        print(f"platoon run: {err}", file=sys.stderr)
        return 2
    for line in summary_lines(code, sup):
        print(line)
    return code


def _valid_pace(pace: str) -> bool:
    if pace in ("max", "realtime"):
        return True
    m = re.fullmatch(r"(\d+(\.\d*)?|\.\d+)x", pace)
    return m is not None and float(pace[:-1]) > 0
