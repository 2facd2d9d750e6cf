"""One recording read as one time-ordered message stream, whatever shape its files are in.

A recording is a rosbag2 directory (metadata.yaml plus one or more split files, zstd per file or
per message), a directory whose metadata.yaml is missing (a killed recorder: its split files are
found by name or by chained time ranges, see `discover.recording_files`), or one .mcap/.db3 file.
Connections are matched across files by topic and type, never by the QoS profiles metadata.yaml
records: C++ rosbag2 and other writers store them differently there and in the files' own channel
records, and a mismatch must not hide messages. What metadata.yaml says that the files contradict
becomes a warning; a file whose index or tail is damaged is salvaged up to the damage (each file is
opened by `io.storage`). The input files are only read (compressed files are decompressed into a
temporary directory).
"""
from __future__ import annotations

import heapq
import tempfile
from collections.abc import Collection, Iterator
from dataclasses import dataclass
from pathlib import Path, PurePath

import yaml
from rosbags.rosbag2.metadata import ReaderMetadata, parse_qos

from arm_ros.core.errors import ArmError, BagError
from arm_ros.core.time import seconds
from arm_ros.io.discover import METADATA, compressed_files, recording_files, reindex_hint
from arm_ros.io.salvage import Conn
from arm_ros.io.storage import STORAGE_SUFFIXES, Part, decompress_to, one_line, open_storage, uncompressed


class BagDamage(BagError):
    """A storage file became unreadable while its messages were being read (names file and time)."""


@dataclass
class Metadata:
    """What a rosbag2 metadata.yaml says about a recording (the parts this reader uses or checks)."""

    files: list[str]
    compression_mode: str  # "", "file" or "message"
    topics: dict[tuple[str, str], tuple[int, list]]  # (topic, type) -> (message count, offered QoS)


def read_metadata(path: Path) -> Metadata:
    """Parse DIR/metadata.yaml; BagError naming the file and the key when it is not rosbag2 metadata."""
    meta_path = path / METADATA
    try:
        info = yaml.safe_load(meta_path.read_text())["rosbag2_bagfile_information"]
        if not isinstance(info["relative_file_paths"], list):
            raise TypeError("relative_file_paths is not a list")
        files = [PurePath(str(x)).name for x in info["relative_file_paths"]]
        mode = str(info.get("compression_mode") or "").lower()
        fmt = str(info.get("compression_format") or "").lower()
        topics = {(str(t["topic_metadata"]["name"]), str(t["topic_metadata"]["type"])):
                  (int(t["message_count"]), parse_qos(t["topic_metadata"].get("offered_qos_profiles") or []))
                  for t in info.get("topics_with_message_count") or []}
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as exc:
        raise BagError(f"{meta_path}: cannot read ({one_line(exc, meta_path)}); {reindex_hint(path)}") from None
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise BagError(f"{meta_path}: not rosbag2 metadata ({type(exc).__name__}: {exc}); {reindex_hint(path)}") \
            from None
    if mode not in ("", "none", "file", "message") or (mode in ("file", "message") and fmt != "zstd"):
        raise BagError(f"{meta_path}: compression {mode!r}/{fmt!r} is not supported (zstd per file or per message)")
    return Metadata(files, "" if mode == "none" else mode, topics)


