"""``platoon sweep``: a grid of fault experiments, run in parallel, tabulated and plotted.

    platoon sweep SCENARIO --grid delay=0,1,2,5,10 --grid loss=0,0.05,0.2,0.5
                  [--grid policy=hold,propagate] --seeds 3 [--mode sim|run] [--jobs N]
                  [--faults BASE.toml] [--set KEY=VALUE ...] [--out DIR] [-q]

Every combination of the grid axes (``AXES``, or any scenario key: each value a ``--set``
override, TOML, split on commas outside brackets) is run once per seed. EPILOG (``platoon sweep
--help``) says what each axis sets and how the seeds, the information pattern and ``--faults
BASE.toml`` compose with the grid. A ``policy`` axis keeps the base ``[receiver]``'s
``staleness_ticks``; without one or a base receiver the scenario's ``information.predictor``
decides, with no staleness limit (tools/simulation.py). A lost or late message needs a
stale-tolerant pattern, hence the sweep's ``information.pattern=previous-tick``.

Outputs in ``--out`` (default ``runs/sweep-<scenario>-<timestamp>``):

    results.csv, results.parquet   one row per run: ``run`` (its index), the grid parameters, the
                   ``seed``, every metric of metrics.json flattened (``final.h_max``,
                   ``manoeuvres.e_max``, ..., ``diverged``, ``wall_s``), the fault counters
                   (``faults.refused.corrupt``, ..., ``faults.max_age_ticks``; with --mode run
                   those its metrics.json has), the flight envelope (``envelope.run.<check>.count``
                   and its first and worst violation, model/envelope.py),
                   ``error`` (empty, or why the run failed: a failed run is a row, never the
                   sweep's end), ``error_at_s`` (the simulated time it got to) and
                   ``run_wall_s`` (the run's whole wall time, loading included)
    summary.csv    per combination, medians over seeds (the table printed at the end), with
                   the UAV-ticks outside the envelope per check (``median <check> out``)
    heatmap_final_h_max.png, heatmap_manoeuvres_e_max.png, heatmap_diverged.png   over the
                   first two grid axes, one panel per value of the third (further axes and seeds:
                   median; diverged: count), log colour scale for the errors, annotated cells
    sweep.json     the sweep as asked and resolved (axes, seeds, overrides, base faults)
    config.toml    the base scenario, resolved (grid overrides on top give each run's)
    runs/<run>/    ``--mode run`` only: each distributed run's run folder

``--mode sim`` runs tools.simulation.run in a pool of processes; every run is deterministic, so
the same (parameters, seed) gives the same row whatever ``--jobs``. ``--mode run`` runs each
combination through the distributed runtime (tools/supervisor.py, ``platoon run --faults``) one
after another by default (each run is already one process per UAV).

Exit status: 0 every run produced its row, 1 some run failed (see ``error``), 2 bad usage.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import itertools
import json
import math
import multiprocessing
import os
import statistics
import sys
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from matplotlib import colormaps
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import LogNorm, Normalize
from matplotlib.figure import Figure
from platoon.common.command_line import resolve_faults_path
from platoon.model.envelope import CHECKS
from platoon.model.envelope import report as envelope_report
from platoon.model.faults import NO_FAULTS, REFUSALS, Faults, LinkFault, ReceiverPolicy, load_faults
from platoon.model.scenario import (
    ScenarioError,
    dumps_toml,
    load_scenario,
    parse_override,
    scenario_to_toml,
)
from platoon.model.tick import make_context
from platoon.tools.metrics import compute_metrics
from platoon.tools.run_cli import add_run_arguments, config_from_args
from platoon.tools.runfolder import fault_metrics, folder_problems
from platoon.tools.simulation import run as simulate
from platoon.tools.supervisor import default_out, run_supervised
from tqdm import tqdm

LINK_AXES = {"delay": "delay_ticks", "loss": "loss", "ge": "ge_good_to_bad"}  # -> LinkFault field
AXES = (*LINK_AXES, "policy")
POLICIES = ("hold", "propagate")
STALE_TOLERANT = "information.pattern=previous-tick"
HEATMAPS = ("final.h_max", "manoeuvres.e_max", "diverged")
SUMMARY = ("final.h_max", "manoeuvres.h_max", "final.e_max")  # medians over seeds
ENVELOPE_COUNTS = tuple(f"envelope.run.{c}.count" for c in CHECKS)  # UAV-ticks outside, per check
TIMING_COLUMNS = ("wall_s", "real_time_factor", "run_wall_s")  # not reproducible by a seed


class GridError(ValueError):
    """A bad ``--grid`` (or other sweep) argument; the message names it."""


# ----------------------------------------------------------------------------------------------
# The grid


@dataclass(frozen=True, slots=True, kw_only=True)
class Axis:
    """One ``--grid NAME=V1,V2,...``: parsed values and the texts they came from."""

    name: str  # delay | loss | ge | policy | a scenario key
    values: tuple[Any, ...]
    texts: tuple[str, ...]  # as typed (a scenario axis passes them to --set)

    @property
    def scenario_key(self) -> bool:
        return self.name not in AXES

    @property
    def column(self) -> str:
        """Its column in the results (``seed`` is the faults seed's, so the scenario's is
        ``scenario.seed``)."""
        return "scenario.seed" if self.name == "seed" else self.name


def split_values(text: str) -> list[str]:
    """``"0,1,[3,0,0]"`` -> ``["0", "1", "[3,0,0]"]``: commas outside brackets and quotes."""
    out, depth, quote, start = [], 0, "", 0
    for i, c in enumerate(text):
        if quote:
            quote = "" if c == quote else quote
        elif c in "\"'":
            quote = c
        elif c in "[{":
            depth += 1
        elif c in "]}":
            depth -= 1
        elif c == "," and depth == 0:
            out.append(text[start:i])
            start = i + 1
    out.append(text[start:])
    return [v.strip() for v in out]


def parse_axis(spec: str) -> Axis:
    """Parse one ``--grid`` spec; GridError names the spec. A scenario key's values are checked
    later against the scenario (:func:`check_scenario_axis`)."""
    name, eq, rest = spec.partition("=")
    name = name.strip()
    where = f"--grid {spec!r}"
    if not eq or not name:
        raise GridError(
            f"{where}: expected NAME=V1,V2,... (axes: {', '.join(AXES)} or a "
            "scenario key such as vnf_gains.k_h)"
        )
    texts = split_values(rest)
    if not rest.strip() or any(not t for t in texts):
        raise GridError(f"{where}: empty value in the list of {name}")
    values: list[Any] = []
    for t in texts:
        if name == "delay":
            if not t.isdigit():
                raise GridError(f"{where}: delay is a whole number of ticks >= 0 (got {t!r})")
            values.append(int(t))
        elif name in ("loss", "ge"):
            try:
                p = float(t)
            except ValueError:
                p = math.nan
            if not 0.0 <= p <= 1.0:
                raise GridError(f"{where}: {name} is a probability in [0, 1] (got {t!r})")
            values.append(p)
        elif name == "policy":
            if t not in POLICIES:
                raise GridError(f"{where}: policy is one of {', '.join(POLICIES)} (got {t!r})")
            values.append(t)
        else:
            values.append(_scenario_value(t))
    if name not in AXES:
        values = _uniform(values)
    if len(set(map(repr, values))) != len(values):
        raise GridError(f"{where}: a value of {name} is repeated")
    return Axis(name=name, values=tuple(values), texts=tuple(texts))


def _scenario_value(text: str) -> Any:
    """A scenario axis value as a table cell: what ``--set`` parses it to (model.scenario)."""
    _, value = parse_override(f"x={text}")
    if isinstance(value, bool | int | float | str):
        return value
    return text  # arrays and tables: the text as typed


def _uniform(values: list[Any]) -> list[Any]:
    """One type per column: all ints, else all numbers as floats, else all as text."""
    if all(isinstance(v, int) and not isinstance(v, bool) for v in values):
        return values
    if all(isinstance(v, int | float) and not isinstance(v, bool) for v in values):
        return [float(v) for v in values]
    if all(isinstance(v, bool) for v in values):
        return values
    return [str(v) for v in values]


def parse_grid(specs: Sequence[str]) -> tuple[Axis, ...]:
    axes = tuple(parse_axis(s) for s in specs)
    if not axes:
        raise GridError("--grid: give at least one axis, e.g. --grid delay=0,1,2")
    names = [a.name for a in axes]
    twice = [n for n in names if names.count(n) > 1]
    if twice:
        raise GridError(f"--grid {twice[0]}: given twice (one --grid per axis)")
    return axes


def check_scenario_axis(scenario: str, base: Sequence[str], axis: Axis) -> None:
    """Each value of a scenario-key axis must load (GridError naming the axis otherwise)."""
    for t in axis.texts:
        try:
            load_scenario(scenario, [*base, f"{axis.name}={t}"])
        except ScenarioError as err:
            raise GridError(
                f"--grid {axis.name}={t}: not a sweep axis ({', '.join(AXES)}) nor a valid "
                f"scenario value: {err}"
            ) from None


# ----------------------------------------------------------------------------------------------
# The runs of a sweep


@dataclass(frozen=True, slots=True, kw_only=True)
class Job:
    """One run of the sweep: everything a worker process needs."""

    index: int
    params: tuple[tuple[str, Any], ...]  # (column, value) of each grid axis
    seed: int  # the faults seed
    scenario: str  # name or path, as given
    overrides: tuple[str, ...]  # --set of the run (base, then the scenario axes)
    faults: Faults
    mode: str  # "sim" | "run"
    run_dir: str | None = None  # --mode run: the run folder


def job_faults(base: Faults, setting: dict[str, Any], seed: int) -> Faults:
    """The faults of one combination: ``base`` with the link and policy axes set, seed ``seed``
    (EPILOG)."""
    links = base.links
    fields = {LINK_AXES[k]: v for k, v in setting.items() if k in LINK_AXES}
    if fields:
        i = next((i for i, r in enumerate(links) if r.links == "vnf/*"), None)
        if i is None:
            links = (*links, LinkFault(links="vnf/*", **fields))
        else:
            links = (*links[:i], dataclasses.replace(links[i], **fields), *links[i + 1 :])
    receiver = base.receiver
    if "policy" in setting:
        receiver = dataclasses.replace(receiver or ReceiverPolicy(), policy=setting["policy"])
    return dataclasses.replace(base, seed=seed, links=links, receiver=receiver)


def build_jobs(
    scenario: str,
    axes: Sequence[Axis],
    seeds: Sequence[int],
    base_overrides: Sequence[str],
    base_faults: Faults,
    mode: str,
    out: Path,
) -> list[Job]:
    """Every combination x seed, the first axis varying slowest and the seed fastest."""
    jobs = []
    combos = itertools.product(*(range(len(a.values)) for a in axes))
    for index, (combo, seed) in enumerate(itertools.product(list(combos), seeds)):
        picked = list(zip(axes, combo, strict=True))
        sets = tuple(f"{a.name}={a.texts[i]}" for a, i in picked if a.scenario_key)
        setting = {a.name: a.values[i] for a, i in picked}
        job = Job(
            index=index,
            params=tuple((a.column, a.values[i]) for a, i in picked),
            seed=seed,
            scenario=scenario,
            overrides=(*base_overrides, *sets),
            faults=job_faults(base_faults, setting, seed),
            mode=mode,
            run_dir=str(out / "runs" / f"{index:04d}") if mode == "run" else None,
        )
        jobs.append(job)
    return jobs


def run_job(job: Job) -> dict[str, Any]:
    """Run one job (in a worker process) and return its row; never raises."""
    t0 = time.perf_counter()
    row = _row_head(job)
    reached = [None]  # --mode sim: the simulated time [s] of the last tick run
    try:
        metrics = _run_sim(job, reached) if job.mode == "sim" else _run_distributed(job)
        row |= flatten(metrics)
        row["error"] = ""
    except Exception as err:  # a failed run is a row, whatever the reason
        row["error"] = f"{type(err).__name__}: {err}"
        row["error_at_s"] = reached[0]
    row["run_wall_s"] = time.perf_counter() - t0
    return row


def _row_head(job: Job) -> dict[str, Any]:
    """The first columns of a job's row: its index, grid parameters and seed."""
    return {"run": job.index, **dict(job.params), "seed": job.seed}


