"""Steps of an episode and the causal 1 Hz sampler shared by the live node and the bag reader.

At each tick t, every stream contributes its latest message at or before t; a tick is invalid
when any stream's latest message is older than `max_age_s`. "At or before" is judged by the
message's header stamp or by its receive time (the bag's log time), per `stamp_source`.

Causality: a message counts only if it was received by t + `latency_s`. A live node cannot see a
frame stamped at t before it arrives, so it evaluates tick t at t + latency_s (50 ms by default,
more than transport takes on one host); the offline reader applies the same rule to the bag's
receive times, which is why a bag annotated offline gives what the node publishes live. In
receive-time mode the allowance is moot (a message received after t is after t).
"""
from __future__ import annotations

import math
import struct
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from arm_ros.core.errors import ArmError, StateError
from arm_ros.core.presets import CAMERAS, STATE_DIM, Preset, StateSource
from arm_ros.core.time import DEFAULT_LATENCY_S, NS, max_age_ns, seconds
from arm_ros.core.images import decode_image

STAMP_SOURCES = ("header", "receive")


@dataclass(frozen=True)
class Sampling:
    """The settings of the causal rule, one value offline and live: tick rate, staleness, time source."""

    rate_hz: float = 1.0
    max_age_s: float = 0.5  # a tick is invalid when a stream's latest message is older than this
    stamp_source: str = "header"  # judge message times by "header" stamp or "receive" (bag log) time
    latency_s: float = DEFAULT_LATENCY_S  # a message counts at tick t if received by t + latency_s

    def __post_init__(self) -> None:
        if self.stamp_source not in STAMP_SOURCES:
            raise ValueError(f"stamp_source must be one of {STAMP_SOURCES}, got {self.stamp_source!r}")
        if not math.isfinite(self.rate_hz) or self.rate_hz <= 0:
            raise ValueError(f"rate_hz must be a positive number, got {self.rate_hz}")
        if not math.isfinite(self.latency_s) or self.latency_s < 0:
            raise ValueError(f"latency_s must be >= 0 seconds, got {self.latency_s}")
        max_age_ns(self.max_age_s)  # validates

    @property
    def period_ns(self) -> int:
        return round(NS / self.rate_hz)

    @property
    def max_age_ns(self) -> int:
        return max_age_ns(self.max_age_s)

    @property
    def latency_ns(self) -> int:
        """The allowance in ns; moot (0) in receive-time mode, where a message received after t is after t."""
        return round(self.latency_s * NS) if self.stamp_source == "header" else 0


@dataclass(frozen=True)
class Record:
    """One message on a stream, not yet decoded (decoding is the expensive part)."""

    stamp_ns: int  # header stamp
    recv_ns: int  # receive / bag log time
    raw: bytes | None = None  # CDR bytes (bag) ...
    msg: object | None = None  # ... or the message object (live)

    def time(self, stamp_source: str) -> int:
        return self.stamp_ns if stamp_source == "header" else self.recv_ns


def header_stamp_ns(raw: bytes | memoryview) -> int:
    """Header stamp of a CDR-serialised message that starts with std_msgs/Header, without decoding it.

    Image, CompressedImage and JointState all do; this is what lets the sampler skip frames unread.
    """
    little = raw[1] == 1  # CDR encapsulation: 0x0001 little endian, 0x0000 big endian
    sec, nanosec = struct.unpack_from("<iI" if little else ">iI", raw, 4)
    return sec * NS + nanosec


def pick_latest(records: Iterable[Record], t_ns: int, max_age_ns: int, stamp_source: str,
                latency_ns: int = 0) -> Record | None:
    """The latest record received by t + latency whose time is at or before t and not older than max_age.

    Ties (duplicate stamps) go to the one received last, as a live subscriber would keep it.
    """
    best: Record | None = None
    for rec in records:
        if rec.recv_ns > t_ns + latency_ns:
            continue
        time = rec.time(stamp_source)
        if time > t_ns or t_ns - time > max_age_ns:
            continue
        if best is None or time > best.time(stamp_source) or (
            time == best.time(stamp_source) and rec.recv_ns >= best.recv_ns
        ):
            best = rec
    return best


