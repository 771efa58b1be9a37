"""The columnar time-series file of a run (Parquet, via pyarrow).

One row per (recorded tick, UAV), tick-major: rows r*N .. r*N+N-1 are the N UAVs of recorded
tick r. Columns, in order:

    tick (int64), t [s], uav (int32, 1-based; 1 is the leader),
    then each per-UAV field of ``tools.recording.Recording`` flattened into float64 columns:
    a scalar field ``x`` is column ``x``, a vector ``x`` is ``x_0, x_1, x_2``, a matrix ``X`` is
    ``X_00, X_01, .., X_22`` (row-major, ``X_ij`` = X[i, j]),
    with two derived columns: ``h_norm`` after ``h_0..2`` and ``e_norm`` after ``e_0..2``.

``h`` of row (tick, UAV j) is the link (j-1) -> j that ends at UAV j, in {O} [m]; NaN for UAV 1,
which has no predecessor. Units and frames are those of ``Recording``'s docstring. File-level
metadata: ``platoon.schema_version``, ``platoon.n_uavs``.

``read_timeseries`` inverts ``write_timeseries`` bit for bit (the derived columns are dropped).
"""

from __future__ import annotations

import os
from itertools import product

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from platoon.tools.recording import Recording

SCHEMA_VERSION = 2  # 2: v_air, v_body; v_side air-relative
_META_VERSION = b"platoon.schema_version"
_META_N_UAVS = b"platoon.n_uavs"
_INDEX_FIELDS = ("tick", "t")
# plain encoding for the float state: it does not dictionary-encode, and trying costs time
_WRITE_OPTIONS = {"use_dictionary": ["tick", "uav"], "compression": "snappy"}


def _suffixes(component_shape: tuple[int, ...]) -> list[str]:
    """Column-name suffixes of one entry: () -> [''], (3,) -> ['_0', ..], (3, 3) -> ['_00', ..]."""
    if not component_shape:
        return [""]
    return ["_" + "".join(map(str, idx)) for idx in product(*(range(d) for d in component_shape))]


def _layout(n_uavs: int) -> list[tuple[str, tuple[int, ...], list[str]]]:
    """(field, component shape, column names) of each per-UAV field, in column order."""
    specs = Recording.field_specs(n_uavs)
    out = []
    for name, (trailing, _) in specs.items():
        if name in _INDEX_FIELDS:
            continue
        component = trailing[1:]  # drop the UAV (or link) axis
        out.append((name, component, [name + s for s in _suffixes(component)]))
    return out


def column_names(n_uavs: int) -> list[str]:
    """All column names of the file, in order (including the derived ``h_norm``, ``e_norm``)."""
    names = ["tick", "t", "uav"]
    for name, _, cols in _layout(n_uavs):
        names += cols
        if name in ("h", "e"):
            names.append(f"{name}_norm")
    return names


def write_timeseries(path: str | os.PathLike, rec: Recording) -> None:
    """Write ``rec`` to a Parquet file at ``path``, one row per (tick, UAV), T' * N rows."""
    pq.write_table(_table(rec), path, **_WRITE_OPTIONS)
    # (a run folder writes it through tools/runfolder.write_with: a temporary name, renamed)


class TimeseriesWriter:
    """``write_timeseries`` in row groups: ``write(rec)`` appends the rows of a Recording of
    the following ticks (a segment of a long run, tools/segmented.py), ``close()`` ends the
    file; ``read_timeseries`` reads the whole file back as one Recording."""

    def __init__(self, path: str | os.PathLike, n_uavs: int) -> None:
        self.path, self.n = path, n_uavs
        self._writer: pq.ParquetWriter | None = None

    def write(self, rec: Recording) -> None:
        if rec.n_uavs != self.n:
            raise ValueError(f"{self.path}: a recording of {rec.n_uavs} UAVs, not {self.n}")
        table = _table(rec)
        if self._writer is None:
            self._writer = pq.ParquetWriter(self.path, table.schema, **_WRITE_OPTIONS)
        self._writer.write_table(table)

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None


def _table(rec: Recording) -> pa.Table:
    """The rows of ``rec`` as a table of the file's schema (module docstring)."""
    n_rows, n = rec.n_rows, rec.n_uavs
    rows = n_rows * n
    f64 = pa.float64()
    arrays: list[pa.Array] = [
        pa.array(np.repeat(rec.tick, n), pa.int64()),
        pa.array(np.repeat(rec.t, n), f64),
        pa.array(np.tile(np.arange(1, n + 1, dtype=np.int32), n_rows), pa.int32()),
    ]
    for name, _, cols in _layout(n):
        a = getattr(rec, name)
        if name == "h":
            # Row (tick, UAV j) holds the link (j-1) -> j; UAV 1 has none.
            per_uav = np.full((n_rows, n, 3), np.nan)
            per_uav[:, 1:] = a
            a = per_uav
        flat = a.reshape(rows, len(cols))
        arrays += [pa.array(np.ascontiguousarray(flat[:, k]), f64) for k in range(len(cols))]
        if name in ("h", "e"):
            arrays.append(pa.array(np.sqrt(np.einsum("ij,ij->i", flat, flat)), f64))
    meta = {_META_VERSION: str(SCHEMA_VERSION).encode(), _META_N_UAVS: str(n).encode()}
    return pa.Table.from_arrays(arrays, names=column_names(n)).replace_schema_metadata(meta)


def read_timeseries(path: str | os.PathLike) -> Recording:
    """Read a file written by ``write_timeseries`` back into the same ``Recording``."""
    try:
        table = pq.read_table(path)
    except (OSError, pa.ArrowException) as err:  # truncated, not Parquet, unreadable
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise ValueError(f"{path}: not a readable Parquet time series ({first})") from None
    meta = table.schema.metadata or {}
    if meta.get(_META_VERSION) != str(SCHEMA_VERSION).encode():
        raise ValueError(
            f"{path}: not a platoon time-series file of schema version {SCHEMA_VERSION} "
            f"(found {meta.get(_META_VERSION)!r})"
        )
    try:
        n = int(meta[_META_N_UAVS])
    except (KeyError, ValueError):
        raise ValueError(f"{path}: metadata platoon.n_uavs missing or not an integer") from None
    expected = column_names(n)
    if table.column_names != expected:
        raise ValueError(f"{path}: columns {table.column_names} differ from the schema {expected}")
    rows = table.num_rows
    if rows % n:
        raise ValueError(f"{path}: {rows} rows is not a multiple of n_uavs = {n}")
    n_rows = rows // n

    def col(name: str) -> np.ndarray:
        return table.column(name).to_numpy()

    uav = col("uav").reshape(n_rows, n)
    tick = col("tick").reshape(n_rows, n)
    t = col("t").reshape(n_rows, n)
    if not (uav == np.arange(1, n + 1)).all():
        raise ValueError(f"{path}: rows are not tick-major with UAVs 1..{n}")
    if not ((tick == tick[:, :1]).all() and (t.view(np.int64) == t[:, :1].view(np.int64)).all()):
        raise ValueError(f"{path}: tick or t differs between the UAVs of one row")

    fields = {"tick": tick[:, 0].astype(np.int64), "t": np.ascontiguousarray(t[:, 0])}
    for name, component, cols in _layout(n):
        flat = np.column_stack([col(c) for c in cols]) if cols else np.empty((rows, 0))
        a = flat.reshape(n_rows, n, *component)
        if name == "h":
            a = a[:, 1:]
        fields[name] = np.ascontiguousarray(a, dtype=np.float64)
    return Recording(**fields)
