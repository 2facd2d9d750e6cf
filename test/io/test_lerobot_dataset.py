"""A LeRobot v3.0 dataset read as episodes (io.lerobot_dataset), on test/data/lerobot_tiny: three episodes
(31, 25 and 22 frames at 10 fps, 32x24 AV1 videos, two tasks) written by LeRobot 0.6.1's own writer
(`LeRobotDataset.create`/`add_frame`/`save_episode`, defaults: libsvtav1, yuv420p, crf 30, g 2) by
test/helpers/lerobot_video_side.py. Frame i of every episode is a flat grey of 5 i + 10 + 60 c on camera c
and its state is 0.01 i + 0.1 j + episode on joint j, so a tick's pick can be told from its pixels."""
from __future__ import annotations

import json
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from helpers.video import minimum_decodes

from arm_ros.core.errors import BagError
from arm_ros.core.presets import CAMERAS, StateSource, load_preset
from arm_ros.core.sampling import Sampling
from arm_ros.core.tasks import TaskChoice
from arm_ros.io.discover import bag_name, bag_task, find_bags
from arm_ros.io.episodes import open_episode
from arm_ros.io.lerobot_dataset import load_dataset
from arm_ros.pipeline.cache import steps_key

TINY = Path(__file__).resolve().parents[1] / "data" / "lerobot_tiny"
LENGTHS = [31, 25, 22]
TASK = "transfer the cube from the right gripper to the left gripper"
PRESET = load_preset("lerobot_aloha")


def grey(frame: int, camera: int) -> int:
    return (5 * frame + 10 + 60 * camera) % 256


def test_a_dataset_root_is_its_episodes_with_their_tasks():
    episodes = find_bags([TINY])
    assert [bag_name(e) for e in episodes] == [f"lerobot_tiny_episode_{k:06d}" for k in range(3)]
    assert all(not e.exists() and not e.parent.resolve().is_relative_to(TINY.resolve()) for e in episodes)
    assert find_bags([episodes[1]]) == [episodes[1]]  # one episode by its path
    assert [bag_task(e, TaskChoice(), []) for e in episodes] == [TASK, TASK, "stack the cubes"]
    assert bag_task(episodes[2], TaskChoice("other"), []) == "other"  # --task still wins


def test_ticks_pick_the_latest_frame_and_decode_only_those():
    for k, episode in enumerate(find_bags([TINY])):
        with open_episode(episode, PRESET, Sampling(), image_size=(32, 24)) as reader:
            ticks = list(reader.ticks())
            times = [t.t_ns / 1e9 for t in ticks]
            assert times == pytest.approx(list(range(len(times))))  # 1 Hz from the first frame
            assert len(ticks) == (LENGTHS[k] - 1) // 10 + 1 and all(t.valid for t in ticks)
            for j, tick in enumerate(ticks):
                for c, cam in enumerate(CAMERAS):
                    assert abs(float(tick.images[cam].mean()) - grey(10 * j, c)) < 3, (k, j, cam)
                np.testing.assert_allclose(tick.state, 0.01 * 10 * j + 0.1 * np.arange(14) + k, atol=1e-6)
            assert reader.frames_picked == len(ticks) * len(CAMERAS)
            ds = load_dataset(TINY)
            needed = sum(minimum_decodes(*ds.video_file(k, PRESET.lerobot.cameras[cam]), times) for cam in CAMERAS)
            assert reader.frames_decoded == needed, (reader.frames_decoded, needed)


def test_a_tick_between_frames_takes_the_latest_before_it():
    episode = find_bags([TINY])[0]
    with open_episode(episode, PRESET, Sampling(rate_hz=1 / 1.25), image_size=(32, 24)) as reader:
        ticks = list(reader.ticks())
    assert [round(t.t_ns / 1e9, 2) for t in ticks] == [0.0, 1.25, 2.5]
    assert [round((float(t.images["high"].mean()) - 10) / 5) for t in ticks] == [0, 12, 25]  # frames 0, 12, 25


