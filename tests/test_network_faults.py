"""Real network faults on the multi-host setup of tests/test_multihost.py (issue 5, "Real network
faults"): namespaces joined by veth through a bridge, every address in 127.0.0.0/8.

    host R  (plt-r-<pid>): bridge br0 127.1.0.1; router tcp/127.1.0.1:7447, recorder, monitor,
            world, leader (and, in the delay cases, tools.delay_proxy on 127.1.0.1:7448)
    host A  (plt-a-<pid>): eth0 127.1.0.2; agents 1-2
    host B  (plt-b-<pid>): eth0 127.1.0.3; agents 3-4

Three cases, one real fault each:
    loss5           nftables in both agent namespaces drops 5 % of the packets leaving and
                    entering eth0 (``numgen random mod 100 < 5 drop``); Zenoh over TCP retransmits,
                    with the routes of the three hosts at ``rto_min 20ms``. With Linux's default
                    200 ms minimum retransmission timeout a lost retransmission stalls a link for
                    600 ms (200 + 400): at real-time pace that is 60 ticks of held commands, |e|
                    reached 11 m and a CI run ended at |e| 1.02 m; with 20 ms the worst tick
                    latency was 32-42 ms, |e| after the first second at most 0.42 m and at the
                    end 0.021 m (3 runs). A real-time platoon over a lossy LAN needs the same
                    setting (docs/DISTRIBUTED.md, "Across hosts").
    delay20         host B's agents connect to tools.delay_proxy (20 ms per chunk, each
                    direction) in front of the router instead of the router itself, and the
                    world's command deadline covers the round trip (``--deadline-ms 100``): the
                    world waits for host B, so lockstep runs at ~dt / round trip (0.21x)
    delay5-realtime the same proxy at 5 ms with the world's hard deadline (``--hard-deadline``:
                    dt = 10 ms at pace realtime; the default, elastic world would wait for a live
                    host B and fall behind the pace instead): the world does not wait for host
                    B and flies its UAVs on the newest command in; real-time pace (0.9x: the
                    world's own publish and step come on top of its 10 ms wait), every command
                    of host B misses (its round trip is the deadline) and is applied one tick
                    late

The boundary at the default deadline. A command that misses is replaced by the newest one in, so
host B's UAVs fly with an actuation delay of ceil((round trip + processing) / dt) - 1 ticks, and
UAV 4 one more once its predecessor's VnfMsg, which crosses the proxy twice, comes after its
state. The local layer tolerates 2 ticks and not 3 (in-process, ``platoon sim`` with
``delay_ticks`` on ``uav/*/cmd``: 2 ticks as without delay, 3 ticks diverge by t = 1.5 s).
Measured (4 UAVs, 5-10 s, runs at load average <= 7, some with 2-4 busy loops beside; actuation
delay of UAVs 3/4 (median) from the arrival times of states and commands on host R):

    one-way delay [ms]     0      2      5      7      10       12     15       20
    actuation [ticks]      0/0    0/0    1/1    1/1-2  2/2      2/3    3-4/4    4/5
    runs bounded           1/1    1/1    10/10  5/5    7/8 (*)  0/2    0/2      0/1
    tick latency p50 [ms]  5      8      14     18-24  27-30    34-35  46-61    59
    real-time factor       1.00   1.00   0.89-0.92 (host B misses every tick)  0.77-0.89

(*) the eighth ended at |e| 0.05 m but had |e| 22 m at its worst (4 busy loops beside): 10 ms has
no margin. In the unbounded runs |e| never gets below 1 m after t = 1 s and they diverge (UAV 4
first) within 1-2.2 s, so the case's 3 s and its bound on max |e| after 1 s would catch them. The
case runs at 5 ms, where host B's commands may come up to 16 ms later before the limit. Under
heavy load (load average 10-27 on 2 cores: a 25-UAV run at 100 Hz beside) 5 ms stayed bounded in
2 runs of 5, 2, 10 and 20 ms diverged and 0 ms did not: the processing time then eats the margin
(figures.json has the load average).

The agents are started one process per agent (``python -m platoon.agent``, as ``platoon
agents`` starts them). Pattern previous-tick, pace realtime, and a faults file with no link
rules but the receiver policy ``propagate`` (staleness 50 ticks) for the agents and the world,
so nothing stalls on late data: the run must complete and stay bounded (final |h|, |e| < 1 m, no
NaN; delay5-realtime also max |h|, |e| < 1 m after the first second).

The dashboard. The monitor (``python -m platoon.monitor``) runs on host R beside the router, as the
supervisor starts it, and writes ``monitor.rrd`` into the run folder; it shows a tick once the
newest tick seen is ``--max-wait-ticks 2`` ahead, so a VnfMsg that is late on its way to the
router shows at once as link age > 0 and a link drop (with the default 25 ticks a TCP
retransmission of 200 ms never would). The recording is read back with Rerun's reader
(``rr.chunk.RrdReader``) and checked against the run:
    - link_age of every follower j >= 2 at every tick the monitor showed, and link_drops;
      a tick with link age > 0 is a tick with a link drop (the final drops count them);
    - every link drop on (j-1) -> j at tick k coincides with the world's deadline miss of UAV
      j-1 at tick k: VnfMsg j-1(k) goes out before UavCmdMsg j-1(k) on the same session, and a
      message of tick k+2 (what makes the monitor show tick k) comes only after the world has
      decided tick k, so a VnfMsg still missing then means the command missed the world too;
    - the dashboard's deadline misses per UAV equal the world's own count (its end summary);
    - the agents' input timeouts (their logs) are in the dashboard's event log at their ticks;
    - the world's real-time factor on the dashboard agrees with the recorder's.
The delay really acted: the recorder's tick latency p50 (host R: last command in - first state
out) is at least the round trip through the proxy; with the long deadline the real-time factor
is at most dt over that round trip and the monitor's lag p50 at least it (a tick is complete
only when host B's commands are back); with the default one, whose 10 ms the round trip fills,
the world misses host B's commands at >= 95 % of the ticks (without the proxy: ~1 %) and still
keeps real-time factor >= 0.5.
The figures (deadline misses, input timeouts, tick latency, max |h|, |e|, packets dropped, and
the dashboard's max link age, link drops, monitor lag p50/p99) are printed and written to
``figures.json`` in the test's tmp_path. ``run_case`` and ``observe`` also serve sweeps over the
delay (strict=False: a diverging run is read back, not failed). Skipped with the reason when
namespaces or nft are unavailable; namespaces, nft tables and processes are torn down in
``finally``.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import shutil
import signal
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
import rerun as rr
from platoon.monitor import dashboard
from platoon.monitor.main import LOG_FIRST
from platoon.tools.timeseries import read_timeseries

try:  # tests/ is on sys.path under pytest's default (prepend) import mode
    from test_multihost import ROUTER_IP, Hosts, Proc, ip
except ImportError:  # pragma: no cover - imported as a package
    from tests.test_multihost import ROUTER_IP, Hosts, Proc, ip

N_UAVS = 4
DURATION = 3.0  # simulated seconds, at pace realtime
SETS = ["--set", f"n_uavs={N_UAVS}", "--set", "operator.segments=[]",
        "--set", "information.pattern=previous-tick"]  # fmt: skip
ENDPOINT = f"tcp/{ROUTER_IP}:7447"
PROXY_PORT = 7448
LOSS_PERCENT = 5
RTO_MIN_MS = 20  # TCP's minimum retransmission timeout on the lossy links (Linux: 200 ms)
DELAY_MS = 20  # the delay20 case, with a deadline covering the round trip
RT_DELAY_MS = 5  # at the default deadline: bounded with margin (module docstring)
TABLE = "platoonloss"
BOUND_M = 1.0  # final |h| and |e| below this (the paper scenario starts at 1 m)
MONITOR_WAIT_TICKS = 2  # the monitor shows a tick once the newest is this far ahead (see above)
FAULTS_TOML = """\
# no link rules: the network itself is faulty; the receiver policy only keeps late data usable
seed = 0

