"""The recorder role: everything a distributed run puts on the bus, assembled into the run folder
that ``platoon sim`` writes (docs/DISTRIBUTED.md).

    python -m platoon.tools.recorder --scenario paper --run RUN --connect ENDPOINT --out DIR

It subscribes to ``platoon/<run>/**`` (common/keys.py) within common.bus.SUBSCRIPTION_BUDGET
bytes (a sample beyond it is refused, logged and counted per key in metrics.json's
``distributed.over_budget``) and prints ``READY`` once subscribed. It reads the bus in windows:
woken by a sample, it takes what has queued, decodes it (common.wire) and sleeps ``BATCH_S``, so
it wakes a few times per tick, not once per sample (75 samples per tick at 25 UAVs; per sample,
the wake-up cost more than the decoding). A sample is stamped with its ``Sample.timestamp``, when
the router received it (a Zenoh router stamps every sample it routes), else its arrival here
(to within BATCH_S). It assembles per tick, as tools.simulation._record_tick does in process:

    VNF state   p_N, R_N, s, s_dot, w, u_LI, theta     from VnfMsg j at tick k
    UAV state   p_B, R_B, p_B_dot, f_t, v_w             from UavStateMsg j at tick k
    command     f_t_dot, omega_B                        from UavCmdMsg j at tick k
    h_j,j+1 = p_Nj - p_Nj+1 - R_Nj+1 l_j   (5)          e_j = p_B - p_N
    v_B = R_B^T p_B_dot, v_air = R_B^T (p_B_dot - v_w) (v_side = its e2 component) -> alpha, beta,
    airspeed

When the world's EventMsg ``end`` has arrived on ``world/ended`` (common.roles.world_ended_key,
a key only the world may put; an ``end`` on the events key, which every role may put, is refused
and counted) and the last tick's messages are in, or ``end_grace_s`` has passed, it writes the
run folder (tools/runfolder.py) and exits 0. Its metrics.json gains a ``distributed`` section:
the real-time factor (simulated time over the wall time from the first tick-0 state to the last
command), the tick latency p50/p99 (a tick's first UavStateMsg to its last UavCmdMsg, by their
router stamps), deadline misses and every other event kind counted, the refusals by reason.

A message the wire refuses, one on a key that does not match its type or sender, a duplicate of
a (kind, UAV, tick) already held and a tick beyond the scenario's end are counted by reason and
logged (the first few of each reason, then every 1000th). A (kind, UAV, tick) never received (an
agent that died and rejoined) is filled and counted in ``distributed.filled``: a VNF is carried
across the gap from its last message with that message's rates (as its follower and the rejoining
agent carry it), a UAV state or command is held (the command is what the world applied).

Durable recording: every ``--segment-s`` of simulated time (SEGMENT_S = 2 s, 200 ticks at
100 Hz), once all of a segment's messages are in (or a segment's worth of ticks later), the
recorder writes its ticks to ``<out>/segments/seg-<k0>.npz`` (raw arrays, received masks, stamps
and counters; tools/runfolder.SegmentFiles) and puts an EventMsg ``recorded`` (its watermark) on
the events key. A recorder killed outright loses at most what came after its last segment; the
supervisor restarts it with ``--resume``: it loads its segments, subscribes and takes the
supervisor's replay of everything since (tools/replay.py), so the final folder has every tick,
and the world's end even if it came while no recorder was up (Recorder.take); one that subscribed
after the world's end went out takes the supervisor's copy, ``<out>/segments/end-<pid>.bin``. A
recorder that stops without the world's end (the world or the router died, a signal) writes the
folder from what it has, the outcome ``"aborted at tick k"`` in metrics.json (``run_status``) and
the marker status.json; the segments are removed once the folder is written.

Judged at the tick: as each tick's VNFs and UAV states are in, the recorder computes its |h| (5),
|e| and VNF speeds s (LimitWatch), and puts the first tick beyond
tools/metrics.DIVERGENCE_LIMIT_M as an EventMsg ``limit``, the first with a VNF speed s <= 0 as
one ``vnf-speed`` (detail JSON: tick, uav, quantity, value), on ``recorder/verdict``
(common/roles.recorder_verdict_key, only the recorder may put it); the supervisor ends the run
there, and the folder's judgement (tools/metrics.judge) names it as ``platoon sim`` does.

With ``--serve-cache`` it also serves the run's last-value cache (every key's latest
common.bus.REJOIN_HISTORY samples, answered to a one-shot get: what a restarted agent rejoins
from).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import logging
import math
import os
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from platoon.common import keys, wire
from platoon.common.bus import OVER_BUDGET, SUBSCRIPTION_BUDGET, Bus, LastPayloads, Sample
from platoon.common.credentials import CredentialsError, load_credentials
from platoon.common.lifeline import tie_to_supervisor
from platoon.common.link_guard import IMPLAUSIBLE, NOT_OWNER, WRONG_SENDER
from platoon.common.roles import (
    LIMIT_VERDICT,
    VNF_SPEED_VERDICT,
    recorder_verdict_key,
    world_ended_key,
)
from platoon.common.stopping import ignore_stop_signals, stop_event_on_signals
from platoon.common.zenoh_bus import ZenohBus
from platoon.model.airframe import angle_of_attack, sideslip
from platoon.model.envelope import after_tick, envelope_of_run
from platoon.model.keyexpr import includes
from platoon.model.scenario import Scenario, ScenarioError, load_scenario
from platoon.model.so3 import rotate, rotate_T
from platoon.model.states import AirframeState, VnfRates, VnfState
from platoon.model.vnf import step as vnf_step
from platoon.tools.metrics import DIVERGENCE_LIMIT_M
from platoon.tools.recording import RecordingBuilder, TickStatsBuilder
from platoon.tools.replay import RECORDED_EVENT, read_replay
from platoon.tools.runfolder import (
    FINISHED,
    MONITOR_FILES,
    SegmentFiles,
    mark_status,
    write_run_folder,
    write_with,
)

log = logging.getLogger("platoon.recorder")

END_EVENT = "end"
DEADLINE_MISS_EVENTS = ("deadline-miss", "deadline_miss", "miss")
LOG_FIRST = 5  # refusals of one reason logged in full before rate limiting
BATCH_S = 0.005  # [s] the reading window: at most one wake-up per window while samples come
SEGMENT_S = 2.0  # [s of simulated time] the ticks of one durable segment (module docstring)
REPLAY_WAIT_S = 60.0  # [s] a resumed recorder waits this long for the supervisor's replay
PREPARED_LOG = "prepared the run folder's write"  # logged once prepare_write is done


# ---------------------------------------------------------------------------------------------
# The functional core: per-tick arrays in, TickStats / Recording out


VNF_FIELDS = {
    "p": (3,),
    "R": (3, 3),
    "s": (),
    "s_dot": (),
    "w": (3,),
    "u_LI": (),
    "theta": (),
    "w_dot": (3,),  # the tick's rates, to carry a VNF across a gap
    "s_ddot": (),
}
UAV_FIELDS = {"p": (3,), "R": (3, 3), "p_dot": (3,), "f_t": (), "v_w": (3,)}
CMD_FIELDS = {"f_t_dot": (), "omega_B": (3,)}
_TYPE_OF_KIND = {
    keys.VNF: wire.VnfMsg,
    keys.UAV_STATE: wire.UavStateMsg,
    keys.UAV_CMD: wire.UavCmdMsg,
}
_KIND_OF_TYPE = {t: kind for kind, t in _TYPE_OF_KIND.items()}


class TickAssembler:
    """Preallocated (tick, UAV) arrays of every VNF state, UAV state and command of a run.

    ``add(msg, stamp)`` files one decoded VnfMsg / UavStateMsg / UavCmdMsg (``stamp``: when the
    router received it [s], module docstring) and returns None, or the reason it was refused
    ("duplicate", "beyond-end"). ``assemble(scenario)`` turns ticks 0..K (K the last tick with a
    UAV state) into the TickStats and Recording of tools/recording.py.
    """

    def __init__(self, n_uavs: int, n_ticks: int) -> None:
        self.n = n_uavs
        self.capacity = n_ticks + 1
        T, N = self.capacity, n_uavs
        self.arrays: dict[str, dict[str, np.ndarray]] = {
            keys.VNF: {f: np.full((T, N, *s), np.nan) for f, s in VNF_FIELDS.items()},
            keys.UAV_STATE: {f: np.full((T, N, *s), np.nan) for f, s in UAV_FIELDS.items()},
            keys.UAV_CMD: {f: np.full((T, N, *s), np.nan) for f, s in CMD_FIELDS.items()},
        }
        self.have = {kind: np.zeros((T, N), dtype=bool) for kind in self.arrays}
        self.first_state = np.full(T, np.inf)  # stamp of the tick's first UavStateMsg
        self.last_cmd = np.full(T, -np.inf)  # stamp of the tick's last UavCmdMsg
        self.last_state_tick = -1

    def add(self, msg: Any, stamp: float) -> str | None:
        kind = _KIND_OF_TYPE[type(msg)]
        k, i = msg.tick, msg.j - 1
        if k >= self.capacity or i >= self.n:
            return "beyond-end"
        if self.have[kind][k, i]:
            return "duplicate"
        row = self.arrays[kind]
        for name in row:
            row[name][k, i] = getattr(msg, name)
        self.have[kind][k, i] = True
        if kind == keys.UAV_STATE:
            self.first_state[k] = min(self.first_state[k], stamp)
            self.last_state_tick = max(self.last_state_tick, k)
        elif kind == keys.UAV_CMD:
            self.last_cmd[k] = max(self.last_cmd[k], stamp)
        return None

    def complete(self, k: int) -> bool:
        """Every VNF, UAV state and command of tick k is in."""
        return 0 <= k < self.capacity and all(h[k].all() for h in self.have.values())

    def n_ticks_received(self) -> int:
        """K + 1: the ticks 0..K up to the last one with a UAV state."""
        return self.last_state_tick + 1

    def filled(self) -> dict[str, int]:
        """How many (UAV, tick) entries of ticks 0..K are missing, per kind."""
        m = self.n_ticks_received()
        return {kind: int((~h[:m]).sum()) for kind, h in self.have.items()}

    def latencies(self) -> np.ndarray:
        """Per complete tick: last command's stamp - first state's stamp [s]."""
        m = self.n_ticks_received()
        lat = self.last_cmd[:m] - self.first_state[:m]
        done = np.array([self.complete(k) for k in range(m)], dtype=bool)
        return lat[done & np.isfinite(lat)]

    def _filled_arrays(self, m: int, dt: float) -> dict[str, dict[str, np.ndarray]]:
        """The arrays of ticks 0..m-1 with every missing entry filled: a UAV state or command
        is carried forward from the UAV's previous tick (for a command, what the world holds),
        a VNF is propagated from its last message with that message's rates (what a follower
        and the rejoining agent itself do: agent/core.py, model.tick.propagate). Entries
        before a UAV's first message take that first one."""
        out: dict[str, dict[str, np.ndarray]] = {}
        for kind, row in self.arrays.items():
            have = self.have[kind][:m]
            # index of the last tick <= k that has the entry (per UAV), else the first one after
            idx = np.where(have, np.arange(m)[:, None], -1)
            idx = np.maximum.accumulate(idx, axis=0)
            first = np.where(have.any(axis=0), have.argmax(axis=0), 0)
            idx = np.where(idx < 0, first[None, :], idx)
            cols = np.arange(self.n)[None, :]
            out[kind] = {name: a[:m][idx, cols] for name, a in row.items()}
        self._propagate_vnf_gaps(out[keys.VNF], self.have[keys.VNF][:m], dt)
        return out

    @staticmethod
    def _propagate_vnf_gaps(x: dict[str, np.ndarray], have: np.ndarray, dt: float) -> None:
        """Overwrite each VNF gap (missing ticks after a received one) with the last received
        state stepped tick by tick with its rates held (u_LI_dot, theta_dot are not on the wire:
        zero, as agent/core.vnf_rates_of)."""
        m, n = have.shape
        for i in range(n):
            k = 1
            while k < m:
                if have[k, i] or not have[:k, i].any():
                    k += 1
                    continue
                k0 = k - 1  # last received tick before the gap
                state = VnfState(**{f: x[f][k0 : k0 + 1, i].copy() for f in VnfState.__slots__})
                rates = VnfRates(
                    w_dot=x["w_dot"][k0 : k0 + 1, i].copy(),
                    s_ddot=x["s_ddot"][k0 : k0 + 1, i].copy(),
                    u_LI_dot=np.zeros(1),
                    theta_dot=np.zeros(1),
                )
                while k < m and not have[k, i]:
                    state = vnf_step(state, rates, dt)
                    for f in VnfState.__slots__:
                        x[f][k, i] = getattr(state, f)[0]
                    k += 1

    def assemble(self, scenario: Scenario):
        """(TickStats, Recording, arrays) of ticks 0..K; ``arrays`` are the filled raw arrays."""
        m = self.n_ticks_received()
        if m < 1:
            raise ValueError("no UAV state was received: nothing to record")
        a = self._filled_arrays(m, scenario.dt)
        x, uav, cmd = a[keys.VNF], a[keys.UAV_STATE], a[keys.UAV_CMD]
        l = np.asarray(scenario.offsets, dtype=float).reshape(-1, 3)
        if self.n > 1:
            h = x["p"][:, :-1] - x["p"][:, 1:] - rotate(x["R"][:, 1:], l)  # (5)
        else:
            h = np.zeros((m, 0, 3))
        e = uav["p"] - x["p"]
        v_body = rotate_T(uav["R"], uav["p_dot"])
        v_air = rotate_T(uav["R"], uav["p_dot"] - uav["v_w"])
        stats = self._stats(scenario, m, x, uav, cmd, h, e, v_body, v_air)
        rec = self._recording(scenario, m, x, uav, cmd, h, e, v_body, v_air)
        stats_b = TickStatsBuilder(m)
        stats_b.set_rows(0, **stats)
        every = scenario.output.record_every
        rec_b = RecordingBuilder(len(range(0, m, every)), self.n)
        rec_b.set_rows(0, **{name: v[::every] for name, v in rec.items()})
        return stats_b.build(), rec_b.build(), a

    @staticmethod
    def _stats(sc, m, x, uav, cmd, h, e, v_body, v_air) -> dict[str, np.ndarray]:
        h_sq = np.einsum("kni,kni->kn", h, h)
        e_sq = np.einsum("kni,kni->kn", e, e)
        air_sq = np.einsum("kni,kni->kn", v_air, v_air)
        w_sq = np.einsum("kni,kni->kn", cmd["omega_B"], cmd["omega_B"])
        total = (
            x["p"].sum(axis=(1, 2))
            + x["R"].sum(axis=(1, 2, 3))
            + uav["p"].sum(axis=(1, 2))
            + uav["R"].sum(axis=(1, 2, 3))
            + uav["p_dot"].sum(axis=(1, 2))
            + cmd["omega_B"].sum(axis=(1, 2))
            + cmd["f_t_dot"].sum(axis=1)
        )
        links = h_sq.shape[1] > 0
        return {
            "t": np.arange(m) * sc.dt,
            "h_max": np.sqrt(h_sq.max(axis=1)) if links else np.zeros(m),
            "h_ms": h_sq.mean(axis=1) if links else np.zeros(m),
            "e_max": np.sqrt(e_sq.max(axis=1)),
            "e_ms": e_sq.mean(axis=1),
            "v_side_max": np.abs(v_air[:, :, 1]).max(axis=1),  # sideslip: air-relative
            "thrust_min": uav["f_t"].min(axis=1),
            "thrust_max": uav["f_t"].max(axis=1),
            "alpha_max": np.arcsin(
                np.minimum(1.0, np.sqrt((v_air[:, :, 2] ** 2 / air_sq).max(axis=1)))
            ),
            "body_rate_max": np.sqrt(w_sq.max(axis=1)),
            "finite": np.isfinite(total),
        }

    @staticmethod
    def _recording(sc, m, x, uav, cmd, h, e, v_body, v_air) -> dict[str, np.ndarray]:
        return {
            "tick": np.arange(m, dtype=np.int64),
            "t": np.arange(m) * sc.dt,
            **{f"vnf_{f}": x[f] for f in VnfState.__slots__},
            **{f"uav_{f}": uav[f] for f in AirframeState.__slots__},
            **cmd,
            "v_air": v_air,
            "v_body": v_body,
            "h": h,
            "e": e,
            "v_side": v_air[:, :, 1],
            "alpha": angle_of_attack(v_air),
            "beta": sideslip(v_air),
            "airspeed": np.linalg.norm(v_air, axis=-1),  # as tools/simulation.py: bit-equal
        }


