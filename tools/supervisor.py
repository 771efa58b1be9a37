"""The supervisor: ``platoon run SCENARIO`` starts a distributed run as OS processes and writes
the same run folder as ``platoon sim`` (docs/DISTRIBUTED.md).

Processes (tools/processes.py), each ``sys.executable -m <module>`` in its own process group,
stdout read for the ``READY`` line, stderr to ``<out>/logs/<role>.log``, in start order:

    router      python -m platoon.common.router --listen tcp/127.0.0.1:<free port>
                (not with --connect)
    recorder    python -m platoon.tools.recorder ... --serve-cache   (writes the run folder;
                serves the last-value cache a restarted agent rejoins from)
    monitor     python -m platoon.monitor ...   (not with --no-monitor)
    leader      python -m platoon.leader ...
    agent j     python -m platoon.agent ... --id j        (j = 1..N)
    world       python -m platoon.world ... --pace P      (waits for the agents' and leader's
                tokens)

The router and the recorder are started (and READY) before the others, so that nothing of tick 0
goes unrecorded. A tqdm bar follows the world's TickMsg. The run ends when the world exits 0
(after its ``end`` event) and the recorder has written the folder; then the leader and agents are
given a moment to leave, and are stopped otherwise.

Failures: an agent (or the leader, or the monitor) that exits non-zero (or by a signal) while
the world runs is restarted, an agent with ``--rejoin`` (policy on-failure: at most
``RestartPolicy.max_restarts`` restarts, exponential backoff), each restart an EventMsg
``restart`` on ``platoon/<run>/events`` and an entry in ``processes.json``. A restarted agent
becomes the warm spare kept from the start of the run on (tools/spare.py): its outage is the
rejoin, not a cold start. A crash of the router, world or recorder ends the run with status 1.

Judged at the tick: the recorder's verdict on ``recorder/verdict`` (a tick's |h| or |e| beyond
the limit, or a VNF speed at or below zero, tools/recorder.LimitWatch) ends the run there
through the world's end request; the outcome is the folder's judgement. ``--no-record``
(``RunConfig.record`` False) starts no recorder: the run is done once the world has ended, and
metrics.json (``recorded`` false) holds the world's end summary and its outcome (done, or
stopped at its last tick).

Process faults of a faults file (tools/process_faults.py) are executed at the world's tick: with
one due within ``FAULT_WATCH_S`` of simulated time, the loop waits on the world's tick messages
instead of pausing, so that the fault lands on its tick rather than up to a pause later.

CPUs (``RunConfig.pin``, default on; ``--no-pin``): each process runs on one CPU, assigned
round-robin in start order over the CPUs the supervisor may use (its restarts keep it); see
tools/processes.py. Static placement cannot move away from other load on a CPU, so on a machine
busy with other work ``--no-pin`` can be faster. Off with a single CPU.

Stopping: on SIGINT or SIGTERM every process group gets SIGINT, the recorder after the other
roles and the router last, and whatever is left after ``STOP_GRACE_S`` gets SIGKILL; everything
is reaped within ``STOP_BOUND_S`` (5 s).

``--check-against-sim`` (tools/check_sim.py) then compares every recorded state with the
in-process simulation of the same scenario.
"""

from __future__ import annotations

import json
import logging
import os
import re
import secrets
import shutil
import signal
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from platoon.common import keys, wire
from platoon.common.bus import SUBSCRIPTION_BUDGET, Sample
from platoon.common.command_line import faults_for
from platoon.common.credentials import load_credentials, make_run_credentials, role_file
from platoon.common.link_guard import NOT_OWNER
from platoon.common.roles import (
    DIVERGED_EXIT,
    END_REQUEST,
    LIMIT_VERDICT,
    OUTCOME_EXIT,
    OUTCOME_TEXT,
    VNF_SPEED_VERDICT,
    recorder_verdict_key,
    world_end_key,
    world_ended_key,
    world_tick_key,
)
from platoon.common.router import free_port
from platoon.common.zenoh_bus import ZenohBus
from platoon.model.scenario import load_scenario
from platoon.monitor.viewer import read_url
from platoon.tools.check_sim import check_against_sim
from platoon.tools.metrics import outcome_reason
from platoon.tools.process_faults import ProcessFaults
from platoon.tools.processes import (
    ROUTER_GRACE_S,
    STOP_BOUND_S,
    STOP_MARGIN_S,
    ManagedProcess,
    ProcessGroup,
    ProcessSpec,
    Restarter,
    RestartPolicy,
    Spares,
    StopSignal,
    child_env,
    not_ready,
    prepare_kernel,
    role_names,
    wait_ready,
)
from platoon.tools.replay import ReplayBuffer, write_replay
from platoon.tools.runfolder import (
    FINISHED,
    MONITOR_FILES,
    SEGMENTS,
    mark_status,
    prepare_out,
    refresh_marker,
    update_json,
    write_atomic,
    write_json,
)
from platoon.world.main import DEFAULT_STALL_S
from tqdm import tqdm
from tqdm.contrib.logging import logging_redirect_tqdm

log = logging.getLogger("platoon.supervisor")

