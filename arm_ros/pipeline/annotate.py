"""`arm annotate`: recorded demos -> progress curves, AW-BC weights and ArmReward streams.

Pipeline per bag: causal 1 Hz steps (cached on disk) -> step features -> MIMO windows batched
across bags (or the causal sliding window the live node uses) -> progress -> outputs. Each bag's
result is kept in `DIR/.parts/` as soon as it is done, so an interrupted run resumes where it
stopped (removed once every bag is done); a bag that fails is reported and skipped. Every output
is written atomically and fsynced (core.atomic), and the temporaries a killed run left are removed
on start, so a run killed at any moment and run again writes what an uninterrupted run writes:

    progress.parquet       one row per 1 Hz tick
    awbc_weights.parquet   one row per frame (control messages, or --fps resampled): progress, gain, weight
    sarm_progress.parquet  the same progress in LeRobot's RA-BC schema
    mapping.json           how each episode's frames map to its bag (pipeline/weights.py)
    awbc_stats.json        the weight statistics and the episodes they came from
    <episode>.mcap         the ArmReward stream, to view beside the source bag
    <episode>.png, summary.png
    labels/<episode>.labels.json  pseudo-labels (with emit_labels)

With `into_dataset`, the inputs being the episodes of one LeRobot dataset, `sarm_progress.parquet` is also
written into the dataset's root (atomically: the one write into an input), where `lerobot-train` looks for
it, on the dataset's own frames and indexed by its own global `index` (`write_into_dataset`).

The result type and its ArmReward stream live in `pipeline.annotation`, the weights in `pipeline.weights`;
`annotate_episodes` is the one function that turns steps and features into annotations.
"""
from __future__ import annotations

import hashlib
import json
import logging
import shutil
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
from tqdm import tqdm

from arm_ros.core.atomic import clean_stale_temps
from arm_ros.core.errors import ArmError
from arm_ros.core.labels import labels_task, write_labels
from arm_ros.core.presets import Preset
from arm_ros.core.progress import anchor_tick, reconstruct_predictions
from arm_ros.core.sampling import Sampling
from arm_ros.core.time import NS
from arm_ros.core.tasks import TaskChoice
from arm_ros.io.discover import bag_name, bag_task, find_named_bags
from arm_ros.io.fragments import fragment_start
from arm_ros.io.lerobot_dataset import episode_ref, load_dataset
from arm_ros.io.plots import episode_plot, summary_plot
from arm_ros.io.tables import write_table
from arm_ros.pipeline.annotation import MODES, EpisodeAnnotation, write_reward_mcap
from arm_ros.pipeline.cache import EpisodeSteps, clean_cache, read_encoded, steps_key
from arm_ros.pipeline.engine import Engine, window_starts
from arm_ros.core.progress import ScorerSettings
from arm_ros.pipeline.scorer import CausalScorer
from arm_ros.pipeline.weights import FrameSource, WeightOptions, episode_frames, write_frame_outputs, write_sarm

log = logging.getLogger("arm_ros.annotate")

PROGRESS_SCHEMA = pa.schema([
    ("episode", pa.string()), ("t_ns", pa.int64()), ("advantage", pa.int8()), ("p_regress", pa.float32()),
    ("p_stagnant", pa.float32()), ("p_progress", pa.float32()), ("completion", pa.float32()),
    ("progress", pa.float32())])


@dataclass
class AnnotateOptions:
    mode: str = MODES[0]  # pipeline.annotation.MODES
    scoring: ScorerSettings = field(default_factory=ScorerSettings)  # progress mode, completion threshold
    weights: WeightOptions = field(default_factory=WeightOptions)  # the per-frame weights (pipeline.weights)
    fragment: bool = False  # DAgger fragments: start at the sidecar's progress_before, not at the task's beginning
    emit_labels: float | None = None  # confidence threshold for pseudo-labels, None = do not emit
    tasks: TaskChoice = field(default_factory=TaskChoice)  # --task and --task-map (core.tasks)
    plots: bool = True
    mcap: bool = True
    batch_bags: int = 8  # bags per MIMO forward batch
    into_dataset: bool = False  # also write sarm_progress.parquet into the (one) LeRobot dataset annotated


@dataclass(frozen=True)
class EncodedEpisode:
    """One episode ready for the model: its name, its steps, their features (N, D), the progress it
    starts from (a fragment's progress_before; 0 for a whole episode) and its task instruction (None:
    the engine's default task)."""

    name: str
    steps: EpisodeSteps
    features: np.ndarray
    start: float = 0.0
    task: str | None = None


