"""Authentication, least privilege and hostile messages over real Zenoh and real processes.

One router with authentication and deny-by-default access control (common/access.py) serves
two runs' users plus two test users: ``forger``, which the test authorises to put on a few keys
of the attacked run (so that its messages reach the receivers, as from a compromised peer, and
show what the receivers refuse on their own), and ``observer``, which may read both runs. One
``platoon run --connect`` of 5 agents (module fixture) flies while the test attacks it with
agent 3's credentials (everything the ACL must stop) and with the forger's (everything the
receivers must stop); the run must complete and match the in-process simulation to 1e-9
(``--check-against-sim``), and every hostile message is refused where it lands.
"""

from __future__ import annotations

import json
import math
import os
import secrets
import signal
import stat
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import msgpack
import numpy as np
import pytest
from platoon.common import keys, wire
from platoon.common.access import Grant, access_control, ended_key, grants, tick_key
from platoon.common.bus import CACHE_KEY_BYTES, SUBSCRIPTION_BUDGET, BusError
from platoon.common.credentials import (
    Credentials,
    CredentialsError,
    load_credentials,
    make_run_credentials,
    router_security,
    save_credentials,
    write_private,
)
from platoon.common.router import free_port, start_router
from platoon.common.zenoh_bus import FIFO_CAPACITY, RX_MAX_MESSAGE, ZenohBus
from platoon.model.scenario import Scenario, load_scenario
from platoon.tools.processes import STOP_BOUND_S
from platoon.tools.recorder import PREPARED_LOG
from waiting import wait_until

pytestmark = pytest.mark.integration

RUN, OTHER, N = "attacked", "neighbour", 5
# the summary of a forged end at the world's last tick: taken, it would be the run's record
FORGED_SUMMARY = {"ticks": 7, "completed": True, "ended_by": None, "forged": True}
DURATION = 3.0  # [s] of flight: 300 ticks
ATTACK_AT = 40  # the world tick after which the attack starts
ROOT = Path(__file__).resolve().parents[1]


def forged(msg: wire.Message, **fields) -> bytes:
    """A checksummed frame of msg with fields replaced, bypassing encode's checks."""
    body = msgpack.unpackb(wire.strip_checksum(wire.encode(msg)))
    return wire.add_checksum(msgpack.packb(body | fields))


def world_end(sc: Scenario, detail: str) -> bytes:
    """The world's end event at the scenario's last tick."""
    end = wire.EventMsg(tick=sc.n_ticks, t=sc.n_ticks * sc.dt, source="world", kind="end",
                        detail=detail)  # fmt: skip
    return wire.encode(end)


def _user(folder: Path, grant: Grant) -> tuple[Path, str, Grant]:
    """The grant's user: its credentials file, its line of the users file, the grant."""
    name = grant.user
    cred = Credentials(name, secrets.token_urlsafe(24))
    return save_credentials(folder / f"{name}.json", cred), f"{name}:{cred.password}\n", grant


@pytest.fixture(scope="module")
def secured(tmp_path_factory):
    """The router (loopback, auth + ACL) and every credentials file."""
    base = tmp_path_factory.mktemp("security")
    run = make_run_credentials(base / "run", RUN, N)
    other = make_run_credentials(base / "other", OTHER, N)
    puts = (keys.vnf(RUN, 2), keys.leader_cmd(RUN), keys.uav_state(RUN, 2), tick_key(RUN),
            keys.events(RUN))  # fmt: skip
    forger = _user(base, Grant(user="forger", run_keys=keys.everything(RUN), puts=puts,
                               tokens=(keys.alive(RUN, "agent/3"),)))  # fmt: skip
    both = (keys.everything(RUN), keys.everything(OTHER))
    observer = _user(base, Grant(user="observer", run_keys=keys.everything(RUN), subscribes=both))
    users = run.users.read_text() + other.users.read_text() + forger[1] + observer[1]
    dictionary = write_private(base / "users.txt", users)
    acl = access_control([*grants(RUN, N), *grants(OTHER, N), forger[2], observer[2]])
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with start_router(endpoint, extra_config=router_security(str(dictionary), acl)):
        yield {
            "endpoint": endpoint,
            "run": run,
            "forger": load_credentials(forger[0]),
            "observer": load_credentials(observer[0]),
            "base": base,
        }


