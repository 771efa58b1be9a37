"""The run's access control (common/access.py) and credentials files (common/credentials.py):
least privilege per role instance, every key inside the run, files only their owner reads.
Unit tests; tests/test_security.py checks the same rules on a real router."""

from __future__ import annotations

import json
import os
import stat

import numpy as np
import pytest
from platoon.common import access, keys, roles, wire
from platoon.common.bus import InMemoryHub, Sample
from platoon.common.credentials import (
    Credentials,
    CredentialsError,
    client_config,
    load_credentials,
    make_run_credentials,
    save_credentials,
)
from platoon.model.keyexpr import includes
from platoon.model.scenario import load_scenario
from platoon.tools.recorder import Recorder, RecorderConfig
from platoon.tools.supervisor import RunConfig, Supervisor

RUN = "r1"


def test_agent_grants_are_its_own_keys_only():
    g = access.agent_grant(RUN, 3)
    p = keys.run_prefix(RUN)
    assert g.user == "agent.3@r1"
    assert set(g.puts) == {f"{p}/uav/3/cmd", f"{p}/vnf/3", f"{p}/events"}
    assert set(g.subscribes) == {f"{p}/uav/3/state", f"{p}/vnf/2"}
    assert g.tokens == (f"{p}/alive/agent/3",)
    assert set(g.queries) == {f"{p}/vnf/3", f"{p}/vnf/2"}
    assert g.queryables == () and g.watches == ()
    head = access.agent_grant(RUN, 1)
    assert f"{p}/leader/cmd" in head.subscribes and f"{p}/leader/cmd" in head.queries


def test_roles_grants():
    p = keys.run_prefix(RUN)
    world = access.role_grant(RUN, "world")
    assert set(world.puts) == {f"{p}/uav/*/state", f"{p}/world/tick", f"{p}/world/ended",
                               f"{p}/events"}  # fmt: skip
    for name in access.ROLES:  # the world's end is the world's alone
        assert (f"{p}/world/ended" in access.role_grant(RUN, name).puts) == (name == "world")
    assert f"{p}/world/ended" not in access.agent_grant(RUN, 1).puts
    assert access.ended_key(RUN) == roles.world_ended_key(RUN) == f"{p}/world/ended"
    assert f"{p}/world/end" in world.subscribes  # an end request (the operator's q)
    leader = access.role_grant(RUN, "leader")
    assert set(leader.puts) == {f"{p}/leader/cmd", f"{p}/events", f"{p}/world/end"}
    assert set(access.role_grant(RUN, "supervisor").puts) == {f"{p}/events", f"{p}/world/end"}
    assert f"{p}/events" in leader.subscribes  # the world's pace, for the status line
    for name, puts in (("recorder", (f"{p}/events", f"{p}/recorder/verdict")),
                       ("monitor", (f"{p}/events",))):  # fmt: skip
        g = access.role_grant(RUN, name)
        assert g.puts == puts and g.subscribes == (f"{p}/**",)
    assert access.role_grant(RUN, "recorder").queryables == (f"{p}/**",)
    assert access.role_grant(RUN, "monitor").queryables == ()
    with pytest.raises(ValueError):
        access.role_grant(RUN, "intruder")


def test_every_rule_stays_inside_its_run_and_denies_by_default():
    acl = access.access_control(access.grants(RUN, 4) + access.grants("r2", 4))
    assert acl["enabled"] and acl["default_permission"] == "deny"
    assert all(r["permission"] == "allow" for r in acl["rules"])
    by_user = {s["id"]: s["usernames"] for s in acl["subjects"]}
    assert len(by_user) == 2 * (5 + 4)
    rules = {r["id"]: r for r in acl["rules"]}
    for policy in acl["policies"]:
        (user,) = policy["subjects"]
        run = user.split("@")[1]
        for rid in policy["rules"]:
            assert rid.startswith(f"{user}:")
            for ke in rules[rid]["key_exprs"]:
                assert includes(keys.everything(run), ke), (user, ke)
    # an agent may put nothing another agent owns
    a3 = access.agent_grant(RUN, 3)
    for ke in (
        keys.vnf(RUN, 4),
        keys.uav_cmd(RUN, 4),
        keys.leader_cmd(RUN),
        keys.uav_state(RUN, 3),
    ):
        assert not any(includes(own, ke) for own in a3.puts), ke


