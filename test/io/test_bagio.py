"""Bag round trips (both storages, every image encoding) and each kind of bad input."""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from arm_ros.core.errors import BagError
from arm_ros.core.presets import CAMERAS
from arm_ros.core.sampling import Sampling
from arm_ros.core.time import NS
from arm_ros.io import BagWriter, EpisodeReader, image_msg, joint_state_msg
from arm_ros.io.discover import find_bags
from arm_ros.testing.synthetic import (
    SyntheticSpec,
    frame_level,
    joint_value,
    synthetic_frame,
    write_synthetic,
)

ENCODINGS = ["rgb8", "bgr8", "mono8", "rgba8", "bgra8", "jpeg", "png"]


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
@pytest.mark.parametrize("encoding", ENCODINGS)
def test_round_trip(tmp_path: Path, trossen, storage: str, encoding: str):
    spec = SyntheticSpec(duration_s=3.0, encoding=encoding, storage=storage)
    bag = write_synthetic(tmp_path / "ep", trossen, spec)
    with EpisodeReader(bag, trossen, Sampling(max_age_s=0.5)) as reader:
        ticks = list(reader.ticks())
    # frames at 0.0 .. 2.9 s received 2 ms late (within the 50 ms allowance): ticks on the stamps
    assert [round((t.t_ns - spec.start_ns) / NS, 3) for t in ticks] == [0.0, 1.0, 2.0]
    assert all(t.valid for t in ticks), [t.problem for t in ticks]
    for tick in ticks:
        k = round((tick.t_ns - spec.start_ns) / NS * spec.camera_hz)
        for c, cam in enumerate(CAMERAS):
            img = tick.images[cam]
            assert img.shape == (spec.height, spec.width, 3) and img.dtype == np.uint8
            expected = synthetic_frame(k, spec.width, spec.height, c)
            if encoding == "mono8":
                assert abs(int(img[0, 0, 0]) - frame_level(k)) <= 12
            else:
                assert np.abs(img.astype(int) - expected).mean() <= (6 if encoding == "jpeg" else 0)
        t_state = tick.stamps_ns["/follower_left/joint_states"]
        assert t_state == tick.t_ns  # the 50 Hz sample stamped at the tick
        assert np.allclose(tick.state, [joint_value(j, t_state) for j in range(14)], atol=1e-6)


def test_standalone_mcap_and_folder_discovery(tmp_path: Path, agilex):
    write_synthetic(tmp_path / "set" / "a.mcap", agilex, standalone=True)
    write_synthetic(tmp_path / "set" / "b", agilex, SyntheticSpec(storage="sqlite3"))
    (tmp_path / "set" / "notes.txt").write_text("not a bag")
    bags = find_bags([tmp_path / "set"])
    assert [b.name for b in bags] == ["a.mcap", "b"]
    with EpisodeReader(bags[0], agilex) as reader:
        assert reader.name == "a" and len(list(reader.ticks())) == 3


def test_image_size_resizes_at_decode(tmp_path: Path, trossen):
    bag = write_synthetic(tmp_path / "ep", trossen, SyntheticSpec(encoding="jpeg"))
    with EpisodeReader(bag, trossen, image_size=(32, 24)) as reader:
        tick = next(reader.ticks())
    assert tick.images["high"].shape == (24, 32, 3)


def test_receive_time_mode(tmp_path: Path, trossen):
    spec = SyntheticSpec(latency_ns=300_000_000)  # 0.3 s transport delay
    bag = write_synthetic(tmp_path / "ep", trossen, spec)
    with EpisodeReader(bag, trossen, Sampling(stamp_source="receive", max_age_s=0.5)) as reader:
        tick = next(reader.ticks())
    assert all(t == tick.t_ns for t in tick.stamps_ns.values())  # first tick is at the last first-arrival
    with EpisodeReader(bag, trossen, Sampling(stamp_source="header", max_age_s=0.2)) as reader:
        ticks = list(reader.ticks())
    assert not any(t.valid for t in ticks)  # every message is 0.3 s old when it arrives
    assert "stale" in ticks[0].problem


def test_stale_camera_skips_ticks_and_says_which(tmp_path: Path, trossen):
    spec = SyntheticSpec(duration_s=4.0, stop_camera_after_s={"left_wrist": 1.5})
    bag = write_synthetic(tmp_path / "ep", trossen, spec)
    with EpisodeReader(bag, trossen) as reader:
        ticks = list(reader.ticks())
        assert [t.valid for t in ticks] == [True, True, False, False]
        assert ticks[2].problem.startswith("/cam_left_wrist/camera/color/image_rect_raw stale")
        assert any("cam_left_wrist" in w and "3.0" not in w for w in reader.warnings)