class Observer:
    """A reader of both runs: every sample it got, by key (payloads kept)."""

    def __init__(self, bus: ZenohBus) -> None:
        self.samples: list[tuple[str, bytes]] = []
        self.tick = -1
        self.world_tick = -1  # of the world's states: the forger cannot put uav/1/state
        self._subs = [bus.subscribe(keys.everything(RUN)), bus.subscribe(keys.everything(OTHER))]
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            for sub in self._subs:
                for s in sub.drain():
                    self.samples.append((s.key, s.payload))
                    if s.key == tick_key(RUN):
                        try:
                            self.tick = max(self.tick, wire.decode(s.payload, wire.TickMsg).tick)
                        except wire.DecodeError:
                            pass
                    elif s.key == keys.uav_state(RUN, 1):  # the world's alone (no forgeries)
                        msg = wire.decode(s.payload, wire.UavStateMsg)
                        self.world_tick = max(self.world_tick, msg.tick)
            time.sleep(0.002)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)

    def marked(self, marker: bytes) -> list[str]:
        return [k for k, p in self.samples if marker in p]


@pytest.fixture(scope="module")
def attacked(secured):
    """A 5-agent run flown through the attack; what was sent and what came through."""
    base, ep = secured["base"], secured["endpoint"]
    out = base / "out"
    argv = [sys.executable, "-m", "platoon.tools", "run", "paper", "--agents", str(N),
            "--set", f"duration={DURATION}", "--connect", ep,
            "--credentials", str(secured["run"].folder), "--run-id", RUN, "--out", str(out),
            "--no-monitor", "--no-plots", "-q", "--check-against-sim"]  # fmt: skip
    sc = load_scenario("paper", [f"n_uavs={N}", f"duration={DURATION}"])
    last_tick = wire.TickMsg(tick=sc.n_ticks, t=sc.n_ticks * sc.dt)
    t0 = time.monotonic()
    sent: dict[str, int] = {}
    denied_markers: dict[str, bytes] = {}
    ps_text = ""
    with (
        ZenohBus(ep, credentials=secured["observer"]) as obs_bus,
        ZenohBus(ep, credentials=load_credentials(secured["run"].of("agent/3"))) as as_agent3,
        ZenohBus(
            ep, credentials=load_credentials(secured["run"].of("supervisor"))
        ) as as_supervisor,
        ZenohBus(ep, credentials=secured["forger"]) as forger,
    ):
        observer = Observer(obs_bus)
        snoop = as_agent3.subscribe(keys.uav_state(RUN, 5))  # not agent 3's: nothing comes
        proc = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        try:
            wait_until(lambda: observer.tick >= ATTACK_AT, 120, f"world tick {ATTACK_AT}")
            ps_text = subprocess.run(["ps", "-efww"], capture_output=True, text=True).stdout
            listening = listeners(descendants(proc.pid, ps_text))
            k = observer.tick
            # 1. agent 3's credentials on keys that are not its own: the router drops them
            for name, key in [
                ("vnf/4", keys.vnf(RUN, 4)),
                ("uav/4/cmd", keys.uav_cmd(RUN, 4)),
                ("leader/cmd", keys.leader_cmd(RUN)),
                ("uav/3/state", keys.uav_state(RUN, 3)),
                ("other run vnf/3", keys.vnf(OTHER, 3)),
                ("outside the scheme", f"{keys.run_prefix(RUN)}/junk"),
                ("world/ended", ended_key(RUN)),
            ]:
                marker = f"forbidden:{name}".encode()
                denied_markers[name] = marker
                as_agent3.publisher(key).put(marker + b"\x00" * 64)
                sent[f"agent 3 -> {name}"] = 1
            # the world's end with the supervisor's credentials (it may ask for an end, on
            # world/end, but only the world may put world/ended): the router drops it
            marker = b"forbidden:supervisor world/ended"
            denied_markers["supervisor -> world/ended"] = marker
            as_supervisor.publisher(ended_key(RUN)).put(world_end(sc, marker.decode()))
            sent["supervisor -> world/ended"] = 1
            # 2. the forger's messages, each on a key it may put: the receivers refuse them
            vnf2 = wire.VnfMsg(j=2, tick=k, t=k * sc.dt, p=np.zeros(3), R=np.eye(3), s=15.0,
                               s_dot=0.0, w=np.zeros(3), w_dot=np.zeros(3), s_ddot=0.0,
                               u_LI=0.0, theta=0.0)  # fmt: skip
            cmd = wire.LeaderCmdMsg(tick=k + 150, t=(k + 150) * sc.dt, u=np.zeros(3),
                                    u_dot=np.zeros(3))  # fmt: skip
            state2 = next(
                wire.decode(p, wire.UavStateMsg)
                for key, p in list(observer.samples)
                if key == keys.uav_state(RUN, 2)
            )
            huge_u = wire.LeaderCmdMsg(tick=k + 150, t=cmd.t, u=np.array([0.0, 1e300, 0.0]),
                                       u_dot=np.zeros(3))  # fmt: skip
            as_vnf1 = replace(vnf2, j=1, tick=k + 190)
            attacks = [
                ("tick 1e9 on vnf/2", keys.vnf(RUN, 2), forged(vnf2, tick=10**9)),
                ("tick 1e9 on leader/cmd", keys.leader_cmd(RUN), forged(cmd, tick=10**9)),
                ("tick 1e9 on uav/2/state", keys.uav_state(RUN, 2), forged(state2, tick=10**9)),
                ("u2 = 1e300 on leader/cmd", keys.leader_cmd(RUN), wire.encode(huge_u)),
                ("NaN on leader/cmd", keys.leader_cmd(RUN), forged(cmd, u=[0.0, math.nan, 0.0])),
                ("wrong version on uav/2/state", keys.uav_state(RUN, 2), forged(state2, schema=2)),
                ("wrong sender on vnf/2", keys.vnf(RUN, 2), wire.encode(as_vnf1)),
                ("replay on uav/2/state", keys.uav_state(RUN, 2), wire.encode(state2)),
                # above the wire's limit, below Zenoh's receive limit: the receiver refuses it
                ("huge payload on vnf/2", keys.vnf(RUN, 2), b"\x8f" + os.urandom(100_000)),
                # above Zenoh's receive limit: the router drops it, no receiver sees it
                ("1 MiB payload on vnf/2", keys.vnf(RUN, 2), b"\x8f" + os.urandom(1 << 20)),
                ("body rate 500 rad/s on vnf/2", keys.vnf(RUN, 2),
                 forged(vnf2, tick=k + 200, w=[0.0, 0.0, 500.0])),
                ("forged last world tick", tick_key(RUN), wire.encode(last_tick)),
                ("forged end", keys.events(RUN), world_end(sc, "forged")),
            ]  # fmt: skip
            for name, key, payload in attacks:
                forger.publisher(key).put(payload)
                sent[f"forger: {name}"] = 1
            token = forger.liveliness_token(keys.alive(RUN, "agent/3"))
            sent["forger: foreign liveliness token alive/agent/3"] = 1
            # an end at exactly the world's last tick, on the events key, after a forged
            # announcement of that tick within the bound a receiver of world/tick allows, 20
            # ticks before the world gets there (so that both land before the world's own end)
            wait_until(lambda: observer.world_tick >= sc.n_ticks - 20, 240, "world tick n - 20")
            forger.publisher(tick_key(RUN)).put(wire.encode(last_tick))
            forger.publisher(keys.events(RUN)).put(world_end(sc, json.dumps(FORGED_SUMMARY)))
            sent["forger: last tick announced 20 ticks early"] = 1
            sent["forger: end at the world's last tick on events"] = 1
            try:
                output, _ = proc.communicate(timeout=240)
            finally:
                token.undeclare()
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
            observer.close()
        snooped = snoop.drain()
    return {
        "rc": proc.returncode,
        "output": output.decode(errors="replace"),
        "out": out,
        "observer": observer,
        "snooped": snooped,
        "sent": sent,
        "denied_markers": denied_markers,
        "ps": ps_text,
        "listening": listening,
        "wall_s": time.monotonic() - t0,
        "attack_tick": k,
    }


