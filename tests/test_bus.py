"""The in-memory bus: Zenoh key-expression matching, ordering, declarations, liveliness; and
the key scheme of common/keys.py."""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import replace

import numpy as np
import pytest
from platoon.common import keys, wire
from platoon.common.bus import (
    DELETE,
    PUT,
    SAMPLE_OVERHEAD,
    Bus,
    BusError,
    InMemoryHub,
    LastPayloads,
    QueueSubscription,
    Sample,
    check_key,
    check_key_expr,
    includes,
    sample_bytes,
)
from platoon.common.faulty_bus import FaultyBus
from platoon.common.refusals import Refusals
from platoon.model.faults import Faults, LinkFault, LinkReceiver

# ---------------------------------------------------------------------------------------------
# Key-expression matching


@pytest.mark.parametrize(
    "expr, key, expected",
    [
        ("a/b/c", "a/b/c", True),
        ("a/b/c", "a/b", False),
        ("a/b", "a/b/c", False),
        ("a/b/c", "a/b/d", False),
        ("a/*/c", "a/b/c", True),
        ("a/*/c", "a/c", False),  # * is exactly one chunk
        ("a/*/c", "a/b/x/c", False),
        ("a/*", "a/b", True),
        ("a/*", "a", False),
        ("a/*", "a/b/c", False),
        ("*", "a", True),
        ("*", "a/b", False),
        ("a/**", "a", True),  # ** is zero or more chunks
        ("a/**", "a/b", True),
        ("a/**", "a/b/c/d", True),
        ("a/**", "ab", False),
        ("a/**/c", "a/c", True),
        ("a/**/c", "a/b/c", True),
        ("a/**/c", "a/b/x/c", True),
        ("a/**/c", "a/b/x/d", False),
        ("a/**/c", "a/c/c", True),
        ("**", "a/b/c", True),
        ("**/c", "c", True),
        ("**/c", "a/b/c", True),
        ("**/c", "a/b/c/d", False),
        ("*/**", "a", True),
        ("*/**", "a/b/c", True),
        ("a/*/**/d", "a/b/d", True),
        ("a/*/**/d", "a/d", False),
        ("a/**/b/**", "a/b", True),
        ("a/**/b/**", "a/x/b/y/z", True),
        ("a/**/b/**", "a/x/y", False),
        ("platoon/r1/**", "platoon/r1/vnf/3", True),
        ("platoon/r1/**", "platoon/r10/vnf/3", False),
        ("platoon/*/uav/*/state", "platoon/r/uav/7/state", True),
        ("platoon/*/uav/*/state", "platoon/r/uav/7/cmd", False),
    ],
)
def test_includes(expr, key, expected):
    assert includes(check_key_expr(expr), check_key(key)) is expected


@pytest.mark.parametrize(
    "bad", ["", "a//b", "/a", "a/", "a*", "a/b*", "a/$*", "a?b", "a#b", "a/**/**", "a/**/*", 3]
)
def test_invalid_key_expressions(bad):
    with pytest.raises(ValueError):
        check_key_expr(bad)


def test_concrete_key_refuses_wildcards():
    for bad in ("a/*", "a/**", "*"):
        with pytest.raises(ValueError):
            check_key(bad)
    hub = InMemoryHub()
    with hub.bus() as bus, pytest.raises(ValueError):
        bus.publisher("a/*")


# ---------------------------------------------------------------------------------------------
# Delivery


