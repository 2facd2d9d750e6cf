"""One dataclass holds every choice a checkpoint depends on; it is saved beside the weights.

Fields are checked when the config is made (`__post_init__`), so a bad value in a command line or
in a checkpoint's config.json fails with a message that names the field, not deep in a forward pass.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields

from arm_ros.core.errors import ArmError
from arm_ros.core.presets import CAMERAS, STATE_DIM
from arm_ros.core.progress import StepSizes

ENCODERS = ("cnn", "clip")


class ConfigError(ArmError, ValueError):
    """A ModelConfig field has a value no model can be built with (the CLI prints it as one line)."""


@dataclass
class ModelConfig:
    # encoders: "cnn" (small, trained with the model) or "clip" (frozen ViT-B/32 from clip_path)
    encoder: str = "cnn"
    clip_path: str = ""
    image_size: tuple[int, int] = (96, 96)  # (width, height) fed to the encoder; CLIP uses 224x224
    cnn_width: int = 32
    cameras: tuple[str, ...] = CAMERAS
    state_dim: int = STATE_DIM
    state_order: tuple[str, ...] = ()  # joint order the state vector follows (documentation for users)
    # aggregator (paper: 8-layer Transformer, causal 5-frame window at 1 Hz)
    window: int = 5
    rate_hz: float = 1.0
    d_model: int = 512
    n_layers: int = 8
    n_heads: int = 8
    dropout: float = 0.1
    # task instructions: for cnn a learned embedding per task; for clip the text tower's embedding.
    # `arm train` sets them to the instructions of its training episodes (core.tasks), sorted
    tasks: tuple[str, ...] = ("transfer the cube from the right gripper to the left gripper",)
    # normalisation and reconstruction statistics measured on the training set
    state_mean: tuple[float, ...] = field(default_factory=lambda: (0.0,) * STATE_DIM)
    state_std: tuple[float, ...] = field(default_factory=lambda: (1.0,) * STATE_DIM)
    ref_progress_steps: float = 10.0  # mean number of progressive steps in successful episodes
    regress_fraction: float = 0.5  # mean fraction of the progress lost in one regressive step
    anchor_hold: int = 2  # consecutive confident ticks that anchor progress at 1 (core.progress)
    # the network also sees how far the task had got before each window (core.progress.progress_before),
    # so that two moments that look alike in 5 s (the end of a long task and the end of its first stage)
    # can differ; False in checkpoints from before it, and by default
    progress_input: bool = False
    # the two above per task, in `tasks` order (a task three times as long needs its own step count);
    # empty in checkpoints from before tasks were learned: the pooled pair then applies to every task
    task_ref_progress_steps: tuple[float, ...] = ()
    task_regress_fractions: tuple[float, ...] = ()
    # the completion an episode's final state needs to be called successful, per task in `tasks` order:
    # `arm train` places it between its training episodes' final completions (core.progress.
    # success_threshold), since where a task's stages end alike the head gives the real end only a low
    # probability; empty in checkpoints from before it: the scorer's completion threshold then decides
    task_success_thresholds: tuple[float, ...] = ()
    # how much a progressive second counts (core.progress.StepSizes): 0 = one step each; above 0 its
    # motion in state_std units over this mean motion of a progressive training second; per task too
    step_scale: float = 0.0
    task_step_scales: tuple[float, ...] = ()

    def task_statistics(self, index: int | None) -> tuple[float, float]:
        """(reference step count, regress fraction) of the task at `index`; the pooled pair for an
        instruction outside `tasks` (None: a clip model scoring a new one) or an old checkpoint."""
        if index is None or not self.task_ref_progress_steps:
            return self.ref_progress_steps, self.regress_fraction
        return self.task_ref_progress_steps[index], self.task_regress_fractions[index]

    def success_threshold(self, index: int | None) -> float | None:
        """The final-state success threshold of the task at `index` (None for an instruction outside
        `tasks` or a checkpoint without them: the scorer's completion threshold applies)."""
        if index is None or not self.task_success_thresholds:
            return None
        return self.task_success_thresholds[index]

    def step_sizes(self, index: int | None) -> StepSizes:
        """How much a progressive second counts for the task at `index` (None or an old checkpoint:
        the pooled scale)."""
        scale = self.step_scale if index is None or not self.task_step_scales else self.task_step_scales[index]
        return StepSizes(scale, tuple(self.state_std))

    def __post_init__(self) -> None:
        self.image_size = tuple(self.image_size)
        for problem in self.problems():
            raise ConfigError(f"model config: {problem}")

    def problems(self) -> list[str]:
        """What is wrong with the fields, one line each (empty when the config is usable)."""
        out = []
        if self.encoder not in ENCODERS:
            out.append(f"encoder must be one of {', '.join(ENCODERS)}, got {self.encoder!r}")
        if len(self.image_size) != 2 or min(self.image_size) < 8:
            out.append(f"image_size must be (width, height), each >= 8 pixels, got {self.image_size!r}")
        for name, low in (("cnn_width", 8), ("window", 2), ("d_model", 1), ("n_layers", 1), ("n_heads", 1),
                          ("state_dim", 1), ("anchor_hold", 1)):
            value = getattr(self, name)
            if not isinstance(value, int) or value < low:
                why = " (the interval head compares consecutive frames)" if name == "window" else ""
                out.append(f"{name} must be an integer >= {low}{why}, got {value!r}")
        if not out and self.d_model % self.n_heads:
            out.append(f"d_model ({self.d_model}) must be divisible by n_heads ({self.n_heads})")
        if not out and self.cnn_width % 8:
            out.append(f"cnn_width must be a multiple of 8 (the encoder's GroupNorm groups), got {self.cnn_width}")
        out += self._range_problems()
        return out

    def _range_problems(self) -> list[str]:
        out = []
        if not (isinstance(self.rate_hz, (int, float)) and self.rate_hz > 0 and math.isfinite(self.rate_hz)):
            out.append(f"rate_hz must be a positive number, got {self.rate_hz!r}")
        if not 0 <= self.dropout < 1:
            out.append(f"dropout must be in [0, 1), got {self.dropout!r}")
        if not self.cameras or not self.tasks:
            out.append("cameras and tasks must not be empty")
        if len(self.state_mean) != self.state_dim or len(self.state_std) != self.state_dim:
            out.append(f"state_mean and state_std need {self.state_dim} values each, got "
                       f"{len(self.state_mean)} and {len(self.state_std)}")
        elif min(self.state_std) <= 0:
            out.append("state_std must be positive")
        if not self.ref_progress_steps > 0:
            out.append(f"ref_progress_steps must be positive, got {self.ref_progress_steps!r}")
        if not 0 <= self.regress_fraction <= 1:
            out.append(f"regress_fraction must be in [0, 1], got {self.regress_fraction!r}")
        return out + self._task_problems()

    def _task_problems(self) -> list[str]:
        out = []
        if len(set(self.tasks)) != len(self.tasks) or not all(isinstance(t, str) and t.strip() for t in self.tasks):
            out.append(f"tasks must be distinct non-empty instructions, got {list(self.tasks)!r}")
        per_task = (len(self.task_ref_progress_steps), len(self.task_regress_fractions))
        if per_task != (0, 0) and per_task != (len(self.tasks),) * 2:
            out.append(f"task_ref_progress_steps and task_regress_fractions need one value per task "
                       f"({len(self.tasks)}) or none, got {per_task[0]} and {per_task[1]}")
        elif not all(r > 0 for r in self.task_ref_progress_steps) or \
                not all(0 <= f <= 1 for f in self.task_regress_fractions):
            out.append("task_ref_progress_steps must be positive and task_regress_fractions in [0, 1]")
        if len(self.task_success_thresholds) not in (0, len(self.tasks)) or \
                not all(0 < t <= 1 for t in self.task_success_thresholds):
            out.append(f"task_success_thresholds needs one value in (0, 1] per task ({len(self.tasks)}) or none, "
                       f"got {list(self.task_success_thresholds)!r}")
        if len(self.task_step_scales) not in (0, len(self.tasks)):
            out.append(f"task_step_scales needs one value per task ({len(self.tasks)}) or none, "
                       f"got {len(self.task_step_scales)}")
        if not (self.step_scale >= 0 and all(v >= 0 for v in self.task_step_scales)):
            out.append("step_scale and task_step_scales must be >= 0 (0: count seconds)")
        return out

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> ModelConfig:
        known = {f.name: f for f in fields(cls)}
        unknown = set(data) - set(known)
        if unknown:
            raise ConfigError(f"unknown config fields {sorted(unknown)}")
        kwargs = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()}
        return cls(**kwargs)
