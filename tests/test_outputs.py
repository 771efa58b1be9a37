"""Run outputs: the recording builders, the metrics windows and divergence flag, the Parquet
time-series round trip and the plots, on synthetic data with values known by hand."""

from __future__ import annotations

import json
import math

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from platoon.tools.metrics import DIVERGENCE_LIMIT_M, compute_metrics, write_metrics
from platoon.tools.plots import plot_run
from platoon.tools.recording import Recording, RecordingBuilder, TickStats, TickStatsBuilder
from platoon.tools.timeseries import SCHEMA_VERSION, column_names, read_timeseries, write_timeseries


def make_stats(t: np.ndarray, **over) -> TickStats:
    """TickStats on times t with h = exp(-0.5 t), e = exp(-t) and benign airframe values."""
    t = np.asarray(t, dtype=float)
    n = t.shape[0]
    fields = dict(
        t=t,
        h_max=np.exp(-0.5 * t),
        h_ms=np.exp(-t),
        e_max=np.exp(-t),
        e_ms=np.exp(-2 * t),
        v_side_max=np.full(n, 0.5),
        thrust_min=np.full(n, 2.0),
        thrust_max=np.full(n, 9.0),
        alpha_max=np.full(n, 0.1),
        body_rate_max=np.full(n, 0.3),
        finite=np.ones(n, dtype=bool),
    )
    fields.update(over)
    return TickStats(**fields)


def make_recording(n_rows: int, n_uavs: int, seed: int = 0) -> Recording:
    """A Recording of random values, every field distinct, with awkward floats mixed in."""
    rng = np.random.default_rng(seed)
    specs = Recording.field_specs(n_uavs)
    fields = {}
    for name, (trailing, dtype) in specs.items():
        if dtype.kind == "i":
            fields[name] = np.arange(n_rows, dtype=np.int64) * 3 + 7
        else:
            fields[name] = rng.standard_normal((n_rows, *trailing)) * 10.0 ** rng.integers(-12, 6)
    fields["t"] = fields["tick"] * 0.01
    t = np.linspace(0.0, 10.0, n_rows)
    fields["h"] = np.exp(-0.5 * t)[:, None, None] * rng.standard_normal((n_rows, n_uavs - 1, 3))
    # Values a lossy or re-computing path would not reproduce bit for bit.
    awkward = np.array([np.nan, np.inf, -np.inf, -0.0, 5e-324, np.nextafter(1.0, 2.0)])
    flat = fields["e"].reshape(-1)
    flat[: min(flat.size, awkward.size)] = awkward[: flat.size]
    return Recording(**fields)


def assert_bit_identical(a: Recording, b: Recording) -> None:
    for name in Recording.__slots__:
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype, name
        assert x.shape == y.shape, name
        assert x.tobytes() == y.tobytes(), name


# ---- recording builders ----------------------------------------------------------------------


def test_tick_stats_builder_fills_rows_and_truncates_a_short_run():
    b = TickStatsBuilder(10)
    for i in range(4):  # the run stops after 4 of 10 ticks
        b.set(i, t=0.1 * i, h_max=1.0, h_ms=1.0, e_max=2.0, e_ms=4.0, v_side_max=0.0)
        b.set(i, thrust_min=1.0, thrust_max=3.0, alpha_max=0.2, body_rate_max=0.5, finite=True)
    s = b.build()
    assert s.n_ticks == 4
    np.testing.assert_array_equal(s.t, 0.1 * np.arange(4))
    assert s.finite.dtype == bool and s.finite.all()
    with pytest.raises(ValueError):
        s.t[0] = 5.0  # handed over read-only
    with pytest.raises(RuntimeError):
        b.set(5, t=0.5)


def test_builders_reject_missing_rows_wrong_shapes_and_unknown_fields():
    b = TickStatsBuilder(3)
    b.set(1, t=0.0)
    with pytest.raises(ValueError, match="h_max"):
        b.build()
    rb = RecordingBuilder(2, n_uavs=3)
    with pytest.raises(ValueError, match="vnf_p"):
        rb.set(0, vnf_p=np.zeros(3))  # one UAV's row for three UAVs
    with pytest.raises(KeyError):
        rb.set(0, vnf_q=np.zeros((3, 3)))
    with pytest.raises(IndexError):
        rb.set(2, t=0.0)