def tick_times(start_ns: int, end_ns: int, rate_hz: float) -> list[int]:
    """Tick instants start, start + 1/rate, ... up to and including end."""
    period = round(NS / rate_hz)
    if end_ns < start_ns:
        return []
    return [start_ns + k * period for k in range((end_ns - start_ns) // period + 1)]


def assemble_state(messages: Sequence[object], sources: Sequence[StateSource]) -> np.ndarray:
    """Concatenate the preset's joints (left arm, then right arm) from JointState messages.

    Raises StateError naming the topic when a joint is missing, the count is wrong or a value is
    not finite.
    """
    parts: list[np.ndarray] = []
    for msg, src in zip(messages, sources, strict=True):
        position = np.asarray(msg.position, dtype=np.float64)
        if src.names:
            names = list(msg.name)
            missing = [n for n in src.names if n not in names]
            if missing:
                raise StateError(src.topic, f"joints {missing} missing (message has {names})")
            values = position[[names.index(n) for n in src.names]] if len(position) == len(names) else None
            if values is None:
                raise StateError(src.topic, f"{len(names)} names but {len(position)} positions")
        else:
            if len(position) <= max(src.indices):
                raise StateError(src.topic, f"{len(position)} joint positions, preset needs {max(src.indices) + 1}")
            values = position[list(src.indices)]
        if not np.all(np.isfinite(values)):
            raise StateError(src.topic, f"non-finite joint positions {values.tolist()}")
        parts.append(values)
    state = np.concatenate(parts).astype(np.float32)
    assert state.shape == (STATE_DIM,)
    return state


@dataclass
class Tick:
    """One 1 Hz step: three camera frames and the 14-D state, or the reason it cannot be used."""

    index: int
    t_ns: int
    images: dict[str, np.ndarray] = field(default_factory=dict)  # camera -> HxWx3 RGB uint8
    state: np.ndarray | None = None  # (14,) float32
    stamps_ns: dict[str, int] = field(default_factory=dict)  # stream -> time of the message used
    problem: str | None = None
    problem_key: str | None = None  # the stream (or state topic) at fault
    problem_kind: str | None = None  # "stale", "state" or the decoder's error class

    @property
    def valid(self) -> bool:
        return self.problem is None

    @property
    def newest_stamp_ns(self) -> int:
        return max(self.stamps_ns.values()) if self.stamps_ns else self.t_ns


Warn = Callable[[tuple[str, str], str], None]


class _TickProblem(Exception):
    """Internal: one tick cannot be used; carries the stream and the kind of problem."""

    def __init__(self, key: str, kind: str, text: str) -> None:
        super().__init__(text)
        self.key, self.kind = key, kind


class TickSampler:
    """The one tick builder: from each stream's candidate messages to a Tick (pick, decode, assemble).

    EpisodeReader feeds it records read from a bag (decoded from CDR on demand); the reward node feeds
    it the messages its subscriptions buffered. Same picks, same decoder, same state assembly, same
    problems: that is what makes offline annotation equal to what the node publishes live.
    """

    def __init__(self, preset: Preset, topics: Mapping[str, str], sampling: Sampling, *,
                 image_size: tuple[int, int] | None, source: str, warn: Warn) -> None:
        self.preset, self.topics = preset, dict(topics)  # stream key -> topic name
        self.max_age_ns, self.stamp_source, self.latency_ns = sampling.max_age_ns, sampling.stamp_source, \
            sampling.latency_ns
        self.image_size, self.source, self.warn = image_size, source, warn

    def build(self, index: int, t_ns: int, records: Mapping[str, Sequence[Record]],
              to_msg: Callable[[str, Record], object]) -> Tick:
        """The tick at t_ns; `to_msg(key, record)` returns the record's message (decoding it if needed)."""
        tick = Tick(index=index, t_ns=t_ns)
        picked: dict[str, Record] = {}
        for key, topic in self.topics.items():
            rec = pick_latest(records.get(key, ()), t_ns, self.max_age_ns, self.stamp_source, self.latency_ns)
            if rec is None:
                tick.problem = f"{topic} stale (no message in the {self.max_age_ns / NS:.2f} s before the tick)"
                tick.problem_key, tick.problem_kind = key, "stale"
                self.warn((key, "stale"), f"{self.source}: {topic} at {seconds(t_ns)}: {tick.problem}; "
                          "such ticks are skipped")
                return tick
            picked[key] = rec
            tick.stamps_ns[key] = rec.time(self.stamp_source)
        try:
            for cam in CAMERAS:
                msg = self._guard(cam, t_ns, lambda: to_msg(cam, picked[cam]))
                tick.images[cam] = self._guard(cam, t_ns, lambda m=msg: decode_image(m, self.image_size))
            states = [self._guard(s.topic, t_ns, lambda s=s: to_msg(s.topic, picked[s.topic]))
                      for s in self.preset.state]
            tick.state = self._guard("state", t_ns, lambda: assemble_state(states, self.preset.state))
        except _TickProblem as problem:
            tick.problem, tick.problem_key, tick.problem_kind = str(problem), problem.key, problem.kind
            tick.images.clear()
        return tick

    def _guard(self, key: str, t_ns: int, fn):  # noqa: ANN001, ANN202 - tiny local helper
        """Run fn; turn a bad message into a tick problem, warned once per stream and kind."""
        try:
            return fn()
        except StateError as exc:
            text = f"{self.source}: {exc.topic} at {seconds(t_ns)}: {exc.what}"
            self.warn((exc.topic, "state"), text + "; such ticks are skipped")
            raise _TickProblem(exc.topic, "state", text) from None
        except (ArmError, AssertionError, ValueError, struct.error, IndexError) as exc:
            topic = self.topics.get(key, key)
            text = f"{self.source}: {topic} at {seconds(t_ns)}: {exc}"
            self.warn((key, type(exc).__name__), text + "; such ticks are skipped")
            raise _TickProblem(key, type(exc).__name__, text) from None
