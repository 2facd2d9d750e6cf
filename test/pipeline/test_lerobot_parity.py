"""The weights against LeRobot's own installed code, one LeRobot line per environment (`make lerobot-env`:
0.4.4 with `RABCWeights`, 0.6.1 with `make_sample_weighter` and the `SampleWeighter` ABC). LeRobot pins a
torch the project's venv cannot share, so test/helpers/lerobot_side.py runs inside each environment, with
arm_ros imported from this checkout. The sample bags are annotated here (`--rule rabc --fps 30`); there,
LeRobot's writer makes a dataset of the same episodes, LeRobot's RA-BC weighs every batch of a shuffled
DataLoader over LeRobot's dataset class from our sarm_progress.parquet, and FrameWeights must give the same
weights from our awbc_weights.parquet. Without an environment its tests skip, naming `make lerobot-env`."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from arm_ros.cli import main

REPO = Path(__file__).resolve().parents[2]
SIDE = REPO / "test" / "helpers" / "lerobot_side.py"
BAGS = REPO / "bags"
NAMES = ["episode_0900_regrasp", "episode_0901_drop", "episode_0902_stall"]
FPS, HORIZON = 30, 32
VERSIONS = sorted(p.name.removeprefix("requirements-lerobot-").removesuffix(".txt")
                  for p in REPO.glob("requirements-lerobot-*.txt"))
pytestmark = pytest.mark.slow


def env_python(version: str) -> Path:
    """The environment's interpreter; skip (one line naming the make target) when it was never built."""
    root = Path(os.environ.get("ARM_LEROBOT_ENVS") or Path.home() / ".cache" / "arm_ros" / "lerobot") / version
    if not (root / ".stamp").is_file():
        pytest.skip(f"LeRobot {version} environment not built at {root}: run `make lerobot-env`")
    return root / "bin" / "python"


