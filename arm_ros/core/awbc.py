"""Sample weights for policy training from ARM's progress: the paper's AW-BC (Sec. 3.4) and LeRobot's RA-BC.

Every rule turns an episode's per-frame progress P (n frames, as in a LeRobot dataset) into one weight
per frame, from a gain over the action horizon H and one soft weight:

    delta_t   P[min(t + H, n - 1)] - P[t]         near the end, t + H is held at the episode's last frame
    soft(g)   clip((g - (mu - 2 sigma)) / (4 sigma + eps), 0, 1)    eq. 5: b_hi - b_lo = 4 sigma
    awbc      gain dG_t = delta_t * L_seq / L_mean (eq. 4; L_seq = n, L_mean = the dataset's mean n);
              w = 1 if dG > 0.01, 0 if dG <= 0, soft(dG) in between (the paper's policy table)
    clamp     w = soft(dG) (eq. 5 alone)
    rabc      LeRobot's RA-BC (`RABCWeights`, lerobot/utils/rabc.py, 0.4 releases), on the raw delta:
              mu = max(mean, 0), sigma = max(std, eps); w = 1 if delta > kappa, soft(delta) if
              0 <= delta <= kappa, 0 if delta < 0. H is LeRobot's `chunk_size` (the policy's).
    fallback  a frame without a valid gain (NaN progress at t or t + H) weighs `fallback` (1.0)

mu and sigma are the mean and (population) standard deviation of every valid gain of the dataset, as
LeRobot computes RA-BC's, rather than of each batch as the paper writes: a frame's weight then does
not depend on the batch it lands in, and an annotation can hand them on (awbc_stats.json,
`arm annotate --stats-from`). `torch_weights` applies the same formula to a batch of gains.

LeRobot rescales each batch's weights to sum to the batch size, w * B / (sum w + eps) (`rescale_batch`),
and its loss is sum(w l) / (sum w + eps): `weighted_bc_loss`, in which the rescaling cancels.
"""
from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from arm_ros.core.errors import ArmError

RULES = ("awbc", "clamp", "rabc")
EPS = 1e-6
STATS_FORMAT = "arm_ros.awbc_stats/1"


@dataclass(frozen=True)
class Thresholds:
    """The gates of the rules: AW-BC's policy table and RA-BC's kappa, plus eps and the fallback weight."""

    positive: float = 0.01  # awbc: dG above this weighs 1
    nonpositive: float = 0.0  # awbc: dG at or below this weighs 0
    kappa: float = 0.01  # rabc: delta above this weighs 1 (LeRobot's rabc_kappa)
    eps: float = EPS
    fallback: float = 1.0  # frames without a valid gain (LeRobot's fallback_weight)


@dataclass(frozen=True)
class GainStats:
    """The dataset-wide statistics a rule's weights come from, and where they came from."""

    rule: str
    horizon: int  # H in frames
    fps: float | None  # frame rate of the frames (None: one frame per control message)
    l_mean: float  # mean episode length in frames (eq. 4's L-bar)
    mean: float  # mu of the gains (rabc: of the raw deltas, clipped at 0)
    std: float  # sigma (rabc: clipped at eps)
    count: int  # how many valid gains they summarise
    episodes: tuple[str, ...] = ()  # the episodes they were computed over

    def save(self, path: Path, source: str | None = None) -> None:
        """awbc_stats.json; `source` names the annotation the statistics were taken from, if reused."""
        from arm_ros.core.atomic import write_json

        write_json(path, {"format": STATS_FORMAT, **asdict(self), "episodes": list(self.episodes),
                          "source": source})

    @classmethod
    def load(cls, path: Path) -> GainStats:
        try:
            data = json.loads(Path(path).read_text())
            if data.get("format") != STATS_FORMAT:
                raise ValueError(f"format is {data.get('format')!r}, not {STATS_FORMAT!r}")
            return cls(str(data["rule"]), int(data["horizon"]), None if data["fps"] is None else float(data["fps"]),
                       float(data["l_mean"]), float(data["mean"]), float(data["std"]), int(data["count"]),
                       tuple(map(str, data["episodes"])))
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
            raise ArmError(f"{path}: not AW-BC statistics ({type(exc).__name__}: {exc})") from None

    def check(self, path: Path, rule: str, horizon: int, fps: float | None) -> None:
        """Refuse statistics of another quantity: another rule, horizon or frame rate."""
        if (self.rule, self.horizon, self.fps) != (rule, horizon, fps):
            raise ArmError(f"{path}: statistics are for --rule {self.rule} --horizon {self.horizon} --fps "
                           f"{self.fps}, this run uses --rule {rule} --horizon {horizon} --fps {fps}")


def frame_times(control_ns: np.ndarray, fps: float | None) -> tuple[int, np.ndarray]:
    """(t0, frame times) of an episode: one frame per control message, or with `fps` the frames of a
    fixed-rate resampling, t0 + k / fps for every k up to the last control message, so that
    frame_index = round((t - t0) * fps)."""
    control_ns = np.asarray(control_ns, np.int64)
    if fps is None:
        return int(control_ns[0]), control_ns
    t0, last = int(control_ns.min()), int(control_ns.max())
    n = int(np.floor((last - t0) * fps / 1e9 + 1e-9)) + 1
    return t0, t0 + np.round(np.arange(n) * (1e9 / fps)).astype(np.int64)


