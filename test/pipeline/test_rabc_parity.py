"""`--rule rabc` is LeRobot's RA-BC exactly: checked against LeRobot's published formula (RABCWeights in
lerobot/utils/rabc.py, 0.4.3-0.5.x; lerobot/rewards/sarm/rabc.py from 0.6), recomputed here frame by frame
from a sarm_progress-style table, on hand-made curves and on the sample bags' own sarm_progress.parquet.
test_lerobot_parity.py runs LeRobot's own installed code instead; this recomputation stays because it runs
without the LeRobot environments (CI), on curves (falling, NaN progress) the sample bags do not have."""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from arm_ros.core import awbc
from arm_ros.core.resources import resolve_model
from arm_ros.pipeline.annotate import AnnotateOptions, annotate
from arm_ros.pipeline.engine import load_engine
from arm_ros.pipeline.weights import WeightOptions

BAGS = Path(__file__).resolve().parents[2] / "bags"


def lerobot_rabc(index, episode_index, progress, chunk_size, kappa=0.01, eps=1e-6, fallback=1.0) -> dict:
    """LeRobot's RA-BC weight of every frame, by its published definition: progress looked up by global
    index (NaN progress left out), the future frame index + chunk_size held at the episode's last index,
    delta statistics over every frame with both ends known (mean clipped at 0, std at eps), soft weight
    clip((delta - (mean - 2 std)) / (4 std + eps), 0, 1) on float32 deltas, 1 above kappa, 0 below 0,
    and fallback where the delta is unknown."""
    lookup = {int(i): float(p) for i, p in zip(index, progress) if not np.isnan(p)}
    episode_of = {int(i): int(e) for i, e in zip(index, episode_index)}
    end = {}
    for i, e in episode_of.items():
        end[e] = max(end.get(e, i + 1), i + 1)

    def delta(i: int) -> float:
        if i not in lookup:
            return np.nan
        future = min(i + chunk_size, end[episode_of[i]] - 1)
        return lookup[future] - lookup[i] if future in lookup else np.nan

    known = [delta(i) for i in lookup if not np.isnan(delta(i))]
    mean = max(float(np.mean(known)), 0.0) if known else 0.0
    std = max(float(np.std(known)), eps) if known else eps
    d = np.array([delta(int(i)) for i in index], dtype=np.float32)
    soft = np.clip((d - (mean - 2 * std)) / (4 * std + eps), 0.0, 1.0)
    w = np.zeros_like(d)
    w[d > kappa] = 1.0
    moderate = (d >= 0) & (d <= kappa)
    w[moderate] = soft[moderate]
    w[np.isnan(d)] = fallback
    return dict(zip(map(int, index), w.tolist()))


def ours(episodes: list[np.ndarray], chunk_size: int, kappa: float = 0.01) -> np.ndarray:
    """The project's path: per-episode deltas, dataset statistics, the one weight formula."""
    gains = [awbc.rule_gains(p, "rabc", chunk_size, float(np.mean([len(e) for e in episodes]))) for p in episodes]
    stats = awbc.statistics(gains, "rabc", chunk_size, 0.0)
    return awbc.weights(np.concatenate(gains), "rabc", stats, awbc.Thresholds(kappa=kappa))


def reference(episodes: list[np.ndarray], chunk_size: int, kappa: float = 0.01) -> np.ndarray:
    lengths = [len(e) for e in episodes]
    index = np.arange(sum(lengths))
    w = lerobot_rabc(index, np.repeat(np.arange(len(episodes)), lengths), np.concatenate(episodes), chunk_size, kappa)
    return np.array([w[i] for i in index], np.float32)


def curve(*pieces: np.ndarray) -> np.ndarray:
    return np.concatenate(pieces).astype(np.float32)


