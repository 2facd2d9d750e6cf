"""What `arm export lerobot` writes, read back by io.lerobot_dataset: the sample bags at 10 fps and 32x24 as PNG
images in the data parquet (`--video none`) and as hevc video (`--video hevc`). The reader's 1 Hz ticks start
at frame 0 and frames lie at k / 10 s, so tick j picks frame 10 j of its episode: with PNG its images are that
frame's pixels exactly and no video is opened; with hevc (x265 reorders frames: B-frames, a keyframe's
decode time before its presentation time) they are within the codec's loss, and each pick decodes only from
the keyframe shown at or before it (helpers.video.minimum_decodes)."""
from __future__ import annotations

from pathlib import Path

import av
import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest
from helpers.video import minimum_decodes

import arm_ros.io.lerobot_dataset as lerobot_dataset
from arm_ros.cli import main
from arm_ros.core.presets import CAMERAS, load_preset
from arm_ros.core.sampling import Sampling
from arm_ros.io.discover import find_bags
from arm_ros.io.episodes import open_episode

BAGS = Path(__file__).resolve().parents[2] / "bags"
FPS, SIZE, TASK = 10, (32, 24), "stack the cubes"
PRESET = load_preset("lerobot_aloha")


def export(out: Path, video: str) -> Path:
    assert main(["export", "lerobot", str(BAGS), "--preset", "trossen_aloha", "--fps", str(FPS), "--size", "32x24",
                 "--video", video, "--task", TASK, "--out", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def png(tmp_path_factory) -> Path:
    return export(tmp_path_factory.mktemp("png") / "png", "none")


@pytest.fixture(scope="module")
def hevc(tmp_path_factory) -> Path:
    return export(tmp_path_factory.mktemp("hevc") / "hevc", "hevc")


def exported_frames(root: Path) -> tuple[dict, dict[str, list[np.ndarray]]]:
    """The data table and, per camera, every frame's PNG decoded (RGB), straight from the parquet."""
    data = pq.read_table(root / "data" / "chunk-000" / "file-000.parquet").to_pydict()
    images = {cam: [cv2.cvtColor(cv2.imdecode(np.frombuffer(cell["bytes"], np.uint8), cv2.IMREAD_COLOR),
                                 cv2.COLOR_BGR2RGB) for cell in data[PRESET.lerobot.cameras[cam]]] for cam in CAMERAS}
    return data, images


def decoded(root: Path, key: str) -> list[np.ndarray]:
    """Every frame of a camera's video, decoded from its start in order (no seek)."""
    with av.open(str(root / "videos" / key / "chunk-000" / "file-000.mp4")) as container:
        return [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]


def ticks_of(root: Path) -> list[tuple[object, list]]:
    """(reader, its ticks) of every episode of the dataset, the reader closed."""
    out = []
    for episode in find_bags([root]):
        with open_episode(episode, PRESET, Sampling(), image_size=SIZE) as reader:
            out.append((reader, list(reader.ticks())))
    return out


def test_png_ticks_are_the_exported_frames_exactly_and_no_video_is_opened(png, monkeypatch):
    def no_video(*args, **kwargs):
        raise AssertionError(f"a video was opened: {args}")

    monkeypatch.setattr(lerobot_dataset.av, "open", no_video)
    data, images = exported_frames(png)
    starts = {e: data["episode_index"].index(e) for e in set(data["episode_index"])}
    read = ticks_of(png)
    assert len(read) == 3
    for k, (reader, ticks) in enumerate(read):
        length = data["episode_index"].count(k)
        assert len(ticks) == (length - 1) // FPS + 1 and all(t.valid for t in ticks)
        assert reader.frames_decoded == 0 and reader.frames_picked == len(ticks) * len(CAMERAS)
        assert {reader.streams[c][1] for c in CAMERAS} == {"image"}
        for j, tick in enumerate(ticks):
            row = starts[k] + FPS * j  # frame 10 j: timestamp j s, the latest frame at tick j
            assert data["frame_index"][row] == FPS * j
            for cam in CAMERAS:
                assert np.array_equal(tick.images[cam], images[cam][row]), (k, j, cam)
            assert np.array_equal(tick.state, np.asarray(data["observation.state"][row], np.float32))
    high = [t.images["high"] for t in read[0][1]]
    assert not np.array_equal(high[0], high[10])  # the scene changes: a shifted pick would be seen


def test_hevc_ticks_are_the_frames_within_the_codecs_loss_decoding_the_minimum(png, hevc):
    """Each tick's images are its frame as decoding the whole video in order gives it, within the codec's loss
    of the PNG export's. Episode 2 starts at 39.1 s in each video, a frame that is no keyframe; its keyframe
    (39.0 s) is decoded after a keyframe shown later (39.2 s), the one a plain seek by decode time lands on."""
    data, images = exported_frames(png)
    starts = {e: data["episode_index"].index(e) for e in set(data["episode_index"])}
    sequential = {cam: decoded(hevc, PRESET.lerobot.cameras[cam]) for cam in CAMERAS}
    assert all(len(frames) == len(data["index"]) for frames in sequential.values())
    read = ticks_of(hevc)
    assert [len(ticks) for _, ticks in read] == [len(ticks) for _, ticks in ticks_of(png)]
    for k, (reader, ticks) in enumerate(read):
        assert all(t.valid for t in ticks), (k, reader.warnings)
        assert {reader.streams[c][1] for c in CAMERAS} == {"video hevc"}
        times = [t.t_ns / 1e9 for t in ticks]
        needed = sum(minimum_decodes(*reader.dataset.video_file(k, PRESET.lerobot.cameras[c]), times) for c in CAMERAS)
        assert reader.frames_decoded == needed, (k, reader.frames_decoded, needed)
        assert reader.frames_picked == len(ticks) * len(CAMERAS)
        for cam in CAMERAS:
            got = np.stack([t.images[cam] for t in ticks]).astype(float)
            want = np.stack([images[cam][starts[k] + FPS * j] for j in range(len(ticks))]).astype(float)
            own = np.abs(got - want).mean()
            assert own < 4, (k, cam, own)  # the codec's loss (x265 crf 28, yuv420p) on 32x24 images
            whole = sequential[cam][starts[k]:starts[k] + FPS * (len(ticks) - 1) + 1:FPS]
            assert all(np.array_equal(t.images[cam], f) for t, f in zip(ticks, whole, strict=True)), (k, cam)
