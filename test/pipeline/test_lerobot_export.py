"""`arm export lerobot` read back without LeRobot (pyarrow and PyAV): the sample bags at a small size and a
low rate, frame for frame what `arm annotate --fps` weighs. The frames are checked against picks made here,
straight from the bags (rosbags), by the causal rule; LeRobot's own loader is test_lerobot_parity.py's."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import av
import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest

from arm_ros.cli import main
from arm_ros.core.images import decode_image
from arm_ros.core.resources import resolve_model
from arm_ros.core.time import stamp_ns
from arm_ros.io.reader import Reader
from arm_ros.io.writer import BagWriter
from arm_ros.io.typestore import typestore

BAGS = Path(__file__).resolve().parents[2] / "bags"
NAMES = ["episode_0900_regrasp", "episode_0901_drop", "episode_0902_stall"]
FPS, SIZE = 10, (32, 24)
TASK = "transfer the cube from the right gripper to the left gripper"  # the bundled model's only task
LATENCY_NS = 50_000_000  # core.sampling's default allowance
CAMS = ("high", "left_wrist", "right_wrist")
JOINTS = ("waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate", "gripper")


def export(out: Path, *extra) -> int:
    return main(["export", "lerobot", str(BAGS), "--preset", "trossen_aloha", "--fps", str(FPS), "--out", str(out),
                 *map(str, extra)])


@pytest.fixture(scope="module")
def exported(tmp_path_factory) -> Path:
    """The three sample bags at 10 fps, 32x24, AV1, with the bundled model's RA-BC progress."""
    root = tmp_path_factory.mktemp("export") / "dataset"
    assert export(root, "--size", "32x24", "--model", resolve_model(None), "--cache",
                  tmp_path_factory.mktemp("cache")) == 0
    return root


@pytest.fixture(scope="module")
def png(tmp_path_factory) -> Path:
    """One camera, images as PNG in the data table (--video none): lossless, so pixels compare exactly."""
    root = tmp_path_factory.mktemp("png") / "dataset"
    assert export(root, "--size", "32x24", "--video", "none", "--cameras", "high", "--task", "stack") == 0
    return root


def table(root: Path, name: str) -> dict:
    return pq.read_table(root / name).to_pydict()


def messages(bag: Path, topic: str) -> list[tuple[int, int, object]]:
    """(header stamp, log time, message) of every message on `topic`, read straight from the bag."""
    store = typestore()
    with Reader(bag) as r:
        conns = [c for c in r.connections if c.topic == topic]
        return [(stamp_ns(m.header.stamp), t, m) for c, t, raw in r.messages(connections=conns)
                for m in [store.deserialize_cdr(raw, c.msgtype)]]


def frame_times(bag: Path, fps: int = FPS) -> np.ndarray:
    """t0 + k / fps up to the last control message (annotate's --fps frames), from the bag's stamps."""
    stamps = np.array([s for s, _, _ in messages(bag, "/follower_left/joint_states")], np.int64)
    n = int(np.floor((stamps.max() - stamps.min()) * fps / 1e9 + 1e-9)) + 1
    return stamps.min() + np.round(np.arange(n) * 1e9 / fps).astype(np.int64)


def latest(msgs: list[tuple[int, int, object]], t: int) -> object:
    """The causal rule: the latest stamp at or before t among those received by t + latency (else the first)."""
    ok = [(s, r, i) for i, (s, r, _) in enumerate(msgs) if s <= t and r <= t + LATENCY_NS]
    return msgs[max(ok)[2] if ok else min((s, r, i) for i, (s, r, _) in enumerate(msgs))[2]][2]


