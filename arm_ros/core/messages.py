"""The cheap per-message check that the live node's intake and the offline sampler share.

A malformed message mixed into a good stream must cost that message only, not the tick it happens to
be the latest at: the node drops it before buffering, and the sampler passes over it to the latest
good one, so a bag recorded with bad messages in it annotates as the node published live. The check
reads no pixel (image geometry, encoding, the compressed data's signature and end marker), so the
intake can run it on every frame; what only decoding reveals stays a problem of the tick.

Kinds (stable strings, /diagnostics shows them as `dropped_<kind>`): see KINDS.
"""
from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

from arm_ros.core.images import compressed_problem, raw_problem
from arm_ros.core.presets import CAMERAS, Preset, StateSource
from arm_ros.core.time import NS, seconds

# A stamp may lead its arrival by this much: on sim time, a node starved for a moment takes in the messages
# queued meanwhile before the /clock that came with them, so their arrival reads up to the stall early (0.6 s
# seen on a loaded 2-core machine, where max_age, 0.5 s, flagged good messages)
FUTURE_S = 2.0
KINDS = ("image_geometry", "image_encoding", "compressed_format", "compressed_truncated", "state_count",
         "state_names", "state_nonfinite", "stamp_zero", "stamp_future")


@dataclass(frozen=True)
class Problem:
    """What is wrong with one message: a kind (one of KINDS) and one line saying what."""

    kind: str
    text: str


def stamp_problem(stamp_ns: int, recv_ns: int, max_age_ns: int) -> Problem | None:
    """A header stamp that is unset (zero), or ahead of the message's arrival by more than max_age and
    FUTURE_S: a clock that cannot be the sender's, which would anchor ticks in the future."""
    if stamp_ns == 0:
        return Problem("stamp_zero", "header stamp is zero (unset)")
    if stamp_ns - recv_ns > max(max_age_ns, round(FUTURE_S * NS)):
        return Problem("stamp_future", f"header stamp {seconds(stamp_ns)} is {(stamp_ns - recv_ns) / NS:.3f} s "
                                       f"ahead of its arrival at {seconds(recv_ns)}")
    return None


def image_problem(msg: object) -> Problem | None:
    """An Image or CompressedImage the decoder cannot take, judged without decoding (core.images)."""
    found = compressed_problem(msg) if hasattr(msg, "format") else raw_problem(msg)
    return None if found is None else Problem(*found)


def state_problem(msg: object, src: StateSource) -> Problem | None:
    """A JointState that cannot give `src`'s joints: names missing ("state_names"), positions that do not
    match the names or are too few for the indices ("state_count"), a joint not finite ("state_nonfinite")."""
    position, values = msg.position, None
    if src.names:
        names = list(msg.name)
        missing = [n for n in src.names if n not in names]
        if missing:
            return Problem("state_names", f"joints {missing} missing (message has {names})")
        if len(position) != len(names):
            return Problem("state_count", f"{len(names)} names but {len(position)} positions")
        values = [float(position[names.index(n)]) for n in src.names]
    else:
        if len(position) <= max(src.indices):
            return Problem("state_count", f"{len(position)} joint positions, preset needs {max(src.indices) + 1}")
        values = [float(position[i]) for i in src.indices]
    if not all(math.isfinite(v) for v in values):
        return Problem("state_nonfinite", f"non-finite joint positions {values}")
    return None


class MessageCheck:
    """The check of each stream of a preset: stream key (a camera of CAMERAS, or a state topic) -> Problem.

    Stamps are judged only with `stamp_source` "header": in receive-time mode a stamp is never used,
    and a driver that leaves it unset is why one picks that mode."""

    def __init__(self, preset: Preset, max_age_ns: int, stamp_source: str) -> None:
        self.states: Mapping[str, StateSource] = {s.topic: s for s in preset.state}
        self.max_age_ns, self.stamps = max_age_ns, stamp_source == "header"

    def stamp(self, stamp_ns: int, recv_ns: int) -> Problem | None:
        """The part that needs no message, only its stamp and arrival (the offline reader has both unread)."""
        return stamp_problem(stamp_ns, recv_ns, self.max_age_ns) if self.stamps else None

    def content(self, key: str, msg: object) -> Problem | None:
        if key in CAMERAS:
            return image_problem(msg)
        return state_problem(msg, self.states[key])

    def __call__(self, key: str, msg: object, stamp_ns: int, recv_ns: int) -> Problem | None:
        return self.stamp(stamp_ns, recv_ns) or self.content(key, msg)