def _run_sim(job: Job, reached: list) -> dict:
    sc = load_scenario(job.scenario, job.overrides)

    def progress(k: int) -> None:
        reached[0] = k * sc.dt

    # a diverging run overflows: its row says so (``diverged``), numpy need not warn on stderr
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        result = simulate(sc, record=False, faults=job.faults, progress=progress)
    metrics = compute_metrics(result.stats, duration=sc.duration, wall_s=result.wall_s)
    metrics["faults"] = fault_metrics(result.final.counters)
    metrics["envelope"] = envelope_report(result.envelope, sc.envelope, sc.dt)
    return metrics


def _run_distributed(job: Job) -> dict:
    out = Path(job.run_dir)
    out.mkdir(parents=True, exist_ok=True)
    faults_path = out.parent / f"{out.name}-faults.toml"
    faults_path.write_text(faults_to_toml(job.faults))
    parser = argparse.ArgumentParser()
    add_run_arguments(parser)
    argv = [job.scenario, "--out", str(out), "--faults", str(faults_path), "--no-plots", "-q"]
    argv.append("--overwrite")  # the job's own folder: what a previous attempt left goes
    for o in job.overrides:
        argv += ["--set", o]
    args = parser.parse_args(argv)
    code, _ = run_supervised(config_from_args(args))
    path = out / "metrics.json"
    if not path.exists():
        raise RuntimeError(f"the distributed run exited with status {code} and no metrics.json")
    if problems := folder_problems(out):  # tools/runfolder.py: marked complete, files intact
        raise RuntimeError(f"the distributed run exited with status {code}: {problems[0]}")
    metrics = json.loads(path.read_text())
    if code not in (0, 1) or (code == 1 and not metrics.get("diverged")):
        raise RuntimeError(f"the distributed run exited with status {code} (see {out}/logs)")
    return metrics


