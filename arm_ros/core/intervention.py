"""DAgger intervention rules: when ARM's live output says the policy is failing.

A request is raised, with the rule that fired as its reason, when for `raise_ticks` consecutive
ticks (hysteresis) one of these holds:
- regress_k_of_n: at least k of the last n ticks were regressive;
- progress_drop:  progress fell at least `drop_delta` below its running maximum over the ticks
                  that were not complete (the live progress reads 1 while completion holds and
                  falls back to the accumulated one after: core.progress.RunningProgress);
- stagnant:       no progressive tick for `stagnant_s` seconds while not complete.
None holds at a tick whose completion probability reaches `completion_threshold`, and the stagnant
clock starts over there (waiting after the task is done is not a stall). Complete is that tick's
verdict, not a latch: a cube read as complete and then dropped, or one completion spike on a
knocked-over cube (both seen in the live DAgger rollouts, docs/dagger_experiment.md), no longer
silences the monitor for the rest of the rollout. It clears after `clear_ticks` consecutive ticks
where none holds. The same `InterventionRules` runs in the monitor node and in `arm monitor` over
annotated bags.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass

from arm_ros.core.time import NS

REQUEST, CLEAR, TAKEOVER_START, TAKEOVER_END = 0, 1, 2, 3  # InterventionEvent.KIND_*


@dataclass
class MonitorConfig:
    """Defaults tuned on the sim training episodes (`arm monitor data/sim_train ...`): every episode
    with a regression flagged, no request in clean ones; docs/dagger.md has the held-out figures."""

    regress_k: int = 2
    regress_n: int = 3
    drop_delta: float = 0.2
    stagnant_s: float = 10.0
    completion_threshold: float = 0.5
    raise_ticks: int = 2
    clear_ticks: int = 3


@dataclass
class Event:
    kind: int
    t_ns: int
    reason: str
    progress: float
    advantage: int


class InterventionRules:
    def __init__(self, cfg: MonitorConfig = MonitorConfig()) -> None:
        self.cfg = cfg
        self.reset()

    def reset(self) -> None:
        self.recent: deque[int] = deque(maxlen=self.cfg.regress_n)
        self.best = 0.0
        self.last_progressive_ns: int | None = None
        self.firing = 0
        self.quiet = 0
        self.active = False

    def evidence(self, t_ns: int, advantage: int, progress: float, completion: float) -> str | None:
        """The first rule that holds at this tick, or None."""
        self.recent.append(advantage)
        complete = completion >= self.cfg.completion_threshold
        if advantage > 0 or complete or self.last_progressive_ns is None:
            self.last_progressive_ns = t_ns
        if complete:
            return None
        self.best = max(self.best, progress)  # not the 1 of a complete tick: the live snap is withdrawn after it
        if sum(a < 0 for a in self.recent) >= self.cfg.regress_k:
            return "regress_k_of_n"
        if self.best - progress >= self.cfg.drop_delta:
            return "progress_drop"
        if (t_ns - self.last_progressive_ns) / NS >= self.cfg.stagnant_s:
            return "stagnant"
        return None

    def update(self, t_ns: int, advantage: int, progress: float, completion: float) -> Event | None:
        """Feed one ArmReward tick; return a request or clear event when the state changes."""
        reason = self.evidence(t_ns, advantage, progress, completion)
        if reason:
            self.firing, self.quiet = self.firing + 1, 0
        else:
            self.firing, self.quiet = 0, self.quiet + 1
        if not self.active and self.firing >= self.cfg.raise_ticks:
            self.active = True
            return Event(REQUEST, t_ns, reason, progress, advantage)
        if self.active and self.quiet >= self.cfg.clear_ticks:
            self.active = False
            return Event(CLEAR, t_ns, "", progress, advantage)
        return None
