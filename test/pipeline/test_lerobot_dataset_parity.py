"""`arm annotate` on a LeRobot v3.0 dataset that LeRobot's own writer made from the sample sim bags gives, per
tick, the bags' advantage and progress (issue 24's done criterion), and decodes no more frames than it must.

The bags' frames at the dataset's fps (10: its 1 Hz ticks are frames 0, 10, 20, ...) are the causal rule's
picks, images at the bundled model's size (96x72), read here by EpisodeReader; LeRobot's writer
(test/helpers/lerobot_video_side.py, in LeRobot 0.6.1's environment, `make lerobot-env`) turns them into
datasets: one at its defaults (AV1: libsvtav1, yuv420p, crf 30) and one at the loss-free end of what its
RGBEncoderConfig offers (h264, yuv444p, crf 0). The frames lost in AV1's yuv420p encoding move progress by up
to 0.0099 (measured: 0.0099 at crf 30, 0.0074 at crf 10, 0.0085 at crf 1: the chroma subsampling, not the
quality, sets the floor), so the 1e-3 bound holds for the h264 yuv444p dataset, and the AV1 one is held to its
measured 0.015 with every advantage equal: the bound is stated, not loosened in silence."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from helpers.video import minimum_decodes

from arm_ros.cli import main
from arm_ros.core.presets import CAMERAS, load_preset
from arm_ros.core.sampling import Sampling
from arm_ros.io.discover import find_bags
from arm_ros.io.episodes import open_episode
from arm_ros.io.reader import EpisodeReader

REPO = Path(__file__).resolve().parents[2]
SIDE = REPO / "test" / "helpers" / "lerobot_video_side.py"
NAMES = ["episode_0900_regrasp", "episode_0901_drop", "episode_0902_stall"]
TASK = "transfer the cube from the right gripper to the left gripper"
FPS, SIZE, VERSION = 10, (96, 72), "0.6.1"
VARIANTS = {"av1_default": ({}, 0.015), "h264_yuv444_crf0": ({"vcodec": "h264", "pix_fmt": "yuv444p", "crf": 0}, 1e-3)}
PRESET = load_preset("lerobot_aloha")
pytestmark = pytest.mark.slow


def env_python() -> Path:
    root = Path(os.environ.get("ARM_LEROBOT_ENVS") or Path.home() / ".cache" / "arm_ros" / "lerobot") / VERSION
    if not (root / ".stamp").is_file():
        pytest.skip(f"LeRobot {VERSION} environment not built at {root}: run `make lerobot-env`")
    return root / "bin" / "python"


def bag_frames(bags: Path, path: Path) -> None:
    """The bags' frames at FPS by the causal rule, at the model's image size, as lerobot_video_side.py reads them."""
    arrays = {"fps": FPS, "names": np.array(PRESET.lerobot.state[0].names),
              "cameras": np.array([PRESET.lerobot.cameras[c] for c in CAMERAS]), "tasks": np.array([TASK] * len(NAMES))}
    for k, name in enumerate(NAMES):
        with EpisodeReader(bags / name, PRESET, Sampling(rate_hz=FPS), image_size=SIZE) as reader:
            ticks = list(reader.ticks())
        assert all(t.valid for t in ticks)
        arrays[f"images_{k}"] = np.stack([np.stack([t.images[c] for c in CAMERAS]) for t in ticks])
        arrays[f"state_{k}"] = np.stack([t.state for t in ticks])
    np.savez(path, **arrays)


@pytest.fixture(scope="module")
def made(tmp_path_factory) -> tuple[Path, dict[str, Path], Path]:
    """(the bags, each variant's dataset, the cache): one LeRobot process writes every dataset."""
    python, base = env_python(), tmp_path_factory.mktemp("parity")
    bags = base / "bags"
    for name in NAMES:
        shutil.copytree(REPO / "bags" / name, bags / name)
    bag_frames(bags, base / "frames.npz")
    roots = {v: base / v for v in VARIANTS}
    spec = json.dumps({str(roots[v]): settings for v, (settings, _) in VARIANTS.items()})
    out = subprocess.run([str(python), str(SIDE), str(base / "frames.npz"), spec], capture_output=True, text=True,
                         timeout=900, env={**os.environ, "HF_HUB_OFFLINE": "1", "PYTHONPATH": ""})
    assert out.returncode == 0, out.stderr[-4000:]
    written = json.loads(out.stdout.strip().splitlines()[-1])
    assert [written[str(roots[v])]["codec"] for v in VARIANTS] == ["av1", "h264"]
    return bags, roots, base / "cache"


def progress(path: Path, out: Path, cache: Path) -> dict:
    assert main(["annotate", str(path), "--preset", "lerobot_aloha", "--out", str(out), "--cache", str(cache),
                 "--no-plots", "--no-mcap"]) == 0
    return pq.read_table(out / "progress.parquet").to_pydict()


@pytest.mark.parametrize("variant", VARIANTS)
def test_dataset_annotates_as_its_bags(made, variant, tmp_path):
    bags, roots, cache = made
    ours, theirs = progress(bags, tmp_path / "bags", cache), progress(roots[variant], tmp_path / "ds", cache)
    assert len(ours["t_ns"]) == len(theirs["t_ns"])  # the same ticks, episode by episode
    assert ours["advantage"] == theirs["advantage"]
    gap = float(np.max(np.abs(np.array(ours["progress"]) - np.array(theirs["progress"]))))
    print(f"{variant}: max |progress difference| {gap:.2e} over {len(ours['t_ns'])} ticks")
    assert gap <= VARIANTS[variant][1]


@pytest.mark.parametrize("variant", VARIANTS)
def test_dataset_decodes_only_the_frames_its_ticks_pick(made, variant):
    _, roots, _ = made
    for episode in find_bags([roots[variant]]):
        with open_episode(episode, PRESET, Sampling(), image_size=SIZE) as reader:
            ticks = [t for t in reader.ticks() if t.valid]
            times = [t.t_ns / 1e9 for t in ticks]
            needed = sum(minimum_decodes(*reader.dataset.video_file(reader.index, PRESET.lerobot.cameras[c]), times)
                         for c in CAMERAS)
            assert reader.frames_picked == len(ticks) * len(CAMERAS)
            assert reader.frames_decoded == needed  # each pick: from the keyframe before it to it (g = 2)
