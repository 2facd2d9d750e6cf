"""Labelled episodes for training and evaluation: decoded steps aligned with their labels file.

A bag's labels come from the folders given with `--labels` (in order) or from beside the bag
(`arm_ros.core.labels.candidate_paths`). Human (and sim) labels win over pseudo-labels for the same
episode whatever their place; among labels of one kind the first place wins. Pseudo-labels train
with the loss weight `pseudo_weight`, and those whose stored confidence is below
`pseudo_confidence` count as unlabelled. `pseudo_regress_confidence` sets a lower bar for the
regressive class: a model trained on a few episodes is rarely sure of a regression (the rare class),
so one bar for all leaves every drop unlabelled, and the retrain sees no more regressions than the
labelled episodes hold. The file must then carry those labels: `arm annotate --emit-labels
--label-confidence` at or below the lower bar (the file stores each interval's probability).

Each episode carries its task instruction (core.tasks' rule: --task, --task-map, the chosen labels
file's `task`, the bag's metadata.yaml, else the model's only task); the reconstruction statistics
are measured per task (`dataset_statistics`).
"""
from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from arm_ros.core.errors import ArmError
from arm_ros.core.labels import EpisodeLabels, candidate_paths, load_labels
from arm_ros.core.presets import Preset
from arm_ros.core.progress import StepSizes, accumulate, label_probs, progress_before, step_sizes
from arm_ros.core.sampling import Sampling
from arm_ros.core.tasks import TaskChoice
from arm_ros.io.discover import bag_task, find_bags
from arm_ros.model.config import ModelConfig
from arm_ros.model.losses import IGNORE
from arm_ros.pipeline.cache import EpisodeSteps, read_steps
from arm_ros.training.config import STEP_SIZES, LabelOptions

log = logging.getLogger("arm_ros.dataset")
DEFAULT_REGRESS_FRACTION = 0.5  # when nothing else tells: a regressive second loses half


@dataclass
class Episode:
    bag: Path
    steps: EpisodeSteps
    labels: EpisodeLabels
    weight: float = 1.0  # loss weight of the episode's targets (pseudo-labels: LabelOptions.pseudo_weight)
    features: np.ndarray | None = None  # (N, D) step features of a frozen encoder, computed once
    task: str = ModelConfig.tasks[0]  # the instruction the episode shows (core.tasks)
    task_index: int = 0  # its index in the model's tasks (`index_tasks`)
    progress_in: np.ndarray | None = None  # (N,) a progress-input model's input per tick (`label_progress_before`)

    @property
    def interval_target(self) -> np.ndarray:
        """(N-1,) class indices 0 regress, 1 stagnant, 2 progress; IGNORE where unlabelled or invalid."""
        y = self.labels.labels.astype(np.int64) + 1
        bad = (self.labels.labels == EpisodeLabels.UNLABELLED) | ~self.steps.valid[1:] | ~self.steps.valid[:-1]
        y[bad] = IGNORE
        return y


def choose_labels(bag: Path, opts: LabelOptions) -> EpisodeLabels | None:
    """The labels a bag trains on: the first human/sim labels found, else the first pseudo-labels,
    with pseudo-labels below their class's confidence threshold unlabelled."""
    found = [load_labels(p) for p in candidate_paths(bag, opts.dirs)]
    found.sort(key=lambda lab: lab.source == "pseudo")  # stable: keeps the place order within a kind
    if not found:
        return None
    labels = found[0]
    if labels.source == "pseudo" and labels.confidence is not None:
        need = np.full(len(labels.labels), opts.pseudo_confidence, np.float64)
        if opts.pseudo_regress_confidence is not None:
            need[labels.labels == -1] = opts.pseudo_regress_confidence
        low = ~(np.nan_to_num(labels.confidence) >= need)
        labels.labels[low] = EpisodeLabels.UNLABELLED
    return labels


def load_episodes(paths: Iterable[str | Path], preset: Preset, image_size: tuple[int, int],
                  cache_dir: str | Path | None = None, require_labels: bool = True,
                  sampling: Sampling = Sampling(), labels: LabelOptions = LabelOptions(),
                  tasks: TaskChoice = TaskChoice(), known: Sequence[str] = ModelConfig.tasks) -> list[Episode]:
    """Every bag under `paths` with its labels and task (`known`: the model's tasks, the last level of
    core.tasks' rule; training falls back on the default config's one); bags without labels are
    skipped with a warning."""
    paths = list(paths)
    episodes = []
    claimed: dict[Path, Path] = {}  # labels file -> the bag it was found for
    for bag in tqdm(find_bags(paths), desc="reading bags", unit="bag", leave=False):
        lab = choose_labels(bag, labels)
        if lab is None:
            if require_labels:
                log.warning("%s: no .labels.json or .truth.json beside it or in --labels; skipped", bag)
            continue
        if lab.path is not None and lab.path in claimed:  # a --labels folder matches by bag name: two same-named bags would share it
            raise ArmError(f"{lab.path}: found for two bags of one name, {claimed[lab.path]} and {bag}; keep "
                           "each bag's labels beside it or give the bags distinct names")
        claimed[lab.path] = bag
        steps = read_steps(bag, preset, image_size, sampling, cache_dir=cache_dir)
        if len(steps.tick_ns) != len(lab.tick_ns) or (steps.tick_ns != lab.tick_ns).any():
            raise ArmError(f"{lab.path}: tick times do not match the bag's {len(steps.tick_ns)} ticks at "
                           f"{sampling.rate_hz:g} Hz (labels made with other sampling settings?)")
        episodes.append(Episode(bag, steps, lab, labels.pseudo_weight if lab.source == "pseudo" else 1.0,
                                task=bag_task(bag, tasks, known, lab.task)))
    if not episodes:
        raise ArmError(f"no labelled bags in {' '.join(map(str, paths))}")
    return episodes


