"""The LeRobot side of test/pipeline/test_lerobot_parity.py, run by a LeRobot environment's own Python
(`make lerobot-env`), which has LeRobot and its pinned torch but not the project's venv: arm_ros is
imported from this checkout by sys.path, as a LeRobot user would use it.

    lerobot_side.py SPEC.json

One call per environment does every check (LeRobot's imports cost ~10 s a call), SPEC naming:
- `made`: a root where LeRobot's own writer makes a dataset of `lengths` frames per episode at `fps`
  (for --dataset-episodes on the main side);
- `export`: the root `arm export lerobot --model` wrote (its sarm_progress.parquet, and the annotation's
  awbc_weights.parquet in arm_annotation/): LeRobotDataset loads it, LeRobot's RA-BC and FrameWeights
  weigh every batch of a shuffled DataLoader over it (at `chunk_size`, and at `other_chunk_size` to show
  the comparison can fail), weighted_sampler draws over LeRobotDataset(episodes=[1, 2]);
- `png`: the root of an export with `--video none` (PNG images in the data table), loaded the same way;
- `flags`: per LeRobot line, lerobot-train flags to parse with this version's own config parser.
It prints one JSON object of evidence as its last line of output.

Videos are decoded with `video_backend="pyav"`: torchcodec is installed in both environments but its
library does not load here (it wants FFmpeg shared libraries the environment lacks), and LeRobot 0.4.4
does not fall back by itself.
"""
from __future__ import annotations

import contextlib
import io
import json
import sys
from pathlib import Path
from types import SimpleNamespace

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import lerobot  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from lerobot.datasets.lerobot_dataset import LeRobotDataset  # noqa: E402

from arm_ros.pipeline.weights import FrameWeights, weighted_sampler  # noqa: E402

REPO_ID = "arm_ros/parity"
STATE = 14  # ALOHA's two 7-D arms
BACKEND = "pyav"


def dataset(root: Path, **kwargs) -> LeRobotDataset:
    return LeRobotDataset(REPO_ID, root=root, video_backend=BACKEND, **kwargs)


def make_dataset(root: Path, fps: int, lengths: list[int]) -> dict:
    """Episodes of the given lengths written by LeRobotDataset.create/add_frame/save_episode, state and
    action only (the weights need frames and indices, not pixels)."""
    features = {"observation.state": {"dtype": "float32", "shape": (STATE,), "names": None},
                "action": {"dtype": "float32", "shape": (STATE,), "names": None}}
    ds = LeRobotDataset.create(REPO_ID, fps=fps, features=features, root=root, use_videos=False)
    rng = np.random.default_rng(0)
    for n in lengths:
        for _ in range(n):
            ds.add_frame({"observation.state": rng.normal(size=STATE).astype(np.float32),
                          "action": rng.normal(size=STATE).astype(np.float32), "task": "transfer the cube"})
        ds.save_episode()
    if hasattr(ds, "finalize"):
        ds.finalize()
    back = dataset(root)
    return {"frames": len(back), "episodes": back.num_episodes, "fps": back.fps}


def loaded(root: Path, probe: int) -> dict:
    """What LeRobotDataset makes of the export: counts, fps, tasks, index ranges, one item's features
    (its images as uint8, to compare with the main side's own decode of the video)."""
    ds = dataset(root)
    episodes = ds.meta.episodes
    item = ds[probe]
    images = {k: (v.numpy() * 255).round().astype(np.uint8).transpose(1, 2, 0).tolist()
              for k, v in item.items() if k.startswith("observation.images.")}
    return {"frames": len(ds), "episodes": ds.num_episodes, "fps": ds.fps, "total_frames": ds.meta.total_frames,
            "tasks": {str(t): int(i) for t, i in zip(ds.meta.tasks.index, ds.meta.tasks["task_index"])},
            "lengths": [int(n) for n in episodes["length"]],
            "from": [int(n) for n in episodes["dataset_from_index"]],
            "to": [int(n) for n in episodes["dataset_to_index"]],
            "index": [int(i) for i in ds.hf_dataset["index"]],
            "episode_index": [int(i) for i in ds.hf_dataset["episode_index"]],
            "probe": {"index": int(item["index"]), "frame_index": int(item["frame_index"]),
                      "episode_index": int(item["episode_index"]), "task": item["task"],
                      "timestamp": float(item["timestamp"]), "state": item["observation.state"].tolist(),
                      "action": item["action"].tolist(), "images": images}}


def lerobot_weighter(progress: Path, chunk_size: int, kappa: float):
    """LeRobot's own RA-BC weighter, built the way its train script builds it in this version, and its
    SampleWeighter ABC (None before 0.6)."""
    try:
        from lerobot.utils.sample_weighting import SampleWeighter, SampleWeightingConfig, make_sample_weighter
    except ImportError:  # 0.4.3-0.5.x: lerobot_train.py constructs RABCWeights itself
        from lerobot.utils.rabc import RABCWeights

        return RABCWeights(progress_path=progress, chunk_size=chunk_size, head_mode="sparse", kappa=kappa,
                           device=torch.device("cpu")), None
    from lerobot.policies.act.configuration_act import ACTConfig

    policy = SimpleNamespace(config=ACTConfig(chunk_size=chunk_size, n_action_steps=chunk_size))
    config = SampleWeightingConfig(type="rabc", progress_path=str(progress), kappa=kappa)
    return make_sample_weighter(config, policy, torch.device("cpu")), SampleWeighter


