"""A SARM-style stage baseline, evaluated beside ARM.

Same encoder and aggregator; heads predict the task stage and the fraction of it done, trained on
targets built SARM's way from stage boundaries: stage k starts when ground-truth progress first
enters band k, and within a stage the target grows linearly in time. The targets are monotonic
by construction, so the baseline cannot represent a drop or a stall, which is what ARM's
tri-state formulation addresses.

A stage checkpoint is an ARM checkpoint (encoder and aggregator, loaded by the one checkpoint
loader through `load_engine`) with the stage heads beside it in `stage_heads.safetensors`, and
`"kind": "stage_baseline"` in its config.json. It trains with ARM's chunked batches and schedule.
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from torch import nn
from torch.nn import functional as F

from arm_ros.core.atomic import atomic_path
from arm_ros.core.errors import ArmError
from arm_ros.core.labels import labels_from_progress
from arm_ros.model.checkpoint import check_kind, load_config, save_checkpoint
from arm_ros.model.config import ModelConfig
from arm_ros.model.network import ArmModel, mlp
from arm_ros.pipeline.annotation import EpisodeAnnotation
from arm_ros.pipeline.backends import StepEncoder
from arm_ros.pipeline.engine import Engine, load_engine
from arm_ros.training.config import TrainConfig
from arm_ros.training.dataset import Episode
from arm_ros.training.train import optimizer, prepare, run_epoch, steps_per_epoch, unfold, window_inputs

STAGE_BANDS = (0.0, 0.3, 0.55, 0.8)  # reach, grasp and lift, carry, handover (lower bounds of progress)
STAGE_WEIGHTS = "stage_heads.safetensors"
KIND = "stage_baseline"


def stage_targets(progress: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """SARM targets per tick: stage index and within-stage time fraction, monotonic in time."""
    n = len(progress)
    starts = [0]
    for band in STAGE_BANDS[1:]:
        hit = np.flatnonzero(progress >= band)
        if not len(hit) or hit[0] < starts[-1]:
            break
        starts.append(int(hit[0]))
    ends = starts[1:] + [n - 1]
    stage, frac = np.zeros(n, np.int64), np.zeros(n, np.float32)
    for s, (a, b) in enumerate(zip(starts, ends)):
        idx = np.arange(a, n if s == len(starts) - 1 else b)
        stage[idx] = s
        frac[idx] = np.clip((idx - a) / max(b - a, 1), 0, 1)
    return stage, frac


class StageHeads(nn.Module):
    """Stage logits and within-stage fraction from the aggregator's hidden states."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.stage_head = mlp(cfg.d_model, len(STAGE_BANDS), cfg.d_model)
        self.frac_head = mlp(cfg.d_model, 1, cfg.d_model)

    def forward(self, model: ArmModel, feats: torch.Tensor, state: torch.Tensor, task: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, T, D) features, raw (B, T, 14) states and (B,) task indices -> stage logits (B, T, K),
        fractions (B, T)."""
        h = model.aggregator.hidden(feats, (state - model.state_mean) / model.state_std, model.encoder.encode_task(task))
        return self.stage_head(h), torch.sigmoid(self.frac_head(h)).squeeze(-1)


def stage_loss(heads: StageHeads):
    """The loss `run_epoch` minimises: stage cross-entropy + fraction MSE over the real windows."""

    def loss_of(model: ArmModel, batch: dict[str, torch.Tensor], tc: TrainConfig) -> tuple[torch.Tensor, dict]:
        feats, state, task = window_inputs(model, batch, tc)
        logits, frac = heads(model, feats, state, task)
        real = batch["weight"].reshape(-1).to(feats.device) > 0
        y_stage = unfold(batch["stage"], model.cfg.window).to(feats.device)[real]
        y_frac = unfold(batch["frac"], model.cfg.window).to(feats.device)[real]
        loss = F.cross_entropy(logits[real].reshape(-1, logits.shape[-1]), y_stage.reshape(-1)) \
            + F.mse_loss(frac[real], y_frac)
        return loss, {}

    return loss_of


def train_stage(train_eps: list[Episode], cfg: ModelConfig, tc: TrainConfig, out: str | Path, log=print,
                cache_dir: str | Path | None = None) -> Path:
    """Train the stage baseline (needs ground-truth progress) and write its checkpoint."""
    missing = [str(e.labels.path) for e in train_eps if e.labels.progress is None]
    if missing:
        raise ArmError(f"{missing[0]}: the stage baseline needs progress in the labels (ground truth), "
                       f"{len(missing)} labels files have none")
    model = prepare(train_eps, [], cfg, tc, cache_dir)
    heads = StageHeads(model.cfg).to(tc.device).train()
    per_tick = [dict(zip(("stage", "frac"), stage_targets(e.labels.progress))) for e in train_eps]
    gen = torch.Generator().manual_seed(tc.seed)
    per_epoch = steps_per_epoch(train_eps, cfg.window, tc)
    epochs = tc.epochs_within(per_epoch)  # ARM's step budget, so the two train alike
    params = [p for p in model.parameters() if p.requires_grad] + list(heads.parameters())
    opt, sched = optimizer(params, tc, per_epoch * epochs)
    for epoch in range(epochs):
        losses, seconds, _ = run_epoch(model, train_eps, tc, opt, sched, gen, f"stage epoch {epoch + 1}",
                                    stage_loss(heads), per_tick)
        log(f"stage epoch {epoch + 1}  loss {np.mean(losses):.4f}  seconds {seconds:.1f}")
    with atomic_path(out, directory=True) as tmp:
        save_checkpoint(model, tmp, {"kind": KIND, "train_episodes": [str(e.bag) for e in train_eps]})
        save_file({k: v.detach().contiguous().cpu() for k, v in heads.state_dict().items()}, tmp / STAGE_WEIGHTS)
    return Path(out)


class StageEngine(Engine):
    """Engine over a stage-baseline model: ARM's engine (same encode path) plus the stage heads."""

    def __init__(self, model: ArmModel, encoder: StepEncoder, heads: StageHeads, *, weights_id: str = "",
                 model_path: str = "") -> None:
        super().__init__(model, encoder, weights_id=weights_id, model_path=model_path)
        self.heads = heads.eval().to(self.device)


