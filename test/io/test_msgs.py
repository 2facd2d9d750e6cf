"""arm_ros_msgs: one schema for rclpy and rosbags, and a real two-process exchange over DDS."""
import json
import subprocess
import sys
from pathlib import Path

import pytest

from helpers.dds import spin_until

from arm_ros.io import BagWriter
from arm_ros.io.reader import Reader
from arm_ros.io.typestore import ARM_REWARD, INTERVENTION_EVENT, header, typestore

pytestmark = pytest.mark.ros


def test_rosbags_and_rosidl_agree_on_type_hashes():
    share = Path(sys.prefix) / "share" / "arm_ros_msgs" / "msg"
    for typename in (ARM_REWARD, INTERVENTION_EVENT):
        description = json.loads((share / f"{typename.split('/')[-1]}.json").read_text())
        rosidl_hash = next(h["hash_string"] for h in description["type_hashes"] if h["type_name"] == typename)
        assert typestore().hash_rihs01(typename) == rosidl_hash


def test_arm_reward_constants_match():
    from arm_ros_msgs.msg import ArmReward, InterventionEvent

    assert (ArmReward.ADVANTAGE_REGRESS, ArmReward.ADVANTAGE_STAGNANT, ArmReward.ADVANTAGE_PROGRESS) == (-1, 0, 1)
    assert InterventionEvent.KIND_TAKEOVER_END == 3


def test_arm_reward_bag_round_trip(tmp_path):
    store = typestore()
    reward_cls = store.types[ARM_REWARD]
    msg = reward_cls(header=header(5_000_000_000), advantage=1,
                     advantage_probs=__import__("numpy").array([0.1, 0.2, 0.7], dtype="float32"),
                     completion=0.25, progress=0.5, window_stamps=[header(4_000_000_000).stamp],
                     model_id="m")
    with BagWriter(tmp_path / "r.mcap", standalone=True) as writer:
        writer.write("/arm/reward", 5_000_000_000, msg)
    with Reader(tmp_path / "r.mcap") as reader:
        ((conn, t, raw),) = list(reader.messages())
        back = store.deserialize_cdr(raw, conn.msgtype)
    assert conn.msgtype == ARM_REWARD and t == 5_000_000_000
    assert back.advantage == 1 and back.model_id == "m" and abs(back.completion - 0.25) < 1e-7
    assert back.window_stamps[0].sec == 4


def test_two_process_pub_sub_over_dds(rclpy_context):
    from arm_ros_msgs.msg import ArmReward
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    # Both sides keep every message (depth > count) and the writer keeps them for a reader that matches late:
    # on a busy machine the reader may learn of the writer after the first messages went out, and a
    # depth-10 queue overflows while the test process waits for a core.
    EXCHANGE_QOS = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE,
                              durability=DurabilityPolicy.TRANSIENT_LOCAL)

    node = rclpy_context.create_node("test_arm_reward_sub")
    received: list[ArmReward] = []
    node.create_subscription(ArmReward, "/test/reward", received.append, EXCHANGE_QOS)
    helper = Path(__file__).parents[1] / "helpers" / "pub_arm_reward.py"
    proc = subprocess.Popen([sys.executable, str(helper), "20"])
    try:
        assert spin_until(node, lambda: len(received) == 20, timeout_s=30), f"got {len(received)} of 20"
    finally:
        proc.wait(timeout=30)
        node.destroy_node()
    assert proc.returncode == 0
    assert [m.header.stamp.sec for m in received] == list(range(100, 120))
    last = received[-1]
    assert last.advantage == 0 and last.model_id == "test-model"
    assert [round(float(p), 3) for p in last.advantage_probs] == [0.1, 0.2, 0.7]
    assert [s.sec for s in last.window_stamps] == list(range(115, 120))
