"""LeRobot's ACT trained on ARM's weights through `weighted_sampler`, on a dataset `arm export lerobot` wrote:
ACT's forward has no per-sample loss (`reduction="none"`), so LeRobot's weighted-loss path raises TypeError
for it; drawing frames with probability proportional to their weight gives the same expected gradient with
LeRobot's own dataset, policy, processors and optimizer preset, unchanged. Runs in a LeRobot environment
(`make lerobot-env`), with arm_ros imported from this checkout:

    .venv/bin/arm export lerobot bags/ --preset trossen_aloha --fps 30 --size 64x48 --cameras high \\
        --model models/arm_sim_cnn --horizon 32 --out /tmp/act_ds
    ~/.cache/arm_ros/lerobot/0.6.1/bin/python bench/lerobot_weighted_act.py --dataset /tmp/act_ds \\
        --steps 200 --batch-size 4 [--uniform]

The weights are the export's annotation (ROOT/arm_annotation/awbc_weights.parquet, indexed by the dataset's
own `index`; --weights for another). Prints a table: steps, seconds per step, loss at the start and end,
the share of drawn frames whose weight is zero (0 with the sampler) and the mean weight drawn.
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
ANNOTATION_DIR = "arm_annotation"  # pipeline.export's (not imported: it reads bags, which this environment cannot)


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
    weights = FrameWeights(args.weights or args.dataset / ANNOTATION_DIR / "awbc_weights.parquet")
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
    parser.add_argument("--dataset", type=Path, required=True, help="the root `arm export lerobot --model` wrote")
    parser.add_argument("--weights", type=Path, default=None,
                        help="awbc_weights.parquet (default: the export's, ROOT/arm_annotation/)")
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--chunk", type=int, default=32, help="ACT's chunk_size (the annotation's --horizon)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--uniform", action="store_true", help="the baseline: frames drawn uniformly")
    args = parser.parse_args()
    torch.manual_seed(0)
    r = train(args)
    print(f"LeRobot {lerobot.__version__}, ACT, {r['frames']} frames, batch {args.batch_size}, {args.device}")
    print("| route | steps | s/step | loss (first 10%) | loss (last 10%) | zero-weight share | mean weight drawn |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    print(f"| {r['route']} | {r['steps']} | {r['s_per_step']:.3f} | {r['loss_first']:.3f} | {r['loss_last']:.3f} "
          f"| {r['zero_weight_share']:.3f} | {r['mean_weight_drawn']:.3f} |")


if __name__ == "__main__":
    main()
