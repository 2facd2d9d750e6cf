"""`arm annotate`: recorded demos -> progress curves, AW-BC weights and ArmReward streams.

Pipeline per bag: causal 1 Hz steps (cached on disk) -> step features -> MIMO windows batched
across bags (or the causal sliding window the live node uses) -> progress -> outputs. Each bag's
result is kept in `DIR/.parts/` as soon as it is done, so an interrupted run resumes where it
stopped; a bag that fails is reported and skipped. Final outputs are written atomically:

    progress.parquet       one row per 1 Hz tick
    awbc_weights.parquet   one row per control frame (the first state topic's messages)
    sarm_progress.parquet  the same progress in LeRobot's RA-BC schema
    <episode>.mcap         the ArmReward stream, to view beside the source bag
    <episode>.png, summary.png
"""
from __future__ import annotations

import hashlib
import json
import logging
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
from tqdm import tqdm

from arm_ros.core import awbc
from arm_ros.core.errors import ArmError
from arm_ros.core.labels import write_labels
from arm_ros.core.presets import Preset
from arm_ros.core.progress import RunningProgress, reconstruct
from arm_ros.core.sampling import Sampling
from arm_ros.core.time import NS
from arm_ros.io import BagWriter
from arm_ros.io.discover import bag_fingerprint, bag_name, find_bags
from arm_ros.io.plots import episode_plot, summary_plot
from arm_ros.io.tables import write_table
from arm_ros.io.typestore import ARM_REWARD, header, stamp, typestore
from arm_ros.pipeline.cache import EpisodeSteps, read_steps
from arm_ros.pipeline.engine import Engine

log = logging.getLogger("arm_ros.annotate")

MODES = ("mimo", "causal")
REWARD_TOPIC = "/arm/reward"
PROGRESS_SCHEMA = pa.schema([
    ("episode", pa.string()), ("t_ns", pa.int64()), ("advantage", pa.int8()), ("p_regress", pa.float32()),
    ("p_stagnant", pa.float32()), ("p_progress", pa.float32()), ("completion", pa.float32()),
    ("progress", pa.float32())])
AWBC_SCHEMA = pa.schema([
    ("episode", pa.string()), ("frame_index", pa.int64()), ("t_ns", pa.int64()), ("progress", pa.float32()),
    ("gain", pa.float32()), ("weight", pa.float32())])
SARM_SCHEMA = pa.schema([
    ("index", pa.int64()), ("episode_index", pa.int64()), ("frame_index", pa.int64()),
    ("progress_sparse", pa.float32()), ("progress_dense", pa.float32())])


@dataclass
class AnnotateOptions:
    mode: str = "mimo"
    progress_mode: str = "expected"  # accumulate expected increments or argmax classes
    completion_threshold: float = 0.5
    horizon: int = 32  # AW-BC action horizon H in control frames
    rule: str = "awbc"
    fragment: bool = False  # DAgger fragments: do not assume the bag starts at the task's beginning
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

    @property
    def advantage(self) -> np.ndarray:
        adv = np.zeros(len(self.tick_ns), np.int8)
        ok = ~np.isnan(self.probs).any(1)
        adv[ok] = self.probs[ok].argmax(1) - 1
        return adv

    @property
    def success(self) -> bool:
        return bool(np.nanmax(self.completion, initial=0.0) >= 0.5)

    def save(self, path: Path) -> None:
        from arm_ros.core.atomic import atomic_path

        with atomic_path(path) as tmp, tmp.open("wb") as f:
            np.savez(f, episode=self.episode, tick_ns=self.tick_ns, valid=self.valid, probs=self.probs,
                     completion=self.completion, progress=self.progress, window_start=self.window_start,
                     newest_ns=self.newest_ns, frame_ns=self.frame_ns, warnings=np.array(self.warnings, dtype=str))

    @classmethod
    def load(cls, path: Path) -> EpisodeAnnotation:
        with np.load(path, allow_pickle=False) as z:
            return cls(str(z["episode"]), z["tick_ns"], z["valid"], z["probs"], z["completion"], z["progress"],
                       z["window_start"], z["newest_ns"], z["frame_ns"], list(z["warnings"]))