class LimitWatch:
    """|h|, |e| and the VNF speeds of every tick judged as the tick is recorded
    (tools/metrics.judge judges the same after the run): h_j,j+1 = p_Nj - p_Nj+1 - R_Nj+1 l_j
    (5) and e_j = p_B - p_N from the tick's VnfMsg and UavStateMsg beyond ``limit`` [m], or a
    VNF speed s at or below zero. ``scan(a)`` moves over the ticks whose VNFs and UAV states
    are all in (or, for one with a gap, once LATE_TICKS newer ticks have a UAV state: its
    entries that came are judged) and returns the first (tick, UAV j, quantity, value) with
    quantity ``h`` (j: the link j -> j+1), ``e`` or ``s``, else None; a tick is judged once.
    At one tick a limit comes before a speed, as in judge."""

    LATE_TICKS = 200  # a tick still missing entries this many ticks on is judged as it is

    def __init__(self, offsets: np.ndarray, limit: float) -> None:
        self.l = np.asarray(offsets, dtype=float).reshape(-1, 3)  # l_j of (5)
        self.limit = limit
        self.next_tick = 0  # ticks < next_tick are judged

    def scan(self, a: TickAssembler) -> tuple[int, int, str, float] | None:
        k0, newest = self.next_tick, a.last_state_tick
        if newest < k0:
            return None
        window = slice(k0, newest + 1)
        whole = a.have[keys.VNF][window].all(axis=1) & a.have[keys.UAV_STATE][window].all(axis=1)
        late = np.arange(k0, newest + 1) <= newest - self.LATE_TICKS
        ready = whole | late
        k1 = k0 + (int(np.argmin(ready)) if not ready.all() else ready.size)
        if k1 == k0:
            return None
        self.next_tick = k1
        x, uav = a.arrays[keys.VNF], a.arrays[keys.UAV_STATE]
        p, R = x["p"][k0:k1], x["R"][k0:k1]
        with np.errstate(invalid="ignore", over="ignore"):
            found = []
            if a.n > 1:
                h = p[:, :-1] - p[:, 1:] - rotate(R[:, 1:], self.l)  # (5)
                norm = np.linalg.norm(h, axis=-1)
                found.append(("h", norm, norm > self.limit))  # a missing entry (NaN): not judged
            norm = np.linalg.norm(uav["p"][k0:k1] - p, axis=-1)
            found.append(("e", norm, norm > self.limit))
            s = x["s"][k0:k1]
            found.append(("s", s, a.have[keys.VNF][k0:k1] & ~(s > 0.0)))  # s <= 0 of a VNF in
            first = None
            for quantity, value, bad in found:
                rows = np.flatnonzero(bad.any(axis=1))
                if rows.size:
                    r = int(rows[0])
                    if quantity == "s":  # the first such VNF (judge names it)
                        i = int(np.argmax(bad[r]))
                    else:  # the largest beyond the limit
                        i = int(np.argmax(np.where(bad[r], value[r], -np.inf)))
                    hit = (k0 + r, i + 1, quantity, float(value[r, i]))
                    first = hit if first is None or hit[0] < first[0] else first
        return first