def test_delivery_exact_star_and_double_star():
    hub = InMemoryHub()
    with hub.bus("pub") as a, hub.bus("sub") as b:
        exact = b.subscribe("platoon/r/vnf/3")
        star = b.subscribe("platoon/r/vnf/*")
        dstar = b.subscribe("platoon/r/**")
        other_run = b.subscribe("platoon/q/**")
        a.publisher("platoon/r/vnf/3").put(b"three")
        a.publisher("platoon/r/vnf/4").put(b"four")
        a.publisher("platoon/r/uav/4/state").put(b"state")
        assert [s.payload for s in exact.drain()] == [b"three"]
        assert [s.payload for s in star.drain()] == [b"three", b"four"]
        assert [(s.key, s.payload) for s in dstar.drain()] == [
            ("platoon/r/vnf/3", b"three"),
            ("platoon/r/vnf/4", b"four"),
            ("platoon/r/uav/4/state", b"state"),
        ]
        assert other_run.drain() == []


def test_delivery_is_synchronous_and_ordered():
    hub = InMemoryHub()
    with hub.bus() as a, hub.bus() as b:
        sub = b.subscribe("k/**")
        pubs = [a.publisher(f"k/{i}") for i in range(3)]
        for n in range(3000):
            pubs[n % 3].put(n.to_bytes(4, "little"))
            assert len(sub) == n + 1  # synchronous: queued before put returns
        got = [int.from_bytes(s.payload, "little") for s in sub.drain()]
        assert got == list(range(3000))


def test_own_publications_are_delivered_and_payload_is_copied():
    hub = InMemoryHub()
    with hub.bus() as a:
        sub = a.subscribe("x")
        buf = bytearray(b"abc")
        a.publisher("x").put(buf)
        buf[0] = ord("z")
        s = sub.try_recv()
        assert s == Sample("x", b"abc") and isinstance(s.payload, bytes) and s.kind == PUT


def test_recv_timeout_and_wakeup_from_another_thread():
    hub = InMemoryHub()
    with hub.bus() as a, hub.bus() as b:
        sub = b.subscribe("x")
        t0 = time.monotonic()
        assert sub.recv(timeout=0.05) is None
        assert time.monotonic() - t0 >= 0.04  # it waited out its timeout
        assert sub.try_recv() is None and sub.drain() == []
        pub = a.publisher("x")
        timer = threading.Timer(0.05, pub.put, args=(b"late",))
        timer.start()
        try:
            s = sub.recv(timeout=5.0)
        finally:
            timer.join(5.0)
        assert s is not None and s.payload == b"late"


