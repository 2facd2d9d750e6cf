"""Which episodes to label next (`arm queue`, `arm label --model`'s order): informativeness from one model pass.

A person's labels are the real cost of ARM on a new robot, so the labels asked for first should be the
ones the model would learn the most from: where it is unsure, where its views of the same second
disagree, where it contradicts what a person said, and where it predicts the rare class, a regression.

Per interval (tick i, tick i+1], from the MIMO annotation (what `arm annotate` and the labeller show)
and every window of the live node's causal path (each window of <= `window` valid ticks ending at a
tick, all of them in one batched pass; an interval lies in up to window - 1 of them):

- entropy   H(p) / log 3 of the MIMO interval head: 0 sure, 1 uniform;
- windows   the overlapping windows' disagreement about the same interval: H(mean p) - mean H(p) over
            every window that holds it (MIMO's own included; the Jensen-Shannon divergence of the
            views), / log 3;
- causal    the total variation distance between the causal output (the newest interval of the window
            ending at it: what the live node publishes) and the MIMO output, in [0, 1];
- uncertainty = max(entropy, windows, causal): the strongest doubt, which orders intervals inside an
            episode (`EpisodeRank.uncertain_first`);
- sure      every view (MIMO, causal, each window) names the same class with probability >= `sure`
            (default 0.9): the intervals `arm label` accepts with one key.

Per episode, over the intervals still to label (labelable, not labelled by a person), each term in [0, 1]:

- fall      the largest MIMO p(regress): the progress curve falls there, and a predicted regression is
            the rare class the loop learns worst;
- success   |person's success flag - the model's final completion|, when a person's labels file gives
            the flag (0 without one: the model's own flag is no evidence against itself), the completion
            rescaled so that the task's success threshold reads 0.5;
- entropy, windows, causal: (mean + max) / 2 of the interval values, so both an episode the model is
            unsure of throughout and one second it cannot decide count.

    score = 2 * fall + 2 * success + entropy + windows + causal + 2 * novel        (0 .. 9)

The rare, decisive signals weigh double. `novel` is what one pass cannot see alone: how unlike the
episode is to those a person labelled and to those ahead of it in the queue. Each episode's `track`
is its joint state at TRACK_POINTS moments evenly spread over its valid ticks (so a slower
operator's episode lies near a faster one's), each joint over its spread in the episodes ranked;
`order` picks greedily: the next episode is the highest score with novel = its distance to the
nearest labelled or already picked track, over the largest such distance when the first is known
(1 for the first pick when nothing is labelled: nothing like it is). Scored one by one, the top of
the queue was a run of one kind (on the moved rig, 7 of the first 10 picks were misses,
docs/training.md); with novel, a batch spans what the robot did. The reason printed is the largest
weighted term in words. Episodes a person labelled completely are `done`: `order` puts them last
(score 0), `arm queue` leaves them out.
"""
from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from arm_ros.core.errors import ArmError
from arm_ros.core.labels import EpisodeLabels, candidate_paths, labels_task, load_labels
from arm_ros.core.presets import Preset
from arm_ros.core.progress import final_completion, progress_before
from arm_ros.core.sampling import Sampling
from arm_ros.core.tasks import TaskChoice
from arm_ros.core.time import NS
from arm_ros.io.discover import bag_name, bag_task
from arm_ros.pipeline.annotate import AnnotateOptions, EncodedEpisode, annotate_episodes
from arm_ros.pipeline.annotation import EpisodeAnnotation
from arm_ros.pipeline.cache import read_encoded
from arm_ros.pipeline.engine import Engine, _valid_runs

SURE = 0.9  # every view of an interval at least this sure of one class: accepted with one key
WEIGHTS = {"fall": 2.0, "success": 2.0, "entropy": 1.0, "windows": 1.0, "causal": 1.0, "novel": 2.0}
TRACK_POINTS = 16  # joint states per episode's track: enough for each stage of a task to show
BATCH = 256  # windows per forward pass
LOG3 = math.log(3.0)