def percentile_ms(values_s: np.ndarray) -> dict[str, float | None]:
    """p50, p99, max and mean of latencies given in seconds, in milliseconds (None if empty)."""
    if values_s.size == 0:
        return {"p50": None, "p99": None, "max": None, "mean": None, "n": 0}
    ms = values_s * 1e3
    return {
        "p50": float(np.percentile(ms, 50)),
        "p99": float(np.percentile(ms, 99)),
        "max": float(ms.max()),
        "mean": float(ms.mean()),
        "n": int(ms.size),
    }


class Segments(SegmentFiles):
    """The durable segments of a recording: ticks [k0, k0 + size) of every array of a
    TickAssembler (values, received masks, stamps), each written once ready, with the counters
    of the recorder as of then. ``load`` fills an assembler from them (a restarted recorder)."""

    def __init__(self, out: Path, capacity: int, dt: float, segment_s: float) -> None:
        super().__init__(out, max(1, round(segment_s / dt)))  # ticks per segment (segment_s > 0)
        self.capacity = capacity

    def replay_path(self, pid: int) -> Path:
        return self.folder / f"replay-{pid}.bin"

    def end_path(self, pid: int) -> Path:
        """The supervisor's copy of the world's end for a restarted recorder (a replay file of
        that one sample, tools/replay.py)."""
        return self.folder / f"end-{pid}.bin"

    def _ready(self, a: TickAssembler, k1: int) -> bool:
        if k1 > a.n_ticks_received():
            return False
        done = all(h[self.next_tick : k1].all() for h in a.have.values())
        return done or a.last_state_tick >= k1 - 1 + self.size  # late ones: written anyway

    def write_ready(self, a: TickAssembler, counters: Counters, max_stamp: float) -> int:
        """Write the segments that are ready; returns how many were written."""
        n = 0
        while self.next_tick < self.capacity:
            k0 = self.next_tick
            k1 = min(k0 + self.size, self.capacity)
            if not self._ready(a, k1):
                break
            self._write(a, k0, k1, counters, max_stamp)
            n += 1
        return n

    def _write(self, a: TickAssembler, k0: int, k1: int, counters: Counters, stamp: float):
        arrays = {f"{kind}.{name}": v[k0:k1] for kind, row in a.arrays.items()
                  for name, v in row.items()}  # fmt: skip
        arrays |= {f"have.{kind}": h[k0:k1] for kind, h in a.have.items()}
        meta = {
            "n_uavs": a.n,
            "counters": dataclasses.asdict(counters),
            "max_stamp": stamp if math.isfinite(stamp) else None,
        }
        arrays |= {"first_state": a.first_state[k0:k1], "last_cmd": a.last_cmd[k0:k1]}
        self.write(k0, k1, arrays, meta)

    def load(self, a: TickAssembler) -> tuple[int, int, Counters, float] | None:
        """Fill ``a`` from the folder's segments (contiguous from tick 0); returns (segments,
        ticks, the counters and newest stamp as of the last one), None if there are none. A
        segment that cannot be read ends the loading (its ticks come from the replay, if
        it still holds them, else are filled)."""
        paths = sorted(self.folder.glob("seg-*.npz")) if self.folder.is_dir() else []
        n, counters, stamp = 0, None, -math.inf
        for path in paths:
            try:
                with np.load(path, allow_pickle=False) as z:
                    meta = json.loads(str(z["meta"]))
                    k0, k1 = int(meta["k0"]), int(meta["k1"])
                    if k0 != self.next_tick or meta["n_uavs"] != a.n or k1 > a.capacity:
                        log.warning("%s: not the next segment of this run: ignored", path)
                        break
                    for kind, row in a.arrays.items():
                        for name, v in row.items():
                            v[k0:k1] = z[f"{kind}.{name}"]
                        a.have[kind][k0:k1] = z[f"have.{kind}"]
                    a.first_state[k0:k1] = z["first_state"]
                    a.last_cmd[k0:k1] = z["last_cmd"]
            except (OSError, ValueError, KeyError) as exc:
                log.warning("%s: unreadable segment (%s): loading stops there", path, exc)
                break
            have_states = np.flatnonzero(a.have[keys.UAV_STATE][k0:k1].any(axis=1))
            if have_states.size:
                a.last_state_tick = max(a.last_state_tick, k0 + int(have_states[-1]))
            counters = Counters(**meta["counters"])
            stamp = meta["max_stamp"] if meta["max_stamp"] is not None else -math.inf
            self.next_tick = k1
            n += 1
        self.written = n
        if counters is None:
            return None
        return n, self.next_tick, counters, stamp

    def bump_restarts(self) -> int:
        """Count this start as a restart of the recorder (a file in the segments' folder)."""
        self.folder.mkdir(parents=True, exist_ok=True)
        path = self.folder / "restarts"
        n = int(path.read_text()) + 1 if path.exists() else 1
        write_with(path, lambda tmp: tmp.write_text(str(n)))
        return n