class Recording:
    """The messages of a recording's storage files in one time order: a `storage.StorageReader` over
    all of them, which EpisodeReader, the player and the fragment cutter read.

    `warnings` are what metadata.yaml and the files disagree on; `notices` what changes the episode a
    user gets (a file cut by damage, files grouped into one recording without metadata.yaml).
    """

    def __init__(self, path: Path, files: list[Path], yaml_meta: Metadata | None, notices: list[str]) -> None:
        self.path = path
        self.warnings: list[str] = []
        self.notices = list(notices)
        self.cut = False  # a file was salvaged up to its damage
        self.parts: list[Part] = []
        self._tmp: tempfile.TemporaryDirectory | None = None
        try:
            for file in self._storage_paths(files, yaml_meta):
                storage, note = open_storage(file)
                self.parts.append(Part(file, storage))
                if note:
                    self.notices.append(note)
                    self.cut = True
        except BaseException:
            self.close()
            raise
        self.connections = self._unify()
        if yaml_meta is not None:
            self._check_metadata(yaml_meta)

    def _storage_paths(self, files: list[Path], yaml_meta: Metadata | None) -> list[Path]:
        """The files to open: per-file zstd compression is undone into a temporary directory."""
        if yaml_meta is None or yaml_meta.compression_mode != "file":
            return files
        self._tmp = tempfile.TemporaryDirectory(prefix="arm_ros_zstd_")
        return [decompress_to(file, Path(self._tmp.name)) for file in files]

    def _unify(self) -> list[Conn]:
        """One connection per (topic, type) over all files, its count summed over them."""
        keyed: dict[tuple[str, str], Conn] = {}
        for part in self.parts:
            for c in part.storage.connections:
                key = (c.topic, c.msgtype)
                old = keyed.get(key, Conn(len(keyed) + 1, c.topic, c.msgtype, 0))
                keyed[key] = Conn(old.id, c.topic, c.msgtype, old.msgcount + c.msgcount)
        for part in self.parts:
            part.conn_of = {c.id: keyed[(c.topic, c.msgtype)] for c in part.storage.connections}
        return list(keyed.values())

    def _check_metadata(self, yaml_meta: Metadata) -> None:
        """Say what metadata.yaml claims that the files contradict; the files win. Counts are not
        compared when a file was cut (its notice says so already)."""
        meta_path = self.path / METADATA
        by_key = {(c.topic, c.msgtype): c for c in self.connections}
        counts, qos_differs = [], []
        for (topic, msgtype), (count, qos) in yaml_meta.topics.items():
            conn = by_key.get((topic, msgtype))
            if conn is None:
                if count:
                    self.warnings.append(f"{meta_path}: lists {topic} [{msgtype}] with {count} messages; "
                                         "the files have no such channel")
                continue
            if conn.msgcount != count and not self.cut:
                counts.append(f"{topic} {count} (the files: {conn.msgcount})")
            if qos and self._file_qos(topic, msgtype) not in ([], qos):
                qos_differs.append(topic)
        if counts:
            self.warnings.append(f"{meta_path}: wrong message counts: {', '.join(counts)}; reading the files")
        if qos_differs:
            which = f"all {len(qos_differs)} topics" if len(qos_differs) == len(yaml_meta.topics) > 1 else \
                ", ".join(qos_differs)
            self.warnings.append(f"{meta_path}: the offered QoS profiles of {which} differ from the files' "
                                 "channel records; read by topic and type")

    def _file_qos(self, topic: str, msgtype: str) -> list:
        """The offered QoS profiles the files' channel records give a topic ([] when they give none)."""
        for part in self.parts:
            for c in part.storage.connections:
                ext = getattr(c, "ext", None)  # salvaged files carry no channel extensions
                if (c.topic, c.msgtype) == (topic, msgtype) and ext is not None and ext.offered_qos_profiles:
                    return ext.offered_qos_profiles
        return []

    # -- the StorageReader interface ------------------------------------------------------------
    @property
    def metadata(self) -> ReaderMetadata:
        """The time range over the files that hold messages (end_time: one past the last) and the count."""
        timed = [p for p in self.parts if p.message_count]
        start = min((p.start_ns for p in timed), default=0)
        end = max((p.stop_ns for p in timed), default=0)
        return ReaderMetadata(end - start, start, end, sum(p.message_count for p in self.parts), None, None, None,
                              None)

    def messages(self, connections: Collection[Conn] = (), start: int | None = None,
                 stop: int | None = None) -> Iterator[tuple[Conn, int, bytes]]:
        """(connection, log time, CDR bytes) of the given connections (default: all) in [start, stop),
        in time order."""
        wanted = {c.id for c in connections or self.connections}
        streams = []
        for part in self.parts:
            if not part.message_count or (start is not None and part.stop_ns <= start) or (
                    stop is not None and part.start_ns >= stop):
                continue
            own = [c for c in part.storage.connections if part.conn_of[c.id].id in wanted]
            if own:
                streams.append(self._part_messages(part, own, start, stop))
        yield from heapq.merge(*streams, key=lambda m: m[1])

    def _part_messages(self, part: Part, own: list, start: int | None, stop: int | None
                       ) -> Iterator[tuple[Conn, int, bytes]]:
        last = start
        try:
            for conn, t_ns, raw in part.storage.messages(own, start, stop):
                last = t_ns
                yield part.conn_of[conn.id], t_ns, uncompressed(bytes(raw))
        except ArmError:
            raise
        except Exception as exc:  # a damaged chunk or page: rosbags, apsw, lz4 and zstd raise their own types
            where = seconds(last) if last is not None else "its start"
            raise BagDamage(f"{part.path}: unreadable after {where} ({one_line(exc, part.path)})") from None

    def __enter__(self) -> Recording:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        for part in self.parts:
            part.storage.close()
        self.parts = []
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None


def open_recording(path: str | Path) -> Recording:
    """Open a bag directory or storage file as one Recording; BagError (one line, naming the file) if it
    cannot be read at all."""
    path = Path(path)
    if path.is_file():
        if path.suffix not in STORAGE_SUFFIXES:
            raise BagError(f"{path}: not a bag (expected a rosbag2 directory, a .mcap or a .db3 file)")
        return Recording(path, [path], None, [])
    if not path.is_dir():
        raise BagError(f"{path}: no such file or directory")
    if not (path / METADATA).is_file():
        return _without_metadata(path)
    yaml_meta = read_metadata(path)
    files = [path / name for name in yaml_meta.files]
    missing = [f.name for f in files if not f.is_file()]
    if missing:
        present = ", ".join(sorted(p.name for p in path.iterdir() if p.name != METADATA)) or "nothing"
        raise BagError(f"{path / METADATA}: lists {', '.join(missing)}, which {'is' if len(missing) == 1 else 'are'} "
                       f"missing (the directory holds: {present})")
    if not files:
        raise BagError(f"{path / METADATA}: lists no storage files")
    return Recording(path, files, yaml_meta, [])


def _without_metadata(path: Path) -> Recording:
    files = recording_files(path)
    if not files:
        packed = compressed_files(path)
        if packed:
            raise BagError(f"{path}: {METADATA} is missing, and the zstd-compressed files "
                           f"({', '.join(p.name for p in packed)}) cannot be read without it; {reindex_hint(path)}")
        raise BagError(f"{path}: no .mcap or .db3 file and no {METADATA}")
    note = (f"{path}: no {METADATA} (a killed recorder?): reading {len(files)} files as one recording: "
            f"{', '.join(p.name for p in files)}" if len(files) > 1 else
            f"{path}: no {METADATA} (a killed recorder?): reading {files[0].name}")
    return Recording(path, files, None, [note])