def test_credentials_round_trip_and_refusals(tmp_path):
    path = save_credentials(tmp_path / "c.json", Credentials("u@r", "pw"))
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    cred = load_credentials(path)
    assert cred == Credentials("u@r", "pw") and "pw" not in repr(cred)
    assert client_config(cred) == {
        "transport/auth/usrpwd/user": "u@r",
        "transport/auth/usrpwd/password": "pw",
    }
    bad = tmp_path / "bad.json"
    for text, match in [
        ("not json", "not JSON"),
        (json.dumps({"user": "u"}), "needs"),
        (json.dumps({"user": "a:b", "password": "p"}), "no ':'"),
        (json.dumps({"user": "u", "password": "p", "x": 1}), "unknown field"),
    ]:
        bad.unlink(missing_ok=True)
        bad.write_text(text)
        bad.chmod(0o600)
        with pytest.raises(CredentialsError, match=match):
            load_credentials(bad)
    with pytest.raises(CredentialsError, match="cannot read"):
        load_credentials(tmp_path / "missing.json")


def test_run_credentials_are_fresh(tmp_path):
    a = make_run_credentials(tmp_path / "a", RUN, 2)
    b = make_run_credentials(tmp_path / "b", RUN, 2)
    pa = load_credentials(a.of("agent/1")).password
    pb = load_credentials(b.of("agent/1")).password
    assert pa != pb and len(pa) >= 32
    lines = a.users.read_text().splitlines()
    assert len(lines) == 5 + 2 and all(":" in ln for ln in lines)


def test_the_recorder_takes_the_end_only_from_the_worlds_key(tmp_path):
    """The world's end comes on world/ended, which only the world may put: an ``end`` on the
    events key (every role's), even one naming the world at the run's last tick after the world
    announced it, is refused and counted; on the world's key, the first end is taken."""
    sc = load_scenario("paper", ["n_uavs=2", "duration=2"])  # 200 ticks
    rec = Recorder(RecorderConfig(scenario=sc, run=RUN, out=tmp_path, plots=False))

    def end(key: str, source: str = "world", kind: str = "end", stamp: float = 1.0) -> None:
        ev = wire.EventMsg(tick=sc.n_ticks, t=sc.n_ticks * sc.dt, source=source, kind=kind,
                           detail="")  # fmt: skip
        rec.take([Sample(key, wire.encode(ev))], stamp)

    for k in range(sc.n_ticks + 1):  # the world announced its last tick
        rec.take(
            [Sample(access.tick_key(RUN), wire.encode(wire.TickMsg(tick=k, t=k * sc.dt)))], 0.5
        )
    end(keys.events(RUN))  # forged: at the last tick, naming the world
    end(keys.events(RUN), source="agent/1")
    rec.take([Sample(access.ended_key(RUN), b"\x93garbage")], 1.0)
    end(access.ended_key(RUN), kind="pace")
    assert rec.end_at is None
    assert rec.counters.refused == {"not-owner": 3, "malformed": 1}
    assert "end" not in rec.counters.events
    end(access.ended_key(RUN), stamp=2.0)
    end(access.ended_key(RUN), stamp=3.0)  # the same end again (a copy): taken once
    assert rec.end_at == 2.0 and rec.counters.events["end"] == 1


def test_the_supervisor_takes_only_the_worlds_end(tmp_path):
    """The supervisor takes the world's end only from world/ended (only the world may put it):
    an ``end`` on the events key, whatever it claims, is refused and counted; the verdict reads
    the world's own summary."""
    sup = Supervisor(RunConfig(scenario="paper", agents=2, out=tmp_path / "run", quiet=True,
                               overrides=("duration=1",)))  # fmt: skip
    n = sup.scenario.n_ticks
    hub = InMemoryHub()
    sup._events_sub = hub.bus("supervisor").subscribe(keys.events(sup.run_id))
    sup._tick_sub = hub.bus("supervisor").subscribe(access.tick_key(sup.run_id))
    sup._ended_sub = hub.bus("supervisor").subscribe(access.ended_key(sup.run_id))
    events = hub.bus("forger").publisher(keys.events(sup.run_id))
    ended = hub.bus("world").publisher(access.ended_key(sup.run_id))
    ticks = hub.bus("world").publisher(access.tick_key(sup.run_id))

    def end(pub, tick: int, summary: dict, source: str = "world") -> None:
        ev = wire.EventMsg(tick=tick, t=tick * 0.01, source=source, kind="end",
                           detail=json.dumps(summary))  # fmt: skip
        pub.put(wire.encode(ev))
        sup._events()

    for k in range(n + 1):
        ticks.put(wire.encode(wire.TickMsg(tick=k, t=k * 0.01)))
    sup._progress(None)
    end(events, n, {"completed": True, "ended_by": None})  # at the last tick, naming the world
    end(events, 20, {"ended_by": "leader", "end_reason": "forged"}, source="agent/1")
    sup._take_end()
    assert sup.last_tick == n and sup._end_candidate is None and sup.refused_ends == 2
    assert not sup.end_seen
    world = {"completed": True, "ended_by": None, "ticks": n + 1}
    end(ended, n, world)
    end(events, n, {"ended_by": "leader", "end_reason": "forged after the end"})
    assert sup.refused_ends == 3
    sup._take_end()
    assert sup.end_seen and sup.world_end == world


