"""What `arm label` serves: per bag, the 1 Hz steps the model sees, the labels so far and the model's suggestions.

Frames come from the one sampler (`pipeline.cache.read_steps` with the preset's Sampling, at the
encoder's image size), so a label typed for interval i is about exactly the two ticks the model is
trained on, and the file's `tick_ns` are the sampler's ticks, which `arm train` checks. Labels are
written with `core.labels.write_labels` (source "human") to `<bag>.labels.json` beside the bag,
where `labels_path()` finds them; the bag itself is only read. The file names the episode's task
instruction when one is known (`arm label --task`/`--task-map`, the file's own, the bag's metadata.yaml,
or the model's only task: core.tasks), and the model's suggestions are scored as that task.

With a model the episodes are served in `arm queue`'s order (pipeline.queue: the most informative
first, those a person labelled completely last), and each suggestion carries the intervals'
uncertainty, the uncertain-first order and which intervals every view of the model is sure of, which
the page accepts with one key.

Each episode's revision is the sha256 of its labels file ("absent" without one): a save names the
revision it changed and is refused with the current labels when the file moved on since (another tab,
or another program writing the file), so nobody's labels are silently lost. Locks are per episode: a
save never waits behind a frame request re-decoding an evicted bag.
"""
from __future__ import annotations

import hashlib
import logging
import threading
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from tqdm import tqdm

from arm_ros.core.errors import ArmError
from arm_ros.core.images import encode_png
from arm_ros.core.labels import EpisodeLabels, labels_task, load_labels, write_labels
from arm_ros.core.presets import CAMERAS, Preset
from arm_ros.core.sampling import Sampling
from arm_ros.core.time import NS
from arm_ros.core.tasks import TaskChoice
from arm_ros.io.discover import bag_name, bag_task, find_bags
from arm_ros.pipeline.annotation import EpisodeAnnotation
from arm_ros.pipeline.cache import EpisodeSteps, encode_cached, read_steps

if TYPE_CHECKING:  # torch is imported only when a model is given
    from arm_ros.pipeline.engine import Engine
    from arm_ros.pipeline.queue import EpisodeRank

log = logging.getLogger("arm_ros.labeler")

DEFAULT_IMAGE_SIZE = (96, 72)  # `arm train`'s cnn input size: what a model trained on these labels sees
MODES = ("mimo", "causal")
ABSENT = "absent"  # the revision of an episode without a labels file
STEPS_IN_MEMORY = 3  # decoded episodes kept for serving frames; others are re-read from the step cache


def labels_dest(bag: Path) -> Path:
    """Where the labels of `bag` go: `<bag>.labels.json` beside it, the first place `labels_path()` looks."""
    stem = bag.with_suffix("") if bag.suffix == ".mcap" else bag
    return stem.parent / f"{stem.name}.labels.json"


@dataclass
class LabelEpisode:
    """One bag being labelled: its ticks and state (small, kept), its labels, the model's suggestions."""

    bag: Path
    name: str
    dest: Path
    key: str  # the step cache key: frames are re-read from the cache by it
    tick_ns: np.ndarray  # (N,) int64, the sampler's ticks
    valid: np.ndarray  # (N,) bool
    state: np.ndarray  # (N, 14) float32
    warnings: list[str]
    labels: list[int | None]  # (N-1,) per interval (tick i, tick i+1]
    success: bool
    suggestion: EpisodeAnnotation | None = None  # the model's outputs, when a model is given
    task: str | None = None  # the instruction written with the labels (core.tasks); None: none known
    rank: EpisodeRank | None = None  # its place in `arm queue`'s order, when a model is given

    @property
    def labelable(self) -> np.ndarray:
        """Intervals whose both ticks are valid; training ignores the others, so the page locks them."""
        return self.valid[:-1] & self.valid[1:]

    def labelled(self) -> int:
        return sum(v is not None for v in self.labels)


def revision(path: Path) -> str:
    """A labels file's revision: the sha256 of its bytes, so a change by any program is seen."""
    try:
        return hashlib.sha256(path.read_bytes()).hexdigest()
    except FileNotFoundError:
        return ABSENT


class Conflict(Exception):
    """A save against a revision that is not the file's: the caller gets the labels the file holds now."""

    def __init__(self, why: str, labels: list[int | None], success: bool, etag: str) -> None:
        super().__init__(why)
        self.labels, self.success, self.etag = labels, success, etag