def descendants(pid: int, ps_text: str) -> set[int]:
    """pid and every process below it, from ``ps -ef`` output."""
    children: dict[int, list[int]] = {}
    for line in ps_text.splitlines()[1:]:
        parts = line.split()
        if len(parts) > 2 and parts[1].isdigit() and parts[2].isdigit():
            children.setdefault(int(parts[2]), []).append(int(parts[1]))
    out, todo = set(), [pid]
    while todo:
        p = todo.pop()
        if p not in out:
            out.add(p)
            todo += children.get(p, [])
    return out


def listeners(pids: set[int]) -> list[str]:
    """The local addresses the processes pids listen on (TCP and UDP, ``ss -lntup``)."""
    text = subprocess.run(["ss", "-lntupH"], capture_output=True, text=True).stdout
    out = []
    for line in text.splitlines():
        if any(f"pid={p}," in line for p in pids):
            out.append(line.split()[4])
    return out


def _log(out: Path, role: str) -> str:
    return (out / "logs" / f"{role}.log").read_text(errors="replace")


# --- authentication


def test_a_client_without_credentials_cannot_connect(secured):
    with pytest.raises(BusError):
        ZenohBus(secured["endpoint"], open_timeout=1.0)
    wrong = Credentials(secured["forger"].user, "not-the-password")
    with pytest.raises(BusError):
        ZenohBus(secured["endpoint"], open_timeout=1.0, credentials=wrong)


