"""Hostile messages on the in-memory bus: a follower whose predecessor's key carries only
messages it must refuse (a forged sender, values no airframe could fly, ticks far ahead, NaN,
replays) refuses every one, counts it, and flies safe flight past the staleness limit exactly as
if the predecessor had gone silent: the forgeries neither steer it nor hang it."""

from __future__ import annotations

import dataclasses
import math
import threading
from collections import Counter

import msgpack
from platoon.agent.main import AgentConfig
from platoon.agent.main import main as agent_main
from platoon.common import keys, wire
from platoon.common.bus import InMemoryHub
from platoon.common.link_guard import DEFAULT_MAX_AHEAD
from platoon.leader.main import LeaderConfig
from platoon.leader.main import main as leader_main
from platoon.model.faults import Faults, ReceiverPolicy
from platoon.world.main import WorldConfig
from platoon.world.main import main as world_main
from test_roles import RUN, Platoon, scenario

STALE = "information.pattern=previous-tick"
STOP_AT = 60  # the tick after which agent 3 is replaced by the forger


def forged(msg: wire.Message, **fields) -> bytes:
    """A checksummed frame of msg with fields replaced, bypassing encode's checks."""
    body = msgpack.unpackb(wire.strip_checksum(wire.encode(msg)))
    return wire.add_checksum(msgpack.packb(body | fields))


def hostile_frames(genuine: wire.VnfMsg, k: int, dt: float) -> list[tuple[str, bytes]]:
    """(the reason the follower must give, frame) of each forgery of tick k (after the genuine
    message's: the next one the link would accept)."""
    at = dataclasses.replace(genuine, tick=k, t=k * dt)
    return [
        ("wrong-sender", wire.encode(dataclasses.replace(at, j=2))),
        ("implausible", forged(at, w=[0.0, 0.0, 500.0])),  # 500 rad/s
        ("implausible", forged(at, s=1e6)),  # 1000 km/s
        ("too-far-ahead", wire.encode(dataclasses.replace(at, tick=k + DEFAULT_MAX_AHEAD + 50))),
        ("non-finite", forged(at, p=[math.nan, 0.0, 0.0])),
        ("duplicate", wire.encode(genuine)),  # a replay of the last genuine message
    ]


def test_a_follower_refusing_every_predecessor_message_flies_safe_flight():
    staleness = 20
    faults = Faults(receiver=ReceiverPolicy(policy="propagate", staleness_ticks=staleness))
    sc = scenario(STALE, duration=1.5)
    hub = InMemoryHub()
    events = hub.bus("events").subscribe(keys.events(RUN))
    watch = hub.bus("watch").subscribe(keys.vnf(RUN, 3))
    p = Platoon(hub=hub, observed=hub.bus("observer").subscribe(keys.uav_state(RUN, 4)))
    for j in range(1, sc.n_uavs + 1):
        cfg = AgentConfig(scenario=sc, run=RUN, j=j, faults=faults, input_deadline_s=0.2)
        p.start(f"agent/{j}", agent_main, cfg)
    p.start("leader", leader_main, LeaderConfig(scenario=sc, run=RUN))
    world = WorldConfig(scenario=sc, run=RUN, start_timeout_s=10, faults=faults, deadline_s=0.5)
    p.start("world", world_main, world)
    sent: Counter[str] = Counter()
    done = threading.Event()
    forger = hub.bus("forger").publisher(keys.vnf(RUN, 3))

    def forge(genuine: wire.VnfMsg) -> None:
        """At every world tick (agent 4's airframe state), every forgery once."""
        k = k0 = -1
        while not done.is_set():
            s = p.observed.recv(timeout=0.05)
            if s is None:
                continue
            tick = wire.decode(s.payload, wire.UavStateMsg).tick
            if tick <= k:
                continue
            k0, k = (tick if k0 < 0 else k0), tick
            forged_tick = genuine.tick + 1 + k - k0  # agent 3's VNF ran ahead of the world
            for reason, frame in hostile_frames(genuine, forged_tick, sc.dt):
                forger.put(frame)
                sent[reason] += 1

    try:
        genuine = None
        while genuine is None or genuine.tick < STOP_AT:
            s = watch.recv(timeout=10.0)
            assert s is not None, "agent 3 published nothing"
            genuine = wire.decode_many(s.payload, wire.VnfMsg)[-1]
        p.stops["agent/3"].set()
        p.join("agent/3", 5.0)
        for s in watch.drain():  # what agent 3 put before it stopped
            genuine = wire.decode_many(s.payload, wire.VnfMsg)[-1]
        last = genuine.tick
        p.observed.drain()  # the world ticks passed: forge from the current one on
        thread = threading.Thread(target=forge, args=(genuine,), daemon=True)
        thread.start()
        p.join("world", 60.0)
        for name in list(p.threads):
            p.join(name, 5.0)
        done.set()
        thread.join(2.0)
    finally:
        done.set()
        p.stop_all()
    assert not p.errors
    assert p.results["world"].completed
    a4 = p.results["agent/4"]
    assert a4.completed and p.results["agent/5"].completed
    # every forgery refused, for its own reason, and none moved the link on: safe flight from
    # the first tick the last genuine message is older than the limit, to the end (as silence)
    assert sum(sent.values()) > 5 * (sc.n_ticks - last) // 2, sent
    assert a4.safe_flight_ticks == sc.n_ticks - last - staleness, (a4.safe_flight_ticks, last)
    # each forgery refused for its own reason, as often as it was sent up to those of the last
    # ticks still unread when agent 4 stopped
    assert set(a4.refused) == set(sent), (a4.refused, sent)
    per_tick = Counter(reason for reason, _ in hostile_frames(genuine, last + 1, sc.dt))
    read = {reason: a4.refused[reason] / per_tick[reason] for reason in sent}
    assert max(read.values()) - min(read.values()) <= 1, (a4.refused, sent)
    assert all(a4.refused[r] <= n for r, n in sent.items()), (a4.refused, sent)
    assert min(read.values()) >= (sc.n_ticks - last) // 3, (a4.refused, sent, last)
    kinds = Counter()
    for s in events.drain():
        e = wire.decode(s.payload, wire.EventMsg)
        kinds[(e.source, e.kind)] += 1
    assert kinds[("agent/4", "safe-flight")] == 1
    assert kinds[("agent/4", "safe-flight-exit")] == 0
    print(f"\nforgeries sent to agent 4: {dict(sent)}; refused {a4.refused}; none accepted")
