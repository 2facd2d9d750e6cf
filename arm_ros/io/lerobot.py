"""The episodes of a LeRobot dataset, to check an annotation's frames against the dataset it weights.

`arm annotate --dataset-episodes FILE` reads, in episode_index order, each episode's frame count and, where
the table has them, its global `index` range (`dataset_from_index`/`dataset_to_index`: what LeRobot's RA-BC
looks weights up by) from:
- a LeRobot v3 `meta/episodes` table: a .parquet file, or a folder of them (`meta/episodes/`, or the
  dataset root, whose `meta/episodes/chunk-*/file-*.parquet` are read), with `length` or
  `dataset_from_index`/`dataset_to_index`;
- a LeRobot v2 `meta/episodes.jsonl` (one object per line with `episode_index` and `length`);
- a CSV with a header naming a `length` column (and optionally `episode_index`).
The dataset's frame rate is read from `meta/info.json` when FILE is in (or is) a dataset with one.
"""
from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import NamedTuple

import pyarrow as pa
import pyarrow.parquet as pq

from arm_ros.core.errors import ArmError

_RANGE = ("dataset_from_index", "dataset_to_index")  # an episode's global index range in a v3 episodes table


class DatasetEpisode(NamedTuple):
    """One episode of a dataset: its frame count and, when the table records it, its global index range."""

    length: int
    index_from: int | None = None  # dataset_from_index
    index_to: int | None = None  # dataset_to_index (exclusive)


def episode_lengths(path: str | Path) -> list[int]:
    """Frame count of every episode, ordered by episode_index (which must run 0..N-1)."""
    return [e.length for e in dataset_episodes(path)]


def dataset_episodes(path: str | Path) -> list[DatasetEpisode]:
    """Every episode, ordered by episode_index (which must run 0..N-1)."""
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
    return [e for _, e in rows]


def dataset_info(path: str | Path) -> Path | None:
    """The meta/info.json of the dataset that `path` (its root, meta/, meta/episodes/ or a file in them) is
    part of; None for a table outside a dataset (a CSV of lengths)."""
    path = Path(path)
    candidates = [path / "meta" / "info.json", path / "info.json"] if path.is_dir() else []
    candidates += [p / "info.json" for p in path.parents if p.name == "meta"]
    return next((c for c in candidates if c.is_file()), None)


def dataset_fps(path: str | Path) -> tuple[Path, float] | None:
    """(info.json, fps) of the dataset `path` is part of, or None when it has no info.json."""
    info = dataset_info(path)
    if info is None:
        return None
    try:
        fps = float(json.loads(info.read_text())["fps"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ArmError(f"{info}: no fps in this LeRobot info.json ({type(exc).__name__}: {exc})") from None
    return info, fps


def _folder_rows(path: Path) -> list[tuple[int, DatasetEpisode]]:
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


def _parquet_rows(path: Path) -> list[tuple[int, DatasetEpisode]]:
    try:
        table = pq.read_table(path, columns=_present(path, ("episode_index", "length", *_RANGE))).to_pydict()
    except (OSError, pa.ArrowException) as exc:
        raise ArmError(f"{path}: cannot read parquet ({exc})") from None
    if "length" not in table and {"dataset_from_index", "dataset_to_index"} <= set(table):
        table["length"] = [b - a for a, b in zip(table["dataset_from_index"], table["dataset_to_index"])]
    return _rows(path, table)


def _jsonl_rows(path: Path) -> list[tuple[int, DatasetEpisode]]:
    try:
        records = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
        table = {key: [r[key] for r in records] for key in ("episode_index", "length")}
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ArmError(f"{path}: not a LeRobot episodes.jsonl ({type(exc).__name__}: {exc})") from None
    return _rows(path, table)


def _csv_rows(path: Path) -> list[tuple[int, DatasetEpisode]]:
    try:
        with path.open(newline="") as f:
            records = list(csv.DictReader(f))
    except (OSError, csv.Error) as exc:
        raise ArmError(f"{path}: cannot read CSV ({exc})") from None
    keys = set(records[0]) if records else set()
    table = {key: [r[key] for r in records] for key in ("episode_index", "length", *_RANGE) if key in keys}
    return _rows(path, table)


def _present(path: Path, columns: tuple[str, ...]) -> list[str]:
    """Those of `columns` the parquet file has (a v3 episodes table also holds stats and tasks, unread)."""
    try:
        names = pq.read_schema(path).names
    except (OSError, pa.ArrowException) as exc:
        raise ArmError(f"{path}: cannot read parquet ({exc})") from None
    return [c for c in columns if c in names]


def _rows(path: Path, table: dict) -> list[tuple[int, DatasetEpisode]]:
    """(episode_index, episode) pairs; episode_index defaults to the row order."""
    if "length" not in table:
        raise ArmError(f"{path}: no 'length' column (has: {', '.join(sorted(table)) or 'nothing'})")
    n = len(table["length"])
    index = table.get("episode_index", range(n))
    starts, ends = (table.get(key, [None] * n) for key in _RANGE)
    try:
        rows = [(int(i), DatasetEpisode(int(k), _int(a), _int(b)))
                for i, k, a, b in zip(index, table["length"], starts, ends)]
    except (TypeError, ValueError) as exc:
        raise ArmError(f"{path}: episode_index, length and index ranges must be integers ({exc})") from None
    if any(e.length < 0 for _, e in rows):
        raise ArmError(f"{path}: negative episode length")
    return rows


def _int(value) -> int | None:
    return None if value is None else int(value)