def test_the_embedded_router_refuses_clients_without_credentials(tmp_path):
    creds = make_run_credentials(tmp_path / "c", "embedded", 2)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cmd = [sys.executable, "-m", "platoon.common.router", "--listen", endpoint,
           "--security", str(creds.router), "--log-level", "WARNING"]  # fmt: skip
    with subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, text=True) as router:
        try:
            assert router.stdout is not None
            assert router.stdout.readline().startswith("READY")
            with pytest.raises(BusError):
                ZenohBus(endpoint, open_timeout=1.0)
            with ZenohBus(endpoint, credentials=load_credentials(creds.of("monitor"))) as bus:
                sub = bus.subscribe(keys.everything("embedded"))
                with ZenohBus(endpoint, credentials=load_credentials(creds.of("world"))) as w:
                    w.publisher(keys.uav_state("embedded", 1)).put(b"x")
                    got = wait_until(sub.drain, 10, "the world's state at the monitor")
                assert [s.key for s in got] == [keys.uav_state("embedded", 1)]
        finally:
            router.terminate()
            router.wait(10)


def test_credentials_files_are_private(tmp_path):
    creds = make_run_credentials(tmp_path / "c", "private", 3)
    assert stat.S_IMODE(creds.folder.stat().st_mode) == 0o700
    files = [*creds.roles.values(), creds.router, creds.users]
    assert len(creds.roles) == 5 + 3  # world, leader, recorder, monitor, supervisor, 3 agents
    for f in files:
        assert stat.S_IMODE(f.stat().st_mode) == 0o600, f
    users = {c.user for c in map(load_credentials, creds.roles.values())}
    assert len(users) == len(creds.roles)  # one user per role instance
    creds.of("agent/2").chmod(0o644)
    with pytest.raises(CredentialsError, match="chmod 600"):
        load_credentials(creds.of("agent/2"))


# --- the attacked run


