"""Advantage-Weighted BC sample weights (paper Sec. 3.4) and, for comparison, SARM's RA-BC rule.

    gain  dG_t = (P_{t+H} - P_t) * L_seq / L_mean                       (eq. 4)
    clamp w_t  = clamp((dG_t - b_lo) / (b_hi - b_lo + eps), 0, 1),
          b_lo, b_hi = mu -/+ 2 sigma of the gains (per batch or over the dataset)   (eq. 5)
    awbc  the policy table: dG > 0.01 -> 1, dG <= 0 -> 0, clamp in between
    rabc  SARM's RA-BC: dG > kappa -> 1, dG < 0 -> 0, clamp in between

H is the action horizon in control frames, L_seq the episode's length and L_mean the mean length
over the annotated set, both in control frames.
"""
from __future__ import annotations

import numpy as np

RULES = ("awbc", "clamp", "rabc")


def frame_progress(tick_ns: np.ndarray, tick_progress: np.ndarray, frame_ns: np.ndarray) -> np.ndarray:
    """Progress at each control frame, linearly interpolated from the 1 Hz curve (held at the ends)."""
    return np.interp(frame_ns, tick_ns, tick_progress).astype(np.float32)


def gains(progress: np.ndarray, horizon: int, l_mean: float) -> np.ndarray:
    """Length-adaptive gains of one episode's per-frame progress; t + H is clipped to the last frame."""
    n = len(progress)
    ahead = progress[np.minimum(np.arange(n) + horizon, n - 1)]
    return ((ahead - progress) * n / l_mean).astype(np.float32)


def clamp_weights(g: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    """mu +- 2 sigma statistical clamp (eq. 5) over the gains given (a batch or the whole set)."""
    mu, sigma = float(np.mean(g)), float(np.std(g))
    lo, hi = mu - 2 * sigma, mu + 2 * sigma
    return np.clip((g - lo) / (hi - lo + eps), 0, 1).astype(np.float32)


def weights(g: np.ndarray, rule: str = "awbc", positive: float = 0.01, nonpositive: float = 0.0,
            kappa: float = 0.01, eps: float = 1e-6) -> np.ndarray:
    """Sample weights from gains by `rule` (see the module docstring)."""
    if rule not in RULES:
        raise ValueError(f"rule must be one of {RULES}, got {rule!r}")
    w = clamp_weights(g, eps)
    if rule == "awbc":
        w = np.where(g > positive, 1.0, np.where(g <= nonpositive, 0.0, w))
    elif rule == "rabc":
        w = np.where(g > kappa, 1.0, np.where(g < 0, 0.0, w))
    return w.astype(np.float32)


def torch_weights(g, rule: str = "awbc", **kwargs):
    """Per-sample weights for a training batch of gains (a torch tensor), same rules as `weights`."""
    import torch

    eps = kwargs.get("eps", 1e-6)
    mu, sigma = g.mean(), g.std(unbiased=False)
    w = ((g - (mu - 2 * sigma)) / (4 * sigma + eps)).clamp(0, 1)
    if rule == "awbc":
        w = torch.where(g > kwargs.get("positive", 0.01), torch.ones_like(w),
                        torch.where(g <= kwargs.get("nonpositive", 0.0), torch.zeros_like(w), w))
    elif rule == "rabc":
        w = torch.where(g > kwargs.get("kappa", 0.01), torch.ones_like(w), torch.where(g < 0, torch.zeros_like(w), w))
    elif rule != "clamp":
        raise ValueError(f"rule must be one of {RULES}, got {rule!r}")
    return w.detach()


def weighted_bc_loss(nll, w):
    """L_AW-BC = E[-w log pi(a|s)] (eq. 6): per-sample negative log-likelihoods (or any per-sample BC
    loss) weighted and averaged; normalised by the weight sum so the loss scale stays comparable."""
    return (w * nll).sum() / w.sum().clamp(min=1e-6)