RECORDER_WRITE_S = 30.0  # after a failure (not a signal): time for the recorder's partial folder
SUPERVISE_PERIOD_S = 0.05  # the supervision loop's pause between its rounds
FAULT_WATCH_S = 1.0  # [s of simulated time] a process fault this near: wait on the ticks
ROUTER_READY_S = 20.0  # [s] the router's start
ROLE_READY_S = 60.0  # [s] the recorder's and the monitor's start
WORLD_CLOSE_S = 5.0  # [s] from the world's end event to its exit: its session's close
END_GRACE_S = 3.0  # [s] after the run, for the leader and agents to leave by themselves


@dataclass(frozen=True, slots=True, kw_only=True)
class RunConfig:
    """Everything ``platoon run`` was asked."""

    scenario: str  # name or path, as given (every role loads it with the same overrides)
    overrides: tuple[str, ...] = ()
    agents: int | None = None  # overrides n_uavs
    pace: str = "max"
    out: Path | None = None
    connect: str | None = None  # an external router; None: start one
    credentials: Path | None = None  # with connect: the run's credentials folder (one
    #   <role>.json per role, common/credentials.py); the embedded router makes fresh ones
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
    hard_deadline: bool = False  # the world holds every late command (world/main.py)
    stall_ms: float | None = None  # elastic: a live agent silent this long is stalled
    on_lost: str = "stop"  # an agent lost for good: "stop" the run at once, or "continue"
    overwrite: bool = False  # a non-empty --out is cleared first (else refused)
    durable: bool = True  # the recorder's segments and the replay (False: written at the end)
    record: bool = True  # False (--no-record): no recorder; the outcome is
    #   judged from what the supervisor sees (the world's end summary, lost or diverged agents)


def make_run_id(name: str) -> str:
    """``<scenario name>-<6 hex>``, one key chunk ([A-Za-z0-9_-])."""
    base = re.sub(r"[^A-Za-z0-9_-]+", "-", name).strip("-") or "run"
    return f"{base[:40]}-{secrets.token_hex(3)}"


def default_out(stem: str) -> Path:
    """``runs/<stem>-<timestamp>``: the default run folder (platoon run, sim and sweep)."""
    return Path("runs") / f"{stem}-{time.strftime('%Y%m%d-%H%M%S')}"


