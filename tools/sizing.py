"""Will this run fit on this machine? An estimate made before anything starts.

``platoon run`` and ``platoon sim`` call :func:`check_run_size` / :func:`check_sim_size` first;
a run that does not fit is refused (:class:`SizeError`, exit 2) with a message that names the
estimate, the limit and what would fit (fewer agents, ``--no-record``, a shorter duration); the flag
``--no-size-check`` skips the check.

The model (figures measured on the development machine, Python 3.11, numba, Zenoh 1.10):

    memory (run)  N * AGENT_B + ROLES_B + (N * ticks) * RECORDER_UAV_TICK_B
                  (+ the same in-process simulation with --check-against-sim: SIM_UAV_TICK_B)
    memory (sim)  SIM_BASE_B + (N * recorded ticks) * SIM_UAV_TICK_B + ticks * STATS_TICK_B
    processes     N agents + world, leader, recorder, router, monitor, spare, supervisor
    start (run)   N * AGENT_START_CPU_S / CPUs must be within the run's --start-timeout

The memory limit is what the system reports available (``MemAvailable``, and a cgroup's
``memory.max`` if lower) times MEMORY_MARGIN; the process limit is RLIMIT_NPROC less what the
user runs already.
"""

from __future__ import annotations

import math
import os
import resource
import shutil
from dataclasses import dataclass
from pathlib import Path

from platoon.model.scenario import Scenario

MB = 1 << 20
GB = 1 << 30
AGENT_B = 90 * MB  # an agent process's private memory (Private_Dirty of smaps_rollup: 86-89 MB)
ROLES_B = 600 * MB  # supervisor, world, leader, recorder, router, monitor, spare (same measure)
AGENT_START_CPU_S = 1.5  # [CPU s] an agent's start (imports, numba cache load, session)
RECORDER_UAV_TICK_B = 2560  # held and written per UAV-tick: its messages' arrays, the filled
#                            copy, the Recording and the Parquet columns at the final write
SIM_UAV_TICK_B = 1024  # platoon sim per recorded UAV-tick (tracemalloc peak slope: 0.5 KB)
STATS_TICK_B = 128  # the per-tick statistics (tools/recording.TickStats), every tick
SIM_BASE_B = 400 * MB  # platoon sim's process before any tick
FIXED_ROLES = 7  # world, leader, recorder, router, monitor, spare, supervisor
MEMORY_MARGIN = 0.8  # of what is available: the rest for the system and other work


class SizeError(ValueError):
    """A run this machine cannot hold."""


@dataclass(frozen=True, slots=True, kw_only=True)
class Machine:
    """What this machine offers a run."""

    memory_b: int  # available memory [bytes]
    processes: int  # processes the user may still start
    cpus: int  # CPUs this process may use


def _meminfo_available() -> int | None:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def _cgroup_available() -> int | None:
    try:
        limit = Path("/sys/fs/cgroup/memory.max").read_text().strip()
        used = int(Path("/sys/fs/cgroup/memory.current").read_text())
    except (OSError, ValueError):
        return None
    return None if limit == "max" else max(0, int(limit) - used)


def _user_processes() -> int:
    uid, n = os.getuid(), 0
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                n += entry.stat().st_uid == uid
            except OSError:
                continue
    return n


def this_machine() -> Machine:
    mem = [m for m in (_meminfo_available(), _cgroup_available()) if m is not None]
    soft, _ = resource.getrlimit(resource.RLIMIT_NPROC)
    procs = 1 << 30 if soft == resource.RLIM_INFINITY else max(0, soft - _user_processes())
    return Machine(
        memory_b=min(mem) if mem else 1 << 62, processes=procs, cpus=len(os.sched_getaffinity(0))
    )


def _gb(b: float) -> str:
    return f"{b / GB:.1f} GB"


def _fit_duration(per_s: float, fixed: float, limit: float) -> float:
    """The longest duration [s] whose estimate ``fixed + per_s * duration`` fits the limit."""
    return max(0.0, (limit - fixed) / per_s) if per_s > 0 else math.inf


