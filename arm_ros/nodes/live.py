"""The live node's bookkeeping, free of rclpy so it can be tested without DDS: stream buffers shared
by the intake and the tick worker, the tick schedule, clock-jump detection and camera transport
discovery.

- `StreamBuffers`: per-stream records (one lock; the intake thread writes, the worker reads); the
  streams' first messages anchor the schedule, as the offline reader's first tick does.
- `TickSchedule`: tick k at anchor + k * period, due at + latency. A node that fell behind (a tick
  computed longer than the period, or the clock jumped forward) takes the latest due tick and
  skips the older ones, so its output never lags further and further behind. Halfway through the
  latency allowance the tick is `early`: its frames can be encoded before it is due.
- `ClockWatch`: a step of the ROS clock back by more than a threshold (sim time restarting, a bag
  played again), or forward by more than the threshold beyond the wall time that passed.
- `ClockReceipts`: on sim time, the /clock value that stood when DDS received a message.
- `EarlyEncoding`: a tick's frames encoded before the tick is due, and whether the tick may use them.
- `DropCounts`: the malformed messages the intake dropped, per stream and kind, for /diagnostics.
- `TickStats`: what /diagnostics reports about the ticks (skipped, overruns, worst latency).
- `choose_transport`: TOPIC (raw Image) if it is published, else TOPIC/compressed.
- `trim_heap`: hands the heap's free pages back to the OS after each tick.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import threading
from collections import deque
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from arm_ros.core.sampling import Record
from arm_ros.core.time import NS
from arm_ros.io.typestore import COMPRESSED_IMAGE, IMAGE

CLOCK_HISTORY_S = 10.0  # wall s of /clock receipts kept (ClockReceipts)
BUFFER_S = 2.0  # records older than max_age + this (receive time) are dropped from the buffers
RATE_WINDOW_S = 2.0  # arrivals counted for the per-stream rate in /diagnostics
TRANSPORTS = {"raw": ("", IMAGE), "compressed": ("/compressed", COMPRESSED_IMAGE)}  # suffix, message type


class StreamBuffers:
    """Records per stream key, bounded by receive time; thread-safe."""

    def __init__(self, keys: Sequence[str], stamp_source: str, max_age_ns: int, latency_ns: int = 0) -> None:
        self.keys, self.stamp_source = list(keys), stamp_source
        self.max_age_ns, self.latency_ns = max_age_ns, latency_ns
        self.lock = threading.Lock()
        self.clear()

    def clear(self, rejoin: bool = False) -> None:
        """Forget every record. `rejoin` (after a backward clock jump): until every stream has a first
        message again, drop messages stamped more than max_age ahead of the clock, which are still in
        flight from before the jump and would anchor the new schedule in the future."""
        with self.lock:
            self.records: dict[str, deque[Record]] = {k: deque() for k in self.keys}
            self.arrivals: dict[str, deque[int]] = {k: deque() for k in self.keys}
            self.first_ns: dict[str, int] = {}
            self.rejoin = rejoin

    def add(self, key: str, rec: Record, now_ns: int) -> None:
        time_ns = rec.time(self.stamp_source)
        with self.lock:
            if self.rejoin and time_ns > now_ns + self.max_age_ns:
                return
            buf, arrivals = self.records[key], self.arrivals[key]
            buf.append(rec)
            horizon = rec.recv_ns - self.max_age_ns - round(BUFFER_S * NS)
            while buf and buf[0].recv_ns < horizon:
                buf.popleft()
            arrivals.append(rec.recv_ns)
            while arrivals and arrivals[0] < rec.recv_ns - round(RATE_WINDOW_S * NS):
                arrivals.popleft()
            self.first_ns.setdefault(key, rec.counts_from(self.stamp_source, self.latency_ns))
            self.rejoin = self.rejoin and len(self.first_ns) < len(self.keys)

    def snapshot(self) -> dict[str, list[Record]]:
        with self.lock:
            return {k: list(v) for k, v in self.records.items()}

    def anchor_ns(self) -> int | None:
        """The first tick: the latest of the instants from which the streams' first messages count
        (Record.counts_from, as the offline reader anchors), once every stream has one."""
        with self.lock:
            return max(self.first_ns.values()) if len(self.first_ns) == len(self.keys) else None

    def missing(self) -> list[str]:
        with self.lock:
            return [k for k in self.keys if k not in self.first_ns]

    def stats(self, key: str, t_ns: int) -> tuple[float, float | None]:
        """(arrival rate in Hz, age in s of the newest message at t_ns, None without one)."""
        with self.lock:
            buf = self.records[key]
            age = (t_ns - buf[-1].time(self.stamp_source)) / NS if buf else None
            return len(self.arrivals[key]) / RATE_WINDOW_S, age


class DropCounts:
    """Messages the intake dropped as malformed (core.messages), per stream and kind, since the node started,
    and when each kind last came; thread-safe (the intake counts, the worker reports)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.counts: dict[str, dict[str, int]] = {}  # stream -> kind -> messages dropped
        self.last_ns: dict[str, dict[str, int]] = {}  # stream -> kind -> receive time of the last one

    def add(self, key: str, kind: str, recv_ns: int) -> bool:
        """Count one; True for the first of its (stream, kind), which is the one the node logs."""
        with self.lock:
            counts = self.counts.setdefault(key, {})
            counts[kind] = counts.get(kind, 0) + 1
            self.last_ns.setdefault(key, {})[kind] = recv_ns
            return counts[kind] == 1

    def of(self, key: str) -> dict[str, int]:
        """kind -> messages dropped on the stream, in the order the kinds first came."""
        with self.lock:
            return dict(self.counts.get(key, {}))

    def recent(self, key: str, t_ns: int) -> list[str]:
        """The kinds dropped on the stream within RATE_WINDOW_S of t_ns: what it keeps sending."""
        window = round(RATE_WINDOW_S * NS)
        with self.lock:
            return sorted(k for k, last in self.last_ns.get(key, {}).items() if abs(t_ns - last) <= window)