def causal_predictions(engine: Engine, feats: np.ndarray, steps: EpisodeSteps, opts: AnnotateOptions,
                       start: float = 0.0, task: str | None = None
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The live node's computation over a recorded episode, through the node's own scorer (CausalScorer,
    built with the same settings): one window per valid tick, restarted after a gap."""
    n = len(steps)
    probs = np.full((n, 3), np.nan, np.float32)
    completion = np.full(n, np.nan, np.float32)
    progress = np.zeros(n, np.float32)
    window_start = np.arange(n, dtype=np.int64)
    scorer = CausalScorer(engine, opts.scoring, task)
    scorer.reset(start)  # a fragment starts where the policy left the task (progress_before)
    for t in range(n):
        if steps.valid[t]:
            score = scorer.push(feats[t], steps.state[t], int(steps.newest_ns[t]), t)
            if score.probs is not None:
                probs[t] = score.probs
            completion[t], window_start[t] = score.completion, score.window_start
        progress[t] = scorer.progress  # an invalid tick keeps the progress of the last valid one
    return probs, completion, progress, window_start


def mimo_predictions(engine: Engine, batch: Sequence[tuple[np.ndarray, EpisodeSteps]], opts: AnnotateOptions,
                     starts: Sequence[float] | None = None, tasks: Sequence[str | None] | None = None
                     ) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """MIMO outputs and progress of each episode, scored as its own task (`tasks`; None: the default
    task): the network sees the task's index, the reconstruction uses the task's statistics."""
    out = []
    infos = [engine.task_of(t) for t in (tasks or [None] * len(batch))]
    raw = engine.mimo([(f, s.state, s.valid) for f, s in batch], [i.index for i in infos], starts)
    for (_, steps), (interval, comp), start, info in zip(batch, raw, starts or [0.0] * len(batch), infos):
        n = len(steps)
        probs = np.full((n, 3), np.nan, np.float32)
        probs[1:] = interval
        progress = reconstruct_predictions(interval, comp, info.ref_steps, info.regress_fraction,
                                           opts.scoring.progress_mode, opts.scoring.completion_threshold,
                                           engine.cfg.anchor_hold, opts.fragment, start,
                                           info.steps.of(steps.state, steps.valid))
        out.append((probs, comp, progress, window_starts(steps.valid, engine.cfg.window)))
    return out


def annotate_episodes(engine: Engine, episodes: Sequence[EncodedEpisode], opts: AnnotateOptions
                      ) -> list[EpisodeAnnotation]:
    """Steps + features -> ARM's annotation, in `opts.mode`: MIMO windows of every episode in one
    batched forward pass, or the live node's causal window one episode at a time. The one place an
    annotation is made, so annotate's local loop and Ray's workers (`annotate_jobs`), the labeller's
    suggestions and `arm eval` cannot drift apart."""
    if opts.mode == "mimo":
        results = mimo_predictions(engine, [(e.features, e.steps) for e in episodes], opts,
                                   [e.start for e in episodes], [e.task for e in episodes])
    else:
        results = [causal_predictions(engine, e.features, e.steps, opts, e.start, e.task) for e in episodes]
    tasks = [engine.task_of(e.task) for e in episodes]
    return [EpisodeAnnotation.of_steps(e.name, e.steps, *r, opts.scoring.completion_threshold, t.instruction,
                                       t.success_threshold) for e, r, t in zip(episodes, results, tasks)]


# bumped whenever the same bag, model and options would annotate differently (the resume key below)
PART_VERSION = 3


def _part_key(bag: Path, engine: Engine, preset: Preset, opts: AnnotateOptions, sampling: Sampling,
              start: float = 0.0, task: str | None = None) -> str:
    """The key of a finished bag's part file: an earlier run's part is reused only if everything that
    decides its annotation is the same. The steps key covers the bag's files, the preset, the image
    size, the sampling and the reader's version; model_id the weights, config and CLIP's weights;
    encoder.id the precision and the encoder it ran; `task` the instruction it is scored as."""
    blob = json.dumps([steps_key(bag, preset, tuple(engine.cfg.image_size), sampling), PART_VERSION,
                       engine.model_id, engine.encoder.id, opts.mode, opts.scoring.progress_mode,
                       opts.scoring.completion_threshold, opts.fragment, start, task], sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:12]


@dataclass(frozen=True)
class BagJob:
    """One bag still to annotate: the bag, its episode name, the part file that marks it done, the
    progress it starts from (a fragment's progress_before; 0 for a whole episode) and its task."""

    bag: Path
    name: str
    part: Path
    start: float = 0.0
    task: str | None = None


# (jobs, engine, preset, opts, sampling, cache_dir) -> (job, annotation or error message) per job
Runner = Callable[[list[BagJob], Engine, Preset, AnnotateOptions, Sampling, "str | Path | None"],
                  Iterable[tuple[BagJob, "EpisodeAnnotation | str"]]]


def annotate_jobs(jobs: Sequence[BagJob], engine: Engine, preset: Preset, opts: AnnotateOptions, sampling: Sampling,
                  cache_dir: str | Path | None) -> Iterator[tuple[BagJob, EpisodeAnnotation | str]]:
    """The per-bag work (steps, features, predictions), for the local loop and each Ray worker alike,
    so both give the same annotation by construction; a bag that fails for its own reasons (an
    ArmError: corrupt, unmapped, no valid tick) yields its error message instead."""
    size = opts.batch_bags if opts.mode == "mimo" else 1
    for k in range(0, len(jobs), size):
        group: list[tuple[BagJob, EncodedEpisode]] = []
        for job in jobs[k:k + size]:
            try:
                steps, feats = read_encoded(job.bag, preset, engine.encoder, sampling, cache_dir=cache_dir)
                if not steps.valid.any():
                    raise ArmError(f"{job.bag}: no valid tick ({steps.warnings[0] if steps.warnings else 'empty'})")
                group.append((job, EncodedEpisode(job.name, steps, feats, job.start, job.task)))
            except ArmError as exc:
                yield job, str(exc)
        annotations = annotate_episodes(engine, [episode for _, episode in group], opts)
        for (job, _), annotation in zip(group, annotations):
            yield job, annotation


def _resume(bags: list[Path], names: list[str], parts: Path, engine: Engine, preset: Preset,
            opts: AnnotateOptions, sampling: Sampling) -> tuple[dict[str, EpisodeAnnotation], list[BagJob]]:
    """The bags finished by an earlier run (their part file exists) and the jobs still to do."""
    done: dict[str, EpisodeAnnotation] = {}
    todo = []
    for bag, name, task in zip(bags, names, _bag_tasks(bags, engine, opts.tasks)):
        start = _fragment_start(bag) if opts.fragment else 0.0
        part = parts / f"{name}.{_part_key(bag, engine, preset, opts, sampling, start, task)}.npz"
        if part.is_file():
            done[name] = EpisodeAnnotation.load(part)
        else:
            todo.append(BagJob(bag, name, part, start, task))
    return done, todo


def _bag_tasks(bags: list[Path], engine: Engine, choice: TaskChoice) -> list[str]:
    """Each bag's instruction (core.tasks' rule), all checked against the model before any bag is
    annotated: a cnn model refuses an instruction it does not know, a clip model warns once per one."""
    tasks = [bag_task(bag, choice, engine.cfg.tasks, labels_task(bag)) for bag in bags]
    for task in dict.fromkeys(tasks):
        if note := engine.task_of(task).note:
            log.warning("%s", note)
    return tasks


def _fragment_start(bag: Path) -> float:
    """A fragment's starting progress from its sidecar (`arm cut` writes it); 0, with a warning, without one."""
    start = fragment_start(bag)
    if start is None:
        log.warning("%s: no .fragment.json sidecar with progress_before; the fragment's progress starts at 0", bag)
    return start or 0.0


def annotate(paths: Sequence[str | Path], out: str | Path, engine: Engine, preset: Preset,
             opts: AnnotateOptions = AnnotateOptions(), *, sampling: Sampling | None = None,
             cache_dir: str | Path | None = None, on_episode: Callable[[EpisodeAnnotation], None] | None = None,
             runner: Runner | None = None) -> tuple[list[EpisodeAnnotation], dict[str, str]]:
    """Annotate every bag under `paths` into `out`; returns the annotations and {bag: error} failures.

    `runner` does the per-bag work (default: `annotate_jobs` in this process; `pipeline.distributed`
    has one for Ray); resuming, part files, failures and the dataset-wide outputs stay here, so every
    runner writes the same outputs."""
    runner = runner or annotate_jobs
    if opts.mode not in MODES:
        raise ArmError(f"mode must be one of {MODES}, got {opts.mode!r}")
    sampling = sampling or Sampling(rate_hz=engine.cfg.rate_hz)
    out = Path(out)
    parts = out / ".parts"  # created by the first part saved: a run that fails leaves no empty folder
    bags = find_named_bags(paths)
    names = [bag_name(b) for b in bags]
    dataset = _target_dataset(bags) if opts.into_dataset else None
    clean_stale_temps(out, parts, out / "labels")  # a killed run's temporaries, never a live run's
    clean_cache(cache_dir)
    failures: dict[str, str] = {}
    done, todo = _resume(bags, names, parts, engine, preset, opts, sampling)
    bar = tqdm(total=len(bags), initial=len(done), desc="annotating", unit="bag")
    samples = 0
    for job, result in _logging_above(bar, runner(todo, engine, preset, opts, sampling, cache_dir)):
        if isinstance(result, str):
            failures[str(job.bag)] = result  # reported once, by the caller, after the bar
        else:
            result.save(job.part)
            done[job.name] = result
            samples += int(result.valid.sum())
            if on_episode:
                on_episode(result)
        bar.update(1)
        bar.set_postfix_str(f"{samples} samples, {samples / max(bar.format_dict['elapsed'], 1e-3):.1f} samples/s")
    bar.close()
    annotations = [done[n] for n in names if n in done]
    if annotations:
        sources = {name: _frame_source(bag, preset, sampling) for bag, name in zip(bags, names)}
        write_outputs(annotations, out, engine, opts, sources)
        if dataset is not None and failures:
            log.error("%s: sarm_progress.parquet not written into the dataset: %d of its episodes failed",
                      dataset, len(failures))
        elif dataset is not None:
            write_into_dataset(dataset, annotations, [episode_ref(b).index for b in bags], engine)
        if not failures:
            shutil.rmtree(parts, ignore_errors=True)  # all done: nothing to resume (kept for a rerun otherwise)
    return annotations, failures


def _frame_source(bag: Path, preset: Preset, sampling: Sampling) -> FrameSource:
    """Where a bag's frames come from: its first state topic's messages; a dataset episode's: its own frames."""
    if episode_ref(bag) is not None:
        return FrameSource(str(bag), preset.lerobot.state[0].topic, "timestamp")
    return FrameSource(str(bag), preset.state[0].topic, sampling.stamp_source)


def _target_dataset(bags: Sequence[Path]) -> Path:
    """The one LeRobot dataset whose episodes `bags` are (--into-dataset writes into it), else an ArmError."""
    refs = [episode_ref(b) for b in bags]
    roots = {r.root for r in refs if r is not None}
    if None in refs or len(roots) != 1:
        others = [str(b) for b, r in zip(bags, refs) if r is None][:3]
        raise ArmError("--into-dataset writes into one LeRobot dataset, but the inputs are "
                       + (f"not all its episodes (bags: {', '.join(others)})" if others else
                          f"episodes of {len(roots)} datasets ({', '.join(map(str, sorted(roots)))})"))
    root = roots.pop()
    have, every = {r.index for r in refs}, set(load_dataset(root).episodes)
    if have != every:  # a table of some episodes would replace the whole dataset's
        raise ArmError(f"{root}: --into-dataset writes the progress of all its {len(every)} episodes; "
                       f"{len(every - have)} are not among the inputs (give the dataset's root)")
    return root


def write_into_dataset(root: Path, annotations: Sequence[EpisodeAnnotation], episode_index: Sequence[int],
                       engine: Engine) -> Path:
    """`root`/sarm_progress.parquet (LeRobot's RA-BC input) on the dataset's own frames: each frame's
    progress, `index` the dataset's global index (dataset_from_index + frame_index), `episode_index` its
    own; atomic, and the only file written into the dataset."""
    ds = load_dataset(root)
    columns: dict[str, list] = {name: [] for name in ("index", "episode_index", "frame_index", "progress")}
    for a, k in zip(annotations, episode_index):
        frames, ep = episode_frames(a, None), ds.episode(k)
        if len(frames) != int(ep["length"]):
            raise ArmError(f"{root}: episode {k} has {ep['length']} frames but {a.episode} was annotated on "
                           f"{len(frames)}")
        start = int(ep.get("dataset_from_index", sum(int(ds.episode(j)["length"]) for j in range(k))))
        columns["index"] += range(start, start + len(frames))
        columns["episode_index"] += [k] * len(frames)
        columns["frame_index"] += range(len(frames))
        columns["progress"] += frames.progress.tolist()
    return write_sarm(root / "sarm_progress.parquet", columns, engine.model_path, engine.model_id, ds.fps)


def _logging_above(bar: tqdm, results: Iterable) -> Iterator:
    """`results`, with log records (a bag's warnings) printed above the progress bar, not glued to it."""
    from tqdm.contrib.logging import logging_redirect_tqdm

    with logging_redirect_tqdm(tqdm_class=type(bar)):
        yield from results


def write_outputs(annotations: list[EpisodeAnnotation], out: Path, engine: Engine, opts: AnnotateOptions,
                  sources: dict[str, FrameSource] | None = None) -> None:
    """Every output of the annotated set, one function per kind; the tables come first, since the
    per-frame checks (--dataset-episodes, --stats-from) refuse a mismatch before anything is written."""
    weights = write_tables(annotations, out, opts.weights, engine.model_path, engine.model_id, sources or {})
    if opts.mcap:
        for a in annotations:
            write_reward_mcap(out / f"{a.episode}.mcap", a, engine.model_id)
    if opts.plots:
        write_plots(annotations, out, weights)
    if opts.emit_labels is not None:
        write_pseudo_labels(annotations, out / "labels", opts.emit_labels, engine.cfg.anchor_hold)


def write_tables(annotations: list[EpisodeAnnotation], out: Path, opts: WeightOptions, model_path: str,
                 model_id: str, sources: dict[str, FrameSource]) -> np.ndarray:
    """The per-frame tables (pipeline.weights) and progress.parquet, one row per 1 Hz tick; returns
    every frame's weight, in dataset order, for the summary plot."""
    weights = write_frame_outputs(annotations, out, opts, model_path, model_id, sources)
    ticks = {k: [] for k in PROGRESS_SCHEMA.names}
    for a in annotations:
        n = len(a.tick_ns)
        ticks["episode"] += [a.episode] * n
        ticks["t_ns"] += a.tick_ns.tolist()
        ticks["advantage"] += a.advantage.tolist()
        for j, col in enumerate(("p_regress", "p_stagnant", "p_progress")):
            ticks[col] += a.probs[:, j].tolist()
        ticks["completion"] += a.completion.tolist()
        ticks["progress"] += a.progress.tolist()
    write_table(out / "progress.parquet", ticks, PROGRESS_SCHEMA)
    return weights


def write_plots(annotations: list[EpisodeAnnotation], out: Path, weights: np.ndarray) -> None:
    """<episode>.png per episode (progress, completion, advantage) and summary.png over the set."""
    for a in annotations:
        t_s = (a.tick_ns - a.tick_ns[0]) / NS
        episode_plot(out / f"{a.episode}.png", a.episode, t_s, a.progress, np.nan_to_num(a.completion),
                     a.advantage, a.valid)
    summary_plot(out / "summary.png", [(a.episode, a.progress, a.success) for a in annotations], weights)


def write_pseudo_labels(annotations: list[EpisodeAnnotation], folder: Path, confidence: float, hold: int) -> None:
    """<episode>.labels.json per episode in `folder`, for retraining (`arm train --labels folder`)."""
    for a in annotations:
        emit_pseudo_labels(folder / f"{a.episode}.labels.json", a, confidence, hold)


def emit_pseudo_labels(path: Path, a: EpisodeAnnotation, confidence: float, hold: int) -> Path:
    """Labels in the training format (`arm train --labels` reads them): the tri-state where the model
    is confident (>= confidence), null elsewhere, with each interval's probability; success by the
    final-state rule, and a completion target that, as for a person's labels, holds from the anchor
    (`core.progress.anchor_tick` at the same threshold) to the end in successful episodes."""
    probs = a.probs[1:]
    known = ~np.isnan(probs).any(1)
    labels = [int(p.argmax()) - 1 if ok and p.max() >= confidence else None for p, ok in zip(probs, known)]
    completion = np.zeros(len(a.tick_ns), int)
    anchor = anchor_tick(a.completion, a.decision_threshold, hold)
    if a.success and anchor is not None:
        completion[anchor:] = 1
    return write_labels(path, a.episode, a.tick_ns, labels, a.success, "pseudo", completion=completion,
                        confidence=np.where(known, np.nan_to_num(probs).max(1), np.nan), task=a.task or None)