# ---------------------------------------------------------------------------------------------
# The shell: samples off the bus, decoded, filed


@dataclass(slots=True)
class Counters:
    """What the recorder refused or saw besides the tick data."""

    refused: dict[str, int] = field(default_factory=dict)
    events: dict[str, int] = field(default_factory=dict)
    deadline_misses: int = 0
    leader_cmds: int = 0
    other: int = 0

    def refuse(self, reason: str, detail: str) -> None:
        n = self.refused.get(reason, 0) + 1
        self.refused[reason] = n
        if n <= LOG_FIRST or n % 1000 == 0:
            log.warning("refused (%s, #%d): %s", reason, n, detail)


@dataclass(frozen=True, slots=True, kw_only=True)
class RecorderConfig:
    """What one recorder needs: the run, its scenario and where to write."""

    scenario: Scenario
    run: str
    out: Path
    plots: bool = True
    end_grace_s: float = 2.0  # after "end", wait at most this long for the last tick's messages
    ready_file: Path | None = None  # touched once subscribed (a container health check)
    timeout_s: float | None = None  # give up (exit 1) if no "end" arrives by then
    resume: bool = False  # a restarted recorder: load the durable segments, take the replay
    segment_s: float = SEGMENT_S  # [s of simulated time] per durable segment


class Recorder:
    """Collects one run's samples; ``run(bus, stop)`` until the end event, then ``write()``."""

    def __init__(self, config: RecorderConfig) -> None:
        self.config = config
        sc = config.scenario
        self.assembler = TickAssembler(sc.n_uavs, sc.n_ticks)
        self.counters = Counters()
        self.backlog: list[tuple[float, str, bytes]] = []  # (stamp, key, payload), undecoded
        self._pos = 0  # next backlog entry to decode
        self._kinds: dict[str, tuple[str, int | None] | None] = {}
        self.end_at: float | None = None  # stamp of the end event
        self.end_seen: float | None = None  # when it arrived here [s, time.monotonic()]
        self.end_detail = ""
        self.cache: LastValues | None = None
        # The end is the world's, on a key only the world may put (the router's access
        # control, common/access.py); an ``end`` on the events key (anyone's) is refused.
        self._ended_key = world_ended_key(config.run)
        self.segments = Segments(Path(config.out), sc.n_ticks + 1, sc.dt, config.segment_s)
        self.durable = config.segment_s > 0  # --segment-s 0: the folder at the end only
        self.max_stamp = -math.inf  # the newest stamp taken (events up to it are counted)
        self.resumed_stamp = -math.inf  # resumed: the loaded segments' counters cover events to it
        self.live_events: set[tuple[str, float | None, bytes]] = set()  # resumed: taken live
        #   before the replay (the replay holds them too; see take)
        self.replay_pending = False  # resumed, the supervisor's replay not yet taken
        self._replaying = False
        self.recovery = {"segments_loaded": 0, "ticks_loaded": 0, "replayed": 0, "restarts": 0}
        self._watermark_pub = None
        self.limits = LimitWatch(sc.offsets, DIVERGENCE_LIMIT_M)  # judged at the tick
        self.beyond: tuple[int, int, str, float] | None = None  # the first tick beyond it
        self._verdict_pub = None
        self._sub: Any = None  # the subscription to the run's keys (run)
        self._reference: Any = None  # model.tick.initial_state of the scenario (prepare_write)
        self._preparing: threading.Thread | None = None

    # --- filing
    def _kind(self, key: str) -> tuple[str, int | None] | None:
        kind = self._kinds.get(key, False)
        if kind is False:
            try:
                run, k, j = keys.split(key)
                kind = (k, j) if run == self.config.run else None
            except ValueError:
                kind = None
            self._kinds[key] = kind
        return kind

    def take(self, samples: list[Sample], stamp: float) -> None:
        """Keep samples that arrived at ``stamp`` [s, time.time()'s clock], each stamped with its
        own ``timestamp`` if it has one (the router's); events are decoded at once. An event of
        the supervisor's replay is counted already if the loaded segments' counters cover its
        stamp, or if it also came live before the replay was taken (the replay is written once
        the restarted recorder has subscribed, so both can hold it); every other one is taken,
        however old: the world's end, put while no recorder was up, comes only in the replay."""
        if self.cache is not None:
            self.cache.store(samples)
        for s in samples:
            t = stamp if s.timestamp is None else s.timestamp
            if s.key == self._ended_key:
                self._world_end(s.payload, t)
                continue
            kind = self._kind(s.key)
            if kind is not None and kind[0] == keys.EVENTS:
                seen = (s.key, s.timestamp, s.payload)
                if self._replaying and (t <= self.resumed_stamp or seen in self.live_events):
                    continue
                if self.replay_pending and not self._replaying:
                    self.live_events.add(seen)
                self._event(s.key, s.payload, t)
            else:
                self.backlog.append((t, s.key, s.payload))
            if not self._replaying:
                self.max_stamp = max(self.max_stamp, t)

    def _decode_event(self, key: str, payload: bytes) -> wire.EventMsg | None:
        try:
            return wire.decode(payload, wire.EventMsg)
        except wire.DecodeError as exc:
            self.counters.refuse(exc.reason, f"{key}: {exc}")
            return None

    def _event(self, key: str, payload: bytes, stamp: float) -> None:
        ev = self._decode_event(key, payload)
        if ev is None:
            return
        c = self.counters
        if ev.kind == RECORDED_EVENT and ev.source == "recorder":
            return  # our own watermark (tools/replay.py trims by it)
        if ev.kind == END_EVENT:
            c.refuse(NOT_OWNER, f"{key}: end at tick {ev.tick} from {ev.source!r}: "
                     f"the world's end comes on {self._ended_key} only")  # fmt: skip
            return
        c.events[ev.kind] = c.events.get(ev.kind, 0) + 1
        if ev.kind in DEADLINE_MISS_EVENTS:
            c.deadline_misses += 1  # the world publishes one per UAV and tick
        n = c.events[ev.kind]
        if n <= LOG_FIRST or n % 1000 == 0:
            log.info(
                "event %s #%d from %s at tick %d: %s", ev.kind, n, ev.source, ev.tick, ev.detail
            )

    def _world_end(self, payload: bytes, stamp: float) -> None:
        """The world's end (common.roles.world_ended_key, a key only the world may put): the
        first one taken, once; anything else on that key is refused and counted."""
        key = self._ended_key
        ev = self._decode_event(key, payload)
        if ev is None:
            return
        if ev.kind != END_EVENT or ev.source != "world":
            self.counters.refuse(NOT_OWNER, f"{key}: {ev.kind} from {ev.source!r}")
            return
        if self.end_at is not None:
            return  # the same end again (the supervisor's copy for a restarted recorder)
        self.counters.events[END_EVENT] = self.counters.events.get(END_EVENT, 0) + 1
        self.end_at = stamp
        self.end_seen = time.monotonic()
        self.end_detail = ev.detail
        log.info("end event at tick %d: %s", ev.tick, ev.detail)

    def decode_some(self, limit: int | None = None) -> None:
        """Decode and file up to ``limit`` backlog samples (None: all)."""
        stop = len(self.backlog) if limit is None else min(len(self.backlog), self._pos + limit)
        while self._pos < stop:
            stamp, key, payload = self.backlog[self._pos]
            self.backlog[self._pos] = None  # type: ignore[call-overload]  # free as we go
            self._pos += 1
            self._file(stamp, key, payload)
        if self._pos == len(self.backlog) and self._pos:
            self.backlog.clear()
            self._pos = 0

    def _file(self, stamp: float, key: str, payload: bytes) -> None:
        kind = self._kind(key)
        if kind is not None and kind[0] == keys.LEADER_CMD:
            self.counters.leader_cmds += 1
            return
        expected = None if kind is None else _TYPE_OF_KIND.get(kind[0])
        if kind is None or expected is None:
            self.counters.other += 1
            return
        j = kind[1]
        try:
            msgs = wire.decode_many(payload, expected)  # a VNF key carries batches
        except wire.DecodeError as exc:
            self.counters.refuse(exc.reason, f"{key}: {exc}")
            return
        for msg in msgs:
            if msg.j != j:
                self.counters.refuse(WRONG_SENDER, f"{key}: message of j={msg.j}")
                continue
            bound = wire.implausible(msg)  # a value no airframe could produce is no data
            if bound is not None:
                self.counters.refuse(IMPLAUSIBLE, f"{key}: tick {msg.tick}: {bound}")
                continue
            reason = self.assembler.add(msg, stamp)
            if reason == "duplicate" and self._replaying:
                continue  # the replay overlaps what came live: expected
            if reason is not None:
                self.counters.refuse(reason, f"{key}: tick {msg.tick}")
            elif self._replaying:
                self.recovery["replayed"] += 1

    # --- the loop
    def run(self, bus: Bus, stop: threading.Event, *, on_ready=None) -> bool:
        """Subscribe and collect until the end event (True) or ``stop`` / timeout (False)."""
        cfg = self.config
        sub = bus.subscribe(keys.everything(cfg.run), budget=SUBSCRIPTION_BUDGET)
        self._sub = sub  # its refusals beyond the budget go into metrics.json (write)
        with contextlib.suppress(Exception):  # informative only (the replay's trim)
            self._watermark_pub = bus.publisher(keys.events(cfg.run))
        self._verdict_pub = bus.publisher(recorder_verdict_key(cfg.run))
        if cfg.resume:
            self.resume()
        if on_ready is not None:
            on_ready()
        try:
            return self._collect(sub, stop)
        finally:
            sub.close()  # nothing more lands while the folder is written (a flood, a stop)

    def _collect(self, sub, stop: threading.Event) -> bool:
        cfg = self.config
        clock = time.monotonic
        t0 = clock()
        last_tick = cfg.scenario.n_ticks
        while not stop.is_set():
            batch = sub.drain()
            if batch:  # the window's samples (module docstring)
                self.take(batch, time.time())
                self.decode_some(None)
                if self.durable:
                    self._write_segments()
                self._judge_ticks()
            if self.replay_pending:
                self._take_replay(t0)
            elif cfg.resume and self.end_seen is None:
                self._take_end_copy()
            if self.end_seen is not None and not self.replay_pending:
                if self.assembler.complete(min(self.assembler.last_state_tick, last_tick)):
                    return True
                if clock() - self.end_seen > cfg.end_grace_s:
                    log.warning(
                        "end + %.1f s: tick %d still incomplete, writing what arrived",
                        cfg.end_grace_s,
                        self.assembler.last_state_tick,
                    )
                    return True
            if cfg.timeout_s is not None and clock() - t0 > cfg.timeout_s:
                log.error("no end event within %.0f s", cfg.timeout_s)
                return False
            if batch:
                stop.wait(BATCH_S)  # let the next samples gather
                continue
            s = sub.recv(timeout=0.1 if self.end_seen is None else 0.01)
            if s is not None:
                self.take([s], time.time())
        return False

    def _judge_ticks(self) -> None:
        """|h|, |e| and the VNF speeds of the ticks recorded since the last call (LimitWatch);
        the first tick beyond the limit (EventMsg kind ``limit``) or with a VNF speed at or
        below zero (kind ``vnf-speed``) is put on recorder/verdict, once: the supervisor ends
        the run there."""
        if self.beyond is not None:
            return
        hit = self.limits.scan(self.assembler)
        if hit is None:
            return
        self.beyond = hit
        k, j, quantity, value = hit
        detail = {"tick": k, "uav": j, "quantity": quantity, "value": value}
        if quantity == "s":
            kind = VNF_SPEED_VERDICT
            log.error("tick %d: VNF %d speed s = %.3g m/s <= 0", k, j, value)
        else:
            kind = LIMIT_VERDICT
            log.error("tick %d: |%s| = %.3g m > %g m (%s %d): beyond the limit", k, quantity,
                      value, DIVERGENCE_LIMIT_M, "link" if quantity == "h" else "UAV",
                      j)  # fmt: skip
        ev = wire.EventMsg(tick=k, t=k * self.config.scenario.dt, source="recorder",
                           kind=kind, detail=json.dumps(detail))  # fmt: skip
        try:
            self._verdict_pub.put(wire.encode(ev))
        except Exception as exc:  # noqa: BLE001 (the folder still judges it after the run)
            log.warning("cannot put the verdict: %s", exc)

    # --- durability (module docstring, "Durable recording")
    def _write_segments(self) -> None:
        """Write every segment that is ready (all its ticks in, or a segment's worth of ticks
        after it arrived) and announce the watermark."""
        wrote = self.segments.write_ready(self.assembler, self.counters, self.max_stamp)
        if wrote and self._watermark_pub is not None:
            k = self.segments.next_tick - 1
            t = k * self.config.scenario.dt
            ev = wire.EventMsg(tick=k, t=t, source="recorder", kind=RECORDED_EVENT,
                               detail=f"ticks 0..{k} durable")  # fmt: skip
            with contextlib.suppress(Exception):
                self._watermark_pub.put(wire.encode(ev))

    def resume(self) -> None:
        """A restarted recorder: the durable segments of the folder loaded (ticks, stamps, the
        counters as of the last one); what came after them is the supervisor's replay."""
        loaded = self.segments.load(self.assembler)
        if loaded is not None:
            n, ticks, counters, max_stamp = loaded
            self.counters = counters
            self.max_stamp = self.resumed_stamp = max_stamp
            self.recovery.update(segments_loaded=n, ticks_loaded=ticks)
        self.recovery["restarts"] = self.segments.bump_restarts()
        self.replay_pending = True
        log.info("resumed: %d segments, ticks 0..%d", self.recovery["segments_loaded"],
                 self.segments.next_tick - 1)  # fmt: skip

    def _take_replay(self, t0: float) -> None:
        """The supervisor's replay file for this process, once it is there: taken as samples
        (duplicates of what came live dropped)."""
        path = self.segments.replay_path(os.getpid())
        if path.exists():
            self.decode_some(None)
            samples = read_replay(path)
            self._replaying = True
            try:
                self.take(samples, time.time())
                self.decode_some(None)
            finally:
                self._replaying = False
            n = self.recovery["replayed"]
            log.info("replay: %d samples, %d entries recovered", len(samples), n)
        elif time.monotonic() - t0 > REPLAY_WAIT_S:
            log.error("no replay after %.0f s: the ticks of the outage are filled", REPLAY_WAIT_S)
        else:
            return
        self.replay_pending = False
        self.live_events.clear()

    def _take_end_copy(self) -> None:
        """A restarted recorder can subscribe after the world's end went out: the supervisor
        then writes the world's end sample, as it came on the world's key, beside the replay
        (Segments.end_path), and this takes it as if it had come live."""
        path = self.segments.end_path(os.getpid())
        if not path.exists():
            return
        try:
            samples = read_replay(path)
        except (OSError, ValueError) as exc:
            log.warning("the world's end from the supervisor: %s", exc)
            return
        for s in samples:
            if s.key == self._ended_key:
                self._world_end(s.payload, time.time() if s.timestamp is None else s.timestamp)

    def outcome(self, ended: bool) -> str:
        """ "finished" (the end event and every tick), else "aborted at tick k" (k: the last
        tick recorded)."""
        sc = self.config.scenario
        m = self.assembler.n_ticks_received()
        if ended and m == sc.n_ticks + 1:
            return FINISHED
        return f"aborted at tick {m - 1}"

    # --- the output
    def prepare_write(self) -> None:
        """The scenario's initial state, which the run folder's write needs, made before it is
        needed (model.tick.initial_state: scipy, and the compiled trim's first call, which loads
        numba's typing registry: about 1 s of CPU, 2.5 s and more under load). Made at a stop,
        under a flood of junk that took the CPU, it took most of the stop's grace; prepared, the
        write is the recording's own work (about 0.1 s for a short run)."""
        t0 = time.monotonic()
        from platoon.model.tick import initial_state  # noqa: PLC0415

        self._reference = initial_state(self.config.scenario)
        log.info("%s in %.1f s", PREPARED_LOG, time.monotonic() - t0)

    def announce_ready(self) -> None:
        """READY on stdout (what the supervisor waits for), and the ready file touched; then the
        writer's preparation (prepare_write) on a thread of its own, while the roles start, so
        that a Ctrl-C's partial folder is written within the supervisor's stop bound."""
        ready_file = self.config.ready_file
        if ready_file is not None:
            Path(ready_file).parent.mkdir(parents=True, exist_ok=True)
            Path(ready_file).touch()
        print("READY", flush=True)
        self.prepare_write_ahead()

    def prepare_write_ahead(self) -> None:
        """prepare_write on a daemon thread (write waits for it if it has not finished)."""
        self._preparing = threading.Thread(target=self.prepare_write, name="prepare", daemon=True)
        self._preparing.start()

    def write(self, *, complete: bool = True) -> dict:
        """Write the run folder; returns its metrics."""
        if self._preparing is not None:
            self._preparing.join()
        if self._reference is None:
            self.prepare_write()
        self.decode_some(None)
        cfg, sc = self.config, self.config.scenario
        a = self.assembler
        stats, rec, arrays = a.assemble(sc)
        m = a.n_ticks_received()
        started, ended = a.first_state[0], np.max(a.last_cmd[:m])  # +-inf: none arrived
        wall = float(ended - started) if np.isfinite(started) and np.isfinite(ended) else 0.0
        uav, cmd = arrays[keys.UAV_STATE], arrays[keys.UAV_CMD]
        envelope = envelope_of_run(  # model/envelope.py, from every tick's state and command
            rotate_T(uav["R"], uav["p_dot"] - uav["v_w"]),
            uav["f_t"],
            cmd["omega_B"],
            sc.envelope,
            after_tick(sc.dt),
        )
        result = DistributedResult(
            stats=stats,
            recording=rec,
            initial=_initial_state(self._reference, arrays),
            wall_s=wall,
            envelope=envelope,
        )
        sim_s = float(stats.t[-1])
        c = self.counters
        over = dict(getattr(self._sub, "refused", None) or {})  # beyond the byte budget
        if over:
            c.refused[OVER_BUDGET] = c.refused.get(OVER_BUDGET, 0) + sum(over.values())
        outcome = self.outcome(complete)
        distributed = {
            "run": cfg.run,
            "complete": outcome == FINISHED,
            "outcome": outcome,
            "ticks": m,
            "ticks_expected": sc.n_ticks + 1,
            "wall_s": wall,
            "real_time_factor": sim_s / wall if wall > 0 else None,
            "tick_latency_ms": percentile_ms(a.latencies()),
            "deadline_misses": c.deadline_misses,
            "events": dict(sorted(c.events.items())),
            "refused": dict(sorted(c.refused.items())),
            "over_budget": {
                "budget_bytes": SUBSCRIPTION_BUDGET,
                "by_key": dict(sorted(over.items())),
                "peak_bytes": getattr(self._sub, "peak_bytes", None),
            },  # fmt: skip
            "filled": a.filled(),
            "leader_cmds": c.leader_cmds,
            "other_samples": c.other,
            "world": _world_summary(self.end_detail),
            "segments": self.segments.summary(),
            "recorder_recovery": self.recovery,
        }
        world = distributed["world"]
        if world is not None and isinstance(world.get("deadline_misses"), dict):
            # the world's own count is authoritative (events are informative)
            distributed["deadline_misses"] = sum(int(v) for v in world["deadline_misses"].values())
        metrics = write_run_folder(
            cfg.out,
            sc,
            result,
            plots=cfg.plots and complete,
            outcome=outcome,
            extra={"distributed": distributed},
            leave=MONITOR_FILES,  # the monitor's, vouched for by the supervisor
        )
        self.segments.remove()  # superseded by the folder's files, which are in place
        log.info(
            "wrote %s: %d ticks, real-time factor %s, latency p50 %s ms",
            cfg.out,
            m,
            _fmt(metrics["distributed"]["real_time_factor"]),
            _fmt(metrics["distributed"]["tick_latency_ms"]["p50"]),
        )
        return metrics


