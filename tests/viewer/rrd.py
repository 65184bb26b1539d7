"""Reading an .rrd back into one pyarrow table per entity (rerun's chunk reader)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
from rerun.chunk import RrdReader


def read_rrd(path: str | Path) -> dict[str, pa.Table]:
    """Entity path (without the leading '/') -> all its rows, ordered by ``log_time``."""
    batches: dict[str, list[pa.RecordBatch]] = {}
    for chunk in RrdReader(path).stream().collect().stream():
        if chunk.is_empty:
            continue
        batches.setdefault(chunk.entity_path.lstrip("/"), []).append(chunk.to_record_batch())
    tables = {}
    for entity, bs in batches.items():
        table = pa.concat_tables(
            [pa.Table.from_batches([b]) for b in bs], promote_options="permissive"
        )
        if "log_time" in table.column_names:
            table = table.sort_by("log_time")
        tables[entity] = table
    return tables


def times_ns(table: pa.Table, timeline: str = "capture_time") -> list[int]:
    return table.column(timeline).cast(pa.int64()).to_pylist()


def values(table: pa.Table, column: str) -> list[np.ndarray]:
    """Each row's component batch of ``column`` (e.g. ``Points3D:positions``) as an array."""
    return [np.asarray(row) for row in table.column(column).to_pylist()]