[receiver]
policy = "propagate"
staleness_ticks = 50
"""


def nft(ns: str, *args: str, check: bool = True) -> subprocess.CompletedProcess:
    argv = ["ip", "netns", "exec", ns, "nft", *args]
    return subprocess.run(argv, capture_output=True, text=True, timeout=10, check=check)


def add_loss(ns: str, percent: int) -> None:
    """Drop ``percent`` % of the packets leaving and entering eth0 of namespace ``ns``."""
    nft(ns, "add", "table", "inet", TABLE)
    for chain, hook, match in (("out", "output", "oifname"), ("in", "input", "iifname")):
        nft(ns, "add", "chain", "inet", TABLE, chain, f"{{ type filter hook {hook} priority 0; }}")
        rule = f"{match} eth0 numgen random mod 100 < {percent} counter drop"
        nft(ns, "add", "rule", "inet", TABLE, chain, *rule.split())


def dropped(ns: str) -> int:
    """Packets dropped so far by the loss table of ``ns`` (both chains)."""
    res = nft(ns, "list", "table", "inet", TABLE, check=False)
    return sum(int(n) for n in re.findall(r"counter packets (\d+)", res.stdout))


def need_netns_and_nft() -> None:
    if os.geteuid() != 0:
        pytest.skip("network namespaces and nftables need root")
    if shutil.which("ip") is None:
        pytest.skip("no `ip` command (iproute2) to create network namespaces")
    if shutil.which("nft") is None:
        pytest.skip("no `nft` command (package nftables) for packet loss")


@dataclass
class Recorded:
    """What the monitor's recording holds: per entity every (tick, value) row of its Scalars
    (first value of each row, in file order), and the text log as (tick, text)."""

    rows: dict[str, list[tuple[int, list[float]]]] = field(default_factory=dict)
    texts: list[tuple[int, str]] = field(default_factory=list)

    def series(self, entity: str, i: int = 0) -> dict[int, float]:
        """tick -> value i; several rows at one tick (cumulative counters): the largest."""
        out: dict[int, float] = {}
        for k, v in self.rows.get("/" + entity, []):
            out[k] = max(out.get(k, -math.inf), v[i] if len(v) > i else math.nan)
        return out


def read_dashboard(path: Path) -> Recorded:
    out = Recorded()
    for chunk in rr.chunk.RrdReader(path).stream().collect().stream():
        rb = chunk.to_record_batch()
        names = rb.schema.names
        if "tick" not in names:
            continue  # static: styles, geometry
        ticks = rb.column("tick").to_pylist()
        if "Scalars:scalars" in names:
            rows = out.rows.setdefault(chunk.entity_path, [])
            for k, v in zip(ticks, rb.column("Scalars:scalars").to_pylist(), strict=True):
                rows.append((k, [float(x) for x in v or ()]))
        if "TextLog:text" in names:
            for k, text in zip(ticks, rb.column("TextLog:text").to_pylist(), strict=True):
                out.texts.append((k, text[0]))
    return out


def increments(counter: dict[int, float]) -> set[int]:
    """The ticks at which a cumulative counter (tick -> value) went up."""
    ticks, last = set(), 0.0
    for k in sorted(counter):
        if counter[k] > last:
            ticks.add(k)
        last = max(last, counter[k])
    return ticks


def input_timeouts_logged(log: Path, j: int) -> list[int]:
    """The ticks of agent j's input timeouts, from its own log (every one is logged)."""
    return [int(k) for k in re.findall(rf"agent/{j} tick (\d+): input-timeout:", log.read_text())]


