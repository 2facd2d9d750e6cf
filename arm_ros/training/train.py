"""`arm train`: fit ARM on labelled bags (paper Sec. 3.2, Table of ARM hyperparameters).

Every window of `window` consecutive valid ticks trains once per epoch and yields window-1
interval targets and window completion targets (MIMO). Windows are grouped in chunks of `chunk`
consecutive ticks (overlapping by window-1, with a random offset per epoch): a chunk's steps are
encoded once and all its windows are cut from the encoded steps, so a trainable encoder runs 1.5
times per window (chunk 12, window 5) instead of 5 times. With a frozen encoder (clip) each step is
encoded once for the whole run, through the engine's on-disk feature cache
(`pipeline.cache.encode_cached`), and epochs cost only the aggregator.

Augmentation: for a trainable encoder, random shifts (up to 4 px) and brightness/contrast jitter
per chunk; for frozen features, Gaussian noise on the features (`feature_noise`, in units of the
unit-norm per-camera CLIP embedding) and camera dropout (each camera's feature of a step is zeroed
with probability `camera_dropout`), since the images no longer pass through the network.

AdamW with linear warm-up and cosine decay. `training.config.RECIPES` holds the defaults: `cold-start` (tens of
episodes, what `arm train` uses unless told otherwise) and `paper` (the paper's large-data table).
"""
from __future__ import annotations

import math
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from arm_ros.core.errors import ArmError
from arm_ros.model.checkpoint import save_checkpoint
from arm_ros.model.config import ModelConfig
from arm_ros.model.losses import IGNORE, arm_loss
from arm_ros.model.network import ArmModel
from arm_ros.pipeline.cache import clean_cache, encode_cached
from arm_ros.pipeline.engine import load_engine
from arm_ros.training import resume as resume_state
from arm_ros.training.config import TrainConfig
from arm_ros.training.dataset import Episode, dataset_statistics, index_tasks, label_progress_before
from arm_ros.training.success import calibrate_success


@dataclass(frozen=True)
class Chunk:
    episode: int
    start: int
    length: int  # real ticks; the chunk is padded to TrainConfig.chunk by repeating its last tick


@dataclass
class TrainResult:
    model: ArmModel
    history: list[dict] = field(default_factory=list)
    saved: bool = False  # whether a checkpoint was written
    optimizer_steps: int = 0
    seconds: float = 0.0  # wall time of the optimizer steps (feature extraction and validation excluded)
    cpu_seconds: float = 0.0  # CPU time of this process over the same steps (all threads): less
    # sensitive than wall time to other processes sharing the machine


def _valid_runs(valid: np.ndarray) -> list[tuple[int, int]]:
    edges = np.diff(np.r_[0, np.asarray(valid, np.int8), 0])
    return list(zip(np.flatnonzero(edges == 1).tolist(), np.flatnonzero(edges == -1).tolist()))


def chunks_of(episodes: list[Episode], window: int, chunk: int, offset: int = 0) -> list[Chunk]:
    """Chunks that hold every window of every valid run exactly once; `offset` (0 <= offset <
    chunk - window + 1) shifts the chunk boundaries, a leading chunk covering the windows before it."""
    stride = chunk - window + 1
    out = []
    for i, e in enumerate(episodes):
        for a, b in _valid_runs(e.steps.valid):
            if b - a < window:
                continue
            first = a + offset % stride if b - a > chunk else a
            if first > a:
                out.append(Chunk(i, a, first - a + window - 1))
            out += [Chunk(i, s, min(chunk, b - s)) for s in range(first, b - window + 1, stride)]
    return out


