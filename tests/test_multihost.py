"""Several hosts on one machine: network namespaces joined by veth pairs through a bridge, every
address in 127.0.0.0/8 (route_localnet on), real processes over real Zenoh.

    host R  (namespace plt-r-<pid>): bridge br0 127.1.0.1/24; the router (listening on
            tcp/127.1.0.1:7447), the recorder, the world and the leader
    host A  (plt-a-<pid>): eth0 127.1.0.2/24; ``platoon agents --ids 1-2``
    host B  (plt-b-<pid>): eth0 127.1.0.3/24; ``platoon agents --ids 3-4``

A and B reach the router only through their veth link (their own loopback is another world), so
every message between an agent and the world, the leader or another host's agent crosses the
bridge. The recorded states must match tools.simulation.run within 1e-9.

The link is mutual TLS with user/password authentication and the run's access control
(``python -m platoon.common.credentials --tls``: a run CA, a certificate per role and one for the
router's address): every process connects to ``tls/127.1.0.1:7447`` with its own credentials
file, and a client from host A with a certificate of another CA, or none, is refused. Skipped
with the reason when the kernel refuses ``ip netns add`` (no root, no namespaces); everything
(processes, namespaces, links) is torn down in ``finally`` with bounded waits.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from platoon.common.credentials import main as make_credentials
from platoon.common.credentials import make_ca, make_cert
from platoon.model.scenario import load_scenario
from platoon.tools.check_sim import compare_recordings
from platoon.tools.simulation import run as simulate
from platoon.tools.timeseries import read_timeseries

ROOT = Path(__file__).resolve().parents[1]
SETS = ["--set", "n_uavs=4", "--set", "duration=2.5", "--set", "operator.segments=[]"]
ROUTER_IP = "127.1.0.1"
ENDPOINT = f"tls/{ROUTER_IP}:7447"

# run in host A: exit 0 if the router refused the session, 3 if it opened
ROGUE = """
import sys
from platoon.common.bus import BusError
from platoon.common.credentials import Credentials, Tls, load_credentials
from platoon.common.zenoh_bus import ZenohBus
good = load_credentials(sys.argv[2])
tls = None if sys.argv[3] == "-" else Tls(sys.argv[3], sys.argv[4], sys.argv[5])
try:
    ZenohBus(sys.argv[1], open_timeout=2.0, credentials=Credentials(good.user, good.password, tls))
except BusError:
    sys.exit(0)