@pytest.mark.slow
def test_the_attacked_run_completes_and_matches_the_simulation(attacked):
    assert attacked["rc"] == 0, attacked["output"][-3000:]
    metrics = json.loads((attacked["out"] / "metrics.json").read_text())
    check = metrics["check_against_sim"]
    assert check["passed"] and check["max_abs_diff"] <= 1e-9, check
    assert metrics["distributed"]["complete"]
    assert not metrics["diverged"]
    # the world's own end, not the one forged at its last tick: the folder is a clean run's
    world = metrics["distributed"]["world"]
    n = load_scenario("paper", [f"duration={DURATION}"]).n_ticks
    assert world["ticks"] == n + 1 and "forged" not in world, world
    assert metrics["distributed"]["refused"]["not-owner"] >= 2  # both forged ends on events
    processes = json.loads((attacked["out"] / "processes.json").read_text())
    assert processes["refused_end_events"] >= 2
    assert attacked["attack_tick"] < load_scenario("paper", [f"duration={DURATION}"]).n_ticks - 50


@pytest.mark.slow
def test_agent_3_cannot_put_on_keys_that_are_not_its_own(attacked):
    obs = attacked["observer"]
    assert obs.tick > 0 and len(obs.samples) > 1000  # it saw the run
    for name, marker in attacked["denied_markers"].items():
        assert obs.marked(marker) == [], name


@pytest.mark.slow
def test_nothing_of_the_run_listens_beyond_loopback(attacked):
    for address in attacked["listening"]:
        assert address.startswith(("127.", "[::ffff:127.")), address


@pytest.mark.slow
def test_agent_3_cannot_subscribe_to_another_uavs_state(attacked):
    obs = attacked["observer"]
    assert sum(1 for k, _ in obs.samples if k == keys.uav_state(RUN, 5)) > 100
    assert attacked["snooped"] == []


@pytest.mark.slow
def test_every_forged_message_is_refused_where_it_lands(attacked):
    out = attacked["out"]
    agent1, agent2, agent3 = (_log(out, f"agent-{j}") for j in (1, 2, 3))
    vnf2, cmd, state2 = keys.vnf(RUN, 2), keys.leader_cmd(RUN), keys.uav_state(RUN, 2)
    expected = [
        (agent3, vnf2, "out-of-range"),  # tick 1e9
        (agent3, vnf2, "too-large"),  # 1 MB
        (agent3, vnf2, "wrong-sender"),
        (agent3, vnf2, "implausible"),  # 500 rad/s
        (agent1, cmd, "out-of-range"),  # tick 1e9
        (agent1, cmd, "implausible"),  # u2 = 1e300
        (agent1, cmd, "non-finite"),
        (agent2, state2, "out-of-range"),  # tick 1e9
        (agent2, state2, "unknown-version"),
    ]
    for log, key, reason in expected:
        assert f"refused on {key} ({reason}" in log, (key, reason)
    replay = [f"refused on {state2} ({r}" in agent2 for r in ("duplicate", "out-of-order", "stale")]
    assert any(replay)
    leader = _log(out, "leader")
    assert f"refused on {tick_key(RUN)} (too-far-ahead" in leader
    recorder = _log(out, "recorder")
    assert "refused (not-owner" in recorder and "from 'world'" in recorder
    assert f"refused (implausible, #1): {vnf2}" in recorder  # not stored as the run's data
    print("\nhostile messages sent:", json.dumps(attacked["sent"], indent=1))
    print(f"attacked run wall time {attacked['wall_s']:.1f} s, attack at tick "
          f"{attacked['attack_tick']}")  # fmt: skip


@pytest.mark.slow
def test_credentials_are_files_only_their_owner_reads_and_never_on_a_command_line(
    attacked, secured
):
    ps = attacked["ps"]
    assert "--credentials" in ps and "agent.3.json" in ps  # the children were running
    for role, path in secured["run"].roles.items():
        assert stat.S_IMODE(path.stat().st_mode) == 0o600, role
        assert load_credentials(path).password not in ps, role


# --- floods: memory stays bounded, and SIGINT stops every role within its grace

