"""One storage file of a recording: which files are storage, opening one (salvaged up to its damage),
its time span, and undoing rosbag2's zstd compression per file or per message.

`discover` (which files form a recording), `recording` (the files read as one) and `reindex` (the
metadata.yaml a recording lacks) all stand on this module, so none of them imports another's internals.
`StorageReader` names the interface every reader here has, as rosbags' `ReaderProtocol` does for its
storage plugins: rosbags' MCAP and sqlite3 readers, `SalvagedBag` (a damaged file) and `Recording`
(all of a recording's files as one), so a Recording reads its files the way EpisodeReader reads it.
"""
from __future__ import annotations

import shutil
import sys
from collections.abc import Collection, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol, runtime_checkable

from rosbags.interfaces import Connection
from rosbags.rosbag2.metadata import ReaderMetadata
from rosbags.rosbag2.storage_sqlite3 import Sqlite3Reader

from arm_ros.core.errors import BagError
from arm_ros.core.time import NS, seconds
from arm_ros.io.mcap_chunks import ChunkedMcapReader
from arm_ros.io.salvage import Conn, salvage_file

if sys.version_info >= (3, 14):
    from compression import zstd
else:
    from backports import zstd

STORAGE_READERS = {".mcap": ChunkedMcapReader, ".db3": Sqlite3Reader}
STORAGE_SUFFIXES = tuple(STORAGE_READERS)
COMPRESSED_SUFFIXES = tuple(f"{suffix}.zstd" for suffix in STORAGE_SUFFIXES)
ZSTD_MAGIC = b"\x28\xb5\x2f\xfd"  # a zstd frame; CDR starts with 00 00 or 00 01, so this never clashes


@runtime_checkable
class StorageReader(Protocol):
    """What a Recording reads each of its files through, and what EpisodeReader, the player and the
    fragment cutter read a Recording through: connections, the time range and count, messages, close."""

    @property
    def connections(self) -> Sequence[Connection | Conn]:
        ...

    @property
    def metadata(self) -> ReaderMetadata:
        """The time range (start_time, end_time: one past the last message) and message_count."""
        ...

    def messages(self, connections: Collection[Connection | Conn], start: int | None = None,
                 stop: int | None = None) -> Iterator[tuple[Connection | Conn, int, bytes | memoryview]]:
        """(connection, log time, CDR bytes) of `connections` in [start, stop), in time order."""
        ...

    def close(self) -> None:
        ...


@dataclass
class Part:
    """One storage file of a recording: its reader and how its channels map onto the recording's."""

    path: Path
    storage: StorageReader
    conn_of: dict[int, Conn] = field(default_factory=dict)  # storage channel id -> recording connection

    @property
    def start_ns(self) -> int:
        return self.storage.metadata.start_time

    @property
    def stop_ns(self) -> int:
        """One past the last message, as rosbags counts."""
        return self.storage.metadata.end_time

    @property
    def message_count(self) -> int:
        return self.storage.metadata.message_count


def one_line(exc: BaseException, path: Path) -> str:
    """An exception's text on one line without `path` (the caller's message names it once)."""
    text = str(exc).replace(repr(str(path)), "").replace(str(path), "")
    text = " ".join(text.split()).replace(" :", ":").replace(" .", ".")
    return text or type(exc).__name__


def open_storage(path: Path) -> tuple[StorageReader, str | None]:
    """A storage file's reader, and a damage note when only its readable part could be salvaged."""
    if path.suffix not in STORAGE_READERS:
        raise BagError(f"{path}: not a .mcap or .db3 storage file")
    try:
        storage = STORAGE_READERS[path.suffix](path)
        storage.open()
        return storage, None
    except Exception as exc:  # rosbags, apsw and the decompressors raise several types for damaged files
        problem = one_line(exc, path)
    salvaged = salvage_file(path)
    if salvaged is None:
        raise BagError(f"{path}: cannot open bag: {problem}")
    first, last = salvaged.metadata.start_time, salvaged.metadata.end_time - 1
    return salvaged, (f"{path}: damaged ({problem}; {salvaged.error or 'no index'}); the episode is cut to the "
                      f"{(last - first) / NS:.1f} s that can be read: {salvaged.metadata.message_count} messages "
                      f"from {seconds(first)} to {seconds(last)}")


def file_span(path: Path) -> tuple[int, int] | None:
    """(first, one past the last) message time of a storage file; None when it holds no readable message."""
    try:
        storage, _ = open_storage(path)
    except BagError:
        return None
    try:
        part = Part(path, storage)
        return (part.start_ns, part.stop_ns) if part.message_count else None
    finally:
        storage.close()


def decompress_to(path: Path, directory: Path) -> Path:
    """A zstd-compressed storage file decompressed into `directory` (named without `.zstd`)."""
    dest = directory / path.name.removesuffix(".zstd")
    try:
        with path.open("rb") as src, zstd.open(src, "rb") as z, dest.open("wb") as f:
            shutil.copyfileobj(z, f)
    except (OSError, zstd.ZstdError, EOFError) as exc:
        raise BagError(f"{path}: cannot decompress (zstd): {one_line(exc, path)}") from None
    return dest


def uncompressed(raw: bytes) -> bytes:
    """A message's CDR bytes: rosbag2's per-message zstd undone (recognised by the frame's magic, so it
    needs no metadata). A frame that does not decompress is passed on as it is: it then fails to
    deserialize like any other damaged message, which skips its tick, instead of ending the episode."""
    if raw[:4] != ZSTD_MAGIC:
        return raw
    try:
        return zstd.decompress(raw)
    except zstd.ZstdError:
        return raw
