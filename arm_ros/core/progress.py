"""Global progress reconstruction (paper Sec. 3.3) and the running progress of the live node.

Interval predictions accumulate in units of "progressive steps": a progressive second adds one
step, a regressive second loses the fraction `regress_fraction` of the progress accumulated so far
(expected value: + p(+1) - rho p(-1) raw, or the argmax class). The paper accumulates +-1, which
cannot tell a dropped cube (most of the progress lost in one second) from a small setback;
measured on our sim training set, what one regressive second loses is far more uniform as a
fraction of the progress than as an amount (0.46-0.74 by variant, against 0.07-0.47 absolute), so
the checkpoint stores rho measured on its training set.

Offline, the completion head anchors the curve: P = 1 at the first confident completion and the
accumulated increments before it are scaled so the start is 0 (eq. in Sec. 3.3). Episodes that
never complete have no anchor and are scaled by the dataset's reference step count (the mean
number of progressive steps in successful training episodes). DAgger fragments do not start at
the task's beginning, so `fragment=True` counts back from the anchor (or up from `start`) in
reference steps instead of stretching the fragment to span 0..1.
"""
from __future__ import annotations

import numpy as np

MODES = ("expected", "argmax")


def class_weights(probs: np.ndarray, mode: str = "expected") -> np.ndarray:
    """(N, 3) probabilities -> (N, 2) weights (regress, progress): the probabilities or the argmax."""
    probs = np.asarray(probs, dtype=np.float64)
    if mode == "expected":
        return probs[:, [0, 2]]
    if mode == "argmax":
        return np.eye(3)[probs.argmax(axis=1)][:, [0, 2]]
    raise ValueError(f"mode must be one of {MODES}, got {mode!r}")


def step(raw: float, weights: np.ndarray, regress_fraction: float) -> float:
    """One interval: add the progressive weight, lose rho x regressive weight of what is there."""
    w_regress, w_progress = weights
    return max(0.0, raw * (1 - regress_fraction * w_regress) + w_progress)


def accumulate(probs: np.ndarray, regress_fraction: float, mode: str = "expected", start: float = 0.0) -> np.ndarray:
    """Progress in steps at each of the N+1 ticks around N interval predictions."""
    raw = [start]
    for w in class_weights(probs, mode):
        raw.append(step(raw[-1], w, regress_fraction))
    return np.asarray(raw)


def reconstruct(probs: np.ndarray, completion: np.ndarray, ref_steps: float, regress_fraction: float = 0.5,
                mode: str = "expected", threshold: float = 0.5, fragment: bool = False,
                start: float = 0.0) -> np.ndarray:
    """Progress per tick from N-1 interval predictions and N completion probabilities."""
    completion = np.asarray(completion, dtype=np.float64)
    raw = accumulate(probs, regress_fraction, mode, start * ref_steps if fragment else 0.0)
    anchors = np.flatnonzero(completion >= threshold)
    if not len(anchors):
        return np.clip(raw / ref_steps, 0, 1).astype(np.float32)
    t = anchors[0]
    scale = ref_steps if fragment or raw[t] <= 0 else raw[t]
    progress = 1 - (raw[t] - raw) / scale  # before the anchor: count back from 1
    after = np.maximum.accumulate(raw[t:])  # after it: only losses below the best so far count
    progress[t:] = 1 - (after - raw[t:]) / scale
    return np.clip(progress, 0, 1).astype(np.float32)


class RunningProgress:
    """Causal progress for the live node: accumulate steps scaled by the reference step count,
    snap to 1 on confident completion, stay in [0, 1]. `reset()` at an episode boundary."""

    def __init__(self, ref_steps: float, regress_fraction: float = 0.5, mode: str = "expected",
                 threshold: float = 0.5) -> None:
        self.ref_steps, self.regress_fraction, self.mode, self.threshold = ref_steps, regress_fraction, mode, threshold
        self.value = 0.0

    def reset(self) -> None:
        self.value = 0.0

    def update(self, probs: np.ndarray | None, completion: float) -> float:
        """Add one interval (None for the first tick of an episode) and return the progress."""
        if probs is not None:
            weights = class_weights(np.asarray(probs)[None], self.mode)[0]
            raw = step(self.value * self.ref_steps, weights, self.regress_fraction)
            self.value = float(np.clip(raw / self.ref_steps, 0, 1))
        if completion >= self.threshold:
            self.value = 1.0
        return self.value