def test_frames_indices_fps_and_tasks(exported):
    """Every episode has annotate's frame count (the export's annotation, mapping.json) and the bag's own
    (frame_times); index, frame_index, episode_index, timestamp and task_index run as LeRobot's do."""
    info = json.loads((exported / "meta" / "info.json").read_text())
    episodes = table(exported, "meta/episodes/chunk-000/file-000.parquet")
    data = table(exported, "data/chunk-000/file-000.parquet")
    mapping = json.loads((exported / "arm_annotation" / "mapping.json").read_text())["episodes"]
    lengths = [len(frame_times(BAGS / n)) for n in NAMES]
    assert episodes["length"] == lengths == [e["frames"] for e in mapping]
    bounds = np.concatenate([[0], np.cumsum(lengths)]).tolist()
    assert episodes["dataset_from_index"] == bounds[:-1] and episodes["dataset_to_index"] == bounds[1:]
    assert (info["codebase_version"], info["fps"], info["total_frames"], info["total_episodes"]) == \
        ("v3.0", FPS, sum(lengths), 3)
    assert data["index"] == list(range(sum(lengths)))
    assert data["frame_index"] == [k for n in lengths for k in range(n)]
    assert data["episode_index"] == [e for e, n in enumerate(lengths) for _ in range(n)]
    assert np.allclose(data["timestamp"], np.array(data["frame_index"]) / FPS, atol=1e-6)
    assert table(exported, "meta/tasks.parquet") == {"task_index": [0], "task": [TASK]}
    assert set(data["task_index"]) == {0} and episodes["tasks"] == [[TASK]] * 3
    assert info["features"]["observation.state"]["names"][:2] == ["left_waist", "left_shoulder"]
    for cam in CAMS:
        key = f"observation.images.cam_{cam}"
        assert episodes[f"videos/{key}/from_timestamp"] == [b / FPS for b in bounds[:-1]]
        assert info["features"][key]["shape"] == [SIZE[1], SIZE[0], 3]
        assert info["features"][key]["info"]["video.codec"] == "av1"


def joints(msg) -> list[float]:
    """trossen_aloha's joints of one arm, by name (its JointState carries the finger joints too)."""
    return [msg.position[list(msg.name).index(j)] for j in JOINTS]


def test_state_and_action_are_the_latest_messages_at_each_frame(exported):
    """State: both arms' latest JointState at or before each frame (picked here from the bag); action, with
    no leader topics in these bags: the next frame's state, the last frame its own."""
    data = table(exported, "data/chunk-000/file-000.parquet")
    state, action = np.array(data["observation.state"]), np.array(data["action"])
    start = 0
    for name in NAMES:
        times = frame_times(BAGS / name)
        arms = [messages(BAGS / name, f"/follower_{side}/joint_states") for side in ("left", "right")]
        want = np.array([[v for msgs in arms for v in joints(latest(msgs, t))] for t in times], np.float32)
        rows = slice(start, start + len(times))
        assert np.array_equal(state[rows], want)
        assert np.array_equal(action[rows], np.concatenate([want[1:], want[-1:]]))
        start += len(times)
    assert not np.array_equal(state[1:], state[:-1])  # the arms move: a shifted pick would be seen


def decoded(root: Path, key: str) -> list[np.ndarray]:
    with av.open(str(root / f"videos/{key}/chunk-000/file-000.mp4")) as c:
        return [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]


def test_videos_hold_each_frames_image_back_to_back(exported):
    """Each camera's video has every frame of every episode; episode 1's decode to the images picked here
    from the bag within AV1's loss, far closer than to the images picked 1 s later."""
    data = table(exported, "data/chunk-000/file-000.parquet")
    name, start = NAMES[1], data["episode_index"].index(1)
    times = frame_times(BAGS / name)
    for cam in CAMS:
        frames = decoded(exported, f"observation.images.cam_{cam}")
        assert len(frames) == len(data["index"]) and frames[0].shape == (SIZE[1], SIZE[0], 3)
        msgs = messages(BAGS / name, f"/cam_{cam}/camera/color/image_rect_raw/compressed")
        want = np.stack([decode_image(latest(msgs, t), SIZE) for t in times]).astype(float)
        got = np.stack(frames[start:start + len(times)]).astype(float)
        own, later = np.abs(got - want).mean(), np.abs(got[:-FPS] - want[FPS:]).mean()
        assert own < 4 and own < 0.5 * later, (cam, own, later)


