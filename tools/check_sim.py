"""The check of a distributed run against the in-process simulation (``platoon run
--check-against-sim``): tools.simulation.run on the same resolved scenario and link faults, and
every recorded state of every UAV and VNF compared at every tick (``compare_recordings``). The
result goes into metrics.json as ``check_against_sim`` and passes when the largest absolute
difference is at most ``CHECK_TOLERANCE``."""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any

import numpy as np
from platoon.model.faults import NO_FAULTS
from platoon.model.states import AirframeState, VnfState
from platoon.tools.runfolder import require_complete, update_json, write_json
from platoon.tools.simulation import run as simulate
from platoon.tools.timeseries import read_timeseries

log = logging.getLogger("platoon.check_sim")

CHECK_TOLERANCE = 1e-9
# the VNF and airframe states as tools.recording.Recording names them: vnf_p .., uav_f_t
STATE_FIELDS = tuple(f"vnf_{f}" for f in VnfState.__slots__) + tuple(
    f"uav_{f}" for f in AirframeState.__slots__
)
OTHER_FIELDS = (
    "f_t_dot", "omega_B", "v_air", "v_body", "h", "e", "v_side", "alpha", "beta", "airspeed",
)  # fmt: skip


def compare_recordings(dist, ref, tolerance: float = CHECK_TOLERANCE) -> dict[str, Any]:
    """Max abs difference of every state of every UAV and VNF at every recorded tick between a
    distributed recording and the in-process one (both tools.recording.Recording).

    ``max_abs_diff`` is over STATE_FIELDS (VNF and airframe states); ``fields`` has each field's
    own maximum, the commands and derived signals included. Passes when both have the same ticks
    and ``max_abs_diff <= tolerance``.
    """
    same_ticks = dist.n_rows == ref.n_rows and bool(np.array_equal(dist.tick, ref.tick))
    n = min(dist.n_rows, ref.n_rows)
    per_field: dict[str, float] = {}
    worst_tick: dict[str, int] = {}
    for name in STATE_FIELDS + OTHER_FIELDS:
        a = np.asarray(getattr(dist, name))[:n]
        b = np.asarray(getattr(ref, name))[:n]
        if a.shape != b.shape:
            per_field[name] = float("inf")
            continue
        d = np.abs(a - b)
        d = np.where(np.isnan(a) & np.isnan(b), 0.0, d)
        d = np.where(np.isnan(d), np.inf, d)
        per_field[name] = float(d.max()) if d.size else 0.0
        if d.size:
            worst_tick[name] = int(np.asarray(dist.tick)[np.unravel_index(d.argmax(), d.shape)[0]])
    state_max = max(per_field[f] for f in STATE_FIELDS)
    worst = max(STATE_FIELDS, key=lambda f: per_field[f])
    return {
        "max_abs_diff": state_max,
        "tolerance": tolerance,
        "passed": bool(same_ticks and state_max <= tolerance),
        "ticks_compared": int(n),
        "ticks_distributed": int(dist.n_rows),
        "ticks_simulation": int(ref.n_rows),
        "worst_field": worst,
        "worst_tick": worst_tick.get(worst),
        "max_abs_diff_all_fields": max(per_field.values()),
        "fields": per_field,
    }


def check_against_sim(out: Path, scenario, faults=None) -> dict[str, Any]:
    """Run the in-process simulation of ``scenario`` (with the same link ``faults``) and compare
    it with the run folder's time series; stores the result in metrics.json
    (``check_against_sim``) and returns it. Process faults have no simulated counterpart."""
    require_complete(out, what="--check-against-sim", warn=log.warning)
    dist = read_timeseries(out / "timeseries.parquet")
    t0 = time.perf_counter()
    ref = simulate(
        scenario, record=True, stop_on_divergence=False, faults=faults or NO_FAULTS
    ).recording
    result = compare_recordings(dist, ref)
    result["simulation_wall_s"] = round(time.perf_counter() - t0, 3)
    safe = _json_safe(result)
    if (out / "metrics.json").exists():
        update_json(out, "metrics.json", lambda m: m.update(check_against_sim=safe))
    else:
        write_json(out / "metrics.json", {"check_against_sim": safe})
    return result


def _json_safe(x):
    if isinstance(x, dict):
        return {k: _json_safe(v) for k, v in x.items()}
    if isinstance(x, float) and not np.isfinite(x):
        return None
    return x
