"""at_camera_rate: the live fuzz bench's 30 Hz x 640x480 cameras are the sample's frames, enlarged and repeated
at new stamps, with the sample's joint states, gaps and ticks unchanged."""
from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np

from arm_ros.core.images import decode_image
from arm_ros.core.time import NS
from arm_ros.io.reader import EpisodeReader
from arm_ros.io.recording import open_recording
from arm_ros.io.typestore import COMPRESSED_IMAGE, typestore
from arm_ros.testing.fuzz import at_camera_rate
from arm_ros.testing.synthetic import SyntheticSpec, write_synthetic

ROOT = Path(__file__).resolve().parents[2]


def _messages(bag: Path) -> dict[str, list[tuple[int, int, object, bytes]]]:
    """topic -> (receive time, header stamp, message, raw) in bag order."""
    store, out = typestore(), defaultdict(list)
    recording = open_recording(bag)
    try:
        for conn, t_ns, raw in recording.messages(list(recording.connections)):
            msg = store.deserialize_cdr(raw, conn.msgtype)
            out[conn.topic].append((t_ns, msg.header.stamp.sec * NS + msg.header.stamp.nanosec, msg, bytes(raw)))
    finally:
        recording.close()
    return out


def test_the_sample_at_30_hz_and_640x480_repeats_its_frames_and_keeps_its_joints_and_ticks(tmp_path, trossen):
    src = ROOT / "bags" / "episode_0901_drop"
    got, before = _messages(at_camera_rate(src, tmp_path / "b30", 30.0, (640, 480))), _messages(src)
    start = min(m[0][1] for m in before.values())
    for topic, source in before.items():
        if source[0][2].__msgtype__ != COMPRESSED_IMAGE:
            assert [m[3] for m in got[topic]] == [m[3] for m in source], topic  # copied unread
            continue
        frames = got[topic]
        assert [s for _, s, _, _ in frames] == [start + round(j * NS / 30) for j in range(416)], topic
        assert all(t == s for t, s, _, _ in frames)  # as late after the stamp as the sample's frames (0)
        for k in (0, 33, 69):  # source frame k is output frames 6k..6k+5, each the frame enlarged
            want = decode_image(source[k][2], (640, 480)).astype(int)
            for _, _, msg, _ in frames[6 * k: 6 * k + 6]:
                img = decode_image(msg)
                assert img.shape == (480, 640, 3) and msg.format == "jpeg"
                assert np.abs(img.astype(int) - want).mean() < 3, (topic, k)
    with EpisodeReader(src, trossen) as a, EpisodeReader(tmp_path / "b30", trossen) as b:
        assert a.tick_times() == b.tick_times() and len(a.tick_times()) == 14


def test_a_gap_in_a_camera_stays_a_gap(tmp_path, trossen):
    spec = SyntheticSpec(duration_s=3.0, camera_hz=5.0, encoding="jpeg", stop_camera_after_s={"high": 1.0})
    bag = at_camera_rate(write_synthetic(tmp_path / "src", trossen, spec), tmp_path / "b30", 30.0, (128, 96))
    got = _messages(bag)
    high = [s - spec.start_ns for _, s, _, _ in got[trossen.cameras["high"] + "/compressed"]]
    wrist = [s - spec.start_ns for _, s, _, _ in got[trossen.cameras["left_wrist"] + "/compressed"]]
    assert high == [round(j * NS / 30) for j in range(30)]  # the last frame (0.8 s) for one period, then none
    assert wrist == [round(j * NS / 30) for j in range(len(wrist))] and len(wrist) == 90