def _on_disk(episode: LabelEpisode) -> tuple[list[int | None], bool, str]:
    """The labels, success and revision of the episode's labels file as it is now (a fresh episode's when
    there is none), after checking the file is a person's labels of these ticks."""
    for _ in range(3):  # read again if another program replaced the file while it was being read
        etag = revision(episode.dest)
        if etag == ABSENT:
            return [None] * len(episode.labels), _first_success(episode), ABSENT
        old: EpisodeLabels = load_labels(episode.dest)
        if old.source != "human":
            raise ArmError(f"{episode.dest}: holds {old.source!r} labels, not a person's; move it away to label "
                           "this bag by hand")
        if len(old.tick_ns) != len(episode.tick_ns) or (old.tick_ns != episode.tick_ns).any():
            raise ArmError(f"{episode.dest}: tick times do not match the bag's {len(episode.tick_ns)} ticks "
                           "(labels made with other sampling settings? pass the same --preset/--rate-hz/--max-age)")
        if revision(episode.dest) == etag:
            return [None if v == EpisodeLabels.UNLABELLED else int(v) for v in old.labels], old.success, etag
    raise ArmError(f"{episode.dest}: changes faster than it can be read; stop the other program writing it")


def _first_success(episode: LabelEpisode) -> bool:
    """The success flag before anyone labelled: the model's, when it gave suggestions."""
    return bool(episode.suggestion.success) if episode.suggestion is not None else False


def _resume(episode: LabelEpisode) -> None:
    """Take the labels and success of an existing `<bag>.labels.json`, after checking it is ours to extend."""
    episode.labels, episode.success, etag = _on_disk(episode)
    if etag != ABSENT and load_labels(episode.dest).progress is not None:
        log.warning("%s: has a progress array, which saving from the labelling page will drop", episode.dest)


def _valid_label(v: object) -> bool:
    """Exactly the JSON integers -1, 0, 1 or null: not 1.0, -0.0 or true (which Python equates with them)."""
    return v is None or (type(v) is int and v in (-1, 0, 1))