FLOODED, STOPPED, N_FLOOD = "flooded", "stopped", 3
JUNK = 200 << 20  # [bytes] of junk per flood
# [bytes] the recorder's and the monitor's growth while it lands, from their budgets: what a role
# buffers of its subscription to the run is at most SUBSCRIPTION_BUDGET, twice while a batch
# taken from it is decoded and the next one arrives; the recorder's last-value cache keeps at most
# CACHE_KEY_BYTES of each of the 4 junk keys; and 16 MiB for the allocator and the rest
RSS_BOUND = 2 * SUBSCRIPTION_BUDGET + 4 * CACHE_KEY_BYTES + (16 << 20)
# [bytes] an agent's and the world's growth: each of its FIFO channels (two) holds at most
# FIFO_CAPACITY samples of at most RX_MAX_MESSAGE bytes (common/zenoh_bus.py), and 16 MiB
CHANNEL_RSS_BOUND = 2 * FIFO_CAPACITY * RX_MAX_MESSAGE + (16 << 20)


def flood_grant(run: str) -> Grant:
    return Grant(
        user=f"flooder@{run}",
        run_keys=keys.everything(run),
        puts=(keys.vnf(run, 2), keys.uav_state(run, 2), keys.leader_cmd(run), keys.events(run)),
        subscribes=(tick_key(run),),
    )


@pytest.fixture(scope="module")
def flood_router(tmp_path_factory):
    """A router (auth + ACL) for two 3-agent runs and a flooder allowed to put on a few of
    their keys (a compromised peer: what reaches the receivers)."""
    base = tmp_path_factory.mktemp("flood")
    runs = {r: make_run_credentials(base / r, r, N_FLOOD) for r in (FLOODED, STOPPED)}
    flooders = {r: _user(base, flood_grant(r)) for r in runs}
    users = "".join(c.users.read_text() for c in runs.values())
    users += "".join(f[1] for f in flooders.values())
    dictionary = write_private(base / "users.txt", users)
    acl = access_control(
        [g for r in runs for g in grants(r, N_FLOOD)] + [f[2] for f in flooders.values()]
    )
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with start_router(endpoint, extra_config=router_security(str(dictionary), acl)):
        yield {
            "endpoint": endpoint,
            "base": base,
            "runs": runs,
            "flooders": {r: load_credentials(f[0]) for r, f in flooders.items()},
        }


def run_argv(router: dict, run: str, out: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "platoon.tools", "run", "paper", "--agents", str(N_FLOOD),
            "--connect", router["endpoint"], "--credentials", str(router["runs"][run].folder),
            "--run-id", run, "--out", str(out), "--no-plots", *extra]  # fmt: skip


def world_tick(bus: ZenohBus, run: str):
    """A function giving the newest world tick seen so far (-1: none yet)."""
    sub = bus.subscribe(tick_key(run))
    seen = [-1]

    def newest() -> int:
        for s in sub.drain():
            seen[0] = max(seen[0], wire.decode(s.payload, wire.TickMsg).tick)
        return seen[0]

    return newest


def rss(pid: int, field: str = "VmRSS") -> int:
    """A process's resident set (or its peak, ``VmHWM``) [bytes]; 0 once it is gone."""
    try:
        text = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return 0
    lines = [ln for ln in text.splitlines() if ln.startswith(field + ":")]
    return int(lines[0].split()[1]) * 1024 if lines else 0  # none: a zombie


def role_pids(root: int) -> dict[str, int]:
    """The pids of the recorder, the monitor, the world and the agents (``agent/<j>``) below
    the supervisor ``root``."""
    ps = subprocess.run(["ps", "-efww"], capture_output=True, text=True).stdout
    below = descendants(root, ps)
    out = {}
    for line in ps.splitlines()[1:]:
        _, pid, *_, args = line.split(None, 7)  # UID PID PPID C STIME TTY TIME CMD
        argv = (args + " ") if int(pid) in below else ""
        for role, module in (
            ("recorder", "platoon.tools.recorder"),
            ("monitor", "platoon.monitor"),
            ("world", "platoon.world"),
            ("agent", "platoon.agent"),
        ):
            if f"-m {module} " in argv:
                words = argv.split()
                name = f"agent/{words[words.index('--id') + 1]}" if role == "agent" else role
                out[name] = int(pid)
    return out


