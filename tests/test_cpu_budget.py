"""common/cpu_budget.py: thread CPU time per phase, and its log line read back."""

from __future__ import annotations

import time

import pytest
from platoon.common.cpu_budget import CpuBudget, parse_summary


def _spin(seconds: float) -> None:
    end = time.thread_time() + seconds
    while time.thread_time() < end:
        pass


def test_cpu_goes_to_its_phase_and_blocking_costs_none():
    b = CpuBudget(("busy", "blocked"))
    for _ in range(4):
        b.mark()
        _spin(0.005)
        b.add("busy")
        time.sleep(0.02)  # the scenario: a blocked phase, which costs no CPU
        b.add("blocked")
        b.tick()
    us = b.per_tick_us()
    assert us["busy"] >= 5000.0 * 0.99  # at least the spun CPU (clock resolution aside)
    assert us["blocked"] < 1000.0  # the sleep costs (almost) no CPU, unlike its 20 ms of wall
    assert b.ticks == 4


def test_summary_round_trips_and_unknown_phases_are_refused():
    b = CpuBudget(("receive", "vnf", "put"))
    b.ns.update(receive=3_000, vnf=250_000, put=71_500)
    b.ticks = 1
    line = "2026-12-15 00:00:00 agent/12 INFO platoon.agent: agent/12 " + b.summary()
    assert parse_summary(line) == pytest.approx(
        {"receive": 3.0, "vnf": 250.0, "put": 72.0}, abs=0.6
    )
    assert parse_summary("agent/12 finished after 10 ticks") is None
    assert parse_summary("cpu per tick: vnf lots (total 1 us over 1 ticks)") is None
    with pytest.raises(KeyError):
        b.add("local")
    assert CpuBudget(("a",)).per_tick_us() == {"a": 0.0}  # no tick yet: zeros, no division
