"""The LeRobot side of test/pipeline/test_lerobot_parity.py, run by a LeRobot environment's own Python
(`make lerobot-env`), which has LeRobot and its pinned torch but not the project's venv: arm_ros is
imported from this checkout by sys.path, as a LeRobot user would use it.

    lerobot_side.py make-dataset ROOT --fps F --lengths N,N,...   a dataset made by LeRobot's own writer
    lerobot_side.py compare ROOT --weights W --progress P --chunk-size H   LeRobot's RA-BC vs FrameWeights
    lerobot_side.py sample ROOT --weights W --episodes K,K,...   weighted_sampler over LeRobot's dataset class
    lerobot_side.py cli FLAG...   lerobot-train's own config parser on these flags

Each prints one JSON object (the test's evidence) as its last line of output.
"""
from __future__ import annotations

import argparse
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


def make_dataset(args: argparse.Namespace) -> dict:
    """Episodes of the given lengths written by LeRobotDataset.create/add_frame/save_episode, state and
    action only (the weights need frames and indices, not pixels)."""
    features = {"observation.state": {"dtype": "float32", "shape": (STATE,), "names": None},
                "action": {"dtype": "float32", "shape": (STATE,), "names": None}}
    ds = LeRobotDataset.create(REPO_ID, fps=args.fps, features=features, root=args.root, use_videos=False)
    rng = np.random.default_rng(0)
    for n in args.lengths:
        for _ in range(n):
            ds.add_frame({"observation.state": rng.normal(size=STATE).astype(np.float32),
                          "action": rng.normal(size=STATE).astype(np.float32), "task": "transfer the cube"})
        ds.save_episode()
    if hasattr(ds, "finalize"):
        ds.finalize()
    back = LeRobotDataset(REPO_ID, root=args.root)
    return {"lerobot": lerobot.__version__, "frames": len(back), "episodes": back.num_episodes, "fps": back.fps}


def lerobot_weighter(args: argparse.Namespace):
    """LeRobot's own RA-BC weighter, built the way its train script builds it in this version."""
    try:
        from lerobot.utils.sample_weighting import SampleWeightingConfig, make_sample_weighter
    except ImportError:  # 0.4.3-0.5.x: lerobot_train.py constructs RABCWeights itself
        from lerobot.utils.rabc import RABCWeights

        return RABCWeights(progress_path=args.progress, chunk_size=args.chunk_size, head_mode="sparse",
                           kappa=args.kappa, device=torch.device("cpu")), None
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.utils.sample_weighting import SampleWeighter

    policy = SimpleNamespace(config=ACTConfig(chunk_size=args.chunk_size, n_action_steps=args.chunk_size))
    config = SampleWeightingConfig(type="rabc", progress_path=str(args.progress), kappa=args.kappa)
    return make_sample_weighter(config, policy, torch.device("cpu")), SampleWeighter


def compare(args: argparse.Namespace) -> dict:
    """Both weighters on every batch of a shuffled DataLoader over LeRobot's dataset class."""
    theirs, abc = lerobot_weighter(args)
    ours = FrameWeights(args.weights)
    loader = torch.utils.data.DataLoader(LeRobotDataset(REPO_ID, root=args.root), batch_size=args.batch_size,
                                         shuffle=True, generator=torch.Generator().manual_seed(0))
    worst, stat_worst, batches, seen = 0.0, 0.0, 0, set()
    for batch in loader:
        w_theirs, s_theirs = theirs.compute_batch_weights(batch)
        w_ours, s_ours = ours.compute_batch_weights(batch)
        assert w_ours.device == batch["index"].device and w_ours.dtype == w_theirs.dtype, (w_ours.device, w_ours.dtype)
        worst = max(worst, float((w_ours - w_theirs).abs().max()))
        stat_worst = max(stat_worst, max(abs(float(s_ours[k]) - float(v)) for k, v in s_theirs.items()))
        batches += 1
        seen.update(batch["index"].tolist())
    stats_theirs, stats_ours = theirs.get_stats(), ours.get_stats()
    return {"lerobot": lerobot.__version__, "max_abs_diff": worst, "max_stat_diff": stat_worst, "batches": batches,
            "frames_seen": len(seen), "isinstance_sample_weighter": None if abc is None else isinstance(ours, abc),
            "lerobot_class": type(theirs).__name__, "batch_stat_keys": sorted(s_theirs),
            "missing_stat_keys": sorted(set(stats_theirs) - set(stats_ours) - {"head_mode", "kappa"}),
            "delta_mean": [stats_theirs["delta_mean"], stats_ours["delta_mean"]],
            "delta_std": [stats_theirs["delta_std"], stats_ours["delta_std"]],
            "num_frames": [stats_theirs["num_frames"], stats_ours["num_frames"]],
            "given_device": str(FrameWeights(args.weights, device="meta").compute_batch_weights(batch)[0].device)}