def junk_frames(run: str, k: int, dt: float) -> list[tuple[str, bytes]]:
    """One round of junk on the flooder's keys: random bytes just under the wire's payload
    limit, a checksummed 1 MiB frame (above Zenoh's receive limit), and well-formed messages
    with ticks far ahead."""
    vnf2 = wire.VnfMsg(j=2, tick=k, t=k * dt, p=np.zeros(3), R=np.eye(3), s=15.0, s_dot=0.0,
                       w=np.zeros(3), w_dot=np.zeros(3), s_ddot=0.0, u_LI=0.0,
                       theta=0.0)  # fmt: skip
    cmd = wire.LeaderCmdMsg(tick=k, t=k * dt, u=np.zeros(3), u_dot=np.zeros(3))
    big = os.urandom(wire.MAX_PAYLOAD - 64)
    return [
        (keys.vnf(run, 2), big),
        (keys.events(run), big),
        (keys.uav_state(run, 2), big),
        (keys.vnf(run, 2), os.urandom(1 << 20)),
        (keys.vnf(run, 2), forged(vnf2, tick=k + 10**6)),
        (keys.leader_cmd(run), forged(cmd, tick=k + 5000)),
    ]


class Flood:
    """Junk rounds (junk_frames) on a thread until ``JUNK`` bytes are out, with the world's tick
    of each round; ``sent`` counts bytes, ``done`` is set at the end."""

    def __init__(self, bus: ZenohBus, run: str, tick, dt: float, limit: int = JUNK) -> None:
        self.limit = limit
        self.sent = 0
        self.rounds = 0
        self.done = threading.Event()
        self.stop = threading.Event()
        self._pubs: dict[str, object] = {}
        self._args = (bus, run, tick, dt)
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        bus, run, tick, dt = self._args
        try:
            while self.sent < self.limit and not self.stop.is_set():
                for key, frame in junk_frames(run, max(tick(), 0), dt):
                    pub = self._pubs.get(key) or self._pubs.setdefault(key, bus.publisher(key))
                    pub.put(frame)  # type: ignore[attr-defined]
                    self.sent += len(frame)
                self.rounds += 1
        except BusError:
            pass  # the run is gone
        finally:
            self.done.set()


@pytest.mark.slow
def test_a_flood_of_junk_leaves_memory_bounded_and_the_run_equal_to_the_simulation(flood_router):
    """200 MB of junk under the run's prefix while a 3-agent run flies (with the monitor): the
    recorder's and the monitor's resident memory grow by less than RSS_BOUND, the agents' (the
    junk's receivers) and the world's by less than CHANNEL_RSS_BOUND, and the run completes
    equal to the simulation."""
    out = flood_router["base"] / "flooded-out"
    sc = load_scenario("paper", [f"n_uavs={N_FLOOD}", "duration=4"])
    argv = run_argv(flood_router, FLOODED, out, "--set", "duration=4", "--pace", "realtime",
                    "--check-against-sim", "-q")  # fmt: skip
    t0 = time.monotonic()
    growth: dict[str, int] = {}
    with ZenohBus(flood_router["endpoint"], credentials=flood_router["flooders"][FLOODED]) as bus:
        tick = world_tick(bus, FLOODED)
        proc = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        try:
            wait_until(lambda: tick() >= 50, 180, "world tick 50")
            log = out / "logs" / "recorder.log"  # its imports before the baseline, not in it
            wait_until(lambda: PREPARED_LOG in log.read_text(), 60, "the recorder prepared")
            pids = role_pids(proc.pid)
            agents = {f"agent/{j}" for j in range(1, N_FLOOD + 1)}
            assert set(pids) == {"recorder", "monitor", "world", *agents}, pids
            base = {role: rss(pid) for role, pid in pids.items()}
            peak = dict(base)
            flood = Flood(bus, FLOODED, tick, sc.dt)
            while not flood.done.wait(0.02):
                for role, pid in pids.items():
                    peak[role] = max(peak[role], rss(pid))
            for _ in range(25):  # what is still queued lands within half a second
                for role, pid in pids.items():
                    peak[role] = max(peak[role], rss(pid))
                time.sleep(0.02)
            flood_end_tick = tick()
            growth = {role: peak[role] - base[role] for role in pids}
            output, _ = proc.communicate(timeout=120)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    text = output.decode(errors="replace")
    print(f"\n200 MB flood: {flood.sent / 1e6:.0f} MB in {flood.rounds} rounds, until world tick "
          f"{flood_end_tick} of {sc.n_ticks}; growth " + ", ".join(
              f"{r} {g / 1e6:.1f} MB" for r, g in growth.items())
          + f"; wall {time.monotonic() - t0:.1f} s")  # fmt: skip
    assert flood.sent >= JUNK
    assert proc.returncode == 0, text[-3000:]
    metrics = json.loads((out / "metrics.json").read_text())
    check = metrics["check_against_sim"]
    assert check["passed"] and check["max_abs_diff"] <= 1e-9, check
    for role, g in growth.items():
        assert g <= (RSS_BOUND if role in ("recorder", "monitor") else CHANNEL_RSS_BOUND), growth
    over = metrics["distributed"]["over_budget"]  # refusals beyond it are counted, never silent
    assert over["budget_bytes"] == SUBSCRIPTION_BUDGET and over["peak_bytes"] <= SUBSCRIPTION_BUDGET
    print(f"recorder: subscription peak {over['peak_bytes'] / 1e6:.1f} MB of "
          f"{SUBSCRIPTION_BUDGET / 1e6:.1f}, refused beyond it {over['by_key']}")  # fmt: skip


