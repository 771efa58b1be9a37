"""ZenohBus and the embedded router over real Zenoh, between real processes (loopback only).

Processes: the router (``python -m platoon.common.router``) and the peers run as subprocesses;
the test process holds one ZenohBus. Every wait is bounded and every subprocess is killed in a
finally. The key-expression cross-check against zenoh.KeyExpr needs no process and is not marked.
Nothing here is timed: a wait's bound is a bound on a hang (bench/ measures).
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import zenoh
from hypothesis import given, settings
from hypothesis import strategies as st
from platoon.common import keys, wire
from platoon.common.bus import (
    DELETE,
    PUT,
    SAMPLE_OVERHEAD,
    SUBSCRIPTION_BUDGET,
    Bus,
    BusError,
    QueueSubscription,
    Sample,
    check_key_expr,
    includes,
    sample_bytes,
)
from platoon.common.router import check_loopback_endpoint, free_port, start_router
from platoon.common.zenoh_bus import (
    FIFO_CAPACITY,
    RX_MAX_MESSAGE,
    ZenohBus,
    ZenohSubscription,
    _Alarms,
    bell_key,
    lower_tx_priority,
)
from test_distributed import Proc
from waiting import wait_until

RUN = "zt"

# ---------------------------------------------------------------------------------------------
# Subprocess helpers


def start_router_proc(endpoint: str, *options: str) -> Proc:
    proc = Proc(
        "-m", "platoon.common.router", "--listen", endpoint, "--log-level", "INFO", *options
    )
    try:
        proc.wait_for("READY", time.monotonic() + 15.0)
    except BaseException:
        proc.kill()
        raise
    return proc


PUBLISHER = textwrap.dedent(
    """
    import sys, time
    import numpy as np
    from platoon.common import keys, wire
    from platoon.common.zenoh_bus import ZenohBus
    endpoint, run, n, size = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4]
    with ZenohBus(endpoint) as bus:
        pub = bus.publisher(keys.uav_cmd(run, 1) if size == "small" else keys.events(run))
        if not pub.wait_matched(10.0):
            print("NOMATCH", flush=True)
            sys.exit(3)
        omega = np.array([0.1, -0.2, 0.3])
        pad = "x" * wire.MAX_LONG_TEXT
        t0 = time.perf_counter()
        for k in range(n):
            if size == "small":
                msg = wire.UavCmdMsg(j=1, tick=k, f_t_dot=0.5, omega_B=omega)
            else:
                msg = wire.EventMsg(tick=k, t=0.0, source="pub", kind="load", detail=pad)
            pub.put(wire.encode(msg))
        print(f"SENT {n} {time.perf_counter() - t0:.4f}", flush=True)
        sys.stdin.read()  # keep the session until the test has everything (or kills us)
    """
)

TOKEN_HOLDER = textwrap.dedent(
    """
    import sys, time
    from platoon.common import keys
    from platoon.common.zenoh_bus import ZenohBus
    endpoint, run, role = sys.argv[1], sys.argv[2], sys.argv[3]
    with ZenohBus(endpoint) as bus:
        bus.liveliness_token(keys.alive(run, role))
        print("TOKEN", flush=True)
        time.sleep(30.0)  # the scenario: a process that holds its token until it is killed
    """
)


@pytest.fixture(scope="module")
def router_endpoint():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = start_router_proc(endpoint)
    try:
        yield endpoint
    finally:
        proc.kill()


def in_thread(fn: Callable[[], Any]) -> list[Any]:
    """Run ``fn`` in a daemon thread; the returned list receives its result."""
    box: list[Any] = []
    threading.Thread(target=lambda: box.append(fn()), daemon=True).start()
    return box


# ---------------------------------------------------------------------------------------------
# Integration tests


@pytest.mark.integration
def test_a_message_above_the_receive_limit_never_reaches_a_subscriber(router_endpoint):
    """Zenoh's receive limit (RX_MAX_MESSAGE, shared memory off): the router drops a message
    larger than it; the largest payload the wire accepts and one just under the limit pass."""
    sizes = [wire.MAX_PAYLOAD, RX_MAX_MESSAGE - 1024, RX_MAX_MESSAGE + 1024, 1 << 20, 100]
    with ZenohBus(router_endpoint) as a, ZenohBus(router_endpoint) as b:
        sub = b.subscribe(f"{RUN}/big")
        pub = a.publisher(f"{RUN}/big")
        assert pub.wait_matched(5.0)
        for n in sizes:
            pub.put(os.urandom(n))
        got: list[int] = []
        wait_until(lambda: got.extend(len(s.payload) for s in sub.drain()) or 100 in got, 10,
                   "the last message")  # fmt: skip
        assert got == [wire.MAX_PAYLOAD, RX_MAX_MESSAGE - 1024, 100]


@pytest.mark.integration
@pytest.mark.parametrize("size", ["small", "large"])
def test_5000_messages_back_to_back_arrive_in_order(router_endpoint, size):
    """small: UavCmdMsg (~90 B); large: EventMsg (~4 KB), which the default DROP congestion
    control loses by the thousand here (measured: 2517 of 5000 arrived), so this catches a
    publisher that is not BLOCK."""
    n = 5000
    key, cls = (
        (keys.uav_cmd(RUN, 1), wire.UavCmdMsg)
        if size == "small"
        else (keys.events(RUN), wire.EventMsg)
    )
    with ZenohBus(router_endpoint) as bus:
        sub = bus.subscribe(key)
        pub = Proc("-c", PUBLISHER, router_endpoint, RUN, str(n), size, stdin=True)
        try:
            ticks: list[int] = []
            deadline = time.monotonic() + 20.0
            while len(ticks) < n and time.monotonic() < deadline:
                s = sub.recv(timeout=0.2)
                if s is None:
                    continue
                assert s.key == key
                ticks.append(wire.decode(s.payload, cls).tick)
            sent = pub.wait_for("SENT", time.monotonic() + 5.0)
            assert len(ticks) == n, f"got {len(ticks)} of {n}; publisher: {pub.lines}"
            assert ticks == list(range(n))
            assert sub.overflowed == 0
            print(f"\n5000 {size} puts took {float(sent.split()[2]) * 1e3:.1f} ms")
        finally:
            pub.kill()
        assert sub.recv(timeout=0.2) is None  # and nothing more


@pytest.mark.integration
def test_liveliness_token_appears_and_goes_on_kill_9(router_endpoint):
    role = "agent/1"
    key = keys.alive(RUN, role)
    with ZenohBus(router_endpoint) as bus:
        watch = bus.subscribe_alive(keys.all_alive(RUN))
        holder = Proc("-c", TOKEN_HOLDER, router_endpoint, RUN, role)
        try:
            holder.wait_for("TOKEN", time.monotonic() + 15.0)
            wait_until(lambda: key in bus.alive(keys.all_alive(RUN)), 5.0, "the token")
            # alive() is a liveliness query with a bounded wait: under load one query can come
            # back before the router's reply, so ask until it answers (the set must be exact)
            wait_until(lambda: bus.alive(keys.all_agents_alive(RUN)) == {key}, 5.0, "one agent")
            first = watch.recv(timeout=2.0)
            assert first is not None and (first.key, first.kind) == (key, PUT)
            holder.popen.send_signal(signal.SIGKILL)
            gone = watch.recv(timeout=5.0)  # the closed socket, well before the 1 s lease
            assert gone is not None and (gone.key, gone.kind) == (key, DELETE)
            assert key not in bus.alive(keys.all_alive(RUN))
        finally:
            holder.kill()


@pytest.mark.integration
def test_frozen_process_token_goes_after_the_lease(router_endpoint):
    """SIGSTOP keeps the socket open: only the 1 s lease can notice it."""
    role = "world"
    key = keys.alive(RUN, role)
    with ZenohBus(router_endpoint) as bus:
        holder = Proc("-c", TOKEN_HOLDER, router_endpoint, RUN, role)
        try:
            holder.wait_for("TOKEN", time.monotonic() + 15.0)
            wait_until(lambda: key in bus.alive(keys.all_alive(RUN)), 5.0, "the token")
            watch = bus.subscribe_alive(key, history=False)
            holder.popen.send_signal(signal.SIGSTOP)
            gone = watch.recv(timeout=8.0)  # the 1 s lease, not the 10 s default
            assert gone is not None and gone.kind == DELETE, "frozen peer never noticed"
        finally:
            holder.popen.send_signal(signal.SIGCONT)
            holder.kill()


@pytest.mark.integration
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_router_process_stops_on_signal(sig):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = start_router_proc(endpoint)
    try:
        with ZenohBus(endpoint, open_timeout=5.0) as bus:  # a live client does not hold it up
            bus.liveliness_token(keys.alive(RUN, "monitor"))
            proc.popen.send_signal(sig)
            rc = proc.popen.wait(timeout=10.0)
        assert rc == 0, proc.lines
        assert any("router stopped" in line for line in proc.lines), proc.lines
    finally:
        proc.kill()


FORGETFUL = textwrap.dedent(
    """
    from platoon.common.router import free_port, start_router
    from platoon.common.zenoh_bus import ZenohBus
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = start_router(endpoint)
    bus = ZenohBus(endpoint)
    bus.subscribe("a/**")
    bus.subscribe_alive("a/**")
    bus.liveliness_token("a/b")
    print("LEAVING", flush=True)  # neither bus nor router closed
    """
)


@pytest.mark.integration
def test_forgotten_close_does_not_hang_at_exit():
    """A callback subscriber on an unclosed session hangs Python at exit (PLATFORM.md); the
    bus and router close themselves before threading joins its threads."""
    proc = Proc("-c", FORGETFUL)
    try:
        proc.wait_for("LEAVING", time.monotonic() + 15.0)
        assert proc.popen.wait(timeout=5.0) == 0, proc.lines
    finally:
        proc.kill()


NICENESS = textwrap.dedent(
    """
    import json, os, sys, time
    from platoon.common.zenoh_bus import TX_NICE, ZenohBus, lower_tx_priority
    def nices():
        out = {}
        for tid in os.listdir("/proc/self/task"):
            name = open(f"/proc/self/task/{tid}/comm").read().strip()
            out.setdefault(name.split("-")[0], []).append(os.getpriority(os.PRIO_PROCESS, int(tid)))
        return {k: sorted(v) for k, v in out.items()}
    with ZenohBus(sys.argv[1]) as bus:
        until = time.monotonic() + 10.0  # Zenoh starts its tx thread lazily, after the open
        while "tx" not in nices() and time.monotonic() < until:
            time.sleep(0.01)
        before = nices()
        changed = lower_tx_priority()
        print("NICES", json.dumps({"before": before, "after": nices(), "changed": changed,
                                   "TX_NICE": TX_NICE}), flush=True)
    """
)


@pytest.mark.integration
def test_lower_tx_priority_renices_the_zenoh_tx_threads_only(router_endpoint):
    """In a process of its own (niceness is per thread and cannot be lowered back): after the
    call every ``tx-<n>`` thread runs at TX_NICE, and every other thread as before."""
    proc = Proc("-c", NICENESS, router_endpoint)
    try:
        line = proc.wait_for("NICES", time.monotonic() + 15.0)
        assert proc.popen.wait(timeout=5.0) == 0, proc.lines
    finally:
        proc.kill()
    got = json.loads(line.split(" ", 1)[1])
    nice = got["TX_NICE"]
    assert nice > 0
    n_tx = len(got["before"]["tx"])
    assert n_tx >= 1 and got["changed"] == n_tx
    assert got["before"]["tx"] == [0] * n_tx
    assert got["after"]["tx"] == [nice] * n_tx
    # every other thread at 0 before and after (Zenoh's runtimes start and end threads of their
    # own meanwhile, so the two snapshots need not list the same threads: seen in CI, one more rx
    # thread and one python thread fewer after)
    for when in ("before", "after"):
        others = {k: v for k, v in got[when].items() if k != "tx"}
        assert others and all(set(v) == {0} for v in others.values()), (when, others)


@pytest.mark.parametrize("bad", [-1, 20, 2.5, True, "10"])
def test_lower_tx_priority_refuses_a_bad_niceness(bad):
    with pytest.raises(ValueError, match="nice"):
        lower_tx_priority(bad)


@pytest.mark.integration
def test_router_help_exits_zero():
    argv = [sys.executable, "-m", "platoon.common.router", "--help"]
    out = subprocess.run(argv, capture_output=True, text=True, timeout=20.0)
    assert out.returncode == 0 and "--listen" in out.stdout


@pytest.mark.integration
def test_in_process_router_and_two_buses():
    """start_router() in-process; two clients; declarations, local delivery, alive()."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with start_router(endpoint) as router:
        assert not router.closed
        with ZenohBus(endpoint) as a, ZenohBus(endpoint) as b:
            assert isinstance(a, Bus)
            sub_b = b.subscribe(keys.vnf(RUN, 1))
            sub_a = a.subscribe(keys.vnf(RUN, 1))  # own publications come back too
            pub = a.publisher(keys.vnf(RUN, 1))
            assert pub._pub.congestion_control == zenoh.CongestionControl.BLOCK
            assert pub.wait_matched(5.0)
            assert a.declared_publications == [keys.vnf(RUN, 1)]
            assert a.declared_subscriptions == [keys.vnf(RUN, 1)]
            # matched is true at once (sub_a is local): b's token, declared after sub_b on the
            # same link, shows the router has sub_b too (as the roles' tokens do)
            tok = b.liveliness_token(keys.alive(RUN, "leader"))
            assert b.declared_tokens == [keys.alive(RUN, "leader")]
            wait_until(lambda: a.alive(keys.all_alive(RUN)) == {tok.key}, 5.0, "b's token")
            pub.put(b"hello")
            for sub in (sub_a, sub_b):
                s = sub.recv(timeout=5.0)
                assert s is not None and s.payload == b"hello" and s.key == keys.vnf(RUN, 1)
            tok.undeclare()
            wait_until(lambda: a.alive(keys.all_alive(RUN)) == set(), 5.0, "no token")
            sub_b.close()
            pub.put(b"after close")
            assert sub_b.recv(timeout=0.3) is None
        assert a.closed and b.closed
        a.close()  # idempotent
        with pytest.raises(BusError):
            pub.put(b"closed")
        with pytest.raises(BusError):
            a.publisher(keys.vnf(RUN, 2))
    assert router.closed
    router.close()