@dataclass(frozen=True)
class HumanLabels:
    """What a person gave so far: a label or None per interval, and the success flag (None: no file)."""

    labels: Sequence[int | None]
    success: bool | None


@dataclass(frozen=True)
class IntervalSignals:
    """Per interval (N-1,), NaN where an interval touches an invalid tick (sure is False there)."""

    entropy: np.ndarray
    windows: np.ndarray
    causal: np.ndarray
    p_regress: np.ndarray
    sure: np.ndarray  # bool

    @property
    def uncertainty(self) -> np.ndarray:
        return np.fmax(np.fmax(self.entropy, self.windows), self.causal)


@dataclass(frozen=True)
class EpisodeRank:
    """One episode's place in the queue: its score, the weighted terms it is the sum of, the reason in
    words, the interval signals, and the MIMO annotation they came from (the labeller's suggestions)."""

    bag: Path
    name: str
    score: float
    terms: dict[str, float]
    reason: str
    done: bool  # a person labelled every labelable interval
    intervals: IntervalSignals
    annotation: EpisodeAnnotation
    track: np.ndarray  # (TRACK_POINTS, D) joint states over the episode (`state_track`)
    labelled: bool  # a person labelled at least one interval: what `order`'s novel term measures from

    def uncertain_first(self, labelled: Sequence[int | None] | None = None) -> list[int]:
        """The intervals with a prediction, most uncertain first (ties: in time order), leaving out
        those labelled in `labelled`: where a person's second is worth the most."""
        u = self.intervals.uncertainty
        keep = [int(i) for i in np.flatnonzero(np.isfinite(u)) if labelled is None or labelled[i] is None]
        return sorted(keep, key=lambda i: (-u[i], i))

    def as_json(self) -> dict:
        """The ranking of `arm queue --json`: score, terms, reason and per-interval uncertainty."""
        return {"bag": str(self.bag), "episode": self.name, "score": round(self.score, 4), "done": self.done,
                "reason": self.reason, "terms": {k: round(v, 4) for k, v in self.terms.items()},
                "uncertainty": [None if not np.isfinite(v) else round(float(v), 4) for v in self.intervals.uncertainty],
                "sure": self.intervals.sure.tolist(), "suggested": self.suggested(),
                "uncertain_first": self.uncertain_first()}

    def suggested(self) -> list[int | None]:
        """The MIMO head's label per interval (-1 regress, 0 stagnant, 1 progress; None without a
        prediction): what `arm label --model` shows and its `a` key accepts where the interval is sure."""
        known = ~np.isnan(self.annotation.probs[1:]).any(1)
        return [int(v) if k else None for v, k in zip(self.annotation.advantage[1:], known)]


def _entropy(p: np.ndarray) -> np.ndarray:
    """Normalised entropy H(p) / log 3 along the last axis."""
    q = np.clip(p, 1e-12, 1.0)
    return -(p * np.log(q)).sum(-1) / LOG3


def _windows(valid: np.ndarray, window: int) -> list[tuple[int, int]]:
    """(first tick, length) of the causal window ending at each valid tick: the last <= `window` valid
    ticks, a gap starting afresh (CausalScorer's rule)."""
    starts = [(max(a, t - window + 1), t) for a, b in _valid_runs(valid) for t in range(a, b)]
    return [(s, t - s + 1) for s, t in starts]


@dataclass
class WindowViews:
    """Over every causal window holding each interval (N-1 rows): the sum of p, of H(p), how many, the
    lowest p of each class; and the causal output itself (the newest interval of the window ending at it)."""

    causal: np.ndarray
    total: np.ndarray
    entropy: np.ndarray
    count: np.ndarray
    lowest: np.ndarray

    @classmethod
    def empty(cls, intervals: int) -> WindowViews:
        return cls(np.full((intervals, 3), np.nan), np.zeros((intervals, 3)), np.zeros(intervals),
                   np.zeros(intervals), np.ones((intervals, 3)))

    def add(self, span: slice, p: np.ndarray) -> None:
        self.total[span] += p
        self.entropy[span] += _entropy(p)
        self.count[span] += 1
        self.lowest[span] = np.minimum(self.lowest[span], p)


