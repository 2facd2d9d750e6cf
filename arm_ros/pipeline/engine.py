"""The one inference engine, shared by the live node and the offline annotator.

Step features are computed once per tick (`encode`); the aggregator then runs either
- MIMO (offline, paper Sec. 3.3): windows of `window` ticks overlapping by one tick, so every
  interval is predicted exactly once, batched across episodes in one forward pass (one pass per
  window position for a model with `progress_input`, whose windows see the progress the earlier
  ones reached); a short tail window is padded by repeating its last frame and the padded
  predictions are dropped; or
- causal (`pipeline.scorer.CausalScorer`, the live node's path): at each tick the window of the
  last <= `window` valid steps, keeping the outputs of its newest frame.

One gap rule for both: a gap (invalid or skipped ticks) ends a window. The first valid tick after
it starts a new window and no interval spans the gap, so the two paths agree exactly on the
first window after a gap, and ArmReward's `window_stamps` list only the window's own ticks.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from arm_ros.core.errors import ArmError
from arm_ros.core.progress import StepSizes, progress_before
from arm_ros.model.checkpoint import ARM_KIND, load_checkpoint, model_id
from arm_ros.model.network import ArmModel
from arm_ros.pipeline.backends import AMP, Calibration, model_device, select_encoder
from arm_ros.pipeline.encoding import StepEncoder, StepEncoding, encode


@dataclass(frozen=True)
class EngineTask:
    """An instruction as the engine scores it: its index into the encoder's task embeddings and the
    reconstruction statistics of its task (ModelConfig.task_statistics); `note` says why they may not
    fit (a clip model scoring an instruction it was not trained on), empty otherwise."""

    instruction: str
    index: int
    ref_steps: float
    regress_fraction: float
    note: str = ""
    steps: StepSizes = StepSizes()  # how much a progressive second counts (ModelConfig.step_sizes)
    success_threshold: float | None = None  # final-state success bar (ModelConfig.success_threshold)


class Engine:
    """One model on one encoder: step features (`encode`, `encoding`) and the aggregator's forward
    passes (`forward`, `mimo`). Loading a checkpoint and choosing the encoder happen before, in
    `load_engine` and `backends.select_encoder`; the feature cache is `pipeline.cache`'s.

    Each episode is scored as its task (`task_of`: the index the network sees and that task's
    reconstruction statistics); `default_task` serves callers that name none, as the live node does.

    `weights_id` (checkpoint.model_id: the weights, config and a frozen encoder's own weights) and
    the encoder's backend, precision and device are kept apart; `model_id` joins them into the
    string every output records."""

    def __init__(self, model: ArmModel, encoder: StepEncoder, *, task: str | None = None, weights_id: str = "",
                 model_path: str = "") -> None:
        self.model, self.encoder, self.cfg = model, encoder, model.cfg
        self.device = model_device(model)
        self.weights_id = weights_id  # what driver and Ray workers must agree on
        self.model_path = model_path  # recorded in outputs (sarm_progress.parquet's reward_model_path)
        # torch's reduced precision runs the aggregator too; OpenVINO's features meet an fp32 aggregator
        self.amp = AMP.get(encoder.precision) if encoder.backend == "torch" else None
        self._tasks: dict[str, EngineTask] = {}  # every instruction scored so far (a clip model's new ones too)
        # the task of episodes that name none (`task`, else the checkpoint's only one; None: must be named)
        self.default_task = self.task_of(task or self.cfg.tasks[0]) if task or len(self.cfg.tasks) == 1 else None

    @property
    def model_id(self) -> str:
        """What ArmReward.model_id and every output record: the weights' id, plus how features were computed
        (`+<backend>-<precision>[-<device>]`) unless by the torch fp32 CPU reference."""
        e = self.encoder
        if (e.backend, e.precision, e.device.type) == ("torch", "fp32", "cpu"):
            return self.weights_id
        return f"{self.weights_id}+{e.backend}-{e.precision}" + ("" if e.device.type == "cpu" else f"-{e.device.type}")

    def encode(self, images: np.ndarray) -> np.ndarray:
        """uint8 (N, cameras, H, W, 3) at cfg.image_size -> float32 (N, feature_dim); all cameras of a
        chunk of steps go through the encoder as one batch."""
        return encode(self.encoder, images)

    def encoding(self) -> StepEncoding:
        """An encoding of steps handed over chunk by chunk (see encoding.StepEncoding)."""
        return self.encoder.encoding()

    def task_of(self, instruction: str | None = None) -> EngineTask:
        """The task `instruction` names (None: the default task). One the checkpoint does not know is
        refused in one line naming the known ones by a cnn model (its embedding was never trained), and
        embedded by a clip model's text tower, scored with the pooled statistics (`EngineTask.note`)."""
        if instruction is None:
            if self.default_task is None:
                raise ArmError(f"{self.model_path or 'model'}: no task given and the checkpoint has {len(self.cfg.tasks)}: "
                               f"name one of {list(self.cfg.tasks)}")
            return self.default_task
        if instruction not in self._tasks:
            self._tasks[instruction] = self._new_task(instruction)
        return self._tasks[instruction]

    def _new_task(self, instruction: str) -> EngineTask:
        if instruction in self.cfg.tasks:
            index = self.cfg.tasks.index(instruction)
            return EngineTask(instruction, index, *self.cfg.task_statistics(index), steps=self.cfg.step_sizes(index),
                              success_threshold=self.cfg.success_threshold(index))
        if self.model.encoder.trainable:
            raise ArmError(f"{self.model_path or 'model'}: task {instruction!r} is not one of the checkpoint's tasks "
                           f"{list(self.cfg.tasks)}")
        note = (f"task {instruction!r} is not one of the checkpoint's tasks {list(self.cfg.tasks)}: scored by "
                "CLIP's embedding of it, which the model was not trained on, with the pooled statistics")
        return EngineTask(instruction, self.model.encoder.add_task(instruction), *self.cfg.task_statistics(None), note,
                          self.cfg.step_sizes(None))

    @torch.no_grad()
    def forward(self, feats: np.ndarray, states: np.ndarray, tasks: int | Sequence[int] | None = None,
                progress: float | Sequence[float] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(B, T, D), (B, T, 14), the task index of each window (one for all; None: the default task's)
        and, for a model with `progress_input`, the progress before each window (core.progress.
        progress_before at its first tick) -> interval probabilities (B, T-1, 3), completion
        probabilities (B, T)."""
        f = torch.from_numpy(np.ascontiguousarray(feats, dtype=np.float32)).to(self.device)
        s = torch.from_numpy(np.ascontiguousarray(states, dtype=np.float32)).to(self.device)
        index = self.task_of().index if tasks is None else tasks
        task = torch.as_tensor(np.broadcast_to(np.asarray(index, np.int64), (len(f),)).copy(), device=self.device)
        before = None
        if self.cfg.progress_input:
            if progress is None:
                raise ArmError(f"{self.model_path or 'model'}: the model takes the progress before each window")
            before = torch.as_tensor(np.broadcast_to(np.asarray(progress, np.float32), (len(f),)).copy(),
                                     device=self.device)
        with torch.autocast(self.device.type, dtype=self.amp or torch.bfloat16, enabled=self.amp is not None):
            interval, completion = self.model(f, s, task, before)
        return (torch.softmax(interval.float(), -1).cpu().numpy(), torch.sigmoid(completion.float()).cpu().numpy())

    def task_at(self, index: int) -> EngineTask:
        """The task scored so far (`task_of`) whose index is `index`."""
        found = [t for t in self._tasks.values() if t.index == index]
        if not found:
            raise ArmError(f"{self.model_path or 'model'}: no task of index {index} has been named")
        return found[0]

    def mimo(self, episodes: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]],
             tasks: Sequence[int] | None = None, starts: Sequence[float] | None = None
             ) -> list[tuple[np.ndarray, np.ndarray]]:
        """Offline MIMO over many episodes at once, each scored as its own task.

        Each episode is (features (N, D), states (N, 14), valid (N,)), `tasks` the task index of each
        (None: the default task for all), `starts` the progress each starts from (a fragment's; None:
        0), which only a model with `progress_input` sees; returns per episode interval probabilities
        (N-1, 3) and completion (N,), NaN where a tick or interval touches an invalid tick.
        """
        tasks = [self.task_of().index] * len(episodes) if tasks is None else list(tasks)
        runs = [mimo_windows(valid, self.cfg.window) for _, _, valid in episodes]
        results = [(np.full((len(v) - 1, 3), np.nan, np.float32), np.full(len(v), np.nan, np.float32))
                   for _, _, v in episodes]
        if not self.cfg.progress_input:
            self._mimo_pass(episodes, tasks, [(e, s, n) for e, ws in enumerate(runs) for s, n in ws], results)
            return results
        # a window's progress input is accumulated from the windows before it: one pass per window position
        sizes = [self.task_at(t).steps.of(states, valid) for t, (_, states, valid) in zip(tasks, episodes)]
        for r in range(max(map(len, runs), default=0)):
            owners = [(e, *ws[r]) for e, ws in enumerate(runs) if r < len(ws)]
            before = [self._progress_at(results[e][0], s, self.task_at(tasks[e]), sizes[e], starts[e] if starts else 0.0)
                      for e, s, _ in owners]
            self._mimo_pass(episodes, tasks, owners, results, before)
        return results

    @staticmethod
    def _progress_at(probs: np.ndarray, tick: int, task: EngineTask, sizes: np.ndarray | None, start: float) -> float:
        """core.progress.progress_before at `tick`, over the intervals predicted before it."""
        return float(progress_before(probs[:tick], task.ref_steps, task.regress_fraction,
                                     None if sizes is None else sizes[:tick], start)[-1])

    def _mimo_pass(self, episodes: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]], tasks: Sequence[int],
                   owners: list[tuple[int, int, int]], results: list[tuple[np.ndarray, np.ndarray]],
                   before: list[float] | None = None) -> None:
        """Run the windows `owners` ((episode, first tick, real length) each; `before` their progress
        inputs) in batches of 256 and write their outputs into `results`."""
        w = self.cfg.window
        for k in range(0, len(owners), 256):
            chunk = owners[k:k + 256]
            idx = [np.r_[np.arange(s, s + n), np.full(w - n, s + n - 1)] for _, s, n in chunk]  # pad: repeat the last
            probs, comp = self.forward(np.stack([episodes[e][0][i] for (e, _, _), i in zip(chunk, idx)]),
                                       np.stack([episodes[e][1][i] for (e, _, _), i in zip(chunk, idx)]),
                                       [tasks[e] for e, _, _ in chunk], None if before is None else before[k:k + 256])
            for (e, s, n), p, c in zip(chunk, probs, comp):
                results[e][0][s:s + n - 1] = p[:n - 1]
                first = 0 if np.isnan(results[e][1][s]) else 1  # a shared first frame keeps the longer context
                results[e][1][s + first:s + n] = c[first:n]


def load_engine(model_path: str | Path, *, device: str = "cpu", threads: int | None = None, precision: str = "fp32",
                clip_path: str | None = None, expect: dict | None = None, compile: bool = False,
                task: str | None = None, encoder_backend: str = "torch", calibration: Calibration | None = None,
                kind: str = ARM_KIND) -> Engine:
    """The Engine of the checkpoint at `model_path` (of `kind`: checkpoint.check_kind), `task` its default
    task (Engine.task_of: a cnn model refuses one it does not know). `precision`: fp32,
    bf16, fp16 (CUDA), int8 (openvino) or auto; `encoder_backend`: torch or openvino (a CLIP encoder's
    tower; int8 is calibrated on `calibration`'s frames when no calibrated graph is cached). See
    pipeline.backends for auto, the gate and the fallbacks."""
    if threads:
        torch.set_num_threads(threads)
    model = load_checkpoint(model_path, expect=expect, clip_path=clip_path, kind=kind)
    weights_id = model_id(model_path, model)  # before the encoder is cast or freed: covers CLIP's weights too
    if task and task not in model.cfg.tasks and model.encoder.trainable:  # refused before the encoder is built
        raise ArmError(f"{model_path}: task {task!r} is not one of the checkpoint's tasks {list(model.cfg.tasks)}")
    gate_task = model.cfg.tasks.index(task) if task in model.cfg.tasks else 0  # the gate compares one task's outputs
    encoder = select_encoder(model, model_path, device=device, precision=precision, backend=encoder_backend,
                             threads=threads, calibration=calibration, compile=compile, task_index=gate_task)
    return Engine(model, encoder, task=task, weights_id=weights_id, model_path=str(model_path))


def mimo_windows(valid: np.ndarray, window: int) -> list[tuple[int, int]]:
    """(first tick, length) of each MIMO window: within each run of consecutive valid ticks, windows of
    `window` ticks overlapping by one (a lone valid tick is a window of one); a gap ends a run."""
    return [(s, min(window, stop - s)) for start, stop in _valid_runs(valid)
            for s in range(start, stop - 1 if stop - start > 1 else stop, window - 1)]


def window_starts(valid: np.ndarray, window: int) -> np.ndarray:
    """Per tick, the first tick of the MIMO window that produced its outputs (the interval ending at it,
    and its completion): the earlier of two windows sharing a frame; an invalid tick's own index."""
    starts = np.arange(len(valid), dtype=np.int64)
    for s, n in reversed(mimo_windows(valid, window)):  # reversed: the earlier window wins a shared frame
        starts[s:s + n] = s
    return starts


def _valid_runs(valid: np.ndarray) -> list[tuple[int, int]]:
    """[start, stop) of each run of consecutive valid ticks."""
    runs, start = [], None
    for i, v in enumerate(list(valid) + [False]):
        if v and start is None:
            start = i
        elif not v and start is not None:
            runs.append((start, i))
            start = None
    return runs