def test_missing_topic_lists_what_the_bag_has(tmp_path: Path, trossen, agilex):
    bag = write_synthetic(tmp_path / "ep", trossen)
    with pytest.raises(BagError, match=r"camera 'high' needs /camera_f/color/image_raw .*bag has: /cam_high"):
        EpisodeReader(bag, agilex)


def write_events(path: Path, trossen, state_fn, encoding="rgb8", duplicate=False, reorder=False):
    """A 2 s bag whose joint messages come from state_fn(k) -> (names, positions)."""
    with BagWriter(path) as writer:
        for k in range(20):
            t = NS + k * NS // 10
            for cam in CAMERAS:
                msg = image_msg(t, synthetic_frame(k, 16, 12), "rgb8")
                msg.encoding = encoding
                writer.write(trossen.cameras[cam], t, msg)
            for src in trossen.state:
                names, pos = state_fn(k)
                stamp = t - NS * 15 // 100 if (reorder and k == 5) else t
                writer.write(src.topic, t, joint_state_msg(stamp, names, pos))
                if duplicate:
                    writer.write(src.topic, t + 1000, joint_state_msg(stamp, names, pos))
    return path


def test_wrong_joint_count_and_nan(tmp_path: Path, trossen):
    names = list(trossen.state[0].names)
    bag = write_events(tmp_path / "short", trossen, lambda k: (names[:6], [0.0] * 6))
    with EpisodeReader(bag, trossen) as reader:
        ticks = list(reader.ticks())
        warnings = "\n".join(reader.warnings)
    assert ticks and not any(t.valid for t in ticks)  # every message passed over: the stream is stale, saying why
    assert "/follower_left/joint_states stale" in ticks[0].problem and "(state_names)" in ticks[0].problem
    assert f"{bag}: /follower_left/joint_states at 1.000 s: joints ['gripper'] missing" in warnings, warnings

    # NaN from 1.5 s: every message of tick 2 s (a NaN after a good one in the window would pass over to it)
    bag = write_events(tmp_path / "nan", trossen, lambda k: (names, [np.nan if k > 4 else 0.0] * 7))
    with EpisodeReader(bag, trossen) as reader:
        ticks = list(reader.ticks())
        warnings = "\n".join(reader.warnings)
    assert [t.valid for t in ticks] == [True, False]
    assert "stale" in ticks[1].problem and "(state_nonfinite)" in ticks[1].problem
    assert "non-finite joint positions" in warnings, warnings


def test_unknown_encoding_names_topic(tmp_path: Path, trossen):
    names = list(trossen.state[0].names)
    bag = write_events(tmp_path / "yuv", trossen, lambda k: (names, [0.0] * 7), encoding="yuv422")
    with EpisodeReader(bag, trossen) as reader:
        ticks = list(reader.ticks())
        warnings = "\n".join(reader.warnings)
    assert not ticks[0].valid and "(image_encoding)" in ticks[0].problem
    assert "/cam_high/camera/color/image_rect_raw at 1.000 s: unsupported Image encoding 'yuv422'" in warnings, warnings


def test_out_of_order_and_duplicate_stamps_warn(tmp_path: Path, trossen):
    names = list(trossen.state[0].names)
    bag = write_events(tmp_path / "dup", trossen, lambda k: (names, [0.0] * 7), duplicate=True, reorder=True)
    with EpisodeReader(bag, trossen, Sampling(max_age_s=0.9)) as reader:
        ticks = list(reader.ticks())
        warnings = "\n".join(reader.warnings)
    assert all(t.valid for t in ticks)
    assert "/follower_left/joint_states at 1.500 s: header stamps out of order" in warnings
    assert "duplicate header stamp" in warnings


def test_corrupt_bag_is_a_clear_error(tmp_path: Path, trossen):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"\x89MCAP0\r\n" + b"garbage" * 100)
    with pytest.raises(BagError, match=f"{bad}: cannot open bag"):
        EpisodeReader(bad, trossen)
    with pytest.raises(BagError, match="no such file"):
        find_bags([tmp_path / "missing"])


def test_truncated_mcap_yields_the_readable_part(tmp_path: Path, trossen):
    """A recorder killed mid-write leaves an MCAP without its index and footer."""
    bag = write_synthetic(tmp_path / "ep", trossen, SyntheticSpec(duration_s=6.0, width=160, height=120))
    damaged = tmp_path / "damaged"
    shutil.copytree(bag, damaged)
    data = damaged / "ep.mcap"
    data.write_bytes(data.read_bytes()[: int(data.stat().st_size * 0.6)])
    before = data.read_bytes()
    with EpisodeReader(damaged, trossen) as reader:
        ticks = [t for t in reader.ticks() if t.valid]
        assert 2 <= len(ticks) <= 4
        assert any("damaged" in w and "the episode is cut to" in w for w in reader.warnings)
    assert data.read_bytes() == before  # the input is never touched


