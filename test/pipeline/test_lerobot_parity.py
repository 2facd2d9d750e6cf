"""The exporter and the weights against LeRobot's own installed code, one LeRobot line per environment (`make
lerobot-env`: 0.4.4 with `RABCWeights`, 0.6.1 with `make_sample_weighter` and the `SampleWeighter` ABC).
LeRobot pins a torch the project's venv cannot share, so test/helpers/lerobot_side.py runs inside each
environment, with arm_ros imported from this checkout, once per environment (its imports cost ~10 s): the
sample bags are exported here (`arm export lerobot --fps 30 --model`, which annotates them `--rule rabc`);
there, LeRobotDataset loads the export, LeRobot's RA-BC weighs every batch of a shuffled DataLoader over it
from its sarm_progress.parquet and FrameWeights must give the same weights from the annotation's
awbc_weights.parquet; LeRobot's writer makes a dataset of the same frame counts for --dataset-episodes.
Without an environment its tests skip, naming `make lerobot-env`."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import av
import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest

from arm_ros.cli import main
from arm_ros.core.resources import resolve_model

REPO = Path(__file__).resolve().parents[2]
SIDE = REPO / "test" / "helpers" / "lerobot_side.py"
BAGS = REPO / "bags"
NAMES = ["episode_0900_regrasp", "episode_0901_drop", "episode_0902_stall"]
FPS, HORIZON, PROBE = 30, 32, 100  # PROBE: episode 1's frame compared pixel for pixel
VERSIONS = sorted(p.name.removeprefix("requirements-lerobot-").removesuffix(".txt")
                  for p in REPO.glob("requirements-lerobot-*.txt"))
pytestmark = pytest.mark.slow


def env_python(version: str) -> Path:
    """The environment's interpreter; skip (one line naming the make target) when it was never built."""
    root = Path(os.environ.get("ARM_LEROBOT_ENVS") or Path.home() / ".cache" / "arm_ros" / "lerobot") / version
    if not (root / ".stamp").is_file():
        pytest.skip(f"LeRobot {version} environment not built at {root}: run `make lerobot-env`")
    return root / "bin" / "python"


def side(version: str, spec: dict, folder: Path) -> dict:
    """Run lerobot_side.py in the LeRobot environment on `spec`; its last output line is the JSON evidence."""
    path = folder / "spec.json"
    path.write_text(json.dumps(spec, default=str))
    out = subprocess.run([str(env_python(version)), str(SIDE), str(path)], capture_output=True, text=True,
                         timeout=900, env={**os.environ, "HF_HUB_OFFLINE": "1", "PYTHONPATH": ""})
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
def exported(tmp_path_factory, bags, cache) -> Path:
    """The sample bags exported at 30 fps, 32x24, the high camera only (LeRobot decodes every item's video
    frames: one camera keeps its DataLoader pass short; test_lerobot_export.py reads all three), AV1, with
    the bundled model's RA-BC annotation at horizon 32 (LeRobot's chunk_size): sarm_progress.parquet in the
    root, the rest in arm_annotation/."""
    root = tmp_path_factory.mktemp("export") / "dataset"
    assert main(["export", "lerobot", str(bags), "--preset", "trossen_aloha", "--fps", str(FPS), "--size", "32x24",
                 "--cameras", "high", "--model", str(resolve_model(None)), "--horizon", str(HORIZON),
                 "--cache", str(cache), "--out", str(root)]) == 0
    return root


@pytest.fixture(scope="module")
def png(tmp_path_factory, bags) -> Path:
    """One sample bag at 5 fps, 32x24, images as PNG in the data table (--video none)."""
    root = tmp_path_factory.mktemp("png") / "dataset"
    assert main(["export", "lerobot", str(bags / NAMES[1]), "--preset", "trossen_aloha", "--fps", "5", "--size",
                 "32x24", "--video", "none", "--task", "stack", "--out", str(root)]) == 0
    return root


@pytest.fixture(scope="module")
def annotated(exported) -> Path:
    return exported / "arm_annotation"


def lengths(annotated: Path) -> list[int]:
    return [e["frames"] for e in json.loads((annotated / "mapping.json").read_text())["episodes"]]


