"""The monitor and its Rerun recording (monitor/). Every check reads the saved monitor.rrd back
with Rerun's own reader (rr.chunk.RrdReader) and compares it with the run's own time series:
tools.simulation's Recording for the in-memory runs (the simulation's messages replayed, or the
real roles in threads), the recorder's timeseries.parquet for the real distributed run.

Every wait is bounded; every thread and process is stopped in a ``finally``."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
import warnings
from collections import Counter
from contextlib import suppress
from dataclasses import dataclass, field, replace
from pathlib import Path

import msgpack
import numpy as np
import pytest
import rerun as rr
from platoon.agent.main import AgentConfig
from platoon.agent.main import main as agent_main
from platoon.common import keys, wire
from platoon.common.bus import InMemoryHub
from platoon.common.router import free_port
from platoon.leader.main import LeaderConfig
from platoon.leader.main import main as leader_main
from platoon.model.envelope import report as envelope_report
from platoon.model.envelope import summary_line as envelope_summary_line
from platoon.model.scenario import load_scenario
from platoon.monitor import dashboard
from platoon.monitor.main import MonitorConfig, agent_of, config_from_scenario
from platoon.monitor.main import main as monitor_main
from platoon.monitor.replay import sim_messages
from platoon.monitor.ticks import TickAssembler
from platoon.monitor.viewer import WebViewer
from platoon.tools.rrd_export import write_rrd
from platoon.tools.simulation import run as sim_run
from platoon.world.main import WorldConfig
from platoon.world.main import main as world_main
from test_roles import Platoon
from waiting import wait_until

ROOT = Path(__file__).resolve().parents[1]
RUN = "mon-test"
TOL = 1e-9
SEGMENT = "operator.segments=[{start=0.2, end=1.8, ramp=0.4, u=[0.3, 0.5, -0.3]}]"


def scenario(n: int = 4, duration: float = 1.5, *more: str):
    return load_scenario(
        "paper",
        [f"n_uavs={n}", f"duration={duration}", SEGMENT, "wind.turbulence_sigma=0.5", *more],
    )


# ---------------------------------------------------------------------------------------------
# Reading a recording back


@dataclass
class Rrd:
    """What a .rrd holds: per entity the (tick -> values) of its Scalars, the components logged
    on it, its static and (tick -> value) temporal components, the text log entries, and the
    number of blueprint stores."""

    scalars: dict[str, dict[int, np.ndarray]] = field(default_factory=dict)
    components: dict[str, set[str]] = field(default_factory=dict)
    texts: list[tuple[int | None, str, str]] = field(default_factory=list)
    static: dict[str, dict[str, object]] = field(default_factory=dict)
    temporal: dict[str, dict[str, dict[int, object]]] = field(default_factory=dict)
    n_blueprints: int = 0

    def series(self, entity: str) -> dict[int, np.ndarray]:
        return self.scalars.get("/" + entity, {})

    def uav(self, name: str, j: int) -> dict[int, np.ndarray]:
        """UAV j's values (1,) by tick of h, e or v_side at every tick (platoon/full/<name>)."""
        i = j - dashboard.first_uav(name)
        return {k: v[i : i + 1] for k, v in self.series(dashboard.full_path(name)).items()}


def read_rrd(path: Path) -> Rrd:
    reader = rr.chunk.RrdReader(path)
    out = Rrd(n_blueprints=len(reader.blueprints()))
    for chunk in reader.stream().collect().stream():
        ent = chunk.entity_path
        rb = chunk.to_record_batch()
        names = rb.schema.names
        out.components.setdefault(ent, set()).update(n for n in names if ":" in n)
        ticks = rb.column("tick").to_pylist() if "tick" in names else None
        if ticks is None:
            for n in names:
                if ":" in n:
                    out.static.setdefault(ent, {})[n] = rb.column(n).to_pylist()[-1]
        else:
            for n in names:
                if ":" not in n or n.startswith("TextLog"):
                    continue
                vals = rb.column(n).to_pylist()
                if n == "Scalars:scalars":
                    vals = [np.array(v, dtype=float) for v in vals]
                    by_tick = out.scalars.setdefault(ent, {})
                else:
                    by_tick = out.temporal.setdefault(ent, {}).setdefault(n, {})
                by_tick.update(zip(ticks, vals, strict=True))
        if "TextLog:text" in names:
            levels = rb.column("TextLog:level").to_pylist() if "TextLog:level" in names else None
            for r, text in enumerate(rb.column("TextLog:text").to_pylist()):
                lvl = levels[r][0] if levels and levels[r] else ""
                out.texts.append((ticks[r] if ticks else None, lvl, text[0]))
    return out


def torn_copy(path: Path, copy: Path) -> Rrd | None:
    """The recording a live monitor has written to ``path`` so far, as a kill -9 would leave it
    (copied to ``copy``: no footer yet); None if the copy ends inside a frame."""
    copy.write_bytes(path.read_bytes())
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="RRD file has no footer")
        try:
            return read_rrd(copy)
        except RuntimeError:  # "Failed to read RRD file": a frame still being written
            return None


def holds_ticks(path: Path, copy: Path, entity: str, ticks: range) -> Rrd | None:
    """The torn copy of ``path`` if it holds ``entity`` at every one of ``ticks``, else None."""
    rrd = torn_copy(path, copy)
    return rrd if rrd is not None and set(ticks) <= set(rrd.series(entity)) else None


def norms(a: np.ndarray) -> np.ndarray:
    return np.sqrt(np.einsum("...i,...i->...", a, a))


