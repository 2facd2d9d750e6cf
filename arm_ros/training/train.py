"""`arm train`: fit ARM on labelled bags (paper Sec. 3.2, Table of ARM hyperparameters).

Windows of `window` consecutive valid ticks are drawn at random; each yields window-1 interval
targets and window completion targets (MIMO). AdamW with linear warm-up and cosine decay.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from arm_ros.model.checkpoint import save_checkpoint
from arm_ros.model.config import ModelConfig
from arm_ros.model.losses import IGNORE, arm_loss
from arm_ros.model.network import ArmModel
from arm_ros.training.dataset import Episode, dataset_statistics


@dataclass
class TrainConfig:
    epochs: int = 2
    batch_size: int = 64
    lr: float = 5e-5
    weight_decay: float = 1e-3
    warmup_steps: int = 1000
    lambda_int: float = 1.0
    lambda_succ: float = 1.0
    focal_gamma: float = 2.0
    focal_alpha: float = 2.0
    bf16: bool = False
    augment: bool = True
    seed: int = 0


def windows_of(episodes: list[Episode], window: int) -> list[tuple[int, int]]:
    """(episode, start) of every run of `window` valid ticks."""
    out = []
    for i, e in enumerate(episodes):
        valid = e.steps.valid
        for s in range(0, len(valid) - window + 1):
            if valid[s:s + window].all():
                out.append((i, s))
    return out


def batch_tensors(episodes: list[Episode], items: list[tuple[int, int]], window: int) -> dict[str, torch.Tensor]:
    imgs, states, y_int, y_comp = [], [], [], []
    for i, s in items:
        e = episodes[i]
        imgs.append(e.steps.images[s:s + window])
        states.append(e.steps.state[s:s + window])
        y_int.append(e.interval_target[s:s + window - 1])
        y_comp.append(e.labels.completion[s:s + window])
    return {"images": torch.from_numpy(np.stack(imgs)), "state": torch.from_numpy(np.stack(states)),
            "interval": torch.from_numpy(np.stack(y_int)), "completion": torch.from_numpy(np.stack(y_comp))}


def augment(images: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    """Random shifts (up to 4 px) and brightness/contrast jitter per frame: robustness to camera
    placement and lighting, which real rigs vary."""
    b = images.shape[0]
    x = images.float()
    shift = torch.randint(-4, 5, (2,), generator=gen).tolist()
    x = torch.roll(x, shifts=shift, dims=(-3, -2))
    gain = 1 + 0.15 * (torch.rand(b, *[1] * (x.dim() - 1), generator=gen) - 0.5)
    bias = 12 * (torch.rand(b, *[1] * (x.dim() - 1), generator=gen) - 0.5)
    return (x * gain + bias).clamp(0, 255).to(torch.uint8)


def forward_windows(model: ArmModel, batch: dict[str, torch.Tensor], bf16: bool) -> tuple[torch.Tensor, torch.Tensor]:
    images = batch["images"]
    b, t = images.shape[:2]
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        feats = model.encode_steps(images.flatten(0, 1)).reshape(b, t, -1)
        interval, completion = model(feats.float(), batch["state"], torch.zeros(b, dtype=torch.long))
    return interval.float(), completion.float()


def evaluate_windows(model: ArmModel, episodes: list[Episode], tc: TrainConfig) -> dict[str, float]:
    """Held-out loss and window-level accuracies (episode-level metrics live in arm_ros.evaluate)."""
    model.eval()
    items = windows_of(episodes, model.cfg.window)[:: max(1, model.cfg.window - 1)]
    losses, correct, total, comp_correct, comp_total = [], 0, 0, 0, 0
    with torch.no_grad():
        for k in range(0, len(items), tc.batch_size):
            batch = batch_tensors(episodes, items[k:k + tc.batch_size], model.cfg.window)
            interval, completion = forward_windows(model, batch, tc.bf16)
            loss, _ = arm_loss(interval, batch["interval"], completion, batch["completion"],
                               torch.ones_like(completion), tc.lambda_int, tc.lambda_succ, tc.focal_gamma, tc.focal_alpha)
            losses.append(float(loss))
            mask = batch["interval"] != IGNORE
            correct += int((interval.argmax(-1) == batch["interval"])[mask].sum())
            total += int(mask.sum())
            comp_correct += int(((completion > 0) == (batch["completion"] > 0.5)).sum())
            comp_total += completion.numel()
    model.train()
    return {"loss": float(np.mean(losses)) if losses else math.nan, "acc": correct / max(total, 1),
            "comp_acc": comp_correct / max(comp_total, 1)}


def train(train_eps: list[Episode], val_eps: list[Episode], cfg: ModelConfig, tc: TrainConfig, out: str | Path,
          log=print) -> tuple[ArmModel, list[dict]]:
    """Train and save the checkpoint with the best held-out loss (the last one without held-out data)."""
    torch.manual_seed(tc.seed)
    gen = torch.Generator().manual_seed(tc.seed)
    cfg = replace(cfg, **dataset_statistics(train_eps))
    model = ArmModel(cfg).train()
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=tc.lr, weight_decay=tc.weight_decay)
    items = windows_of(train_eps, cfg.window)
    if not items:
        raise ValueError(f"no run of {cfg.window} valid ticks in the training bags")
    steps_per_epoch = math.ceil(len(items) / tc.batch_size)
    total = steps_per_epoch * tc.epochs
    warmup = min(tc.warmup_steps, max(1, total // 10))

    def lr_at(step: int) -> float:
        if step < warmup:
            return (step + 1) / warmup
        return 0.5 * (1 + math.cos(math.pi * (step - warmup) / max(1, total - warmup)))

    sched = torch.optim.lr_scheduler.LambdaLR(opt, lr_at)
    history, best, step = [], math.inf, 0
    meta = {"train_episodes": [str(e.bag) for e in train_eps], "val_episodes": [str(e.bag) for e in val_eps],
            "train": tc.__dict__}
    for epoch in range(tc.epochs):
        t0 = time.perf_counter()
        order = torch.randperm(len(items), generator=gen).tolist()
        bar = tqdm(range(steps_per_epoch), desc=f"epoch {epoch + 1}/{tc.epochs}", unit="batch", leave=False)
        running = []
        for b in bar:
            batch = batch_tensors(train_eps, [items[i] for i in order[b * tc.batch_size:(b + 1) * tc.batch_size]],
                                  cfg.window)
            if tc.augment:
                batch["images"] = augment(batch["images"], gen)
            interval, completion = forward_windows(model, batch, tc.bf16)
            loss, parts = arm_loss(interval, batch["interval"], completion, batch["completion"],
                                   torch.ones_like(completion), tc.lambda_int, tc.lambda_succ,
                                   tc.focal_gamma, tc.focal_alpha)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, 1.0)
            opt.step()
            sched.step()
            step += 1
            running.append(float(loss))
            bar.set_postfix(loss=f"{np.mean(running[-20:]):.3f}")
        row = {"epoch": epoch + 1, "train_loss": float(np.mean(running)), "seconds": time.perf_counter() - t0}
        if val_eps:
            row.update({f"val_{k}": v for k, v in evaluate_windows(model, val_eps, tc).items()})
        history.append(row)
        log("  ".join(f"{k} {v:.4f}" if isinstance(v, float) else f"{k} {v}" for k, v in row.items()))
        score = row.get("val_loss", -epoch)
        if score <= best:
            best = score
            save_checkpoint(model, out, {**meta, "history": history})
    return model, history