def _fmt(x) -> str:
    return "n/a" if x is None else f"{x:.3g}"


def _world_summary(detail: str) -> dict | None:
    """The JSON summary the world puts in its end event's detail (world/main.py), or None."""
    try:
        doc = json.loads(detail)
    except ValueError:
        return None
    return doc if isinstance(doc, dict) else None


@dataclass(frozen=True, slots=True, kw_only=True)
class DistributedResult:
    """What tools.runfolder.write_run_folder reads of a tools.simulation.SimResult."""

    stats: Any  # tools.recording.TickStats
    recording: Any  # tools.recording.Recording
    initial: Any  # model.tick.SimState (tick 0 as recorded)
    wall_s: float
    envelope: Any = None  # model.envelope.EnvelopeTally


def _initial_state(ref, arrays: dict[str, dict[str, np.ndarray]]):
    """The tick-0 state as recorded, in tools.simulation's SimState: ``ref`` (the scenario's
    model.tick.initial_state) with the recorded VNFs and airframes (s_ref and the wind filters
    at tick 0 are the scenario's, which the roles start from too)."""
    x, uav = arrays[keys.VNF], arrays[keys.UAV_STATE]
    vnf = VnfState(**{f: np.array(x[f][0]) for f in VnfState.__slots__})
    af = AirframeState(**{f: np.array(uav[f][0]) for f in AirframeState.__slots__})
    return dataclasses.replace(ref, tick=0, vnf=vnf, uav=af)