def test_recording_builder_round_trips_a_recording():
    rec = make_recording(5, 3)
    b = RecordingBuilder(8, n_uavs=3)
    for i in range(rec.n_rows):
        b.set(i, **{name: getattr(rec, name)[i] for name in Recording.__slots__})
    assert_bit_identical(b.build(), rec)


def test_recording_rejects_inconsistent_shapes():
    rec = make_recording(4, 3)
    fields = {name: getattr(rec, name) for name in Recording.__slots__}
    with pytest.raises(ValueError, match="h"):
        Recording(**(fields | {"h": np.zeros((4, 3, 3))}))  # N links instead of N-1
    with pytest.raises(TypeError, match="tick"):
        Recording(**(fields | {"tick": fields["tick"].astype(float)}))


# ---- metrics ---------------------------------------------------------------------------------


def test_windows_pick_exactly_their_ticks():
    # dt = 0.5 s over 20 s: ticks k = 0..40 at t = k / 2. With h_ms = k the rms of a window is
    # sqrt(mean of its k): transient k = 0..10 -> 5; manoeuvres k = 20..40 -> 30;
    # final k = 30..40 -> 35.
    k = np.arange(41, dtype=float)
    t = k / 2
    stats = make_stats(t, h_ms=k, e_max=t, e_ms=2 * k)
    m = compute_metrics(stats, duration=20.0, wall_s=4.0)
    tr, ma, fi = m["transient"], m["manoeuvres"], m["final"]
    assert tr["h_rms"] == pytest.approx(math.sqrt(5.0), rel=1e-15)
    assert ma["h_rms"] == pytest.approx(math.sqrt(30.0), rel=1e-15)
    assert fi["h_rms"] == pytest.approx(math.sqrt(35.0), rel=1e-15)
    assert fi["e_rms"] == pytest.approx(math.sqrt(70.0), rel=1e-15)
    # Upper bound of transient is included (e = t), lower bounds of the others too (h decays).
    assert tr["e_max"] == 5.0
    assert tr["h_max"] == 1.0
    assert ma["h_max"] == math.exp(-5.0)
    assert fi["h_max"] == math.exp(-7.5)
    assert fi["e_max"] == 20.0
    assert fi["v_side_max"] == 0.5
    assert m["sim_s"] == 20.0
    assert m["real_time_factor"] == 5.0
    assert m["wall_s"] == 4.0
    assert m["thrust_min"] == 2.0 and m["thrust_max"] == 9.0
    assert m["alpha_max_deg"] == pytest.approx(math.degrees(0.1), rel=1e-15)
    assert m["body_rate_max"] == 0.3
    assert m["diverged"] is False and m["diverged_at_s"] is None


def test_windows_tolerate_round_off_in_accumulated_time():
    # t accumulated by repeated addition lands a round-off away from 5, 10 and 75.
    t = np.concatenate([[0.0], np.cumsum(np.full(8000, 0.01))])
    assert t[500] != 5.0  # the case this test is about
    k = np.arange(t.size, dtype=float)
    m = compute_metrics(make_stats(t, h_ms=k), duration=80.0, wall_s=1.0)
    assert m["transient"]["h_rms"] == pytest.approx(math.sqrt(250.0), rel=1e-12)  # k = 0..500
    assert m["manoeuvres"]["h_rms"] == pytest.approx(math.sqrt(4500.0), rel=1e-12)  # 1000..8000
    assert m["final"]["h_rms"] == pytest.approx(math.sqrt(7750.0), rel=1e-12)  # 7500..8000


def test_short_run_has_null_windows_and_clean_json(tmp_path):
    t = np.arange(301) * 0.01  # 3 s
    m = compute_metrics(make_stats(t), duration=3.0, wall_s=0.5)
    assert all(v is None for v in m["manoeuvres"].values())
    assert m["final"]["h_max"] == 1.0  # -2 .. 3 s covers the whole run
    path = tmp_path / "metrics.json"
    write_metrics(path, m)
    back = json.loads(path.read_text())
    assert back["manoeuvres"]["h_rms"] is None
    assert back == m


