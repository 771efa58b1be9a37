"""Real network faults on the multi-host setup of tests/test_multihost.py (issue 5, "Real network
faults"): namespaces joined by veth through a bridge, every address in 127.0.0.0/8.

    host R  (plt-r-<pid>): bridge br0 127.1.0.1; router tcp/127.1.0.1:7447, recorder, world,
            leader (and, in the delay case, tools.delay_proxy on 127.1.0.1:7448)
    host A  (plt-a-<pid>): eth0 127.1.0.2; agents 1-2
    host B  (plt-b-<pid>): eth0 127.1.0.3; agents 3-4

Two cases, one real fault each:
    loss5    nftables in both agent namespaces drops 5 % of the packets leaving and entering
             eth0 (``numgen random mod 100 < 5 drop``); Zenoh over TCP retransmits
    delay20  host B's agents connect to tools.delay_proxy (20 ms per chunk, each direction) in
             front of the router instead of the router itself

The agents are started one process per agent (``python -m agent``, as ``platoon agents`` starts
them) because ``platoon agents`` does not forward ``--faults`` / ``--pace``. Pattern
previous-tick, pace realtime, and a faults file with no link rules but the receiver policy
``propagate`` (staleness 50 ticks) for the agents and the world, so nothing stalls on late data:
the run must complete and stay bounded (final |h|, |e| < 1 m, no NaN). The figures (deadline
misses, input timeouts, tick latency, max |h|, packets dropped) are printed and written to
``figures.json`` in the test's tmp_path. Skipped with the reason when namespaces or nft are
unavailable; namespaces, nft tables and processes are torn down in ``finally``.
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import subprocess
import time

import numpy as np
import pytest

from tools.timeseries import read_timeseries

try:  # tests/ is on sys.path under pytest's default (prepend) import mode
    from test_multihost import ROUTER_IP, Hosts, Proc, ip
except ImportError:  # pragma: no cover - imported as a package
    from tests.test_multihost import ROUTER_IP, Hosts, Proc, ip

N_UAVS = 4
DURATION = 3.0  # simulated seconds, at pace realtime
SETS = [
    "--set",
    f"n_uavs={N_UAVS}",
    "--set",
    f"duration={DURATION}",
    "--set",
    "operator.segments=[]",
    "--set",
    "information.pattern=previous-tick",
]
ENDPOINT = f"tcp/{ROUTER_IP}:7447"
PROXY_PORT = 7448
LOSS_PERCENT = 5
DELAY_MS = 20
TABLE = "platoonloss"
BOUND_M = 1.0  # final |h| and |e| below this (the paper scenario starts at 1 m)
FAULTS_TOML = """\
# no link rules: the network itself is faulty; the receiver policy only keeps late data usable
seed = 0