# ---------------------------------------------------------------------------------------------
# The role


def main(
    config: RecorderConfig,
    bus: Bus,
    stop: threading.Event | None = None,
    *,
    serve_cache: bool = False,
) -> int:
    """Record one run on ``bus`` (and serve its last-value cache); 0 once the run folder is
    written after the end event, 1 if stopped or timed out before it (what arrived is written)."""
    stop = stop or threading.Event()
    Path(config.out).mkdir(parents=True, exist_ok=True)
    mark_status(config.out, complete=False, outcome="recording")
    rec = Recorder(config)
    if serve_cache:
        rec.cache = LastValues(bus, config.run)

    ended = rec.run(bus, stop, on_ready=rec.announce_ready)
    if rec.assembler.n_ticks_received() == 0:
        log.error("nothing recorded (no UAV state arrived)")
        return 1
    if threading.current_thread() is threading.main_thread():  # not in a thread of a test
        ignore_stop_signals()  # a second signal must not cut the folder's write short
    rec.write(complete=ended)
    return 0 if ended else 1


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m platoon.tools.recorder",
        description="Record a distributed run (every message under platoon/<run>/**) and write "
        "its run folder when the world's end event arrives. Prints READY once subscribed.",
    )
    p.add_argument("--scenario", required=True, help="shipped scenario name or TOML path")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--run", required=True, help="run id (the key prefix platoon/<run>)")
    p.add_argument("--connect", required=True, metavar="ENDPOINT", help="router endpoint")
    p.add_argument("--credentials", metavar="FILE", help="Zenoh credentials file (0600)")
    p.add_argument("--out", required=True, help="run folder to write")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument(
        "--serve-cache",
        action="store_true",
        help="also serve the run's last-value cache (what a restarted agent rejoins from)",
    )
    p.add_argument("--ready-file", help="file touched once subscribed (container health check)")
    p.add_argument("--timeout", type=float, help="give up after this many seconds without end")
    p.add_argument("--end-grace", type=float, default=2.0, help="seconds to wait after end")
    p.add_argument(
        "--resume",
        action="store_true",
        help="a restarted recorder: load the folder's durable segments and take the "
        "supervisor's replay of what came after them",
    )
    p.add_argument(
        "--segment-s",
        type=float,
        default=SEGMENT_S,
        help=f"simulated seconds per durable segment (default {SEGMENT_S:g}; 0: none, the run "
        "folder is written at the end only)",
    )
    p.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    return p


