"""Each task's final-state success threshold, placed on the episodes the model was trained on.

After the last epoch `arm train` scores its labelled training episodes as `arm eval` does (MIMO) and
stores, per task, the cut between the final completions of their successes and of their failures
(core.progress.success_threshold) in the checkpoint (ModelConfig.task_success_thresholds). The
scorer then calls an episode successful when its final state reaches its task's threshold. The
anchor, the live node's snap and the monitor keep the completion threshold (0.5 by default): this
is a statement about the last state of an episode, not about every window.
"""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from arm_ros.core.progress import final_completion, success_threshold
from arm_ros.model.checkpoint import load_config, save_checkpoint
from arm_ros.pipeline.engine import load_engine
from arm_ros.training.dataset import Episode
from arm_ros.training.evaluate import predict


def calibrate_success(checkpoint: Path, episodes: list[Episode], device: str = "cpu",
                      cache_dir: str | Path | None = None) -> list[str]:
    """Write each task's success threshold into `checkpoint`'s config, from `episodes`' final states
    (pseudo-labelled episodes left out: their flag is the model's own); returns one line per task saying
    what it was placed on."""
    engine = load_engine(checkpoint, device=device)
    labelled = [e for e in episodes if e.labels.source != "pseudo"]
    preds, _ = predict(engine, labelled, cache_dir=cache_dir) if labelled else ([], 0.0)
    thresholds, lines = [], []
    for task in engine.cfg.tasks:
        finals = [(e.labels.success, final_completion(p.completion)) for e, p in zip(labelled, preds) if e.task == task]
        s = [c for ok, c in finals if ok and c is not None]
        f = [c for ok, c in finals if not ok and c is not None]
        thresholds.append(success_threshold(s, f))
        spans = [f"{len(v)} {kind} {min(v):.2f}-{max(v):.2f}" if v else f"no {kind}" for kind, v in
                 (("successful", s), ("failed", f))]
        lines.append(f"task {task!r}: final completion of {', '.join(spans)}: successful from {thresholds[-1]:.2f}")
    # the whole checkpoint written again, as each epoch's is: one directory swap, whose temporary sits
    # beside it where a resumed run's start-up sweeps it (resume.check_start), never a file inside it
    _, meta = load_config(checkpoint)
    engine.model.cfg = replace(engine.cfg, task_success_thresholds=tuple(thresholds))
    save_checkpoint(engine.model, checkpoint, {k: v for k, v in meta.items() if k != "config"})
    return lines
