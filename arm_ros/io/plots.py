"""Progress plots: one per episode (curve, advantage colouring, completion) and a set summary."""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from arm_ros.core.atomic import atomic_path  # noqa: E402

COLOURS = {-1: "#d62728", 0: "#bbbbbb", 1: "#2ca02c"}


def episode_plot(path: Path, name: str, t_s: np.ndarray, progress: np.ndarray, completion: np.ndarray,
                 advantage: np.ndarray, valid: np.ndarray, truth: np.ndarray | None = None) -> Path:
    fig, ax = plt.subplots(figsize=(8, 3.2), dpi=100)
    for i in range(1, len(t_s)):
        if valid[i] and valid[i - 1]:
            ax.axvspan(t_s[i - 1], t_s[i], color=COLOURS[int(advantage[i])], alpha=0.25, lw=0)
    ax.plot(t_s, progress, "k-", lw=2, label="ARM progress")
    ax.plot(t_s, completion, "b--", lw=1, label="completion")
    if truth is not None:
        ax.plot(t_s, truth, color="orange", lw=1, label="ground truth")
    ax.set_ylim(-0.05, 1.05)
    ax.set_xlabel("time (s)")
    ax.set_title(f"{name}  (green progressive, grey stagnant, red regressive)", fontsize=9)
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
    return path


def summary_plot(path: Path, curves: list[tuple[str, np.ndarray, bool]], weights: np.ndarray) -> Path:
    """Progress against normalised time for every episode (green: predicted success) and the
    distribution of AW-BC weights."""
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 3.6), dpi=100)
    for _, progress, success in curves:
        a.plot(np.linspace(0, 1, len(progress)), progress, color="#2ca02c" if success else "#d62728", alpha=0.6)
    a.set_xlabel("normalised time")
    a.set_ylabel("progress")
    a.set_title(f"{len(curves)} episodes (green: predicted success)", fontsize=9)
    b.hist(weights, bins=20, range=(0, 1), color="#1f77b4")
    b.set_xlabel("AW-BC weight")
    b.set_title(f"{len(weights)} control frames, mean weight {np.mean(weights):.2f}", fontsize=9)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
    return path