def label_progress_before(e: Episode, cfg: ModelConfig) -> np.ndarray:
    """The progress input (core.progress.progress_before) the episode's labels stand for, per tick, with its
    task's statistics in `cfg`: what a progress-input model trains on (unlabelled intervals stagnant)."""
    ref, rho = cfg.task_statistics(e.task_index)
    sizes = cfg.step_sizes(e.task_index).of(e.steps.state, e.steps.valid)
    return progress_before(label_probs(e.labels.labels), ref, rho, sizes)


def label_summary(episodes: list[Episode]) -> str:
    """'12 human, 28 pseudo': where the training labels came from."""
    counts = Counter(e.labels.source for e in episodes)
    return ", ".join(f"{n} {source}" for source, n in sorted(counts.items()))


def class_weights(episodes: list[Episode]) -> tuple[float, float, float]:
    """Per class (regress, stagnant, progress), the inverse of its share of the labelled intervals of the
    human/sim labels, N / (3 N_c), so each class weighs as much in the interval loss as the others: a
    regression, one or two seconds of an episode, then counts as much as the common progress. A class
    with no labelled interval gets 1 (it has no target to weigh)."""
    given = [e.interval_target for e in episodes if e.labels.source != "pseudo"]
    y = np.concatenate(given) if given else np.zeros(0, np.int64)
    counts = np.bincount(y[y != IGNORE], minlength=3).astype(np.float64)
    if not counts.sum():
        raise ArmError("class balancing needs labelled intervals from a person (or the sim); none were found")
    return tuple(float(counts.sum() / (3 * c)) if c else 1.0 for c in counts)


def measured_regress_fraction(episodes: list[Episode]) -> float | None:
    """Mean fraction of the progress lost in a regressive interval, where labels carry progress."""
    lost = []
    for e in episodes:
        if e.labels.progress is None:
            continue
        p = e.labels.progress
        idx = np.flatnonzero((e.labels.labels == -1) & (p[:-1] > 0.05))
        lost.extend(np.clip((p[idx] - p[idx + 1]) / p[idx], 0, 1))
    return float(np.mean(lost)) if lost else None


def _fraction_ending_at(labels: np.ndarray, target: float, sizes: np.ndarray | None = None) -> float | None:
    """The regress fraction with which `labels` (steps of `sizes`) accumulate to `target` steps at the
    end, by bisection (the final count falls as the fraction grows); None if no fraction in [0, 1] does."""
    probs = label_probs(labels)

    def final(rho: float) -> float:
        return float(accumulate(probs, rho, "argmax", sizes=sizes)[-1])

    if not final(1.0) <= target <= final(0.0):
        return None
    low, high = 0.0, 1.0
    for _ in range(40):
        mid = (low + high) / 2
        low, high = (low, mid) if final(mid) < target else (mid, high)
    return (low + high) / 2


def progressive_count(e: Episode, steps: StepSizes) -> float:
    """The episode's progressive intervals, each counted by its size (one each when counting seconds)."""
    labels = e.labels.labels
    return float(step_sizes(len(labels), steps.of(e.steps.state, e.steps.valid))[labels == 1].sum())


def recovery_regress_fraction(episodes: list[Episode], steps: StepSizes = StepSizes()) -> float | None:
    """The regress fraction tri-state labels alone imply: a successful episode that regressed and
    recovered ends complete, as a clean one does, so its net accumulated steps should equal the
    clean successful episodes' mean progressive count. Solved per such episode, averaged; None
    without both kinds of successful episodes (human/sim labels only).

    Also None when the recovered episodes count, on average, no more progressive steps than the clean
    ones: the recovery was as quick as the spread between clean episodes (a dropped peg picked up
    where it fell), so the labels cannot tell what a fall lost. Solving anyway gives about 0, a
    regressive second that loses nothing, and a drop that never shows in the curve."""
    done = [e for e in episodes if e.labels.success and e.labels.source != "pseudo"]
    clean = [progressive_count(e, steps) for e in done if not (e.labels.labels == -1).any()]
    recovered = [e for e in done if (e.labels.labels == -1).any()]
    if not clean or not recovered or np.mean([progressive_count(e, steps) for e in recovered]) <= np.mean(clean):
        return None
    found = [_fraction_ending_at(e.labels.labels, float(np.mean(clean)), steps.of(e.steps.state, e.steps.valid))
             for e in recovered]
    found = [f for f in found if f is not None]
    return float(np.mean(found)) if found else None