def faults_to_toml(faults: Faults) -> str:
    """A faults file (model/faults.py) for ``faults``; fields at their default are left out
    (TOML writes no infinity)."""

    def table(obj: Any) -> dict[str, Any]:
        return {
            f.name: getattr(obj, f.name)
            for f in dataclasses.fields(obj)
            if getattr(obj, f.name) != f.default
        }

    raw: dict[str, Any] = {"seed": faults.seed}
    if faults.links:
        raw["link"] = [table(r) for r in faults.links]
    if faults.processes:
        raw["process"] = [table(p) for p in faults.processes]
    if faults.receiver is not None:
        raw["receiver"] = dataclasses.asdict(faults.receiver)
    return dumps_toml(raw)


def flatten(metrics: dict, prefix: str = "") -> dict[str, Any]:
    """``{"final": {"h_max": x}}`` -> ``{"final.h_max": x}``; lists as JSON text; the faults'
    refusal counts get a column per reason (model.faults.REFUSALS) even when zero."""
    out: dict[str, Any] = {}
    for key, value in metrics.items():
        name = f"{prefix}{key}"
        if name == "faults.refused" and isinstance(value, dict):
            value = {r: 0 for r in REFUSALS} | value
        if isinstance(value, dict):
            out |= flatten(value, f"{name}.")
        elif isinstance(value, list | tuple):
            out[name] = json.dumps(value)
        else:
            out[name] = value
    return out


