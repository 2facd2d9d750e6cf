"""`arm annotate`: recorded demos -> progress curves, AW-BC weights and ArmReward streams.

Pipeline per bag: causal 1 Hz steps (cached on disk) -> step features -> MIMO windows batched
across bags (or the causal sliding window the live node uses) -> progress -> outputs. Each bag's
result is kept in `DIR/.parts/` as soon as it is done, so an interrupted run resumes where it
stopped (removed once every bag is done); a bag that fails is reported and skipped. Final outputs
are written atomically:

    progress.parquet       one row per 1 Hz tick
    awbc_weights.parquet   one row per frame (control messages, or --fps resampled): progress, gain, weight
    sarm_progress.parquet  the same progress in LeRobot's RA-BC schema
    mapping.json           how each episode's frames map to its bag (pipeline/weights.py)
    awbc_stats.json        the weight statistics and the episodes they came from
    <episode>.mcap         the ArmReward stream, to view beside the source bag
    <episode>.png, summary.png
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

from arm_ros.core.errors import ArmError
from arm_ros.core.labels import write_labels
from arm_ros.core.presets import Preset
from arm_ros.core.progress import (
    RunningProgress,
    anchor_tick,
    final_state_success,
    reconstruct_predictions,
)
from arm_ros.core.sampling import Sampling
from arm_ros.core.time import NS
from arm_ros.io import BagWriter
from arm_ros.io.discover import bag_name, find_bags
from arm_ros.io.fragments import fragment_start
from arm_ros.io.plots import episode_plot, summary_plot
from arm_ros.io.tables import write_table
from arm_ros.io.typestore import ARM_REWARD, header, stamp, typestore
from arm_ros.pipeline.cache import EpisodeSteps, read_encoded, steps_key
from arm_ros.pipeline.engine import Engine, window_starts
from arm_ros.pipeline.weights import FrameSource, write_frame_outputs

log = logging.getLogger("arm_ros.annotate")

MODES = ("mimo", "causal")
REWARD_TOPIC = "/arm/reward"
PROGRESS_SCHEMA = pa.schema([
    ("episode", pa.string()), ("t_ns", pa.int64()), ("advantage", pa.int8()), ("p_regress", pa.float32()),
    ("p_stagnant", pa.float32()), ("p_progress", pa.float32()), ("completion", pa.float32()),
    ("progress", pa.float32())])


@dataclass
class AnnotateOptions:
    mode: str = "mimo"
    progress_mode: str = "expected"  # accumulate expected increments or argmax classes
    completion_threshold: float = 0.5
    horizon: int = 32  # action horizon H in frames (RA-BC: LeRobot's chunk_size, the policy's)
    rule: str = "awbc"  # core/awbc.RULES
    kappa: float = 0.01  # RA-BC's kappa (LeRobot's rabc_kappa)
    fps: float | None = None  # frames resampled at this rate (a LeRobot dataset's fps); None: one per message
    stats_from: Path | None = None  # reuse the weight statistics of an earlier annotation (DIR/awbc_stats.json)
    dataset_episodes: Path | None = None  # a LeRobot meta/episodes table (or CSV) the frame counts must match
    fragment: bool = False  # DAgger fragments: start at the sidecar's progress_before, not at the task's beginning
    emit_labels: float | None = None  # confidence threshold for pseudo-labels, None = do not emit
    plots: bool = True
    mcap: bool = True
    batch_bags: int = 8  # bags per MIMO forward batch


@dataclass
class EpisodeAnnotation:
    """ARM's output for one bag; probabilities belong to the interval that ends at each tick."""

    episode: str
    tick_ns: np.ndarray
    valid: np.ndarray
    probs: np.ndarray  # (N, 3), NaN where no interval ends at the tick
    completion: np.ndarray  # (N,), NaN where the tick is invalid
    progress: np.ndarray  # (N,)
    window_start: np.ndarray  # (N,) index of the first tick of the window that produced each tick
    newest_ns: np.ndarray  # (N,) newest input stamp of each tick (ArmReward header stamp)
    frame_ns: np.ndarray  # control frame stamps
    warnings: list[str] = field(default_factory=list)
    completion_threshold: float = 0.5  # AnnotateOptions.completion_threshold the annotation was made with

    @property
    def advantage(self) -> np.ndarray:
        adv = np.zeros(len(self.tick_ns), np.int8)
        ok = ~np.isnan(self.probs).any(1)
        adv[ok] = self.probs[ok].argmax(1) - 1
        return adv

    @property
    def success(self) -> bool:
        """The final state is complete (core.progress.final_state_success)."""
        return final_state_success(self.completion, self.completion_threshold)

    def save(self, path: Path) -> None:
        from arm_ros.core.atomic import atomic_path

        with atomic_path(path) as tmp, tmp.open("wb") as f:
            np.savez(f, episode=self.episode, tick_ns=self.tick_ns, valid=self.valid, probs=self.probs,
                     completion=self.completion, progress=self.progress, window_start=self.window_start,
                     newest_ns=self.newest_ns, frame_ns=self.frame_ns, warnings=np.array(self.warnings, dtype=str),
                     completion_threshold=self.completion_threshold)

    @classmethod
    def load(cls, path: Path) -> EpisodeAnnotation:
        with np.load(path, allow_pickle=False) as z:
            return cls(str(z["episode"]), z["tick_ns"], z["valid"], z["probs"], z["completion"], z["progress"],
                       z["window_start"], z["newest_ns"], z["frame_ns"], list(z["warnings"]),
                       float(z["completion_threshold"]) if "completion_threshold" in z else 0.5)