class LabelSession:
    """The bags of one `arm label` run; thread-safe where the web server calls it from its worker threads."""

    def __init__(self, episodes: list[LabelEpisode], preset: Preset, sampling: Sampling,
                 image_size: tuple[int, int], cache_dir: Path | None, model_id: str | None = None) -> None:
        self.episodes, self.preset, self.sampling = episodes, preset, sampling
        self.image_size, self.cache_dir, self.model_id = image_size, cache_dir, model_id
        self._steps: OrderedDict[int, EpisodeSteps] = OrderedDict()
        self._lock = threading.Lock()  # held only for a moment: _steps and _locks, never across disk or decoding
        self._locks: dict[tuple[str, int], threading.Lock] = {}

    @classmethod
    def open(cls, paths: Sequence[str | Path], preset: Preset, sampling: Sampling, *,
             image_size: tuple[int, int] = DEFAULT_IMAGE_SIZE, cache_dir: Path | None = None,
             engine: Engine | None = None, mode: str = "mimo", tasks: TaskChoice = TaskChoice(),
             sure: float = 0.9) -> LabelSession:
        """Decode every bag (with a progress bar), run the model over it if given, and resume its labels;
        with a model, rank the episodes as `arm queue` does (an interval is sure at `sure`)."""
        if mode not in MODES:
            raise ArmError(f"mode must be one of {MODES}, got {mode!r}")
        bags = find_bags(paths)
        if not bags:
            raise ArmError(f"no bags found in {' '.join(map(str, paths))}")
        dests = [labels_dest(b) for b in bags]
        if len(set(dests)) != len(dests):
            raise ArmError("a bag is given twice (its labels file would be written twice)")
        if engine is not None:
            image_size = engine.cfg.image_size
        session = cls([], preset, sampling, tuple(image_size), cache_dir, engine.model_id if engine else None)
        for bag in tqdm(bags, desc="decoding", unit="bag"):
            session.episodes.append(session._load(bag, engine, mode, tasks, sure))
        if engine is not None:
            session._queue_order()
        return session

    def _queue_order(self) -> None:
        """Put the episodes in `arm queue`'s order (the decoded steps kept follow their episodes)."""
        from arm_ros.pipeline.queue import order

        ranked = order([e.rank for e in self.episodes])  # each rank as of its pick (with its novel term)
        old = {e.bag: i for i, e in enumerate(self.episodes)}  # a bag is given once (`open` checks)
        moved = [old[r.bag] for r in ranked]
        self.episodes = [self.episodes[i] for i in moved]
        for episode, r in zip(self.episodes, ranked):
            episode.rank = r
        self._steps = OrderedDict((moved.index(i), steps) for i, steps in self._steps.items())

    def _load(self, bag: Path, engine: Engine | None, mode: str, tasks: TaskChoice, sure: float) -> LabelEpisode:
        steps = read_steps(bag, self.preset, self.image_size, self.sampling, cache_dir=self.cache_dir)
        if len(steps) < 2:
            raise ArmError(f"{bag}: {len(steps)} tick(s) at {self.sampling.rate_hz:g} Hz; nothing to label")
        if not steps.valid.any():
            raise ArmError(f"{bag}: no valid tick ({steps.warnings[0] if steps.warnings else 'empty'})")
        task = bag_task(bag, tasks, engine.cfg.tasks if engine else (), labels_task(bag), required=engine is not None)
        suggestion = predict(engine, steps, mode, self.cache_dir, task) if engine is not None else None
        episode = LabelEpisode(bag, bag_name(bag), labels_dest(bag), steps.key, steps.tick_ns, steps.valid,
                               steps.state, list(steps.warnings), [None] * (len(steps) - 1),
                               bool(suggestion.success) if suggestion is not None else False, suggestion, task)
        _resume(episode)
        if engine is not None:
            episode.rank = rank(engine, episode, steps, self.cache_dir, sure, suggestion if mode == "mimo" else None)
        self._remember(len(self.episodes), steps)
        return episode

    def _remember(self, index: int, steps: EpisodeSteps) -> None:
        self._steps[index] = steps
        self._steps.move_to_end(index)
        while len(self._steps) > STEPS_IN_MEMORY:
            self._steps.popitem(last=False)

    def episode(self, index: int) -> LabelEpisode:
        if not 0 <= index < len(self.episodes):
            raise KeyError(index)
        return self.episodes[index]

    def _lock_of(self, what: str, index: int) -> threading.Lock:
        """The lock of one episode's loading ("load") or saving ("save"): other episodes and the other
        kind of request go on meanwhile."""
        with self._lock:
            return self._locks.setdefault((what, index), threading.Lock())

    def _steps_of(self, index: int) -> EpisodeSteps:
        """The episode's decoded steps: from memory, else re-read (the step cache, or the bag) outside the
        session's lock, once however many frame requests ask for it meanwhile."""
        with self._lock:
            steps = self._steps.get(index)
        if steps is None:
            with self._lock_of("load", index):
                with self._lock:
                    steps = self._steps.get(index)
                if steps is None:
                    episode = self.episodes[index]
                    steps = read_steps(episode.bag, self.preset, self.image_size, self.sampling,
                                       cache_dir=self.cache_dir)
        with self._lock:
            self._remember(index, steps)
        return steps

    def frame_png(self, index: int, tick: int, camera: str) -> bytes:
        """One camera frame of one tick, exactly as the encoder gets it, as PNG (lossless)."""
        episode = self.episode(index)
        if camera not in CAMERAS or not 0 <= tick < len(episode.tick_ns):
            raise KeyError((tick, camera))
        return encode_png(self._steps_of(index).images[tick, CAMERAS.index(camera)])

    def current(self, index: int) -> tuple[list[int | None], bool, str]:
        """The episode's labels, success and revision as its file holds them now (another program may
        have written it since); remembered for the episode list."""
        episode = self.episode(index)
        with self._lock_of("save", index):
            episode.labels, episode.success, etag = _on_disk(episode)
        return episode.labels, episode.success, etag

    def save(self, index: int, labels: object, success: object, if_match: str | None) -> tuple[LabelEpisode, str]:
        """Validate what the page sent and write it atomically if the file is still at revision `if_match`;
        returns the episode and its new revision. ValueError or TypeError says what is wrong with the
        labels, Conflict what the file holds instead."""
        episode = self.episode(index)
        if not isinstance(success, bool) or not isinstance(labels, list):
            raise TypeError("expected {\"labels\": [-1|0|1|null, ...], \"success\": true|false}")
        if len(labels) != len(episode.labels):
            raise ValueError(f"{len(labels)} labels for {len(episode.labels)} intervals")
        if not all(map(_valid_label, labels)):
            raise ValueError("labels must be -1, 0, 1 or null (JSON integers)")
        locked = [i for i, v in enumerate(labels) if v is not None and not episode.labelable[i]]
        if locked:
            raise ValueError(f"intervals {locked} touch a skipped tick and cannot be labelled")
        with self._lock_of("save", index):
            theirs, their_success, etag = _on_disk(episode)
            if if_match != etag:
                why = ("no If-Match: say which revision of the labels this save changes" if if_match is None else
                       f"{episode.dest} changed since it was loaded (another tab or program saved it)")
                raise Conflict(why, theirs, their_success, etag)
            write_labels(episode.dest, episode.name, episode.tick_ns, labels, success, "human", task=episode.task)
            episode.labels, episode.success = list(labels), success
            return episode, revision(episode.dest)


