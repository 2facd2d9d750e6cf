"""`arm annotate --ray`: the per-bag work of `annotate` on a Ray cluster (plain Ray actors).

The driver runs `annotate()` as usual (finding bags, skipping finished ones, part files, failures,
the dataset-wide outputs); only its runner changes. `RayRunner` starts a pool of actors that each
load the model once (`num_gpus=1` each when the cluster has GPUs, else `threads` CPUs each) and
hands them one bag at a time, two in flight per actor so an actor never waits for the driver.
Every actor calls `annotate_jobs` (and through it `annotate_episodes`), the function the local loop
calls, and returns the bag's `EpisodeAnnotation` (kilobytes: per-tick outputs and control-frame
stamps), never images or features. Bags and the step cache are read from paths every node can reach
(a shared filesystem).

Failures: an actor process that dies mid-bag (OOM, node loss, a kill) is restarted by Ray and
the bag retried up to `max_retries` times; a bag that fails for its own reasons (an ArmError:
corrupt, unmapped, no valid tick) comes back as its error message, so Ray never retries it.
"""
from __future__ import annotations

import os
import time
from collections import deque
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

from arm_ros.core.errors import ArmError
from arm_ros.core.presets import Preset
from arm_ros.core.sampling import Sampling
from arm_ros.pipeline.annotate import AnnotateOptions, BagJob, annotate_jobs
from arm_ros.pipeline.annotation import EpisodeAnnotation
from arm_ros.pipeline.engine import Engine, load_engine

IN_FLIGHT = 2  # bags queued per actor: one running, one waiting
CRASH_ENV = "ARM_RAY_CRASH_ONCE"  # test hook "BAG_NAME:MARKER_FILE": the worker exits on that bag once


@dataclass(frozen=True)
class WorkerSetup:
    """What each actor needs to build its own Engine (the driver's, on the actor's device) and run
    `annotate_jobs`; sent once per actor."""

    model_path: str
    precision: str  # the driver's resolved precision, so "auto" cannot pick differently per node
    encoder_backend: str
    clip_path: str | None
    task: str | None
    device: str
    threads: int
    preset: Preset
    opts: AnnotateOptions
    sampling: Sampling
    cache_dir: str | None
    crash_once: str | None = None


class AnnotateWorker:
    """A Ray actor: one Engine (the model loaded once), one bag per call."""

    def __init__(self, setup: WorkerSetup) -> None:
        self.setup = setup
        self.engine = load_engine(setup.model_path, device=setup.device, threads=setup.threads,
                                  precision=setup.precision, clip_path=setup.clip_path,
                                  encoder_backend=setup.encoder_backend, task=setup.task)

    def weights_id(self) -> str:
        """The id of the weights this actor loaded (not of its device or backend): the driver's, or refused."""
        return self.engine.weights_id

    def run(self, job: BagJob) -> EpisodeAnnotation | str:
        """The bag's annotation, or its error message when the bag itself is bad."""
        self._crash_hook(job.name)
        s = self.setup
        (_, result), = annotate_jobs([job], self.engine, s.preset, s.opts, s.sampling, s.cache_dir)
        return result

    def _crash_hook(self, name: str) -> None:
        """Tests kill a worker mid-run: on the named bag's first try (no marker file yet) exit hard."""
        if self.setup.crash_once:
            target, marker = self.setup.crash_once.split(":", 1)
            if name == target and not os.path.exists(marker):
                Path(marker).touch()
                os._exit(1)