class TickSchedule:
    """Tick k of an episode at anchor + k * period, due at that time + latency."""

    def __init__(self, period_ns: int, latency_ns: int) -> None:
        self.period_ns, self.latency_ns = period_ns, latency_ns
        self.reset()

    def reset(self) -> None:
        self.anchor_ns: int | None = None
        self.next_index = 0

    def start(self, anchor_ns: int) -> None:
        self.anchor_ns, self.next_index = anchor_ns, 0

    def due(self, now_ns: int) -> tuple[int, int, int] | None:
        """(index, t_ns, skipped) of the latest tick due at now_ns, or None when none is; `skipped` due
        ticks before it are passed over (never computed), instead of being worked through late."""
        if self.anchor_ns is None or now_ns - self.latency_ns < self.anchor_ns:
            return None
        latest = (now_ns - self.latency_ns - self.anchor_ns) // self.period_ns
        if latest < self.next_index:
            return None
        skipped, self.next_index = latest - self.next_index, latest + 1
        return latest, self.anchor_ns + latest * self.period_ns, skipped

    def early(self, now_ns: int) -> tuple[int, int] | None:
        """(index, t_ns) of the next tick from halfway through its latency allowance until it is due:
        by then its frames have mostly arrived, and they can be encoded while the allowance runs out."""
        if self.anchor_ns is None:
            return None
        t_ns = self.anchor_ns + self.next_index * self.period_ns
        return (self.next_index, t_ns) if t_ns + self.latency_ns // 2 <= now_ns < t_ns + self.latency_ns else None

    def wait_ns(self, now_ns: int, most_ns: int, early: bool = False) -> int:
        """How long until the next tick is due (with `early`, until `early()` gives it), at most `most_ns`
        (which is also the answer before the schedule starts): a worker that sleeps this long starts
        each tick on time, even at high rates."""
        if self.anchor_ns is None:
            return most_ns
        at = self.anchor_ns + self.next_index * self.period_ns + (self.latency_ns // 2 if early else self.latency_ns)
        return min(most_ns, max(0, at - now_ns))


@dataclass(frozen=True)
class EarlyEncoding:
    """The next tick's frames as they stood halfway through its latency allowance, and their feature
    (both None when the tick could not be built yet: a stream was stale or missing)."""

    index: int  # the tick's index in the episode
    t_ns: int
    images: np.ndarray | None  # (1, cameras, H, W, 3), as the encoder took them
    feature: np.ndarray | None  # (feature_dim,)

    def reusable(self, index: int, t_ns: int, images: np.ndarray) -> bool:
        """Whether tick (index, t_ns), whose frames are now `images`, may use this feature: only if it was
        encoded from the very same frames, so the output is what encoding at the tick gives."""
        return self.feature is not None and (self.index, self.t_ns) == (index, t_ns) \
            and np.array_equal(self.images, images)


@dataclass
class TickStats:
    """Counters of the node's ticks since start, for /diagnostics."""

    ticks: int = 0  # ticks evaluated
    invalid: int = 0  # evaluated but skipped: a stale stream or a bad message
    behind: int = 0  # never evaluated: passed over because the node was behind
    overruns: int = 0  # ticks whose evaluation took longer than the period
    overran: bool = False  # the last tick did
    latency_s: float = 0.0  # newest input stamp -> publish, of the last published tick
    worst_latency_s: float = 0.0
    compute_s: float = 0.0  # evaluation time of the last tick
    worst_compute_s: float = 0.0
    early_used: int = 0  # published ticks whose frames were encoded early (none arrived after)
    last_tick_ns: int = 0  # the instant of the last tick evaluated, published or skipped

    def finished(self, t_ns: int, compute_s: float, period_s: float) -> None:
        self.ticks, self.last_tick_ns = self.ticks + 1, t_ns
        self.compute_s, self.worst_compute_s = compute_s, max(self.worst_compute_s, compute_s)
        self.overran = compute_s > period_s
        self.overruns += self.overran

    def published(self, latency_s: float) -> None:
        self.latency_s, self.worst_latency_s = latency_s, max(self.worst_latency_s, latency_s)

    def message(self, problems: bool) -> str:
        if problems:
            return "skipping ticks"
        return "overrun: the last tick took longer than the period" if self.overran else "ok"

    def values(self) -> list[tuple[str, str]]:
        return [("ticks", str(self.ticks)), ("skipped", str(self.invalid)), ("behind", str(self.behind)),
                ("overruns", str(self.overruns)), ("tick_latency_s", f"{self.latency_s:.3f}"),
                ("worst_tick_latency_s", f"{self.worst_latency_s:.3f}"), ("compute_s", f"{self.compute_s:.3f}"),
                ("worst_compute_s", f"{self.worst_compute_s:.3f}"), ("early_encoded", str(self.early_used)),
                ("last_tick_ns", str(self.last_tick_ns))]


class ClockWatch:
    """Jumps of the ROS clock between two readings; an unset sim clock (0) does not count."""

    def __init__(self, threshold_ns: int) -> None:
        self.threshold_ns = threshold_ns
        self.last: tuple[int, int] | None = None  # (ros_ns, wall_ns) of the previous reading

    def observe(self, ros_ns: int, wall_ns: int) -> int:
        """The jump in ns since the previous reading: < 0 back, > 0 forward beyond wall time; 0 if none."""
        if ros_ns <= 0:
            return 0
        last, self.last = self.last, (ros_ns, wall_ns)
        if last is None:
            return 0
        ros_step, wall_step = ros_ns - last[0], wall_ns - last[1]
        if ros_step < -self.threshold_ns:
            return ros_step
        return ros_step - wall_step if ros_step - wall_step > self.threshold_ns else 0


class ClockReceipts:
    """On sim time, the /clock value that stood when DDS received a message: the latest /clock received
    before it, both receive times from rmw (system clock, in the order one DDS reader thread took them).
    The node's clock when the callback runs, less how long the message waited, is the same only if the sim
    ran at the wall clock's pace meanwhile; a sim catching up a slow step runs ahead, and a frame that
    came in time would be judged late. Thread-safe; CLOCK_HISTORY_S of receipts are kept."""

    def __init__(self, keep_ns: int = round(CLOCK_HISTORY_S * NS)) -> None:
        self.keep_ns = keep_ns
        self.lock = threading.Lock()
        self.receipts: deque[tuple[int, int]] = deque()  # (received_ns, clock_ns), received in order

    def add(self, received_ns: int, clock_ns: int) -> None:
        with self.lock:
            if self.receipts and received_ns < self.receipts[-1][0]:
                return  # out of order (a second /clock publisher's reader thread): the earlier ones stand
            self.receipts.append((received_ns, clock_ns))
            while self.receipts[0][0] < received_ns - self.keep_ns:
                self.receipts.popleft()

    def at(self, received_ns: int) -> int | None:
        """The /clock value received last at or before `received_ns`; None before the first one kept."""
        with self.lock:
            for received, clock in reversed(self.receipts):  # a message is recent: a few steps back
                if received <= received_ns:
                    return clock
        return None


def choose_transport(base: str, published: Mapping[str, Iterable[str]]) -> str | None:
    """"raw" if TOPIC is published as Image (also when TOPIC/compressed is), else "compressed" if
    TOPIC/compressed is published as CompressedImage, else None (nothing yet). `published` maps topic
    names to their types, as rclpy's get_topic_names_and_types gives them."""
    for transport, (suffix, msgtype) in TRANSPORTS.items():
        if msgtype in published.get(base + suffix, ()):
            return transport
    return None


def image_topics(graph: Iterable[tuple[str, Iterable[str]]], count_publishers: Callable[[str], int]) -> list[str]:
    """'TOPIC [Type]' of every image-like topic in the graph that has a publisher, for the node's waiting
    message (`graph` as rclpy's get_topic_names_and_types gives it)."""
    names = {IMAGE: "Image", COMPRESSED_IMAGE: "CompressedImage"}
    return [f"{topic} [{names[t]}]" for topic, types in sorted(graph) for t in types
            if t in names and count_publishers(topic)]


def _malloc_trim() -> Callable[[int], int] | None:
    try:
        return ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6").malloc_trim
    except (OSError, AttributeError):  # not glibc (musl, macOS): nothing to trim
        return None


_TRIM = _malloc_trim()


def trim_heap() -> None:
    """Return free heap pages to the OS (glibc's malloc_trim, ~0.1 ms).

    Every second the intake takes in about 90 MB of camera frames, each a ~1 MB block that glibc
    serves from its heap once its dynamic mmap threshold has risen past a frame's size. Freed blocks
    between live ones cannot shrink the heap, so the node's RSS creeps up in steps over hours (5 % in
    30 minutes, measured) though nothing leaks. Trimming after each tick keeps RSS at what is in use.
    A fixed `MALLOC_MMAP_THRESHOLD_` does the same but maps and faults in every frame afresh, which
    cost ~20 ms of p50 latency when measured."""
    if _TRIM is not None:
        _TRIM(0)

