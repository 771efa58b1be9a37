"""``platoon sweep`` (tools/sweep.py): the table has a row per combination x seed with
its parameters, the heatmaps are written, the same seed gives the same row, a failed run is a
row, and a bad grid is refused with a message naming it."""

from __future__ import annotations

import itertools
import json
import math

import matplotlib.image
import pyarrow.parquet as pq
import pytest
from platoon.model.faults import Faults, LinkFault, ReceiverPolicy
from platoon.tools.sweep import (
    TIMING_COLUMNS,
    GridError,
    Job,
    build_parser,
    execute,
    job_faults,
    main,
    parse_axis,
    parse_grid,
    plot_heatmap,
    run_job,
    split_values,
)

FAST = ["--set", "duration=3", "--set", "n_uavs=4", "-q"]
DELAYS, LOSSES, SEEDS = (0, 2), (0.0, 0.2), (0, 1)


def sweep(out, *extra: str) -> int:
    return main(
        ["paper", "--grid", "delay=0,2", "--grid", "loss=0,0.2", *FAST, "--out", str(out), *extra]
    )


def rows_of(out) -> list[dict]:
    return pq.read_table(out / "results.parquet").to_pylist()


def reproducible(row: dict) -> dict:
    return {k: v for k, v in row.items() if k not in (*TIMING_COLUMNS, "run")}


@pytest.fixture(scope="module")
def two_seeds(tmp_path_factory):
    """A 2x2 grid (delay x loss) with 2 seeds over 2 processes."""
    out = tmp_path_factory.mktemp("sweep") / "two-seeds"
    assert sweep(out, "--seeds", "2", "--jobs", "2") == 0
    return out


@pytest.mark.slow
def test_table_has_one_row_per_combination_and_seed(two_seeds):
    rows = rows_of(two_seeds)
    assert len(rows) == len(DELAYS) * len(LOSSES) * len(SEEDS)
    got = sorted((r["delay"], r["loss"], r["seed"]) for r in rows)
    assert got == sorted(itertools.product(DELAYS, LOSSES, SEEDS))
    assert all(r["error"] == "" and r["diverged"] is False for r in rows)
    metrics = ("final.h_max", "manoeuvres.e_max", "transient.h_rms", "diverged", "wall_s")
    for col in (*metrics, "faults.refused_total", "faults.refused.corrupt", "faults.max_age_ticks"):
        assert col in rows[0], col
    # the parameters reached the runs: the oldest data is the pattern's 1 tick plus the delay
    # (loss 0), older still with loss
    for r in rows:
        if r["loss"] == 0.0:
            assert r["faults.max_age_ticks"] == 1 + r["delay"]
        else:
            assert r["faults.max_age_ticks"] > 1 + r["delay"]
    with open(two_seeds / "results.csv", encoding="utf-8") as f:
        assert len(f.read().strip().splitlines()) == 1 + len(rows)
    sweep_json = json.loads((two_seeds / "sweep.json").read_text())
    assert sweep_json["pattern_set_by_sweep"] and sweep_json["runs"] == len(rows)
    assert 'pattern = "previous-tick"' in (two_seeds / "config.toml").read_text()


@pytest.mark.slow
def test_heatmaps_are_non_empty_pngs(two_seeds):
    for name in ("heatmap_final_h_max.png", "heatmap_manoeuvres_e_max.png", "heatmap_diverged.png"):
        path = two_seeds / name
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
        image = matplotlib.image.imread(path)
        assert image.shape[0] > 100 and image.shape[1] > 100 and image.std() > 0.01, name


@pytest.mark.slow
def test_third_axis_gives_panels_and_summary(tmp_path):
    out = tmp_path / "policies"
    assert sweep(out, "--grid", "policy=hold,propagate") == 0
    rows = rows_of(out)
    assert sorted({r["policy"] for r in rows}) == ["hold", "propagate"] and len(rows) == 8
    summary = (out / "summary.csv").read_text().splitlines()
    assert summary[0].startswith("delay,loss,policy,median final.h_max")
    assert len(summary) == 1 + 8
    # two panels side by side: wider than tall
    image = matplotlib.image.imread(out / "heatmap_final_h_max.png")
    assert image.shape[1] > 1.8 * image.shape[0]