def window_views(engine: Engine, episode: EncodedEpisode, mimo: EpisodeAnnotation) -> WindowViews:
    """Every causal window of the episode through the model, batched (windows of one length share a pass);
    a model with `progress_input` sees the progress before each window accumulated from `mimo`'s intervals."""
    steps = episode.steps
    info = engine.task_of(episode.task)
    task = info.index
    before = progress_before(mimo.probs[1:], info.ref_steps, info.regress_fraction, info.steps.of(steps.state, steps.valid))
    views = WindowViews.empty(len(steps) - 1)
    by_length: dict[int, list[int]] = {}
    for s, length in _windows(steps.valid, engine.cfg.window):
        if length > 1:
            by_length.setdefault(length, []).append(s)
    for length, starts in by_length.items():
        for k in range(0, len(starts), BATCH):
            chunk = starts[k:k + BATCH]
            idx = np.array(chunk)[:, None] + np.arange(length)
            probs, _ = engine.forward(episode.features[idx], steps.state[idx], task, before[chunk])
            for s, p in zip(chunk, probs.astype(np.float64)):
                views.add(slice(s, s + length - 1), p)
                views.causal[s + length - 2] = p[-1]
    return views


def interval_signals(engine: Engine, episode: EncodedEpisode, mimo: EpisodeAnnotation,
                     sure: float = SURE) -> IntervalSignals:
    """The per-interval signals of the module docstring, from the MIMO annotation and the causal windows."""
    p = mimo.probs[1:].astype(np.float64)
    views = window_views(engine, episode, mimo)
    known = ~np.isnan(p).any(1) & ~np.isnan(views.causal).any(1)
    for i in np.flatnonzero(known):  # MIMO's own window is one more view
        views.add(slice(i, i + 1), p[i][None])
    nan = np.where(known, 1.0, np.nan)
    with np.errstate(invalid="ignore", divide="ignore"):
        windows = np.clip(_entropy(views.total / views.count[:, None]) - views.entropy / views.count, 0.0, 1.0)
    cls = np.where(known, np.nan_to_num(p).argmax(1), 0)
    sure_ = known & (views.lowest[np.arange(len(p)), cls] >= sure)
    return IntervalSignals(_entropy(np.nan_to_num(p)) * nan, windows * nan,
                           0.5 * np.abs(np.nan_to_num(views.causal) - np.nan_to_num(p)).sum(1) * nan,
                           p[:, 0] * nan, sure_)


def state_track(state: np.ndarray, valid: np.ndarray, points: int = TRACK_POINTS) -> np.ndarray:
    """(points, D): the valid ticks' states interpolated at `points` moments evenly spread from the first
    valid tick to the last, what the robot did whatever its speed."""
    s = np.asarray(state, dtype=np.float64)[np.asarray(valid, bool)]
    t, at = np.linspace(0.0, 1.0, len(s)), np.linspace(0.0, 1.0, points)
    return np.stack([np.interp(at, t, s[:, j]) for j in range(s.shape[1])], axis=1)


def _spread(values: np.ndarray) -> float:
    """(mean + max) / 2 of the finite values; 0 without any."""
    v = values[np.isfinite(values)]
    return float((v.mean() + v.max()) / 2) if len(v) else 0.0


def _peak(values: np.ndarray) -> int:
    """The index of the largest finite value (the first of ties); -1 without any."""
    return int(np.nanargmax(values)) if np.isfinite(values).any() else -1


