"""Read ALOHA episodes from rosbag2 directories (sqlite3 or MCAP storage) and standalone .mcap files.

Each 1 Hz tick reads only the messages of the last `max_age_s` (the storages' time indexes seek
there) and decodes only the one message per stream that the sampler picks.
"""
from __future__ import annotations

import logging
from collections import defaultdict
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from rosbags.interfaces import Connection
from rosbags.rosbag2 import Reader

from arm_ros.core.errors import ArmError, BagError
from arm_ros.core.presets import CAMERAS, Preset
from arm_ros.core.sampling import (
    Record,
    Sampling,
    Tick,
    TickSampler,
    header_stamp_ns,
    tick_times,
)
from arm_ros.core.time import seconds
from arm_ros.io.discover import bag_name
from arm_ros.io.salvage import SalvagedBag, salvage
from arm_ros.io.typestore import COMPRESSED_IMAGE, IMAGE, JOINT_STATE, typestore

log = logging.getLogger("arm_ros.bag")

class EpisodeReader:
    """Causal 1 Hz ticks of one bag, as the preset maps its topics to cameras and state.

    Use as a context manager. `warnings` collects what was wrong but not fatal (stale streams,
    bad messages, out-of-order stamps, a damaged tail), each naming bag, topic and time.
    """

    def __init__(self, path: str | Path, preset: Preset, sampling: Sampling = Sampling(), *,
                 image_size: tuple[int, int] | None = None) -> None:
        self.path = Path(path)
        self.name = bag_name(self.path)
        self.preset = preset
        self.sampling = sampling
        self.rate_hz = sampling.rate_hz
        self.max_age_ns = sampling.max_age_ns
        self.stamp_source = sampling.stamp_source
        self.latency_ns = sampling.latency_ns
        self.image_size = image_size
        self.warnings: list[str] = []
        self._warned: set[tuple[str, str]] = set()
        self._store = typestore()
        self._reader = self._open()
        self.streams = self._resolve_streams()
        self._sampler = TickSampler(preset, {k: v[0] for k, v in self.streams.items()}, sampling,
                                    image_size=image_size, source=str(self.path), warn=self._warn)

    def _open(self) -> Reader | SalvagedBag:
        try:
            reader = Reader(self.path)
            reader.open()
            return reader
        except Exception as exc:  # rosbags raises several types for unreadable bags
            problem = str(exc)
        salvaged = salvage(self.path)
        if salvaged is None:
            raise BagError(f"{self.path}: cannot open bag: {problem}")
        self._warn(("bag", "salvaged"), f"{self.path}: damaged ({problem}; {salvaged.error}); using the "
                   f"{salvaged.message_count} messages before the damage, up to {seconds(salvaged.end_time)}")
        return salvaged

    def __enter__(self) -> EpisodeReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._reader.close()

    # -- topics -------------------------------------------------------------------------------
    def _resolve_streams(self) -> dict[str, tuple[str, str, list[Connection]]]:
        """stream key -> (topic, msgtype, connections). Cameras take TOPIC or TOPIC/compressed."""
        by_topic: dict[str, list[Connection]] = defaultdict(list)
        for conn in self._reader.connections:
            by_topic[conn.topic].append(conn)
        available = ", ".join(f"{t} [{c[0].msgtype}]" for t, c in sorted(by_topic.items())) or "none"
        streams: dict[str, tuple[str, str, list[Connection]]] = {}
        for cam in CAMERAS:
            base = self.preset.cameras[cam]
            for topic, msgtype in ((base, IMAGE), (f"{base}/compressed", COMPRESSED_IMAGE)):
                conns = [c for c in by_topic.get(topic, []) if c.msgtype == msgtype]
                if conns:
                    streams[cam] = (topic, msgtype, conns)
                    break
            else:
                raise BagError(
                    f"{self.path}: camera {cam!r} needs {base} (Image) or {base}/compressed "
                    f"(CompressedImage) for preset {self.preset.name!r}; bag has: {available}"
                )
        for src in self.preset.state:
            conns = [c for c in by_topic.get(src.topic, []) if c.msgtype == JOINT_STATE]
            if not conns:
                raise BagError(
                    f"{self.path}: state topic {src.topic} (JointState) missing for preset "
                    f"{self.preset.name!r}; bag has: {available}"
                )
            streams[src.topic] = (src.topic, JOINT_STATE, conns)
        if not self._reader.message_count:
            raise BagError(f"{self.path}: bag has no messages")
        for topic, _, conns in streams.values():
            if not sum(c.msgcount for c in conns):
                raise BagError(f"{self.path}: topic {topic} has no messages")
        return streams

    @property
    def start_ns(self) -> int:
        return self._reader.start_time

    @property
    def end_ns(self) -> int:
        return self._reader.end_time - 1  # rosbags' end_time is one past the last message

    def _warn(self, key: tuple[str, str], text: str) -> None:
        if key not in self._warned:
            self._warned.add(key)
            self.warnings.append(text)
            log.warning(text)

    # -- sampling -----------------------------------------------------------------------------
    def _records(self, start_ns: int, stop_ns: int) -> dict[str, list[Record]]:
        """Undecoded records of every stream received in [start, stop)."""
        key_of = {c.id: key for key, (_, _, conns) in self.streams.items() for c in conns}
        conns = [c for _, _, cs in self.streams.values() for c in cs]
        out: dict[str, list[Record]] = defaultdict(list)
        for conn, recv_ns, raw in self._reader.messages(conns, start=start_ns, stop=stop_ns):
            out[key_of[conn.id]].append(Record(stamp_ns=header_stamp_ns(raw), recv_ns=recv_ns, raw=raw))
        return out

    def _check_order(self, key: str, records: list[Record]) -> None:
        topic = self.streams[key][0]
        for prev, rec in zip(records, records[1:]):
            if rec.stamp_ns < prev.stamp_ns:
                self._warn((key, "order"), f"{self.path}: {topic} at {seconds(rec.recv_ns)}: header stamps "
                           f"out of order ({seconds(rec.stamp_ns)} after {seconds(prev.stamp_ns)})")
            elif rec.stamp_ns == prev.stamp_ns:
                self._warn((key, "dup"), f"{self.path}: {topic} at {seconds(rec.recv_ns)}: duplicate "
                           f"header stamp {seconds(rec.stamp_ns)}")

    def stream_stamps_ns(self, key: str) -> np.ndarray:
        """Times (per stamp_source) of every message of a stream, read without decoding them."""
        _, _, conns = self.streams[key]
        times = [header_stamp_ns(raw) if self.stamp_source == "header" else recv
                 for _, recv, raw in self._reader.messages(conns)]
        return np.asarray(times, dtype=np.int64)

    def first_tick_ns(self) -> int:
        """Ticks start at the first instant at which every stream has a message: the latest of
        the streams' first times (stamps or receive times, per stamp_source)."""
        firsts = []
        for key, (topic, _, conns) in self.streams.items():
            try:
                _, recv_ns, raw = next(self._reader.messages(conns))
            except StopIteration:
                raise BagError(f"{self.path}: topic {topic} has no messages") from None
            firsts.append(header_stamp_ns(raw) if self.stamp_source == "header" else recv_ns)
        return max(firsts)

    def tick_times(self) -> list[int]:
        return tick_times(self.first_tick_ns(), self.end_ns, self.rate_hz)

    def ticks(self) -> Iterator[Tick]:
        """Yield the episode's ticks in order; a damaged tail ends the episode with a warning."""
        times = self.tick_times()
        for index, t_ns in enumerate(times):
            try:
                records = self._records(t_ns - self.max_age_ns, t_ns + self.latency_ns + 1)
            except ArmError:
                raise
            except Exception as exc:  # a damaged bag raises rosbags' errors and the storages' low-level ones
                self._warn(("bag", "tail"), f"{self.path}: unreadable after {seconds(t_ns)} ({exc}); "
                           f"using the {index} readable ticks")
                return
            yield self._tick(index, t_ns, records)

    def _tick(self, index: int, t_ns: int, records: dict[str, list[Record]]) -> Tick:
        for key in self.streams:
            self._check_order(key, records.get(key, []))
        return self._sampler.build(index, t_ns, records,
                                   lambda key, rec: self._store.deserialize_cdr(rec.raw, self.streams[key][1]))

