"""ARM's result for one episode (`EpisodeAnnotation`), its part-file form and its ArmReward stream.

A leaf: `annotate`, `weights`, the labeller, Ray's workers and `arm eval` all import the result type
from here, so none of them imports upward into `annotate.py` for it (as rosbags keeps `Connection` in
`interfaces`, beside the readers and writers that share it).
"""
from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from arm_ros.core.atomic import atomic_path
from arm_ros.core.progress import final_state_success
from arm_ros.io import BagWriter
from arm_ros.io.typestore import ARM_REWARD, header, stamp, typestore
from arm_ros.pipeline.cache import EpisodeSteps

REWARD_TOPIC = "/arm/reward"
MODES = ("mimo", "causal")  # how an annotation is made, the default first: MIMO windows, or the node's causal window


@dataclass
class EpisodeAnnotation:
    """ARM's output for one bag; probabilities belong to the interval that ends at each tick."""

    episode: str
    tick_ns: np.ndarray
    valid: np.ndarray
    probs: np.ndarray  # (N, 3), NaN where no interval ends at the tick
    completion: np.ndarray  # (N,), NaN where the tick is invalid
    progress: np.ndarray  # (N,)
    window_start: np.ndarray  # (N,) index of the first tick of the window that produced each tick
    newest_ns: np.ndarray  # (N,) newest input stamp of each tick (ArmReward header stamp)
    frame_ns: np.ndarray  # control frame stamps
    warnings: list[str] = field(default_factory=list)
    completion_threshold: float = 0.5  # the completion threshold the annotation was made with
    task: str = ""  # the instruction the episode was scored as (core.tasks); "" when none was named
    success_threshold: float | None = None  # the task's final-state bar (EngineTask); None: completion_threshold

    @classmethod
    def of_steps(cls, name: str, steps: EpisodeSteps, probs: np.ndarray, completion: np.ndarray,
                 progress: np.ndarray, window_start: np.ndarray, completion_threshold: float,
                 task: str = "", success_threshold: float | None = None) -> EpisodeAnnotation:
        """The annotation of `steps` from the model's per-tick outputs: the ticks, validity and stamps are
        the steps' own, so every producer (annotate, the labeller, eval) builds it the same way."""
        return cls(name, steps.tick_ns, steps.valid, probs, completion, progress, window_start, steps.newest_ns,
                   steps.frame_ns, list(steps.warnings), completion_threshold, task, success_threshold)

    @property
    def advantage(self) -> np.ndarray:
        adv = np.zeros(len(self.tick_ns), np.int8)
        ok = ~np.isnan(self.probs).any(1)
        adv[ok] = self.probs[ok].argmax(1) - 1
        return adv

    @property
    def decision_threshold(self) -> float:
        """The completion the final state needs: the task's success threshold where the checkpoint has one."""
        return self.completion_threshold if self.success_threshold is None else self.success_threshold

    @property
    def success(self) -> bool:
        """The final state is complete (core.progress.final_state_success)."""
        return final_state_success(self.completion, self.decision_threshold)

    def save(self, path: Path) -> None:
        """Written atomically: a part file that exists is a finished bag (annotate's resume relies on it)."""
        with atomic_path(path) as tmp, tmp.open("wb") as f:
            np.savez(f, episode=self.episode, tick_ns=self.tick_ns, valid=self.valid, probs=self.probs,
                     completion=self.completion, progress=self.progress, window_start=self.window_start,
                     newest_ns=self.newest_ns, frame_ns=self.frame_ns, warnings=np.array(self.warnings, dtype=str),
                     completion_threshold=self.completion_threshold, task=self.task,
                     success_threshold=np.nan if self.success_threshold is None else self.success_threshold)

    @classmethod
    def load(cls, path: Path) -> EpisodeAnnotation:
        with np.load(path, allow_pickle=False) as z:
            return cls(str(z["episode"]), z["tick_ns"], z["valid"], z["probs"], z["completion"], z["progress"],
                       z["window_start"], z["newest_ns"], z["frame_ns"], list(z["warnings"]),
                       float(z["completion_threshold"]) if "completion_threshold" in z else 0.5,
                       str(z["task"]) if "task" in z else "",
                       float(z["success_threshold"]) if "success_threshold" in z and np.isfinite(z["success_threshold"])
                       else None)


def reward_messages(a: EpisodeAnnotation, model_id: str) -> Iterator[tuple[int, object]]:
    """(log time, ArmReward) per valid tick; log time = tick time, header stamp = newest input."""
    reward_cls = typestore().types[ARM_REWARD]
    adv = a.advantage
    for t in np.flatnonzero(a.valid):
        probs = a.probs[t] if not np.isnan(a.probs[t]).any() else np.array([0, 1, 0], np.float32)
        window = [stamp(int(a.newest_ns[i])) for i in range(int(a.window_start[t]), t + 1) if a.valid[i]]
        yield int(a.tick_ns[t]), reward_cls(
            header=header(int(a.newest_ns[t])), advantage=int(adv[t]), advantage_probs=probs.astype(np.float32),
            completion=float(a.completion[t]), progress=float(a.progress[t]), window_stamps=window,
            model_id=model_id)


def write_reward_mcap(path: Path, a: EpisodeAnnotation, model_id: str) -> None:
    """The episode's ArmReward stream as a standalone MCAP, to view beside the source bag."""
    with BagWriter(path, "mcap", standalone=True) as writer:
        writer.add_topic(REWARD_TOPIC, ARM_REWARD)
        for t_ns, msg in reward_messages(a, model_id):
            writer.write(REWARD_TOPIC, t_ns, msg)
