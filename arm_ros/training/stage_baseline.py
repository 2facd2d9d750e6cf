"""A SARM-style stage baseline, evaluated beside ARM.

Same encoder and aggregator; heads predict the task stage and the fraction of it done, trained on
targets built SARM's way from stage boundaries: stage k starts when ground-truth progress first
enters band k, and within a stage the target grows linearly in time. The targets are monotonic
by construction, so the baseline cannot represent a drop or a stall, which is what ARM's
tri-state formulation addresses.
"""
from __future__ import annotations

import math
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F
from tqdm import tqdm

from arm_ros.model.checkpoint import load_config, model_id, save_checkpoint
from arm_ros.model.config import ModelConfig
from arm_ros.model.network import ArmModel, mlp
from arm_ros.pipeline.engine import Engine
from arm_ros.pipeline.evaluate import EpisodePrediction
from arm_ros.sim.truth import LABEL_THRESHOLD
from arm_ros.training.dataset import Episode, dataset_statistics
from arm_ros.training.train import TrainConfig, augment, windows_of

STAGE_BANDS = (0.0, 0.3, 0.55, 0.8)  # reach, grasp and lift, carry, handover (lower bounds of progress)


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


class StageModel(ArmModel):
    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__(cfg)
        self.stage_head = mlp(cfg.d_model, len(STAGE_BANDS), cfg.d_model)
        self.frac_head = mlp(cfg.d_model, 1, cfg.d_model)

    def forward_stage(self, feats: torch.Tensor, state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        task = self.encoder.encode_task(torch.zeros(len(feats), dtype=torch.long))
        h = self.aggregator.hidden(feats, (state - self.state_mean) / self.state_std, task)
        return self.stage_head(h), torch.sigmoid(self.frac_head(h)).squeeze(-1)


def train_stage(train_eps: list[Episode], cfg: ModelConfig, tc: TrainConfig, out: str | Path, log=print) -> StageModel:
    torch.manual_seed(tc.seed)
    gen = torch.Generator().manual_seed(tc.seed)
    model = StageModel(replace(cfg, **dataset_statistics(train_eps))).train()
    targets = [stage_targets(e.labels.progress) for e in train_eps]
    items = windows_of(train_eps, cfg.window)
    opt = torch.optim.AdamW(model.parameters(), lr=tc.lr, weight_decay=tc.weight_decay)
    steps = math.ceil(len(items) / tc.batch_size) * tc.epochs
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, tc.lr, total_steps=steps, pct_start=0.1)
    w = cfg.window
    for epoch in range(tc.epochs):
        t0, losses = time.perf_counter(), []
        order = torch.randperm(len(items), generator=gen).tolist()
        for b in tqdm(range(math.ceil(len(items) / tc.batch_size)), desc=f"stage epoch {epoch + 1}", leave=False):
            chosen = [items[i] for i in order[b * tc.batch_size:(b + 1) * tc.batch_size]]
            images = torch.from_numpy(np.stack([train_eps[i].steps.images[s:s + w] for i, s in chosen]))
            state = torch.from_numpy(np.stack([train_eps[i].steps.state[s:s + w] for i, s in chosen]))
            y_stage = torch.from_numpy(np.stack([targets[i][0][s:s + w] for i, s in chosen]))
            y_frac = torch.from_numpy(np.stack([targets[i][1][s:s + w] for i, s in chosen]))
            if tc.augment:
                images = augment(images, gen)
            feats = model.encode_steps(images.flatten(0, 1)).reshape(len(chosen), w, -1)
            logits, frac = model.forward_stage(feats, state)
            loss = F.cross_entropy(logits.reshape(-1, logits.shape[-1]), y_stage.reshape(-1)) + F.mse_loss(frac, y_frac)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            nn.utils.clip_grad_norm_(model.parameters(), 1.0)
            opt.step()
            sched.step()
            losses.append(loss.item())
        log(f"stage epoch {epoch + 1}  loss {np.mean(losses):.4f}  seconds {time.perf_counter() - t0:.1f}")
    save_checkpoint(model, out, {"kind": "stage_baseline", "train_episodes": [str(e.bag) for e in train_eps]})
    return model


class StageEngine(Engine):
    """Engine over a StageModel checkpoint (same encode path as ARM's)."""

    def __init__(self, path: str | Path, device: str = "cpu", threads: int | None = None) -> None:
        from safetensors.torch import load_file

        if threads:
            torch.set_num_threads(threads)
        cfg, _ = load_config(path)
        self.device = torch.device(device)
        self.model = StageModel(cfg)
        self.model.load_state_dict(load_file(Path(path) / "model.safetensors"), strict=False)
        self.model.eval().to(self.device)
        self.cfg, self.model_id, self.bf16, self.task_index = cfg, model_id(path), False, 0
        self.compiled, self._encode = False, self.model.encode_steps


@torch.no_grad()
def predict_stage(engine: StageEngine, episodes: list[Episode]) -> tuple[list[EpisodePrediction], float]:
    """Per-tick progress (stage + fraction) / stages from each tick's causal window; tri-state from
    its differences, success when it reaches the last stage's end."""
    t0 = time.perf_counter()
    w, k = engine.cfg.window, len(STAGE_BANDS)
    preds = []
    for e in episodes:
        feats = engine.encode(e.steps.images)
        progress = np.zeros(len(e.steps), np.float32)
        for t in range(len(e.steps)):
            s = max(0, t - w + 1)
            logits, frac = engine.model.forward_stage(torch.from_numpy(feats[None, s:t + 1]),
                                                      torch.from_numpy(e.steps.state[None, s:t + 1]))
            progress[t] = (int(logits[0, -1].argmax()) + float(frac[0, -1])) / k
        delta = np.diff(progress)
        cls = np.where(delta > LABEL_THRESHOLD, 2, np.where(delta < -LABEL_THRESHOLD, 0, 1))
        comp = (progress >= 1 - 0.5 / k).astype(np.float32)
        preds.append(EpisodePrediction(np.eye(3, dtype=np.float32)[cls], comp, progress))
    return preds, sum(len(e.steps) for e in episodes) / (time.perf_counter() - t0)