def load_stage_engine(path: str | Path, device: str = "cpu", threads: int | None = None) -> StageEngine:
    """The StageEngine of the stage-baseline checkpoint at `path`."""
    _, meta = load_config(path)
    check_kind(Path(path), meta, KIND)  # an ARM checkpoint here would run untrained stage heads
    if not (Path(path) / STAGE_WEIGHTS).is_file():
        raise ArmError(f"{path}: a stage-baseline checkpoint without its {STAGE_WEIGHTS}")
    arm = load_engine(path, device=device, threads=threads, kind=KIND)
    heads = StageHeads(arm.cfg)
    heads.load_state_dict(load_file(Path(path) / STAGE_WEIGHTS))
    return StageEngine(arm.model, arm.encoder, heads, weights_id=arm.weights_id, model_path=arm.model_path)


@torch.no_grad()
def predict_stage(engine: StageEngine, episodes: list[Episode]) -> tuple[list[EpisodeAnnotation], float]:
    """Per-tick progress (stage + fraction) / stages from each tick's causal window; tri-state from
    its differences by the labelling rule, success when it reaches the last stage's end. Returned as
    ARM's annotations are, so `arm eval` scores both alike."""
    t0 = time.perf_counter()
    w, k = engine.cfg.window, len(STAGE_BANDS)
    preds = []
    for e in episodes:
        feats = torch.from_numpy(engine.encode(e.steps.images)).to(engine.device)
        state = torch.from_numpy(e.steps.state).to(engine.device)
        task = torch.tensor([engine.task_of(e.task).index], device=engine.device)
        progress = np.zeros(len(e.steps), np.float32)
        for t in range(len(e.steps)):
            s = max(0, t - w + 1)
            logits, frac = engine.heads(engine.model, feats[None, s:t + 1], state[None, s:t + 1], task)
            progress[t] = (int(logits[0, -1].argmax()) + float(frac[0, -1])) / k
        cls = labels_from_progress(progress) + 1
        comp = (progress >= 1 - 0.5 / k).astype(np.float32)
        probs = np.concatenate([np.full((1, 3), np.nan, np.float32), np.eye(3, dtype=np.float32)[cls]])
        window_start = np.maximum(np.arange(len(e.steps)) - w + 1, 0)
        # completion is 0 or 1 here, so any threshold in (0, 1] calls the same episodes successful
        preds.append(EpisodeAnnotation.of_steps(e.steps.name, e.steps, probs, comp, progress, window_start, 0.5,
                                                e.task))
    return preds, sum(len(e.steps) for e in episodes) / (time.perf_counter() - t0)
