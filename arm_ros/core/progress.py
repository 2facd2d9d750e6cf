"""Global progress reconstruction (paper Sec. 3.3), the running progress of the live node, and the
success rule.

Interval predictions accumulate in units of "progressive steps": a progressive second adds one
step, a regressive second loses the fraction `regress_fraction` of the progress accumulated so far
(expected value: + p(+1) - rho p(-1) raw, or the argmax class). The paper accumulates +-1, which
cannot tell a dropped cube (most of the progress lost in one second) from a small setback;
measured on our sim training set, what one regressive second loses is far more uniform as a
fraction of the progress than as an amount (0.46-0.74 by variant, against 0.07-0.47 absolute), so
the checkpoint stores rho measured on its training set.

Offline, the completion head anchors the curve: P = 1 at the anchor and the accumulated
increments before it are scaled so the start is 0 (eq. in Sec. 3.3). The anchor is the first tick
of the first run of `hold` consecutive ticks (default 2) whose completion probability reaches the
threshold; a run that reaches the episode's last valid tick anchors however short it is (the
episode ended complete), and a run that starts at the episode's first tick is ignored (a task is
not complete before anything happened; such a run would make the whole curve 1). One spike of
completion therefore no longer decides the curve. Nor does a run that completion leaves again for
`hold` ticks or more: the task went on, so that state was not the end (a long task's stages can end
alike: docs/training.md, "Three tasks, one checkpoint"), and a later run anchors instead. The
live node cannot see what follows: it reads 1 while a held run lasts and withdraws it at the first
tick under the threshold (`RunningProgress`). We chose a held run over the
completion-weighted estimate (a blend of 1 and the accumulated curve weighted by completion)
because the live node can apply the same rule causally, and a run is what a person reads off the
plot. Episodes without an anchor are scaled by the dataset's reference step count (the mean
number of progressive steps in successful training episodes). DAgger fragments do not start at
the task's beginning, so `fragment=True` counts back from the anchor (or up from `start`) in
reference steps instead of stretching the fragment to span 0..1.

An episode is called successful when the completion probability of its final state (its last
valid tick) reaches the threshold: the paper's success identification (Table 1) classifies the
final state.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from arm_ros.core.errors import ArmError

MODES = ("expected", "argmax")


@dataclass(frozen=True)
class ScorerSettings:
    """How the causal scorer (pipeline.scorer) turns its outputs into running progress, beside what the
    checkpoint gives (the window, the reference step count, the regress fraction, the anchor hold):
    `AnnotateOptions.scoring`, the node's parameters of the same names and `arm eval`'s flags all take
    it, so the paths cannot drift apart. Here, without torch, so the command line reads its defaults."""

    progress_mode: str = "expected"  # accumulate expected increments or argmax classes (core.progress.MODES)
    completion_threshold: float = 0.5  # completion probability that counts as complete (the progress anchor)

    def __post_init__(self) -> None:
        if self.progress_mode not in MODES:
            raise ArmError(f"progress mode must be one of {MODES}, got {self.progress_mode!r}")
        if not 0.0 <= self.completion_threshold <= 1.0:
            raise ArmError(f"completion threshold must be in [0, 1], got {self.completion_threshold}")


HOLD_TICKS = 2  # consecutive confident ticks that anchor progress at 1
STAGNANT = (0.0, 1.0, 0.0)


def class_weights(probs: np.ndarray, mode: str = "expected") -> np.ndarray:
    """(N, 3) probabilities -> (N, 2) weights (regress, progress): the probabilities or the argmax."""
    probs = np.asarray(probs, dtype=np.float64)
    if mode == "expected":
        return probs[:, [0, 2]]
    if mode == "argmax":
        return np.eye(3)[probs.argmax(axis=1)][:, [0, 2]]
    raise ValueError(f"mode must be one of {MODES}, got {mode!r}")


def step(raw: float, weights: np.ndarray, regress_fraction: float, size: float = 1.0) -> float:
    """One interval: add the progressive weight x the step's size, lose rho x regressive weight of what
    is there."""
    w_regress, w_progress = weights
    return max(0.0, raw * (1 - regress_fraction * w_regress) + w_progress * size)


def step_sizes(n: int, sizes: np.ndarray | None) -> np.ndarray:
    """The size of each of n progressive steps: 1 each (counting seconds), or the given sizes (NaN as 1)."""
    if sizes is None:
        return np.ones(n)
    sizes = np.asarray(sizes, dtype=np.float64)
    if sizes.shape != (n,):
        raise ValueError(f"{n} intervals but {sizes.shape} step sizes")
    return np.where(np.isfinite(sizes), sizes, 1.0)


def motion_sizes(states: np.ndarray, spread: np.ndarray, scale: float) -> np.ndarray:
    """Step sizes from how far the state moved in each interval: the norm of the change of the (N, D)
    states in units of each dimension's `spread` (the training set's std), over `scale` (the mean of
    that norm over the training set's progressive seconds), so a typical progressive second is 1.
    A teleoperator who hesitates moves less in a second and one who hurries more; the motion along
    the arms' path is what a change of speed leaves alone. NaN where a tick is unknown (then 1)."""
    states = np.asarray(states, dtype=np.float64)
    spread = np.where(np.asarray(spread, dtype=np.float64) > 1e-6, spread, 1.0)
    return np.linalg.norm(np.diff(states, axis=0) / spread, axis=1) / max(float(scale), 1e-9)


@dataclass(frozen=True)
class StepSizes:
    """How much a progressive second counts, as the checkpoint says for a task: `scale` 0 counts every
    progressive second as one step (the paper's rule, and every checkpoint from before sizes); above 0
    a second counts its motion (`motion_sizes` with the training set's per-dimension `spread`)."""

    scale: float = 0.0
    spread: tuple[float, ...] = ()

    def of(self, states: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray | None:
        """The sizes of the intervals between (N, D) states (NaN, so 1, where a tick is not `valid`);
        None when counting seconds."""
        if self.scale <= 0:
            return None
        sizes = motion_sizes(states, np.asarray(self.spread), self.scale)
        if valid is not None:
            valid = np.asarray(valid, bool)
            sizes[~(valid[1:] & valid[:-1])] = np.nan
        return sizes

    def between(self, previous: np.ndarray | None, state: np.ndarray) -> float:
        """The size of one interval, for the running progress (1 without a previous state or a size)."""
        if previous is None:
            return 1.0
        return float(step_sizes(1, self.of(np.stack([previous, state])))[0])


def accumulate(probs: np.ndarray, regress_fraction: float, mode: str = "expected", start: float = 0.0,
               sizes: np.ndarray | None = None) -> np.ndarray:
    """Progress in steps at each of the N+1 ticks around N interval predictions (`sizes`: each
    interval's step size, 1 when None)."""
    weights = class_weights(probs, mode)
    raw = [start]
    for w, size in zip(weights, step_sizes(len(weights), sizes)):
        raw.append(step(raw[-1], w, regress_fraction, size))
    return np.asarray(raw)


def progress_before(probs: np.ndarray, ref_steps: float, regress_fraction: float,
                    sizes: np.ndarray | None = None, start: float = 0.0) -> np.ndarray:
    """The progress input of a model that takes one (ModelConfig.progress_input), at each of the N+1 ticks
    around N interval probabilities (NaN: stagnant): their expected increments accumulated from `start`
    (a DAgger fragment's progress_before; 0 for a whole episode) over the reference step count, in
    [0, 1], never anchored, so it needs nothing the window has not seen yet and a window's input is
    the value at its first tick. The same whatever the scorer's progress mode: it is what the network
    was trained with (on labels, which are one-hot)."""
    probs = np.asarray(probs, dtype=np.float64).reshape(-1, 3)
    clean = np.where(np.isnan(probs).any(1, keepdims=True), STAGNANT, probs)
    raw = accumulate(clean, regress_fraction, "expected", start * ref_steps, sizes)
    return np.clip(raw / ref_steps, 0.0, 1.0)


def anchor_tick(completion: np.ndarray, threshold: float = 0.5, hold: int = HOLD_TICKS) -> int | None:
    """The first tick of the first run of >= `hold` ticks with completion >= threshold (a run
    reaching the last valid tick counts whatever its length; a run starting at tick 0 never does),
    unless completion then stays below the threshold for `hold` ticks or more: the search starts
    again after such a stretch. An invalid (NaN) tick breaks a run; trailing ones do not count."""
    completion = np.asarray(completion, dtype=np.float64)
    valid = np.flatnonzero(~np.isnan(completion))
    done = np.nan_to_num(completion[:valid[-1] + 1 if len(valid) else 0]) >= threshold
    edges = np.diff(np.r_[0, done.astype(np.int8), 0])
    starts, stops = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    anchor = None
    for start, stop, after in zip(starts, stops, np.r_[starts[1:], len(done)]):
        if anchor is None and start > 0 and (stop - start >= hold or stop == len(done)):
            anchor = int(start)
        if after - stop >= hold:  # completion lost: that run was not the end
            anchor = None
    return anchor


def reconstruct(probs: np.ndarray, completion: np.ndarray, ref_steps: float, regress_fraction: float = 0.5,
                mode: str = "expected", threshold: float = 0.5, fragment: bool = False,
                start: float = 0.0, hold: int = HOLD_TICKS, sizes: np.ndarray | None = None) -> np.ndarray:
    """Progress per tick from N-1 interval predictions and N completion probabilities (`sizes`: the
    N-1 step sizes, see `motion_sizes`)."""
    raw = accumulate(probs, regress_fraction, mode, start * ref_steps if fragment else 0.0, sizes)
    t = anchor_tick(completion, threshold, hold)
    if t is None:
        return np.clip(raw / ref_steps, 0, 1).astype(np.float32)
    scale = ref_steps if fragment or raw[t] <= 0 else raw[t]
    progress = 1 - (raw[t] - raw) / scale  # before the anchor: count back from 1
    after = np.maximum.accumulate(raw[t:])  # after it: only losses below the best so far count
    progress[t:] = 1 - (after - raw[t:]) / scale
    return np.clip(progress, 0, 1).astype(np.float32)


def reconstruct_predictions(probs: np.ndarray, completion: np.ndarray, ref_steps: float, regress_fraction: float,
                            mode: str = "expected", threshold: float = 0.5, hold: int = HOLD_TICKS,
                            fragment: bool = False, start: float = 0.0, sizes: np.ndarray | None = None
                            ) -> np.ndarray:
    """`reconstruct` over raw model outputs (N-1 interval probabilities and N completions, NaN
    where invalid): what `arm annotate` and `arm eval` both report. An interval that touched an
    invalid tick counts as stagnant; the anchor reads the invalid ticks itself (`anchor_tick`)."""
    probs = np.asarray(probs, dtype=np.float64)
    clean = np.where(np.isnan(probs).any(1, keepdims=True), STAGNANT, probs)
    return reconstruct(clean, completion, ref_steps, regress_fraction, mode, threshold, fragment, start, hold, sizes)


def label_probs(labels: np.ndarray) -> np.ndarray:
    """(N,) tri-state labels -> (N, 3) certain predictions (one-hot; an unlabelled interval stagnant)."""
    labels = np.asarray(labels)
    return np.eye(3)[np.where(np.isin(labels, (-1, 0, 1)), labels + 1, 1)]


def label_progress(labels: np.ndarray, completion: np.ndarray, ref_steps: float,
                   regress_fraction: float = 0.5, sizes: np.ndarray | None = None) -> np.ndarray:
    """Progress a set of tri-state labels stands for: the labels as certain predictions (`label_probs`),
    anchored by the completion target, through `reconstruct`."""
    return reconstruct(label_probs(labels), completion, ref_steps, regress_fraction, "argmax", hold=1, sizes=sizes)


def final_completion(completion: np.ndarray) -> float | None:
    """The completion probability of the last valid (non-NaN) tick, None without one: what the success
    rule reads."""
    known = np.asarray(completion, dtype=np.float64)
    known = known[~np.isnan(known)]
    return float(known[-1]) if len(known) else None


def final_state_success(completion: np.ndarray, threshold: float = 0.5) -> bool:
    """The success rule: the completion probability of the last valid (non-NaN) tick >= threshold."""
    final = final_completion(completion)
    return final is not None and final >= threshold


def _logit(p: np.ndarray | float) -> np.ndarray:
    p = np.clip(np.asarray(p, np.float64), 1e-6, 1 - 1e-6)
    return np.log(p / (1 - p))


def success_threshold(successes: Sequence[float], failures: Sequence[float], default: float = 0.5) -> float:
    """The final-state success threshold a task's labelled episodes call for, from the final completions
    of its successful and its failed ones: of the cuts between two neighbouring values (at their midpoint
    in logit space), the one that calls the most of each kind right (the mean of the two recalls), the
    nearest to `default` among equals; `default` itself when it does as well, or without both kinds.

    Why: the completion head is trained on every window, and where a task's stages end alike (a cube
    passed three times) most windows that look like its end are not, so the head gives the real end a
    low probability. The final states of episodes are a population of their own, and this places the
    cut where that population says."""
    s, f = np.asarray(successes, np.float64), np.asarray(failures, np.float64)
    if not len(s) or not len(f):
        return default
    edges = np.unique(_logit(np.r_[s, f]))
    cuts = 1 / (1 + np.exp(-(edges[1:] + edges[:-1]) / 2))

    def recall(t: float) -> float:
        return float(np.mean(s >= t) + np.mean(f < t)) / 2

    best = max((recall(t) for t in cuts), default=0.0)
    if recall(default) >= best:
        return default
    return float(min((t for t in cuts if recall(t) == best), key=lambda t: abs(_logit(t) - _logit(default))))


class RunningProgress:
    """Causal progress for the live node: accumulate steps scaled by the reference step count, stay in
    [0, 1], and read 1 while completion holds: from the `hold`-th consecutive tick at or over the
    threshold (not counting a run that began at the episode's first tick) for as long as it stays
    there. At the first tick under the threshold the snap is withdrawn and the progress is the
    accumulated one again: where a long task's stages end alike the head can hold completion at a
    stage end, and the task goes on (offline, a run that completion leaves does not anchor either:
    `anchor_tick`). The snap is that tick's verdict, not a latch, as the monitor's complete is.
    `reset(start)` at an episode boundary."""

    def __init__(self, ref_steps: float, regress_fraction: float = 0.5, mode: str = "expected",
                 threshold: float = 0.5, hold: int = HOLD_TICKS) -> None:
        self.ref_steps, self.regress_fraction, self.mode, self.threshold = ref_steps, regress_fraction, mode, threshold
        self.hold = hold
        self.reset()

    def reset(self, start: float = 0.0) -> None:
        self.value = self.accumulated = start  # published; accumulated without the snap
        self.run = 0  # consecutive confident ticks so far
        self.ticks = 0
        self.run_from_start = False

    def update(self, probs: np.ndarray | None, completion: float, size: float = 1.0) -> float:
        """Add one interval (None for the first tick of an episode) of step size `size`, and return the
        progress."""
        if probs is not None:
            weights = class_weights(np.asarray(probs)[None], self.mode)[0]
            raw = step(self.accumulated * self.ref_steps, weights, self.regress_fraction, size)
            self.accumulated = float(np.clip(raw / self.ref_steps, 0, 1))
        confident = completion >= self.threshold
        if confident and self.run == 0:
            self.run_from_start = self.ticks == 0
        self.run = self.run + 1 if confident else 0
        self.ticks += 1
        self.value = 1.0 if self.run >= self.hold and not self.run_from_start else self.accumulated
        return self.value