def chunk_tensors(episodes: list[Episode], chunks: list[Chunk], chunk: int, window: int,
                  per_tick: list[dict[str, np.ndarray]] | None = None) -> dict[str, torch.Tensor]:
    """Stacked chunk inputs and targets: `steps` (images or frozen features), `state`, `task` (the
    episode's task index, one per chunk), `interval`, `completion`, `weight` (per window: the
    episode's weight, 0 for windows in the padding), `progress` (the progress input per tick, for a
    progress-input model) and any extra per-tick targets of `per_tick`."""
    cols: dict[str, list[np.ndarray]] = {}
    for c in chunks:
        e = episodes[c.episode]
        idx = c.start + np.minimum(np.arange(chunk), c.length - 1)
        y_int = e.interval_target[c.start + np.minimum(np.arange(chunk - 1), c.length - 2)]
        y_int[np.arange(chunk - 1) >= c.length - 1] = IGNORE
        row = {"steps": e.features[idx] if e.features is not None else e.steps.images[idx],
               "state": e.steps.state[idx], "task": np.int64(e.task_index), "interval": y_int,
               "completion": e.labels.completion[idx],
               "weight": np.where(np.arange(chunk - window + 1) + window <= c.length, e.weight, 0.0)
               .astype(np.float32)}
        if e.progress_in is not None:
            row["progress"] = e.progress_in[idx].astype(np.float32)
        for key, values in (per_tick[c.episode] if per_tick else {}).items():
            row[key] = values[idx]
        for key, value in row.items():
            cols.setdefault(key, []).append(value)
    return {k: torch.from_numpy(np.stack(v)) for k, v in cols.items()}


def unfold(x: torch.Tensor, window: int) -> torch.Tensor:
    """(C, L, ...) -> (C * (L - window + 1), window, ...): every window of every chunk."""
    w = x.unfold(1, window, 1)  # (C, L-window+1, ..., window)
    return w.movedim(-1, 2).reshape(-1, window, *x.shape[2:])