class LastValues:
    """The run's last-value cache, fed by the recorder's own subscription (no second copy of the
    traffic): the latest common.bus.REJOIN_HISTORY payloads (at most common.bus.CACHE_KEY_BYTES,
    common.bus.LastPayloads) of every key under
    ``platoon/<run>/**``, answered to a ``Bus.get``, oldest first, through a queryable on
    the same key expression (common.bus.Bus.queryable)."""

    def __init__(self, bus: Bus, run: str) -> None:
        self._latest = LastPayloads()  # at most CACHE_KEY_BYTES of each key
        self._lock = threading.Lock()
        self._queryable = bus.queryable(keys.everything(run), self._answer)

    def store(self, samples: list[Sample]) -> None:
        with self._lock:
            add = self._latest.add
            for s in samples:
                add(s.key, s.payload)

    def _answer(self, query_key_expr: str) -> list[tuple[str, bytes]]:
        with self._lock:
            return [
                (k, v)
                for k, held in self._latest.held.items()
                if includes(query_key_expr, k)
                for v in held
            ]


def cli(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=args.log_level, format="%(asctime)s %(name)s %(levelname)s %(message)s"
    )
    try:
        scenario = load_scenario(args.scenario, args.set)
        keys.check_run(args.run)
    except (ScenarioError, ValueError) as err:
        log.error("%s", err)
        return 2
    stop = stop_event_on_signals(log)  # then writes what arrived (common/stopping.py)
    tie_to_supervisor()
    config = RecorderConfig(
        scenario=scenario,
        run=args.run,
        out=Path(args.out),
        plots=not args.no_plots,
        end_grace_s=args.end_grace,
        ready_file=Path(args.ready_file) if args.ready_file else None,
        timeout_s=args.timeout,
        resume=args.resume,
        segment_s=args.segment_s,
    )
    try:
        cred = None if args.credentials is None else load_credentials(args.credentials)
    except CredentialsError as exc:
        log.error("%s", exc)
        return 2
    with ZenohBus(args.connect, open_timeout=30.0, credentials=cred) as bus:
        return main(config, bus, stop, serve_cache=args.serve_cache)


if __name__ == "__main__":
    sys.exit(cli())