def test_concurrent_publishers_lose_nothing_and_keep_per_publisher_order():
    hub = InMemoryHub()
    n_threads, n = 4, 2000
    with hub.bus() as sub_bus:
        sub = sub_bus.subscribe("t/*")

        def run(i: int) -> None:
            with hub.bus() as bus:
                pub = bus.publisher(f"t/{i}")
                for k in range(n):
                    pub.put(k.to_bytes(4, "little"))

        threads = [threading.Thread(target=run, args=(i,)) for i in range(n_threads)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(10.0)
        samples = sub.drain()
        assert len(samples) == n_threads * n
        for i in range(n_threads):
            seq = [int.from_bytes(s.payload, "little") for s in samples if s.key == f"t/{i}"]
            assert seq == list(range(n))


def test_closed_subscription_stops_receiving_but_keeps_queued():
    hub = InMemoryHub()
    with hub.bus() as a:
        sub = a.subscribe("x")
        pub = a.publisher("x")
        pub.put(b"1")
        assert pub.has_subscribers()
        sub.close()
        sub.close()  # idempotent
        pub.put(b"2")
        assert not pub.has_subscribers()
        assert [s.payload for s in sub.drain()] == [b"1"]
        assert sub.recv(timeout=None) is None  # closed and empty: returns at once


def test_capacity_overflow_is_counted():
    q = QueueSubscription("x", capacity=2)
    for i in range(5):
        q.push(Sample("x", bytes([i])))
    assert q.overflowed == 3 and q.received == 5
    assert [s.payload for s in q.drain()] == [b"\x03", b"\x04"]
    with pytest.raises(ValueError):
        QueueSubscription("x", capacity=0)


def test_a_fifo_subscription_takes_no_bound_of_its_own_and_is_a_queue_in_memory():
    """``fifo`` with a capacity or a budget is refused (as over Zenoh); in memory a FIFO
    subscription is the queue it is without (a put is pushed as it is made)."""
    bus = InMemoryHub().bus("a")
    for bound in ({"capacity": 4}, {"budget": 1 << 10}):
        with pytest.raises(ValueError, match="neither a capacity nor a budget"):
            bus.subscribe("k/*", fifo=True, **bound)
    sub = bus.subscribe("k/*", fifo=True)
    pub = bus.publisher("k/1")
    for i in range(3):
        pub.put(bytes([i]))
    assert [s.payload for s in sub.drain()] == [b"\x00", b"\x01", b"\x02"]


def test_a_byte_budget_refuses_beyond_it_counts_per_key_and_logs(caplog):
    """A push that would take the queue past its budget is refused at once (dropped, never
    waiting), counted per key and logged; what the role takes gives its bytes back."""
    size = sample_bytes(Sample("a", b"x" * 100))
    assert size == 100 + 1 + SAMPLE_OVERHEAD
    q = QueueSubscription("*", budget=3 * size)
    with caplog.at_level(logging.WARNING, logger="platoon.bus"):
        for i in range(5):
            q.push(Sample("a", bytes([i]) * 100))
        q.push(Sample("b", b"y" * 100))
    assert q.received == 3 and q.held_bytes == 3 * size and q.refused == {"a": 2, "b": 1}
    assert q.refused_total == 3 and q.peak_bytes == 3 * size
    assert "refused (over-budget, #2): a" in caplog.text
    assert "refused (over-budget, #1): b" in caplog.text
    assert q.try_recv().payload == b"\x00" * 100 and q.held_bytes == 2 * size
    q.push(Sample("b", b"z" * 100))  # room again
    assert [s.payload[:1] for s in q.drain()] == [b"\x01", b"\x02", b"z"] and q.held_bytes == 0
    with pytest.raises(ValueError):
        QueueSubscription("x", budget=0)
    hub = InMemoryHub()
    sub = hub.bus().subscribe("k/**", budget=sample_bytes(Sample("k/1", b"p" * 100)))
    pub = hub.bus().publisher("k/1")
    for _ in range(3):
        pub.put(b"p" * 100)
    assert len(sub) == 1 and sub.refused == {"k/1": 2}


def test_a_last_value_cache_keeps_at_most_its_bytes_per_key():
    """LastPayloads: the latest ``depth`` payloads of each key, and at most ``key_bytes`` of
    them (the oldest go first, counted), each key on its own."""
    held = LastPayloads(depth=4, key_bytes=250)
    for i in range(6):
        held.add("a", bytes([i]) * 10)
    assert list(held.held["a"]) == [bytes([i]) * 10 for i in (2, 3, 4, 5)] and held.evicted == 0
    for i in range(3):
        held.add("b", bytes([i]) * 100)
    assert list(held.held["b"]) == [b"\x01" * 100, b"\x02" * 100] and held.evicted == 1
    assert held.total_bytes() == 40 + 200


def test_closed_bus_refuses_use_and_close_is_idempotent():
    hub = InMemoryHub()
    bus = hub.bus("agent/1")
    pub = bus.publisher("x")
    sub = bus.subscribe("x")
    bus.close()
    bus.close()
    assert bus.closed and sub.closed
    for call in (
        lambda: pub.put(b"x"),
        lambda: bus.publisher("y"),
        lambda: bus.subscribe("y"),
        lambda: bus.liveliness_token("y"),
        lambda: bus.alive("**"),
    ):
        with pytest.raises(BusError):
            call()


# ---------------------------------------------------------------------------------------------
# Declarations


def test_declared_lists_record_exactly_what_was_declared():
    hub = InMemoryHub()
    run, j = "run-1", 3
    with hub.bus(keys.agent_role(j)) as bus:
        assert isinstance(bus, Bus)
        bus.subscribe(keys.vnf(run, j - 1))
        bus.subscribe(keys.uav_state(run, j))
        bus.publisher(keys.vnf(run, j))
        bus.publisher(keys.uav_cmd(run, j))
        bus.liveliness_token(keys.alive(run, keys.agent_role(j)))
        assert bus.declared_subscriptions == ["platoon/run-1/vnf/2", "platoon/run-1/uav/3/state"]
        assert bus.declared_publications == ["platoon/run-1/vnf/3", "platoon/run-1/uav/3/cmd"]
        assert bus.declared_tokens == ["platoon/run-1/alive/agent/3"]
        # liveliness subscriptions are not data subscriptions
        bus.subscribe_alive(keys.all_alive(run))
        assert len(bus.declared_subscriptions) == 2


# ---------------------------------------------------------------------------------------------
# Liveliness


def test_liveliness_tokens_and_alive():
    hub = InMemoryHub()
    run = "r"
    with hub.bus("monitor") as mon:
        watch = mon.subscribe_alive(keys.all_alive(run))
        a = hub.bus("agent/1")
        w = hub.bus("world")
        a.liveliness_token(keys.alive(run, "agent/1"))
        tok = w.liveliness_token(keys.alive(run, "world"))
        hub.bus("other").liveliness_token(keys.alive("other-run", "world"))
        assert mon.alive(keys.all_alive(run)) == {
            "platoon/r/alive/agent/1",
            "platoon/r/alive/world",
        }
        assert mon.alive(keys.all_agents_alive(run)) == {"platoon/r/alive/agent/1"}
        assert mon.alive("platoon/**") == mon.alive(keys.all_alive(run)) | {
            "platoon/other-run/alive/world"
        }
        tok.undeclare()
        tok.undeclare()  # idempotent
        assert mon.alive(keys.all_alive(run)) == {"platoon/r/alive/agent/1"}
        a.close()  # a process leaving withdraws its tokens
        assert mon.alive(keys.all_alive(run)) == set()
        events = [(s.key, s.kind) for s in watch.drain()]
        assert events == [
            ("platoon/r/alive/agent/1", PUT),
            ("platoon/r/alive/world", PUT),
            ("platoon/r/alive/world", DELETE),
            ("platoon/r/alive/agent/1", DELETE),
        ]
        w.close()


def test_liveliness_history_and_duplicate_tokens():
    hub = InMemoryHub()
    with hub.bus() as a, hub.bus() as b, hub.bus() as mon:
        t1 = a.liveliness_token("k/x")
        b.liveliness_token("k/x")  # same key from two processes
        later = mon.subscribe_alive("k/*", history=True)
        no_history = mon.subscribe_alive("k/*", history=False)
        assert [(s.key, s.kind) for s in later.drain()] == [("k/x", PUT)]
        assert no_history.drain() == []
        t1.undeclare()
        assert mon.alive("k/*") == {"k/x"}  # still held by b
        b.close()
        assert mon.alive("k/*") == set()
        assert [s.kind for s in later.drain()] == [DELETE]


# ---------------------------------------------------------------------------------------------
# keys.py


def test_keys_scheme():
    assert keys.uav_state("r1", 7) == "platoon/r1/uav/7/state"
    assert keys.uav_cmd("r1", 7) == "platoon/r1/uav/7/cmd"
    assert keys.vnf("r1", 1) == "platoon/r1/vnf/1"
    assert keys.leader_cmd("r1") == "platoon/r1/leader/cmd"
    assert keys.events("r1") == "platoon/r1/events"
    assert keys.alive("r1", "agent/7") == "platoon/r1/alive/agent/7"
    assert keys.alive("r1", keys.agent_role(7)) == "platoon/r1/alive/agent/7"
    assert keys.everything("r1") == "platoon/r1/**"
    for expr in (
        keys.everything("r1"),
        keys.all_alive("r1"),
        keys.all_agents_alive("r1"),
        keys.all_vnfs("r1"),
        keys.all_uav_states("r1"),
        keys.all_uav_cmds("r1"),
    ):
        check_key_expr(expr)
    assert includes(keys.all_vnfs("r1"), keys.vnf("r1", 4))
    assert not includes(keys.everything("r1"), keys.vnf("r10", 4))


def test_keys_parse_inverts_constructors():
    run = "Run_2-b"
    cases = {
        keys.uav_state(run, 3): (keys.UAV_STATE, 3),
        keys.uav_cmd(run, 12): (keys.UAV_CMD, 12),
        keys.vnf(run, 25): (keys.VNF, 25),
        keys.leader_cmd(run): (keys.LEADER_CMD, None),
        keys.events(run): (keys.EVENTS, None),
        keys.alive(run, "agent/4"): (keys.ALIVE, 4),
        keys.alive(run, "world"): (keys.ALIVE, None),
        keys.alive(run, "monitor"): (keys.ALIVE, None),
    }
    for key, expected in cases.items():
        check_key(key)
        assert keys.parse(key) == expected, key
        assert keys.split(key)[0] == run
    assert keys.role_of(keys.alive(run, "agent/4")) == "agent/4"
    assert keys.role_of(keys.alive(run, "leader")) == "leader"
    with pytest.raises(ValueError):
        keys.role_of(keys.vnf(run, 1))


@pytest.mark.parametrize(
    "bad",
    [
        "platoon/r/vnf/0",
        "platoon/r/vnf/01",
        "platoon/r/vnf/x",
        "platoon/r/vnf/-1",
        "platoon/r/vnf/3/extra",
        "platoon/r/uav/3",
        "platoon/r/uav/3/other",
        "platoon/r/leader",
        "platoon/r/alive",
        "platoon/r/nothing",
        "platoon/r",
        "other/r/vnf/1",
        "platoon/r*/vnf/1",
        "platoon/r/vnf/*",
        "",
    ],
)
def test_keys_parse_refuses(bad):
    with pytest.raises(ValueError):
        keys.parse(bad)


@pytest.mark.parametrize("run", ["", "a/b", "a*", "*", "**", "a$b", "a#", "a?", "a b", "é", None])
def test_keys_refuse_bad_run_ids(run):
    with pytest.raises(ValueError, match="run id"):
        keys.vnf(run, 1)


@pytest.mark.parametrize("j", [0, -1, True, 1.0, "1", None])
def test_keys_refuse_bad_indices(j):
    with pytest.raises(ValueError, match="j must be"):
        keys.uav_state("r", j)


@pytest.mark.parametrize("role", ["", "agent/", "/x", "a*", "agent/**", "a b"])
def test_keys_refuse_bad_roles(role):
    with pytest.raises(ValueError, match="role"):
        keys.alive("r", role)


# ---------------------------------------------------------------------------------------------
# The faulty bus: link faults at the seam, in the receiver's ticks

RUN = "fb"


def _faulty(faults: Faults | None, vnf_delay: int = 1) -> tuple[FaultyBus, Refusals, InMemoryHub]:
    hub = InMemoryHub()
    refusals = Refusals(source="t", log=logging.getLogger("t"))
    bus = FaultyBus(hub.bus("rx"), faults=faults, run=RUN, dt=0.01, refusals=refusals,
                    vnf_delay=vnf_delay)  # fmt: skip
    return bus, refusals, hub


def _vnf_msg(j: int, tick: int) -> wire.VnfMsg:
    return wire.VnfMsg(j=j, tick=tick, t=0.01 * tick, p=np.zeros(3), R=np.eye(3), s=15.0,
                       s_dot=0.0, w=np.zeros(3), w_dot=np.zeros(3), s_ddot=0.0, u_LI=0.0,
                       theta=0.0)  # fmt: skip


def _delivered(sub) -> list[int]:
    return [m.tick for s in sub.drain() for m in wire.decode_many(s.payload, wire.VnfMsg)]


def test_without_faults_a_subscription_delivers_as_it_receives_and_vouches_for_nothing():
    bus, refusals, hub = _faulty(None)
    sub = bus.subscribe(keys.vnf(RUN, 1))
    hub.bus("tx").publisher(keys.vnf(RUN, 1)).put(wire.encode(_vnf_msg(1, 5)))
    sub.release(0)  # nothing is held back
    assert _delivered(sub) == [5] and sub.horizon(keys.vnf(RUN, 1)) is None
    assert bus.declared_subscriptions == [keys.vnf(RUN, 1)] and refusals.total == 0


def test_a_faulty_link_delivers_what_the_seeded_transform_accepts_tick_by_tick():
    """Loss, delay with jitter, duplicates and reordering on vnf/1 (base delay 1): the newest
    delivery at every tick is the tick model/faults.LinkReceiver holds, its refusals are the
    receiver's, and a batch on the wire is split into its messages."""
    rules = (LinkFault(links="vnf/1", loss=0.2, delay_ticks=1, jitter_ticks=2, duplicate=0.2,
                       reorder=0.2),)  # fmt: skip
    faults = Faults(seed=3, links=rules)
    bus, refusals, hub = _faulty(faults)
    sub = bus.subscribe(keys.vnf(RUN, 1))
    pub = hub.bus("tx").publisher(keys.vnf(RUN, 1))
    rx = LinkReceiver(link="vnf/1", rules=rules, seed=3, base_delay=1)
    held, got, want = 0, [], []
    for k in range(0, 200, 2):  # the sender puts two ticks per frame
        pub.put(wire.encode_batch([_vnf_msg(1, k), _vnf_msg(1, k + 1)]))
        for tick in (k, k + 1):
            rx = rx.send(tick, 0.01)
            assert sub.horizon(keys.vnf(RUN, 1)) in (None, k - 1, k + 1)
            sub.release(tick)
            assert sub.horizon(keys.vnf(RUN, 1)) == k + 1
            ticks = _delivered(sub)
            assert ticks == sorted(ticks) and all(t <= tick - 1 for t in ticks if t > 0)
            held = ticks[-1] if ticks else held
            rx, _, _ = rx.release(tick)
            got.append(held)
            want.append(rx.holding)
    assert got == want and len(set(got)) < 150  # the faults bite
    reasons = refusals.by_reason()
    assert reasons == {"duplicate": rx.refused[1], "out-of-order": rx.refused[2]}
    assert sum(reasons.values()) > 10


def test_a_corrupt_delivery_is_refused_by_the_checksum_and_never_delivered():
    faults = Faults(seed=1, links=(LinkFault(links="uav/*/state", corrupt=1.0),))
    bus, refusals, hub = _faulty(faults)
    key = keys.uav_state(RUN, 2)
    sub = bus.subscribe(keys.everything(RUN))
    hub.bus("tx").publisher(keys.events(RUN)).put(b"not a link: passes as it came")
    z = np.zeros(3)
    state = wire.UavStateMsg(
        j=2, tick=0, t=0.0, p=z, R=np.eye(3), p_dot=z, p_ddot=z, f_t=1.0, v_w=z, v_w_dot=z
    )
    hub.bus("tx").publisher(key).put(wire.encode(state))
    sub.release(0)
    out = sub.drain()
    # the tick-0 message is held until the first acceptance: delivered once, as it was sent
    assert [s.key for s in out] == [keys.events(RUN), key]
    hub.bus("tx").publisher(key).put(wire.encode(replace(state, tick=1, t=0.01)))
    sub.release(1)
    assert sub.drain() == [] and refusals.by_reason() == {"corrupt": 2}
    assert sub.horizon(key) == 1