@dataclass(frozen=True, slots=True, kw_only=True)
class Case:
    """One real network fault: nftables loss on both agent hosts, or host B's agents through
    tools.delay_proxy; the world's command deadline (None: its default, dt at pace realtime)."""

    name: str
    loss_percent: int = 0
    delay_ms: float | None = None  # one-way delay of the proxy [ms]; None: no proxy
    deadline_ms: float | None = None  # the world's --deadline-ms; None: the default
    duration: float = DURATION  # simulated seconds, at pace realtime


CASES = {
    case.name: case
    for case in (
        Case(name="loss5", loss_percent=LOSS_PERCENT),
        # a deadline covering the round trip through the proxy (2 x 2 x 20 ms plus margin): the
        # world waits for host B's commands, so lockstep runs slower than real time
        Case(name="delay20", delay_ms=DELAY_MS, deadline_ms=4 * DELAY_MS + 20),
        # the world's hard deadline (dt): real-time pace, host B's commands held when late
        Case(name=f"delay{RT_DELAY_MS}-realtime", delay_ms=RT_DELAY_MS),
    )
}


@dataclass(slots=True, kw_only=True)
class Run:
    """What one run of a case left: its run folder, the role logs, exit statuses, nft drops."""

    case: Case
    out: Path
    logs: Path
    returncodes: dict[str, int | None] = field(default_factory=dict)
    packets_dropped: int = 0
    wall_s: float = 0.0