def line(version: str) -> tuple[str, str]:
    """(this version's LeRobot line, the other line) of train_flags."""
    return ("0.4", "0.6") if version.startswith("0.4") else ("0.6", "0.4")


@pytest.fixture(scope="module", params=VERSIONS)
def evidence(request, tmp_path_factory, exported, annotated, png) -> tuple[str, Path, dict]:
    """(version, the root LeRobot's writer made, every check's evidence) from one call into the environment."""
    version = request.param
    env_python(version)
    folder = tmp_path_factory.mktemp(f"lerobot-{version}")
    base = ["--dataset.repo_id=arm_ros/parity", f"--dataset.root={exported}", "--policy.type=act"]
    flags = train_flags(exported / "sarm_progress.parquet")
    spec = {"made": {"root": folder / "made", "fps": FPS, "lengths": lengths(annotated)},
            "export": {"root": exported, "weights": annotated / "awbc_weights.parquet",
                       "probe": lengths(annotated)[0] + PROBE,
                       "chunk_size": HORIZON, "other_chunk_size": 8},
            "png": {"root": png, "probe": 7},
            "flags": {which: base + flags[name] for which, name in zip(("mine", "other"), line(version))}}
    result = side(version, spec, folder)
    assert result["lerobot"] == version
    return version, folder / "made", result


def test_dataset_episodes_accepts_lerobots_own_dataset_and_refuses_another_fps(evidence, annotated, bags, cache,
                                                                               tmp_path, capsys):
    """--dataset-episodes on the dataset LeRobot wrote: its index ranges and fps agree; another --fps, or
    none, is refused in one line naming its info.json and both rates."""
    _, root, r = evidence
    assert r["made"] == {"frames": sum(lengths(annotated)), "episodes": len(NAMES), "fps": FPS}
    assert annotate(tmp_path / "ok", cache, bags, "--dataset-episodes", root) == 0
    capsys.readouterr()
    assert annotate(tmp_path / "other", cache, bags, "--dataset-episodes", root, "--fps", "15") == 2
    err = capsys.readouterr().err
    assert f"{root / 'meta' / 'info.json'}: the dataset is at 30 fps but --fps is 15" in err
    assert "Traceback" not in err and not (tmp_path / "other" / "awbc_weights.parquet").exists()


def test_lerobot_loads_the_export_frame_for_frame(evidence, exported, annotated):
    """LeRobotDataset(repo_id, root=ROOT) on what `arm export lerobot` wrote: every episode's frame count and
    index range is the annotation's, the fps and task ours; an item's state, action and images are the
    data table's row and our own decode of the video (PyAV), so LeRobot reads the frames we wrote."""
    _, _, r = evidence
    got, n = r["loaded"], lengths(annotated)
    bounds = np.concatenate([[0], np.cumsum(n)]).tolist()
    assert (got["frames"], got["total_frames"], got["episodes"], got["fps"]) == (sum(n), sum(n), len(NAMES), FPS)
    assert (got["lengths"], got["from"], got["to"]) == (n, bounds[:-1], bounds[1:])
    assert got["index"] == list(range(sum(n)))
    assert got["episode_index"] == [e for e, k in enumerate(n) for _ in range(k)]
    task = pq.read_table(exported / "meta" / "tasks.parquet").to_pydict()["task"][0]
    assert got["tasks"] == {task: 0}
    probe, index = got["probe"], n[0] + PROBE
    row = pq.read_table(exported / "data" / "chunk-000" / "file-000.parquet").slice(index, 1).to_pylist()[0]
    assert (probe["index"], probe["episode_index"], probe["frame_index"], probe["task"]) == (index, 1, PROBE, task)
    assert probe["timestamp"] == pytest.approx(PROBE / FPS, abs=1e-6)
    assert np.allclose(probe["state"], row["observation.state"]) and np.allclose(probe["action"], row["action"])
    assert sorted(probe["images"]) == ["observation.images.cam_high"]
    for key, image in probe["images"].items():
        with av.open(str(exported / "videos" / key / "chunk-000" / "file-000.mp4")) as c:
            ours = next(f for k, f in enumerate(c.decode(video=0)) if k == index).to_ndarray(format="rgb24")
        theirs = np.array(image, np.int16)
        assert theirs.shape == ours.shape and np.abs(theirs - ours).max() <= 1, key