def test_a_nan_tick_is_divergence_and_json_has_no_nan(tmp_path):
    t = np.arange(2001) * 0.01
    stats = make_stats(t)
    h_max, finite = stats.h_max.copy(), stats.finite.copy()
    h_max[1500:] = np.nan
    finite[1500:] = False
    m = compute_metrics(make_stats(t, h_max=h_max, finite=finite), duration=20.0, wall_s=1.0)
    assert m["diverged"] is True
    assert m["diverged_at_s"] == 15.0
    assert m["final"]["h_max"] is None  # NaN inside the window
    path = tmp_path / "metrics.json"
    write_metrics(path, m)
    text = path.read_text()
    assert "NaN" not in text and "Infinity" not in text
    json.loads(text, parse_constant=lambda c: pytest.fail(f"non-JSON constant {c}"))


def test_non_finite_state_alone_is_divergence():
    t = np.arange(101) * 0.1
    finite = np.ones(t.size, dtype=bool)
    finite[37] = False
    m = compute_metrics(make_stats(t, finite=finite), duration=10.0, wall_s=1.0)
    assert m["diverged"] is True and m["diverged_at_s"] == pytest.approx(3.7)


@pytest.mark.parametrize("field", ["h_max", "e_max"])
def test_a_nan_error_is_divergence_even_if_states_look_finite(field):
    t = np.arange(101) * 0.1
    err = np.zeros(t.size)
    err[80] = np.nan
    m = compute_metrics(make_stats(t, **{field: err}), duration=10.0, wall_s=1.0)
    assert m["diverged"] is True and m["diverged_at_s"] == pytest.approx(8.0)


@pytest.mark.parametrize("field", ["h_max", "e_max"])
def test_a_200_m_error_is_divergence_and_100_m_is_not(field):
    t = np.arange(101) * 0.1
    at_limit = np.full(t.size, DIVERGENCE_LIMIT_M)
    m = compute_metrics(make_stats(t, **{field: at_limit}), duration=10.0, wall_s=1.0)
    assert m["diverged"] is False
    big = np.zeros(t.size)
    big[60] = 200.0
    m = compute_metrics(make_stats(t, **{field: big}), duration=10.0, wall_s=1.0)
    assert m["diverged"] is True and m["diverged_at_s"] == pytest.approx(6.0)


def test_write_metrics_refuses_nan(tmp_path):
    with pytest.raises(ValueError):
        write_metrics(tmp_path / "m.json", {"h_max": float("nan")})


# ---- time series -----------------------------------------------------------------------------


@pytest.mark.parametrize("n_uavs", [1, 2, 5])
def test_timeseries_round_trip_is_bit_identical(tmp_path, n_uavs):
    rec = make_recording(13, n_uavs, seed=n_uavs)
    path = tmp_path / "ts.parquet"
    write_timeseries(path, rec)
    assert_bit_identical(read_timeseries(path), rec)


def test_timeseries_layout(tmp_path):
    n_rows, n = 6, 4
    rec = make_recording(n_rows, n)
    path = tmp_path / "ts.parquet"
    write_timeseries(path, rec)
    table = pq.read_table(path)
    assert table.num_rows == n_rows * n
    names = table.column_names
    assert names == column_names(n)
    assert names[:6] == ["tick", "t", "uav", "vnf_p_0", "vnf_p_1", "vnf_p_2"]
    assert names[6:15] == [f"vnf_R_{i}{j}" for i in range(3) for j in range(3)]
    assert names[-12:] == [
        "h_0", "h_1", "h_2", "h_norm", "e_0", "e_1", "e_2", "e_norm",
        "v_side", "alpha", "beta", "airspeed",
    ]  # fmt: skip
    meta = table.schema.metadata
    assert meta[b"platoon.schema_version"] == str(SCHEMA_VERSION).encode()
    assert meta[b"platoon.n_uavs"] == b"4"
    for field in table.schema:
        if field.name not in ("tick", "uav"):
            assert str(field.type) == "double", field.name

    col = {c: table.column(c).to_numpy() for c in ("uav", "tick", "h_0", "h_2", "h_norm")}
    np.testing.assert_array_equal(col["uav"], np.tile(np.arange(1, n + 1), n_rows))
    np.testing.assert_array_equal(col["tick"], np.repeat(rec.tick, n))
    h0 = col["h_0"].reshape(n_rows, n)
    assert np.isnan(h0[:, 0]).all()  # UAV 1 ends no link
    np.testing.assert_array_equal(h0[:, 1:], rec.h[:, :, 0])  # UAV j ends link (j-1) -> j
    np.testing.assert_array_equal(col["h_2"].reshape(n_rows, n)[:, 3], rec.h[:, 2, 2])
    h_norm = col["h_norm"].reshape(n_rows, n)
    np.testing.assert_allclose(h_norm[:, 1:], np.linalg.norm(rec.h, axis=-1), rtol=1e-15)
    r_12 = table.column("uav_R_12").to_numpy().reshape(n_rows, n)
    np.testing.assert_array_equal(r_12, rec.uav_R[:, :, 1, 2])


