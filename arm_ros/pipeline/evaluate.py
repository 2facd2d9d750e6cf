"""`arm eval`: ARM against ground truth on held-out episodes (and the stage baseline beside it).

Metrics: progress MSE vs ground truth over all ticks; tri-state accuracy and per-class F1 over
labelled intervals; success identification on successful (SE) and failed (FE) episodes, an episode
being called successful when its completion probability reaches the threshold; throughput.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from arm_ros.core.progress import reconstruct
from arm_ros.pipeline.engine import Engine
from arm_ros.training.dataset import Episode

CLASSES = ("regress", "stagnant", "progress")


@dataclass
class EpisodePrediction:
    probs: np.ndarray  # (N-1, 3)
    completion: np.ndarray  # (N,)
    progress: np.ndarray  # (N,)

    @property
    def success(self) -> bool:
        return bool(np.nanmax(self.completion, initial=0.0) >= 0.5)


def predict(engine: Engine, episodes: list[Episode], mode: str = "expected") -> tuple[list[EpisodePrediction], float]:
    """MIMO predictions and reconstructed progress; returns them and steps per second (encode + aggregate)."""
    t0 = time.perf_counter()
    feats = [engine.encode(e.steps.images) for e in episodes]
    raw = engine.mimo([(f, e.steps.state, e.steps.valid) for f, e in zip(feats, episodes)])
    seconds = time.perf_counter() - t0
    cfg = engine.cfg
    preds = []
    for probs, comp in raw:
        clean = np.nan_to_num(probs, nan=0.0)
        clean[np.isnan(probs).any(1)] = (0, 1, 0)  # unknown intervals count as stagnant
        progress = reconstruct(clean, np.nan_to_num(comp, nan=0.0), cfg.ref_progress_steps, cfg.regress_fraction, mode)
        preds.append(EpisodePrediction(probs, comp, progress))
    n_steps = sum(len(e.steps) for e in episodes)
    return preds, n_steps / seconds


def f1_scores(y_true: np.ndarray, y_pred: np.ndarray) -> dict[str, float]:
    out = {}
    for k, name in enumerate(CLASSES):
        tp = np.sum((y_pred == k) & (y_true == k))
        fp = np.sum((y_pred == k) & (y_true != k))
        fn = np.sum((y_pred != k) & (y_true == k))
        out[name] = float(2 * tp / (2 * tp + fp + fn)) if tp + fp + fn else float("nan")
    return out


def metrics(episodes: list[Episode], preds: list[EpisodePrediction], progress_of=lambda p: p.progress) -> dict:
    sq, y_true, y_pred = [], [], []
    se = [p.success for e, p in zip(episodes, preds) if e.labels.success]
    fe = [not p.success for e, p in zip(episodes, preds) if not e.labels.success]
    for e, p in zip(episodes, preds):
        gt = e.labels.progress
        if gt is not None:
            ok = e.steps.valid
            sq.append((progress_of(p)[ok] - gt[ok]) ** 2)
        t = e.interval_target
        mask = (t >= 0) & ~np.isnan(p.probs).any(1)
        y_true.append(t[mask])
        y_pred.append(p.probs[mask].argmax(1))
    y_true, y_pred = np.concatenate(y_true), np.concatenate(y_pred)
    return {
        "episodes": len(episodes),
        "progress_mse": float(np.concatenate(sq).mean()) if sq else float("nan"),
        "tri_state_accuracy": float((y_true == y_pred).mean()) if len(y_true) else float("nan"),
        "f1": f1_scores(y_true, y_pred),
        "success_id_SE": float(np.mean(se)) if se else float("nan"),
        "success_id_FE": float(np.mean(fe)) if fe else float("nan"),
        "n_successful": len(se),
        "n_failed": len(fe),
    }
