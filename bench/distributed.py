"""Benchmark of the distributed platoon: real processes over real Zenoh (tools/supervisor.py).

    python bench/distributed.py [--n 25] [--seconds 10] [--probe] [--probe-seconds 5]
                                [--cases chain-max,previous-tick-max,chain-realtime] [--json F]
                                [--repeat R] [--no-pin] [--no-monitor]

Cases (the paper scenario, dt = 0.01 s, one process per UAV, an embedded router on loopback):
    chain-max           information pattern chain, pace max (as fast as the lockstep allows)
    previous-tick-max   previous-tick, pace max
    chain-realtime      chain, pace realtime (deadline dt: a late command is held and counted)
    previous-tick-realtime
For each: the real-time factor (simulated time / wall time of the tick loop, by the router's
timestamps of the samples as the recorder recorded them), the tick latency p50/p99 (a tick's first
UavStateMsg to its last UavCmdMsg, as the router received them), deadline misses (and their share
of all N x ticks commands), each process's CPU share while the world ticks (psutil, share of
one core; the machine has ``os.cpu_count()`` of them), and per thread its CPU, run-queue wait and
context switches (times scheduled in) per tick, from /proc/<pid>/task/<tid>/schedstat.
``--repeat R`` runs the cases R times, interleaved, and prints the median of each figure too
(on a 2-core machine the figures vary by 30 % from run to run). ``--no-pin``: the processes are
not pinned to CPUs (the supervisor's default pins them); ``--no-monitor``: no Rerun monitor.

``--probe``: the largest N that still runs in real time, for each pattern of
``--probe-patterns`` and pace of ``--probe-paces``: at pace max a real-time factor >= 1, at pace
realtime a completed run with < 1 % deadline misses; doubling from 25, then bisecting to within
``--probe-step``.

Then a breakdown of one agent's tick in process (no transport): the control-law compute
(agent.core.agent_step), and the wire encode/decode of the four messages it handles, to say
where the time goes.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import statistics
import sys
import tempfile
import threading
import time
import timeit
from pathlib import Path

import psutil
from platoon.agent.core import agent_params, agent_step, initial_agent_state_of
from platoon.common import wire
from platoon.common.cpu_budget import parse_summary
from platoon.leader.main import leader_message
from platoon.model.operator import operator_from_config
from platoon.model.scenario import load_scenario
from platoon.tools.supervisor import RunConfig, Supervisor
from platoon.world.core import initial_world_state_of, world_measure, world_params

CASES = {
    "chain-max": ("chain", "max"),
    "previous-tick-max": ("previous-tick", "max"),
    "chain-realtime": ("chain", "realtime"),
    "previous-tick-realtime": ("previous-tick", "realtime"),
}
ROLES = ("world", "leader", "recorder", "router", "monitor", "supervisor")  # one process each


class CpuSampler(threading.Thread):
    """Samples the CPU time of every process of a supervisor (and of this one) while its status
    is "running", after ``warmup_s``; ``shares()`` = CPU seconds / wall seconds per role."""

    def __init__(self, sup: Supervisor, warmup_s: float = 0.5, period_s: float = 0.25) -> None:
        super().__init__(daemon=True)
        self.sup, self.warmup_s, self.period_s = sup, warmup_s, period_s
        self.first: dict[str, tuple[float, float]] = {}
        self.last: dict[str, tuple[float, float]] = {}
        self._handles: dict[int, psutil.Process] = {}
        self.done = threading.Event()
        # per-thread CPU, run-queue wait and times scheduled in (/proc/<pid>/task/<tid>/schedstat)
        # at the first and last sample, with the world's tick then:
        # {(role, tid, name): (cpu_ns, wait_ns, runs)}
        self.threads_first: tuple[int, dict] | None = None
        self.threads_last: tuple[int, dict] | None = None

    def _threads(self) -> dict[tuple[str, str, str], tuple[int, int, int]]:
        out = {}
        for p in list(self.sup.group.procs):
            if p.pid is None or not p.running:
                continue
            try:
                for tid in os.listdir(f"/proc/{p.pid}/task"):
                    base = f"/proc/{p.pid}/task/{tid}"
                    with open(f"{base}/comm") as f:
                        name = f.read().strip()
                    with open(f"{base}/schedstat") as f:
                        cpu, wait, runs = (int(x) for x in f.read().split())
                    out[(p.role, tid, name)] = (cpu, wait, runs)
            except OSError:  # the process or thread is gone: skip it
                continue
        return out

    def _sample(self) -> dict[str, float]:
        out = {}
        me = psutil.Process().cpu_times()
        out["supervisor"] = me.user + me.system
        for p in list(self.sup.group.procs):
            pid = p.pid
            if pid is None or not p.running:
                continue
            try:
                h = self._handles.setdefault(pid, psutil.Process(pid))
                t = h.cpu_times()
                out[p.role] = t.user + t.system
            except psutil.Error:
                continue
        return out

    def run(self) -> None:
        while self.sup.status == "starting" and not self.done.is_set():
            time.sleep(0.02)
        t_start = time.monotonic() + self.warmup_s
        while time.monotonic() < t_start and self.sup.status == "running":
            time.sleep(0.02)
        while self.sup.status == "running" and not self.done.is_set():
            now = time.monotonic()
            for role, cpu in self._sample().items():
                self.first.setdefault(role, (now, cpu))
                self.last[role] = (now, cpu)
            snapshot = (self.sup.last_tick, self._threads())
            if self.threads_first is None:
                self.threads_first = snapshot
            self.threads_last = snapshot
            time.sleep(self.period_s)

    def thread_costs(self) -> list[dict]:
        """CPU, run-queue wait and times scheduled in (each one a context switch onto a CPU) per
        tick of every thread kind: agents' threads averaged over the agents, Zenoh's runtime
        threads by name (rx-0, rx-1: "rx"), biggest first."""
        if self.threads_first is None or self.threads_last is None:
            return []
        (k0, a), (k1, b) = self.threads_first, self.threads_last
        ticks = k1 - k0
        if ticks <= 0:
            return []
        sums: dict[tuple[str, str], list[float]] = {}
        agents = {role for role, _, _ in b if role.startswith("agent/")}
        for key, (cpu1, wait1, runs1) in b.items():
            if key not in a:
                continue
            role, _, name = key
            kind = "agent" if role.startswith("agent/") else role
            name = name.rstrip("0123456789").rstrip("-") or name
            acc = sums.setdefault((kind, name), [0.0, 0.0, 0.0])
            acc[0] += cpu1 - a[key][0]
            acc[1] += wait1 - a[key][1]
            acc[2] += runs1 - a[key][2]
        rows = []
        for (kind, name), (cpu, wait, runs) in sums.items():
            count = len(agents) if kind == "agent" else 1  # agents: the mean of one
            rows.append({
                "process": kind,
                "thread": name,
                "cpu_us": cpu / (ticks * count * 1e3),  # ns -> us per tick (of one agent)
                "runq_wait_us": wait / (ticks * count * 1e3),
                "switches": runs / (ticks * count),  # times scheduled in per tick (of one agent)
                "total_switches": runs / ticks,
                "total_cpu_us": cpu / (ticks * 1e3),  # every agent's such thread together
            })  # fmt: skip
        return sorted(rows, key=lambda r: -r["total_cpu_us"])  # biggest share first

    def shares(self) -> dict[str, float]:
        out = {}
        for role, (t1, c1) in self.last.items():
            t0, c0 = self.first[role]
            if t1 - t0 > 0.2:
                out[role] = (c1 - c0) / (t1 - t0)
        return out


def run_case(
    n: int,
    seconds: float,
    pattern: str,
    pace: str,
    out: Path,
    *,
    pin: bool = True,
    monitor: bool = True,
) -> dict:
    cfg = RunConfig(
        scenario="paper",
        overrides=(f"duration={seconds}", f"information.pattern={pattern}"),
        agents=n,
        pace=pace,
        out=out,
        quiet=True,
        plots=False,
        start_timeout_s=300.0,
        pin=pin,
        monitor=monitor,
    )
    sup = Supervisor(cfg)
    load_before = os.getloadavg()[0]
    sampler = CpuSampler(sup)
    sampler.start()
    t0 = time.monotonic()
    code = sup.run()
    wall = time.monotonic() - t0
    sampler.done.set()
    sampler.join(2.0)
    metrics = json.loads((out / "metrics.json").read_text()) if code == 0 else {}
    d = metrics.get("distributed", {})
    world = d.get("world") or {}
    ticks = d.get("ticks") or (sup.last_tick + 1)
    misses = d.get("deadline_misses", sup.deadline_misses)
    shares = sampler.shares()
    agents = [v for k, v in shares.items() if k.startswith("agent/")]
    budgets = agent_budgets(out / "logs")
    return {
        "n": n,
        "pattern": pattern,
        "pace": pace,
        "seconds": seconds,
        "exit_code": code,
        "status": sup.status,
        "last_tick": sup.last_tick,
        "real_time_factor": d.get("real_time_factor"),
        "world_ticks_per_s": world.get("ticks_per_s"),
        "tick_latency_ms": d.get("tick_latency_ms"),
        "deadline_misses": misses,
        "deadline_miss_share": misses / (n * ticks) if ticks else None,
        "diverged": metrics.get("diverged"),
        "wall_total_s": wall,
        # 1-min load average before and after: other work on the machine skews every figure
        "load_avg": (round(load_before, 2), round(os.getloadavg()[0], 2)),
        "threads": sampler.thread_costs(),
        # the agents' own accounting of their main thread (common/cpu_budget.py), the median
        # over the agents of each phase [us per tick]
        "agent_cpu_us": {
            phase: statistics.median(b[phase] for b in budgets) for phase in budgets[0]
        }
        if budgets
        else {},
        "cpu_share": {
            **{role: shares.get(role) for role in ROLES},
            "agent_mean": statistics.fmean(agents) if agents else None,
            "agent_max": max(agents) if agents else None,
            "agents_total": sum(agents) if agents else None,
            "total": sum(shares.values()) if shares else None,
        },
    }


def agent_budgets(logs: Path) -> list[dict[str, float]]:
    """The CPU budget each agent logged when it finished (the last one in its log)."""
    out = []
    for path in sorted(logs.glob("agent-*.log")):
        found = None
        for line in path.read_text(errors="replace").splitlines():
            found = parse_summary(line) or found
        if found:
            out.append(found)
    return out


def _f(x, fmt=".2f") -> str:
    return "n/a" if x is None else format(x, fmt)


def print_case(r: dict) -> None:
    lat = r["tick_latency_ms"] or {}
    c = r["cpu_share"]
    miss = r["deadline_miss_share"]
    print(
        f"{r['pattern']:>13} {r['pace']:>8} N={r['n']:<3d} "
        f"RTF {_f(r['real_time_factor'])}x  latency p50 {_f(lat.get('p50'))} ms "
        f"p99 {_f(lat.get('p99'))} ms  misses {r['deadline_misses']} "
        f"({_f(None if miss is None else 100 * miss, '.3f')} %)  exit {r['exit_code']}  "
        f"[{r['wall_total_s']:.0f} s wall incl. start, load {r['load_avg'][0]:.1f}]"
        + ("" if r["exit_code"] == 0 else f"  {r['status']} at tick {r['last_tick']}")
    )
    print(
        f"{'':>13} CPU share (1.0 = one core): world {_f(c['world'])}  leader {_f(c['leader'])}"
        f"  recorder {_f(c['recorder'])}  router {_f(c['router'])}  monitor {_f(c['monitor'])}"
        f"  supervisor "
        f"{_f(c['supervisor'])}  agent mean {_f(c['agent_mean'])} max {_f(c['agent_max'])} "
        f"(all agents {_f(c['agents_total'])})  total {_f(c['total'])} of {os.cpu_count()}"
    )
    if r.get("agent_cpu_us"):
        b = r["agent_cpu_us"]
        print(
            f"{'':>13} one agent's main thread per tick (median of its own accounting): "
            + ", ".join(f"{k} {v:.0f}" for k, v in b.items())
            + f" us; total {sum(b.values()):.0f} us"
        )
    if r.get("threads"):
        print(
            f"{'':>13} per thread, per tick (agents: mean of one agent): CPU us / run-queue "
            "wait us / context switches (times scheduled in)"
        )
        for t in r["threads"][:14]:
            print(
                f"{'':>15} {t['process']:>10} {t['thread']:<16} {t['cpu_us']:8.0f} "
                f"{t['runq_wait_us']:10.0f} {t.get('switches', float('nan')):8.1f}"
            )
        total = sum(t.get("total_switches", 0.0) for t in r["threads"])
        print(f"{'':>15} context switches per tick, every thread of every process: {total:.0f}")
    sys.stdout.flush()


def medians(runs: list[dict]) -> dict:
    """The median of each figure over repeated runs of one case (None where none has it)."""

    def med(values):
        values = [v for v in values if v is not None]
        return statistics.median(values) if values else None

    lat = [r["tick_latency_ms"] or {} for r in runs]
    return {
        "real_time_factor": med(r["real_time_factor"] for r in runs),
        "latency_p50_ms": med(x.get("p50") for x in lat),
        "latency_p99_ms": med(x.get("p99") for x in lat),
        "deadline_miss_share": med(r["deadline_miss_share"] for r in runs),
        "exit_codes": [r["exit_code"] for r in runs],
        "cpu_share": {k: med(r["cpu_share"][k] for r in runs) for k in runs[0]["cpu_share"]},
    }


def print_medians(name: str, m: dict, n: int) -> None:
    c = m["cpu_share"]
    miss = m["deadline_miss_share"]
    print(
        f"median of {n} {name}: RTF {_f(m['real_time_factor'])}x  latency p50 "
        f"{_f(m['latency_p50_ms'])} ms p99 {_f(m['latency_p99_ms'])} ms  misses "
        f"{_f(None if miss is None else 100 * miss, '.3f')} %  exits {m['exit_codes']}\n"
        f"{'':>13} CPU share: world {_f(c['world'])}  leader {_f(c['leader'])}  recorder "
        f"{_f(c['recorder'])}  router {_f(c['router'])}  monitor {_f(c.get('monitor'))}  agent "
        f"mean {_f(c['agent_mean'])} (all agents {_f(c['agents_total'])})  total {_f(c['total'])}"
    )
    sys.stdout.flush()


def probe(
    pattern: str,
    pace: str,
    seconds: float,
    step: int,
    tmp: Path,
    **opts,
) -> tuple[int, list]:
    """Largest N that runs in real time, doubling from 25 and then bisecting to within
    ``step``: at pace max, a real-time factor >= 1; at pace realtime, a completed run with
    under 1 % of the commands missing their deadline. 0 if not even the smallest N tried."""
    tried: list[dict] = []

    def ok(n: int) -> bool:
        r = run_case(n, seconds, pattern, pace, tmp / f"probe-{pattern}-{pace}-{n}", **opts)
        tried.append(r)
        print_case(r)
        if r["exit_code"] != 0:
            return False
        if pace == "max":
            return r["real_time_factor"] is not None and r["real_time_factor"] >= 1.0
        return r["deadline_miss_share"] is not None and r["deadline_miss_share"] < 0.01

    lo, hi, n = 0, None, 25
    while hi is None and n <= 400:
        if ok(n):
            lo, n = n, n * 2
        else:
            hi = n
    if hi is None:
        return lo, tried
    while hi - lo > step:
        mid = (lo + hi) // 2
        if ok(mid):
            lo = mid
        else:
            hi = mid
    return lo, tried


def breakdown(n: int = 25) -> dict:
    """One follower's tick in process: compute and serialisation [us]."""
    sc = load_scenario("paper", [f"n_uavs={n}"])
    w, wp = initial_world_state_of(sc), world_params(sc)
    states = wire.state_messages(world_measure(w, wp).meas, 0, 0.0)
    lead = leader_message(operator_from_config(sc.operator), 0, sc.dt)
    p1, p2 = agent_params(sc, 1), agent_params(sc, 2)
    vnf1, _, _ = agent_step(initial_agent_state_of(sc, 1), states[0], lead, p1)
    s2 = initial_agent_state_of(sc, 2)
    vnf2, cmd2, _ = agent_step(s2, states[1], vnf1, p2)
    state_bytes, vnf_bytes = wire.encode(states[1]), wire.encode(vnf1)
    number = 2000

    def best(fn) -> float:
        return min(timeit.repeat(fn, number=number, repeat=5)) / number * 1e6

    return {
        "agent_step_us": best(lambda: agent_step(s2, states[1], vnf1, p2)),
        "decode_state_and_vnf_us": best(
            lambda: (
                wire.decode(state_bytes, wire.UavStateMsg),
                wire.decode(vnf_bytes, wire.VnfMsg),
            )
        ),
        "encode_vnf_and_cmd_us": best(lambda: (wire.encode(vnf2), wire.encode(cmd2))),
        "world_measure_us": best(lambda: world_measure(w, wp)),
        "world_encode_states_us": best(
            lambda: [wire.encode(m) for m in wire.state_messages(world_measure(w, wp).meas, 0, 0.0)]
        ),
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--n", type=int, default=25, help="agents (UAVs) in the cases")
    p.add_argument("--seconds", type=float, default=10.0, help="simulated seconds per case")
    p.add_argument("--cases", default="chain-max,previous-tick-max,chain-realtime")
    p.add_argument("--probe", action="store_true", help="find the largest N in real time")
    p.add_argument("--probe-seconds", type=float, default=5.0)
    p.add_argument("--probe-patterns", default="previous-tick,chain")
    p.add_argument("--probe-paces", default="max,realtime")
    p.add_argument("--probe-step", type=int, default=5, help="bisection resolution in N")
    p.add_argument("--json", help="also write every figure to this JSON file")
    p.add_argument("--repeat", type=int, default=1, help="run the cases this many times")
    p.add_argument("--no-pin", action="store_true", help="do not pin the processes to CPUs")
    p.add_argument("--no-monitor", action="store_true", help="run without the Rerun monitor")
    args = p.parse_args()
    opts = {"pin": not args.no_pin, "monitor": not args.no_monitor}
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s %(message)s")
    results: dict = {"cpu_count": os.cpu_count(), "cases": [], "probe": {}}
    print(
        f"{os.cpu_count()} cores; paper scenario, dt = 0.01 s, {args.seconds:g} s simulated; "
        f"processes {'pinned to' if opts['pin'] else 'free over'} the CPUs, "
        f"{'with' if opts['monitor'] else 'without'} the monitor"
    )
    names = [name.strip() for name in args.cases.split(",") if name.strip()]
    unknown = [name for name in names if name not in CASES]
    if unknown:
        p.error(f"unknown case(s) {', '.join(unknown)}: the cases are {', '.join(CASES)} "
                "(--cases '' for none)")  # fmt: skip
    with tempfile.TemporaryDirectory(prefix="platoon-bench-") as tmp:
        tmp = Path(tmp)
        for rep in range(args.repeat):
            for name in names:
                pattern, pace = CASES[name]
                r = run_case(args.n, args.seconds, pattern, pace, tmp / f"{name}-{rep}", **opts)
                results["cases"].append(r)
                print_case(r)
        if args.repeat > 1:
            results["medians"] = {}
            for name in names:
                runs = [r for r in results["cases"] if (r["pattern"], r["pace"]) == CASES[name]]
                m = medians(runs)
                results["medians"][name] = m
                print_medians(name, m, len(runs))
        if args.probe:
            for pattern in args.probe_patterns.split(","):
                for pace in args.probe_paces.split(","):
                    pattern, pace = pattern.strip(), pace.strip()
                    best_n, tried = probe(
                        pattern, pace, args.probe_seconds, args.probe_step, tmp, **opts
                    )
                    results["probe"][f"{pattern}/{pace}"] = {"max_n": best_n, "runs": tried}
                    print(f"largest N in real time ({pattern}, pace {pace}): {best_n}")
    b = breakdown(args.n)
    results["breakdown_us"] = b
    print(
        "one follower's tick in process: agent_step {agent_step_us:.0f} us, decode state+vnf "
        "{decode_state_and_vnf_us:.0f} us, encode vnf+cmd {encode_vnf_and_cmd_us:.0f} us; "
        "world: measure {world_measure_us:.0f} us, measure+encode all states "
        "{world_encode_states_us:.0f} us".format(**b)
    )
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