def frame_progress(tick_ns: np.ndarray, tick_progress: np.ndarray, frame_ns: np.ndarray) -> np.ndarray:
    """Progress at each frame, linearly interpolated from the 1 Hz curve (held at the ends)."""
    return np.interp(frame_ns, tick_ns, tick_progress).astype(np.float32)


def deltas(progress: np.ndarray, horizon: int) -> np.ndarray:
    """Raw deltas P[min(t + H, n - 1)] - P[t] of one episode (float64; NaN where either end is NaN)."""
    p = np.asarray(progress, np.float64)
    return p[np.minimum(np.arange(len(p)) + horizon, len(p) - 1)] - p


def gains(progress: np.ndarray, horizon: int, l_mean: float) -> np.ndarray:
    """Length-adaptive gains of one episode (eq. 4): the deltas scaled by L_seq / L_mean."""
    return deltas(progress, horizon) * (len(progress) / l_mean)


def rule_gains(progress: np.ndarray, rule: str, horizon: int, l_mean: float) -> np.ndarray:
    """What `rule` weighs: the raw delta for rabc, the length-adaptive gain for awbc and clamp."""
    _check_rule(rule)
    return deltas(progress, horizon) if rule == "rabc" else gains(progress, horizon, l_mean)


def moments(g: np.ndarray, rule: str, eps: float = EPS) -> tuple[float, float, int]:
    """(mu, sigma, count) of the valid gains; rabc clips them as LeRobot does (mean >= 0, std >= eps)."""
    g = np.asarray(g, np.float64)
    valid = g[~np.isnan(g)]
    if not len(valid):
        return 0.0, eps, 0
    mean, std = float(np.mean(valid)), float(np.std(valid))
    if rule == "rabc":
        mean, std = max(mean, 0.0), max(std, eps)
    return mean, std, len(valid)


def statistics(episode_gains: Sequence[np.ndarray], rule: str, horizon: int, l_mean: float, *,
               fps: float | None = None, episodes: Sequence[str] = (), eps: float = EPS) -> GainStats:
    """Dataset-wide statistics over the gains of every episode (in dataset order)."""
    _check_rule(rule)
    flat = np.concatenate([np.asarray(g, np.float64) for g in episode_gains]) if episode_gains else np.zeros(0)
    mean, std, count = moments(flat, rule, eps)
    return GainStats(rule, horizon, fps, float(l_mean), mean, std, count, tuple(episodes))


def weights(g: np.ndarray, rule: str = "awbc", stats: GainStats | None = None,
            thresholds: Thresholds = Thresholds()) -> np.ndarray:
    """Weights of gains `g` by `rule`, with the dataset's `stats` (default: those of `g` itself)."""
    g32 = np.asarray(g, np.float32)  # LeRobot weighs float32 deltas; so do we, for identical gates
    mean, std = _stats_for(np.asarray(g, np.float64), rule, stats, thresholds.eps)
    return np.asarray(_apply(g32, np, rule, mean, std, thresholds), np.float32)


def torch_weights(g, rule: str = "awbc", stats: GainStats | None = None, thresholds: Thresholds = Thresholds()):
    """`weights` for a torch tensor of gains (a training batch), by the same formula (`_apply`)."""
    import torch

    g = g.detach()
    mean, std = _stats_for(g.double().cpu().numpy(), rule, stats, thresholds.eps)
    return _apply(g.float(), torch, rule, mean, std, thresholds)


def rescale_batch(w, eps: float = EPS):
    """LeRobot's per-batch rescaling: weights that sum to the batch size (numpy or torch)."""
    return w * len(w) / (w.sum() + eps)


def weighted_bc_loss(nll, w, eps: float = EPS):
    """L_AW-BC = E[-w log pi(a|s)] (eq. 6) over a batch, normalised by the weight sum as LeRobot's train
    loop does, so the loss scale does not depend on how many frames a batch's weights keep."""
    return (w * nll).sum() / (w.sum() + eps)


def _check_rule(rule: str) -> None:
    if rule not in RULES:
        raise ValueError(f"rule must be one of {RULES}, got {rule!r}")


def _stats_for(g64: np.ndarray, rule: str, stats: GainStats | None, eps: float) -> tuple[float, float]:
    _check_rule(rule)
    if stats is None:
        return moments(g64, rule, eps)[:2]
    if stats.rule != rule:
        raise ValueError(f"statistics are for rule {stats.rule!r}, not {rule!r}")
    return stats.mean, stats.std


def _apply(g, xp, rule: str, mean: float, std: float, t: Thresholds):
    """The one weight formula (module docstring), for numpy (xp=np) or torch (xp=torch) arrays."""
    soft = xp.clip((g - (mean - 2 * std)) / (4 * std + t.eps), 0.0, 1.0)
    if rule == "awbc":
        w = xp.where(g > t.positive, 1.0, xp.where(g <= t.nonpositive, 0.0, soft))
    elif rule == "rabc":
        w = xp.where(g > t.kappa, 1.0, xp.where(g >= 0, soft, 0.0))
    else:
        w = soft
    return xp.where(xp.isnan(g), t.fallback, w)
