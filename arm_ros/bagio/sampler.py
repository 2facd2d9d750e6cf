"""The one tick sampler: from each stream's candidate messages to a Tick (pick, decode, assemble).

EpisodeReader feeds it records read from a bag (decoded from CDR on demand); the reward node feeds
it the messages its subscriptions buffered. Same picks, same decoder, same state assembly, same
problems: that is what makes offline annotation equal to what the node publishes live.
"""
from __future__ import annotations

import struct
from collections.abc import Callable, Mapping, Sequence

from arm_ros.bagio.images import decode_image
from arm_ros.episode import NS, Record, Tick, assemble_state, pick_latest, seconds
from arm_ros.errors import ArmError, StateError
from arm_ros.presets import CAMERAS, Preset

Warn = Callable[[tuple[str, str], str], None]


class _TickProblem(Exception):
    """Internal: one tick cannot be used; carries the stream and the kind of problem."""

    def __init__(self, key: str, kind: str, text: str) -> None:
        super().__init__(text)
        self.key, self.kind = key, kind


class TickSampler:
    def __init__(self, preset: Preset, topics: Mapping[str, str], *, max_age_ns: int, stamp_source: str,
                 latency_ns: int, image_size: tuple[int, int] | None, source: str, warn: Warn) -> None:
        self.preset, self.topics = preset, dict(topics)  # stream key -> topic name
        self.max_age_ns, self.stamp_source, self.latency_ns = max_age_ns, stamp_source, latency_ns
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