def causal_predictions(engine: Engine, feats: np.ndarray, steps: EpisodeSteps, opts: AnnotateOptions,
                       start: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The live node's computation over a recorded episode: one window per valid tick, restarted after
    a gap as the node does (CausalSession's gap rule)."""
    n = len(steps)
    probs = np.full((n, 3), np.nan, np.float32)
    completion = np.full(n, np.nan, np.float32)
    progress = np.zeros(n, np.float32)
    window_start = np.arange(n, dtype=np.int64)
    session = engine.session()
    running = RunningProgress(engine.cfg.ref_progress_steps, engine.cfg.regress_fraction, opts.progress_mode,
                              opts.completion_threshold, engine.cfg.anchor_hold)
    running.value = start  # a fragment starts where the policy left the task (progress_before)
    for t in range(n):
        if steps.valid[t]:
            p, c = session.push(feats[t], steps.state[t], int(steps.newest_ns[t]), t)
            if p is not None:
                probs[t] = p
            completion[t] = c
            running.update(p, c)
            window_start[t] = session.window_start
        progress[t] = running.value
    return probs, completion, progress, window_start


def mimo_predictions(engine: Engine, batch: Sequence[tuple[np.ndarray, EpisodeSteps]], opts: AnnotateOptions,
                     starts: Sequence[float] | None = None
                     ) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    out = []
    raw = engine.mimo([(f, s.state, s.valid) for f, s in batch])
    for (_, steps), (interval, comp), start in zip(batch, raw, starts or [0.0] * len(batch)):
        n = len(steps)
        probs = np.full((n, 3), np.nan, np.float32)
        probs[1:] = interval
        progress = reconstruct_predictions(interval, comp, engine.cfg.ref_progress_steps, engine.cfg.regress_fraction,
                                           opts.progress_mode, opts.completion_threshold, engine.cfg.anchor_hold,
                                           opts.fragment, start)
        out.append((probs, comp, progress, window_starts(steps.valid, engine.cfg.window)))
    return out


# bumped whenever the same bag, model and options would annotate differently (the resume key below)
PART_VERSION = 2


def _part_key(bag: Path, engine: Engine, preset: Preset, opts: AnnotateOptions, sampling: Sampling,
              start: float = 0.0) -> str:
    """The key of a finished bag's part file: an earlier run's part is reused only if everything that
    decides its annotation is the same. The steps key covers the bag's files, the preset, the image
    size, the sampling and the reader's version; model_id the weights, config and CLIP's weights;
    encoder_id the precision and the encoder it ran."""
    blob = json.dumps([steps_key(bag, preset, tuple(engine.cfg.image_size), sampling), PART_VERSION,
                       engine.model_id, engine.encoder_id, opts.mode, opts.progress_mode, opts.completion_threshold,
                       opts.fragment, start], sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:12]


@dataclass(frozen=True)
class BagJob:
    """One bag still to annotate: the bag, its episode name, the part file that marks it done, and the
    progress it starts from (a fragment's progress_before; 0 for a whole episode)."""

    bag: Path
    name: str
    part: Path
    start: float = 0.0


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
        group = []
        for job in jobs[k:k + size]:
            try:
                steps, feats = read_encoded(job.bag, preset, engine, sampling, cache_dir=cache_dir)
                if not steps.valid.any():
                    raise ArmError(f"{job.bag}: no valid tick ({steps.warnings[0] if steps.warnings else 'empty'})")
                group.append((job, steps, feats))
            except ArmError as exc:
                yield job, str(exc)
        if opts.mode == "mimo":
            results = mimo_predictions(engine, [(feats, steps) for _, steps, feats in group], opts,
                                       [job.start for job, _, _ in group])
        else:
            results = [causal_predictions(engine, feats, steps, opts, job.start) for job, steps, feats in group]
        for (job, steps, _), (probs, comp, progress, wstart) in zip(group, results):
            yield job, EpisodeAnnotation(job.name, steps.tick_ns, steps.valid, probs, comp, progress, wstart,
                                         steps.newest_ns, steps.frame_ns, steps.warnings, opts.completion_threshold)


def _resume(bags: list[Path], names: list[str], parts: Path, engine: Engine, preset: Preset,
            opts: AnnotateOptions, sampling: Sampling) -> tuple[dict[str, EpisodeAnnotation], list[BagJob]]:
    """The bags finished by an earlier run (their part file exists) and the jobs still to do."""
    done: dict[str, EpisodeAnnotation] = {}
    todo = []
    for bag, name in zip(bags, names):
        start = _fragment_start(bag) if opts.fragment else 0.0
        part = parts / f"{name}.{_part_key(bag, engine, preset, opts, sampling, start)}.npz"
        if part.is_file():
            done[name] = EpisodeAnnotation.load(part)
        else:
            todo.append(BagJob(bag, name, part, start))
    return done, todo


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
    bags = find_bags(paths)
    if not bags:
        raise ArmError(f"no bags found in {' '.join(map(str, paths))}")
    names = [bag_name(b) for b in bags]
    if len(set(names)) != len(names):
        raise ArmError("two bags share a name; outputs are named after bags, so give them distinct names")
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
        sources = {name: FrameSource(str(bag), preset.state[0].topic, sampling.stamp_source)
                   for bag, name in zip(bags, names)}
        write_outputs(annotations, out, engine, opts, sources)
        if not failures:
            shutil.rmtree(parts, ignore_errors=True)  # all done: nothing to resume (kept for a rerun otherwise)
    return annotations, failures


def _logging_above(bar: tqdm, results: Iterable) -> Iterator:
    """`results`, with log records (a bag's warnings) printed above the progress bar, not glued to it."""
    from tqdm.contrib.logging import logging_redirect_tqdm

    with logging_redirect_tqdm(tqdm_class=type(bar)):
        yield from results


def write_outputs(annotations: list[EpisodeAnnotation], out: Path, engine: Engine, opts: AnnotateOptions,
                  sources: dict[str, FrameSource] | None = None) -> None:
    """Every output of the annotated set; the per-frame tables come first, since their checks
    (--dataset-episodes, --stats-from) refuse a mismatch before anything is written."""
    weights = write_frame_outputs(annotations, out, opts, engine.model_path, engine.model_id, sources or {})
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

    for a in annotations:
        if opts.mcap:
            write_reward_mcap(out / f"{a.episode}.mcap", a, engine.model_id)
        if opts.plots:
            t_s = (a.tick_ns - a.tick_ns[0]) / NS
            episode_plot(out / f"{a.episode}.png", a.episode, t_s, a.progress, np.nan_to_num(a.completion),
                         a.advantage, a.valid)
        if opts.emit_labels is not None:
            emit_pseudo_labels(out / "labels" / f"{a.episode}.labels.json", a, opts.emit_labels,
                               engine.cfg.anchor_hold)
    if opts.plots:
        summary_plot(out / "summary.png", [(a.episode, a.progress, a.success) for a in annotations], weights)


def reward_messages(a: EpisodeAnnotation, model_id: str):
    """(log time, ArmReward) per valid tick; log time = tick time, header stamp = newest input."""
    reward_cls = typestore().types[ARM_REWARD]
    adv = a.advantage
    for t in np.flatnonzero(a.valid):
        probs = a.probs[t] if not np.isnan(a.probs[t]).any() else np.array([0, 1, 0], np.float32)
        window = [stamp(int(a.newest_ns[i])) for i in range(int(a.window_start[t]), t + 1) if a.valid[i]]
        yield int(a.tick_ns[t]), reward_cls(
            header=header(int(a.newest_ns[t])), advantage=int(adv[t]), advantage_probs=probs.astype(np.float32),
            completion=float(a.completion[t]), progress=float(a.progress[t]), window_stamps=window,
            model_id=model_id)


def write_reward_mcap(path: Path, a: EpisodeAnnotation, model_id: str) -> None:
    with BagWriter(path, "mcap", standalone=True) as writer:
        writer.add_topic(REWARD_TOPIC, ARM_REWARD)
        for t_ns, msg in reward_messages(a, model_id):
            writer.write(REWARD_TOPIC, t_ns, msg)


def emit_pseudo_labels(path: Path, a: EpisodeAnnotation, confidence: float, hold: int) -> Path:
    """Labels in the training format (`arm train --labels` reads them): the tri-state where the model
    is confident (>= confidence), null elsewhere, with each interval's probability; success by the
    final-state rule, and a completion target that, as for a person's labels, holds from the anchor
    (`core.progress.anchor_tick`) to the end in successful episodes."""
    probs = a.probs[1:]
    known = ~np.isnan(probs).any(1)
    labels = [int(p.argmax()) - 1 if ok and p.max() >= confidence else None for p, ok in zip(probs, known)]
    completion = np.zeros(len(a.tick_ns), int)
    anchor = anchor_tick(a.completion, a.completion_threshold, hold)
    if a.success and anchor is not None:
        completion[anchor:] = 1
    return write_labels(path, a.episode, a.tick_ns, labels, a.success, "pseudo", completion=completion,
                        confidence=np.where(known, np.nan_to_num(probs).max(1), np.nan))