def score_episode(engine: Engine, bag: Path, episode: EncodedEpisode, human: HumanLabels | None = None,
                  sure: float = SURE, mimo: EpisodeAnnotation | None = None) -> EpisodeRank:
    """One model pass over one episode (MIMO through `annotate_episodes`, unless `mimo` is that annotation
    already, plus its causal windows) -> its rank: the terms and score of the module docstring over the
    intervals a person has not labelled."""
    if mimo is None:
        (mimo,) = annotate_episodes(engine, [episode], AnnotateOptions(mode="mimo"))
    signals = interval_signals(engine, episode, mimo, sure)
    steps = episode.steps
    labelable = steps.valid[:-1] & steps.valid[1:]
    given = np.array([v is not None for v in human.labels], bool) if human else np.zeros(len(labelable), bool)
    if len(given) != len(labelable):
        raise ArmError(f"{bag}: a person's labels for {len(given)} intervals, the bag has {len(labelable)}")
    todo = labelable & ~given
    done = not todo.any()
    masked = {k: np.where(todo, getattr(signals, k), np.nan) for k in ("entropy", "windows", "causal", "p_regress")}
    final = _final_completion(mimo)
    raw = {"fall": float(np.nanmax(masked["p_regress"], initial=0.0)),
           "success": 0.0 if done or human is None or human.success is None else abs(float(human.success) - final),
           **{k: 0.0 if done else _spread(masked[k]) for k in ("entropy", "windows", "causal")}}
    terms = {k: WEIGHTS[k] * v for k, v in raw.items()}
    t_s = (steps.tick_ns - steps.tick_ns[0]) / NS
    reason = "labelled by a person" if done else _reason(terms, raw, masked, mimo, t_s, human)
    return EpisodeRank(Path(bag), episode.name, 0.0 if done else sum(terms.values()), terms, reason, done,
                       signals, mimo, state_track(steps.state, steps.valid), bool(given.any()))


def _last_completion(a: EpisodeAnnotation) -> float:
    """The model's completion at the last valid tick (core.progress.final_completion; 0 without one)."""
    final = final_completion(a.completion)
    return 0.0 if final is None else final


def _final_completion(a: EpisodeAnnotation) -> float:
    """`_last_completion` rescaled piecewise linearly so that the task's success threshold reads 0.5, as
    a value to hold against the person's flag (0 or 1)."""
    c, t = _last_completion(a), a.decision_threshold
    return 0.5 * c / t if c < t else 0.5 + 0.5 * (c - t) / max(1 - t, 1e-9)


def _reason(terms: dict[str, float], raw: dict[str, float], masked: dict[str, np.ndarray], mimo: EpisodeAnnotation,
            t_s: np.ndarray, human: HumanLabels | None) -> str:
    """The largest weighted term in words, with the second it is about."""
    key = max(terms, key=lambda k: terms[k])
    if key == "success":
        said = "successful" if human and human.success else "failed"
        return (f"labelled {said} but final completion {_last_completion(mimo):.2f} (success from "
                f"{mimo.decision_threshold:.2f})")
    values = masked["p_regress" if key == "fall" else key]
    i = _peak(values)
    if i < 0:
        return "nothing to go on"
    at = f"{t_s[i]:.0f} s"
    if key == "fall":
        return (f"falls at {at} (p regress {values[i]:.2f}, progress {mimo.progress[i]:.2f} -> "
                f"{mimo.progress[i + 1]:.2f})")
    if key == "entropy":
        return f"interval head unsure: mean entropy {np.nanmean(values):.2f} (max {values[i]:.2f} at {at})"
    if key == "windows":
        return f"overlapping windows disagree: {values[i]:.2f} at {at} (mean {np.nanmean(values):.2f})"
    return f"causal and MIMO disagree: {values[i]:.2f} at {at} (mean {np.nanmean(values):.2f})"


def human_labels(bag: Path, intervals: int | None = None) -> HumanLabels | None:
    """A person's labels of `bag` (the first `.labels.json` beside it whose source is human), else None;
    a file of another length than `intervals` is refused in one line."""
    for path in candidate_paths(bag):
        if path.name.endswith(".labels.json"):
            found: EpisodeLabels = load_labels(path)
            if found.source != "human":
                continue
            if intervals is not None and len(found.labels) != intervals:
                raise ArmError(f"{path}: {len(found.labels)} labelled intervals, the bag has {intervals} at this "
                               "sampling (labels made with other settings? pass the same --preset/--rate-hz)")
            return HumanLabels([None if v == EpisodeLabels.UNLABELLED else int(v) for v in found.labels],
                               found.success)
    return None