def causal_predictions(engine: Engine, feats: np.ndarray, steps: EpisodeSteps, opts: AnnotateOptions
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The live node's computation over a recorded episode: one window per valid tick."""
    n = len(steps)
    probs = np.full((n, 3), np.nan, np.float32)
    completion = np.full(n, np.nan, np.float32)
    progress = np.zeros(n, np.float32)
    window_start = np.zeros(n, np.int64)
    session = engine.session()
    running = RunningProgress(engine.cfg.ref_progress_steps, engine.cfg.regress_fraction, opts.progress_mode,
                              opts.completion_threshold)
    history: list[int] = []
    for t in range(n):
        if steps.valid[t]:
            p, c = session.push(feats[t], steps.state[t], int(steps.newest_ns[t]))
            history.append(t)
            if p is not None:
                probs[t] = p
            completion[t] = c
            running.update(p, c)
            window_start[t] = history[-len(session.steps)]
        progress[t] = running.value
    return probs, completion, progress, window_start


def mimo_predictions(engine: Engine, batch: Sequence[tuple[np.ndarray, EpisodeSteps]], opts: AnnotateOptions
                     ) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    w = engine.cfg.window
    out = []
    raw = engine.mimo([(f, s.state, s.valid) for f, s in batch])
    for (_, steps), (interval, comp) in zip(batch, raw):
        n = len(steps)
        probs = np.full((n, 3), np.nan, np.float32)
        probs[1:] = interval
        clean = np.where(np.isnan(interval).any(1, keepdims=True), [0.0, 1.0, 0.0], interval)
        progress = reconstruct(clean, np.nan_to_num(comp, nan=0.0), engine.cfg.ref_progress_steps,
                               engine.cfg.regress_fraction, opts.progress_mode, opts.completion_threshold,
                               opts.fragment)
        window_start = np.maximum(0, (np.arange(n) - 1) // (w - 1) * (w - 1))
        out.append((probs, comp, progress, window_start))
    return out


def _part_key(bag: Path, engine: Engine, opts: AnnotateOptions, sampling: Sampling) -> str:
    blob = json.dumps([*bag_fingerprint(bag),
                       engine.model_id, opts.mode, opts.progress_mode, opts.completion_threshold, opts.fragment,
                       asdict(sampling)], sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:12]


def annotate(paths: Sequence[str | Path], out: str | Path, engine: Engine, preset: Preset,
             opts: AnnotateOptions = AnnotateOptions(), *, sampling: Sampling | None = None,
             cache_dir: str | Path | None = None, on_episode: Callable[[EpisodeAnnotation], None] | None = None
             ) -> tuple[list[EpisodeAnnotation], dict[str, str]]:
    """Annotate every bag under `paths` into `out`; returns the annotations and {bag: error} failures."""
    if opts.mode not in MODES:
        raise ArmError(f"mode must be one of {MODES}, got {opts.mode!r}")
    sampling = sampling or Sampling(rate_hz=engine.cfg.rate_hz)
    out = Path(out)
    parts = out / ".parts"
    parts.mkdir(parents=True, exist_ok=True)
    bags = find_bags(paths)
    if not bags:
        raise ArmError(f"no bags found in {' '.join(map(str, paths))}")
    names = [bag_name(b) for b in bags]
    if len(set(names)) != len(names):
        raise ArmError("two bags share a name; outputs are named after bags, so give them distinct names")
    failures: dict[str, str] = {}
    done: dict[str, EpisodeAnnotation] = {}
    todo = []
    for bag, name in zip(bags, names):
        part = parts / f"{name}.{_part_key(bag, engine, opts, sampling)}.npz"
        if part.is_file():
            done[name] = EpisodeAnnotation.load(part)
        else:
            todo.append((bag, name, part))
    bar = tqdm(total=len(bags), initial=len(done), desc="annotating", unit="bag")
    for k in range(0, len(todo), opts.batch_bags if opts.mode == "mimo" else 1):
        group = []
        for bag, name, part in todo[k:k + (opts.batch_bags if opts.mode == "mimo" else 1)]:
            try:
                steps = read_steps(bag, preset, engine.cfg.image_size, sampling, cache_dir=cache_dir)
                if not steps.valid.any():
                    raise ArmError(f"{bag}: no valid tick ({steps.warnings[0] if steps.warnings else 'empty'})")
                group.append((bag, name, part, steps, engine.encode_cached(steps.images, steps.key, cache_dir)))
            except ArmError as exc:
                failures[str(bag)] = str(exc)
                log.error("%s", exc)
                bar.update(1)
        if opts.mode == "mimo":
            results = mimo_predictions(engine, [(g[4], g[3]) for g in group], opts)
        else:
            results = [causal_predictions(engine, g[4], g[3], opts) for g in group]
        for (bag, name, part, steps, _), (probs, comp, progress, wstart) in zip(group, results):
            ann = EpisodeAnnotation(name, steps.tick_ns, steps.valid, probs, comp, progress, wstart,
                                    steps.newest_ns, steps.frame_ns, steps.warnings)
            ann.save(part)
            done[name] = ann
            bar.update(1)
            if on_episode:
                on_episode(ann)
    bar.close()
    annotations = [done[n] for n in names if n in done]
    if annotations:
        write_outputs(annotations, out, engine, opts)
    return annotations, failures


def write_outputs(annotations: list[EpisodeAnnotation], out: Path, engine: Engine, opts: AnnotateOptions) -> None:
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

    frame_progress = [awbc.frame_progress(a.tick_ns[a.valid], a.progress[a.valid], a.frame_ns) for a in annotations]
    l_mean = float(np.mean([len(a.frame_ns) for a in annotations]))
    all_gains = [awbc.gains(p, opts.horizon, l_mean) for p in frame_progress]
    flat = np.concatenate(all_gains)
    weights = awbc.weights(flat, opts.rule)  # the statistical clamp over the whole annotated set
    rows = {k: [] for k in AWBC_SCHEMA.names}
    sarm = {k: [] for k in SARM_SCHEMA.names}
    offset = 0
    for e, (a, p, g) in enumerate(zip(annotations, frame_progress, all_gains)):
        n = len(p)
        rows["episode"] += [a.episode] * n
        rows["frame_index"] += list(range(n))
        rows["t_ns"] += a.frame_ns.tolist()
        rows["progress"] += p.tolist()
        rows["gain"] += g.tolist()
        rows["weight"] += weights[offset:offset + n].tolist()
        sarm["index"] += list(range(offset, offset + n))
        sarm["episode_index"] += [e] * n
        sarm["frame_index"] += list(range(n))
        sarm["progress_sparse"] += p.tolist()
        sarm["progress_dense"] += p.tolist()
        offset += n
    write_table(out / "awbc_weights.parquet", rows, AWBC_SCHEMA)
    write_table(out / "sarm_progress.parquet", sarm, SARM_SCHEMA)

    for a in annotations:
        if opts.mcap:
            write_reward_mcap(out / f"{a.episode}.mcap", a, engine.model_id)
        if opts.plots:
            t_s = (a.tick_ns - a.tick_ns[0]) / NS
            episode_plot(out / f"{a.episode}.png", a.episode, t_s, a.progress, np.nan_to_num(a.completion),
                         a.advantage, a.valid)
        if opts.emit_labels is not None:
            emit_pseudo_labels(out / "labels" / f"{a.episode}.labels.json", a, opts.emit_labels)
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


def emit_pseudo_labels(path: Path, a: EpisodeAnnotation, confidence: float) -> Path:
    """Labels in the training format where the model is confident (>= confidence), null elsewhere."""
    probs = a.probs[1:]
    labels = [None if np.isnan(p).any() or p.max() < confidence else int(p.argmax()) - 1 for p in probs]
    completion = (np.nan_to_num(a.completion) >= 0.5).astype(int)
    return write_labels(path, a.episode, a.tick_ns, labels, a.success, "pseudo", completion=completion)