def compare(root: Path, weights: Path, chunk_size: int, other_chunk_size: int, kappa: float = 0.01,
            batch_size: int = 64) -> dict:
    """LeRobot's RA-BC (from the root's sarm_progress.parquet) and FrameWeights on every batch of a
    shuffled DataLoader over LeRobot's dataset class; LeRobot at another chunk size on the same batches."""
    progress = root / "sarm_progress.parquet"
    theirs, abc = lerobot_weighter(progress, chunk_size, kappa)
    other, _ = lerobot_weighter(progress, other_chunk_size, kappa)
    ours = FrameWeights(weights)
    loader = torch.utils.data.DataLoader(dataset(root), batch_size=batch_size, shuffle=True,
                                         generator=torch.Generator().manual_seed(0))
    worst, stat_worst, other_worst, batches, seen = 0.0, 0.0, 0.0, 0, set()
    for batch in loader:
        w_theirs, s_theirs = theirs.compute_batch_weights(batch)
        w_ours, s_ours = ours.compute_batch_weights(batch)
        assert w_ours.device == batch["index"].device and w_ours.dtype == w_theirs.dtype, (w_ours.device, w_ours.dtype)
        worst = max(worst, float((w_ours - w_theirs).abs().max()))
        other_worst = max(other_worst, float((w_ours - other.compute_batch_weights(batch)[0]).abs().max()))
        stat_worst = max(stat_worst, max(abs(float(s_ours[k]) - float(v)) for k, v in s_theirs.items()))
        batches += 1
        seen.update(batch["index"].tolist())
    stats_theirs, stats_ours = theirs.get_stats(), ours.get_stats()
    return {"max_abs_diff": worst, "max_stat_diff": stat_worst, "other_chunk_max_abs_diff": other_worst,
            "batches": batches, "frames_seen": len(seen),
            "isinstance_sample_weighter": None if abc is None else isinstance(ours, abc),
            "lerobot_class": type(theirs).__name__, "batch_stat_keys": sorted(s_theirs),
            "missing_stat_keys": sorted(set(stats_theirs) - set(stats_ours) - {"head_mode", "kappa"}),
            "delta_mean": [stats_theirs["delta_mean"], stats_ours["delta_mean"]],
            "delta_std": [stats_theirs["delta_std"], stats_ours["delta_std"]],
            "num_frames": [stats_theirs["num_frames"], stats_ours["num_frames"]],
            "given_device": str(FrameWeights(weights, device="meta").compute_batch_weights(batch)[0].device)}


def sample(root: Path, weights: Path, episodes: list[int], draws: int = 20000) -> dict:
    """weighted_sampler over a LeRobotDataset of some episodes: each drawn position's global index, and
    how often each index was drawn against its weight."""
    ds = dataset(root, episodes=episodes)
    sampler = weighted_sampler(weights, ds, num_samples=draws, generator=torch.Generator().manual_seed(1))
    positions = list(sampler)
    index = [int(ds.hf_dataset[p]["index"]) for p in positions[:50]]  # the dataset's own row at that position
    counts = np.bincount(np.asarray(ds.hf_dataset["index"], np.int64)[positions],
                         minlength=len(FrameWeights(weights).table))
    return {"length": len(ds), "first_index": index, "first_positions": positions[:50], "counts": counts.tolist()}


def parse_flags(flags: list[str]) -> dict:
    """What lerobot-train's parser (draccus over TrainPipelineConfig) makes of these flags: the weighting
    settings, or the refusal."""
    import draccus
    import lerobot.policies  # noqa: F401 - registers --policy.type choices
    from lerobot.configs.train import TrainPipelineConfig

    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            cfg = draccus.parse(TrainPipelineConfig, args=flags)
    except SystemExit:
        return {"refused": err.getvalue().strip().splitlines()[-1]}
    weighting = getattr(cfg, "sample_weighting", None)
    fields = ("type", "progress_path", "head_mode", "kappa", "epsilon")
    return {"refused": None,
            "sample_weighting": None if weighting is None else {k: getattr(weighting, k) for k in fields},
            "rabc": {k: getattr(cfg, k) for k in ("use_rabc", "rabc_progress_path", "rabc_kappa", "rabc_epsilon",
                                                   "rabc_head_mode") if hasattr(cfg, k)}}


def main() -> None:
    spec = json.loads(Path(sys.argv[1]).read_text())
    made, export = spec["made"], spec["export"]
    root, weights = Path(export["root"]), Path(export["weights"])
    result = {"lerobot": lerobot.__version__,
              "made": make_dataset(Path(made["root"]), made["fps"], made["lengths"]),
              "loaded": loaded(root, export["probe"]),
              "png": loaded(Path(spec["png"]["root"]), spec["png"]["probe"]),
              "compare": compare(root, weights, export["chunk_size"], export["other_chunk_size"]),
              "sample": sample(root, weights, [1, 2]),
              "flags": {line: parse_flags(flags) for line, flags in spec["flags"].items()}}
    print(json.dumps(result))


if __name__ == "__main__":
    main()
