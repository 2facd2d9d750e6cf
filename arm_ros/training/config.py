"""What `arm train` is told: the recipes, the training settings and where labels come from.

Plain dataclasses without torch, so the command line takes its defaults from them (`arm train
--help` stays fast) and states none of them a second time.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

RECIPES = {
    # tens of episodes on a CPU: a small aggregator, many epochs, a high learning rate, a short warm-up; at
    # most 2200 optimizer steps, so that more data (several tasks) costs fewer epochs, not more time
    "cold-start": {"d_model": 128, "n_layers": 4, "n_heads": 4, "epochs": 30, "max_steps": 2200, "batch_size": 32,
                   "lr": 3e-4, "warmup_steps": 100},
    # the paper's table: d 512, 8 layers, 2 epochs, batch 64, lr 5e-5, 1000 warm-up steps (no step budget)
    "paper": {"d_model": 512, "n_layers": 8, "n_heads": 8, "epochs": 2, "max_steps": 0, "batch_size": 64,
              "lr": 5e-5, "warmup_steps": 1000},
}
DEFAULT_RECIPE = "cold-start"
STEP_SIZES = ("seconds", "motion")  # how much a progressive second counts (core.progress.StepSizes)


@dataclass
class TrainConfig:
    epochs: int = RECIPES[DEFAULT_RECIPE]["epochs"]
    max_steps: int = RECIPES[DEFAULT_RECIPE]["max_steps"]  # step budget (`epochs_within`); 0: none
    batch_size: int = RECIPES[DEFAULT_RECIPE]["batch_size"]  # windows per optimizer step (rounded to chunks)
    lr: float = RECIPES[DEFAULT_RECIPE]["lr"]
    weight_decay: float = 1e-3
    warmup_steps: int = RECIPES[DEFAULT_RECIPE]["warmup_steps"]
    lambda_int: float = 1.0
    lambda_succ: float = 1.0
    focal_gamma: float = 2.0
    focal_alpha: float = 2.0
    bf16: bool = False
    augment: bool = True
    feature_noise: float = 0.01
    camera_dropout: float = 0.1
    chunk: int = 12  # ticks encoded together; must be >= window
    regress_fraction: float | None = None  # None: measured on labels with progress, else 0.5
    step_size: str = "seconds"  # how much a progressive second counts: "seconds" (1 each) or "motion"
    class_weights: tuple[float, float, float] | None = None  # interval-loss weight per class (regress, stagnant,
    # progress); None: every class 1 (`arm train --class-balance`: training.dataset.class_weights)
    device: str = "cpu"
    seed: int = 0

    def epochs_within(self, steps_per_epoch: int) -> int:
        """The epochs to run: `epochs`, or fewer whole ones (at least one) when they would pass `max_steps`
        optimizer steps. The cold-start recipe's 30 epochs suit tens of episodes; with a few tasks' worth
        of data each epoch already holds that many more windows, and the budget keeps the time bounded."""
        if self.max_steps <= 0 or steps_per_epoch * self.epochs <= self.max_steps:
            return self.epochs
        return max(1, self.max_steps // max(1, steps_per_epoch))


@dataclass
class LabelOptions:
    """Where labels come from and how pseudo-labels count."""

    dirs: Sequence[Path] = ()
    pseudo_weight: float = 0.5
    pseudo_confidence: float = 0.0
    pseudo_regress_confidence: float | None = None  # the bar for regressive pseudo-labels; None: pseudo_confidence
