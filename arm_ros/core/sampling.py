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
from collections import Counter
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from arm_ros.core.errors import ArmError, StateError
from arm_ros.core.presets import CAMERAS, STATE_DIM, Preset, StateSource
from arm_ros.core.time import DEFAULT_LATENCY_S, NS, max_age_ns, seconds
from arm_ros.core.images import decode_image
from arm_ros.core.messages import MessageCheck, state_problem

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

    def counts_from(self, stamp_source: str, latency_ns: int) -> int:
        """The first tick instant at which this record counts (`candidates`): its time, or later when it
        was received more than the latency allowance after it. The streams' first records anchor the
        ticks by this instant, so a first frame that came late cannot make the very first tick stale."""
        return max(self.time(stamp_source), self.recv_ns - latency_ns)


def header_stamp_ns(raw: bytes | memoryview) -> int:
    """Header stamp of a CDR-serialised message that starts with std_msgs/Header, without decoding it.

    Image, CompressedImage and JointState all do; this is what lets the sampler skip frames unread.
    """
    little = raw[1] == 1  # CDR encapsulation: 0x0001 little endian, 0x0000 big endian
    sec, nanosec = struct.unpack_from("<iI" if little else ">iI", raw, 4)
    return sec * NS + nanosec


def candidates(records: Iterable[Record], t_ns: int, max_age_ns: int, stamp_source: str,
               latency_ns: int = 0) -> list[Record]:
    """The records received by t + latency whose time is at or before t and not older than max_age, latest
    first. Ties (duplicate stamps) go to the one received last, as a live subscriber would keep it, and
    then to the one that came last."""
    eligible = [(rec.time(stamp_source), rec.recv_ns, i, rec) for i, rec in enumerate(records)
                if rec.recv_ns <= t_ns + latency_ns and 0 <= t_ns - rec.time(stamp_source) <= max_age_ns]
    return [rec for *_, rec in sorted(eligible, key=lambda e: e[:3], reverse=True)]


def pick_latest(records: Iterable[Record], t_ns: int, max_age_ns: int, stamp_source: str,
                latency_ns: int = 0) -> Record | None:
    """The latest of `candidates`, or None when there is none."""
    found = candidates(records, t_ns, max_age_ns, stamp_source, latency_ns)
    return found[0] if found else None


