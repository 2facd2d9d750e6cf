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
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

from arm_ros.errors import StateError
from arm_ros.presets import STATE_DIM, StateSource

NS = 1_000_000_000
STAMP_SOURCES = ("header", "receive")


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


def seconds(t_ns: int) -> str:
    return f"{t_ns / NS:.3f} s"


DEFAULT_LATENCY_S = 0.05


def max_age_ns(max_age_s: float) -> int:
    if not math.isfinite(max_age_s) or max_age_s <= 0:
        raise ValueError(f"max_age_s must be a positive number of seconds, got {max_age_s}")
    return round(max_age_s * NS)
