"""The time warp: the script's clock runs unevenly within an episode, its length (the mean slowdown)
stays, and warp 1 is today's even clock, bit for bit (physics only, no renders)."""
import numpy as np
import pytest

from arm_ros.sim.record import EpisodeSpec, simulate
from arm_ros.sim.warp import Warp, draw_warp

# Recorded at HEAD 47b8a83, before the warp existed: seed 5's stall at slowdown 0.7, the dense
# progress every 50th control step (one per second).
STALL_5_TICKS = [0.0, 0.1605, 0.2769, 0.6208, 0.6238, 0.6294, 0.777, 0.85, 1.0, 1.0]


def test_warp_keeps_the_length_and_spans_its_range():
    for seed in range(20):
        w = draw_warp(seed, 3.0, 33.4)
        assert len(w.rates) == 34
        assert w(33.4) == pytest.approx(33.4)  # the timeline ends when the even one does
        rates = np.array(w.rates)
        assert rates.max() / rates.min() <= 9 + 1e-9
        assert rates.max() / rates.min() > 3  # over 34 seconds the spread is wide
        assert np.all(np.diff([w(t) for t in np.arange(0, 34, 0.02)]) > 0)  # time never stops or turns back
    assert draw_warp(3, 3.0, 10.0) == draw_warp(3, 3.0, 10.0)  # seeded
    assert draw_warp(3, 3.0, 10.0) != draw_warp(4, 3.0, 10.0)
    assert draw_warp(3, 1.0, 10.0) is None
    with pytest.raises(ValueError, match="warp must be >= 1"):
        draw_warp(3, 0.5, 10.0)
    assert Warp((2.0, 0.5))(1.5) == pytest.approx(2.25)


def test_warp_one_is_the_even_clock_of_before():
    sim = simulate(EpisodeSpec(name="x", seed=5, variant="stall", slowdown=0.7))
    assert sim.warp is None and sim.n_steps == 491  # 492 steps with the last
    assert np.asarray(sim.progress[::50], float).round(4).tolist() == STALL_5_TICKS


def test_warped_episode_is_the_same_script_on_an_uneven_clock():
    """A miss (the cube stays put, so the script depends on time alone) at warp 3: the same length,
    and each commanded grip-site target is the even episode's at the warped time."""
    even = simulate(EpisodeSpec(name="e", seed=3, variant="miss", slowdown=1.2))
    warped = simulate(EpisodeSpec(name="w", seed=3, variant="miss", slowdown=1.2, warp=3.0))
    assert warped.n_steps == even.n_steps
    dt = even.dt
    right_even = np.array(even.rows["command"])[:, 10:13]  # the right arm's target position
    right_warped = np.array(warped.rows["command"])[:, 10:13]
    t_even = np.arange(len(right_even)) * dt
    timeline = np.array([warped.warp(s * dt) for s in range(len(right_warped))])
    expected = np.stack([np.interp(timeline, t_even, right_even[:, i]) for i in range(3)], 1)
    assert np.abs(right_warped - expected).max() < 0.005
    assert np.abs(right_warped - right_even).max() > 0.03  # and it is not the even episode
    rates = np.array(warped.warp.rates)
    assert rates.max() / rates.min() > 2  # 11 seconds: the fastest runs over twice the slowest