@pytest.mark.slow
def test_same_seed_gives_the_same_row(two_seeds, tmp_path):
    """Seed 0 again, in one process instead of two: the same rows; seed 1 with loss differs."""
    out = tmp_path / "again"
    assert sweep(out, "--seeds", "1", "--jobs", "1") == 0
    again = {(r["delay"], r["loss"]): reproducible(r) for r in rows_of(out)}
    first = {(r["delay"], r["loss"]): reproducible(r) for r in rows_of(two_seeds) if r["seed"] == 0}
    assert again == first
    by_seed = {(r["delay"], r["loss"], r["seed"]): reproducible(r) for r in rows_of(two_seeds)}
    for d in DELAYS:
        lossy = [by_seed[(d, 0.2, s)] for s in SEEDS]
        assert lossy[0]["final.h_rms"] != lossy[1]["final.h_rms"]  # the faults seed matters
        clean = [{k: v for k, v in by_seed[(d, 0.0, s)].items() if k != "seed"} for s in SEEDS]
        assert clean[0] == clean[1]  # no loss: nothing random, the seed changes nothing


@pytest.mark.slow
def test_scenario_key_and_gilbert_elliott_axes(tmp_path):
    out = tmp_path / "gains"
    code = main(
        ["paper", "--grid", "vnf_gains.k_h=0.5,1.0", "--grid", "ge=0,0.3", *FAST, "--out", str(out)]
    )
    assert code == 0
    rows = rows_of(out)
    got = sorted((r["vnf_gains.k_h"], r["ge"]) for r in rows)
    assert got == [(0.5, 0.0), (0.5, 0.3), (1.0, 0.0), (1.0, 0.3)]
    h = {(r["vnf_gains.k_h"], r["ge"]): r["final.h_rms"] for r in rows}
    assert h[(1.0, 0.0)] < h[(0.5, 0.0)]  # a stiffer formation gain decays h faster
    age = {(r["vnf_gains.k_h"], r["ge"]): r["faults.max_age_ticks"] for r in rows}
    assert age[(0.5, 0.3)] > age[(0.5, 0.0)] == 1