def tick_times(start_ns: int, end_ns: int, rate_hz: float) -> list[int]:
    """Tick instants start, start + 1/rate, ... up to and including end."""
    period = round(NS / rate_hz)
    if end_ns < start_ns:
        return []
    return [start_ns + k * period for k in range((end_ns - start_ns) // period + 1)]


def assemble_state(messages: Sequence[object], sources: Sequence[StateSource]) -> np.ndarray:
    """Concatenate the preset's joints (left arm, then right arm) from JointState messages.

    Raises StateError naming the topic when a joint is missing, the count is wrong or a value is
    not finite (messages.state_problem, the check the sampler already passed them by).
    """
    parts: list[np.ndarray] = []
    for msg, src in zip(messages, sources, strict=True):
        problem = state_problem(msg, src)
        if problem is not None:
            raise StateError(src.topic, problem.text)
        position = np.asarray(msg.position, dtype=np.float64)
        parts.append(position[[list(msg.name).index(n) for n in src.names]] if src.names
                     else position[list(src.indices)])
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
    """The one tick builder: from each stream's candidate messages to a Tick (pick, check, decode, assemble).

    EpisodeReader feeds it records read from a bag (decoded from CDR on demand); the reward node feeds
    it the messages its subscriptions buffered. Same picks, same check, same decoder, same state
    assembly, same problems: that is what makes offline annotation equal to what the node publishes live.
    A stream's latest message that fails `messages.MessageCheck` is passed over for the latest good one
    (the node drops such messages at intake, so it never buffers them); only candidates are decoded,
    latest first. `dropped` counts the distinct records passed over, per (stream, kind).
    """

    def __init__(self, preset: Preset, topics: Mapping[str, str], sampling: Sampling, *,
                 image_size: tuple[int, int] | None, source: str, warn: Warn) -> None:
        self.preset, self.topics = preset, dict(topics)  # stream key -> topic name
        self.max_age_ns, self.stamp_source, self.latency_ns = sampling.max_age_ns, sampling.stamp_source, \
            sampling.latency_ns
        self.image_size, self.source, self.warn = image_size, source, warn
        self.check = MessageCheck(preset, self.max_age_ns, self.stamp_source)
        self.dropped: Counter[tuple[str, str]] = Counter()
        self._seen: set[tuple[str, int, int]] = set()  # bad records counted already (a window can overlap the next)

    def build(self, index: int, t_ns: int, records: Mapping[str, Sequence[Record]],
              to_msg: Callable[[str, Record], object]) -> Tick:
        """The tick at t_ns; `to_msg(key, record)` returns the record's message (decoding it if needed)."""
        tick = Tick(index=index, t_ns=t_ns)
        found: dict[str, list[Record]] = {}
        for key in self.topics:  # stamps first: they need no decoding, and a stale stream decodes nothing
            dropped: list[str] = []
            found[key] = [rec for rec in candidates(records.get(key, ()), t_ns, self.max_age_ns, self.stamp_source,
                                                    self.latency_ns) if self._passes(key, rec, None, dropped)]
            if not found[key]:
                return self._stale(tick, key, t_ns, dropped)
        picked: dict[str, object] = {}
        try:
            for key in self.topics:
                dropped = []
                pick = self._guard(key, t_ns, lambda k=key, d=dropped: self._first_good(k, found[k], to_msg, d))
                if pick is None:
                    return self._stale(tick, key, t_ns, dropped)
                tick.stamps_ns[key], picked[key] = pick[0].time(self.stamp_source), pick[1]
            for cam in CAMERAS:
                tick.images[cam] = self._guard(cam, t_ns, lambda m=picked[cam]: decode_image(m, self.image_size))
            tick.state = self._guard("state", t_ns, lambda: assemble_state([picked[s.topic] for s in self.preset.state],
                                                                           self.preset.state))
        except _TickProblem as problem:
            tick.problem, tick.problem_key, tick.problem_kind = str(problem), problem.key, problem.kind
            tick.images.clear()
        return tick

    def first(self, key: str, records: Iterable[Record], to_msg: Callable[[str, Record], object]) -> Record | None:
        """The first of `records` (in the order given) that is `good`: the streams' first good messages
        anchor the ticks, offline as live, where the node never buffers a bad one. Without a good one,
        the first record: its ticks are then each stale, saying what was dropped, where a live node
        would not tick at all."""
        fallback = None
        for rec in records:
            fallback = fallback or rec
            if self.good(key, rec, to_msg):
                return rec
        return fallback

    def good(self, key: str, rec: Record, to_msg: Callable[[str, Record], object]) -> bool:
        """Whether the record passes the check (counted and warned if not); one that does not decode is not."""
        try:
            return self._passes(key, rec, None, []) and self._passes(key, rec, to_msg(key, rec), [])
        except ArmError:
            return False

    def _first_good(self, key: str, recs: Sequence[Record], to_msg: Callable[[str, Record], object],
                    dropped: list[str]) -> tuple[Record, object] | None:
        """The latest candidate whose message passes the check, with its message; bad ones cost one decode."""
        for rec in recs:
            msg = to_msg(key, rec)
            if self._passes(key, rec, msg, dropped):
                return rec, msg
        return None

    def _passes(self, key: str, rec: Record, msg: object | None, dropped: list[str]) -> bool:
        """Whether the record passes the check (its stamp alone while `msg` is None); a bad one is counted
        once, warned once per (stream, kind) and its kind added to `dropped`."""
        problem = self.check.stamp(rec.stamp_ns, rec.recv_ns) if msg is None else self.check.content(key, msg)
        if problem is None:
            return True
        dropped.append(problem.kind)
        if (key, rec.recv_ns, rec.stamp_ns) not in self._seen:
            self._seen.add((key, rec.recv_ns, rec.stamp_ns))
            self.dropped[key, problem.kind] += 1
        self.warn((key, problem.kind), f"{self.source}: {self.topics[key]} at {seconds(rec.recv_ns)}: {problem.text} "
                  f"({problem.kind}); such messages are passed over for the latest good one")
        return False

    def _stale(self, tick: Tick, key: str, t_ns: int, dropped: Sequence[str]) -> Tick:
        """Tick t cannot be used: no (good) message of stream `key` in the max_age before it."""
        why = f"no message in the {self.max_age_ns / NS:.2f} s before the tick"
        if dropped:
            why = f"no good message in the {self.max_age_ns / NS:.2f} s before the tick: {len(dropped)} dropped " \
                  f"({', '.join(sorted(set(dropped)))})"
        tick.problem = f"{self.topics[key]} stale ({why})"
        tick.problem_key, tick.problem_kind = key, "stale"
        self.warn((key, "stale"), f"{self.source}: {self.topics[key]} at {seconds(t_ns)}: {tick.problem}; "
                  "such ticks are skipped")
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