class RayRunner:
    """A `Runner` for `annotate()` that spreads its bags over a Ray cluster.

    `address`: "local" starts a cluster on this machine, "auto" joins the one `ray start` made,
    anything else is a cluster address (host:6379 or ray://host:10001); None (or "") does what
    `ray.init()` does (RAY_ADDRESS, else a running local cluster, else a new one). When Ray is already
    initialised in this process, that cluster is used as it is.
    """

    def __init__(self, address: str | None, *, threads: int = 1, workers: int | None = None,
                 max_retries: int = 3) -> None:
        self.address = address or None
        self.threads = threads
        self.workers = workers
        self.max_retries = max_retries
        self.startup_s = 0.0  # connecting and loading the model on every worker (the bench reports it)

    def __call__(self, jobs: Sequence[BagJob], engine: Engine, preset: Preset, opts: AnnotateOptions,
                 sampling: Sampling, cache_dir: str | Path | None) -> Iterator[tuple[BagJob, EpisodeAnnotation | str]]:
        if not jobs:
            return
        ray = _import_ray()
        t0 = time.perf_counter()
        started = self._connect(ray)
        actors = []
        try:
            gpus = int(ray.cluster_resources().get("GPU", 0))
            setup = self._setup(engine, "cuda" if gpus else "cpu", preset, opts, sampling, cache_dir)
            actors = self._start_actors(ray, setup, gpus, len(jobs), engine.weights_id)
            self.startup_s = time.perf_counter() - t0
            yield from self._dispatch(ray, actors, jobs)
        finally:
            for actor in actors:
                ray.kill(actor)
            if started:
                ray.shutdown()

    def _setup(self, engine: Engine, device: str, preset: Preset, opts: AnnotateOptions, sampling: Sampling,
               cache_dir: str | Path | None) -> WorkerSetup:
        """The driver's engine settings, with absolute paths (workers may run elsewhere)."""
        task = engine.default_task.instruction if engine.default_task else None
        return WorkerSetup(str(Path(engine.model_path).resolve()), engine.encoder.precision,
                           engine.encoder.backend, engine.cfg.clip_path or None, task, device,
                           self.threads, preset, opts, sampling,
                           str(Path(cache_dir).resolve()) if cache_dir is not None else None,
                           os.environ.get(CRASH_ENV))

    def _connect(self, ray) -> bool:
        """Initialise Ray unless this process already has; True when this call did (and shuts it down)."""
        if ray.is_initialized():
            return False
        if self.address == "local":
            ray.init(address="local", include_dashboard=False, log_to_driver=True)
        else:
            ray.init(address=self.address, log_to_driver=True)
        return True

    def _worker_count(self, ray, gpus: int, bags: int) -> int:
        """The pool size: as asked, else one per GPU, else one per `threads` CPUs; never more than the bags."""
        if self.workers:
            return min(self.workers, bags)
        cpus = int(ray.cluster_resources().get("CPU", 1))
        return max(1, min(gpus or cpus // self.threads, bags))

    def _start_actors(self, ray, setup: WorkerSetup, gpus: int, bags: int, weights_id: str) -> list:
        """Start the pool and wait for every actor's model; each must load the driver's checkpoint."""
        worker = ray.remote(AnnotateWorker).options(
            num_cpus=self.threads, num_gpus=1 if gpus else 0, max_restarts=-1, max_task_retries=self.max_retries)
        actors = [worker.remote(setup) for _ in range(self._worker_count(ray, gpus, bags))]
        for got in ray.get([a.weights_id.remote() for a in actors]):
            if got != weights_id:
                raise ArmError(f"{setup.model_path}: a Ray worker loaded model {got}, the driver {weights_id}; "
                               "every node must see the same checkpoint at this path")
        return actors

    def _dispatch(self, ray, actors: list, jobs: Sequence[BagJob]) -> Iterator[tuple[BagJob, EpisodeAnnotation | str]]:
        """Keep IN_FLIGHT bags queued per actor; yield each result as it lands, in completion order."""
        queue = deque(jobs)
        pending: dict = {}  # ObjectRef -> (actor, job)

        def submit(actor) -> None:
            if queue:
                job = queue.popleft()
                pending[actor.run.remote(replace(job, bag=job.bag.resolve()))] = (actor, job)

        for _ in range(IN_FLIGHT):
            for actor in actors:
                submit(actor)
        while pending:
            (ref,), _ = ray.wait(list(pending), num_returns=1)
            actor, job = pending.pop(ref)
            try:
                result = ray.get(ref)
            except ray.exceptions.RayActorError as exc:  # died on every try: report the bag, keep going
                first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
                tries = self.max_retries + 1
                result = f"{job.bag}: a Ray worker died on every try ({tries} of {tries}; last: {first})"
            submit(actor)
            yield job, result


def _import_ray():
    try:
        import ray
    except ImportError:
        raise ArmError("--ray needs Ray: pip install 'arm_ros[ray]' (or the ray line of requirements.txt)") from None
    return ray