def test_timeseries_rejects_foreign_files(tmp_path):
    path = tmp_path / "other.parquet"
    pq.write_table(pa.table({"x": [1.0]}), path)
    with pytest.raises(ValueError, match="schema version"):
        read_timeseries(path)


# ---- plots -----------------------------------------------------------------------------------


@pytest.mark.parametrize("n_uavs", [1, 4])
def test_plots_are_written(tmp_path, n_uavs):
    rec = make_recording(200, n_uavs)  # noise: every line and marker exercised
    stats = make_stats(np.linspace(rec.t[0], rec.t[-1], 800))
    paths = plot_run(rec, stats, tmp_path / "plots")
    names = [p.name for p in paths]
    assert names == ["h.png", "e.png", "v_side.png", "trajectory.png", "states.png"]
    for p in paths:
        data = p.read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n", p.name
        assert len(data) > 5000, p.name


@pytest.mark.parametrize(
    ("sets", "segment_s"),
    [(["duration=2"], 0.5), (["duration=1", "vnf_gains.k_h=300"], 0.02)],
    ids=["done", "diverged"],
)
def test_a_run_in_segments_writes_the_folder_of_the_run_in_memory(sets, segment_s, tmp_path):
    """tools/segmented.py: the run through SimSegments (segments of segment_s) gives the time
    series of the in-memory run bit for bit (one row group per segment), and its streamed
    metrics and judgement equal tools/metrics.compute_metrics and judge of the whole run (the
    diverging one judged in a later segment than the first: its tick counted from tick 0)."""
    from platoon.model.scenario import load_scenario  # noqa: PLC0415
    from platoon.model.tick import initial_state, make_context  # noqa: PLC0415
    from platoon.tools.metrics import judge  # noqa: PLC0415
    from platoon.tools.segmented import (  # noqa: PLC0415
        SimSegments,
        open_segmented_folder,
        write_segmented_folder,
    )
    from platoon.tools.simulation import run  # noqa: PLC0415

    sc = load_scenario("paper", ["n_uavs=3", *sets])
    whole = run(sc)
    segments = SimSegments(tmp_path, sc, record=True, segment_s=segment_s)
    open_segmented_folder(tmp_path, sc, initial_state(sc, make_context(sc)), None)
    assert json.loads((tmp_path / "status.json").read_text())["outcome"] == "recording"
    part = run(sc, sinks=segments.sinks, chunk_ticks=segments.size)
    assert segments.written == math.ceil(whole.stats.n_ticks / segments.size) > 1
    metrics = write_segmented_folder(tmp_path, sc, part, segments)
    got = read_timeseries(tmp_path / "timeseries.parquet")
    for f in Recording.__slots__:
        assert np.array_equal(getattr(got, f), getattr(whole.recording, f), equal_nan=True), f
    assert pq.ParquetFile(tmp_path / "timeseries.parquet").num_row_groups == segments.written
    want = compute_metrics(whole.stats, duration=sc.duration, wall_s=part.wall_s)
    want["outcome"] = judge(whole.stats, whole.recording, n_ticks=sc.n_ticks)

    def same(a, b) -> bool:  # floats to 1e-12 (sums in another order), the rest exactly
        if isinstance(b, dict):
            return a.keys() == b.keys() and all(same(a[k], b[k]) for k in b)
        if isinstance(b, float) and isinstance(a, float):
            return a == pytest.approx(b, rel=1e-12)
        return a == b

    for key, value in want.items():
        assert same(metrics[key], value), (key, metrics[key], value)
    assert not (tmp_path / "segments").exists()
    assert json.loads((tmp_path / "status.json").read_text())["complete"] is True
