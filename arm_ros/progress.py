"""Global progress reconstruction (paper Sec. 3.3) and the running progress of the live node.

Interval predictions become increments in units of "progressive steps": +1 for a progressive
second, -regress_ratio for a regressive one (expected value p(+1) - r p(-1), or the argmax). The
paper accumulates +-1; on our sim data a regressive second (a drop) undoes on average
`regress_ratio` progressive seconds, measured on the training set and stored in the checkpoint
(set it to 1 for the paper's plain sum).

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


def increments(probs: np.ndarray, regress_ratio: float = 1.0, mode: str = "expected") -> np.ndarray:
    """(N, 3) interval probabilities [regress, stagnant, progress] -> (N,) increments in steps."""
    probs = np.asarray(probs, dtype=np.float64)
    if mode == "expected":
        return probs[:, 2] - regress_ratio * probs[:, 0]
    if mode == "argmax":
        return np.array([-regress_ratio, 0.0, 1.0])[probs.argmax(axis=1)]
    raise ValueError(f"mode must be one of {MODES}, got {mode!r}")


def reconstruct(probs: np.ndarray, completion: np.ndarray, ref_steps: float, regress_ratio: float = 1.0,
                mode: str = "expected", threshold: float = 0.5, fragment: bool = False,
                start: float = 0.0) -> np.ndarray:
    """Progress per tick from N-1 interval predictions and N completion probabilities."""
    completion = np.asarray(completion, dtype=np.float64)
    raw = np.concatenate([[0.0], np.cumsum(increments(probs, regress_ratio, mode))])
    anchors = np.flatnonzero(completion >= threshold)
    if not len(anchors):
        return np.clip(start + raw / ref_steps, 0, 1).astype(np.float32)
    t = anchors[0]
    scale = ref_steps if fragment or raw[t] <= 0 else raw[t]
    progress = 1 - (raw[t] - raw) / scale  # before the anchor: count back from 1
    after = np.maximum.accumulate(raw[t:])  # after it: only losses below the best so far count
    progress[t:] = 1 - (after - raw[t:]) / scale
    return np.clip(progress, 0, 1).astype(np.float32)


class RunningProgress:
    """Causal progress for the live node: accumulate increments in reference steps, snap to 1 on
    confident completion, stay in [0, 1]. `reset()` at an episode boundary."""

    def __init__(self, ref_steps: float, regress_ratio: float = 1.0, mode: str = "expected",
                 threshold: float = 0.5) -> None:
        self.ref_steps, self.regress_ratio, self.mode, self.threshold = ref_steps, regress_ratio, mode, threshold
        self.value = 0.0

    def reset(self) -> None:
        self.value = 0.0

    def update(self, probs: np.ndarray | None, completion: float) -> float:
        """Add one interval (None for the first tick of an episode) and return the progress."""
        if probs is not None:
            step = increments(np.asarray(probs)[None], self.regress_ratio, self.mode)[0]
            self.value = float(np.clip(self.value + step / self.ref_steps, 0, 1))
        if completion >= self.threshold:
            self.value = 1.0
        return self.value