def run_estimate(sc: Scenario, *, check_against_sim: bool = False, record: bool = True) -> dict:
    """The estimate of a distributed run of ``sc`` (module docstring; ``record`` False:
    ``--no-record``, no recorder)."""
    n, ticks = sc.n_uavs, sc.n_ticks + 1
    recorded = n * ticks * RECORDER_UAV_TICK_B if record else 0
    if check_against_sim:
        recorded += n * ticks * SIM_UAV_TICK_B
    return {
        "memory_b": n * AGENT_B + ROLES_B + recorded,
        "agents_b": n * AGENT_B,
        "record_b": recorded,
        "processes": n + FIXED_ROLES,
        "start_cpu_s": n * AGENT_START_CPU_S,
    }


def check_run_size(
    sc: Scenario,
    *,
    start_timeout_s: float,
    check_against_sim: bool = False,
    record: bool = True,
    machine: Machine | None = None,
) -> dict:
    """The estimate of ``platoon run`` (returned), or SizeError naming it, the limit and what
    would fit."""
    m = machine or this_machine()
    est = run_estimate(sc, check_against_sim=check_against_sim, record=record)
    limit = MEMORY_MARGIN * m.memory_b
    n, ticks = sc.n_uavs, sc.n_ticks + 1
    per_agent = AGENT_B + ticks * (est["record_b"] / max(1, n * ticks))
    fit_mem = int((limit - ROLES_B) // per_agent) if limit > ROLES_B else 0
    fit_start = int(start_timeout_s * m.cpus // AGENT_START_CPU_S)
    fit_procs = m.processes - FIXED_ROLES
    fit = max(0, min(fit_mem, fit_start, fit_procs))
    problems = []
    if est["memory_b"] > limit:
        per_s = n * (est["record_b"] / max(1, n * ticks)) / sc.dt
        longest = _fit_duration(per_s, n * AGENT_B + ROLES_B, limit)
        shorter = f", or --set duration={math.floor(longest):g}" if longest >= 1 else ""
        if record and n * AGENT_B + ROLES_B <= limit:  # without the recorder it would fit
            shorter += ", or --no-record"
        problems.append(
            f"needs about {_gb(est['memory_b'])} of memory ({n} agent processes x "
            f"{AGENT_B // MB} MB = {_gb(est['agents_b'])}, the recording of {n} x {ticks} "
            f"UAV-ticks {_gb(est['record_b'])}, the other roles {_gb(ROLES_B)}); this machine "
            f"has {_gb(limit)} for it ({MEMORY_MARGIN:.0%} of {_gb(m.memory_b)} available): "
            f"at most --agents {min(fit_mem, fit_procs)}{shorter}"
        )
    if est["start_cpu_s"] > start_timeout_s * m.cpus:
        problems.append(
            f"{n} agents need about {est['start_cpu_s']:.0f} CPU s to start, over "
            f"{m.cpus} CPUs {est['start_cpu_s'] / m.cpus:.0f} s, beyond --start-timeout "
            f"{start_timeout_s:g} s: at most --agents {fit_start}, or a longer --start-timeout"
        )
    if est["processes"] > m.processes:
        problems.append(
            f"needs {est['processes']} processes, the user may start {m.processes} more: at "
            f"most --agents {fit_procs}"
        )
    if problems:
        raise SizeError(
            f"this run does not fit on this machine: {'; '.join(problems)} "
            f"(at most --agents {fit} fits all; --no-size-check runs it anyway)"
        )
    return est


def sim_estimate(sc: Scenario, *, record: bool = True) -> dict:
    """The estimate of ``platoon sim`` of ``sc`` (module docstring)."""
    ticks = sc.n_ticks + 1
    rows = (sc.n_ticks // sc.output.record_every) + 1 if record else 0
    record_b = sc.n_uavs * rows * SIM_UAV_TICK_B
    return {
        "memory_b": SIM_BASE_B + record_b + ticks * STATS_TICK_B,
        "record_b": record_b,
        "stats_b": ticks * STATS_TICK_B,
    }


def check_sim_size(sc: Scenario, *, record: bool = True, machine: Machine | None = None) -> dict:
    """The estimate of ``platoon sim`` (returned), or SizeError naming it, the limit and what
    would fit."""
    m = machine or this_machine()
    est = sim_estimate(sc, record=record)
    limit = MEMORY_MARGIN * m.memory_b
    if est["memory_b"] <= limit:
        return est
    rows_per_s = sc.n_uavs * SIM_UAV_TICK_B / (sc.dt * sc.output.record_every) if record else 0
    per_s = rows_per_s + STATS_TICK_B / sc.dt
    longest = _fit_duration(per_s, SIM_BASE_B, limit)
    options = []
    if record:
        per_uav = SIM_UAV_TICK_B * ((sc.n_ticks // sc.output.record_every) + 1)
        fit_n = int((limit - SIM_BASE_B - est["stats_b"]) // per_uav)
        if fit_n >= 1:
            options.append(f"--set n_uavs={fit_n}")
        if SIM_BASE_B + est["stats_b"] <= limit:
            options.append("--no-record")
        every = math.ceil(est["record_b"] / max(1.0, limit - SIM_BASE_B - est["stats_b"]))
        if every > 1 and SIM_BASE_B + est["stats_b"] < limit:
            options.append(f"--set output.record_every={every * sc.output.record_every}")
    if longest >= sc.dt:
        options.append(f"--set duration={longest:.4g}")
    raise SizeError(
        f"this run does not fit on this machine: it needs about {_gb(est['memory_b'])} of "
        f"memory (the recording of {sc.n_uavs} UAVs x "
        f"{(sc.n_ticks // sc.output.record_every) + 1 if record else 0} recorded ticks "
        f"{_gb(est['record_b'])}, the statistics of {sc.n_ticks + 1} ticks "
        f"{_gb(est['stats_b'])}); this machine has {_gb(limit)} for it ({MEMORY_MARGIN:.0%} "
        f"of {_gb(m.memory_b)} available). What fits: {', '.join(options) or 'nothing'} "
        "(--no-size-check runs it anyway)"
    )


DISK_UAV_ROW_B = 1024  # a segmented sim per recorded UAV-tick on disk: its segment (about
#                       450 B) and its Parquet row (about 530 B) side by side while it ends
DISK_TICK_B = 128  # ... per tick: its statistics in the segments


def check_segmented_size(sc: Scenario, out: Path, *, record: bool = True) -> dict:
    """``platoon sim`` in segments (tools/segmented.py: memory bounded whatever the duration)
    needs the disk instead: the estimate (returned), or SizeError naming it, the free space
    where ``out`` goes and a duration that fits."""
    rows = (sc.n_ticks // sc.output.record_every) + 1 if record else 0
    disk = sc.n_uavs * rows * DISK_UAV_ROW_B + (sc.n_ticks + 1) * DISK_TICK_B
    where = Path(out).resolve()
    while not where.exists():
        where = where.parent
    free = shutil.disk_usage(where).free
    limit = MEMORY_MARGIN * free
    if disk <= limit:
        return {"disk_b": disk, "free_b": free}
    per_s = (sc.n_uavs * DISK_UAV_ROW_B / sc.output.record_every if record else 0) / sc.dt
    per_s += DISK_TICK_B / sc.dt
    longest = limit / per_s
    raise SizeError(
        f"this run does not fit on this machine, even in segments: it needs about "
        f"{_gb(disk)} of disk ({sc.n_uavs} UAVs x {rows} recorded ticks, the statistics of "
        f"{sc.n_ticks + 1} ticks); {where} has {_gb(limit)} for it ({MEMORY_MARGIN:.0%} of "
        f"{_gb(free)} free). What fits: --set duration={longest:.4g}"
        + ("" if not record else ", or --no-record")
        + " (--no-size-check runs it anyway)"
    )


def check_inputs(sc: Scenario) -> None:
    """The files a run of ``sc`` reads (the operator's trace, the initial state), read now, so
    that a bad one is refused before anything starts: ValueError naming the file, the column
    or array and what is wrong (model/operator.py, model/tick.load_initial_state)."""
    from platoon.model.operator import operator_from_config  # noqa: PLC0415

    operator_from_config(sc.operator)
    if sc.initial.file:
        from platoon.model.tick import load_initial_state  # noqa: PLC0415 (scipy, numba)

        load_initial_state(sc.initial.file, sc.n_uavs)