def side(version: str, *args) -> dict:
    """Run lerobot_side.py in the LeRobot environment; its last output line is the JSON result."""
    out = subprocess.run([str(env_python(version)), str(SIDE), *map(str, args)], capture_output=True, text=True,
                         timeout=600, env={**os.environ, "HF_HUB_OFFLINE": "1", "PYTHONPATH": ""})
    assert out.returncode == 0, out.stderr[-4000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def annotate(out: Path, cache: Path, bags: Path, *extra) -> int:
    return main(["annotate", str(bags), "--preset", "trossen_aloha", "--out", str(out), "--no-plots", "--no-mcap",
                 "--cache", str(cache), "--rule", "rabc", "--horizon", str(HORIZON), "--fps", str(FPS),
                 *map(str, extra)])


@pytest.fixture(scope="module")
def bags(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("bags")
    for name in NAMES:
        shutil.copytree(BAGS / name, root / name)
    return root


@pytest.fixture(scope="module")
def cache(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("cache")


@pytest.fixture(scope="module")
def annotated(tmp_path_factory, bags, cache) -> Path:
    """The three sample bags annotated for RA-BC at 30 fps, horizon 32 (LeRobot's chunk_size)."""
    out = tmp_path_factory.mktemp("annotated")
    assert annotate(out, cache, bags) == 0
    return out


def lengths(annotated: Path) -> list[int]:
    return [e["frames"] for e in json.loads((annotated / "mapping.json").read_text())["episodes"]]


@pytest.fixture(scope="module", params=VERSIONS)
def dataset(request, tmp_path_factory, annotated) -> tuple[str, Path]:
    """(version, root) of a dataset LeRobot's writer made with the annotated episodes' frame counts."""
    version = request.param
    env_python(version)
    root = tmp_path_factory.mktemp(f"lerobot-{version}") / "dataset"
    made = side(version, "make-dataset", root, "--fps", FPS, "--lengths", ",".join(map(str, lengths(annotated))))
    assert made == {"lerobot": version, "frames": sum(lengths(annotated)), "episodes": len(NAMES), "fps": FPS}
    return version, root


def test_dataset_episodes_accepts_lerobots_own_dataset_and_refuses_another_fps(dataset, bags, cache, tmp_path,
                                                                               capsys):
    """--dataset-episodes on the dataset LeRobot wrote: its index ranges and fps agree; another --fps, or
    none, is refused in one line naming its info.json and both rates."""
    _, root = dataset
    assert annotate(tmp_path / "ok", cache, bags, "--dataset-episodes", root) == 0
    capsys.readouterr()
    assert annotate(tmp_path / "other", cache, bags, "--dataset-episodes", root, "--fps", "15") == 2
    err = capsys.readouterr().err
    assert f"{root / 'meta' / 'info.json'}: the dataset is at 30 fps but --fps is 15" in err
    assert "Traceback" not in err and not (tmp_path / "other" / "awbc_weights.parquet").exists()


def test_frame_weights_equal_lerobots_rabc_on_its_loaders_batches(dataset, annotated):
    version, root = dataset
    r = side(version, "compare", root, "--weights", annotated / "awbc_weights.parquet",
             "--progress", annotated / "sarm_progress.parquet", "--chunk-size", HORIZON)
    total = sum(lengths(annotated))
    assert r["lerobot"] == version and r["frames_seen"] == total and r["batches"] == -(-total // 64)
    assert r["max_abs_diff"] <= 1e-6 and r["max_stat_diff"] <= 1e-6, r
    assert r["lerobot_class"] == "RABCWeights"
    # 0.4.4 has no ABC; from 0.6 FrameWeights is a SampleWeighter
    assert r["isinstance_sample_weighter"] is (None if version.startswith("0.4") else True)
    assert r["missing_stat_keys"] == []  # every global statistic LeRobot's train script logs
    assert r["delta_mean"][1] == pytest.approx(r["delta_mean"][0], abs=1e-6)
    assert r["delta_std"][1] == pytest.approx(r["delta_std"][0], abs=1e-6)
    assert r["num_frames"][0] == r["num_frames"][1] == total
    assert r["given_device"] == "meta"  # a device given at construction wins over the batch's


def test_the_parity_check_can_fail(dataset, annotated):
    """LeRobot at another chunk_size than the annotation's horizon: the comparison sees the difference."""
    version, root = dataset
    r = side(version, "compare", root, "--weights", annotated / "awbc_weights.parquet",
             "--progress", annotated / "sarm_progress.parquet", "--chunk-size", 8)
    assert r["max_abs_diff"] > 0.05


def test_weighted_sampler_over_lerobots_dataset_draws_by_weight(dataset, annotated):
    """weighted_sampler on LeRobotDataset(episodes=[1, 2]): positions map to the dataset's global index
    (episode 0 is never drawn), zero-weight frames are never drawn, each episode's share is its weight's."""
    version, root = dataset
    r = side(version, "sample", root, "--weights", annotated / "awbc_weights.parquet", "--episodes", "1,2")
    n = lengths(annotated)
    assert r["length"] == n[1] + n[2]
    assert r["first_index"] == [n[0] + p for p in r["first_positions"]]  # item at position p is frame n0 + p
    counts = np.array(r["counts"], np.float64)
    w = pq.read_table(annotated / "awbc_weights.parquet").to_pydict()
    weight = np.array(w["weight"], np.float64)
    assert counts[:n[0]].sum() == 0 and counts[weight == 0].sum() == 0 and (weight == 0).any()
    draws = counts.sum()
    share = weight[n[0]:n[0] + n[1]].sum() / weight[n[0]:].sum()  # episode 1's expected share
    sigma = np.sqrt(draws * share * (1 - share))
    assert abs(counts[n[0]:n[0] + n[1]].sum() - draws * share) < 5 * sigma


def train_flags(progress: Path) -> dict[str, list[str]]:
    """The RA-BC flags docs/annotating.md gives for each LeRobot line."""
    return {"0.4": ["--use_rabc=true", f"--rabc_progress_path={progress}", "--rabc_kappa=0.01",
                    "--rabc_head_mode=sparse"],
            "0.6": ["--sample_weighting.type=rabc", f"--sample_weighting.progress_path={progress}",
                    "--sample_weighting.kappa=0.01", "--sample_weighting.head_mode=sparse"]}


def test_the_documented_train_flags_are_the_ones_lerobot_train_parses(dataset, annotated):
    """Each line's flags, as docs/annotating.md writes them, parse with that version's lerobot-train
    config parser to RA-BC on our sarm_progress.parquet; the other line's are refused."""
    version, root = dataset
    progress = annotated / "sarm_progress.parquet"
    flags = train_flags(progress)
    docs = (REPO / "docs" / "annotating.md").read_text()
    assert all(f.split("=")[0] in docs for line in flags.values() for f in line)
    base = ["--dataset.repo_id=arm_ros/parity", f"--dataset.root={root}", "--policy.type=act"]
    mine, other = ("0.4", "0.6") if version.startswith("0.4") else ("0.6", "0.4")
    parsed = side(version, "cli", *base, *flags[mine])
    assert parsed["refused"] is None
    if mine == "0.4":
        assert parsed["rabc"] == {"use_rabc": True, "rabc_progress_path": str(progress), "rabc_kappa": 0.01,
                                  "rabc_epsilon": 1e-6, "rabc_head_mode": "sparse"}
    else:
        assert parsed["sample_weighting"] == {"type": "rabc", "progress_path": str(progress), "head_mode": "sparse",
                                              "kappa": 0.01, "epsilon": 1e-6}
    assert "unrecognized arguments" in side(version, "cli", *base, *flags[other])["refused"]