def predict(engine: Engine, steps: EpisodeSteps, mode: str, cache_dir: Path | None,
            task: str | None = None) -> EpisodeAnnotation:
    """The model's outputs for one bag, scored as `task`, through `arm annotate`'s own `annotate_episodes`."""
    from arm_ros.pipeline.annotate import AnnotateOptions, EncodedEpisode, annotate_episodes  # torch: with a model

    feats = encode_cached(engine.encoder, steps.images, steps.key, cache_dir)
    (annotation,) = annotate_episodes(engine, [EncodedEpisode(steps.name, steps, feats, task=task)],
                                      AnnotateOptions(mode=mode))
    return annotation


def rank(engine: Engine, episode: LabelEpisode, steps: EpisodeSteps, cache_dir: Path | None, sure: float,
         mimo: EpisodeAnnotation | None) -> EpisodeRank:
    """The episode's place in `arm queue`'s order, given the labels and success flag its file holds
    (none without a file: the flag shown then is the model's own, no evidence against it)."""
    from arm_ros.pipeline.annotate import EncodedEpisode
    from arm_ros.pipeline.queue import HumanLabels, score_episode

    feats = encode_cached(engine.encoder, steps.images, steps.key, cache_dir)
    human = HumanLabels(episode.labels, episode.success if episode.dest.is_file() else None)
    return score_episode(engine, episode.bag, EncodedEpisode(steps.name, steps, feats, task=episode.task), human,
                         sure, mimo)


def _finite(values: np.ndarray, digits: int = 4) -> list:
    """A float array as JSON: rounded, None where NaN (JSON has no NaN)."""
    return [None if not np.isfinite(v) else round(float(v), digits) for v in np.asarray(values, np.float64).ravel()]


def joint_names(preset: Preset) -> list[str]:
    """The 14 state dimensions by arm and joint, for the plot's legend."""
    names = []
    for arm, source in zip(("left", "right"), preset.state):
        names += [f"{arm} {n}" for n in (source.names or [f"joint {i}" for i in source.indices])]
    return names


def suggestion_json(episode: LabelEpisode) -> dict | None:
    """The model's interval labels (argmax) with their confidence, completion and progress, and from its
    rank each interval's uncertainty, the uncertain-first order and which it is sure of, for the page."""
    ann = episode.suggestion
    if ann is None:
        return None
    probs = ann.probs[1:]
    known = ~np.isnan(probs).any(1)
    body = {"labels": [int(p.argmax()) - 1 if ok else None for p, ok in zip(probs, known)],
            "confidence": [round(float(p.max()), 4) if ok else None for p, ok in zip(probs, known)],
            "probs": [_finite(p) if ok else None for p, ok in zip(probs, known)],
            "completion": _finite(ann.completion), "progress": _finite(ann.progress),
            "success": bool(ann.success)}
    if episode.rank is not None:
        body |= {"uncertainty": _finite(episode.rank.intervals.uncertainty), "order": episode.rank.uncertain_first(),
                 "sure": (episode.rank.intervals.sure & known).tolist()}
    return body


def summary_json(session: LabelSession) -> list[dict]:
    """The episode list, in the session's order (with a model: `arm queue`'s), with each score and reason."""
    return [{"index": i, "name": e.name, "intervals": len(e.labels), "labelable": int(e.labelable.sum()),
             "labelled": e.labelled(), "success": e.success,
             "score": None if e.rank is None else round(e.rank.score, 2),
             "reason": None if e.rank is None else e.rank.reason} for i, e in enumerate(session.episodes)]


def episode_json(session: LabelSession, index: int) -> dict:
    """Everything the page draws for one episode; tick times go as seconds (ns overflow JS numbers)."""
    e = session.episode(index)
    labels, success, etag = session.current(index)
    return {"index": index, "name": e.name, "bag": str(e.bag), "dest": str(e.dest), "key": e.key,
            "t_s": [round(float(t - e.tick_ns[0]) / NS, 3) for t in e.tick_ns], "valid": e.valid.tolist(),
            "labelable": e.labelable.tolist(), "state": [_finite(s, 3) for s in e.state],
            "joint_names": joint_names(session.preset), "labels": labels, "success": success, "etag": etag,
            "warnings": e.warnings, "cameras": list(CAMERAS), "image_size": list(session.image_size),
            "rate_hz": session.sampling.rate_hz, "model": session.model_id, "suggestion": suggestion_json(e)}