def test_sqlite3_bag_without_metadata_is_read(tmp_path: Path, trossen):
    """rosbag2 writes metadata.yaml on close; a killed recorder leaves only the database."""
    bag = write_synthetic(tmp_path / "ep", trossen, SyntheticSpec(storage="sqlite3"))
    (bag / "metadata.yaml").unlink()
    assert find_bags([tmp_path]) == [bag]
    with EpisodeReader(bag, trossen) as reader:
        assert sum(t.valid for t in reader.ticks()) == 3
        assert reader.warnings[0] == f"{bag}: no metadata.yaml (a killed recorder?): reading ep.db3"


def test_truncated_sqlite3_is_a_clear_error(tmp_path: Path, trossen):
    bag = write_synthetic(tmp_path / "ep", trossen, SyntheticSpec(storage="sqlite3", width=160, height=120))
    data = bag / "ep.db3"
    data.write_bytes(data.read_bytes()[: data.stat().st_size // 2])
    with pytest.raises(BagError, match=f"{data}: cannot open bag: .*malformed") as info:
        EpisodeReader(bag, trossen)
    assert str(info.value).count(str(bag)) == 1  # the path is named once


def test_writer_is_atomic(tmp_path: Path, trossen):
    dest = tmp_path / "out"
    with pytest.raises(RuntimeError):
        with BagWriter(dest) as writer:
            writer.write("/x", NS, joint_state_msg(NS, ["a"], [1.0]))
            raise RuntimeError("interrupted")
    assert not dest.exists() and list(tmp_path.iterdir()) == []


def write_lagging(path: Path, trossen, camera_lag_ns) -> Path:
    """A 2 s bag, cameras at 10 Hz and joint states at 50 Hz from t = 1 s, joint states received 2 ms
    after their stamps and frame k of camera `cam` `camera_lag_ns(cam, k)` after its stamp."""
    with BagWriter(path) as writer:
        for k in range(100):
            t = NS + k * NS // 50
            if k % 5 == 0:
                for cam in CAMERAS:
                    writer.write(trossen.cameras[cam], t + camera_lag_ns(cam, k // 5),
                                 image_msg(t, synthetic_frame(k, 16, 12), "rgb8"))
            for src in trossen.state:
                names = list(src.names) or [f"joint{i}" for i in range(max(src.indices) + 1)]
                writer.write(src.topic, t + 2_000_000, joint_state_msg(t, names, [0.0] * len(names)))
    return path


def test_messages_arriving_after_the_latency_allowance_are_not_used(tmp_path: Path, trossen):
    """A frame stamped at the tick but received 80 ms later was not available to a live node."""
    bag = write_lagging(tmp_path / "ep", trossen, lambda cam, k: 80_000_000 if k else 2_000_000)
    with EpisodeReader(bag, trossen, Sampling(latency_s=0.05)) as reader:
        tick = list(reader.ticks())[1]
    assert tick.stamps_ns["high"] == tick.t_ns - NS // 10  # the previous frame, already received
    with EpisodeReader(bag, trossen, Sampling(latency_s=0.1)) as reader:
        tick = list(reader.ticks())[1]
    assert tick.stamps_ns["high"] == tick.t_ns


def test_a_first_frame_received_late_does_not_make_the_first_tick_stale(tmp_path: Path, trossen):
    """The first tick is the first instant at which every stream has a message that counts: a camera's
    first frames received late (a live subscriber's first samples often are: 0.3, 0.25 and 0.15 s after
    their stamps) moves it to 0.25 s later (latency allowance 0.05 s), where the first one counts,
    instead of a stale tick 0."""
    lags = {0: 300_000_000, 1: 250_000_000, 2: 150_000_000}
    bag = write_lagging(tmp_path / "ep", trossen, lambda cam, k: lags.get(k, 2_000_000) if cam == "high" else 2_000_000)
    with EpisodeReader(bag, trossen, Sampling(latency_s=0.05)) as reader:
        ticks = list(reader.ticks())
    assert ticks[0].t_ns == NS + 250_000_000 and all(t.valid for t in ticks), [t.problem for t in ticks]
    assert ticks[0].stamps_ns["high"] == NS  # the only frame received by the tick + 0.05 s
