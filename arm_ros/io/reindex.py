"""`arm reindex`: the metadata.yaml a recording lacks (a killed recorder, files copied without it, or
one that contradicts its files), written beside a copy of the files, never into the input.

The files are grouped by the same rules the reader uses without metadata (`discover.dir_layout`);
zstd-compressed files (`.db3.zstd`, `.mcap.zstd`) are grouped and described through temporary
decompressed copies and copied compressed, with `compression_mode: file`. The metadata is what
rosbag2 (version 9) and rosbags read: files, time range, per-topic counts, types, QoS, type hashes.
"""
from __future__ import annotations

import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import yaml
from rosbags.rosbag2.metadata import dump_qos_v9

from arm_ros.core.atomic import atomic_path
from arm_ros.core.errors import BagError
from arm_ros.io.discover import METADATA, compressed_files, recording_files, storage_files
from arm_ros.io.storage import ZSTD_MAGIC, Part, decompress_to, open_storage
from arm_ros.io.typestore import typestore


@dataclass
class Topic:
    name: str
    msgtype: str
    serialization_format: str = "cdr"
    qos: list = field(default_factory=list)
    digest: str = ""
    count: int = 0


@dataclass
class Reindexed:
    """What `reindex` wrote: the new bag, its files in order, and what was damaged in them."""

    path: Path
    files: list[str]
    message_count: int
    topics: int
    damage: list[str]


def _type_hash(msgtype: str, digest: str) -> str:
    if digest:
        return digest
    try:
        return typestore().hash_rihs01(msgtype)
    except Exception:  # a type this typestore does not know: rosbag2 accepts an empty hash  # noqa: BLE001
        return ""


def _file_entry(name: str, part: Part) -> dict:
    return {"path": name, "starting_time": {"nanoseconds_since_epoch": part.start_ns},
            "duration": {"nanoseconds": max(0, part.stop_ns - 1 - part.start_ns)},
            "message_count": part.message_count}


def _message_compressed(part: Part) -> bool:
    """rosbag2's per-message compression: the first message's bytes are a zstd frame."""
    first = next(iter(part.storage.messages(part.storage.connections)), None)
    return first is not None and bytes(first[2][:4]) == ZSTD_MAGIC


def describe(files: list[Path], names: list[str], per_file_zstd: bool) -> tuple[dict, list[str]]:
    """rosbag2 metadata for storage `files` (stored under `names`), and the damage notes."""
    topics: dict[tuple[str, str], Topic] = {}
    entries, damage, per_message = [], [], False
    for path, name in zip(files, names):
        storage, note = open_storage(path)
        try:
            part = Part(path, storage)
            damage += [note] if note else []
            entries.append(_file_entry(name, part))
            per_message = per_message or _message_compressed(part)
            for c in storage.connections:
                ext = getattr(c, "ext", None)
                t = topics.setdefault((c.topic, c.msgtype), Topic(
                    c.topic, c.msgtype, getattr(ext, "serialization_format", "cdr"),
                    list(getattr(ext, "offered_qos_profiles", [])), _type_hash(c.msgtype, getattr(c, "digest", ""))))
                t.count += c.msgcount
        finally:
            storage.close()
    timed = [e for e in entries if e["message_count"]]
    start = min((e["starting_time"]["nanoseconds_since_epoch"] for e in timed), default=0)
    end = max((e["starting_time"]["nanoseconds_since_epoch"] + e["duration"]["nanoseconds"] for e in timed),
              default=0)
    mode = "file" if per_file_zstd else "message" if per_message else ""
    info = {
        "version": 9, "storage_identifier": "mcap" if files[0].suffix == ".mcap" else "sqlite3",
        "relative_file_paths": names, "duration": {"nanoseconds": end - start},
        "starting_time": {"nanoseconds_since_epoch": start}, "message_count": sum(e["message_count"] for e in entries),
        "topics_with_message_count": [
            {"topic_metadata": {"name": t.name, "type": t.msgtype, "serialization_format": t.serialization_format,
                                "offered_qos_profiles": dump_qos_v9(t.qos), "type_description_hash": t.digest},
             "message_count": t.count} for t in topics.values()],
        "compression_format": "zstd" if mode else "", "compression_mode": mode, "files": entries,
        "custom_data": None, "ros_distro": "",
    }
    return {"rosbag2_bagfile_information": info}, damage


def _check_paths(src: Path, out: Path) -> None:
    if not src.is_dir():
        raise BagError(f"{src}: not a directory (reindex takes the directory that holds a recording's files)")
    if out.exists():
        raise BagError(f"{out}: already exists; reindex writes a new directory (the input is never changed)")
    if out.resolve().is_relative_to(src.resolve()):
        raise BagError(f"{out}: inside the input {src}; reindex never writes into its input")


def _one_recording(directory: Path, names: list[str] | None) -> list[Path]:
    """The directory's storage files as one recording: the `names` given, in their order, else as the
    reader groups them (a lone file is one, whatever its name)."""
    files = storage_files(directory)
    if names:
        by_name = {p.name.removesuffix(".zstd"): p for p in files}
        unknown = [n for n in names if n.removesuffix(".zstd") not in by_name]
        if unknown:
            raise BagError(f"{directory}: no storage file {', '.join(unknown)} (it has: "
                           f"{', '.join(sorted(by_name)) or 'none'})")
        return [by_name[n.removesuffix(".zstd")] for n in names]
    return files if len(files) == 1 else recording_files(directory)


def reindex(src: str | Path, out: str | Path, files: list[str] | None = None) -> Reindexed:
    """Copy the recording in directory `src` to `out` with a metadata.yaml that describes its files
    (`files`: their names, in order, when the reader's grouping cannot tell one recording from several)."""
    src, out = Path(src), Path(out)
    _check_paths(src, out)
    packed = compressed_files(src)
    with tempfile.TemporaryDirectory(prefix="arm_ros_reindex_") as tmp:
        if storage_files(src) or not packed:
            readable = sources = _one_recording(src, files)
        else:  # group and describe decompressed copies; copy the compressed files
            for path in packed:
                decompress_to(path, Path(tmp))
            readable = _one_recording(Path(tmp), files)
            sources = [src / f"{p.name}.zstd" for p in readable]
        if not readable:
            raise BagError(f"{src}: no .mcap, .db3, .mcap.zstd or .db3.zstd file to index")
        names = [p.name for p in sources]
        metadata, damage = describe(readable, names, per_file_zstd=readable is not sources)
    with atomic_path(out, directory=True) as tmp_out:
        tmp_out.mkdir()
        for path in sources:
            shutil.copy2(path, tmp_out / path.name)
        (tmp_out / METADATA).write_text(yaml.safe_dump(metadata, sort_keys=False))
    info = metadata["rosbag2_bagfile_information"]
    return Reindexed(out, names, info["message_count"], len(info["topics_with_message_count"]), damage)