def sample(args: argparse.Namespace) -> dict:
    """weighted_sampler over a LeRobotDataset of some episodes: each drawn position's global index, and
    how often each index was drawn against its weight."""
    ds = LeRobotDataset(REPO_ID, root=args.root, episodes=args.episodes)
    sampler = weighted_sampler(args.weights, ds, num_samples=args.draws, generator=torch.Generator().manual_seed(1))
    positions = list(sampler)
    index = [int(ds[p]["index"]) for p in positions[:50]]  # the dataset's own item at that position
    counts = np.bincount(np.asarray(ds.hf_dataset["index"], np.int64)[positions], minlength=len(FrameWeights(
        args.weights).table))
    return {"lerobot": lerobot.__version__, "length": len(ds), "first_index": index,
            "first_positions": positions[:50], "counts": counts.tolist()}


def cli(args: argparse.Namespace) -> dict:
    """What lerobot-train's parser (draccus over TrainPipelineConfig) makes of these flags: the weighting
    settings, or the refusal."""
    import contextlib
    import io

    import draccus
    import lerobot.policies  # noqa: F401 - registers --policy.type choices
    from lerobot.configs.train import TrainPipelineConfig

    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            cfg = draccus.parse(TrainPipelineConfig, args=args.flags)
    except SystemExit:
        return {"lerobot": lerobot.__version__, "refused": err.getvalue().strip().splitlines()[-1]}
    weighting = getattr(cfg, "sample_weighting", None)
    fields = ("type", "progress_path", "head_mode", "kappa", "epsilon")
    return {"lerobot": lerobot.__version__, "refused": None,
            "sample_weighting": None if weighting is None else {k: getattr(weighting, k) for k in fields},
            "rabc": {k: getattr(cfg, k) for k in ("use_rabc", "rabc_progress_path", "rabc_kappa", "rabc_epsilon",
                                                   "rabc_head_mode") if hasattr(cfg, k)}}


def main() -> None:
    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers(dest="command", required=True)
    make = sub.add_parser("make-dataset")
    make.add_argument("root", type=Path)
    make.add_argument("--fps", type=int, required=True)
    make.add_argument("--lengths", type=lambda s: [int(n) for n in s.split(",")], required=True)
    cmp = sub.add_parser("compare")
    cmp.add_argument("root", type=Path)
    cmp.add_argument("--weights", type=Path, required=True)
    cmp.add_argument("--progress", type=Path, required=True)
    cmp.add_argument("--chunk-size", type=int, required=True)
    cmp.add_argument("--kappa", type=float, default=0.01)
    cmp.add_argument("--batch-size", type=int, default=64)
    smp = sub.add_parser("sample")
    smp.add_argument("root", type=Path)
    smp.add_argument("--weights", type=Path, required=True)
    smp.add_argument("--episodes", type=lambda s: [int(n) for n in s.split(",")], required=True)
    smp.add_argument("--draws", type=int, default=20000)
    sub.add_parser("cli")  # every argument after `cli` is a lerobot-train flag
    args, args.flags = parser.parse_known_args()
    if args.flags and args.command != "cli":
        parser.error(f"unrecognized arguments: {' '.join(args.flags)}")
    result = {"make-dataset": make_dataset, "compare": compare, "sample": sample, "cli": cli}[args.command](args)
    print(json.dumps(result))


if __name__ == "__main__":
    main()
