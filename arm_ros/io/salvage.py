"""Salvage the readable part of a damaged storage file (a recorder killed mid-write, a full disk, a
lost chunk or page).

rosbags needs an MCAP footer and an intact sqlite3 file; when opening one fails, these readers scan
the file from the start and keep every message up to the first damaged record (`io.storage.open_storage`
does this per file of a recording). They read the file only (sqlite3 opens it immutable), never repair
or touch it.
"""
from __future__ import annotations

import bisect
import sqlite3
from collections.abc import Collection, Iterator
from dataclasses import dataclass
from pathlib import Path

from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader
from rosbags.rosbag2.metadata import ReaderMetadata


@dataclass(frozen=True)
class Conn:
    """The part of a rosbags Connection that EpisodeReader uses."""

    id: int
    topic: str
    msgtype: str
    msgcount: int


class SalvagedBag:
    """In-memory messages of a damaged storage file: a `storage.StorageReader`, as rosbags' storage
    readers are, so a Recording reads it like any other of its files."""

    def __init__(self, connections: list[Conn], messages: list[tuple[int, int, bytes]], error: str) -> None:
        self.connections = connections
        self._messages = sorted(messages, key=lambda m: m[1])  # (conn id, log time, raw)
        self._times = [m[1] for m in self._messages]
        self.error = error
        start = self._times[0] if messages else 0
        end = self._times[-1] + 1 if messages else 0  # one past the last, as rosbags counts
        self.metadata = ReaderMetadata(end - start, start, end, len(messages), None, None, None, None)

    def messages(self, connections: Collection[Conn], start: int | None = None,
                 stop: int | None = None) -> Iterator[tuple[Conn, int, bytes]]:
        by_id = {c.id: c for c in connections}
        lo = 0 if start is None else bisect.bisect_left(self._times, start)
        hi = len(self._times) if stop is None else bisect.bisect_left(self._times, stop)
        for cid, t, raw in self._messages[lo:hi]:
            if cid in by_id:
                yield by_id[cid], t, raw

    def close(self) -> None:
        self._messages = []


def _with_counts(conns: dict[int, tuple[str, str]], messages: list[tuple[int, int, bytes]]) -> list[Conn]:
    counts: dict[int, int] = {}
    for cid, _, _ in messages:
        counts[cid] = counts.get(cid, 0) + 1
    return [Conn(cid, topic, msgtype, counts.get(cid, 0)) for cid, (topic, msgtype) in conns.items()]


def salvage_mcap(path: Path) -> SalvagedBag:
    """Every message before the first damaged record whose channel is declared anywhere before it: a
    channel whose chunk was lost may still be declared again in the summary section."""
    schemas: dict[int, str] = {}
    conns: dict[int, tuple[str, str]] = {}
    messages: list[tuple[int, int, bytes]] = []
    error = ""
    with path.open("rb") as f:
        try:
            for record in StreamReader(f, skip_magic=False).records:
                if isinstance(record, Schema):
                    schemas[record.id] = record.name
                elif isinstance(record, Channel):
                    conns[record.id] = (record.topic, schemas.get(record.schema_id, ""))
                elif isinstance(record, Message):
                    messages.append((record.channel_id, record.log_time, bytes(record.data)))
        except Exception as exc:  # the damaged record: everything before it is good
            error = f"{type(exc).__name__}: {exc}" if str(exc) else "the file ends mid-record"
    messages = [m for m in messages if m[0] in conns]
    return SalvagedBag(_with_counts(conns, messages), messages, error)


def salvage_sqlite3(path: Path) -> SalvagedBag:
    uri = f"file:{path}?mode=ro&immutable=1"
    messages: list[tuple[int, int, bytes]] = []
    conns: dict[int, tuple[str, str]] = {}
    error = ""
    try:
        with sqlite3.connect(uri, uri=True) as db:
            conns = {row[0]: (row[1], row[2]) for row in db.execute("SELECT id, name, type FROM topics")}
            for cid, t, raw in db.execute("SELECT topic_id, timestamp, data FROM messages ORDER BY id"):
                messages.append((cid, t, bytes(raw)))
    except sqlite3.DatabaseError as exc:
        error = f"sqlite3: {exc}"
    return SalvagedBag(_with_counts(conns, messages), messages, error)


def salvage_file(path: Path) -> SalvagedBag | None:
    """Salvage one .mcap or .db3 file; None when nothing readable is found."""
    bag = salvage_mcap(path) if path.suffix == ".mcap" else salvage_sqlite3(path)
    return bag if bag.metadata.message_count else None