def test_state_is_picked_by_the_dataset_names():
    reverse = StateSource("observation.state", names=tuple(reversed(PRESET.lerobot.state[0].names)))
    preset = replace(PRESET, lerobot=replace(PRESET.lerobot, state=(reverse,)))
    with open_episode(find_bags([TINY])[0], preset, Sampling(), image_size=(32, 24)) as reader:
        state = next(reader.ticks()).state
    np.testing.assert_allclose(state, (0.1 * np.arange(14))[::-1], atol=1e-6)
    missing = StateSource("observation.state", names=("left_elbow_2", *PRESET.lerobot.state[0].names[1:]))
    preset = replace(PRESET, lerobot=replace(PRESET.lerobot, state=(missing,)))
    with pytest.raises(BagError, match=r"info.json: observation.state has names .* needs joints \['left_elbow_2'\]"):
        open_episode(find_bags([TINY])[0], preset)


def test_a_preset_without_a_lerobot_section_is_refused():
    with pytest.raises(BagError, match="preset 'trossen_aloha' has no lerobot: section"):
        open_episode(find_bags([TINY])[0], load_preset("trossen_aloha"))


def test_the_cache_key_covers_the_episode_and_its_files(tmp_path):
    root = shutil.copytree(TINY, tmp_path / "ds")
    a, b, _ = find_bags([root])
    key = steps_key(a, PRESET, (32, 24), Sampling())
    assert key != steps_key(b, PRESET, (32, 24), Sampling())
    assert key == steps_key(a, load_preset("lerobot_aloha"), (32, 24), Sampling())
    video = root / "videos" / "observation.images.cam_high" / "chunk-000" / "file-000.mp4"
    video.write_bytes(video.read_bytes())  # rewritten: a new mtime
    assert key != steps_key(a, PRESET, (32, 24), Sampling())


def _edit_info(root: Path, edit) -> None:
    info = root / "meta" / "info.json"
    data = json.loads(info.read_text())
    edit(data)
    info.write_text(json.dumps(data))


CAM = "observation.images.cam_high"
VIDEO = f"videos/{CAM}/chunk-000/file-000.mp4"
BAD = {
    "missing info.json": (lambda r: (r / "meta" / "info.json").unlink(), "meta/info.json: missing"),
    "unknown codebase_version": (lambda r: _edit_info(r, lambda d: d.update(codebase_version="v2.1")),
                                 "meta/info.json: codebase_version 'v2.1'"),
    "missing feature": (lambda r: _edit_info(r, lambda d: d["features"].pop(CAM)),
                        f"meta/info.json: no feature '{CAM}' (camera high for preset 'lerobot_aloha')"),
    "unknown codec": (lambda r: _edit_info(r, lambda d: d["features"][CAM]["info"].update({"video.codec": "vp9"})),
                      f"meta/info.json: {CAM} is vp9 video"),
    "missing video": (lambda r: (r / VIDEO).unlink(), f"{VIDEO}: video file missing"),
    "corrupt video": (lambda r: (r / VIDEO).write_bytes(b"\0not an mp4" * 100), f"{VIDEO}: not a readable video"),
}


@pytest.mark.parametrize("case", BAD)
def test_a_bad_dataset_gets_one_line_naming_the_file(case, tmp_path, capsys):
    from arm_ros.cli import main

    root = shutil.copytree(TINY, tmp_path / "ds")
    damage, expected = BAD[case]
    damage(root)
    assert main(["inspect", str(root), "--preset", "lerobot_aloha"]) in (1, 2)  # 2: refused before any episode
    err = capsys.readouterr().err.strip().splitlines()
    assert err and all(line.startswith("arm: error: ") for line in err), err
    assert str(root / expected.split(":")[0]) in err[0] and expected in err[0], err[0]
    assert "Traceback" not in "\n".join(err)