def _finish(run: Run, name: str, proc: Proc, timeout: float, strict: bool) -> int | None:
    """The exit status of a role; strict: it must be 0 within timeout, else None if it was not
    done by then."""
    if strict:
        code = proc.wait(timeout)
        assert code == 0, proc.out[-3000:] + (run.logs / f"{name}.log").read_text()[-3000:]
        return code
    try:
        return proc.popen.wait(timeout)
    except subprocess.TimeoutExpired:
        return None


def _interrupt(proc: Proc) -> None:
    if proc.popen.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.popen.pid, signal.SIGINT)


def run_case(tmp_path: Path, case: Case, *, strict: bool = True) -> Run:
    """Start the setup of the module docstring for ``case`` in ``tmp_path``, run it to the end
    and tear it all down. ``strict`` (the test): every role must exit with status 0 in time.
    Otherwise (a sweep, tolerant of a diverging run): once the world has exited, the recorder
    and the monitor are interrupted if still running (they then write what arrived) and the
    agents given a few seconds; exit statuses are returned, None for a killed role."""
    need_netns_and_nft()
    hosts = Hosts()
    procs: list[Proc] = []
    run = Run(case=case, out=tmp_path / "run", logs=tmp_path / "logs")
    run.logs.mkdir(parents=True)
    faults = tmp_path / "faults.toml"
    faults.write_text(FAULTS_TOML)
    run_id = f"nf-{case.name}-{os.getpid()}"
    nft_hosts: list[str] = []
    sets = [*SETS, "--set", f"duration={case.duration}"]

    def start(ns: str, name: str, module: str, *args: str) -> Proc:
        proc = Proc(ns, run.logs / f"{name}.log", "-m", module, *args)
        procs.append(proc)
        return proc

    def common(endpoint: str = ENDPOINT) -> list[str]:
        return ["--scenario", "paper", *sets, "--run", run_id, "--connect", endpoint]

    def finish(name: str, proc: Proc, timeout: float) -> None:
        run.returncodes[name] = _finish(run, name, proc, timeout, strict)

    role = ["--faults", str(faults), "--pace", "realtime"]
    deadline = case.deadline_ms
    world_extra = ["--hard-deadline"] if deadline is None else ["--deadline-ms", f"{deadline:g}"]
    t_start = time.monotonic()
    try:
        hosts.create()
        # nft usable inside a namespace? (no nf_tables in the kernel -> skip with the reason)
        probe = nft(hosts.a, "list", "tables", check=False)
        if probe.returncode != 0:
            pytest.skip(f"nft refused inside a namespace: {probe.stderr.strip()}")
        start(hosts.r, "router", "platoon.common.router", "--listen", ENDPOINT).wait_ready(20)
        endpoint_b = ENDPOINT
        if case.loss_percent:
            for ns in (hosts.a, hosts.b):
                nft_hosts.append(ns)
                add_loss(ns, case.loss_percent)
            for ns, dev, src in ((hosts.r, "br0", ROUTER_IP), (hosts.a, "eth0", "127.1.0.2"),
                                 (hosts.b, "eth0", "127.1.0.3")):  # fmt: skip
                ip("-n", ns, "route", "replace", "127.1.0.0/24", "dev", dev, "proto", "kernel",
                   "scope", "link", "src", src, "rto_min", f"{RTO_MIN_MS}ms")  # fmt: skip
        if case.delay_ms is not None:
            proxy = start(hosts.r, "delay-proxy", "platoon.tools.delay_proxy",
                          "--listen", f"{ROUTER_IP}:{PROXY_PORT}", "--to", f"{ROUTER_IP}:7447",
                          "--delay-ms", f"{case.delay_ms:g}")  # fmt: skip
            proxy.wait_ready(15)
            endpoint_b = f"tcp/{ROUTER_IP}:{PROXY_PORT}"
        recorder = start(hosts.r, "recorder", "platoon.tools.recorder", *common(),
                         "--out", str(run.out), "--no-plots", "--serve-cache",
                         "--timeout", "90")  # fmt: skip
        monitor = start(hosts.r, "monitor", "platoon.monitor", *common(), "--out", str(run.out),
                        "--max-wait-ticks", str(MONITOR_WAIT_TICKS))  # fmt: skip
        recorder.wait_ready(30)
        monitor.wait_ready(60)
        agents = []
        for j in range(1, N_UAVS + 1):
            ns, ep = (hosts.a, ENDPOINT) if j <= 2 else (hosts.b, endpoint_b)
            agents.append(
                start(ns, f"agent-{j}", "platoon.agent", "--id", str(j), *common(ep), *role)
            )
        for a in agents:
            a.wait_ready(30)
        start(hosts.r, "leader", "platoon.leader", *common())
        world = start(hosts.r, "world", "platoon.world", *common(), *role, *world_extra,
                      "--start-timeout", "60")  # fmt: skip
        finish("world", world, case.duration * 10 + 60)
        if not strict and run.returncodes["world"] != 0:
            _interrupt(recorder)
            _interrupt(monitor)
        finish("recorder", recorder, 60)
        finish("monitor", monitor, 60 if strict else 15)
        for j, a in enumerate(agents, 1):
            finish(f"agent-{j}", a, 20 if strict else 5)
        run.packets_dropped = sum(dropped(ns) for ns in nft_hosts)
    finally:
        for proc in reversed(procs):
            proc.kill()
        for ns in nft_hosts:
            nft(ns, "delete", "table", "inet", TABLE, check=False)
        hosts.close()
    assert all(ns not in ip("netns", "list").stdout for ns in (hosts.r, hosts.a, hosts.b))
    run.wall_s = time.monotonic() - t_start
    return run