def augment(images: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    """Random shifts (up to 4 px) and brightness/contrast jitter per chunk: robustness to camera
    placement and lighting, which real rigs vary."""
    b = images.shape[0]
    x = images.float()
    shift = torch.randint(-4, 5, (2,), generator=gen).tolist()
    x = torch.roll(x, shifts=shift, dims=(-3, -2))
    gain = 1 + 0.15 * (torch.rand(b, *[1] * (x.dim() - 1), generator=gen) - 0.5)
    bias = 12 * (torch.rand(b, *[1] * (x.dim() - 1), generator=gen) - 0.5)
    return (x * gain + bias).clamp(0, 255).to(torch.uint8)


def augment_features(feats: torch.Tensor, n_cameras: int, tc: TrainConfig, gen: torch.Generator) -> torch.Tensor:
    """Frozen-feature augmentation: Gaussian noise, and each camera's feature of a step zeroed with
    probability `camera_dropout` (the model must not lean on one camera)."""
    noisy = feats + tc.feature_noise * torch.randn(feats.shape, generator=gen)
    keep = (torch.rand(*feats.shape[:-1], n_cameras, generator=gen) >= tc.camera_dropout).float()
    return noisy * keep.repeat_interleave(feats.shape[-1] // n_cameras, dim=-1)


def augment_progress(progress: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    """The progress input of each (C, L) chunk scaled by a gain in [0.8, 1.25] and jittered (std 0.03): at
    inference it is accumulated from the model's own intervals, which run ahead or behind the labels."""
    gain = torch.exp((torch.rand(progress.shape[0], 1, generator=gen) - 0.5) * 2 * math.log(1.25))
    return (progress * gain + 0.03 * torch.randn(progress.shape, generator=gen)).clamp(0, 1)


def augmented(model: ArmModel, batch: dict[str, torch.Tensor], tc: TrainConfig, gen: torch.Generator) -> dict:
    """The batch with the augmentation that fits its inputs (images or frozen features, the progress input)."""
    if not tc.augment:
        return batch
    steps = batch["steps"]
    if "progress" in batch:
        batch = {**batch, "progress": augment_progress(batch["progress"], gen)}
    if steps.dtype == torch.uint8:
        return {**batch, "steps": augment(steps, gen)}
    return {**batch, "steps": augment_features(steps, len(model.cfg.cameras), tc, gen)}


def window_inputs(model: ArmModel, batch: dict[str, torch.Tensor], tc: TrainConfig
                  ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Step features, states and task indices of every window in the batch, (W, window, D),
    (W, window, 14) and (W,); uint8 steps (images) are encoded here, once per chunk step. (The progress
    input of each window is `window_progress`.)"""
    device = next(model.aggregator.parameters()).device
    steps = batch["steps"].to(device)
    c, length = steps.shape[:2]
    if steps.dtype == torch.uint8:
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=tc.bf16):
            steps = model.encode_steps(steps.flatten(0, 1)).reshape(c, length, -1)
    task = batch["task"].to(device).repeat_interleave(length - model.cfg.window + 1)  # unfold's order: by chunk
    return unfold(steps.float(), model.cfg.window), unfold(batch["state"].to(device), model.cfg.window), task


def window_progress(model: ArmModel, batch: dict[str, torch.Tensor]) -> torch.Tensor | None:
    """(W,) the progress input of every window in the batch, its value at the window's first tick (None
    for a model without one)."""
    if not model.cfg.progress_input:
        return None
    return unfold(batch["progress"], model.cfg.window)[:, 0].to(next(model.aggregator.parameters()).device)


def forward_chunks(model: ArmModel, batch: dict[str, torch.Tensor], tc: TrainConfig
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """Interval and completion logits of every window in the batch, each conditioned on its episode's task
    (and, for a progress-input model, on the progress before it)."""
    feats, state, task = window_inputs(model, batch, tc)
    with torch.autocast(feats.device.type, dtype=torch.bfloat16, enabled=tc.bf16):
        interval, completion = model(feats, state, task, window_progress(model, batch))
    return interval.float(), completion.float()


def batch_loss(model: ArmModel, batch: dict[str, torch.Tensor], tc: TrainConfig) -> tuple[torch.Tensor, dict]:
    """L_ARM over every window of the batch, each weighted by its episode's weight (and each interval
    target by its class's weight, with `tc.class_weights`)."""
    interval, completion = forward_chunks(model, batch, tc)
    w, device = model.cfg.window, interval.device
    y_int = unfold(batch["interval"], w - 1).to(device)
    y_comp = unfold(batch["completion"], w).to(device)
    weight = batch["weight"].reshape(-1, 1).to(device)
    interval_weight = weight.expand_as(y_int)
    if tc.class_weights is not None:
        interval_weight = interval_weight * torch.tensor(tc.class_weights, device=device)[y_int.clamp(min=0)]
    loss, parts = arm_loss(interval, y_int, completion, y_comp, weight.expand_as(y_comp), tc.lambda_int,
                           tc.lambda_succ, tc.focal_gamma, tc.focal_alpha, interval_weight=interval_weight)
    return loss, {**parts, "interval": interval, "y_int": y_int, "completion": completion, "y_comp": y_comp,
                  "weight": weight}


def evaluate_windows(model: ArmModel, episodes: list[Episode], tc: TrainConfig) -> dict[str, float]:
    """Held-out loss and window-level accuracies (episode-level metrics live in training.evaluate)."""
    model.eval()
    chunks = chunks_of(episodes, model.cfg.window, tc.chunk)
    losses, correct, total, comp_correct, comp_total = [], 0, 0, 0, 0
    per_batch = chunks_per_batch(tc, model.cfg.window)
    with torch.no_grad():
        for k in range(0, len(chunks), per_batch):
            loss, out = batch_loss(model, chunk_tensors(episodes, chunks[k:k + per_batch], tc.chunk,
                                                        model.cfg.window), tc)
            losses.append(float(loss.detach()))
            real = out["weight"][:, 0] > 0
            mask = (out["y_int"] != IGNORE) & real[:, None]
            correct += int((out["interval"].argmax(-1) == out["y_int"])[mask].sum())
            total += int(mask.sum())
            comp_correct += int(((out["completion"] > 0) == (out["y_comp"] > 0.5))[real].sum())
            comp_total += int(real.sum()) * out["completion"].shape[1]
    model.train()
    return {"loss": float(np.mean(losses)) if losses else math.nan, "acc": correct / max(total, 1),
            "comp_acc": comp_correct / max(comp_total, 1)}


def chunks_per_batch(tc: TrainConfig, window: int) -> int:
    return max(1, round(tc.batch_size / (tc.chunk - window + 1)))


def steps_per_epoch(episodes: list[Episode], window: int, tc: TrainConfig) -> int:
    """The most optimizer steps an epoch can take: its random chunk offset adds a leading chunk to each
    long run, so the count varies with the offset. The schedule spans the most, so that the learning
    rate never reaches 0 before the last step, and a step budget holds whatever the offsets."""
    per_batch = chunks_per_batch(tc, window)
    return max(math.ceil(len(chunks_of(episodes, window, tc.chunk, offset)) / per_batch)
               for offset in range(tc.chunk - window + 1))


def optimizer(params: list[torch.nn.Parameter], tc: TrainConfig, total_steps: int):
    """AdamW with linear warm-up (at most 10 % of training) and cosine decay to 0."""
    opt = torch.optim.AdamW(params, lr=tc.lr, weight_decay=tc.weight_decay)
    warmup = min(tc.warmup_steps, max(1, total_steps // 10))

    def lr_at(step: int) -> float:
        if step < warmup:
            return (step + 1) / warmup
        return 0.5 * (1 + math.cos(math.pi * min(1.0, (step - warmup) / max(1, total_steps - warmup))))

    return opt, torch.optim.lr_scheduler.LambdaLR(opt, lr_at)


def frozen_features(model: ArmModel, episodes: list[Episode], tc: TrainConfig,
                    cache_dir: str | Path | None) -> ArmModel:
    """Encode every step of `episodes` once with the frozen encoder, through the engine's feature
    cache; returns the engine's model, which the training then fits (its encoder is shared)."""
    with tempfile.TemporaryDirectory(prefix="arm_train_") as tmp:
        save_checkpoint(model, Path(tmp) / "init")
        engine = load_engine(Path(tmp) / "init", device=tc.device, precision="bf16" if tc.bf16 else "fp32")
    for e in tqdm(episodes, desc="encoding steps", unit="bag", leave=False):
        e.features = encode_cached(engine.encoder, e.steps.images, e.steps.key, cache_dir)
    return engine.model.float()


def run_epoch(model: ArmModel, episodes: list[Episode], tc: TrainConfig, opt, sched, gen: torch.Generator,
              desc: str, loss_of: Callable = batch_loss, per_tick: list[dict[str, np.ndarray]] | None = None
              ) -> tuple[list[float], float, float]:
    """One pass over every window in shuffled chunks, minimising `loss_of(model, batch, tc)`;
    returns the batch losses, the wall seconds and the process CPU seconds spent."""
    w = model.cfg.window
    chunks = chunks_of(episodes, w, tc.chunk, int(torch.randint(0, tc.chunk - w + 1, (1,), generator=gen)))
    order = torch.randperm(len(chunks), generator=gen).tolist()
    per_batch = chunks_per_batch(tc, w)
    params = [p for group in opt.param_groups for p in group["params"]]
    losses, t0, cpu0 = [], time.perf_counter(), time.process_time()
    bar = tqdm(range(0, len(order), per_batch), desc=desc, unit="batch", leave=False)
    for k in bar:
        batch = chunk_tensors(episodes, [chunks[i] for i in order[k:k + per_batch]], tc.chunk, w, per_tick)
        loss, _ = loss_of(model, augmented(model, batch, tc, gen), tc)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        sched.step()
        losses.append(float(loss.detach()))
        bar.set_postfix(loss=f"{np.mean(losses[-20:]):.3f}")
    return losses, time.perf_counter() - t0, time.process_time() - cpu0


def prepare(train_eps: list[Episode], val_eps: list[Episode], cfg: ModelConfig, tc: TrainConfig,
            cache_dir: str | Path | None) -> ArmModel:
    """The model to train, with the training set's tasks and statistics (each episode's task index set);
    frozen features computed once."""
    if tc.chunk < cfg.window:
        raise ArmError(f"chunk ({tc.chunk}) must be at least the window ({cfg.window})")
    if not chunks_of(train_eps, cfg.window, tc.chunk):
        raise ArmError(f"no run of {cfg.window} valid ticks in the training bags")
    if val_eps and not chunks_of(val_eps, cfg.window, tc.chunk):
        raise ArmError(f"no run of {cfg.window} valid ticks in the held-out bags: nothing to select a "
                         "checkpoint on (give other --val bags, or none)")
    torch.manual_seed(tc.seed)
    model = ArmModel(replace(cfg, **dataset_statistics(train_eps, tc.regress_fraction, tc.step_size)))
    index_tasks(train_eps + val_eps, model.cfg.tasks)
    for e in train_eps + val_eps:
        e.progress_in = label_progress_before(e, model.cfg) if cfg.progress_input else None
    if not model.encoder.trainable:
        model = frozen_features(model, train_eps + val_eps, tc, cache_dir)
    return model.to(tc.device).train()


def train(train_eps: list[Episode], val_eps: list[Episode], cfg: ModelConfig, tc: TrainConfig, out: str | Path,
          log=print, cache_dir: str | Path | None = None, resume: bool = False) -> TrainResult:
    """Train and save the checkpoint with the best held-out loss (the last one without held-out data).

    The state after each epoch goes to `training.resume.resume_dir(out)`, removed at the end; with
    `resume` a run continues from it (the checkpoint is then the one an uninterrupted run writes),
    without it an existing state is refused."""
    resume_state.check_start(out, resume)
    clean_cache(cache_dir)
    model = prepare(train_eps, val_eps, cfg, tc, cache_dir)
    gen = torch.Generator().manual_seed(tc.seed)
    per_epoch = steps_per_epoch(train_eps, cfg.window, tc)
    epochs = tc.epochs_within(per_epoch)
    if epochs < tc.epochs:
        log(f"{tc.epochs} epochs of up to {per_epoch} steps would pass the budget of {tc.max_steps} optimizer steps: "
            f"training {epochs} (--max-steps)")
    opt, sched = optimizer([p for p in model.parameters() if p.requires_grad], tc, per_epoch * epochs)
    result, best, first = TrainResult(model), math.inf, 0
    meta = {"train_episodes": [str(e.bag) for e in train_eps], "val_episodes": [str(e.bag) for e in val_eps],
            "train": dict(tc.__dict__)}
    run = resume_state.fingerprint(train_eps, val_eps, cfg, tc)
    state = resume_state.load_state(out, run) if resume else None
    if state is not None:
        first, best = _restore(state, model, opt, sched, gen, result)
        log(f"resuming after epoch {first}/{epochs} from {resume_state.resume_dir(out)}")
        if state["threads"] != torch.get_num_threads():  # matmul reductions split by thread: last bits differ
            log(f"note: the run started with {state['threads']} threads and resumes with {torch.get_num_threads()}: "
                f"pass --threads {state['threads']} for the weights an uninterrupted run gives")
    for epoch in range(first, epochs):
        losses, seconds, cpu = run_epoch(model, train_eps, tc, opt, sched, gen, f"epoch {epoch + 1}/{epochs}")
        result.optimizer_steps += len(losses)
        result.seconds += seconds
        result.cpu_seconds += cpu
        row = {"epoch": epoch + 1, "train_loss": float(np.mean(losses)), "seconds": seconds,
               "ms_per_step": 1000 * seconds / max(1, len(losses)), "cpu_ms_per_step": 1000 * cpu / max(1, len(losses))}
        if val_eps:
            row.update({f"val_{k}": v for k, v in evaluate_windows(model, val_eps, tc).items()})
        result.history.append(row)
        log("  ".join(f"{k} {v:.4f}" if isinstance(v, float) else f"{k} {v}" for k, v in row.items()))
        score = row.get("val_loss", -epoch)
        if score <= best:
            best = score
            save_checkpoint(model, out, {**meta, "history": result.history})
            result.saved = True
        resume_state.save_state(out, _state(run, epoch + 1, best, model, opt, sched, gen, result))
    if result.saved:  # before finish: a run killed here resumes to this step
        for line in calibrate_success(Path(out), train_eps, tc.device, cache_dir):
            log(line)
    resume_state.finish(out)
    return result


def _state(run: str, epochs_done: int, best: float, model: ArmModel, opt, sched, gen: torch.Generator,
           result: TrainResult) -> dict:
    """Everything the next epoch depends on, and what the result reports (training.resume)."""
    return {"fingerprint": run, "epoch": epochs_done, "best": best, "model": model.trainable_state_dict(),
            "optimizer": opt.state_dict(), "scheduler": sched.state_dict(), "rng": resume_state.rng_state(gen),
            "threads": torch.get_num_threads(),
            "result": {"history": result.history, "saved": result.saved, "optimizer_steps": result.optimizer_steps,
                       "seconds": result.seconds, "cpu_seconds": result.cpu_seconds}}


def _restore(state: dict, model: ArmModel, opt, sched, gen: torch.Generator, result: TrainResult) -> tuple[int, float]:
    """Load a saved state into the freshly prepared run; returns (epochs done, best score so far)."""
    model.load_state_dict(state["model"], strict=False)
    opt.load_state_dict(state["optimizer"])
    sched.load_state_dict(state["scheduler"])
    resume_state.set_rng_state(state["rng"], gen)
    for key, value in state["result"].items():
        setattr(result, key, value)
    return state["epoch"], state["best"]
