"""io.lerobot_write on synthetic episodes: the layout's bookkeeping (tasks, index ranges, video timestamps),
image statistics from histograms against numpy over the same pixels, each codec's video decoding back to
its frames, and the refusals. LeRobot's own loader reads the writer's output in test_lerobot_parity.py."""
from __future__ import annotations

import json

import av
import numpy as np
import pyarrow.parquet as pq
import pytest

from arm_ros.core.errors import ArmError
from arm_ros.io.lerobot_write import LeRobotWriter, histogram_stats

NAMES = [f"j{i}" for i in range(14)]
KEY = "observation.images.cam_high"


def frames(n: int, seed: int, shape=(24, 32)) -> list[np.ndarray]:
    """Smooth moving gradients over a flat blue that steps frame to frame (codec-friendly, each frame distinct)."""
    y, x = np.mgrid[:shape[0], :shape[1]]
    return [np.stack([(x * 6 + 9 * k + seed) % 256, (y * 8 + 5 * k) % 256, np.full(shape, (40 * seed + 60 * k) % 256)],
                     -1).astype(np.uint8) for k in range(n)]


def write(root, video: str, episodes: list[tuple[str, int]]) -> list[list[np.ndarray]]:
    writer = LeRobotWriter(root, 10, NAMES, [KEY], video)
    images = []
    for k, (task, n) in enumerate(episodes):
        images.append(frames(n, k))
        state = np.arange(n * 14, dtype=np.float32).reshape(n, 14) + 100 * k
        writer.add_episode(task, state, state + 1, {KEY: iter(images[-1])})
    writer.finish()
    return images


@pytest.mark.parametrize("video", ["av1", "h264", "hevc"])
def test_each_codec_decodes_to_the_frames_back_to_back(tmp_path, video):
    images = write(tmp_path, video, [("a", 7), ("b", 5), ("a", 6)])
    episodes = pq.read_table(tmp_path / "meta/episodes/chunk-000/file-000.parquet").to_pydict()
    assert episodes[f"videos/{KEY}/from_timestamp"] == [0.0, 0.7, 1.2]
    assert episodes[f"videos/{KEY}/to_timestamp"] == [0.7, 1.2, 1.8]
    with av.open(str(tmp_path / f"videos/{KEY}/chunk-000/file-000.mp4")) as c:
        stream = c.streams.video[0]
        assert (stream.codec_context.name, stream.average_rate) == ({"av1": "libdav1d", "h264": "h264",
                                                                     "hevc": "hevc"}[video], 10)
        decoded = [(f.time, f.to_ndarray(format="rgb24")) for f in c.decode(video=0)]
    want = [f for episode in images for f in episode]
    assert [round(t, 6) for t, _ in decoded] == [round(k / 10, 6) for k in range(len(want))]
    errors = [np.abs(got.astype(float) - w).mean() for (_, got), w in zip(decoded, want)]
    shifted = [np.abs(got.astype(float) - w).mean() for (_, got), w in zip(decoded[1:], want)]
    assert max(errors) < 6 and np.mean(errors) < 0.3 * np.mean(shifted), (errors, shifted)
    info = json.loads((tmp_path / "meta/info.json").read_text())
    assert info["features"][KEY]["info"]["video.codec"] == video


def test_tasks_indices_and_ranges(tmp_path):
    write(tmp_path, "none", [("a", 3), ("b", 4), ("a", 2)])
    tasks = pq.read_table(tmp_path / "meta/tasks.parquet")
    assert tasks.to_pydict() == {"task_index": [0, 1], "task": ["a", "b"]}
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]  # LeRobot's task lookup
    data = pq.read_table(tmp_path / "data/chunk-000/file-000.parquet").to_pydict()
    assert data["task_index"] == [0] * 3 + [1] * 4 + [0] * 2 and data["index"] == list(range(9))
    assert data["observation.state"][3][0] == 100 and data["action"][3][0] == 101
    episodes = pq.read_table(tmp_path / "meta/episodes/chunk-000/file-000.parquet").to_pydict()
    assert (episodes["dataset_from_index"], episodes["dataset_to_index"]) == ([0, 3, 7], [3, 7, 9])
    assert episodes["tasks"] == [["a"], ["b"], ["a"]] and episodes["stats/observation.state/count"] == [[3], [4], [2]]
    info = json.loads((tmp_path / "meta/info.json").read_text())
    assert (info["total_tasks"], info["video_path"], info["features"][KEY]["dtype"]) == (2, None, "image")


def test_image_stats_from_histograms_are_numpys(tmp_path):
    images = write(tmp_path, "none", [("a", 6), ("a", 4)])
    stats = json.loads((tmp_path / "meta/stats.json").read_text())[KEY]
    pixels = np.concatenate([np.stack(e) for e in images]).reshape(-1, 3) / 255.0
    assert np.allclose(np.array(stats["mean"]).reshape(3), pixels.mean(0), atol=1e-9)
    assert np.allclose(np.array(stats["std"]).reshape(3), pixels.std(0), atol=1e-9)
    assert np.array_equal(np.array(stats["min"]).reshape(3), pixels.min(0))
    assert np.array_equal(np.array(stats["q50"]).reshape(3), np.quantile(pixels, 0.5, axis=0, method="inverted_cdf"))
    assert stats["count"] == [10] and np.array(stats["max"]).shape == (3, 1, 1)
    white = np.zeros((3, 256), np.int64)
    white[:, 255] = 1
    assert histogram_stats(white, 1)["max"] == histogram_stats(white, 1)["min"] == [[[1.0]], [[1.0]], [[1.0]]]


def test_refusals(tmp_path):
    with pytest.raises(ArmError, match="video must be one of av1, h264, hevc, none"):
        LeRobotWriter(tmp_path / "a", 10, NAMES, [KEY], "vp9")
    writer = LeRobotWriter(tmp_path / "b", 10, NAMES, [KEY], "h264")
    state = np.zeros((2, 14), np.float32)
    with pytest.raises(ArmError, match="needs an even width and height, got 31x24"):
        writer.add_episode("a", state, state, {KEY: iter(frames(2, 0, (24, 31)))})
    writer = LeRobotWriter(tmp_path / "c", 10, NAMES, [KEY], "none")
    with pytest.raises(ArmError, match=f"{KEY}: 3 images for an episode of 2 frames"):
        writer.add_episode("a", state, state, {KEY: iter(frames(3, 0))})
    with pytest.raises(ArmError, match=r"an image of shape \(12, 16, 3\) where the feature is \(24, 32, 3\)"):
        writer.add_episode("a", state, state, {KEY: iter(frames(1, 0) + frames(1, 0, (12, 16)))})