@dataclass(slots=True, kw_only=True)
class Observed:
    """A completed run read back: the recorder's metrics and time series, the world's and the
    agents' own counts, the monitor's summary and its recording (the dashboard)."""

    dist: dict
    mon: dict
    n_ticks: int
    dt: float
    world_misses: dict[int, int]  # UAV j -> the world's deadline misses
    timeouts: dict[int, list[int]]  # agent j -> the ticks of its input timeouts (its log)
    shown: range  # the ticks the dashboard showed
    misses: dict[int, dict[int, float]]  # the dashboard's deadline-miss counter per UAV
    age_of: dict[int, np.ndarray]  # follower j -> link age at every tick shown
    link_drops: dict[int, dict[int, float]]  # the dashboard's link-drop counter per follower
    late_at: dict[int, set[int]]  # follower j -> the ticks shown with link age > 0
    rtf: list[float]  # the dashboard's world/rtf series
    shown_timeouts: dict[int, list[int]]  # agent j -> ticks of its timeouts in the event log
    figures: dict


def observe(run: Run) -> Observed:
    """Read a completed run back and compute its figures (module docstring)."""
    case, out, logs = run.case, run.out, run.logs
    dist = json.loads((out / "metrics.json").read_text())["distributed"]
    rec = read_timeseries(out / "timeseries.parquet")
    h = np.linalg.norm(rec.h, axis=-1)  # (T', N-1)
    e = np.linalg.norm(rec.e, axis=-1)  # (T', N)
    n_ticks = dist["ticks_expected"] - 1
    dt = case.duration / n_ticks
    world_misses = {j: 0 for j in range(1, N_UAVS + 1)}
    world_misses |= {
        int(j): int(c) for j, c in (dist["world"] or {}).get("deadline_misses", {}).items()
    }
    timeouts = {j: input_timeouts_logged(logs / f"agent-{j}.log", j) for j in world_misses}

    # --- the dashboard: the monitor's recording, read back with Rerun's reader
    mon = json.loads((out / "monitor.json").read_text())
    dash = read_dashboard(out / "monitor.rrd")
    shown = range(mon["first_tick"] if mon["first_tick"] is not None else n_ticks + 1, n_ticks + 1)
    misses = {j: dash.series(dashboard.health_path(j, "deadline_misses")) for j in world_misses}
    ages = {j: dash.series(dashboard.full_path("link_age"), j - 2) for j in range(2, N_UAVS + 1)}
    link_drops = {j: dash.series(dashboard.health_path(j, "link_drops")) for j in ages}
    age_of = {j: np.array([a.get(k, np.nan) for k in shown]) for j, a in ages.items()}
    late_at = {j: {k for k in shown if a.get(k, 0) > 0} for j, a in ages.items()}  # age > 0
    rtf = [v for _, v in sorted(dash.series(f"{dashboard.ROOT}/world/rtf").items())]
    shown_timeouts = {
        j: sorted(k for k, text in dash.texts if text.startswith(f"agent/{j} input-timeout"))
        for j in world_misses
    }
    lag = mon["lag_s"]

    def ms(x):
        return None if x is None else round(1e3 * x, 1)

    def nanmax(a):
        return float(np.nanmax(a)) if np.isfinite(a).any() else None

    figures = {
        "case": case.name,
        "loss_percent": case.loss_percent,
        "delay_ms": case.delay_ms or 0,
        "world_deadline_ms": case.deadline_ms if case.deadline_ms is not None else 1e3 * dt,
        "duration_s": case.duration,
        "packets_dropped": run.packets_dropped,
        "ticks": dist["ticks"],
        "wall_s": round(dist["wall_s"], 3),
        "real_time_factor": dist["real_time_factor"],
        "deadline_misses": dist["deadline_misses"],
        "deadline_misses_per_uav": world_misses,
        "input_timeouts": dist["events"].get("input-timeout", 0),
        "input_timeouts_per_agent": {j: len(t) for j, t in timeouts.items()},
        "events": dist["events"],
        "tick_latency_ms": dist["tick_latency_ms"],
        "max_h_m": float(h.max()),
        "max_h_after_1s_m": float(h[rec.t >= 1.0].max()),
        "final_h_m": float(h[-1].max()),
        "max_e_after_1s_m": float(e[rec.t >= 1.0].max()),
        "final_e_m": float(e[-1].max()),
        "finite": bool(np.isfinite(h).all() and np.isfinite(e).all()),
        "dashboard": {
            "max_wait_ticks": MONITOR_WAIT_TICKS,
            "ticks_shown": len(shown),
            "max_link_age_ticks": nanmax(np.concatenate(list(age_of.values()))),
            "link_age_max_ticks": {j: nanmax(a) for j, a in age_of.items()},
            "link_drops_total": mon["link_drops"],
            "link_drops": {j: len(t) for j, t in late_at.items()},
            "deadline_misses": {j: max(c.values(), default=None) for j, c in misses.items()},
            "late_messages": mon["late"],
            "real_time_factor_median": float(np.median(rtf)) if rtf else None,
            "monitor_lag_ms": {q: ms(lag[q]) for q in ("p50", "p99", "max")},
            "monitor_cost_ms_per_tick": mon["cost_ms_per_tick"],
        },
        "test_wall_s": round(run.wall_s, 1),
        "load_average_1min": os.getloadavg()[0],
    }
    return Observed(
        dist=dist,
        mon=mon,
        n_ticks=n_ticks,
        dt=dt,
        world_misses=world_misses,
        timeouts=timeouts,
        shown=shown,
        misses=misses,
        age_of=age_of,
        link_drops=link_drops,
        late_at=late_at,
        rtf=rtf,
        shown_timeouts=shown_timeouts,
        figures=figures,
    )