def execute(jobs: Sequence[Job], n_jobs: int, quiet: bool) -> list[dict[str, Any]]:
    """Run the jobs over ``n_jobs`` processes with a progress bar; rows in job order. A worker
    that dies (or any failure outside the run) still gives its job a row with ``error``."""
    rows: dict[int, dict[str, Any]] = {}
    ctx = multiprocessing.get_context("spawn")  # a clean interpreter per worker
    with (
        ProcessPoolExecutor(max_workers=n_jobs, mp_context=ctx) as pool,
        tqdm(total=len(jobs), desc="sweep", unit="run", disable=quiet, mininterval=0.5) as bar,
    ):
        futures = {pool.submit(run_job, job): job for job in jobs}
        try:
            for fut in as_completed(futures):
                job = futures[fut]
                try:
                    rows[job.index] = fut.result()
                except Exception as err:  # e.g. a worker killed by the OS
                    rows[job.index] = _row_head(job) | {"error": f"{type(err).__name__}: {err}"}
                n_bad = sum(bool(r.get("error")) or bool(r.get("diverged")) for r in rows.values())
                bar.set_postfix_str(f"diverged/failed {n_bad}", refresh=False)
                bar.update(1)
        except KeyboardInterrupt:
            pool.shutdown(wait=False, cancel_futures=True)
            raise
    return [rows[j.index] for j in jobs]


# ----------------------------------------------------------------------------------------------
# The results table


