"""`arm eval`: ARM against ground truth on held-out episodes (and the stage baseline beside it).

Metrics: progress MSE vs ground truth over all valid ticks (where the labels carry progress);
progress MSE vs the labels' own progress (the tri-state labels and their completion target put
through the reconstruction, `core.progress.label_progress`, with the model's reference step count
and regress fraction: what the labels say, without the sim); tri-state accuracy and per-class F1
over labelled intervals; success identification on successful (SE) and failed (FE) episodes, an
episode being called successful when the completion probability of its final state reaches the
threshold (`core.progress.final_state_success`); throughput. Each episode is scored as its own task
(its index and that task's statistics, for the labels' own progress too); the metrics are given over
all episodes and per task (`per_task`).

Predictions are `EpisodeAnnotation`s made by `arm annotate`'s own `annotate_episodes` (MIMO), so what
is scored is what `arm annotate` writes; the stage baseline's come in the same type.
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from arm_ros.core.labels import completion_from_labels
from arm_ros.core.progress import label_progress
from arm_ros.model.config import ModelConfig
from arm_ros.pipeline.annotate import AnnotateOptions, EncodedEpisode, annotate_episodes
from arm_ros.pipeline.annotation import EpisodeAnnotation
from arm_ros.pipeline.cache import encode_cached
from arm_ros.pipeline.engine import Engine
from arm_ros.core.progress import ScorerSettings
from arm_ros.training.dataset import Episode

CLASSES = ("regress", "stagnant", "progress")


def predict(engine: Engine, episodes: list[Episode], scoring: ScorerSettings = ScorerSettings(),
            cache_dir: str | Path | None = None) -> tuple[list[EpisodeAnnotation], float]:
    """MIMO annotations of the episodes, all in one batch; returns them and steps per second (encode,
    aggregate and progress)."""
    t0 = time.perf_counter()
    encoded = [EncodedEpisode(e.steps.name, e.steps,
                              encode_cached(engine.encoder, e.steps.images, e.steps.key, cache_dir), task=e.task)
               for e in episodes]
    preds = annotate_episodes(engine, encoded, AnnotateOptions(mode="mimo", scoring=scoring))
    n_steps = sum(len(e.steps) for e in episodes)
    return preds, n_steps / (time.perf_counter() - t0)


def f1_scores(y_true: np.ndarray, y_pred: np.ndarray) -> dict[str, float]:
    out = {}
    for k, name in enumerate(CLASSES):
        tp = np.sum((y_pred == k) & (y_true == k))
        fp = np.sum((y_pred == k) & (y_true != k))
        fn = np.sum((y_pred != k) & (y_true == k))
        out[name] = float(2 * tp / (2 * tp + fp + fn)) if tp + fp + fn else float("nan")
    return out


def _mse(errors: list[np.ndarray]) -> float:
    return float(np.concatenate(errors).mean()) if errors else float("nan")


def labels_own_progress(e: Episode, cfg: ModelConfig) -> np.ndarray:
    """The episode's labels put through the reconstruction with `cfg`'s statistics for its task (the
    pooled ones for a task the model does not know): what a perfect model of those labels would give."""
    completion = completion_from_labels(e.labels.labels, e.labels.success)
    index = cfg.tasks.index(e.task) if e.task in cfg.tasks else None
    ref, rho = cfg.task_statistics(index)
    return label_progress(e.labels.labels, completion, ref, rho, cfg.step_sizes(index).of(e.steps.state, e.steps.valid))


def episode_errors(e: Episode, p: EpisodeAnnotation, cfg: ModelConfig | None) -> dict:
    """One episode's squared progress errors (vs ground truth, vs the labels' own progress) and its
    labelled intervals' true and predicted classes (the interval (i, i+1]'s probabilities: probs[i+1])."""
    ok = e.steps.valid
    out = {"sq": None, "sq_labels": None}
    if e.labels.progress is not None:
        out["sq"] = (p.progress[ok] - e.labels.progress[ok]) ** 2
    if cfg is not None:
        out["sq_labels"] = (p.progress[ok] - labels_own_progress(e, cfg)[ok]) ** 2
    t, probs = e.interval_target, p.probs[1:]
    mask = (t >= 0) & ~np.isnan(probs).any(1)
    return {**out, "y_true": t[mask], "y_pred": probs[mask].argmax(1)}


def metrics(episodes: list[Episode], preds: list[EpisodeAnnotation], cfg: ModelConfig | None = None) -> dict:
    """Dataset metrics, the same per task (`per_task`, by instruction) and per episode (`per_episode`);
    `cfg` (the model's) gives each task's statistics for the labels' own progress."""
    errs = [episode_errors(e, p, cfg) for e, p in zip(episodes, preds)]
    per_episode = [{"episode": e.labels.episode, "task": e.task, "success": e.labels.success,
                    "predicted_success": p.success,
                    "progress_mse": _mse([r["sq"]] if r["sq"] is not None else []),
                    "progress_mse_labels": _mse([r["sq_labels"]] if r["sq_labels"] is not None else []),
                    "tri_state_accuracy": float((r["y_true"] == r["y_pred"]).mean()) if len(r["y_true"]) else
                    float("nan")} for e, p, r in zip(episodes, preds, errs)]
    rows = list(zip(episodes, preds, errs))
    per_task = {task: _summary([row for row in rows if row[0].task == task])
                for task in sorted({e.task for e in episodes})}
    return {**_summary(rows), "per_task": per_task, "per_episode": per_episode}


def _summary(rows: list[tuple[Episode, EpisodeAnnotation, dict]]) -> dict:
    """The metrics over (episode, prediction, episode_errors) rows."""
    errs = [r for _, _, r in rows]
    se = [p.success for e, p, _ in rows if e.labels.success]
    fe = [not p.success for e, p, _ in rows if not e.labels.success]
    y_true = np.concatenate([r["y_true"] for r in errs])
    y_pred = np.concatenate([r["y_pred"] for r in errs])
    return {
        "episodes": len(rows),
        "progress_mse": _mse([r["sq"] for r in errs if r["sq"] is not None]),
        "progress_mse_labels": _mse([r["sq_labels"] for r in errs if r["sq_labels"] is not None]),
        "tri_state_accuracy": float((y_true == y_pred).mean()) if len(y_true) else float("nan"),
        "f1": f1_scores(y_true, y_pred),
        "success_id_SE": float(np.mean(se)) if se else float("nan"),
        "success_id_FE": float(np.mean(fe)) if fe else float("nan"),
        "n_successful": len(se),
        "n_failed": len(fe),
    }
