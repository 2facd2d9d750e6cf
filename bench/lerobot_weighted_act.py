"""LeRobot's ACT trained on ARM's weights through `weighted_sampler`: ACT's forward has no per-sample loss
(`reduction="none"`), so LeRobot's weighted-loss path raises TypeError for it; drawing frames with
probability proportional to their weight gives the same expected gradient with LeRobot's own dataset,
policy, processors and optimizer preset, unchanged. Runs in a LeRobot environment (`make lerobot-env`),
with arm_ros imported from this checkout:

    ~/.cache/arm_ros/lerobot/0.6.1/bin/python bench/lerobot_weighted_act.py --dataset ROOT \\
        --weights out/awbc_weights.parquet --steps 200 [--frames FRAMES_DIR] [--uniform]

ROOT is a LeRobot dataset whose global `index` is the annotation's (`arm annotate --fps F
--dataset-episodes ROOT` checks it). With `--frames`, ROOT is first written by LeRobot's own
`LeRobotDataset.create/add_frame/save_episode` from the per-episode .npz files that
bench/lerobot_frames.py cut from bags. Prints a table: steps, seconds per step, loss at the start and
end, the share of drawn frames whose weight is zero (0 with the sampler) and the mean weight drawn.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import lerobot  # noqa: E402
from lerobot.configs.types import FeatureType  # noqa: E402
from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata  # noqa: E402
from lerobot.policies.act.configuration_act import ACTConfig  # noqa: E402
from lerobot.policies.act.modeling_act import ACTPolicy  # noqa: E402
from lerobot.policies.factory import make_pre_post_processors  # noqa: E402

from arm_ros.pipeline.weights import FrameWeights, weighted_sampler  # noqa: E402

try:  # LeRobot 0.6 moved it
    from lerobot.utils.feature_utils import dataset_to_policy_features
except ImportError:
    from lerobot.datasets.utils import dataset_to_policy_features

REPO_ID = "arm_ros/weighted_act"


def write_dataset(root: Path, frames: Path, fps: int) -> None:
    """A LeRobot dataset from bench/lerobot_frames.py's episode files, by LeRobot's own writer."""
    files = sorted(frames.glob("*.npz"))
    first = np.load(files[0])
    cams = [k for k in first.files if k.startswith("observation.images.")]
    features = {"observation.state": {"dtype": "float32", "shape": first["observation.state"].shape[1:],
                                      "names": None},
                "action": {"dtype": "float32", "shape": first["action"].shape[1:], "names": None},
                **{c: {"dtype": "image", "shape": first[c].shape[1:], "names": ["height", "width", "channels"]}
                   for c in cams}}
    ds = LeRobotDataset.create(REPO_ID, fps=fps, features=features, root=root, use_videos=False)
    for f in files:
        ep = np.load(f)
        for k in range(len(ep["action"])):
            ds.add_frame({**{key: ep[key][k] for key in ("observation.state", "action", *cams)},
                          "task": str(ep["task"])})
        ds.save_episode()
    if hasattr(ds, "finalize"):
        ds.finalize()


def make_policy(root: Path, chunk: int, device: torch.device):
    """A small ACT (no pretrained backbone: nothing downloaded) sized for 2 CPU cores."""
    meta = LeRobotDatasetMetadata(REPO_ID, root=root)
    features = dataset_to_policy_features(meta.features)
    outputs = {k: f for k, f in features.items() if f.type is FeatureType.ACTION}
    inputs = {k: f for k, f in features.items() if k not in outputs}
    cfg = ACTConfig(input_features=inputs, output_features=outputs, chunk_size=chunk, n_action_steps=chunk,
                    pretrained_backbone_weights=None, dim_model=128, dim_feedforward=512, n_encoder_layers=2,
                    n_decoder_layers=1, latent_dim=16, device=str(device))
    policy = ACTPolicy(cfg).to(device).train()
    pre, _ = make_pre_post_processors(cfg, dataset_stats=meta.stats)
    delta = {"action": [i / meta.fps for i in cfg.action_delta_indices]}
    return policy, pre, cfg, delta


def train(args: argparse.Namespace) -> dict:
    device = torch.device(args.device)
    policy, pre, cfg, delta = make_policy(args.dataset, args.chunk, device)
    dataset = LeRobotDataset(REPO_ID, root=args.dataset, delta_timestamps=delta)
    weights = FrameWeights(args.weights)
    draws = args.steps * args.batch_size
    sampler = (torch.utils.data.RandomSampler(dataset, replacement=True, num_samples=draws) if args.uniform
               else weighted_sampler(weights, dataset, num_samples=draws))
    loader = torch.utils.data.DataLoader(dataset, batch_size=args.batch_size, sampler=sampler, drop_last=True)
    optimizer = cfg.get_optimizer_preset().build(policy.parameters())
    losses, drawn, start = [], [], time.perf_counter()
    for batch in loader:
        drawn.append(weights.lookup(batch["index"].numpy()))
        loss, _ = policy.forward(pre(batch))
        loss.backward()
        optimizer.step()
        optimizer.zero_grad()
        losses.append(loss.item())
    seconds = time.perf_counter() - start
    w = np.concatenate(drawn)
    k = max(1, len(losses) // 10)
    return {"route": "uniform" if args.uniform else "weighted_sampler", "steps": len(losses),
            "s_per_step": seconds / len(losses), "loss_first": float(np.mean(losses[:k])),
            "loss_last": float(np.mean(losses[-k:])), "zero_weight_share": float(np.mean(w == 0)),
            "mean_weight_drawn": float(w.mean()), "frames": len(dataset)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--dataset", type=Path, required=True, help="LeRobot dataset root")
    parser.add_argument("--weights", type=Path, required=True, help="arm annotate's awbc_weights.parquet")
    parser.add_argument("--frames", type=Path, help="write --dataset first from these episode .npz files")
    parser.add_argument("--fps", type=int, default=30, help="the dataset's rate (with --frames)")
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--chunk", type=int, default=32, help="ACT's chunk_size (the annotation's --horizon)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--uniform", action="store_true", help="the baseline: frames drawn uniformly")
    args = parser.parse_args()
    torch.manual_seed(0)
    if args.frames is not None:
        started = time.perf_counter()
        write_dataset(args.dataset, args.frames, args.fps)
        print(f"dataset written by LeRobot {lerobot.__version__} in {time.perf_counter() - started:.1f} s")
    r = train(args)
    print(f"LeRobot {lerobot.__version__}, ACT, {r['frames']} frames, batch {args.batch_size}, {args.device}")
    print("| route | steps | s/step | loss (first 10%) | loss (last 10%) | zero-weight share | mean weight drawn |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    print(f"| {r['route']} | {r['steps']} | {r['s_per_step']:.3f} | {r['loss_first']:.3f} | {r['loss_last']:.3f} "
          f"| {r['zero_weight_share']:.3f} | {r['mean_weight_drawn']:.3f} |")


if __name__ == "__main__":
    main()
