"""Parquet tables (pyarrow), written atomically with an explicit schema so column types never drift."""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from arm_ros.core.atomic import atomic_path


def write_table(path: str | Path, columns: Mapping[str, Sequence], schema: pa.Schema) -> Path:
    """Write `columns` (name -> values) as Parquet at `path` with `schema`; return the path."""
    missing = set(schema.names) - set(columns)
    if missing:
        raise ValueError(f"{path}: columns {sorted(missing)} missing")
    table = pa.table({name: pa.array(columns[name], type=schema.field(name).type) for name in schema.names},
                     schema=schema)
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp)
    return Path(path)

