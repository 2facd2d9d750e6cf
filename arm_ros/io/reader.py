"""Read ALOHA episodes from rosbag2 directories (sqlite3 or MCAP storage) and standalone .mcap/.db3 files.

Each 1 Hz tick reads only the messages of the last `max_age_s` (the storages' time indexes seek
there) and decodes only the one message per stream that the sampler picks. The files of a
recording (split, compressed, without metadata.yaml, damaged) are opened by `io.recording`.
"""
from __future__ import annotations

import logging
import struct
from collections import defaultdict
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from rosbags.rosbag2 import Reader  # noqa: F401 - re-exported: tests read written bags with it

from arm_ros.core.errors import BagError
from arm_ros.core.presets import CAMERAS, Preset
from arm_ros.core.sampling import (
    Record,
    Sampling,
    Tick,
    TickSampler,
    header_stamp_ns,
    tick_times,
)
from arm_ros.core.time import NS, seconds
from arm_ros.io.discover import bag_name
from arm_ros.io.recording import BagDamage, Recording, open_recording
from arm_ros.io.salvage import Conn
from arm_ros.io.typestore import COMPRESSED_IMAGE, IMAGE, JOINT_STATE, typestore

MAX_SPAN_NS = 3600 * NS  # an episode longer than this is checked for a silence that ends it:
MAX_SILENCE_NS = 600 * NS  # no message for this long, which a damaged log time leaves behind
log = logging.getLogger("arm_ros.bag")
# what changes the episode a user gets (a file cut by damage, files read as one recording without
# metadata.yaml): the CLI shows these without -v
notice_log = logging.getLogger("arm_ros.bag.notice")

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
        self._end_ns: int | None = None
        self._reader = self._open()
        try:
            self.streams = self._resolve_streams()
        except BaseException:
            self.close()
            raise
        self._sampler = TickSampler(preset, {k: v[0] for k, v in self.streams.items()}, sampling,
                                    image_size=image_size, source=str(self.path), warn=self._warn)

    def _open(self) -> Recording:
        recording = open_recording(self.path)
        for text in recording.warnings:
            self._warn(("bag", text), text)
        for text in recording.notices:
            self._warn(("bag", text), text, notice=True)
        return recording

    def __enter__(self) -> EpisodeReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._reader.close()

    # -- topics -------------------------------------------------------------------------------
    def _resolve_streams(self) -> dict[str, tuple[str, str, list[Conn]]]:
        """stream key -> (topic, msgtype, connections). Cameras take TOPIC or TOPIC/compressed."""
        by_topic: dict[str, list[Conn]] = defaultdict(list)
        for conn in self._reader.connections:
            by_topic[conn.topic].append(conn)
        available = ", ".join(f"{t} [{c[0].msgtype}]" for t, c in sorted(by_topic.items())) or "none"
        streams: dict[str, tuple[str, str, list[Conn]]] = {}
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
        if not self._reader.metadata.message_count:
            raise BagError(f"{self.path}: bag has no messages")
        for topic, _, conns in streams.values():
            if not sum(c.msgcount for c in conns):
                raise BagError(f"{self.path}: topic {topic} has no messages")
        return streams

    @property
    def start_ns(self) -> int:
        return self._reader.metadata.start_time

    @property
    def end_ns(self) -> int:
        """The last message's log time, or, past a silence a damaged time stamp leaves, the last before it."""
        if self._end_ns is None:
            self._end_ns = self._last_before_silence(self._reader.metadata.end_time - 1)  # one past the last
        return self._end_ns

    def _last_before_silence(self, end_ns: int) -> int:
        """`end_ns`, unless the episode spans more than MAX_SPAN_NS and its messages fall silent for more
        than MAX_SILENCE_NS first (one log time of 2106 among those of today): then the last message
        before that silence, with a damage warning. Reads message times only for such long spans."""
        start_ns = self._reader.metadata.start_time
        if end_ns - start_ns <= MAX_SPAN_NS:
            return end_ns
        last = None
        try:
            for _, rec in self._timed([c for _, _, cs in self.streams.values() for c in cs]):
                if last is not None and rec.recv_ns - last > MAX_SILENCE_NS:
                    self._warn(("bag", "silence"), f"{self.path}: no message from {seconds(last)} to "
                               f"{seconds(rec.recv_ns)} (a damaged time stamp?); the episode ends at "
                               f"{seconds(last)}", notice=True)
                    return last
                last = rec.recv_ns
        except BagDamage as exc:
            self._warn(("bag", "tail"), f"{exc}; using the messages before it", notice=True)
        return end_ns if last is None else last

    def _warn(self, key: tuple[str, str], text: str, *, notice: bool = False) -> None:
        if key not in self._warned:
            self._warned.add(key)
            self.warnings.append(text)
            (notice_log if notice else log).warning(text)

    # -- sampling -----------------------------------------------------------------------------
    def _timed(self, conns: list[Conn], start_ns: int | None = None, stop_ns: int | None = None
               ) -> Iterator[tuple[Conn, Record]]:
        """Undecoded records of `conns` received in [start, stop); a message too short to hold a
        header is skipped with a warning (its stamp cannot be known without one)."""
        for conn, recv_ns, raw in self._reader.messages(conns, start=start_ns, stop=stop_ns):
            try:
                stamp_ns = header_stamp_ns(raw)
            except (IndexError, struct.error):
                self._warn((conn.topic, "header"), f"{self.path}: {conn.topic} at {seconds(recv_ns)}: message of "
                           f"{len(raw)} bytes has no complete header; such messages are skipped")
                continue
            yield conn, Record(stamp_ns=stamp_ns, recv_ns=recv_ns, raw=raw)

    def _records(self, start_ns: int, stop_ns: int) -> dict[str, list[Record]]:
        """Undecoded records of every stream received in [start, stop)."""
        key_of = {c.id: key for key, (_, _, conns) in self.streams.items() for c in conns}
        conns = [c for _, _, cs in self.streams.values() for c in cs]
        out: dict[str, list[Record]] = defaultdict(list)
        for conn, rec in self._timed(conns, start_ns, stop_ns):
            out[key_of[conn.id]].append(rec)
        return out

    def _check_order(self, key: str, records: list[Record]) -> None:
        topic = self.streams[key][0]
        records = [r for r in records if self._sampler.check.stamp(r.stamp_ns, r.recv_ns) is None]  # unset, future
        for prev, rec in zip(records, records[1:]):
            if rec.stamp_ns < prev.stamp_ns:
                self._warn((key, "order"), f"{self.path}: {topic} at {seconds(rec.recv_ns)}: header stamps "
                           f"out of order ({seconds(rec.stamp_ns)} after {seconds(prev.stamp_ns)})")
            elif rec.stamp_ns == prev.stamp_ns:
                self._warn((key, "dup"), f"{self.path}: {topic} at {seconds(rec.recv_ns)}: duplicate "
                           f"header stamp {seconds(rec.stamp_ns)}")

    def stream_stamps_ns(self, key: str) -> np.ndarray:
        """Times (per stamp_source) of every good message of a stream (TickSampler.good: decoded for the
        check, a JointState is cheap); up to the damage when a file is cut. A time farther from the stream's median than the episode is
        long (a damaged stamp) is left out with a warning: a frame there would stretch the episode."""
        out = np.asarray([rec.time(self.stamp_source) for rec in self.good_records(key)], dtype=np.int64)
        far = np.abs(out - int(np.median(out))) > self.end_ns - self.start_ns + NS if len(out) else out.astype(bool)
        if far.any():
            self._warn((key, "far"), f"{self.path}: {self.streams[key][0]}: {int(far.sum())} message times far "
                       f"outside the episode (e.g. {seconds(int(out[far][0]))}); not used as frames", notice=True)
        return out[~far]

    def good_records(self, key: str) -> Iterator[Record]:
        """Every good message of a stream (TickSampler.good: a malformed one is no frame, live or offline),
        undecoded, in bag order up to the episode's end or a damaged tail (warned); `message` decodes one."""
        try:
            for _, rec in self._timed(self.streams[key][2], stop_ns=self.end_ns + 1):
                if self._sampler.good(key, rec, self._decode):
                    yield rec
        except BagDamage as exc:
            self._warn(("bag", "tail"), f"{exc}; using the messages before it", notice=True)

    def message(self, key: str, rec: Record) -> object:
        """The decoded message of one of a stream's records (a BagError if it is not valid CDR)."""
        return self._decode(key, rec)

    def first_tick_ns(self) -> int:
        """Ticks start at the first instant at which every stream has a message that counts: the latest
        of the instants from which the streams' first good messages count (their stamps or receive
        times, per stamp_source, or later for one received after the latency allowance;
        Record.counts_from, TickSampler.first)."""
        firsts = []
        for key, (topic, _, conns) in self.streams.items():
            first = self._sampler.first(key, (rec for _, rec in self._timed(conns)), self._decode)
            if first is None:
                raise BagError(f"{self.path}: topic {topic}: none of its {sum(c.msgcount for c in conns)} "
                               "messages can be read")
            firsts.append(first.counts_from(self.stamp_source, self.latency_ns))
        return max(firsts)

    def tick_times(self) -> list[int]:
        return tick_times(self.first_tick_ns(), self.end_ns, self.rate_hz)

    def ticks(self) -> Iterator[Tick]:
        """Yield the episode's ticks in order; a damaged tail ends the episode with a warning."""
        times = self.tick_times()
        for index, t_ns in enumerate(times):
            try:
                records = self._records(t_ns - self.max_age_ns, t_ns + self.latency_ns + 1)
            except BagDamage as exc:
                self._warn(("bag", "tail"), f"{exc}; the episode is cut at {seconds(t_ns)}: using the {index} "
                           "readable ticks", notice=True)
                return
            yield self._tick(index, t_ns, records)

    def _tick(self, index: int, t_ns: int, records: dict[str, list[Record]]) -> Tick:
        for key in self.streams:
            self._check_order(key, records.get(key, []))
        return self._sampler.build(index, t_ns, records, self._decode)

    def _decode(self, key: str, rec: Record) -> object:
        """A record's message; a message that is not valid CDR for its type (a wrong length, a cut
        string, flipped bytes) is a BagError, which makes its tick a skipped one, not a crash."""
        msgtype = self.streams[key][1]
        try:
            return self._store.deserialize_cdr(rec.raw, msgtype)
        except Exception as exc:  # rosbags' SerdeError and the struct/index/unicode errors of a bad buffer
            raise BagError(f"cannot deserialize its {msgtype.split('/')[-1]} ({len(rec.raw)} bytes): "
                           f"{type(exc).__name__}: {exc}") from None