RISING = curve(np.linspace(0, 1, 240))
FALLING_THEN_FLAT = curve(np.linspace(0.8, 0.1, 200), np.full(100, 0.1))  # mean delta < 0: clipped to 0
WITH_A_DROP = curve(np.linspace(0, 0.7, 150), np.linspace(0.7, 0.15, 10), np.linspace(0.15, 1, 140), np.ones(40))
NOISY = curve(np.clip(np.cumsum(np.random.default_rng(3).normal(0.004, 0.01, 500)), 0, 1))


@pytest.mark.parametrize("episodes", [[RISING], [FALLING_THEN_FLAT], [WITH_A_DROP],
                                      [RISING, FALLING_THEN_FLAT, WITH_A_DROP, NOISY, RISING[:37]]],
                         ids=["rising", "falling-then-flat", "drop", "several-episodes"])
@pytest.mark.parametrize("chunk_size", [1, 32, 50])
def test_rabc_matches_lerobot_formula(episodes, chunk_size):
    theirs = reference(episodes, chunk_size)
    assert np.max(np.abs(ours(episodes, chunk_size) - theirs)) <= 1e-6


def test_clipping_and_raw_deltas_are_what_make_it_match():
    """The old rule differs from LeRobot's, so the parity test above can fail: without the clipped mean
    on a falling-then-flat curve (mean delta -0.07), and with L-scaled gains on episodes of unequal length."""
    theirs = reference([FALLING_THEN_FLAT], 32)
    d = awbc.deltas(FALLING_THEN_FLAT, 32)
    unclipped = awbc.GainStats("rabc", 32, None, 300.0, float(np.mean(d)), float(np.std(d)), len(d))
    assert np.max(np.abs(awbc.weights(d, "rabc", unclipped) - theirs)) > 0.3
    several = [RISING, FALLING_THEN_FLAT, WITH_A_DROP, NOISY, RISING[:37]]
    l_mean = float(np.mean([len(e) for e in several]))
    gains = [awbc.gains(p, 32, l_mean) for p in several]
    scaled = awbc.weights(np.concatenate(gains), "rabc", awbc.statistics(gains, "rabc", 32, l_mean))
    assert np.max(np.abs(scaled - reference(several, 32))) > 0.5


def test_unknown_progress_gets_the_fallback_weight():
    p = np.full(200, 0.5, np.float32)  # flat: its known deltas are 0 and weigh the soft weight, < 1
    p[[10, 100]] = np.nan
    theirs = reference([p, WITH_A_DROP], 32)
    mine = ours([p, WITH_A_DROP], 32)
    assert np.max(np.abs(mine - theirs)) <= 1e-6
    assert mine[10] == 1.0 and mine[100 - 32] == 1.0  # NaN here, or at t + H


@pytest.mark.parametrize("horizon", [32, 50])
def test_sample_bags_rabc_weights_match_lerobot(tmp_path, trossen, horizon):
    """The sample bags' sarm_progress.parquet, read back and weighted as LeRobot would, gives our weights."""
    bags = tmp_path / "bags"
    for b in sorted(p for p in BAGS.iterdir() if p.is_dir()):
        shutil.copytree(b, bags / b.name)
    out = tmp_path / "out"
    opts = AnnotateOptions(weights=WeightOptions(rule="rabc", horizon=horizon), plots=False, mcap=False)
    annotate([bags], out, load_engine(resolve_model(None)), trossen, opts, cache_dir=tmp_path / "cache")
    sarm = pq.read_table(out / "sarm_progress.parquet").to_pydict()
    theirs = lerobot_rabc(sarm["index"], sarm["episode_index"], np.array(sarm["progress_sparse"]), horizon)
    table = pq.read_table(out / "awbc_weights.parquet").to_pydict()
    mine = dict(zip(table["index"], table["weight"]))
    assert mine.keys() == theirs.keys() and len(mine) > 3000
    assert max(abs(mine[i] - theirs[i]) for i in mine) <= 1e-6
    assert 0 < np.mean(np.array(list(mine.values())) == 1) < 1  # the gate is exercised on real curves