def order(ranks: Sequence[EpisodeRank]) -> list[EpisodeRank]:
    """Most informative first, picked greedily with the novel term (module docstring), each rank's score,
    terms and reason as of its pick; episodes a person labelled completely last, in their given order.
    The scores come out non-increasing: a pick only brings the others' nearest track closer, and the
    scale of novel stays fixed."""
    left = [i for i, r in enumerate(ranks) if not r.done]
    if not left:
        return list(ranks)
    tracks = np.stack([r.track for r in ranks])  # (episodes, TRACK_POINTS, D)
    spread = tracks.std(axis=(0, 1))  # per joint, over every episode and moment: each joint in its own units
    tracks = (tracks / np.where(spread > 1e-9, spread, 1.0)).reshape(len(ranks), -1)
    nearest = np.full(len(ranks), np.inf)  # distance to the nearest labelled or picked track
    near = np.full(len(ranks), -1)  # and which episode that is
    for i in (i for i, r in enumerate(ranks) if r.labelled):
        _closer(tracks, i, nearest, near)
    picked, far = [], 0.0
    while left:
        d = nearest[left]
        far = far or d[np.isfinite(d)].max(initial=0.0)  # fixed at its first value: the scale of novel
        novel = np.minimum(d / far, 1.0) if far > 0 else np.where(np.isfinite(d), 0.0, 1.0)
        value = [ranks[i].score + WEIGHTS["novel"] * v for i, v in zip(left, novel)]
        k = int(np.argmax(value))  # the first of ties: the given order
        i = left.pop(k)
        picked.append(_with_novel(ranks[i], float(novel[k]), ranks[near[i]].name if near[i] >= 0 else ""))
        _closer(tracks, i, nearest, near)
    return picked + [replace(r, terms={**r.terms, "novel": 0.0}) for r in ranks if r.done]


def _closer(tracks: np.ndarray, i: int, nearest: np.ndarray, near: np.ndarray) -> None:
    """Track i is labelled or picked: every episode's nearest distance (and which track it is) takes it in."""
    d = np.sqrt(((tracks - tracks[i]) ** 2).mean(1))
    closer = d < nearest
    nearest[closer], near[closer] = d[closer], i


def _with_novel(r: EpisodeRank, novel: float, near: str) -> EpisodeRank:
    """The rank with its novel term added to the score, and as the reason where it is the largest term
    and there is an episode it is unlike."""
    terms = {**r.terms, "novel": WEIGHTS["novel"] * novel}
    reason = r.reason
    if near and terms["novel"] > max(r.terms.values()):  # no nearest: the first pick, nothing labelled
        reason = f"unlike the episodes labelled or ahead in the queue (nearest: {near}, novel {novel:.2f})"
    return replace(r, score=r.score + terms["novel"], terms=terms, reason=reason)


def rank_bags(bags: Sequence[Path], engine: Engine, preset: Preset, sampling: Sampling, *,
              tasks: TaskChoice = TaskChoice(), cache_dir: Path | None = None, sure: float = SURE,
              progress: Callable[[Path], None] | None = None
              ) -> tuple[list[EpisodeRank], dict[str, str]]:
    """Rank every bag (`order`), each scored as its own task; returns the ranks and {bag: error} for the
    bags that could not be read (an ArmError of their own: corrupt, no valid tick, a bad labels file).
    `progress(bag)` is called after each bag (the caller's progress bar)."""
    ranks, failures = [], {}
    for bag in bags:
        try:
            steps, feats = read_encoded(bag, preset, engine.encoder, sampling, cache_dir=cache_dir)
            if len(steps) < 2 or not steps.valid.any():
                raise ArmError(f"{bag}: {int(steps.valid.sum())} valid of {len(steps)} ticks; nothing to rank")
            task = bag_task(bag, tasks, engine.cfg.tasks, labels_task(bag))
            episode = EncodedEpisode(bag_name(bag), steps, feats, task=task)
            ranks.append(score_episode(engine, bag, episode, human_labels(bag, len(steps) - 1), sure))
        except ArmError as exc:
            failures[str(bag)] = str(exc)
        if progress:
            progress(bag)
    return order(ranks), failures
