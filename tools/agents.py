"""``platoon agents``: a range of agents of one run as processes on this host, supervised, for
deployments across hosts (compose.yaml runs one such service per host; docs/DISTRIBUTED.md).

    platoon agents --ids 1-12 --scenario paper --run RUN --connect tcp/router:7447

Each agent is ``python -m platoon.agent ... --id j`` in its own process group (tools/processes.py's
ManagedProcess). An agent that exits non-zero or by a signal is restarted with ``--rejoin`` under
the same on-failure policy as ``platoon run`` (a limit and exponential backoff); a restart is
published as an EventMsg ``restart`` on ``platoon/<run>/events``. Prints ``READY`` once every agent
printed it. Exits when every agent has left: 0 if none gave up after its restart limit, else 1.
SIGINT / SIGTERM stop every agent (SIGINT, SIGKILL after a grace) within 5 s.
"""

from __future__ import annotations

import json
import logging
import sys
import time
from pathlib import Path

from platoon.common import keys, wire
from platoon.common.command_line import faults_for
from platoon.common.credentials import load_credentials, role_file
from platoon.common.zenoh_bus import ZenohBus
from platoon.model.scenario import load_scenario
from platoon.tools.processes import (
    ManagedProcess,
    ProcessGroup,
    ProcessSpec,
    Restarter,
    RestartPolicy,
    Spares,
    StopSignal,
    child_env,
    prepare_kernel,
    wait_ready,
)

log = logging.getLogger("platoon.agents")

WATCH_PERIOD_S = 0.05  # the supervision loop's pause between its rounds


def parse_ids(text: str) -> list[int]:
    """``"1-12"`` -> [1..12]; ``"1,3,5-7"`` -> [1, 3, 5, 6, 7]. Sorted, unique, each >= 1;
    ValueError otherwise."""
    out: set[int] = set()
    for part in text.split(","):
        part = part.strip()
        lo, dash, hi = part.partition("-")
        if not lo.isdigit() or (dash and not hi.isdigit()):
            raise ValueError(f"--ids: expected ranges such as 1-12 or 1,3,5-7, got {text!r}")
        a, b = int(lo), int(hi) if dash else int(lo)
        if a < 1 or b < a:
            raise ValueError(f"--ids: bad range {part!r} (ids are >= 1, low-high)")
        out.update(range(a, b + 1))
    return sorted(out)


def add_agents_arguments(p) -> None:
    p.add_argument("--ids", required=True, help="agent ids, e.g. 1-12 or 1,3,5-7")
    p.add_argument("--scenario", required=True, help="shipped scenario name or TOML path")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--run", required=True, help="run id (the key prefix platoon/<run>)")
    p.add_argument("--connect", required=True, metavar="ENDPOINT", help="router endpoint")
    p.add_argument(
        "--credentials",
        metavar="DIR",
        help="the run's credentials folder (python -m platoon.common.credentials): agent j "
        "reads DIR/agent.<j>.json, the restart events go out as DIR/supervisor.json",
    )
    p.add_argument(
        "--log-dir",
        help="write each agent's stderr to DIR/agent-<j>.log "
        "(default: inherit this process's stderr)",
    )
    p.add_argument("--max-restarts", type=int, default=RestartPolicy().max_restarts)
    p.add_argument("--start-timeout", type=float, default=120.0, metavar="S")
    p.add_argument("--status-file", help="write pids, exits and restarts here (JSON) at the end")
    p.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    p.add_argument("--pace", help="the run's pace (max, realtime, Nx): sets the input deadlines")
    p.add_argument("--faults", metavar="FAULTS", help="the run's faults file (name or path)")


def cmd_agents(args) -> int:
    try:
        ids = parse_ids(args.ids)
        keys.check_run(args.run)
        scenario = load_scenario(args.scenario, args.set)
        if ids[-1] > scenario.n_uavs:
            raise ValueError(f"--ids {args.ids} goes beyond n_uavs = {scenario.n_uavs}")
        faults_path = faults_for(scenario, args.faults)[1] if args.faults else None
    except ValueError as err:  # model.scenario.ScenarioError among them
        print(f"platoon agents: {err}", file=sys.stderr)
        return 2
    common = ["--scenario", args.scenario]
    for s in args.set:
        common += ["--set", s]
    common += ["--run", args.run, "--connect", args.connect, "--log-level", args.log_level]
    if args.pace:
        common += ["--pace", args.pace]
    if faults_path is not None:
        common += ["--faults", str(faults_path)]
    return supervise_agents(
        ids,
        common,
        run=args.run,
        connect=args.connect,
        log_dir=Path(args.log_dir) if args.log_dir else None,
        policy=RestartPolicy(max_restarts=args.max_restarts),
        start_timeout_s=args.start_timeout,
        status_file=Path(args.status_file) if args.status_file else None,
        credentials=Path(args.credentials) if args.credentials else None,
    )


