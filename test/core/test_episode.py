import numpy as np
import pytest

from arm_ros.core.errors import StateError
from arm_ros.core.presets import load_preset
from arm_ros.core.sampling import Record, assemble_state, pick_latest, tick_times
from arm_ros.core.time import NS


def rec(stamp_s, recv_s):
    return Record(stamp_ns=round(stamp_s * NS), recv_ns=round(recv_s * NS))


def test_pick_latest_is_causal_and_respects_max_age():
    records = [rec(0.1, 0.15), rec(0.5, 0.55), rec(0.9, 1.05)]
    t = NS  # tick at 1.0 s: the 0.9 s frame was received only at 1.05 s
    assert pick_latest(records, t, NS // 2, "header").stamp_ns == round(0.5 * NS)
    assert pick_latest(records, t, NS // 4, "header") is None  # 0.5 s frame is 0.5 s old
    assert pick_latest(records, round(1.1 * NS), NS // 2, "header").stamp_ns == round(0.9 * NS)


def test_pick_latest_header_vs_receive():
    # stamps out of order relative to arrival: header mode takes the newest stamp
    records = [rec(0.8, 0.85), rec(0.7, 0.9)]
    assert pick_latest(records, NS, NS, "header").stamp_ns == round(0.8 * NS)
    assert pick_latest(records, NS, NS, "receive").stamp_ns == round(0.7 * NS)


def test_duplicate_stamps_take_the_last_received():
    records = [rec(0.5, 0.6), rec(0.5, 0.7)]
    assert pick_latest(records, NS, NS, "header").recv_ns == round(0.7 * NS)


def test_tick_times():
    assert tick_times(0, 3 * NS, 1.0) == [0, NS, 2 * NS, 3 * NS]
    assert tick_times(0, 2 * NS - 1, 1.0) == [0, NS]
    assert tick_times(5, 4, 1.0) == []


class JS:
    def __init__(self, name, position):
        self.name, self.position = name, position


def test_assemble_state_by_name_and_index():
    trossen = load_preset("trossen_aloha")
    names = ["left_finger", *trossen.state[0].names, "right_finger"]
    left = JS(names, [9.0, *range(7), 9.0])
    right = JS(names, [9.0, *range(10, 17), 9.0])
    state = assemble_state([left, right], trossen.state)
    assert state.dtype == np.float32 and state.tolist() == [*range(7), *range(10, 17)]
    agilex = load_preset("agilex")
    state = assemble_state([JS([], list(range(7))), JS([], list(range(7, 14)))], agilex.state)
    assert state.tolist() == list(range(14))


def test_assemble_state_errors_name_the_topic():
    agilex = load_preset("agilex")
    with pytest.raises(StateError, match="/puppet/joint_right: 6 joint positions, preset needs 7"):
        assemble_state([JS([], list(range(7))), JS([], list(range(6)))], agilex.state)
    with pytest.raises(StateError, match="/puppet/joint_left: non-finite"):
        assemble_state([JS([], [np.nan] * 7), JS([], list(range(7)))], agilex.state)
    trossen = load_preset("trossen_aloha")
    with pytest.raises(StateError, match=r"joints \['gripper'\] missing"):
        assemble_state([JS(list(trossen.state[0].names[:6]), [0.0] * 6)] * 2, trossen.state)