def test_png_images_are_the_picked_frames_exactly(png):
    data = table(png, "data/chunk-000/file-000.parquet")
    info = json.loads((png / "meta" / "info.json").read_text())
    assert info["features"]["observation.images.cam_high"]["dtype"] == "image" and not (png / "videos").exists()
    assert table(png, "meta/tasks.parquet") == {"task_index": [0], "task": ["stack"]}
    images = data["observation.images.cam_high"]
    msgs = messages(BAGS / NAMES[0], "/cam_high/camera/color/image_rect_raw/compressed")
    times = frame_times(BAGS / NAMES[0])
    for k in (0, 7, len(times) - 1):
        got = cv2.cvtColor(cv2.imdecode(np.frombuffer(images[k]["bytes"], np.uint8), cv2.IMREAD_COLOR),
                           cv2.COLOR_BGR2RGB)
        assert np.array_equal(got, decode_image(latest(msgs, times[k]), SIZE))


def test_stats_are_the_datas(exported):
    stats = json.loads((exported / "meta" / "stats.json").read_text())
    state = np.array(table(exported, "data/chunk-000/file-000.parquet")["observation.state"], np.float64)
    assert np.allclose(stats["observation.state"]["mean"], state.mean(0), atol=1e-6)
    assert np.allclose(stats["observation.state"]["q50"], np.quantile(state, 0.5, axis=0), atol=1e-6)
    frames = np.stack(decoded(exported, "observation.images.cam_high")) / 255.0
    mean = np.array(stats["observation.images.cam_high"]["mean"]).reshape(3)
    assert np.allclose(mean, frames.mean((0, 1, 2)), atol=0.02)  # stats of the images written, before AV1
    assert stats["observation.images.cam_high"]["count"] == [len(frames)]


def test_sarm_progress_is_indexed_by_the_datasets_index(exported):
    """--model: sarm_progress.parquet in ROOT, where lerobot-train looks, one row per dataset frame, its
    (index, episode_index, frame_index) the data table's; its progress the export's own annotation's."""
    sarm = table(exported, "sarm_progress.parquet")
    data = table(exported, "data/chunk-000/file-000.parquet")
    assert [sarm[k] for k in ("index", "episode_index", "frame_index")] == \
        [data[k] for k in ("index", "episode_index", "frame_index")]
    assert sarm == table(exported, "arm_annotation/sarm_progress.parquet")
    progress = np.array(sarm["progress_sparse"])
    assert np.isfinite(progress).all() and progress.max() > 0.5 > progress.min()


def test_a_non_empty_out_is_refused_and_overwrite_replaces_it(png, tmp_path, capsys):
    out = tmp_path / "dataset"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    assert export(out, "--size", "32x24", "--video", "none", "--cameras", "high", "--task", "stack") == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"{out}: exists and is not empty" in err and "--overwrite" in err, err
    assert (out / "notes.txt").read_text() == "mine"
    assert export(out, "--size", "32x24", "--video", "none", "--cameras", "high", "--task", "stack",
                  "--overwrite") == 0
    assert not (out / "notes.txt").exists()
    assert table(out, "data/chunk-000/file-000.parquet") == table(png, "data/chunk-000/file-000.parquet")


@pytest.mark.parametrize(("extra", "says"), [
    (["--fps", "7.5"], "--fps must be a positive whole number"),
    (["--size", "33x24"], "--size 33x24: av1 video (yuv420p) needs an even width and height"),
    (["--preset", "agilex"], "needs /camera_f/color/image_raw"),
    (["--cameras", "high"], "no task instruction"),
])
def test_bad_input_is_one_line_and_writes_nothing(tmp_path, capsys, extra, says):
    """A bad option or a bag the preset does not fit: one line naming what is wrong, no dataset, no temporary
    folder left beside it."""
    out = tmp_path / "dataset"
    argv = ["--task", "stack", *extra] if "no task" not in says else extra
    assert export(out, *argv) == 2
    err = capsys.readouterr().err
    errors = [line for line in err.splitlines() if line.startswith("arm: error:")]
    assert len(errors) == 1 and says in errors[0] and "Traceback" not in err, err
    assert list(tmp_path.iterdir()) == []