def supervise_agents(
    ids: list[int],
    common: list[str],
    *,
    run: str,
    connect: str,
    log_dir: Path | None,
    policy: RestartPolicy,
    start_timeout_s: float,
    status_file: Path | None = None,
    credentials: Path | None = None,
) -> int:
    """Start agents ``ids`` (``python -m platoon.agent <common> --id j``), restart failures,
    return when all have left (0) or one gave up (1); SIGINT / SIGTERM stop them all (128 +
    signal)."""
    prepare_kernel()
    group = ProcessGroup()
    stop = StopSignal()
    stop.install()
    env = child_env()
    events = _EventPublisher(connect, run, credentials)
    procs: list[ManagedProcess] = []
    spares = Spares(env, log_dir)
    code = 1
    try:
        spares.start()  # it loads while the agents start, not once the run is going
        for j in ids:
            spec = ProcessSpec(
                role=f"agent/{j}",
                argv=("platoon.agent", *common, *_cred(credentials, f"agent/{j}"), "--id", str(j)),
                restart=True,
                rejoin_argv=("--rejoin",),
                from_spare=True,
            )
            proc = group.add(ManagedProcess(spec, log_dir, env))
            proc.start()
            procs.append(proc)
        missing = wait_ready(procs, start_timeout_s, stop.event)
        if missing and not stop.event.is_set():
            log.error("not ready within %.0f s: %s", start_timeout_s, [p.role for p in missing])
            return 1
        if not stop.event.is_set():
            print("READY", flush=True)
            log.info("agents %s ready", ",".join(str(j) for j in ids))
        code = _watch(procs, Restarter(policy, events.restart, spares), spares, stop)
    finally:
        spares.close()
        events.close()
        group.stop()
        stop.restore()
        if status_file is not None:
            status_file.write_text(
                json.dumps({"run": run, "processes": [p.summary() for p in procs]}, indent=2)
            )
    if stop.signum is not None:
        return 128 + stop.signum
    return code


def _watch(
    procs: list[ManagedProcess], restarter: Restarter, spares: Spares, stop: StopSignal
) -> int:
    """Restart the agents that fail until every one has left (0) or one gave up (1), or a stop
    signal came (1)."""
    while not stop.event.is_set():
        for p in procs:
            if p.restart_due is None and p.running:
                if (rc := p.poll()) is not None:
                    restarter.exited(p, rc)
        restarter.due(procs)
        spares.refill(procs)
        if all(not p.running and p.restart_due is None for p in procs):
            gave_up = [p.role for p in procs if p.gave_up]
            if gave_up:
                log.error("gave up on %s", ", ".join(gave_up))
            return 1 if gave_up else 0
        time.sleep(WATCH_PERIOD_S)
    return 1


def _cred(folder: Path | None, role: str) -> tuple[str, ...]:
    """``--credentials <folder>/<role file>`` (a path only), none without a folder."""
    return () if folder is None else ("--credentials", str(folder / role_file(role)))


class _EventPublisher:
    """Publishes the restart events (a Zenoh session opened on the first restart)."""

    def __init__(self, connect: str, run: str, credentials: Path | None = None) -> None:
        self.connect, self.run, self.credentials = connect, run, credentials
        self._bus = None
        self._pub = None

    def restart(self, proc: ManagedProcess, entry: dict) -> None:
        try:
            if self._bus is None:
                cred = None
                if self.credentials is not None:
                    cred = load_credentials(self.credentials / role_file("supervisor"))
                self._bus = ZenohBus(self.connect, open_timeout=2.0, credentials=cred)
                self._pub = self._bus.publisher(keys.events(self.run))
            detail = (
                f"{proc.role} exited {entry['after_exit']}; restart {len(proc.restarts)} after "
                f"{entry['delay_s']:.2f} s, pid {proc.pid}, --rejoin"
            )
            msg = wire.EventMsg(tick=0, t=0.0, source="agents", kind="restart", detail=detail)
            self._pub.put(wire.encode(msg))
        except Exception as exc:  # informative only
            log.warning("cannot publish the restart event: %s", exc)

    def close(self) -> None:
        if self._bus is not None:
            self._bus.close()
            self._bus = None
