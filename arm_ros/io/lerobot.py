"""Episode lengths of a LeRobot dataset, to check an annotation's frames against the dataset it weights.

`arm annotate --dataset-episodes FILE` reads, in episode_index order, each episode's frame count from:
- a LeRobot v3 `meta/episodes` table: a .parquet file, or a folder of them (`meta/episodes/`, or the
  dataset root, whose `meta/episodes/chunk-*/file-*.parquet` are read), with `length` or
  `dataset_from_index`/`dataset_to_index`;
- a LeRobot v2 `meta/episodes.jsonl` (one object per line with `episode_index` and `length`);
- a CSV with a header naming a `length` column (and optionally `episode_index`).
"""
from __future__ import annotations

import csv
import json
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from arm_ros.core.errors import ArmError


def episode_lengths(path: str | Path) -> list[int]:
    """Frame count of every episode, ordered by episode_index (which must run 0..N-1)."""
    path = Path(path)
    if path.is_dir():
        rows = _folder_rows(path)
    elif path.suffix == ".parquet":
        rows = _parquet_rows(path)
    elif path.suffix == ".jsonl":
        rows = _jsonl_rows(path)
    elif path.suffix == ".csv":
        rows = _csv_rows(path)
    else:
        raise ArmError(f"{path}: not a LeRobot meta/episodes table (.parquet, folder, .jsonl) or a .csv of lengths")
    rows.sort()
    if [i for i, _ in rows] != list(range(len(rows))):
        raise ArmError(f"{path}: episode_index must run 0..{len(rows) - 1} without gaps or repeats")
    return [n for _, n in rows]


def _folder_rows(path: Path) -> list[tuple[int, int]]:
    """A dataset root, its meta/ folder or meta/episodes/ itself; a root's data/ parquet files are not read."""
    for folder in (path / "meta" / "episodes", path / "episodes"):
        if folder.is_dir() and any(folder.rglob("*.parquet")):
            return _folder_rows(folder)
    for jsonl in (path / "meta" / "episodes.jsonl", path / "episodes.jsonl"):
        if jsonl.is_file():
            return _jsonl_rows(jsonl)
    files = sorted(path.rglob("*.parquet"))
    if not files:
        raise ArmError(f"{path}: no meta/episodes parquet files or episodes.jsonl in this folder")
    return [row for f in files for row in _parquet_rows(f)]


def _parquet_rows(path: Path) -> list[tuple[int, int]]:
    try:
        table = pq.read_table(path).to_pydict()
    except (OSError, pa.ArrowException) as exc:
        raise ArmError(f"{path}: cannot read parquet ({exc})") from None
    if "length" not in table and {"dataset_from_index", "dataset_to_index"} <= set(table):
        table["length"] = [b - a for a, b in zip(table["dataset_from_index"], table["dataset_to_index"])]
    return _rows(path, table)


def _jsonl_rows(path: Path) -> list[tuple[int, int]]:
    try:
        records = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
        table = {key: [r[key] for r in records] for key in ("episode_index", "length")}
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ArmError(f"{path}: not a LeRobot episodes.jsonl ({type(exc).__name__}: {exc})") from None
    return _rows(path, table)


def _csv_rows(path: Path) -> list[tuple[int, int]]:
    try:
        with path.open(newline="") as f:
            records = list(csv.DictReader(f))
    except (OSError, csv.Error) as exc:
        raise ArmError(f"{path}: cannot read CSV ({exc})") from None
    keys = set(records[0]) if records else set()
    table = {key: [r[key] for r in records] for key in ("episode_index", "length") if key in keys}
    return _rows(path, table)


def _rows(path: Path, table: dict) -> list[tuple[int, int]]:
    """(episode_index, length) pairs; episode_index defaults to the row order."""
    if "length" not in table:
        raise ArmError(f"{path}: no 'length' column (has: {', '.join(sorted(table)) or 'nothing'})")
    index = table.get("episode_index", range(len(table["length"])))
    try:
        rows = [(int(i), int(n)) for i, n in zip(index, table["length"])]
    except (TypeError, ValueError) as exc:
        raise ArmError(f"{path}: episode_index and length must be integers ({exc})") from None
    if any(n < 0 for _, n in rows):
        raise ArmError(f"{path}: negative episode length")
    return rows