@pytest.mark.integration
def test_liveliness_changes_are_reported_once_while_alive_is_polled():
    """Zenoh 1.10 repeats a token's PUT to a history=True liveliness subscriber when the same
    session runs liveliness gets meanwhile (measured: 11 of 30 trials); the bus reports each
    change once and counts the suppressed repeats."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with start_router(endpoint), ZenohBus(endpoint) as holder:
        suppressed = 0
        for trial in range(20):
            with ZenohBus(endpoint) as bus:
                watch = bus.subscribe_alive("poll/**", history=True)
                stop = threading.Event()
                polls = [0]

                def poll(bus=bus, stop=stop, polls=polls) -> None:
                    while not stop.is_set():
                        bus.alive("poll/**")
                        polls[0] += 1

                def polled(w: int = 2, polls=polls) -> Callable[[], bool]:
                    """True once the poller has run ``w`` more liveliness gets from now."""
                    target = polls[0] + w
                    return lambda: polls[0] >= target

                poller = threading.Thread(target=poll)
                poller.start()
                try:
                    # the scenario: the token is declared at a varying point of the polling
                    time.sleep(0.01 * (trial % 4))
                    token = holder.liveliness_token("poll/x")
                    wait_until(lambda w=watch: len(w) >= 1, 5.0, "the token's PUT")
                    wait_until(polled(), 5.0, "gets while the token lives")
                    token.undeclare()
                    wait_until(lambda w=watch: len(w) >= 2, 5.0, "the token's DELETE")
                    wait_until(polled(), 5.0, "gets after the token went")
                finally:
                    stop.set()
                    poller.join(5.0)
                assert [s.kind for s in watch.drain()] == [PUT, DELETE], trial
                suppressed += watch.duplicates
        print(f"\n{suppressed} repeated liveliness PUTs suppressed in 20 trials")


@pytest.mark.integration
def test_a_subscription_with_a_byte_budget_refuses_a_flood_without_holding_the_sender():
    """Over real Zenoh, a flood into a subscription with a byte budget (the roles' wide ones)
    that nobody reads: the queue holds at most the budget, every sample beyond it is refused and
    counted per key, and the sender never waits (its puts all go out, and a subscription of
    the same session on the same keys, with the default budget, gets every one of them)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    n, payload = 400, b"j" * 20_000
    budget = 50 * sample_bytes(Sample(keys.events(RUN), payload))
    with start_router(endpoint), ZenohBus(endpoint) as a, ZenohBus(endpoint) as b:
        bounded = a.subscribe(keys.everything(RUN), budget=budget)
        exact = a.subscribe(keys.events(RUN))  # the default budget (32 MiB), read at the end
        assert isinstance(bounded, QueueSubscription) and bounded.budget == budget
        assert isinstance(exact, QueueSubscription) and exact.budget == SUBSCRIPTION_BUDGET
        with pytest.raises(ValueError, match="neither a capacity nor a budget"):
            a.subscribe(keys.everything(RUN), budget=budget, fifo=True)
        tok = a.liveliness_token(keys.alive(RUN, "monitor"))  # a's subscriptions are routed
        wait_until(lambda: b.alive(keys.all_alive(RUN)) == {tok.key}, 5.0, "a's token")
        pub = b.publisher(keys.events(RUN))
        for _ in range(n):
            pub.put(payload)
        got = []
        wait_until(lambda: got.extend(exact.drain()) or len(got) >= n, 30.0, "every put")
        wait_until(lambda: bounded.received + bounded.refused_total >= n, 30.0, "all counted")
        assert bounded.received == 50 and bounded.refused == {keys.events(RUN): n - 50}
        assert bounded.peak_bytes <= budget and len(bounded.drain()) == 50
        assert len(got) == n


FLOODER = textwrap.dedent(
    """
    import os, sys
    from platoon.common.zenoh_bus import ZenohBus
    endpoint, key, n, size, lease = sys.argv[1], sys.argv[2], *map(int, sys.argv[3:6])
    with ZenohBus(endpoint, lease_ms=lease) as bus:
        pub = bus.publisher(key)
        if not pub.wait_matched(10.0):
            print("NOMATCH", flush=True)
            sys.exit(3)
        print("MATCHED", flush=True)
        body = os.urandom(size - 4)
        for i in range(n):
            pub.put(i.to_bytes(4, "big") + body)
            print(f"PUT {i}", flush=True)
        print(f"SENT {n}", flush=True)
        sys.stdin.read()  # keep the session until the test has everything (or kills us)
    """
)
FLOOD_BYTES = 200 << 20  # [bytes] put at a subscriber that does not read
HOLD_S = 2.0  # [s] it does not read for, within the link lease and block/wait_before_close (5 s)
FLOOD_LEASE_MS = 10_000  # the link lease of that test's router and sessions


def own_rss() -> int:
    """This process's resident set [bytes]."""
    line = next(ln for ln in Path("/proc/self/status").read_text().splitlines()
                if ln.startswith("VmRSS:"))  # fmt: skip
    return int(line.split()[1]) * 1024


@pytest.mark.integration
def test_a_full_fifo_channel_bounds_memory_holds_back_the_sender_and_loses_nothing():
    """A data subscription whose role does not read for HOLD_S: its FIFO channel fills to
    FIFO_CAPACITY samples and Zenoh then holds the sender back (another process, putting 200 MB
    of the largest payloads the wire accepts) instead of buffering, so this process's resident
    memory grows by at most the channel's bytes plus 16 MiB. The full channel holds back the
    session's other subscriptions too (why a role takes every link after each wait), and a wait
    on one of them still ends at its timeout (its doorbell is session-local). Once the channel
    is read, every sample arrives, in order, and then the other subscription's.

    The sessions' link lease here is FLOOD_LEASE_MS: the session's receiving thread, held by the
    full channel, reads no keep-alive, so a channel left full longer than the lease (1 s in a
    run) closes the link and what was in flight on it is lost, and one left full longer than
    Zenoh's ``block/wait_before_close`` (5 s) does too; every role takes its links within
    ``common.roles.POLL_S``."""
    size = wire.MAX_PAYLOAD
    n = FLOOD_BYTES // size
    assert FIFO_CAPACITY * RX_MAX_MESSAGE <= SUBSCRIPTION_BUDGET  # what a channel may hold
    bound = FIFO_CAPACITY * (size + SAMPLE_OVERHEAD) + (16 << 20)
    key, side = f"{RUN}/full", f"{RUN}/side"
    endpoint, lease = f"tcp/127.0.0.1:{free_port()}", FLOOD_LEASE_MS
    router = start_router_proc(endpoint, "--lease-ms", str(lease))
    try:
        with ZenohBus(endpoint, lease_ms=lease) as bus, ZenohBus(endpoint, lease_ms=lease) as other:
            full, beside = bus.subscribe(key, fifo=True), bus.subscribe(side, fifo=True)
            side_pub = other.publisher(side)
            assert side_pub.wait_matched(5.0)
            base = peak = own_rss()
            proc = Proc("-c", FLOODER, endpoint, key, str(n), str(size), str(lease), stdin=True)
            try:
                proc.wait_for("MATCHED", time.monotonic() + 30.0)
                until = time.monotonic() + HOLD_S  # the channel unread, its memory watched
                while time.monotonic() < until:
                    peak = max(peak, own_rss())
                    time.sleep(0.02)
                puts = sum(1 for ln in proc.lines if ln.startswith("PUT "))
                print(f"\nheld back after {puts} of {n} puts of {size} bytes; resident memory "
                      f"+{(peak - base) / 1e6:.1f} MB (bound {bound / 1e6:.1f} MB)")  # fmt: skip
                assert not any(ln.startswith("SENT") for ln in proc.lines), "never held back"
                assert peak - base <= bound, (peak - base, bound)
                side_pub.put(b"beside")
                assert beside.recv(timeout=0.3) is None  # held back behind the full channel
                got = []
                while len(got) < n and (sample := full.recv(timeout=10.0)) is not None:
                    got.append(int.from_bytes(sample.payload[:4], "big"))
                    assert len(sample.payload) == size
                assert got == list(range(n))
                sample = beside.recv(timeout=10.0)
                assert sample is not None and sample.payload == b"beside"
                proc.wait_for("SENT", time.monotonic() + 30.0)
            finally:
                proc.kill()
    finally:
        router.kill()


@pytest.mark.integration
def test_fifo_subscription_timeouts_doorbells_and_close():
    """A data subscription with ``fifo`` is read from a Zenoh FIFO channel: recv(timeout)
    returns None when nothing came (woken by a session-local doorbell), data wakes a wait far
    longer than the test, doorbells (its own, a sibling subscription's, one left from an earlier
    wait) never reach the caller, nor a callback subscription of the same session, nor another
    session; close() wakes a blocked recv."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with start_router(endpoint), ZenohBus(endpoint) as a, ZenohBus(endpoint) as b:
        exact = a.subscribe(keys.vnf(RUN, 1), fifo=True)
        star = a.subscribe(keys.all_vnfs(RUN), fifo=True)  # the doorbell of `exact` matches it
        ring = a.subscribe(keys.all_vnfs(RUN), capacity=8)  # the callback path
        other = b.subscribe(keys.everything(RUN))
        assert isinstance(exact, ZenohSubscription) and not isinstance(ring, ZenohSubscription)
        tok = a.liveliness_token(keys.alive(RUN, "leader"))  # a's subscriptions are routed
        wait_until(lambda: b.alive(keys.all_alive(RUN)) == {tok.key}, 5.0, "a's token")
        for timeout in (0.02, 0.1, 0.3):
            assert exact.recv(timeout=timeout) is None  # its doorbells: each wait's and earlier
        assert star.recv(timeout=0.05) is None  # exact's doorbells match star's key too
        assert exact.recv(timeout=0) is None and exact.try_recv() is None
        pub = b.publisher(keys.vnf(RUN, 1))
        threading.Timer(0.1, pub.put, args=(b"late",)).start()  # the data comes while it waits
        woken = in_thread(lambda: exact.recv(timeout=3600.0))
        got = wait_until(lambda: woken, 30.0, "recv woken by the data, not its deadline")[0]
        assert got is not None and got.payload == b"late"
        for sub in (star, ring, other):
            got = sub.recv(timeout=5.0)
            assert got is not None and got.payload == b"late"
        assert ring.overflowed == 0 and exact.overflowed == 0
        assert exact.received == 1 and star.received == 1
        pub.put(b"next")  # what reaches the caller next is this, never a doorbell
        for sub in (exact, star, ring, other):
            got = sub.recv(timeout=5.0)
            assert got is not None and got.payload == b"next"
            assert sub.drain() == []

        threading.Timer(0.2, exact.close).start()  # the close comes while it waits
        closed = in_thread(exact.recv)  # no timeout: only the close ends it
        assert wait_until(lambda: closed, 30.0, "recv woken by the close") == [None]
        assert exact.closed
        pub.put(b"after close")
        assert exact.recv(timeout=0.2) is None
        assert star.recv(timeout=2.0).payload == b"after close"
    assert exact.recv(timeout=0.1) is None and star.try_recv() is None  # bus closed


def test_bell_key_is_a_concrete_key_its_expression_matches():
    for expr in ("a/b", "a/*/c", "a/**", "**", "*/x/**"):
        key = bell_key(expr)
        assert "*" not in key and includes(expr, key), expr


def test_closing_the_alarms_waits_for_a_ring_in_progress():
    """A ring is a put on the session: close() returns only once a ring in progress is done,
    so the session (closed next) outlives it, and no daemon thread is inside Zenoh when Python
    finalises (which aborted the process: "FATAL: exception not rethrown")."""
    started, release, rung = threading.Event(), threading.Event(), []

    def slow_ring(key: str) -> None:
        started.set()
        release.wait(5.0)
        rung.append(key)

    alarms = _Alarms(slow_ring)
    alarms.arm(time.monotonic(), "a/_wake")
    assert started.wait(5.0)
    threading.Timer(0.2, release.set).start()
    alarms.close()
    assert rung == ["a/_wake"]
    assert alarms._thread is not None and not alarms._thread.is_alive()  # no one left to ring
    alarms.arm(time.monotonic(), "a/_wake")  # closed: never rings again
    assert alarms._thread is not None and not alarms._thread.is_alive()
    assert rung == ["a/_wake"]


@pytest.mark.integration
def test_client_without_router_fails_to_open_within_its_timeout():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with pytest.raises(BusError, match="cannot open"):
        ZenohBus(endpoint, open_timeout=0.3)


@pytest.mark.integration
def test_a_client_told_to_stop_gives_up_opening_at_once():
    """A role stopped while its router is gone (its supervisor killed with it) stops retrying
    within a retry period, long before its open timeout."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    stop = threading.Event()
    threading.Timer(0.3, stop.set).start()
    with pytest.raises(BusError, match="stopped while opening"):  # not "cannot open" after 30 s
        ZenohBus(endpoint, open_timeout=30.0, stop=stop)


def test_router_refuses_non_loopback_endpoints():
    for bad in ("tcp/0.0.0.0:7447", "tcp/10.0.0.1:7447", "tcp/[::]:7447", "tcp/localhost:1"):
        with pytest.raises(ValueError):
            start_router(bad)
    assert check_loopback_endpoint("tcp/127.0.0.2:7447") == "tcp/127.0.0.2:7447"
    with pytest.raises(ValueError):
        check_loopback_endpoint("127.0.0.1:7447")


def test_free_port_is_bindable():
    port = free_port()
    with socket.socket() as s:
        s.bind(("127.0.0.1", port))


# ---------------------------------------------------------------------------------------------
# Our key-expression rules and matching agree with Zenoh's

chunk = st.sampled_from(["a", "b", "*", "**"])
expr_text = st.lists(chunk, min_size=1, max_size=5).map("/".join)
key_text = st.lists(st.sampled_from(["a", "b"]), min_size=1, max_size=6).map("/".join)


@settings(max_examples=400, deadline=None)
@given(expr=expr_text, key=key_text)
def test_key_expr_rules_and_matching_agree_with_zenoh(expr, key):
    try:
        zexpr = zenoh.KeyExpr(expr)
    except zenoh.ZError:
        with pytest.raises(ValueError):
            check_key_expr(expr)
        return
    check_key_expr(expr)
    assert includes(expr, key) == zexpr.intersects(zenoh.KeyExpr(key)), (expr, key)