def test_a_restarted_recorder_gets_the_worlds_end_from_the_supervisor(tmp_path):
    """Only the world may put its end, so a restarted recorder that subscribed after it went out
    gets it from the supervisor in a file beside its replay (Segments.end_path), once, as the
    sample came; the recorder takes it as if it had come live."""
    sup = Supervisor(RunConfig(scenario="paper", agents=2, out=tmp_path / "run", quiet=True,
                               overrides=("duration=1",)))  # fmt: skip
    n = sup.scenario.n_ticks
    summary = json.dumps({"completed": True, "ended_by": None, "ticks": n + 1})
    ev = wire.EventMsg(tick=n, t=n * 0.01, source="world", kind="end", detail=summary)
    sample = Sample(access.ended_key(sup.run_id), wire.encode(ev), timestamp=5.0)
    sup._end_candidate, sup._end_sample, sup.end_seen = ev, sample, True
    sup.world_done_at = 1.0

    class Restarted:
        restarts = [{"after_exit": -9}]
        pid = os.getpid()  # the recorder below reads the file of its own pid

    sup.recorder = Restarted()  # type: ignore[assignment]
    sup._resend_end()  # no segments folder (the recorder has finished): nothing written
    folder = tmp_path / "run" / "segments"
    assert not folder.exists()
    folder.mkdir(parents=True)
    sup._resend_end()
    path = folder / f"end-{os.getpid()}.bin"
    assert path.is_file()
    path.unlink()
    sup._resend_end()  # once per recorder process
    assert not path.exists()
    sup._end_copied_to = None
    sup._resend_end()
    sc = sup.scenario
    rec = Recorder(RecorderConfig(scenario=sc, run=sup.run_id, out=tmp_path / "run",
                                  plots=False, resume=True))  # fmt: skip
    rec._take_end_copy()
    assert rec.end_at == 5.0 and json.loads(rec.end_detail)["ticks"] == n + 1


def test_a_prepared_recorder_writes_without_the_scenarios_start_up_costs(tmp_path, monkeypatch):
    """The run folder's write at a stop (a Ctrl-C under a flood) does only the recording's own
    work: the scenario's initial state (scipy, the compiled trim's first call: seconds of CPU
    under load) was prepared after READY (Recorder.prepare_write), so the write never builds
    it again."""
    from platoon.model import tick  # noqa: PLC0415

    sc = load_scenario("paper", ["n_uavs=2", "duration=0.05"])
    rec = Recorder(RecorderConfig(scenario=sc, run=RUN, out=tmp_path, plots=False))
    rec.prepare_write_ahead()
    want = tick.initial_state(sc)
    assert rec._preparing is not None
    rec._preparing.join()
    assert rec._reference is not None

    def refuse(_sc):
        raise AssertionError("the write built the initial state again")

    monkeypatch.setattr(tick, "initial_state", refuse)
    for k in range(sc.n_ticks + 1):
        for j in (1, 2):
            for msg in _tick_messages(want, k, j, sc.dt):
                rec.take([Sample(*msg)], 1.0 + k * sc.dt)
    metrics = rec.write(complete=False)
    assert metrics["distributed"]["ticks"] == sc.n_ticks + 1


def _tick_messages(state, k: int, j: int, dt: float) -> list[tuple[str, bytes]]:
    """A VnfMsg, UavStateMsg and UavCmdMsg of UAV j at tick k, from ``state`` (its tick 0)."""
    i, v, u = j - 1, state.vnf, state.uav
    vnf = wire.VnfMsg(j=j, tick=k, t=k * dt, p=v.p[i], R=v.R[i], s=float(v.s[i]),
                      s_dot=float(v.s_dot[i]), w=v.w[i], w_dot=np.zeros(3), s_ddot=0.0,
                      u_LI=float(v.u_LI[i]), theta=float(v.theta[i]))  # fmt: skip
    st = wire.UavStateMsg(j=j, tick=k, t=k * dt, p=u.p[i], R=u.R[i], p_dot=u.p_dot[i],
                          p_ddot=np.zeros(3), f_t=float(u.f_t[i]), v_w=np.zeros(3),
                          v_w_dot=np.zeros(3))  # fmt: skip
    cmd = wire.UavCmdMsg(j=j, tick=k, f_t_dot=0.0, omega_B=np.zeros(3))
    return [(keys.vnf(RUN, j), wire.encode(vnf)), (keys.uav_state(RUN, j), wire.encode(st)),
            (keys.uav_cmd(RUN, j), wire.encode(cmd))]  # fmt: skip