def test_h264_export_leaves_the_bag_as_it_was(tmp_path):
    """--video h264 holds every frame; exporting only reads the bag (a copy is byte-identical afterwards)."""
    copy = tmp_path / "bags" / NAMES[1]
    shutil.copytree(BAGS / NAMES[1], copy)
    before = {p.name: p.read_bytes() for p in copy.iterdir()}
    assert main(["export", "lerobot", str(copy), "--preset", "trossen_aloha", "--fps", "5", "--size", "16x12",
                 "--cameras", "high", "--task", "stack", "--video", "h264", "--out", str(tmp_path / "d")]) == 0
    assert {p.name: p.read_bytes() for p in copy.iterdir()} == before
    assert len(decoded(tmp_path / "d", "observation.images.cam_high")) == \
        json.loads((tmp_path / "d" / "meta" / "info.json").read_text())["total_frames"]


def with_leaders(src: Path, dest: Path, offset: float) -> Path:
    """A copy of the bag `src` with leader arms (/leader_{left,right}/joint_states: each follower message's
    joints + offset, same stamps and log times) and its task in metadata.yaml's custom_data."""
    store = typestore()
    with Reader(src) as r, BagWriter(dest, custom_data={"task": "lift the cube"}) as w:
        for c, t, raw in r.messages():
            w.write_raw(c.topic, c.msgtype, t, raw)
            if c.topic.startswith("/follower_"):
                m = store.deserialize_cdr(raw, c.msgtype)
                m.position = np.asarray(m.position) + offset
                w.write(c.topic.replace("follower", "leader"), t, m)
    return dest


def test_action_is_the_leader_arms_and_the_task_metadata_yamls(tmp_path, capsys):
    """With trossen_aloha's leader topics in the bag, action is the leaders' joints at each frame (the
    followers' + 0.25 here, by the same causal pick); no --task: the task is the bag's metadata.yaml's."""
    bag = with_leaders(BAGS / NAMES[1], tmp_path / "bags" / "leader_0901", 0.25)
    out = tmp_path / "dataset"
    assert main(["export", "lerobot", str(bag), "--preset", "trossen_aloha", "--fps", "5", "--size", "16x12",
                 "--cameras", "high", "--video", "none", "--out", str(out)]) == 0
    assert "action from the leader arms" in capsys.readouterr().out
    data = table(out, "data/chunk-000/file-000.parquet")
    state, action = np.array(data["observation.state"]), np.array(data["action"])
    assert np.allclose(action, state + 0.25, atol=1e-6) and len(state) == len(frame_times(bag, 5))
    assert table(out, "meta/tasks.parquet") == {"task_index": [0], "task": ["lift the cube"]}


def test_an_image_that_does_not_decode_is_one_line_naming_bag_topic_and_time(tmp_path, capsys):
    """A JPEG with its start and end markers but nothing decodable between passes the message check and
    is refused when its frame is made: one line naming the bag, the topic and the message's time."""
    store, src, bag = typestore(), BAGS / NAMES[1], tmp_path / "bags" / "broken_0901"
    topic = "/cam_high/camera/color/image_rect_raw/compressed"
    with Reader(src) as r, BagWriter(bag) as w:
        broken = None
        for c, t, raw in r.messages():
            if c.topic == topic and broken is None:
                m = store.deserialize_cdr(raw, c.msgtype)
                m.data, broken = np.frombuffer(b"\xff\xd8" + bytes(64) + b"\xff\xd9", np.uint8), t
                raw = store.serialize_cdr(m, c.msgtype)
            w.write_raw(c.topic, c.msgtype, t, raw)
    assert main(["export", "lerobot", str(bag), "--preset", "trossen_aloha", "--fps", "5", "--size", "16x12",
                 "--task", "stack", "--out", str(tmp_path / "d")]) == 2
    errors = [line for line in capsys.readouterr().err.splitlines() if line.startswith("arm: error:")]
    assert errors == [f"arm: error: {bag}: {topic} at {broken / 1e9:.3f} s: CompressedImage (jpeg) data of 68 "
                      "bytes does not decode"]
    assert not (tmp_path / "d").exists()
