"""The causal scorer: ARM tick by tick, the one computation of the live node and `arm annotate --mode causal`.

At each tick the window of the last <= `window` valid steps goes through the aggregator and the
outputs of its newest frame are kept: the probabilities of the interval ending at it and its
completion; the running progress (core.progress.RunningProgress) accumulates them. A step that
does not follow the previous one (a gap: invalid or skipped ticks) starts a new window, so no
interval spans a gap, the rule MIMO follows too (pipeline.engine). Both users build the scorer from
the engine and one `ScorerSettings`, so "offline causal equals live" holds by construction.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass, replace

import numpy as np

from arm_ros.core.progress import RunningProgress, ScorerSettings, class_weights, step
from arm_ros.pipeline.engine import Engine


@dataclass(frozen=True)
class Score:
    """One tick's outputs, what ArmReward publishes."""

    probs: np.ndarray | None  # (3,) p(regress, stagnant, progress) of the interval ending here; None: window's first
    completion: float
    progress: float  # running progress in [0, 1] after this tick
    window_start: int  # tick index of the window's first step
    window_stamps_ns: tuple[int, ...]  # newest input stamp of each step in the window, oldest first


@dataclass(frozen=True)
class _Step:
    feature: np.ndarray
    state: np.ndarray
    stamp_ns: int
    tick: int
    before: float  # core.progress.progress_before at this tick, the input of a window that starts here


class CausalScorer:
    """Push one valid step per tick, get its `Score`; `reset` at an episode boundary."""

    def __init__(self, engine: Engine, settings: ScorerSettings = ScorerSettings(), task: str | None = None) -> None:
        """Score as the task `task` (None: the engine's default task, the node's `task` parameter): the
        index the network sees and that task's reconstruction statistics (Engine.task_of)."""
        cfg = engine.cfg
        self.engine, self.settings, self.task = engine, settings, engine.task_of(task)
        self.steps: deque[_Step] = deque(maxlen=cfg.window)
        self.running = RunningProgress(self.task.ref_steps, self.task.regress_fraction, settings.progress_mode,
                                       settings.completion_threshold, cfg.anchor_hold)
        self.accumulated = 0.0  # unanchored steps (core.progress.progress_before)

    def reset(self, start: float = 0.0) -> None:
        """A new episode: an empty window and the progress at `start` (a DAgger fragment starts where
        the policy left the task, its progress_before)."""
        self.steps.clear()
        self.running.reset(start)
        self.accumulated = start * self.task.ref_steps

    def _before(self) -> float:
        return float(np.clip(self.accumulated / self.task.ref_steps, 0.0, 1.0))

    @property
    def progress(self) -> float:
        """The running progress: after the last pushed step, or the start before any."""
        return self.running.value

    def push(self, feature: np.ndarray, state: np.ndarray, stamp_ns: int, tick: int) -> Score:
        """Add the step of tick index `tick` (its feature, 14-D state and newest input stamp) and score it."""
        if self.steps and tick != self.steps[-1].tick + 1:
            self.steps.clear()  # a gap: no interval spans it
        self.steps.append(_Step(feature, state, stamp_ns, tick, self._before()))
        feats = np.stack([s.feature for s in self.steps])[None]
        states = np.stack([s.state for s in self.steps])[None]
        probs, comp = self.engine.forward(feats, states, self.task.index, self.steps[0].before)
        newest = probs[0, -1] if len(self.steps) > 1 else None
        completion = float(comp[0, -1])
        size = self.task.steps.between(self.steps[-2].state if len(self.steps) > 1 else None, state)
        progress = self.running.update(newest, completion, size)
        if newest is not None:
            self.accumulated = step(self.accumulated, class_weights(newest[None])[0], self.task.regress_fraction, size)
            self.steps[-1] = replace(self.steps[-1], before=self._before())
        return Score(newest, completion, progress, self.steps[0].tick, tuple(s.stamp_ns for s in self.steps))