def columns_of(rows: Sequence[dict[str, Any]]) -> list[str]:
    """Every column, in order of first appearance, ``error``, ``error_at_s`` and ``run_wall_s``
    last."""
    cols: dict[str, None] = {}
    for r in rows:
        cols |= dict.fromkeys(r)
    tail = [c for c in ("error", "error_at_s", "run_wall_s") if c in cols]
    return [c for c in cols if c not in tail] + tail


def write_results(rows: Sequence[dict[str, Any]], out: Path) -> tuple[Path, Path]:
    """``results.csv`` and ``results.parquet``: one row per run, missing values empty/null."""
    cols = columns_of(rows)
    csv_path, pq_path = out / "results.csv", out / "results.parquet"
    write_csv(csv_path, rows, cols)
    arrays = {
        c: pa.array([r.get(c) for r in rows], type=_arrow_type([r.get(c) for r in rows]))
        for c in cols
    }
    pq.write_table(pa.table(arrays), pq_path)
    return csv_path, pq_path


def _arrow_type(values: list[Any]):
    present = [v for v in values if v is not None]
    if present and all(isinstance(v, bool) for v in present):
        return pa.bool_()
    if present and all(isinstance(v, int) and not isinstance(v, bool) for v in present):
        return pa.int64()
    if all(isinstance(v, int | float) and not isinstance(v, bool) for v in present):
        return pa.float64()
    return pa.string()


def _finite(values) -> list[float]:
    return [float(v) for v in values if v is not None and math.isfinite(float(v))]


def _median(values) -> float | None:
    v = _finite(values)
    return statistics.median(v) if v else None


