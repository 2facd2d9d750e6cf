"""Bags in the shapes that recorders in the wild leave them (issue 13), written with this project's
writers from any bag: split into several files with or without metadata.yaml, compressed per file,
QoS profiles that metadata.yaml and the files' channel records disagree on, other storages."""
from __future__ import annotations

import shutil
from pathlib import Path

import yaml
from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer
from rosbags.rosbag2.metadata import parse_qos

from arm_ros.io.discover import METADATA
from arm_ros.io.recording import open_recording
from arm_ros.io.reindex import describe
from arm_ros.io.typestore import typestore
from arm_ros.io.writer import BagWriter

SUFFIX = {"mcap": ".mcap", "sqlite3": ".db3"}
_ZERO = {"sec": 0, "nsec": 0}
# offered QoS profiles as rosbag2 v9 metadata writes them: a sensor-data publisher, a reliable one
SENSOR_QOS = [{"history": "keep_last", "depth": 5, "reliability": "best_effort", "durability": "volatile",
               "deadline": _ZERO, "lifespan": _ZERO, "liveliness": "automatic", "liveliness_lease_duration": _ZERO,
               "avoid_ros_namespace_conventions": False}]
RELIABLE_QOS = [{**SENSOR_QOS[0], "depth": 10, "reliability": "reliable"}]


def bag_messages(bag: Path) -> list[tuple[str, str, int, bytes]]:
    """Every message of a bag as (topic, type, log time, CDR bytes), in time order."""
    with open_recording(bag) as rec:
        return [(c.topic, c.msgtype, t, raw) for c, t, raw in rec.messages(rec.connections)]


def copy_bag(src: Path, dest: Path, storage: str = "sqlite3") -> Path:
    """`src` rewritten by BagWriter in another storage (rosbag2 directory `dest`)."""
    with BagWriter(dest, storage) as writer:
        for topic, msgtype, t, raw in bag_messages(src):
            writer.write_raw(topic, msgtype, t, raw)
    return dest


def split_bag(src: Path, dest: Path, parts: int = 2, *, storage: str = "mcap", metadata: bool = True) -> Path:
    """`src` as a rosbag2 split recording: `dest/<name>_0.mcap`, `_1`, ... cut at equal time steps,
    with a metadata.yaml listing them (as rosbag2 writes on close) or without (a killed recorder)."""
    messages = bag_messages(src)
    t0, t1 = messages[0][2], messages[-1][2] + 1
    dest.mkdir(parents=True)
    files = []
    for k in range(parts):
        lo, hi = t0 + (t1 - t0) * k // parts, t0 + (t1 - t0) * (k + 1) // parts
        part_dir = dest.parent / f".{dest.name}.part{k}"
        with BagWriter(part_dir, storage) as writer:
            for topic, msgtype, t, raw in messages:
                if lo <= t < hi:
                    writer.write_raw(topic, msgtype, t, raw)
        (storage_file,) = [p for p in part_dir.iterdir() if p.suffix == SUFFIX[storage]]
        files.append(dest / f"{dest.name}_{k}{SUFFIX[storage]}")
        shutil.move(storage_file, files[-1])
        shutil.rmtree(part_dir)
    if metadata:
        meta, _ = describe(files, [f.name for f in files], per_file_zstd=False)
        (dest / METADATA).write_text(yaml.safe_dump(meta, sort_keys=False))
    return dest


def rosbags_bag(src: Path, dest: Path, *, storage: str = "sqlite3", compression: str | None = None,
                qos: list[dict] | None = None, metadata: bool = True) -> Path:
    """`src` rewritten by rosbags' own Writer (what other tools write): zstd `compression` per "file"
    (`.db3.zstd`, `.mcap.zstd`) or per "message", offered `qos` profiles in the channel records, and
    `metadata=False` removes the metadata.yaml it writes (a killed recorder, or files copied without it)."""
    store = typestore()
    writer = Writer(dest, version=9, storage_plugin=StoragePlugin[storage.upper()])
    if compression:
        writer.set_compression(CompressionMode[compression.upper()], CompressionFormat.ZSTD)
    with writer:
        conns: dict[str, object] = {}
        for topic, msgtype, t, raw in bag_messages(src):
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, msgtype, typestore=store,
                                                     offered_qos_profiles=parse_qos(qos or []))
            writer.write(conns[topic], t, raw)
    if not metadata:
        (dest / METADATA).unlink()
    return dest


def qos_mismatch_bag(src: Path, dest: Path, storage: str = "mcap") -> Path:
    """`src` whose files' channel records offer reliable QoS while metadata.yaml records best-effort
    sensor QoS for every topic: the two disagree, as between C++ rosbag2's records and other tools'."""
    rosbags_bag(src, dest, storage=storage, qos=RELIABLE_QOS)
    meta = yaml.safe_load((dest / METADATA).read_text())
    for topic in meta["rosbag2_bagfile_information"]["topics_with_message_count"]:
        topic["topic_metadata"]["offered_qos_profiles"] = SENSOR_QOS
    (dest / METADATA).write_text(yaml.safe_dump(meta, sort_keys=False))
    return dest
