"""The per-message check (core.messages) on each malformed kind, without DDS: what the node drops at intake
and the sampler passes over; a good message of each type passes, and the decoder agrees with the check."""
from __future__ import annotations

import numpy as np
import pytest

from arm_ros.core.errors import ImageError
from arm_ros.core.images import decode_image
from arm_ros.core.messages import FUTURE_S, KINDS, MessageCheck, stamp_problem
from arm_ros.core.sampling import Record, Sampling, TickSampler
from arm_ros.core.time import NS
from arm_ros.io.writer import compressed_msg, image_msg, joint_state_msg

T = 5 * NS
RGB = np.random.default_rng(0).integers(0, 255, (24, 32, 3), dtype=np.uint8)


def raw(**fields) -> object:
    msg = image_msg(T, RGB, "rgb8")
    for name, value in fields.items():
        setattr(msg, name, value)
    return msg


def compressed(fmt: str = "jpeg", cut: int | None = None, data: bytes | None = None, name: str | None = None) -> object:
    msg = compressed_msg(T, RGB, fmt)
    if data is not None or cut is not None:
        msg.data = np.frombuffer(data if data is not None else msg.data.tobytes()[:cut], np.uint8)
    msg.format = name or fmt
    return msg


@pytest.fixture
def check(trossen) -> MessageCheck:
    return MessageCheck(trossen, NS // 2, "header")


CAMERA_CASES = {
    "image_geometry": [raw(step=32 * 3 - 1), raw(height=25), raw(data=np.zeros(10, np.uint8)), raw(width=0)],
    "image_encoding": [raw(encoding="yuv422"), raw(encoding="16UC1")],
    "compressed_format": [compressed(name="bmp"), compressed(data=bytes(range(200))),
                          compressed(data=b"BM" + bytes(500))],
    "compressed_truncated": [compressed(cut=300), compressed("png", cut=200), compressed(data=b""),
                             compressed(data=b"\xff")],
}


@pytest.mark.parametrize("kind", list(CAMERA_CASES))
def test_each_malformed_image_kind_is_caught_without_decoding(check, kind):
    for msg in CAMERA_CASES[kind]:
        problem = check("high", msg, T, T)
        assert problem is not None and problem.kind == kind, (kind, problem)
        assert problem.text and "\n" not in problem.text
        with pytest.raises(ImageError):  # the decoder refuses each of them too: the check drops nothing it could use
            decode_image(msg)


def test_good_images_pass(check):
    padded = raw(step=32 * 3 + 4, data=np.zeros(24 * (32 * 3 + 4), np.uint8))
    zero_padded_jpeg = compressed(data=compressed().data.tobytes() + bytes(16))
    for msg in (raw(), padded, compressed(), compressed("png"), compressed(name="rgb8; jpeg compressed bgr8"),
                zero_padded_jpeg):
        assert check("left_wrist", msg, T, T) is None
        assert decode_image(msg).shape[2] == 3


def test_each_malformed_state_kind(check, trossen):
    src = trossen.state[0]
    names = list(src.names)
    cases = {
        "state_count": [(names, [0.0] * 6), (names, [0.0] * 20), (names + ["extra"] * 13, [0.0] * 7)],
        "state_names": [(names[:6], [0.0] * 6), (["a"] * 7, [0.0] * 7)],
        "state_nonfinite": [(names, [0.0] * 6 + [np.nan]), (names, [np.inf] + [0.0] * 6)],
    }
    for kind, messages in cases.items():
        for joint_names, position in messages:
            problem = check(src.topic, joint_state_msg(T, joint_names, position), T, T)
            assert problem is not None and problem.kind == kind, (kind, joint_names, position, problem)
    extra = joint_state_msg(T, ["finger"] + names, [np.nan] + [0.1] * 7)  # a NaN outside the preset's joints
    assert check(src.topic, extra, T, T) is None


def test_stamps_zero_or_ahead_of_arrival(check, trossen):
    msg = joint_state_msg(T, trossen.state[0].names, [0.0] * 7)
    assert check(trossen.state[0].topic, msg, 0, T).kind == "stamp_zero"
    assert check(trossen.state[0].topic, msg, T + 3 * NS, T).kind == "stamp_future"
    assert check(trossen.state[0].topic, msg, T + round(FUTURE_S * NS), T) is None  # a starved node's arrival reads early
    assert MessageCheck(trossen, 5 * NS, "header")(trossen.state[0].topic, msg, T + 3 * NS, T) is None  # < max_age
    assert check(trossen.state[0].topic, msg, T - 10 * NS, T) is None  # old is the sampler's business (stale)
    assert stamp_problem(T, T, NS // 2) is None
    receive = MessageCheck(trossen, NS // 2, "receive")  # stamps unused: an unset one is why one picks receive
    assert receive(trossen.state[0].topic, msg, 0, T) is None


def test_every_kind_is_covered():
    covered = set(CAMERA_CASES) | {"state_count", "state_names", "state_nonfinite", "stamp_zero", "stamp_future"}
    assert covered == set(KINDS)


def test_sampler_passes_over_a_bad_latest_message_to_the_latest_good_one(trossen):
    """The tick is built from the latest good message of each stream; the bad ones are counted once each
    and warned once per (stream, kind), even when two ticks' windows hold them."""
    warned: list[tuple[str, str]] = []
    sampler = TickSampler(trossen, {"high": "/h", "left_wrist": "/l", "right_wrist": "/r"} |
                          {s.topic: s.topic for s in trossen.state}, Sampling(max_age_s=0.9), image_size=None,
                          source="test", warn=lambda key, text: warned.append(key))
    frame = Record(T - NS // 10, T - NS // 10, msg=image_msg(T - NS // 10, RGB))
    records: dict[str, list[Record]] = {cam: [frame] for cam in ("high", "left_wrist", "right_wrist")}
    records["high"].append(Record(T, T, msg=raw(encoding="yuv422")))
    records["high"].append(Record(T + NS // 5, T, msg=raw()))  # stamp ahead of tick T: not a candidate yet
    for src in trossen.state:
        records[src.topic] = [Record(T - NS // 5, T - NS // 5, msg=joint_state_msg(T, src.names, [0.0] * 7)),
                              Record(T, T, msg=joint_state_msg(T, src.names, [np.nan] * 7))]
    for index, t in enumerate((T, T + NS // 2)):
        tick = sampler.build(index, t, records, lambda key, rec: rec.msg)
        assert tick.valid, tick.problem
    assert tick.stamps_ns["left_wrist"] == T - NS // 10 and tick.stamps_ns[trossen.state[0].topic] == T - NS // 5
    assert sampler.dropped == {("high", "image_encoding"): 1} | {(s.topic, "state_nonfinite"): 1
                                                                 for s in trossen.state}
    assert sorted(set(warned)) == sorted(sampler.dropped)  # the key the caller warns once by
    only_bad = dict(records, high=[Record(T, T, msg=raw(encoding="yuv422"))])
    tick = sampler.build(2, T, only_bad, lambda key, rec: rec.msg)
    assert tick.problem_kind == "stale" and "1 dropped (image_encoding)" in tick.problem, tick.problem