@pytest.mark.parametrize(
    ("spec", "named"),
    [
        ("delay=a", "delay"),
        ("delay=1.5", "delay"),
        ("loss=0,1.5", "loss"),
        ("policy=hold,guess", "policy"),
        ("delay=", "delay"),
        ("loss=0,,0.2", "loss"),
        ("delay", "delay"),
        ("latency=1,2", "latency"),  # neither an axis nor a scenario key
        ("vnf_gains.kh=1,2", "vnf_gains.kh"),
        ("vnf_gains.k_h=-1,1", "vnf_gains.k_h"),
    ],
)
def test_bad_grid_exits_2_naming_it(tmp_path, capsys, spec, named):
    out = tmp_path / "bad"
    code = main(["paper", "--grid", spec, *FAST, "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2
    assert err.startswith("platoon sweep: --grid") and named in err
    assert not out.exists()  # refused before anything ran


def test_other_bad_arguments_exit_2(tmp_path, capsys):
    assert sweep(tmp_path / "a", "--grid", "delay=1") == 2
    assert "given twice" in capsys.readouterr().err
    assert main(["paper", *FAST, "--out", str(tmp_path / "b")]) == 2
    assert "at least one axis" in capsys.readouterr().err
    assert sweep(tmp_path / "c", "--seeds", "0") == 2
    assert "--seeds" in capsys.readouterr().err
    # VNF-link faults on the zero-delay chain the user asked for: refused, naming the key
    assert sweep(tmp_path / "d", "--set", "information.pattern=chain") == 2
    assert "information.pattern" in capsys.readouterr().err
    assert sweep(tmp_path / "e", "--faults", "no-such-faults") == 2
    assert "no-such-faults" in capsys.readouterr().err
    assert not any((tmp_path / x).exists() for x in "abcde")


@pytest.mark.slow
def test_a_failing_run_is_a_row_with_its_error(tmp_path):
    short = ("information.pattern=previous-tick", "duration=0.5", "n_uavs=3")
    good = Job(index=0, params=(("delay", 0),), seed=0, scenario="paper", overrides=short,
               faults=Faults(), mode="sim")  # fmt: skip
    bad = Job(index=1, params=(("delay", 1),), seed=0, scenario=str(tmp_path / "missing.toml"),
              overrides=(), faults=Faults(), mode="sim")  # fmt: skip
    rows = execute([good, bad], n_jobs=2, quiet=True)
    assert [r["run"] for r in rows] == [0, 1]
    assert rows[0]["error"] == "" and rows[0]["diverged"] is False
    assert rows[1]["error"].startswith("ScenarioError") and "missing.toml" in rows[1]["error"]
    assert rows[1]["delay"] == 1 and "final.h_max" not in rows[1]
    assert reproducible(run_job(good)) == reproducible(rows[0])  # in-process = worker
    row = run_job(bad)  # the run itself turns its failure into a row, with where it got to
    assert row["error"] == rows[1]["error"] and row["error_at_s"] is None and row["run_wall_s"] > 0


def test_faults_of_a_combination_compose_with_the_base():
    base = Faults(
        seed=9,
        links=(
            LinkFault(links="uav/*/cmd", loss=0.1),
            LinkFault(links="vnf/*", ge_bad_to_good=0.2, corrupt=0.01),
        ),
        receiver=ReceiverPolicy(policy="hold", staleness_ticks=40),
    )
    f = job_faults(base, {"delay": 3, "ge": 0.05, "policy": "propagate"}, seed=2)
    assert f.seed == 2 and f.links[0] == base.links[0]
    assert f.links[1] == LinkFault(
        links="vnf/*", ge_bad_to_good=0.2, corrupt=0.01, delay_ticks=3, ge_good_to_bad=0.05
    )
    assert f.receiver == ReceiverPolicy(policy="propagate", staleness_ticks=40)
    g = job_faults(Faults(), {"loss": 0.5}, seed=1)
    assert g.links == (LinkFault(links="vnf/*", loss=0.5),) and g.receiver is None


def test_grid_parsing():
    assert split_values("0, [3,0,0] ,'a,b'") == ["0", "[3,0,0]", "'a,b'"]
    assert parse_axis("delay=0,1,20").values == (0, 1, 20)
    assert parse_axis("loss=0,0.5").values == (0.0, 0.5)
    assert parse_axis("vnf_gains.k_h=1,0.5").values == (1.0, 0.5)  # one type per column
    seed = parse_axis("seed=1,2")
    assert seed.scenario_key and seed.column == "scenario.seed" and seed.values == (1, 2)
    with pytest.raises(GridError, match="repeated"):
        parse_axis("delay=1,1")
    assert "policy" in build_parser().format_help() and "vnf_gains.k_h" in build_parser().epilog


@pytest.mark.integration
def test_mode_run_gives_the_rows_of_the_simulation(tmp_path):
    """The distributed runtime (real processes over Zenoh) under the sweep's faults gives the
    simulation's metrics (the runtime reproduces the simulation within 1e-9)."""
    grid = ["paper", "--grid", "loss=0,0.3", "--set", "duration=1", "--set", "n_uavs=3", "-q"]
    assert main([*grid, "--out", str(tmp_path / "sim")]) == 0
    assert main([*grid, "--mode", "run", "--out", str(tmp_path / "run")]) == 0
    sim, dist = rows_of(tmp_path / "sim"), rows_of(tmp_path / "run")
    assert [r["loss"] for r in dist] == [0.0, 0.3] and all(r["error"] == "" for r in dist)
    for a, b in zip(sim, dist, strict=True):
        for key in ("final.h_max", "final.h_rms", "transient.e_max", "thrust_max"):
            assert b[key] == pytest.approx(a[key], rel=1e-9, abs=1e-12), key
    assert (tmp_path / "run" / "runs" / "0001" / "metrics.json").exists()
    assert "loss = 0.3" in (tmp_path / "run" / "runs" / "0001-faults.toml").read_text()


def test_zero_error_cells_do_not_break_the_log_scale(tmp_path):
    axes = parse_grid(["delay=0,1", "loss=0"])
    rows = [
        {"delay": 0, "loss": 0.0, "final.h_max": 0.0, "diverged": False, "error": ""},
        {"delay": 1, "loss": 0.0, "final.h_max": math.nan, "diverged": True, "error": ""},
    ]
    path = plot_heatmap(rows, axes, "final.h_max", tmp_path / "h.png", "t")
    assert path.stat().st_size > 1000
