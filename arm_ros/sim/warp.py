"""A teleoperator's uneven pace: the scripted timeline's clock, warped per sim second.

`--slowdown` stretches a whole episode evenly, so every progressive second moves the task by about
the same amount; a person hurries and hesitates. The warp redraws the rate at which the timeline
advances every sim second, log-uniform in [1/W, W], then scales all rates by one factor so that the
timeline still ends at the same sim time: the episode's length, and so its mean slowdown, is the
drawn `--slowdown`. Seconds at rate r are locally `slowdown / r` slower than the script. W = 1 is
no warp at all (the identity clock), so warp-1 episodes are the constant-speed ones, bit for bit.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

SEED_OFFSET = 104_729  # the warp's random stream, apart from the script's (seed) and plan's (seed + 7919)


@dataclass(frozen=True)
class Warp:
    """Timeline seconds per sim second, one rate per sim second (the last one also beyond the end)."""

    rates: tuple[float, ...]

    def __post_init__(self) -> None:
        object.__setattr__(self, "_start", np.r_[0.0, np.cumsum(self.rates)])  # timeline time at each second

    def __call__(self, t: float) -> float:
        """Timeline time at sim time t: the rates integrated from 0 to t."""
        i = min(int(t), len(self.rates) - 1)
        return float(self._start[i] + self.rates[i] * (t - i))


def draw_warp(seed: int, warp: float, duration: float) -> Warp | None:
    """The warp of an episode whose timeline lasts `duration` s; None for W = 1 (time runs evenly)."""
    if warp < 1:
        raise ValueError(f"warp must be >= 1, got {warp}")
    if warp == 1:
        return None
    n = max(1, math.ceil(duration))
    rng = np.random.RandomState(seed + SEED_OFFSET)
    m = np.exp(rng.uniform(-math.log(warp), math.log(warp), n))
    covered = m[:-1].sum() + (duration - (n - 1)) * m[-1]  # timeline seconds the raw rates give by `duration`
    return Warp(tuple(float(r) for r in m * (duration / covered)))