@pytest.mark.integration
@pytest.mark.parametrize("name", list(CASES))
def test_real_network_faults_stay_bounded(tmp_path, name):
    case = CASES[name]
    run = run_case(tmp_path, case)
    obs = observe(run)
    dist, mon, figures = obs.dist, obs.mon, obs.figures
    (tmp_path / "figures.json").write_text(json.dumps(figures, indent=2))
    print(f"\nFIGURES {json.dumps(figures)}")
    assert dist["complete"], dist
    assert figures["finite"], figures
    assert math.isfinite(figures["final_h_m"]) and figures["final_h_m"] < BOUND_M, figures
    assert figures["final_e_m"] < BOUND_M, figures
    if case.loss_percent:
        assert figures["packets_dropped"] > 0, "nftables dropped nothing: the loss is not real"

    # the dashboard saw the whole run (a partial first tick may be left out, monitor/ticks.py)
    n_ticks, shown = obs.n_ticks, obs.shown
    assert mon["ended"] and mon["last_tick"] == n_ticks and len(shown) >= 0.9 * (n_ticks + 1), mon
    # deadline misses: the world's own count per UAV, each at the tick it happened
    for j, counter in obs.misses.items():
        assert counter, f"no {dashboard.health_path(j, 'deadline_misses')} on the dashboard"
        assert max(counter.values()) == obs.world_misses[j], (j, obs.world_misses)
        assert len(increments(counter)) == obs.world_misses[j], (j, sorted(increments(counter)))
    # link health: a link age at every tick shown, for every follower; the drops are its ticks
    # of age > 0; and each is a tick at which the world missed the sender's command (above)
    for j, a in obs.age_of.items():
        entity = f"{dashboard.full_path('link_age')} value {j - 2}"
        assert np.isfinite(a).all(), (
            f"{entity}: no value at ticks {np.flatnonzero(~np.isfinite(a))}"
        )
        assert (a >= 0).all() and (a <= np.arange(len(a)) + shown.start).all(), entity
        drops = obs.link_drops[j]
        assert drops, f"no {dashboard.health_path(j, 'link_drops')} on the dashboard"
        assert max(drops.values()) == len(obs.late_at[j]), (j, sorted(obs.late_at[j])[:20])
        not_missed = obs.late_at[j] - increments(obs.misses[j - 1])
        assert not not_missed, (
            f"link {j - 1}->{j} late at ticks {sorted(not_missed)[:20]} "
            f"without a deadline miss of UAV {j - 1}"
        )
    assert sum(len(t) for t in obs.late_at.values()) == mon["link_drops"], mon
    # the agents' input timeouts: in the dashboard's event log at their ticks (the first few)
    assert sum(len(t) for t in obs.timeouts.values()) == figures["input_timeouts"], obs.timeouts
    for j, ticks in obs.timeouts.items():
        assert obs.shown_timeouts[j] == ticks[:LOG_FIRST], (j, obs.shown_timeouts[j], ticks)
    # the pace: the world's real-time factor as the dashboard shows it, and the delay's cost
    rtf_shown = figures["dashboard"]["real_time_factor_median"]
    assert rtf_shown is not None, "no world/rtf on the dashboard"
    assert abs(rtf_shown / dist["real_time_factor"] - 1) < 0.25, (obs.rtf, dist["real_time_factor"])
    if case.delay_ms is not None:
        round_trip = 2 * case.delay_ms / 1e3  # host B's state out and its command back
        assert dist["tick_latency_ms"]["p50"] >= 1e3 * round_trip, dist["tick_latency_ms"]
        if case.deadline_ms is not None:  # the world waits for host B: the round trip paces it
            assert rtf_shown <= 1.1 * obs.dt / round_trip, obs.rtf
            assert mon["lag_s"]["p50"] >= round_trip, mon["lag_s"]
        else:  # the default deadline: real-time pace, bounded throughout, host B missing
            assert figures["max_h_after_1s_m"] < BOUND_M, figures
            assert figures["max_e_after_1s_m"] < BOUND_M, figures
            assert rtf_shown >= 0.5, obs.rtf
            if round_trip >= obs.dt:  # no command of host B can be in by the deadline
                ticks = dist["ticks"]
                for j in (3, 4):
                    assert obs.world_misses[j] >= 0.95 * ticks, (j, obs.world_misses, ticks)