sys.exit(3)
"""


def ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=10, check=check)


def sysctl(ns: str, key: str) -> None:
    ip("netns", "exec", ns, "sysctl", "-qw", f"{key}=1")


class Hosts:
    """Three namespaces on a bridge (see the module docstring); ``close()`` removes them."""

    def __init__(self) -> None:
        tag = os.getpid()
        self.r, self.a, self.b = f"plt-r-{tag}", f"plt-a-{tag}", f"plt-b-{tag}"
        self.names: list[str] = []

    def create(self) -> None:
        if shutil.which("ip") is None:
            pytest.skip("no `ip` command (iproute2) to create network namespaces")
        res = ip("netns", "add", self.r, check=False)
        if res.returncode != 0:
            pytest.skip(f"`ip netns add` refused: {res.stderr.strip()} (needs root and netns)")
        self.names.append(self.r)
        for ns in (self.a, self.b):
            ip("netns", "add", ns)
            self.names.append(ns)
        for ns in self.names:
            ip("-n", ns, "link", "set", "lo", "up")
            sysctl(ns, "net.ipv4.conf.all.route_localnet")
        ip("-n", self.r, "link", "add", "br0", "type", "bridge")
        ip("-n", self.r, "addr", "add", f"{ROUTER_IP}/24", "dev", "br0")
        ip("-n", self.r, "link", "set", "br0", "up")
        sysctl(self.r, "net.ipv4.conf.br0.route_localnet")
        for ns, end, addr in ((self.a, "va", "127.1.0.2"), (self.b, "vb", "127.1.0.3")):
            ip(*f"link add {end} netns {self.r} type veth peer name eth0 netns {ns}".split())
            ip("-n", self.r, "link", "set", end, "master", "br0")
            ip("-n", self.r, "link", "set", end, "up")
            ip("-n", ns, "addr", "add", f"{addr}/24", "dev", "eth0")
            ip("-n", ns, "link", "set", "eth0", "up")
            sysctl(ns, "net.ipv4.conf.eth0.route_localnet")

    def close(self) -> None:
        for ns in self.names:
            pids = ip("netns", "pids", ns, check=False).stdout.split()
            for pid in pids:
                with contextlib.suppress(ProcessLookupError, ValueError):
                    os.kill(int(pid), signal.SIGKILL)
        for ns in self.names:
            ip("netns", "del", ns, check=False)
        self.names = []


class Proc:
    """A process in a namespace, in its own process group, stdout read for READY."""

    def __init__(self, ns: str, log: Path, *args: str) -> None:
        env = os.environ | {"PYTHONPATH": str(ROOT), "PYTHONUNBUFFERED": "1"}
        self.log = open(log, "w")  # noqa: SIM115
        self.popen = subprocess.Popen(
            ["ip", "netns", "exec", ns, sys.executable, *args],
            cwd=ROOT,
            env=env,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=self.log,
            text=True,
            start_new_session=True,
        )
        self.out = ""
        self.ready = threading.Event()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.popen.stdout:
            self.out += line
            if line.startswith("READY"):
                self.ready.set()

    def wait_ready(self, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and self.popen.poll() is None:
            if self.ready.wait(0.05):
                return
        if not self.ready.is_set():
            pytest.fail(f"{self.popen.args[4:]} not READY within {timeout} s: {self.out}")

    def wait(self, timeout: float) -> int:
        try:
            return self.popen.wait(timeout)
        except subprocess.TimeoutExpired:
            pytest.fail(f"{self.popen.args[4:]} did not finish within {timeout} s")

    def kill(self) -> None:
        if self.popen.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.popen.pid, signal.SIGKILL)
        try:
            self.popen.wait(5)
        finally:
            self._reader.join(2)
            self.popen.stdout.close()
            self.log.close()


@pytest.mark.integration
def test_agents_on_two_other_hosts_reproduce_the_simulation(tmp_path):
    if os.geteuid() != 0:
        pytest.skip("network namespaces need root")
    hosts = Hosts()
    procs: list[Proc] = []
    out = tmp_path / "run"
    logs = tmp_path / "logs"
    logs.mkdir()
    run_id = f"mh-{os.getpid()}"

    def start(ns: str, name: str, module: str, *args: str) -> Proc:
        proc = Proc(ns, logs / f"{name}.log", "-m", module, *args)
        procs.append(proc)
        return proc

    secrets = tmp_path / "secrets"
    assert make_credentials(["--run", run_id, "--agents", "4", "--out", str(secrets), "--tls",
                             "--host", ROUTER_IP]) == 0  # fmt: skip
    rogue = tmp_path / "rogue"
    rogue.mkdir()
    make_ca(rogue, subject="another CA")
    make_cert(rogue, "world", f"world@{run_id}")

    def cred(role: str) -> list[str]:
        return ["--credentials", str(secrets / f"{role}.json")]

    common = ["--scenario", "paper", *SETS, "--run", run_id, "--connect", ENDPOINT]
    try:
        hosts.create()
        security = str(secrets / "router-security.json")
        start(hosts.r, "router", "platoon.common.router", "--listen", ENDPOINT,
              "--security", security).wait_ready(20)  # fmt: skip
        for tls in (
            [str(rogue / "ca.pem"), str(rogue / "world.pem"), str(rogue / "world.key")],
            [str(secrets / "ca.pem"), str(rogue / "world.pem"), str(rogue / "world.key")],
            ["-"],
        ):
            refused = Proc(hosts.a, logs / "rogue.log", "-c", ROGUE, ENDPOINT,
                           str(secrets / "world.json"), *tls)  # fmt: skip
            procs.append(refused)
            assert refused.wait(30) == 0, f"a client with {tls} was let in"
        recorder = start(hosts.r, "recorder", "platoon.tools.recorder", *common, *cred("recorder"),
                         "--out", str(out), "--no-plots", "--serve-cache",
                         "--timeout", "90")  # fmt: skip
        recorder.wait_ready(30)
        agents_a, agents_b = (
            start(ns, f"agents-{h}", "platoon.tools", "agents", "--ids", ids, *common,
                  "--credentials", str(secrets))
            for ns, h, ids in ((hosts.a, "a", "1-2"), (hosts.b, "b", "3-4"))
        )  # fmt: skip
        start(hosts.r, "leader", "platoon.leader", *common, *cred("leader"))
        world = start(hosts.r, "world", "platoon.world", *common, *cred("world"),
                      "--start-timeout", "60")  # fmt: skip
        assert world.wait(90) == 0, (logs / "world.log").read_text()[-3000:]
        assert recorder.wait(60) == 0, (logs / "recorder.log").read_text()[-3000:]
        assert agents_a.wait(20) == 0, (logs / "agents-a.log").read_text()[-3000:]
        assert agents_b.wait(20) == 0, (logs / "agents-b.log").read_text()[-3000:]
        # the agents of host A really talked to the router across the link
        assert "READY" in agents_a.out and "READY" in agents_b.out
    finally:
        for proc in reversed(procs):
            proc.kill()
        hosts.close()
    assert all(ns not in ip("netns", "list").stdout for ns in (hosts.r, hosts.a, hosts.b))
    scenario = load_scenario("paper", SETS[1::2])
    ref = simulate(scenario).recording
    cmp = compare_recordings(read_timeseries(out / "timeseries.parquet"), ref)
    assert cmp["passed"], cmp
    assert cmp["ticks_compared"] == scenario.n_ticks + 1
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["distributed"]["complete"] and metrics["distributed"]["refused"] == {}
    assert sum(metrics["distributed"]["filled"].values()) == 0
