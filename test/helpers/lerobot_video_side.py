"""The LeRobot side of the dataset-reading tests (test/io/test_lerobot_dataset*.py, test/pipeline/
test_lerobot_dataset_parity.py), run by a LeRobot environment's own Python (`make lerobot-env`): LeRobot's own
writer, `LeRobotDataset.create`/`add_frame`/`save_episode`/`finalize`, makes a dataset with video cameras from
frames the test prepared in the project's venv, which reads bags (LeRobot's environment cannot).

    lerobot_video_side.py FRAMES.npz '{"ROOT": {ENCODER SETTINGS}, ...}'

FRAMES.npz holds `fps`, `names` (the state's 14 names), `cameras` (feature keys), `tasks` (one per episode) and,
per episode k, `images_k` (N, cameras, H, W, 3) uint8 and `state_k` (N, 14) float32. Each ROOT gets a dataset of
them (one process for all: LeRobot's import is slow), its RGB encoder LeRobot's default but for the settings
given (RGBEncoderConfig fields, e.g. {"vcodec": "h264", "pix_fmt": "yuv444p", "crf": 0}; its defaults are
libsvtav1, yuv420p, crf 30). Prints one JSON object, per ROOT what LeRobot reads back (frames, episodes, fps,
codec), as its last line.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import lerobot
import numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset

REPO_ID = "arm_ros/video"


def encoder(settings: dict) -> dict:
    """LeRobot's RGB encoder argument: its defaults (no settings), or its defaults but for `settings`
    (0.6's RGBEncoderConfig fields)."""
    if not settings:
        return {}
    from lerobot.configs.video import RGBEncoderConfig

    return {"rgb_encoder": RGBEncoderConfig(**settings)}


def make(frames: Path, root: Path, settings: dict) -> dict:
    z = np.load(frames)
    fps, names, cameras = int(z["fps"]), [str(n) for n in z["names"]], [str(c) for c in z["cameras"]]
    height, width = z["images_0"].shape[2:4]
    features = {key: {"dtype": "video", "shape": (int(height), int(width), 3), "names": ["height", "width", "channels"]}
                for key in cameras}
    features["observation.state"] = {"dtype": "float32", "shape": (len(names),), "names": names}
    features["action"] = {"dtype": "float32", "shape": (len(names),), "names": names}
    ds = LeRobotDataset.create(REPO_ID, fps=fps, features=features, root=root, robot_type="aloha",
                               use_videos=True, **encoder(settings))
    for k, task in enumerate(z["tasks"]):
        images, state = z[f"images_{k}"], z[f"state_{k}"]
        for i in range(len(state)):
            frame = {key: images[i, c] for c, key in enumerate(cameras)}
            ds.add_frame({**frame, "observation.state": state[i], "action": state[i], "task": str(task)})
        ds.save_episode()
    ds.finalize()
    back = LeRobotDataset(REPO_ID, root=root)
    info = json.loads((root / "meta" / "info.json").read_text())
    return {"lerobot": lerobot.__version__, "frames": len(back), "episodes": back.num_episodes, "fps": back.fps,
            "codec": info["features"][cameras[0]].get("info", {}).get("video.codec")}


if __name__ == "__main__":
    parser = argparse.ArgumentParser()
    parser.add_argument("frames", type=Path)
    parser.add_argument("roots", type=json.loads)
    args = parser.parse_args()
    print(json.dumps({root: make(args.frames, Path(root), settings) for root, settings in args.roots.items()}))