[receiver]
policy = "propagate"
staleness_ticks = 50
"""


def nft(ns: str, *args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(
        ["ip", "netns", "exec", ns, "nft", *args],
        capture_output=True,
        text=True,
        timeout=10,
        check=check,
    )


def add_loss(ns: str, percent: int) -> None:
    """Drop ``percent`` % of the packets leaving and entering eth0 of namespace ``ns``."""
    nft(ns, "add", "table", "inet", TABLE)
    for chain, hook, match in (("out", "output", "oifname"), ("in", "input", "iifname")):
        nft(ns, "add", "chain", "inet", TABLE, chain, f"{{ type filter hook {hook} priority 0; }}")
        nft(
            ns,
            "add",
            "rule",
            "inet",
            TABLE,
            chain,
            match,
            "eth0",
            "numgen",
            "random",
            "mod",
            "100",
            "<",
            str(percent),
            "counter",
            "drop",
        )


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


@pytest.mark.integration
@pytest.mark.parametrize(
    "case",
    # (Known limit, in the note: with the world's default real-time deadline (dt = 10 ms) below
    # the 40 ms round trip through the proxy, every command of agents 3-4 misses and the world
    # flies them on stale commands until the airframes diverge; the delay case therefore runs
    # with --deadline-ms 100.)
    ["loss5", "delay20"],
)
def test_real_network_faults_stay_bounded(tmp_path, case):
    need_netns_and_nft()
    hosts = Hosts()
    procs: list[Proc] = []
    out = tmp_path / "run"
    logs = tmp_path / "logs"
    logs.mkdir()
    faults = tmp_path / "faults.toml"
    faults.write_text(FAULTS_TOML)
    run_id = f"nf-{case}-{os.getpid()}"
    nft_hosts: list[str] = []
    drops: dict[str, int] = {}

    def start(ns: str, name: str, *args: str) -> Proc:
        proc = Proc(ns, logs / f"{name}.log", *args)
        procs.append(proc)
        return proc

    def common(endpoint: str = ENDPOINT) -> list[str]:
        return ["--scenario", "paper", *SETS, "--run", run_id, "--connect", endpoint]

    role = ["--faults", str(faults), "--pace", "realtime"]
    # delay20: a command deadline covering the round trip through the proxy (2 x 2 x 20 ms plus
    # margin), so the world waits for host B's commands: lockstep then runs slower than real
    # time (pace realtime is a lower bound on the tick period).
    world_extra = ["--deadline-ms", str(4 * DELAY_MS + 20)] if case == "delay20" else []
    t_start = time.monotonic()
    try:
        hosts.create()
        # nft usable inside a namespace? (no nf_tables in the kernel -> skip with the reason)
        probe = nft(hosts.a, "list", "tables", check=False)
        if probe.returncode != 0:
            pytest.skip(f"nft refused inside a namespace: {probe.stderr.strip()}")
        start(hosts.r, "router", "-m", "common.router", "--listen", ENDPOINT).wait_ready(20)
        endpoint_b = ENDPOINT
        if case == "loss5":
            for ns in (hosts.a, hosts.b):
                nft_hosts.append(ns)
                add_loss(ns, LOSS_PERCENT)
        else:
            proxy = start(
                hosts.r,
                "delay-proxy",
                "-m",
                "tools.delay_proxy",
                "--listen",
                f"{ROUTER_IP}:{PROXY_PORT}",
                "--to",
                f"{ROUTER_IP}:7447",
                "--delay-ms",
                str(DELAY_MS),
            )
            proxy.wait_ready(15)
            endpoint_b = f"tcp/{ROUTER_IP}:{PROXY_PORT}"
        recorder = start(
            hosts.r,
            "recorder",
            "-m",
            "tools.recorder",
            *common(),
            "--out",
            str(out),
            "--no-plots",
            "--serve-cache",
            "--timeout",
            "90",
        )
        recorder.wait_ready(30)
        agents = []
        for j in range(1, N_UAVS + 1):
            ns, ep = (hosts.a, ENDPOINT) if j <= 2 else (hosts.b, endpoint_b)
            agents.append(
                start(ns, f"agent-{j}", "-m", "agent", "--id", str(j), *common(ep), *role)
            )
        for a in agents:
            a.wait_ready(30)
        start(hosts.r, "leader", "-m", "leader", *common())
        world = start(
            hosts.r, "world", "-m", "world", *common(), *role, *world_extra, "--start-timeout", "60"
        )
        assert world.wait(90) == 0, (logs / "world.log").read_text()[-3000:]
        assert recorder.wait(60) == 0, (logs / "recorder.log").read_text()[-3000:]
        for j, a in enumerate(agents, 1):
            assert a.wait(20) == 0, (logs / f"agent-{j}.log").read_text()[-3000:]
        drops = {ns: dropped(ns) for ns in nft_hosts}
    finally:
        for proc in reversed(procs):
            proc.kill()
        for ns in nft_hosts:
            nft(ns, "delete", "table", "inet", TABLE, check=False)
        hosts.close()
    assert all(ns not in ip("netns", "list").stdout for ns in (hosts.r, hosts.a, hosts.b))

    metrics = json.loads((out / "metrics.json").read_text())
    dist = metrics["distributed"]
    assert dist["complete"], dist
    rec = read_timeseries(out / "timeseries.parquet")
    h = np.linalg.norm(rec.h, axis=-1)  # (T', N-1)
    e = np.linalg.norm(rec.e, axis=-1)  # (T', N)
    assert np.isfinite(h).all() and np.isfinite(e).all()
    figures = {
        "case": case,
        "loss_percent": LOSS_PERCENT if case == "loss5" else 0,
        "delay_ms": DELAY_MS if case.startswith("delay") else 0,
        "world_deadline_ms": float(world_extra[1]) if world_extra else 10.0,
        "packets_dropped": sum(drops.values()),
        "ticks": dist["ticks"],
        "wall_s": round(dist["wall_s"], 3),
        "real_time_factor": dist["real_time_factor"],
        "deadline_misses": dist["deadline_misses"],
        "input_timeouts": dist["events"].get("input-timeout", 0),
        "events": dist["events"],
        "tick_latency_ms": dist["tick_latency_ms"],
        "max_h_m": float(h.max()),
        "max_h_after_1s_m": float(h[rec.t >= 1.0].max()),
        "final_h_m": float(h[-1].max()),
        "final_e_m": float(e[-1].max()),
        "test_wall_s": round(time.monotonic() - t_start, 1),
    }
    (tmp_path / "figures.json").write_text(json.dumps(figures, indent=2))
    print(f"\nFIGURES {json.dumps(figures)}")
    assert math.isfinite(figures["final_h_m"]) and figures["final_h_m"] < BOUND_M, figures
    assert figures["final_e_m"] < BOUND_M, figures
    if case == "loss5":
        assert figures["packets_dropped"] > 0, "nftables dropped nothing: the loss is not real"