@pytest.mark.slow
def test_sigint_during_a_flood_stops_every_role_within_its_grace(flood_router):
    """SIGINT to ``platoon run`` while far-ahead ticks, oversized frames and junk pour in: every
    role stops on SIGINT within its grace (no SIGKILL: processes.json and the supervisor's log),
    and nothing of the run is left."""
    out = flood_router["base"] / "stopped-out"
    sc = load_scenario("paper", [f"n_uavs={N_FLOOD}"])
    argv = run_argv(flood_router, STOPPED, out, "--set", "duration=10", "--pace", "realtime",
                    "--no-monitor")  # fmt: skip
    with ZenohBus(flood_router["endpoint"], credentials=flood_router["flooders"][STOPPED]) as bus:
        tick = world_tick(bus, STOPPED)
        proc = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        flood = None
        try:
            wait_until(lambda: tick() >= 20, 180, "world tick 20")
            flood = Flood(bus, STOPPED, tick, sc.dt, limit=1 << 40)
            wait_until(lambda: flood.rounds >= 20, 60, "20 rounds of the flood")
            t0 = time.monotonic()
            proc.send_signal(signal.SIGINT)
            output, _ = proc.communicate(timeout=30)
            stop_s = time.monotonic() - t0
        finally:
            if flood is not None:
                flood.stop.set()
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    text = output.decode(errors="replace")
    print(f"\nSIGINT after {flood.rounds} rounds of the flood at world tick {tick()}: "
          f"stopped in {stop_s:.2f} s (rc {proc.returncode})")  # fmt: skip
    # each role within its grace: the supervisor SIGKILLs whatever is left after it, so no
    # SIGKILL is the test; the whole stop, the supervisor's records included, generously bounded
    assert "did not stop on SIGINT" not in text, text[-3000:]
    assert stop_s <= 3 * STOP_BOUND_S, (stop_s, text[-3000:])
    doc = json.loads((out / "processes.json").read_text())
    assert doc["stopped_by"] == "SIGINT"
    roles = {p["role"]: p for p in doc["processes"]}
    assert {"world", "leader", "recorder", "agent/1", "agent/3"} <= set(roles), sorted(roles)
    for role, p in roles.items():
        assert p["exit_code"] is not None and p["exit_code"] != -signal.SIGKILL, (role, p)
    ps = subprocess.run(["ps", "-eo", "pid"], capture_output=True, text=True).stdout.split()
    left = {p["pid"] for p in roles.values()} & {int(x) for x in ps[1:]}
    assert not left, left