class Supervisor:
    """One ``platoon run``: see the module docstring. ``run()`` returns the exit status."""

    def __init__(self, config: RunConfig) -> None:
        self.config = config
        sets = list(config.overrides)
        if config.agents is not None:
            sets.append(f"n_uavs={int(config.agents)}")
        self.sets = tuple(sets)
        self.scenario = load_scenario(config.scenario, self.sets)  # ScenarioError on bad input
        self.faults, self.faults_path = faults_for(self.scenario, config.faults)
        self.process_faults = ProcessFaults(
            self.faults.processes if self.faults else (), self.scenario.dt
        )
        self.run_id = config.run_id or make_run_id(self.scenario.name)
        self.out = Path(config.out) if config.out else default_out(f"{self.scenario.name}-dist")
        self.log_dir = self.out / "logs"
        self.group = ProcessGroup()
        self.stop = StopSignal()
        self.env = child_env()
        self.spares = Spares(self.env, self.log_dir)
        self.endpoint: str | None = config.connect
        self.router: ManagedProcess | None = None
        self.recorder: ManagedProcess | None = None
        self.monitor: ManagedProcess | None = None
        self.world: ManagedProcess | None = None
        self.leader: ManagedProcess | None = None
        self.agents: list[ManagedProcess] = []
        self.bus: ZenohBus | None = None
        self.keys: Path | None = config.credentials  # the folder of every role's credentials
        self._keys_made: Path | None = None  # made for this run's router: removed at the end
        # the bus's ends (_open_bus): the world's ticks, the events, the recorder's verdict and
        # the world's end (common.roles.world_ended_key); the events and the end request
        self._tick_sub = self._events_sub = self._verdict_sub = self._ended_sub = None
        self._events_pub = self._end_pub = None
        self.beyond: str | None = None  # the recorder's verdict: a tick beyond the limit
        self.end_seen = False
        self._end_copied_to: int | None = None  # the restarted recorder given the world's end
        self.refused_ends = 0  # end events not the world's (_refuse_end)
        self._end_candidate: wire.EventMsg | None = None  # the world's end, once it came
        self._end_sample: Sample | None = None  # ... as it came (_resend_end)
        self.world_done_at: float | None = None  # monotonic time the world ended
        self.deadline_misses = 0
        self.overload: str | None = None  # the world's overload warning, if it gave one
        self.last_tick = -1
        self.world_end: dict[str, Any] | None = None  # the world's end summary
        self.pace: dict[str, Any] | None = None  # the world's latest "pace" event
        self.lost: str | None = None  # "agent j lost at tick k: the platoon split"
        self.diverged: str | None = None  # an agent whose closed loop diverged
        self.outcome: dict[str, Any] | None = None  # the run's verdict (run())
        self.status = "starting"
        self.result: dict[str, Any] = {}
        self._cpus = sorted(os.sched_getaffinity(0)) if config.pin else []
        self.replay: ReplayBuffer | None = None  # for a restarted recorder (tools/replay.py)
        self._spawned = 0

    # --- the processes
    def _argv(self, module: str, role: str, *args: str) -> tuple[str, ...]:
        """``python -m <module>`` of ``role``: the scenario and its overrides, the run, the router,
        the role's credentials (its file's path only), ``args``, the log level."""
        argv = [module, "--scenario", self.config.scenario]
        for s in self.sets:
            argv += ["--set", s]
        argv += ["--run", self.run_id, "--connect", self.endpoint or ""]
        if self.keys is not None:
            argv += ["--credentials", str(self.keys / role_file(role))]
        return (*argv, *args, "--log-level", self.config.role_log_level)

    def _faults_args(self) -> list[str]:
        return ["--faults", str(self.faults_path)] if self.faults_path else []

    def _operator_args(self) -> list[str]:
        op = self.config.operator
        if op == "script" or op.startswith("trace:"):
            return []  # the trace is in the overrides every role sees
        if not sys.stdin.isatty():
            raise ValueError(f"--operator {op} needs a terminal")
        return ["--operator", op, "--record", str(self.out / "operator_trace.csv"),
                "--tty", os.ttyname(sys.stdin.fileno())]  # fmt: skip

    def _make_credentials(self) -> None:
        """Fresh users and passwords for every role of this run, in a private temporary folder
        (0700, files 0600) that lives as long as the run (a restarted agent reads its file)."""
        self._keys_made = Path(tempfile.mkdtemp(prefix="platoon-credentials-"))
        self.keys = make_run_credentials(self._keys_made, self.run_id, self.scenario.n_uavs).folder

    def _router_spec(self) -> ProcessSpec:
        argv = ("platoon.common.router", "--listen", self.endpoint or "", "--log-level", "WARNING")
        if self.keys is not None:
            argv += ("--security", str(self.keys / "router-security.json"))
        return ProcessSpec(role="router", argv=argv)

    def _recorder_spec(self) -> ProcessSpec:
        plots = () if self.config.plots else ("--no-plots",)
        durable = () if self.config.durable else ("--segment-s", "0")
        argv = self._argv("platoon.tools.recorder", "recorder", "--out", str(self.out),
                          "--serve-cache", *plots, *durable)  # fmt: skip
        return ProcessSpec(role="recorder", argv=argv, rejoin_argv=("--resume",))

    def _monitor_spec(self) -> ProcessSpec:
        web = ("--web",) if self.config.web else ()
        argv = self._argv("platoon.monitor", "monitor", "--out", str(self.out), *web)
        return ProcessSpec(role="monitor", argv=argv, restart=True)

    def _leader_spec(self) -> ProcessSpec:
        argv = self._argv("platoon.leader", "leader", "--pace", self.config.pace,
                          *self._operator_args())  # fmt: skip
        return ProcessSpec(role="leader", argv=argv, restart=True)

    def _agent_spec(self, j: int) -> ProcessSpec:
        cfg = self.config
        wait: tuple[str, ...] = ()
        elastic = not cfg.hard_deadline and cfg.deadline_ms is None
        if elastic and cfg.pace != "max":  # as long as the world waits for it
            wait = ("--input-deadline-ms", f"{cfg.stall_ms or 1e3 * DEFAULT_STALL_S:g}")
        argv = self._argv("platoon.agent", f"agent/{j}", "--id", str(j), "--pace", cfg.pace,
                          *wait, *self._faults_args())  # fmt: skip
        return ProcessSpec(
            role=f"agent/{j}", argv=argv, restart=True, rejoin_argv=("--rejoin",), from_spare=True
        )

    def _world_spec(self) -> ProcessSpec:
        cfg = self.config
        args = ["--pace", cfg.pace, "--start-timeout", f"{cfg.start_timeout_s:g}"]
        if cfg.deadline_ms is not None:
            args += ["--deadline-ms", f"{cfg.deadline_ms:g}"]
        if cfg.hard_deadline:
            args += ["--hard-deadline"]
        if cfg.stall_ms is not None:
            args += ["--stall-ms", f"{cfg.stall_ms:g}"]
        args += self._faults_args()
        return ProcessSpec(role="world", argv=self._argv("platoon.world", "world", *args))

    def _spawn(self, spec: ProcessSpec) -> ManagedProcess:
        proc = self.group.add(ManagedProcess(spec, self.log_dir, self.env))
        if len(self._cpus) > 1:  # the next CPU, round-robin in start order
            proc.cpus = frozenset({self._cpus[self._spawned % len(self._cpus)]})
        self._spawned += 1
        proc.start()
        return proc

    def _not_up(self, proc: ManagedProcess, timeout: float) -> bool:
        """True if proc did not print READY within timeout (or a stop came first)."""
        return bool(wait_ready([proc], timeout, self.stop.event))

    # --- the run
    def run(self) -> int:
        prepare_out(self.out, overwrite=self.config.overwrite)  # RunFolderError: not empty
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
            self.spares.release()  # it leaves while the others stop
            self._close_bus()
            self._stop_all()
            self.spares.close()
            if self._keys_made is not None:  # every process that read them has stopped
                shutil.rmtree(self._keys_made, ignore_errors=True)
            self.stop.restore()
            self._write_processes(code_hint=None)
            logging.getLogger("platoon").removeHandler(handler)
            handler.close()
        code = self._verdict(code)
        self._write_processes(code_hint=code)
        return code

    def _verdict(self, code: int) -> int:
        """The run's outcome (common/roles.py, OUTCOME_EXIT): stopped by the user, an agent
        lost or diverged, a failure, else the recorded run's judgement (tools/metrics.judge;
        an end by the operator is a clean end); the status says it, metrics.json keeps it under
        ``outcome``, and it is the exit status."""
        path = self.out / "metrics.json"
        if not self.config.record and code == 0:
            self._write_unrecorded()
        metrics = json.loads(path.read_text()) if path.exists() else None
        judged = (metrics or {}).get("outcome") or {}
        kind, reason = judged.get("outcome"), judged.get("reason")
        if self.stop.signum is not None:
            kind, reason = "user", OUTCOME_TEXT["user"]
        elif self.diverged is not None:
            kind, reason = "non-finite", f"{OUTCOME_TEXT['non-finite']}: {self.diverged}"
        elif kind in ("non-finite", "limit", "vnf-speed"):
            pass  # a divergence the recording shows: named whatever else happened
        elif self.lost is not None:
            kind, reason = "lost", self.lost
        elif code != 0 or kind is None:
            kind, reason = "failed", self.status.removeprefix("failed: ")
        elif (self.world_end or {}).get("ended_by") == "leader":
            kind = "operator"
            reason = f"{OUTCOME_TEXT['operator']} ({self.world_end.get('end_reason')})"  # type: ignore[union-attr]
        status = OUTCOME_EXIT[kind] if kind != "user" else 128 + (self.stop.signum or 2)
        self.status = reason or kind
        self.outcome = {**judged, "outcome": kind, "reason": self.status, "exit_status": status}
        if metrics is not None:
            update_json(self.out, "metrics.json", lambda doc: doc.update(outcome=self.outcome))
        if kind != "done":
            log.warning("outcome: %s (exit status %d)", self.status, status)
        return status

    def _write_unrecorded(self) -> None:
        """--no-record: metrics.json from what the supervisor saw (the world's end summary,
        under ``world``), ``recorded`` false, its ``outcome`` the world's end: done (every tick),
        or stopped at the world's last tick; status.json marks it (complete iff done)."""
        world = self.world_end or {}
        last = int(world.get("ticks") or 0) - 1
        done = bool(world.get("completed"))
        kind = "done" if done else "stopped"
        judged = {"outcome": kind, "tick": None if done else last,
                  "t": None if done else last * self.scenario.dt, "uav": None, "quantity": None,
                  "value": None}  # fmt: skip
        judged["reason"] = outcome_reason(judged)
        judged["exit_status"] = OUTCOME_EXIT[kind]
        metrics = {
            "recorded": False,
            "outcome": judged,
            "real_time_factor": world.get("real_time_factor"),
            "distributed": {
                "run": self.run_id,
                "world": world or None,
                "deadline_misses": self.deadline_misses,
            },  # fmt: skip
        }
        write_json(self.out / "metrics.json", metrics)
        status = FINISHED if done else f"aborted at tick {last}"
        mark_status(self.out, complete=done, outcome=status, recorded=False)

    def _stop_all(self) -> None:
        """Stop everything, the recorder last among the roles, so that it writes the run folder
        with the machine to itself. On Ctrl-C / SIGTERM within STOP_BOUND_S: the recorder gets
        what the others leave of it before the router's grace. After a failure it is given
        RECORDER_WRITE_S to write what it has (a partial run folder, metrics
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
        """Start every process in order, then supervise the run."""
        cfg, sc, stop = self.config, self.scenario, self.stop.event
        log.info("run %s: %s, %d UAVs, %d ticks, %s, pace %s -> %s", self.run_id, sc.name,
                 sc.n_uavs, sc.n_ticks, sc.information.pattern, cfg.pace, self.out)  # fmt: skip
        prepare_kernel()
        self.spares.start()  # it loads while the roles start, not once the world runs
        if self.endpoint is None:
            self._make_credentials()
            self.endpoint = f"tcp/127.0.0.1:{free_port()}"
            self.router = self._spawn(self._router_spec())
            if self._not_up(self.router, ROUTER_READY_S):
                return self._fail("the router did not start")
        self._open_bus()
        if stop.is_set():
            return 1
        if cfg.record:  # --no-record: none (the run's outcome is what the supervisor sees)
            self.recorder = self._spawn(self._recorder_spec())
            if self._not_up(self.recorder, ROLE_READY_S):
                return self._fail("the recorder did not start")
        if cfg.monitor:
            self.monitor = self._spawn(self._monitor_spec())
            if self._not_up(self.monitor, ROLE_READY_S):
                return self._fail("the monitor did not start")
            if cfg.web and (url := read_url(self.out)):  # the monitor wrote it before READY
                print(f"web viewer: {url}", flush=True)
        self.leader = self._spawn(self._leader_spec())
        for j in range(1, sc.n_uavs + 1):
            self.agents.append(self._spawn(self._agent_spec(j)))
        self.world = self._spawn(self._world_spec())
        missing = wait_ready([self.leader, *self.agents, self.world], cfg.start_timeout_s, stop)
        if stop.is_set():
            return 1
        if missing:
            return self._fail(not_ready(missing, cfg.start_timeout_s))
        log.info("all %d processes ready", len(self.group.procs))
        self.status = "running"
        return self._supervise()

    def _supervise(self) -> int:
        """The supervision loop until the recorder has written the run folder, then the end."""
        sc = self.scenario
        bar = tqdm(
            total=sc.n_ticks + 1,
            desc=f"{sc.name} ({sc.n_uavs} UAVs, {sc.information.pattern})",
            unit="tick",
            disable=self.config.quiet,
            mininterval=0.5,
            file=sys.stderr,
        )
        with bar, logging_redirect_tqdm():
            why = self._loop(bar)
        if why is not None:
            return self._fail(why)
        if self.stop.event.is_set():
            return 1
        return self._finish()

    def _loop(self, bar) -> str | None:
        """Rounds of watching until the run is done or stopped; returns why it failed, if it
        did."""
        cfg = self.config
        restarter = Restarter(cfg.restart, self._announce_restart, self.spares)
        t_start = time.monotonic()
        while not self.stop.event.is_set():
            self._progress(bar)
            self._events()
            self._process_faults()
            if self.replay is not None:
                self.replay.pump()
            why = self._round(bar, restarter)
            if why is not None or self.status == "done":
                return why
            if cfg.max_wall_s is not None and time.monotonic() - t_start > cfg.max_wall_s:
                return f"the run took longer than {cfg.max_wall_s:g} s"
            self._pause(SUPERVISE_PERIOD_S, bar)
        return None

    def _round(self, bar, restarter: Restarter) -> str | None:
        """One round: the router, the recorder and the world checked, failed roles restarted;
        returns why the run failed, if it did (``status`` "done" once the recorder is)."""
        if self.router is not None and (rc := self.router.poll()) is not None:
            return f"the router exited {rc}"
        if self.recorder is None:  # --no-record: the run is done once the world has ended
            if self.world_done_at is None:
                return self._watch_world(bar, restarter)
            self.status = "done"
            return None
        rc = self.recorder.poll()
        if rc is not None and rc != 0 and self._restart_recorder(rc):
            return None
        if rc is not None:
            if self.world_done_at is None and rc == 0:
                # the recorder finishes on the world's end, which the world puts END_LINGER_S
                # (world/main.py) before it closes its session, so it can be out first: the
                # world gets WORLD_CLOSE_S to exit, and is then judged as always
                assert self.world is not None
                self.world.wait(WORLD_CLOSE_S)
                if (why := self._watch_world(bar, restarter)) is not None:
                    return why
            if self.world_done_at is None:
                return f"the recorder exited {rc} before the world ended"
            if rc != 0:
                return f"the recorder exited {rc}"
            self.status = "done"
            return None
        if self.world_done_at is None:
            return self._watch_world(bar, restarter)
        if time.monotonic() - self.world_done_at > self.config.end_timeout_s:
            return f"the recorder did not finish in {self.config.end_timeout_s:g} s"
        self._resend_end()
        return None

    def _resend_end(self) -> None:
        """A restarted recorder can miss the world's end (at pace max the world may end within
        moments of the restart, before the new recorder has subscribed), and only the world may
        put it on its key: once the world has ended, a restarted recorder that has not finished
        gets the world's end sample, as it came, in a file beside its replay
        (tools/recorder.Segments.end_path), once per recorder process."""
        rec, sample = self.recorder, self._end_sample
        if rec is None or not rec.restarts or not self.end_seen or sample is None:
            return
        if self.world_done_at is None or rec.pid is None or self._end_copied_to == rec.pid:
            return
        folder = self.out / SEGMENTS  # the restarted recorder's; gone once it has finished
        if not folder.is_dir():
            return
        self._end_copied_to = rec.pid
        log.info("the restarted recorder has not finished: the world's end in a file for it")
        try:
            write_replay(folder / f"end-{rec.pid}.bin", [sample])
        except OSError as exc:
            log.warning("cannot write the world's end for the recorder: %s", exc)

    def _watch_world(self, bar, restarter: Restarter) -> str | None:
        """While the world runs: restart the roles that failed. Once it has ended: its end
        event, then the wait for the recorder."""
        assert self.world is not None
        rc = self.world.poll()
        if rc is None:
            self._restart_failed(restarter)
            return None
        if rc != 0:
            return f"the world exited {rc}"
        self._wait_end(1.0)
        if not self.end_seen:
            best = self._end_candidate
            return (f"the world exited without its end event (its last tick {self.last_tick}, "
                    f"an end at tick {None if best is None else best.tick}, "
                    f"{self.refused_ends} refused)")  # fmt: skip
        self.world_done_at = time.monotonic()
        self.status = "ending"
        bar.update(bar.total - bar.n)
        log.info("the world ended; waiting for the recorder")
        return None

    def _restart_recorder(self, code: int) -> bool:
        """The recorder failed: start it again with --resume (its durable segments), and once
        it is subscribed hand it the replay of what it missed (tools/replay.py). False if the
        restart limit is reached or it does not come up."""
        rec, replay = self.recorder, self.replay
        if rec is None or replay is None or len(rec.restarts) >= self.config.restart.max_restarts:
            return False
        log.warning("the recorder exited %d: restart %d (--resume)", code, len(rec.restarts) + 1)
        rec.restarts.append({"after_exit": code, "delay_s": 0.0, "pid": None})
        rec.start(rejoin=True)
        rec.restarts[-1]["pid"] = rec.pid
        rec.restarts[-1]["at"] = time.strftime("%Y-%m-%dT%H:%M:%S")
        if self._not_up(rec, ROLE_READY_S):
            return False
        n = write_replay(self.out / SEGMENTS / f"replay-{rec.pid}.bin", replay.samples())
        log.info("recorder restarted (pid %s), replay of %d bytes, %d samples overflowed",
                 rec.pid, n, replay.overflowed)  # fmt: skip
        self._publish_event("restart", f"recorder exited {code}; restarted, pid {rec.pid}")
        return True

    def _restart_failed(self, restarter: Restarter) -> None:
        restartable = [p for p in (self.leader, *self.agents, self.monitor) if p is not None]
        for p in restartable:
            if p.role in self.process_faults.no_restart:
                continue
            if p.restart_due is None and p.running:
                code = p.poll()
                if code is None:
                    continue
                if p in self.agents and code == DIVERGED_EXIT:  # no restart flies it again
                    p.gave_up = True
                    self._agent_ends(p, diverged=True)
                elif not restarter.exited(p, code) and p.gave_up and p in self.agents:
                    self._agent_ends(p, diverged=False)
        held = self.process_faults.held_down
        restarter.due([p for p in restartable if not held(p.role, self.last_tick)])
        self.spares.refill(self.agents)

    def _agent_ends(self, proc: ManagedProcess, *, diverged: bool) -> None:
        """An agent gone for good: its closed loop diverged, or its restarts are used up (the
        platoon split). The run ends at the world's current tick (``--on-lost stop``, and
        always on a divergence), or goes on (``--on-lost continue``: its follower flies safe
        flight); the outcome is named either way."""
        j, k = proc.role.split("/")[1], max(self.last_tick, 0)
        if diverged:
            why = _diverged_line(proc.log_path) or f"at the world's tick {k}"
            self.diverged = self.diverged or f"agent {j}, {why}"
            detail = f"agent {j} diverged: {why}"
        else:
            detail = f"agent {j} lost at tick {k}: the platoon split"
            self.lost = self.lost or detail
        log.error("%s", detail)
        self._publish_event("lost" if not diverged else "diverged", detail)
        if diverged or self.config.on_lost == "stop":
            self._request_end(detail)

    def _request_end(self, detail: str) -> None:
        """Ask the world to end the run at its current tick (common.roles.world_end_key)."""
        self._put_event(self._end_pub, END_REQUEST, detail, "ask the world to end the run")

    def _finish(self) -> int:
        """After the run: the monitor finishes its file; the leader and agents leave on the end
        event (given a moment, stopped otherwise). Status 1 if a role gave up."""
        cfg, stop = self.config, self.stop.event
        if self.monitor is not None:  # at pace max the monitor lags: let it finish its file
            end = time.monotonic() + cfg.end_timeout_s
            summary = self.out / "monitor.json"  # written once its recording is complete
            while self.monitor.poll() is None and time.monotonic() < end and not stop.is_set():
                if cfg.web and summary.exists():  # a web viewer serves until stopped
                    log.info("the monitor's recording is written; stopping its web viewer")
                    self.group.stop([self.monitor])
                    break
                time.sleep(0.1)
            self._merge_monitor_metrics()
            self._vouch_for_monitor()
        others = [p for p in (self.leader, *self.agents) if p is not None]
        deadline = time.monotonic() + END_GRACE_S
        while time.monotonic() < deadline and any(p.poll() is None for p in others):
            time.sleep(0.05)
        lingering = [p for p in others if p.poll() is None]
        if lingering:
            log.info("stopping %d processes still running: %s", len(lingering),
                     role_names(lingering))  # fmt: skip
            self.group.stop(lingering)
        if self.lost is not None or self.diverged is not None:
            return 0  # named by the verdict (run())
        self._write_fault_log()
        no_restart = self.process_faults.no_restart
        return 1 if any(p.gave_up and p.role not in no_restart for p in others) else 0

    # --- process faults, executed at the world's tick
    def _process_faults(self) -> None:
        if self.last_tick < 0:
            return
        t = self.last_tick * self.scenario.dt
        for fault in self.process_faults.due(self.last_tick):
            proc = self.leader if fault.target == "leader" else self._agent(fault.target)
            if proc is None or proc.pid is None:
                log.warning("fault %s: no running %s", fault.kind, fault.target)
                continue
            self.process_faults.execute(fault, proc, self.last_tick)
            self._publish_event("fault", f"{fault.kind} {fault.target} at t={t:.2f} s")

    def _agent(self, target: str) -> ManagedProcess | None:
        j = int(target.split("/")[1])
        return self.agents[j - 1] if 1 <= j <= len(self.agents) else None

    def _pause(self, period: float, bar) -> None:
        """Pause the supervision loop for ``period`` s. With a process fault near, wait on the
        world's tick messages meanwhile and execute the fault as soon as its tick is seen."""
        sub = self._tick_sub
        faults = self.process_faults
        if sub is None or not faults.near(self.last_tick, FAULT_WATCH_S):
            time.sleep(period)
            return
        end = time.monotonic() + period
        while faults.pending and (left := end - time.monotonic()) > 0:
            sample = sub.recv(timeout=left)
            if sample is None:
                break
            self._take_tick(sample, bar)
            self._process_faults()
        time.sleep(max(end - time.monotonic(), 0.0))

    # --- what the run says on the bus
    def _events(self) -> None:
        """Watch the run's events: the world's end, deadline misses (counted), overload (the
        world's warning that live agents cannot keep the pace: shown, and kept for the summary)."""
        self._take_verdict()
        self._take_world_end()
        for sample in _drain(self._events_sub):
            try:
                ev = wire.decode(sample.payload, wire.EventMsg)
            except wire.DecodeError:
                continue
            if ev.kind == "end":
                self._refuse_end(ev, sample.key)
            elif ev.kind == "pace" and ev.source == "world":
                try:
                    doc = json.loads(ev.detail)
                except ValueError:
                    continue
                if isinstance(doc, dict):
                    self.pace = doc
            elif ev.kind == "deadline-miss":
                self.deadline_misses += 1
                if self.deadline_misses <= 3 or self.deadline_misses % 1000 == 0:
                    log.info("deadline miss #%d: %s", self.deadline_misses, ev.detail)
            elif ev.kind == "overload" and self.overload is None:
                self.overload = f"tick {ev.tick}: {ev.detail}"
                log.warning("overload at %s", self.overload)

    def _take_verdict(self) -> None:
        """The recorder's verdict (recorder/verdict, only the recorder may put it): a tick's
        |h| or |e| beyond the limit, or a VNF speed at or below zero, ends the run at once; its
        outcome is the recording's judgement (tools/metrics.judge: ``limit`` or ``vnf-speed``,
        the tick, the UAV, the quantity)."""
        if self.beyond is not None:
            return
        for sample in _drain(self._verdict_sub):
            try:
                ev = wire.decode(sample.payload, wire.EventMsg)
                doc = json.loads(ev.detail)
                k, j, q = int(doc["tick"]), int(doc["uav"]), str(doc["quantity"])
                value = float(doc["value"])
            except (wire.DecodeError, ValueError, KeyError, TypeError):
                continue
            if ev.kind == LIMIT_VERDICT and q in ("h", "e"):
                who = f"link {j}->{j + 1}" if q == "h" else f"UAV {j}"
                self.beyond = f"|{q}| = {value:.3g} m beyond the limit at tick {k} ({who})"
            elif ev.kind == VNF_SPEED_VERDICT and q == "s":
                self.beyond = f"VNF {j} speed s = {value:.3g} m/s <= 0 at tick {k}"
            else:
                continue
            log.error("the recorder: %s: ending the run", self.beyond)
            self._request_end(self.beyond)
            return

    def _progress(self, bar) -> None:
        for sample in _drain(self._tick_sub):
            self._take_tick(sample, bar)
        pace = self.pace
        if pace is not None and pace.get("rtf") is not None:
            lag = pace.get("lag_s")
            behind = "" if lag is None else f", {lag:.1f} s behind"
            bar.set_postfix_str(f"{pace['rtf']:.2f}x real time{behind}", refresh=False)

    def _take_tick(self, sample, bar) -> None:
        """The world's tick message ``sample`` moves ``last_tick`` (and the bar, if given) on."""
        try:
            k = wire.decode(sample.payload, wire.TickMsg).tick
        except wire.DecodeError:
            return
        k = min(k, self.scenario.n_ticks)  # only the world may put this key (common/access.py)
        if k > self.last_tick:
            self.last_tick = k
            if bar is not None:
                bar.update(min(k + 1, bar.total) - bar.n)

    def _take_world_end(self) -> None:
        """The world's end, from its own key (common.roles.world_ended_key: only the world may
        put it); the first one is taken, anything else on it refused and counted."""
        for sample in _drain(self._ended_sub):
            try:
                ev = wire.decode(sample.payload, wire.EventMsg)
            except wire.DecodeError:
                self._refuse_end(None, sample.key)
                continue
            if ev.kind != "end" or ev.source != "world":
                self._refuse_end(ev, sample.key)
            elif self._end_candidate is None:
                self._end_candidate, self._end_sample = ev, sample

    def _refuse_end(self, ev: wire.EventMsg | None, key: str) -> None:
        """An ``end`` anywhere but on the world's key (the events key is every role's), or
        something other than the world's end on that key: refused, counted and logged."""
        self.refused_ends += 1
        if self.refused_ends <= 5 or self.refused_ends % 1000 == 0:
            what = f"{ev.kind} at tick {ev.tick} from {ev.source!r}" if ev else "undecodable"
            log.warning("refused (%s, #%d): %s on %s: the world's end comes on %s only",
                        NOT_OWNER, self.refused_ends, what, key,
                        world_ended_key(self.run_id))  # fmt: skip

    def _take_end(self) -> None:
        """The world has exited: its end is the one that came on its key."""
        for sample in _drain(self._tick_sub):
            self._take_tick(sample, None)
        ev = self._end_candidate
        if ev is None:
            return
        self.end_seen = True
        try:
            doc = json.loads(ev.detail)
        except ValueError:
            doc = None
        self.world_end = doc if isinstance(doc, dict) else None

    def _wait_end(self, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while not self.end_seen and time.monotonic() < deadline:
            self._events()
            self._take_end()
            time.sleep(0.02)

    def _announce_restart(self, proc: ManagedProcess, entry: dict[str, Any]) -> None:
        detail = (
            f"{proc.role} exited {entry['after_exit']}; restart {len(proc.restarts)} of at most "
            f"{self.config.restart.max_restarts} after {entry['delay_s']:.2f} s, pid {proc.pid}, "
            "--rejoin"
        )
        self._publish_event("restart", detail)

    def _publish_event(self, kind: str, detail: str) -> None:
        """An EventMsg of the supervisor on the run's events (informative)."""
        self._put_event(self._events_pub, kind, detail, f"publish the {kind} event")

    def _put_event(self, pub, kind: str, detail: str, what: str) -> None:
        """An EventMsg of the supervisor at the world's last tick on ``pub``; a failure to put
        it (the bus may be closing) is logged and never fails the run."""
        if pub is None:
            return
        tick = max(self.last_tick, 0)
        ev = wire.EventMsg(tick=tick, t=tick * self.scenario.dt, source="supervisor",
                           kind=kind, detail=detail)  # fmt: skip
        try:
            pub.put(wire.encode(ev))
        except Exception as exc:
            log.warning("cannot %s: %s", what, exc)

    def _open_bus(self) -> None:
        cred = None if self.keys is None else load_credentials(self.keys / role_file("supervisor"))
        self.bus = ZenohBus(self.endpoint, open_timeout=20.0, credentials=cred)
        budget = SUBSCRIPTION_BUDGET  # the events key is every role's: a flood is refused
        self._tick_sub = self.bus.subscribe(world_tick_key(self.run_id), budget=budget)
        self._events_sub = self.bus.subscribe(keys.events(self.run_id), budget=budget)
        self._verdict_sub = self.bus.subscribe(recorder_verdict_key(self.run_id), budget=budget)
        self._ended_sub = self.bus.subscribe(world_ended_key(self.run_id), budget=budget)
        self._events_pub = self.bus.publisher(keys.events(self.run_id))
        self._end_pub = self.bus.publisher(world_end_key(self.run_id))
        if self.config.durable and self.config.record:
            self.replay = ReplayBuffer(self.bus, self.run_id)
        self.bus.liveliness_token(keys.alive(self.run_id, "supervisor"))

    def _close_bus(self) -> None:
        bus, self.bus = self.bus, None
        if self.replay is not None:
            self.replay.close()
            self.replay = None
        self._tick_sub = self._events_pub = self._events_sub = self._end_pub = None
        self._verdict_sub = self._ended_sub = None
        if bus is not None:
            bus.close()

    def _fail(self, why: str) -> int:
        log.error("%s", why)
        self.status = f"failed: {why}"
        return 1

    # --- the run folder's records
    def _merge_monitor_metrics(self) -> None:
        """metrics.json gets the monitor's own figures (lag, cost per tick) under ``monitor``."""
        path, mon = self.out / "metrics.json", self.out / "monitor.json"
        if not (path.exists() and mon.exists()):
            return
        monitor = json.loads(mon.read_text())
        update_json(self.out, "metrics.json", lambda m: m.update(monitor=monitor))

    def _vouch_for_monitor(self) -> None:
        """The marker vouches for the monitor's files (runfolder.MONITOR_FILES, which the
        recorder's marker leaves out) once the monitor has exited with its recording complete
        (monitor.json is written then); a monitor still running or that failed before leaves
        them out."""
        if self.monitor is None or self.monitor.poll() is None:
            return
        if not (self.out / "monitor.json").exists():
            return
        for name in MONITOR_FILES:
            if (self.out / name).exists():
                refresh_marker(self.out, name)

    def _write_fault_log(self) -> None:
        if self.faults_path is None:
            return
        write_atomic(self.out / "faults.toml", Path(self.faults_path).read_bytes())
        if (self.out / "metrics.json").exists():
            log_ = self.process_faults.log
            update_json(self.out, "metrics.json", lambda m: m.update(process_faults=log_))

    def _write_processes(self, code_hint: int | None) -> None:
        if not self.out.exists():
            return
        signum = self.stop.signum
        doc = {
            "run": self.run_id,
            "scenario": self.scenario.name,
            "n_uavs": self.scenario.n_uavs,
            "pattern": self.scenario.information.pattern,
            "pace": self.config.pace,
            "router": self.endpoint,
            "router_embedded": self.router is not None,
            "status": self.status,
            "stopped_by": None if signum is None else signal.Signals(signum).name,
            "exit_code": code_hint,
            "refused_end_events": self.refused_ends,  # not the world's (_refuse_end)
            "restart_policy": asdict(self.config.restart),
            "processes": [p.summary() for p in self.group.procs],
        }
        write_json(self.out / "processes.json", doc)


def _drain(sub) -> list[Sample]:
    """What subscription ``sub`` holds; nothing while the bus is not open."""
    return [] if sub is None else sub.drain()


def _diverged_line(path: Path | None) -> str | None:
    """What an agent that gave up on a diverged loop logged: ``tick k cannot be sent (...)``."""
    if path is None or not path.exists():
        return None
    for line in reversed(path.read_text(errors="replace").splitlines()):
        if m := re.search(r"(tick \d+) cannot be sent \((.*)\): diverged", line):
            return f"{m.group(1)}: {m.group(2)}"
    return None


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