def window_peaks(ticks: list[int], values: np.ndarray, every: int) -> dict[int, np.ndarray]:
    """What a plot must show: per window of ``every`` ticks (tick // every) of the rows
    ``values`` (len(ticks), k), the value of largest magnitude of each column, at the window's
    first tick."""
    out: dict[int, np.ndarray] = {}
    windows: dict[int, list[int]] = {}
    for r, k in enumerate(ticks):
        windows.setdefault(k // every, []).append(r)
    for rows in windows.values():
        block = values[rows].reshape(len(rows), -1)
        out[ticks[rows[0]]] = block[np.abs(block).argmax(axis=0), np.arange(block.shape[1])]
    return out


def assert_matches_recording(rrd: Rrd, rec, ticks: range, every: int = 10) -> None:
    """|h|, |e|, v_B(2) of every UAV and their worst cases at every tick equal the simulation's
    Recording (record_every = 1, so row k is tick k) within TOL; and every plot (those and alpha,
    beta, airspeed, thrust, body rates) shows the value of largest magnitude of each window of
    ``every`` ticks."""
    n = rec.n_uavs
    idx = list(ticks)
    h, e = norms(rec.h), norms(rec.e)
    v_side = rec.v_side
    full = [("e", e), ("v_side", v_side)] + ([("h", h)] if n > 1 else [])
    for name, ref in full:
        got = rrd.series(dashboard.full_path(name))
        assert set(ticks) <= set(got), (name, sorted(set(ticks) - set(got))[:5])
        np.testing.assert_allclose(
            np.stack([got[k] for k in idx]), ref[idx], rtol=0, atol=TOL, err_msg=name
        )
    for name, ref in [("e", e)] + ([("h", h)] if n > 1 else []):
        worst = rrd.series(dashboard.worst_path(name))
        np.testing.assert_allclose([worst[k][0] for k in idx], ref[idx].max(axis=1), atol=TOL)
    side_worst = v_side[idx, np.abs(v_side[idx]).argmax(axis=1)]
    deg = 180 / np.pi
    plots = {
        "e": np.column_stack((e[idx], e[idx].max(axis=1))),
        "v_side": np.column_stack((v_side[idx], np.abs(side_worst))),
        "alpha": rec.alpha[idx] * deg,
        "beta": rec.beta[idx] * deg,
        "airspeed": rec.airspeed[idx],
        "thrust": rec.uav_f_t[idx],
        "body_rate": rec.omega_B[idx].reshape(len(idx), -1),
    }
    if n > 1:
        plots["h"] = np.column_stack((h[idx], h[idx].max(axis=1)))
    for name, ref in plots.items():
        want = window_peaks(idx, ref, every)
        got = rrd.series(dashboard.plot_path(name))
        assert set(want) <= set(got), (name, sorted(set(want) - set(got))[:5])
        np.testing.assert_allclose(
            np.stack([got[k] for k in want]), np.stack(list(want.values())), atol=TOL,
            err_msg=f"plot {name}",
        )  # fmt: skip


# ---------------------------------------------------------------------------------------------
# Driving a monitor on an in-memory hub


class Runner:
    """The monitor's main() in a thread on a hub; ``result()`` joins it (bounded)."""

    def __init__(self, hub: InMemoryHub, config: MonitorConfig) -> None:
        self.bus = hub.bus("monitor")
        self.stop = threading.Event()
        self.ready = threading.Event()
        self.summary = None
        self.error: BaseException | None = None

        def body() -> None:
            try:
                with self.bus:
                    self.summary = monitor_main(
                        config, self.bus, ready=self.ready.set, stop=self.stop
                    )
            except BaseException as exc:
                self.error = exc

        self.thread = threading.Thread(target=body, name="monitor", daemon=True)
        self.thread.start()
        assert self.ready.wait(20), "the monitor did not get ready"

    def result(self, timeout: float = 60.0):
        self.thread.join(timeout)
        if self.thread.is_alive():
            self.stop.set()
            self.thread.join(10)
            raise AssertionError(f"the monitor did not finish within {timeout} s")
        if self.error is not None:
            raise self.error
        return self.summary


def publish(hub: InMemoryHub, messages, *, skip=lambda tick, key: False, extra=None, pace_s=0.0):
    """Put every (key, payload) of the replayed ticks on the hub (skip returns True to leave one
    out; extra(tick) returns more (key, payload) to put after that tick's)."""
    bus = hub.bus("platoon")
    pubs: dict[str, object] = {}
    with bus:
        for tm in messages:
            batch = list(tm.messages) + (list(extra(tm.tick)) if extra else [])
            for key, data in batch:
                if skip(tm.tick, key):
                    continue
                pub = pubs.get(key)
                if pub is None:
                    pub = pubs[key] = bus.publisher(key)
                pub.put(data)
            if pace_s:
                time.sleep(pace_s)  # the feed's pace: ticks arrive over time, as from a run


def monitor_config(sc, out: Path, **kw) -> MonitorConfig:
    return config_from_scenario(sc, run=RUN, out=out, **kw)


@pytest.fixture(scope="module")
def replayed(tmp_path_factory):
    """One replayed run of 4 UAVs, 1.5 s: the simulation's messages through the monitor."""
    sc = scenario()
    out = tmp_path_factory.mktemp("replayed")
    hub = InMemoryHub()
    mon = Runner(hub, monitor_config(sc, out))
    publish(hub, sim_messages(sc, RUN), pace_s=0.001)
    summary = mon.result()
    return sc, out, summary, read_rrd(out / "monitor.rrd"), sim_run(sc).recording, mon.bus


def test_the_recording_matches_the_simulation_at_every_tick(replayed):
    sc, out, summary, rrd, rec, bus = replayed
    # it only observes: no publisher, one token (its own liveliness)
    assert bus.declared_publications == []
    assert bus.declared_tokens == [keys.alive(RUN, "monitor")]
    assert bus.declared_subscriptions == [keys.everything(RUN)]
    assert rec.n_rows == sc.n_ticks + 1
    assert summary.ticks_logged == sc.n_ticks + 1
    assert summary.first_tick == 0 and summary.last_tick == sc.n_ticks
    assert summary.refused == {} and summary.late == 0 and summary.link_drops == 0
    assert summary.ended
    assert_matches_recording(rrd, rec, range(sc.n_ticks + 1))


def test_the_dashboard_reports_the_flight_envelope_as_the_simulation_does(replayed):
    """The monitor checks the envelope (model/envelope.py) on the ticks it shows: its report
    (monitor.json) equals the simulation's of the same run, check by check, each check's first
    violation is a warning on the dashboard at its tick, and the run's line closes the log."""
    sc, out, summary, rrd, rec, bus = replayed
    want = envelope_report(sim_run(sc).envelope, sc.envelope, sc.dt)
    assert summary.envelope["run"] == want["run"] and summary.envelope["after"] == want["after"]
    fired = [name for name, c in want["run"].items() if c["count"]]
    assert fired  # the random initial errors ask for body rates beyond the bound at t = 0
    warned = {txt.split("(")[1].split()[0]: (k, lvl) for k, lvl, txt in rrd.texts
              if txt.startswith("envelope: UAV")}  # fmt: skip
    assert set(warned) == set(fired)
    for name in fired:
        assert warned[name][1] == "WARN"  # the text log level of log_event("warn")
        assert warned[name][0] == round(want["run"][name]["first_t"] / sc.dt)
    assert any(txt == envelope_summary_line(want) for _, _, txt in rrd.texts)


def test_a_wrong_value_is_caught(replayed):
    """The comparison above can fail: one wrong |e| at one tick is seen."""
    sc, out, summary, rrd, rec, bus = replayed
    e = rrd.series(dashboard.full_path("e"))
    e[17][2] += 1e-6  # UAV 3's
    with pytest.raises(AssertionError):
        assert_matches_recording(rrd, rec, range(sc.n_ticks + 1))
    e[17][2] -= 1e-6
    plot = rrd.series(dashboard.plot_path("thrust"))  # and one decimated value of a plot
    plot[20][1] += 1e-6
    with pytest.raises(AssertionError, match="plot thrust"):
        assert_matches_recording(rrd, rec, range(sc.n_ticks + 1))
    plot[20][1] -= 1e-6


def test_the_entities_and_the_blueprint_are_there(replayed):
    sc, out, summary, rrd, rec, bus = replayed
    n = sc.n_uavs
    ents = set(rrd.components)
    want = {"/platoon", "/platoon/ground", "/platoon/links", "/platoon/trails", "/platoon/events"}
    want |= {"/platoon/uav/1/body", "/platoon/uav/1/body/shape", "/platoon/followers"}
    want |= {"/platoon/vnfs", "/platoon/labels"}
    want |= {f"/platoon/full/{s}" for s in ("h", "e", "v_side", "link_age")}
    want |= {f"/platoon/plot/{s}" for s in dashboard.PLOT_NAMES}
    want |= {"/platoon/chase"}
    for j in range(1, n + 1):
        want |= {f"/platoon/uav/{j}/health/deadline_misses", f"/platoon/uav/{j}/health/restarts"}
        if j >= 2:
            want |= {f"/platoon/uav/{j}/health/link_drops"}
    want |= {"/platoon/worst/h", "/platoon/worst/e", "/platoon/worst/v_side"}
    want |= {"/platoon/world/rtf", "/platoon/monitor/lag", "/platoon/leader/u"}
    assert want <= ents, sorted(want - ents)
    assert rrd.n_blueprints == 1
    # the leader is highlighted: its own colour, larger
    leader = rrd.static["/platoon/uav/1/body/shape"]
    other = rrd.static["/platoon/followers"]
    assert leader["Mesh3D:albedo_factor"] != other["Mesh3D:albedo_factor"]
    span = lambda s: np.ptp(np.array(s["Mesh3D:vertex_positions"])[:, 1])  # noqa: E731
    assert span(leader) > 1.4 * span(other)
    # the monitor measured its own lag, tick by tick
    lag = rrd.series("platoon/monitor/lag")
    assert len(lag) == sc.n_ticks + 1 and all(0 <= v[0] < 5 for v in lag.values())
    assert summary.lag_s["max"] is not None and (out / "monitor.json").exists()
    assert summary.optimized  # compacted by rerun rrd optimize, still readable (above)


def test_the_3d_scene_follows_the_run(replayed):
    """At every pose tick: the leader's transform and the followers' instance poses are p_B and
    R_B, the chase frame is at the leader's p_B, the links join p_Nj, p_Nj+1 in the colour of
    |h_j,j+1|; at every other pose tick the VNF arrows start at p_N along the columns of R_N
    (float32 in the recording: 1e-4 relative)."""
    sc, out, summary, rrd, rec, bus = replayed
    n, every = sc.n_uavs, 10
    chase = rrd.temporal["/platoon/chase"]
    lead = rrd.temporal["/platoon/uav/1/body"]
    fol = rrd.temporal["/platoon/followers"]
    vnfs = rrd.temporal["/platoon/vnfs"]
    links = rrd.temporal["/platoon/links"]
    pose_ticks = sorted(fol["InstancePoses3D:translations"])
    assert pose_ticks == list(range(0, sc.n_ticks + 1, every))
    assert sorted(vnfs["Arrows3D:origins"]) == list(range(0, sc.n_ticks + 1, 2 * every))

    def close(a, b):
        np.testing.assert_allclose(np.asarray(a, dtype=float), b, rtol=1e-4, atol=1e-4)

    h = norms(rec.h)
    for k in pose_ticks:
        close(lead["Transform3D:translation"][k][0], rec.uav_p[k, 0])
        # Rerun stores a 3x3 matrix column-major
        close(np.reshape(lead["Transform3D:mat3x3"][k][0], (3, 3)).T, rec.uav_R[k, 0])
        close(fol["InstancePoses3D:translations"][k], rec.uav_p[k, 1:])
        mats = np.reshape(fol["InstancePoses3D:mat3x3"][k], (n - 1, 3, 3)).transpose(0, 2, 1)
        close(mats, rec.uav_R[k, 1:])
        close(chase["Transform3D:translation"][k][0], rec.uav_p[k, 0])
        if k % (2 * every) == 0:
            origins = np.reshape(vnfs["Arrows3D:origins"][k], (n, 3, 3))
            vectors = np.reshape(vnfs["Arrows3D:vectors"][k], (n, 3, 3))
            close(origins, np.repeat(rec.vnf_p[k][:, None, :], 3, axis=1))
            close(vectors.transpose(0, 2, 1), rec.vnf_R[k])  # arrow i is R_N e_i
        segs = np.array(links["LineStrips3D:strips"][k])
        close(segs[:, 0], rec.vnf_p[k, :-1])
        close(segs[:, 1], rec.vnf_p[k, 1:])
        want = [
            int.from_bytes(bytes([*c, 255]), "big")
            for c in dashboard.link_colors(h[k], 1.0).tolist()
        ]
        assert links["LineStrips3D:colors"][k] == want


def test_ned_down_is_down(replayed):
    """The space is FRD = north, east, down; the ground grid lies at p3 = 0 and the platoon
    flies at p3 = -altitude < 0, so the viewer shows altitude -p3 up."""
    sc, out, summary, rrd, rec, bus = replayed
    coords = rrd.static["/platoon"]["ViewCoordinates:xyz"][0]
    frd = rr.ViewCoordinates.FRD.as_arrow_array().to_pylist()[0]
    assert coords == frd == [5, 3, 2]  # ViewDir: x Forward (5), y Right (3), z Down (2)
    grid = np.array(
        [p for strip in rrd.static["/platoon/ground"]["LineStrips3D:strips"] for p in strip]
    )
    assert np.all(grid[:, 2] == 0.0)
    assert np.all(rec.uav_p[:, :, 2] < -50.0)


def test_link_colour_follows_h():
    c = dashboard.link_colors(np.array([0.0, 1.0, 2.0, 5.0, np.nan]), h_scale=1.0)
    assert tuple(c[0]) == (40, 180, 90) and tuple(c[1]) == (240, 200, 0)
    assert tuple(c[2]) == (220, 30, 30) and tuple(c[3]) == (220, 30, 30)
    assert tuple(c[4]) == (128, 128, 128)
    colors = {dashboard.uav_color(j, 25) for j in range(1, 26)}
    assert len(colors) == 25
    for col in colors:  # no UAV looks like the worst-case series
        assert np.abs(np.array(col) - dashboard.WORST_COLOR).sum() > 120


# ---------------------------------------------------------------------------------------------
# The real roles (agent, leader, world) in threads on the in-memory bus


def test_the_roles_in_threads_match_the_simulation(tmp_path):
    sc = scenario(n=3, duration=1.0)
    hub = InMemoryHub()
    mon = Runner(hub, monitor_config(sc, tmp_path))
    with Platoon(hub=hub, observed=None) as p:
        for j in range(1, sc.n_uavs + 1):
            p.start(f"agent/{j}", agent_main, AgentConfig(scenario=sc, run=RUN, j=j))
        p.start("leader", leader_main, LeaderConfig(scenario=sc, run=RUN))
        p.start("world", world_main, WorldConfig(scenario=sc, run=RUN, start_timeout_s=10))
        summary = mon.result(60)
    assert not p.errors, p.errors
    assert summary.ticks_logged == sc.n_ticks + 1 and summary.refused == {}
    assert_matches_recording(
        read_rrd(tmp_path / "monitor.rrd"), sim_run(sc).recording, range(sc.n_ticks + 1)
    )


# ---------------------------------------------------------------------------------------------
# Garbage, late starts, restarts, dead agents, events


def _payload_of(sc, key: str, **change) -> bytes:
    """Tick 0's message on key, with fields changed (no validation: it may be garbage)."""
    base = [m for k, m in next(iter(sim_messages(sc, RUN))).messages if k == key][0]
    d = msgpack.unpackb(wire.strip_checksum(base))
    return wire.add_checksum(msgpack.packb(d | change))


def _codec_reason(payload: bytes, cls) -> str:
    """What common.wire says of a payload it refuses."""
    with pytest.raises(wire.DecodeError) as info:
        wire.decode(payload, cls)
    return info.value.reason


def test_malformed_messages_are_counted_logged_and_the_monitor_goes_on(tmp_path):
    sc = scenario(n=3, duration=0.5)
    hub = InMemoryHub()
    mon = Runner(hub, monitor_config(sc, tmp_path))
    cmd9 = wire.UavCmdMsg(j=9, tick=0, f_t_dot=0.0, omega_B=np.zeros(3))
    not_msgpack = b"\xc1 not msgpack"
    a_cmd = _payload_of(sc, keys.uav_cmd(RUN, 1), tick=5)
    nan_vnf = _payload_of(sc, keys.vnf(RUN, 1), tick=5, s=float("nan"))
    too_large = b"x" * (wire.MAX_PAYLOAD + 1)
    # (key, payload, the reason the monitor must give)
    cases = [
        (keys.vnf(RUN, 2), not_msgpack, _codec_reason(not_msgpack, wire.VnfMsg)),
        (keys.uav_state(RUN, 1), a_cmd, "unexpected-type"),  # a command on a state key
        (keys.vnf(RUN, 1), nan_vnf, "non-finite"),
        (keys.uav_state(RUN, 3), _payload_of(sc, keys.uav_state(RUN, 1)), "wrong-sender"),
        (f"{keys.run_prefix(RUN)}/nonsense", b"\x80", "bad-key"),  # outside the scheme
        (keys.events(RUN), too_large, "too-large"),
        (keys.uav_cmd(RUN, 9), wire.encode(cmd9), "out-of-range"),  # no UAV 9 of 3
        (keys.vnf(RUN, 3), _payload_of(sc, keys.vnf(RUN, 3), tick=10**6), "beyond-end"),
    ]
    assert _codec_reason(a_cmd, wire.UavStateMsg) == "unexpected-type"
    assert _codec_reason(nan_vnf, wire.VnfMsg) == "non-finite"

    def garbage(tick):
        return [(k, p) for k, p, _ in cases] if tick % 10 == 5 else []

    publish(hub, sim_messages(sc, RUN), extra=garbage)
    summary = mon.result()
    n_bursts = len([k for k in range(sc.n_ticks + 1) if k % 10 == 5])
    reasons = Counter(reason for _, _, reason in cases)
    assert summary.refused == {reason: n * n_bursts for reason, n in reasons.items()}
    assert summary.ticks_logged == sc.n_ticks + 1  # it went on
    rrd = read_rrd(tmp_path / "monitor.rrd")
    assert_matches_recording(rrd, sim_run(sc).recording, range(sc.n_ticks + 1))
    refused = [t for t in rrd.texts if t[2].startswith("monitor refused")]
    assert len(refused) >= len(cases) and all(lvl == "WARN" for _, lvl, _ in refused)
    total = rrd.series("platoon/monitor/refused")
    assert max(v[0] for v in total.values()) == len(cases) * n_bursts


def test_a_late_monitor_picks_up_the_running_platoon(tmp_path):
    sc = scenario(n=3, duration=1.0)
    hub = InMemoryHub()
    ticks = list(sim_messages(sc, RUN))
    start = 40  # the first 40 ticks fly before the monitor exists, the 41st half
    publish(hub, ticks[:start])
    messages = ticks[start].messages
    half = len(messages) // 2
    publish(hub, [replace(ticks[start], messages=messages[:half])])
    mon = Runner(hub, monitor_config(sc, tmp_path))
    publish(hub, [replace(ticks[start], messages=messages[half:])])
    publish(hub, ticks[start + 1 :])
    summary = mon.result()
    assert summary.first_tick == start + 1  # the partial tick 40 is discarded, not a drop
    assert summary.link_drops == 0 and summary.discarded == 1
    rrd = read_rrd(tmp_path / "monitor.rrd")
    assert_matches_recording(rrd, sim_run(sc).recording, range(start + 1, sc.n_ticks + 1))
    assert not rrd.series(dashboard.full_path("e")).keys() & set(range(start + 1))


CUT = 50  # the first monitor's ticks in the restart tests


def restarted(sc, first_out: Path, copy: Path, second_out: Path, **first_kw):
    """A monitor on first_out fed ticks 0..CUT-1, stopped once ``copy`` (its recording copied
    as a kill -9 would leave it) holds |e| of every one of them (the dashboard's other entities
    may still be on their way); then a second on second_out fed the rest. Both summaries."""
    ticks = list(sim_messages(sc, RUN))
    hub = InMemoryHub()
    first = Runner(hub, monitor_config(sc, first_out, **first_kw))
    publish(hub, ticks[:CUT])
    e = dashboard.full_path("e")
    wait_until(
        lambda: holds_ticks(first_out / "monitor.rrd", copy, e, range(CUT)),
        30.0,
        f"the first monitor to write |e| of ticks 0..{CUT - 1}",
        step=0.1,
    )
    first.stop.set()
    s1 = first.result()
    second = Runner(hub, monitor_config(sc, second_out))
    publish(hub, ticks[CUT:])
    return s1, second.result()


def test_a_restarted_monitor_keeps_the_earlier_recording(tmp_path):
    sc = scenario(n=3, duration=1.0)
    (tmp_path / "probe").mkdir()
    s1, s2 = restarted(sc, tmp_path, tmp_path / "probe" / "monitor.rrd", tmp_path)
    assert s1.last_tick == CUT - 1 and not s1.ended
    assert s2.carried_over and s2.first_tick == CUT
    assert sorted(p.name for p in tmp_path.glob("*.rrd")) == ["monitor.rrd"]
    rrd = read_rrd(tmp_path / "monitor.rrd")
    assert_matches_recording(rrd, sim_run(sc).recording, range(sc.n_ticks + 1))


def test_a_dead_agent_does_not_stall_the_dashboard(tmp_path):
    """UAV 2 goes silent at tick 30: the ticks go on (NaN for UAV 2), the link 2 -> 3 counts a
    drop per tick and its message age grows, and no tick waits longer than the assembler's
    window once UAV 2 is known to be absent."""
    sc = scenario(n=3, duration=1.0)
    hub = InMemoryHub()
    mon = Runner(hub, monitor_config(sc, tmp_path, max_wait_ticks=10, absent_after_ticks=20))
    dead = {keys.vnf(RUN, 2), keys.uav_state(RUN, 2), keys.uav_cmd(RUN, 2)}
    publish(hub, sim_messages(sc, RUN), skip=lambda k, key: k >= 30 and key in dead)
    summary = mon.result()
    assert summary.ticks_logged == sc.n_ticks + 1
    assert summary.link_drops == sc.n_ticks + 1 - 30
    rrd = read_rrd(tmp_path / "monitor.rrd")
    e2 = rrd.uav("e", 2)
    assert np.isfinite(e2[29][0]) and np.isnan(e2[30][0]) and np.isnan(e2[sc.n_ticks][0])
    age = rrd.uav("link_age", 3)
    assert age[29][0] == 0 and age[35][0] == 6
    drops = rrd.series(dashboard.health_path(3, "link_drops"))
    assert max(v[0] for v in drops.values()) == sc.n_ticks + 1 - 30
    e3 = rrd.uav("e", 3)
    assert np.isfinite(e3[sc.n_ticks][0])


def test_events_are_counted_per_agent_and_logged_at_their_time(tmp_path):
    sc = scenario(n=3, duration=0.5)
    hub = InMemoryHub()
    mon = Runner(hub, monitor_config(sc, tmp_path))

    def ev(tick, source, kind, detail):
        msg = wire.EventMsg(tick=tick, t=tick * sc.dt, source=source, kind=kind, detail=detail)
        return keys.events(RUN), wire.encode(msg)

    def miss(tick):
        return ev(tick, "world", "deadline-miss", f"uav 3: no command for tick {tick}")

    restart = ev(20, "supervisor", "restart", "agent/2 exited -9; restart 1 of at most 3")
    extras = {10: [miss(10)], 20: [miss(20), restart]}
    publish(hub, sim_messages(sc, RUN), extra=lambda tick: extras.get(tick, []))
    summary = mon.result()
    assert summary.deadline_misses == 2 and summary.restarts == 1
    rrd = read_rrd(tmp_path / "monitor.rrd")
    misses = rrd.series(dashboard.health_path(3, "deadline_misses"))
    assert misses[10][0] == 1 and misses[20][0] == 2
    assert rrd.series(dashboard.health_path(2, "restarts"))[20][0] == 1
    texts = {(k, lvl, txt.split(":")[0]) for k, lvl, txt in rrd.texts}
    assert (10, "WARN", "world deadline-miss") in texts
    assert (20, "WARN", "supervisor restart") in texts
    assert any(txt.startswith("world end") for _, _, txt in rrd.texts)


def test_agent_of():
    e = lambda s, d: wire.EventMsg(tick=0, t=0.0, source=s, kind="k", detail=d)  # noqa: E731
    assert agent_of(e("agent/7", "")) == 7
    assert agent_of(e("world", "uav 12: no command")) == 12
    assert agent_of(e("supervisor", "agent/3 exited 1")) == 3
    assert agent_of(e("world", "all fine")) is None


def test_the_assembler_waits_in_order_and_gives_up_on_the_absent():
    a = TickAssembler(2, 0.01, max_wait_ticks=5, absent_after_ticks=8)
    z, eye = np.zeros(3), np.eye(3)

    def full(k, uavs=(1, 2)):
        for j in uavs:
            a.add_vnf(j, k, k * 0.01, z, eye, 0.0)
            a.add_state(j, k, k * 0.01, z, eye, z, z, 1.0, 0.0)
            a.add_cmd(j, k, z, 0.0)

    full(1)
    full(0, uavs=(1,))  # tick 0 incomplete, tick 1 complete: 0 is discarded (not started)
    assert [f.tick for f in a.ready()] == [1] and a.discarded == 1
    full(3)
    assert a.ready() == []  # tick 2 is missing entirely: wait
    full(2)
    assert [f.tick for f in a.ready()] == [2, 3]
    for k in range(4, 20):  # UAV 1 silent from tick 4: the link 1 -> 2 loses its VnfMsg
        full(k, uavs=(2,))
    got = [f.tick for f in a.ready()]
    assert got[0] == 4 and got[-1] == 19  # handed on without waiting once UAV 1 is absent
    assert a.drops[0] == 16
    assert not a.add_vnf(1, 3, 0.03, z, eye, 0.0) and a.late == 1
    full(10**9, uavs=(2,))  # a tick far ahead (no scenario end known): no tick-by-tick walk
    assert a.ready() == []  # the last 5 ticks may come
    assert a.next_tick == 10**9 - 4 and [f.tick for f in a.flush_all()] == [10**9]


def test_vnfs_that_run_ahead_of_the_world_do_not_hand_its_ticks_on():
    """VnfMsgs come up to 64 ticks before the world's states (agent/main.py, "Run-ahead"): the
    world's newest state is the assembler's clock, so a tick waits for its states and commands
    however far the VNFs are ahead, and its first arrival is the world's (its first state)."""
    a = TickAssembler(2, 0.01, max_wait_ticks=5, absent_after_ticks=8)
    z, eye = np.zeros(3), np.eye(3)
    for k in range(60):  # the VNF side, 60 ticks ahead, at time 0
        for j in (1, 2):
            a.add_vnf(j, k, k * 0.01, z, eye, 0.0)
    assert a.ready() == [] and a.late == 0
    for k in range(20):  # then the world, tick by tick, at time 1 + k
        for j in (1, 2):
            a.add_state(j, k, k * 0.01, z, eye, z, z, 1.0, 1.0 + k)
        got = a.ready()
        assert got == []  # its commands are not in yet (and far from 5 ticks behind)
        for j in (1, 2):
            a.add_cmd(j, k, z, 1.0 + k)
        got = a.ready()
        assert [f.tick for f in got] == [k]
        assert got[0].have.all() and got[0].first_arrival == 1.0 + k
    assert a.late == 0 and a.discarded == 0 and a.drops.tolist() == [0]


# ---------------------------------------------------------------------------------------------
# Servers on 127.0.0.1 only


def listening_sockets(pids: set[int]) -> list[tuple[str, int]]:
    """(address, port) of every TCP socket in LISTEN state owned by one of pids (/proc)."""
    inodes: set[str] = set()
    for pid in pids:
        fd_dir = Path(f"/proc/{pid}/fd")
        for fd in fd_dir.iterdir():
            try:
                target = os.readlink(fd)
            except OSError:
                continue
            if target.startswith("socket:["):
                inodes.add(target[8:-1])
    out = []
    for table, v6 in (("/proc/net/tcp", False), ("/proc/net/tcp6", True)):
        if not Path(table).exists():
            continue
        for line in Path(table).read_text().splitlines()[1:]:
            f = line.split()
            if f[3] != "0A" or f[9] not in inodes:  # 0A = LISTEN
                continue
            addr_hex, port_hex = f[1].split(":")
            if v6:
                addr = "::" if set(addr_hex) == {"0"} else addr_hex
            else:
                addr = ".".join(str(int(addr_hex[i : i + 2], 16)) for i in (6, 4, 2, 0))
            out.append((addr, int(port_hex, 16)))
    return out


def children_of(pid: int) -> set[int]:
    out = set()
    for p in Path("/proc").iterdir():
        if p.name.isdigit():
            try:
                ppid = int((p / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            if ppid == pid:
                out.add(int(p.name))
    return out


def test_the_web_viewer_listens_on_loopback_only(tmp_path):
    with WebViewer(log_path=tmp_path / "web.log") as web:
        socks = listening_sockets({web.pid})
        assert {port for _, port in socks} >= {web.grpc_port, web.web_port}
        assert all(addr == "127.0.0.1" for addr, _ in socks), socks
        assert web.url.startswith(
            f"http://127.0.0.1:{web.web_port}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1"
        )
    assert web.proc.poll() is not None


# ---------------------------------------------------------------------------------------------
# The real thing: a router, `python -m platoon.monitor --web`, and `platoon run` over real Zenoh


class Proc:
    """A subprocess in its own process group; a thread collects its merged output lines."""

    def __init__(self, *argv: str, cwd: Path = ROOT, drop_env: tuple[str, ...] = ()) -> None:
        env = {k: v for k, v in os.environ.items() if k not in drop_env}
        env["PYTHONUNBUFFERED"] = "1"
        self.popen = subprocess.Popen(
            argv,
            cwd=cwd,
            env=env,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            start_new_session=True,
        )
        self.lines: list[str] = []
        self._t = threading.Thread(target=self._read, daemon=True)
        self._t.start()

    def _read(self) -> None:
        for line in self.popen.stdout:
            self.lines.append(line.rstrip("\n"))

    def wait_for(self, prefix: str, timeout: float) -> str:
        """The first line that starts with ``prefix``; fails once the process exits without."""

        def line() -> str | None:
            return next((ln for ln in list(self.lines) if ln.startswith(prefix)), None)

        tail = f"from {self.popen.args}:\n"
        try:
            wait_until(lambda: line() or self.popen.poll() is not None, timeout, repr(prefix))
        except AssertionError as exc:
            raise AssertionError(f"{exc} {tail}" + "\n".join(self.lines[-40:])) from None
        found = line()
        assert found is not None, f"no {prefix!r} line {tail}" + "\n".join(self.lines[-40:])
        return found

    def stop(self, timeout: float = 10.0) -> int | None:
        if self.popen.poll() is None:
            try:
                os.killpg(self.popen.pid, signal.SIGINT)
                self.popen.wait(timeout)
            except (ProcessLookupError, subprocess.TimeoutExpired):
                with suppress(ProcessLookupError):
                    os.killpg(self.popen.pid, signal.SIGKILL)
                self.popen.wait(5)
        self._t.join(5)
        self.popen.stdout.close()
        return self.popen.returncode


def distributed_run(
    tmp_path: Path, *, web: bool, n: int = 3, duration: float = 1.0, viewer: bool = False
):
    """A router, the monitor (with --web or not) and ``platoon run`` joining that router; returns
    (run folder, the monitor's folder, monitor Proc still running if web, web url or None). The
    monitor writes beside the run folder: ``platoon run`` refuses a non-empty --out."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    run = f"mon-{os.getpid()}-{int(time.time() * 1e3) % 100000}"
    out, mon_out = tmp_path / "run", tmp_path / "monitor"
    sets = [f"n_uavs={n}", f"duration={duration}", SEGMENT]
    set_args = [a for s in sets for a in ("--set", s)]
    procs: list[Proc] = []
    argv = f"-m platoon.common.router --listen {endpoint} --log-level WARNING".split()
    router = Proc(sys.executable, *argv)
    procs.append(router)
    try:
        router.wait_for("READY", 20)
        argv = f"-m platoon.monitor --run {run} --connect {endpoint} --scenario paper".split()
        argv += ["--out", str(mon_out), *set_args] + ["--web"] * web + ["--viewer"] * viewer
        mon = Proc(sys.executable, *argv, drop_env=("DISPLAY", "WAYLAND_DISPLAY"))
        procs.append(mon)
        url = mon.wait_for("WEB ", 60).split(" ", 1)[1] if web else None
        mon.wait_for("READY", 60)
        # this test runs its own monitor on the run folder: not a second one (--no-monitor)
        argv = f"-m platoon.tools run paper --connect {endpoint} --run-id {run} -q".split()
        argv += ["--no-plots", "--no-monitor", "--out", str(out), *set_args]
        sup = Proc(sys.executable, *argv)
        procs.append(sup)
        assert sup.popen.wait(240) == 0, "\n".join(sup.lines[-40:])
        if web:
            mon.wait_for("serving ", 60)
        else:
            assert mon.popen.wait(60) == 0, "\n".join(mon.lines[-40:])
        return out, mon_out, mon, url, procs
    except BaseException:
        for p in reversed(procs):
            p.stop()
        raise


@pytest.mark.integration
def test_a_real_distributed_run_is_recorded_tick_by_tick(tmp_path):
    pq = pytest.importorskip("pyarrow.parquet")
    out, mon_out, mon, _, procs = distributed_run(tmp_path, web=False, viewer=True)
    for p in reversed(procs):
        p.stop()
    text = "\n".join(mon.lines)
    assert "--viewer: no display here" in text  # no display: it saves only, and says so
    rrd_path = mon_out / "monitor.rrd"
    assert f"recording: {rrd_path}  (open it with: rerun {rrd_path})" in text
    assert rrd_path.exists() and (out / "timeseries.parquet").exists()
    ts = pq.read_table(out / "timeseries.parquet").to_pydict()
    rrd = read_rrd(rrd_path)
    n_rows = len(ts["tick"])
    assert n_rows > 0
    series = {name: rrd.series(dashboard.full_path(name)) for name in ("e", "v_side", "h")}
    for r in range(n_rows):
        k, j = ts["tick"][r], ts["uav"][r]
        assert abs(series["e"][k][j - 1] - ts["e_norm"][r]) <= TOL
        assert abs(series["v_side"][k][j - 1] - ts["v_side"][r]) <= TOL
        if j >= 2:
            assert abs(series["h"][k][j - 2] - ts["h_norm"][r]) <= TOL
    ticks = sorted(set(ts["tick"]))
    assert ticks == list(range(ticks[-1] + 1))
    assert "monitor.json" in os.listdir(mon_out)


# ---------------------------------------------------------------------------------------------
# platoon sim's recording (tools/rrd_export.py): the same entities, comparable in one viewer


def test_the_sim_recording_has_the_monitors_entities_and_values(tmp_path, replayed):
    sc, _, _, run_rrd, _, _ = replayed
    result = sim_run(sc)
    path = write_rrd(tmp_path / "sim.rrd", result.recording, result.stats)
    rrd = read_rrd(path)
    assert_matches_recording(rrd, result.recording, range(sc.n_ticks + 1))
    transport = ("/health/", "/platoon/monitor", "/platoon/world", "/platoon/leader", "link_age")
    shared = {e for e in run_rrd.components if not any(w in e for w in transport)}
    assert shared <= set(rrd.components), sorted(shared - set(rrd.components))
    assert rrd.n_blueprints == 1


def test_the_sim_recording_keeps_full_rate_worst_cases(tmp_path):
    sc = scenario(3, 0.5, "output.record_every=4")
    result = sim_run(sc)
    rrd = read_rrd(write_rrd(tmp_path / "sim.rrd", result.recording, result.stats))
    assert sorted(rrd.series(dashboard.full_path("e"))) == list(range(0, sc.n_ticks + 1, 4))
    worst = rrd.series(dashboard.worst_path("e"))
    assert sorted(worst) == list(range(sc.n_ticks + 1))
    np.testing.assert_allclose([worst[k][0] for k in sorted(worst)], result.stats.e_max, atol=TOL)


def test_a_monitor_restarted_after_a_kill_keeps_what_the_dead_one_wrote(tmp_path):
    """A killed monitor leaves a monitor.rrd without its footer; the next one carries over what
    can be read of it (and the ticks after) into one complete file."""
    sc = scenario(n=3, duration=1.0)
    run = tmp_path / "run"
    run.mkdir()
    # the run folder gets the first one's recording as a kill -9 would leave it
    _, s2 = restarted(sc, tmp_path / "first", run / "monitor.rrd", run, optimize=False)
    assert s2.carried_over
    rrd = read_rrd(run / "monitor.rrd")
    e = rrd.series(dashboard.full_path("e"))
    assert set(range(sc.n_ticks + 1)) <= set(e)  # what the dead one wrote, and the rest
    rec = sim_run(sc).recording
    early = list(range(CUT))
    np.testing.assert_allclose([e[k][1] for k in early], norms(rec.e[early, 1]), atol=TOL)
    assert_matches_recording(rrd, rec, range(CUT, sc.n_ticks + 1))


_PESTERED = """
import queue, signal, sys, threading, time
from platoon.monitor.main import _Receiver

class Never:  # a subscription that never delivers
    closed = False
    def recv(self, timeout=None):
        time.sleep(timeout)  # a subscription's recv waits out its timeout when nothing comes
    def drain(self):
        return []

stop = threading.Event()
signal.signal(signal.SIGUSR1, lambda *a: None)
signal.signal(signal.SIGTERM, lambda *a: stop.set())
receiver = _Receiver(Never())
print("READY", flush=True)
while not stop.is_set():  # the monitor's main loop waits like this
    try:
        receiver.batches.get(timeout=0.02)
    except queue.Empty:
        pass
receiver.close()
print("STOPPED", flush=True)
"""


@pytest.mark.integration
def test_the_monitors_wait_survives_signals():
    """The main loop's wait for batches, pestered with signals at random 1-9 ms intervals for
    3 s, still stops on SIGTERM (a SimpleQueue.get(timeout) interrupted by a signal can wait
    forever, which this pestering brings about within seconds)."""
    env = os.environ | {"PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(
        [sys.executable, "-c", _PESTERED], cwd=ROOT, env=env, stdout=subprocess.PIPE, text=True
    )
    try:
        assert proc.stdout.readline().strip() == "READY"
        rng = np.random.default_rng(7)
        end = time.monotonic() + 3.0
        sent = 0
        while time.monotonic() < end:
            proc.send_signal(signal.SIGUSR1)
            sent += 1
            time.sleep(rng.integers(1, 10) * 1e-3)  # the scenario: signals 1-9 ms apart
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=2.0)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate()
        pytest.fail(f"the wait hung: no stop within 2 s of SIGTERM after {sent} signals")
    assert out.strip() == "STOPPED" and proc.returncode == 0, (out, proc.returncode)


PAPER_RRD_MAX_BYTES = 15e6  # the bound for the paper run's monitor.rrd (80 s, 25 UAVs)


@pytest.mark.slow
def test_the_paper_runs_recording_fits_in_15_mb_with_every_tick_of_h_e_v_side(tmp_path):
    """The paper scenario (25 UAVs) through the monitor for 2 s and 4 s: the recording grows
    linearly with the run (the bytes of 2 s more), so the 80 s run's monitor.rrd is the 4 s one
    plus 76 s at that rate, and must stay within 15 MB; and the 4 s recording holds |h|, |e| and
    v_B(2) of every UAV at every tick (and every plot's peaks)."""
    sizes = {}
    for seconds in (2.0, 4.0):
        sc = load_scenario("paper", [f"duration={seconds}", "wind.turbulence_sigma=0.5"])
        out = tmp_path / f"run-{seconds:g}"
        hub = InMemoryHub()
        mon = Runner(hub, monitor_config(sc, out))
        publish(hub, sim_messages(sc, RUN), pace_s=0.0005)
        summary = mon.result(180)
        assert summary.optimized and summary.ticks_logged == sc.n_ticks + 1
        sizes[seconds] = (out / "monitor.rrd").stat().st_size
    per_s = (sizes[4.0] - sizes[2.0]) / 2.0
    paper = sizes[4.0] + per_s * (80.0 - 4.0)
    print(f"\nFIGURES monitor.rrd {sizes}: {per_s / 1e3:.0f} kB/s, 80 s: {paper / 1e6:.1f} MB")
    assert per_s > 0 and paper <= PAPER_RRD_MAX_BYTES, (sizes, paper)
    rrd = read_rrd(out / "monitor.rrd")
    assert_matches_recording(rrd, sim_run(sc).recording, range(sc.n_ticks + 1))