def summarize(rows: Sequence[dict[str, Any]], axes: Sequence[Axis]) -> list[dict[str, Any]]:
    """Per combination of the grid: medians over seeds of SUMMARY, and the runs, the diverged
    and the failed ones."""
    groups: dict[tuple, list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault(tuple(r[a.column] for a in axes), []).append(r)
    out = []
    for key, rs in groups.items():
        s = dict(zip((a.column for a in axes), key, strict=True))
        s |= {f"median {m}": _median(r.get(m) for r in rs) for m in SUMMARY}
        s |= {  # model/envelope.py: the median over seeds of each check's UAV-ticks outside
            f"median {m.split('.')[2]} out": _median(r.get(m) for r in rs) for m in ENVELOPE_COUNTS
        }
        s |= {
            "runs": len(rs),
            "diverged": sum(bool(r.get("diverged")) for r in rs),
            "failed": sum(bool(r.get("error")) for r in rs),
        }
        out.append(s)
    return out


def format_table(table: Sequence[dict[str, Any]]) -> str:
    """A plain aligned text table."""
    if not table:
        return "(no runs)"
    cols = list(table[0])

    def cell(v: Any) -> str:
        if v is None:
            return "-"
        if isinstance(v, float):
            return f"{v:.3g}"
        return str(v)

    cells = [[cell(r[c]) for c in cols] for r in table]
    widths = [max(len(c), *(len(row[i]) for row in cells)) for i, c in enumerate(cols)]
    lines = ["  ".join(c.rjust(w) for c, w in zip(cols, widths, strict=True))]
    lines += ["  ".join(v.rjust(w) for v, w in zip(row, widths, strict=True)) for row in cells]
    return "\n".join(lines)


def write_csv(path: Path, rows: Sequence[dict[str, Any]], cols: Sequence[str]) -> None:
    """A header of ``cols``, then a line per row, missing values empty."""
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(cols)
        for r in rows:
            w.writerow(["" if r.get(c) is None else r[c] for c in cols])


# ----------------------------------------------------------------------------------------------
# Heatmaps


def heatmap_cells(
    rows: Sequence[dict[str, Any]], axes: Sequence[Axis], metric: str
) -> tuple[list[Any], list[tuple[tuple[Any, Any], dict[str, Any]]]]:
    """The cells of a heatmap of ``metric``: per panel (value of the third axis, or None), per
    (first-axis value, second-axis value), the matching runs' median (``diverged``: count),
    and how many runs, diverged and failed there."""
    a1 = axes[0]
    a2 = axes[1] if len(axes) > 1 else None
    a3 = axes[2] if len(axes) > 2 else None
    panels = list(a3.values) if a3 else [None]
    cells = []
    for p, v1, v2 in itertools.product(panels, a1.values, a2.values if a2 else [None]):
        rs = [
            r
            for r in rows
            if r[a1.column] == v1
            and (a2 is None or r[a2.column] == v2)
            and (a3 is None or r[a3.column] == p)
        ]
        n_div = sum(bool(r.get("diverged")) for r in rs)
        n_err = sum(bool(r.get("error")) for r in rs)
        if metric == "diverged":
            value = float(n_div) if len(rs) > n_err else None
        else:
            value = _median(r.get(metric) for r in rs)
        cell = {"value": value, "runs": len(rs), "diverged": n_div, "failed": n_err}
        cells.append(((p, v1, v2), cell))
    return panels, cells


def plot_heatmap(
    rows: Sequence[dict[str, Any]], axes: Sequence[Axis], metric: str, path: Path, title: str
) -> Path:
    """One PNG: x the first grid axis, y the second, a panel per value of the third."""
    a1, a2 = axes[0], (axes[1] if len(axes) > 1 else None)
    a3 = axes[2] if len(axes) > 2 else None
    panels, cells = heatmap_cells(rows, axes, metric)
    nx, ny = len(a1.values), len(a2.values) if a2 else 1
    counts = metric == "diverged"
    norm, cmap = _colour_scale(cells, counts)
    width = 1.4 + 0.75 * nx
    fig = Figure(figsize=(width * len(panels) + 1.2, 1.6 + 0.5 * ny), layout="constrained")
    FigureCanvasAgg(fig)
    axs = fig.subplots(1, len(panels), squeeze=False)
    image = None
    for k, (ax, p) in enumerate(zip(axs[0], panels, strict=True)):
        image = _draw_panel(ax, cells[k * nx * ny : (k + 1) * nx * ny], (nx, ny), counts, norm,
                            cmap)  # fmt: skip
        ax.set_xticks(range(nx), [_tick(v) for v in a1.values])
        ax.set_xlabel(_label(a1))
        if a2:
            ax.set_yticks(range(ny), [_tick(v) for v in a2.values])
            ax.set_ylabel(_label(a2))
        else:
            ax.set_yticks([])
        if a3:
            ax.set_title(f"{_label(a3)} = {p}")
    label = "diverged runs" if counts else f"{metric} [m] (median over seeds)"
    fig.colorbar(image, ax=axs[0].tolist(), label=label, shrink=0.9)
    fig.suptitle(title, fontsize=10)
    fig.savefig(path, dpi=120)
    return path


def _colour_scale(cells: list, counts: bool):
    """(norm, colour map): run counts on a linear scale, errors on a log scale over the positive
    values; no value (all diverged or failed) is grey."""
    if counts:
        top = max([c["runs"] for _, c in cells] + [1])
        norm, cmap = Normalize(0, top), colormaps["Reds"]
    else:
        positive = [v for v in _finite([c["value"] for _, c in cells]) if v > 0]
        lo = min(positive) if positive else 1e-6
        hi = max(positive) if positive else 1.0
        if hi <= lo:
            lo, hi = lo / 10, hi * 10
        norm, cmap = LogNorm(lo, hi), colormaps["viridis"]
    return norm, cmap.with_extremes(bad="0.8")


def _draw_panel(ax, part: list, shape: tuple[int, int], counts: bool, norm, cmap):
    """One panel's cells, annotated; returns its image (for the colour bar)."""
    nx, ny = shape
    grid = np.full((ny, nx), np.nan)
    for idx, (_, c) in enumerate(part):
        i, j = divmod(idx, ny)  # i along the first axis (x), j along the second (y)
        v = c["value"]
        if v is not None and not counts:
            v = max(v, norm.vmin)  # zero error: the bottom of the log scale
        grid[j, i] = np.nan if v is None else v
        colour = _text_colour(cmap, norm, v)
        ax.text(i, j, _annotation(c, counts), ha="center", va="center", fontsize=7, color=colour)
    return ax.imshow(
        np.ma.masked_invalid(grid), origin="lower", aspect="auto", cmap=cmap, norm=norm
    )


def _annotation(cell: dict[str, Any], counts: bool) -> str:
    n, n_div, n_err = cell["runs"], cell["diverged"], cell["failed"]
    if counts:
        text = "err" if n_err == n else f"{n_div}/{n - n_err}"
    elif cell["value"] is None:
        text = "err" if n_err == n else ("div" if n_div else "n/a")
    else:
        text = f"{cell['value']:.2g}"
        if n_div:
            text += f"\n{n_div}/{n} div"
    if n_err and n_err < n:
        text += f"\n{n_err} err"
    return text


def _text_colour(cmap, norm, v: float | None) -> str:
    if v is None:
        return "black"
    r, g, b, _ = cmap(norm(v))
    return "black" if 0.299 * r + 0.587 * g + 0.114 * b > 0.5 else "white"


def _tick(v: Any) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


def _label(axis: Axis) -> str:
    return {
        "delay": "delay [ticks]",
        "loss": "loss probability",
        "ge": "Gilbert-Elliott P(good->bad)",
        "policy": "receiver policy",
    }.get(axis.name, axis.name)


def plot_heatmaps(
    rows: Sequence[dict[str, Any]], axes: Sequence[Axis], out: Path, name: str
) -> list[Path]:
    paths = []
    for metric in HEATMAPS:
        title = f"{name}: " + ("diverged runs" if metric == "diverged" else f"{metric}")
        path = out / f"heatmap_{metric.replace('.', '_')}.png"
        paths.append(plot_heatmap(rows, axes, metric, path, title))
    return paths


# ----------------------------------------------------------------------------------------------
# The command line


EPILOG = """grid axes (--grid NAME=V1,V2,...):
  delay    extra delay on every VNF link [ticks]: LinkFault(links="vnf/*", delay_ticks=d)
  loss     Bernoulli loss probability on every VNF link
  ge       Gilbert-Elliott P(good->bad) on every VNF link (burst length from the base
           file's vnf/* rule ge_bad_to_good; the LinkFault default 1.0 gives 1-message bursts)
  policy   receiver policy: hold | propagate
  KEY      any scenario key, e.g. vnf_gains.k_h=0.5,1.0 or seed=1,2 (each value a --set)

Seed s of --seeds is the faults seed; the scenario seed is the file's unless 'seed' is an axis.
information.pattern=previous-tick is set unless --set/--grid give the pattern. The base
--faults file's rules all apply; link axes replace their fields in its first links="vnf/*"
rule (or a new one), policy replaces its [receiver] policy.

example:
  platoon sweep paper --grid delay=0,1,2,5,10 --grid loss=0,0.05,0.2,0.5 \\
      --grid policy=hold,propagate --seeds 3 --out runs/sweep-paper"""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="platoon sweep",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Run SCENARIO for every combination of the --grid axes and every seed, in\n"
        "parallel. Writes results.csv and results.parquet (one row per run: parameters, seed,\n"
        "the metrics of metrics.json flattened, fault counters, error), prints a summary\n"
        "(medians over seeds) and plots heatmaps over the first two axes (PNG).",
        epilog=EPILOG,
    )
    p.add_argument("scenario", help="shipped scenario name or path to a scenario TOML file")
    p.add_argument(
        "--grid",
        action="append",
        default=[],
        metavar="NAME=V1,V2,...",
        help="a grid axis (repeat for more; see below)",
    )
    p.add_argument(
        "--seeds",
        type=int,
        default=1,
        metavar="N",
        help="run each combination with faults seeds 0..N-1 (default 1)",
    )
    p.add_argument(
        "--mode",
        choices=("sim", "run"),
        default="sim",
        help="sim: in-process simulation (default); run: the distributed runtime "
        "('platoon run --faults')",
    )
    p.add_argument(
        "--jobs",
        type=int,
        metavar="N",
        help="parallel runs (default: the number of cores for sim, 1 for run)",
    )
    p.add_argument(
        "--faults",
        metavar="BASE",
        help="base fault scenario (a shipped name from model/fault_plans or a path) the "
        "grid is composed with",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a scenario value for every run, e.g. --set duration=20",
    )
    p.add_argument("--out", help="output folder (default: runs/sweep-<name>-<timestamp>)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    return p


def _fail(message: str) -> int:
    print(f"platoon sweep: {message}", file=sys.stderr)
    return 2


def main(argv: Sequence[str] | None = None) -> int:
    """``platoon sweep``; returns the exit status (module docstring)."""
    return cmd_sweep(build_parser().parse_args(argv))


def cmd_sweep(args: argparse.Namespace) -> int:
    """``platoon sweep`` with parsed arguments (tools/cli.py)."""
    try:
        axes = parse_grid(args.grid)
    except GridError as err:
        return _fail(str(err))
    if args.seeds < 1:
        return _fail(f"--seeds: must be >= 1 (got {args.seeds})")
    if args.jobs is not None and args.jobs < 1:
        return _fail(f"--jobs: must be >= 1 (got {args.jobs})")
    user_keys = {s.partition("=")[0].strip() for s in args.set} | {a.name for a in axes}
    forced = "information.pattern" not in user_keys
    base = (STALE_TOLERANT, *args.set) if forced else tuple(args.set)
    try:
        scenario = load_scenario(args.scenario, base)
        for axis in axes:
            if axis.scenario_key:
                check_scenario_axis(args.scenario, base, axis)
        base_faults, faults_path = _base_faults(args)
    except (ScenarioError, GridError) as err:
        return _fail(str(err))
    seeds = list(range(args.seeds))
    out = Path(args.out) if args.out else default_out(f"sweep-{scenario.name}")
    jobs = build_jobs(args.scenario, axes, seeds, base, base_faults, args.mode, out)
    if (invalid := invalid_combination(jobs)) is not None:
        return _fail(invalid)
    n_jobs = min(args.jobs or ((os.cpu_count() or 1) if args.mode == "sim" else 1), len(jobs))
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.toml").write_text(scenario_to_toml(scenario))
    sweep = {
        "scenario": args.scenario,
        "mode": args.mode,
        "grid": {a.name: list(a.values) for a in axes},
        "seeds": seeds,
        "overrides": list(base),
        "pattern_set_by_sweep": forced,
        "faults": str(faults_path) if faults_path else None,
        "base_faults": faults_to_toml(base_faults),
        "jobs": n_jobs,
        "runs": len(jobs),
    }
    (out / "sweep.json").write_text(json.dumps(sweep, indent=2) + "\n")
    if not args.quiet:
        print(
            f"platoon sweep: {len(jobs)} runs ({len(jobs) // len(seeds)} combinations x "
            f"{len(seeds)} seeds) of {scenario.name}, {n_jobs} at a time -> {out}",
            file=sys.stderr,
        )
    rows = execute(jobs, n_jobs, args.quiet)
    return report(rows, axes, out, scenario.name)


def _base_faults(args: argparse.Namespace) -> tuple[Faults, Path | None]:
    """The ``--faults`` base file (NO_FAULTS without one) and its path; ScenarioError naming
    it if it does not load."""
    if not args.faults:
        return NO_FAULTS, None
    try:
        path = resolve_faults_path(args.faults)
        faults = load_faults(path)
    except ScenarioError as err:
        raise ScenarioError(f"--faults {args.faults}: {err}") from None
    if faults.processes and args.mode == "sim":
        print(
            f"platoon sweep: {len(faults.processes)} process fault(s) in "
            f"{path} are applied by --mode run only",
            file=sys.stderr,
        )
    return faults, path


def invalid_combination(jobs: Sequence[Job]) -> str | None:
    """Why a combination is not a valid faulty run (e.g. VNF-link faults on a chain pattern),
    or None when all are."""
    checked: set[tuple] = set()
    for job in jobs:
        key = (job.overrides, job.params)
        if key in checked:
            continue
        checked.add(key)
        try:
            make_context(load_scenario(job.scenario, job.overrides), job.faults)
        except ScenarioError as err:
            where = " ".join(f"{c}={v}" for c, v in job.params)
            return f"the run {where}: {err}"
    return None


def report(rows: list[dict[str, Any]], axes: Sequence[Axis], out: Path, name: str) -> int:
    """Write the results, the summary and the heatmaps, print the table; the exit status."""
    write_results(rows, out)
    table = summarize(rows, axes)
    write_csv(out / "summary.csv", table, list(table[0]) if table else [])
    plots = plot_heatmaps(rows, axes, out, name)
    print(format_table(table))
    failed = [r for r in rows if r.get("error")]
    n_div = sum(bool(r.get("diverged")) for r in rows)
    print(
        f"{len(rows)} runs, {n_div} diverged, {len(failed)} failed; results: "
        f"{out / 'results.csv'}, {out / 'results.parquet'}; heatmaps: "
        f"{', '.join(p.name for p in plots)}"
    )
    for r in failed[:5]:
        print(f"  run {r['run']} failed: {r['error']}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