def reference_steps(episodes: list[Episode], steps: StepSizes = StepSizes()) -> float | None:
    """Mean progressive count (`progressive_count`) of the successful episodes, from human/sim labels
    when there are any (pseudo-labels leave low-confidence intervals unlabelled, which would
    undercount); None without one."""
    ok = [e for e in episodes if e.labels.success and e.labels.source != "pseudo"]
    ok = ok or [e for e in episodes if e.labels.success]
    return max(float(np.mean([progressive_count(e, steps) for e in ok])), 1.0) if ok else None


def motion_scale(episodes: list[Episode], spread: np.ndarray) -> float | None:
    """The mean motion (core.progress.motion_sizes at scale 1) of the labelled progressive seconds between
    valid ticks, human/sim labels first; None without one."""
    human = [e for e in episodes if e.labels.source != "pseudo"]
    moves = []
    for e in human or episodes:
        m = StepSizes(1.0, tuple(spread)).of(e.steps.state, e.steps.valid)
        moves.append(m[(e.labels.labels == 1) & np.isfinite(m)])
    moves = np.concatenate(moves) if moves else np.zeros(0)
    return float(moves.mean()) if len(moves) and moves.mean() > 0 else None


def regress_fraction(episodes: list[Episode], steps: StepSizes = StepSizes()) -> float | None:
    """Measured on labels with progress, else implied by recovered episodes; None when neither tells."""
    found = measured_regress_fraction(episodes)
    return recovery_regress_fraction(episodes, steps) if found is None else found


def episode_tasks(episodes: list[Episode]) -> tuple[str, ...]:
    """The model's tasks: the episodes' instructions, sorted (the order does not depend on the bags')."""
    return tuple(sorted({e.task for e in episodes}))


def index_tasks(episodes: list[Episode], tasks: Sequence[str]) -> None:
    """Set each episode's task index in `tasks`; a held-out episode of a task no training episode has
    is refused (its embedding would be untrained)."""
    for e in episodes:
        if e.task not in tasks:
            raise ArmError(f"{e.bag}: task {e.task!r} is not among the training episodes' tasks {list(tasks)}")
        e.task_index = list(tasks).index(e.task)


def dataset_statistics(episodes: list[Episode], fraction: float | None = None, step_size: str = "seconds") -> dict:
    """Normalisation, tasks and reconstruction statistics stored in the checkpoint: the reference step
    count (`reference_steps`) and the regress fraction (`fraction` if given, else `regress_fraction`)
    per task, where a task without a successful episode (or whose labels say nothing about regressions)
    takes the pooled value: the reference over all episodes, the fraction the mean of the tasks' own
    (a recovery counted against another task's clean episodes would say nothing); 10 steps and 0.5
    when nothing tells.
    `step_size` "motion" also stores the motion scale (`motion_scale`, pooled and per task) and counts
    the reference steps in its sizes; "seconds" counts seconds (STEP_SIZES)."""
    if step_size not in STEP_SIZES:
        raise ArmError(f"step size must be one of {STEP_SIZES}, got {step_size!r}")
    states = np.concatenate([e.steps.state[e.steps.valid] for e in episodes])
    spread = states.std(0) + 1e-3
    tasks = episode_tasks(episodes)
    per_task = [[e for e in episodes if e.task == task] for task in tasks]
    scale = (motion_scale(episodes, spread) or 0.0) if step_size == "motion" else 0.0
    task_scale = [(motion_scale(eps, spread) or scale) if scale else 0.0 for eps in per_task]
    pooled = StepSizes(scale, tuple(spread))
    ref = reference_steps(episodes, pooled) or 10.0
    own = [StepSizes(v, tuple(spread)) for v in task_scale]
    task_ref = [reference_steps(eps, st) or ref for eps, st in zip(per_task, own)]
    found = [None if fraction is not None else regress_fraction(eps, st) for eps, st in zip(per_task, own)]
    known = [r for r in found if r is not None]
    rho = fraction if fraction is not None else float(np.mean(known)) if known else DEFAULT_REGRESS_FRACTION
    task_rho = [rho if r is None else r for r in found]
    return {"state_mean": tuple(states.mean(0).tolist()), "state_std": tuple(spread.tolist()),
            "ref_progress_steps": ref, "regress_fraction": rho, "tasks": tasks,
            "task_ref_progress_steps": tuple(task_ref), "task_regress_fractions": tuple(task_rho),
            "step_scale": scale, "task_step_scales": tuple(task_scale) if scale else ()}