def test_lerobot_loads_png_images_exactly(evidence, png):
    """--video none: LeRobot reads the PNG image features of the data table, pixel for pixel."""
    got = evidence[2]["png"]
    data = pq.read_table(png / "data" / "chunk-000" / "file-000.parquet").to_pydict()
    assert (got["frames"], got["episodes"], got["fps"], got["tasks"]) == (len(data["index"]), 1, 5, {"stack": 0})
    assert got["probe"]["index"] == 7 and sorted(got["probe"]["images"]) == [
        f"observation.images.cam_{c}" for c in ("high", "left_wrist", "right_wrist")]
    for key, image in got["probe"]["images"].items():
        ours = cv2.cvtColor(cv2.imdecode(np.frombuffer(data[key][7]["bytes"], np.uint8), cv2.IMREAD_COLOR),
                            cv2.COLOR_BGR2RGB)
        assert np.array_equal(np.array(image, np.uint8), ours), key


def test_frame_weights_equal_lerobots_rabc_on_its_loaders_batches(evidence, annotated):
    """LeRobot's RA-BC from the export's sarm_progress.parquet and FrameWeights from its awbc_weights.parquet
    agree within 1e-6 on every batch of LeRobot's DataLoader over the exported dataset."""
    version, _, evidence_ = evidence
    r = evidence_["compare"]
    total = sum(lengths(annotated))
    assert r["frames_seen"] == total and r["batches"] == -(-total // 64)
    assert r["max_abs_diff"] <= 1e-6 and r["max_stat_diff"] <= 1e-6, r
    assert r["lerobot_class"] == "RABCWeights"
    # 0.4.4 has no ABC; from 0.6 FrameWeights is a SampleWeighter
    assert r["isinstance_sample_weighter"] is (None if version.startswith("0.4") else True)
    assert r["missing_stat_keys"] == []  # every global statistic LeRobot's train script logs
    assert r["delta_mean"][1] == pytest.approx(r["delta_mean"][0], abs=1e-6)
    assert r["delta_std"][1] == pytest.approx(r["delta_std"][0], abs=1e-6)
    assert r["num_frames"][0] == r["num_frames"][1] == total
    assert r["given_device"] == "meta"  # a device given at construction wins over the batch's


def test_the_parity_check_can_fail(evidence):
    """LeRobot at another chunk_size than the annotation's horizon: the comparison sees the difference."""
    assert evidence[2]["compare"]["other_chunk_max_abs_diff"] > 0.05


def test_weighted_sampler_over_lerobots_dataset_draws_by_weight(evidence, annotated):
    """weighted_sampler on LeRobotDataset(episodes=[1, 2]): positions map to the dataset's global index
    (episode 0 is never drawn), zero-weight frames are never drawn, each episode's share is its weight's."""
    r = evidence[2]["sample"]
    n = lengths(annotated)
    assert r["length"] == n[1] + n[2]
    assert r["first_index"] == [n[0] + p for p in r["first_positions"]]  # the row at position p is frame n0 + p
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


def test_the_documented_train_flags_are_the_ones_lerobot_train_parses(evidence, exported):
    """Each line's flags, as docs/annotating.md writes them, parse with that version's lerobot-train
    config parser to RA-BC on the export's sarm_progress.parquet; the other line's are refused."""
    version, _, r = evidence
    progress = exported / "sarm_progress.parquet"
    flags = train_flags(progress)
    docs = (REPO / "docs" / "annotating.md").read_text()
    assert all(f.split("=")[0] in docs for line_ in flags.values() for f in line_)
    parsed = r["flags"]["mine"]
    assert parsed["refused"] is None
    if line(version)[0] == "0.4":
        assert parsed["rabc"] == {"use_rabc": True, "rabc_progress_path": str(progress), "rabc_kappa": 0.01,
                                  "rabc_epsilon": 1e-6, "rabc_head_mode": "sparse"}
    else:
        assert parsed["sample_weighting"] == {"type": "rabc", "progress_path": str(progress), "head_mode": "sparse",
                                              "kappa": 0.01, "epsilon": 1e-6}
    assert "unrecognized arguments" in r["flags"]["other"]["refused"]
