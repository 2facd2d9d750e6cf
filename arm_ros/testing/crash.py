"""Crash tests: run an `arm` command, SIGKILL it at chosen moments, run it again until it finishes,
and compare what it left with what a run that was never killed wrote (test/pipeline/test_crash.py,
test/training/test_resume.py and bench/crash_bench.py).

Moments are of two kinds. A time: drawn uniformly over a clean run's length (measured first), the
parent sends SIGKILL when it comes. A write: the n-th atomic write of a run from an empty output
(`core.atomic.fsync_path`, which every output passes through once it is fully written and before it
is renamed into place), where the child SIGKILLs itself: the worst moment, with a whole temporary
and the old output still in place, which a time drawn at random rarely hits.

Kills run as sequences: each starts from an empty output (and cache); it is killed, restarted,
killed again, ... and its last restart runs to the end, then every output file and the cache are
compared with the clean run's and checked for stray files. A restart that finishes before its moment
ends the sequence (its moment goes to the next one). Two launchers: `subprocess_launcher` runs
`python -m arm_ros.cli` (the bench: what a user runs), `fork_launcher` forks from a server that has
already imported torch and the package (the tests: each start costs no import, about 6 s here).
"""
from __future__ import annotations

import json
import math
import multiprocessing
import os
import random
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

KILL_ENV = "ARM_CRASH_KILL_AT_WRITE"  # in the child: SIGKILL itself at this atomic write (1-based)
RECORD_ENV = "ARM_CRASH_RECORD"  # in the child: append each atomic write's path to this file
PRELOAD = ["torch", "torch._dynamo", "arm_ros.cli.main", "arm_ros.pipeline.annotate", "arm_ros.training.train", "arm_ros.io.plots"]  # torch._dynamo: AdamW imports it on first use (5 s)
TIMING_KEYS = frozenset({"seconds", "ms_per_step", "cpu_ms_per_step"})  # wall-clock fields of a history row


def _instrument() -> None:
    """In the child: spy on every atomic write (record it, and SIGKILL this process at the one asked for)."""
    from arm_ros.core import atomic

    kill_at, record = int(os.environ.get(KILL_ENV, "0")), os.environ.get(RECORD_ENV)
    real, count = atomic.fsync_path, [0]

    def spy(path: Path) -> None:
        count[0] += 1
        if record:
            with open(record, "a") as f:
                f.write(f"{path.parent.parent / path.name}\n")  # the destination, not the temporary
        if count[0] == kill_at:
            os.kill(os.getpid(), signal.SIGKILL)
        real(path)

    atomic.fsync_path = spy


def child_main(argv: Sequence[str], log: str | None = None) -> int:
    """`arm ARGV` with atomic writes spied on (the fork launcher's target and `python -m` of this module)."""
    if log:
        fd = os.open(log, os.O_WRONLY | os.O_CREAT | os.O_APPEND)
        os.dup2(fd, 1)
        os.dup2(fd, 2)
    _instrument()
    from arm_ros.cli.main import main

    return main(list(argv))


def _fork_target(argv: Sequence[str], log: str, env: dict[str, str]) -> None:
    os.environ.update(env)
    sys.exit(child_main(argv, log))


class Run:
    """A started command: its pid, whether it is still running, its exit code, SIGKILL."""

    def __init__(self, proc) -> None:  # noqa: ANN001 - a Popen or a multiprocessing Process
        self.proc = proc

    def poll(self) -> int | None:
        if isinstance(self.proc, subprocess.Popen):
            return self.proc.poll()
        return self.proc.exitcode

    def kill(self) -> None:
        """SIGKILL it; one that ended between the caller's poll and now (a forkserver child is reaped by the
        server, so its pid can be gone) is left to `wait` for its exit code."""
        try:
            os.kill(self.proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass

    def wait(self, timeout: float) -> int:
        if isinstance(self.proc, subprocess.Popen):
            return self.proc.wait(timeout)
        self.proc.join(timeout)
        code = self.proc.exitcode
        if code is None:
            raise TimeoutError(f"pid {self.proc.pid} still running after {timeout} s")
        self.proc.close()  # its pipe and sentinel, not left for the resource tracker
        return code


Launcher = Callable[[Sequence[str], Path, dict[str, str]], Run]


def subprocess_launcher(argv: Sequence[str], log: Path, env: dict[str, str]) -> Run:
    """`python -m arm_ros.cli ARGV` (through this module when a write is to be spied on)."""
    module = "arm_ros.testing.crash" if env else "arm_ros.cli"
    with open(log, "ab") as f:
        return Run(subprocess.Popen([sys.executable, "-m", module, *argv], stdout=f, stderr=f,
                                    env={**os.environ, **env}))


def fork_launcher() -> Launcher:
    """A launcher forking from a server that imported PRELOAD once (it never ran torch's thread pool,
    so forking from it is safe): each start costs no import."""
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(PRELOAD)

    def launch(argv: Sequence[str], log: Path, env: dict[str, str]) -> Run:
        proc = ctx.Process(target=_fork_target, args=(list(argv), str(log), env))
        proc.start()
        return Run(proc)

    return launch


@dataclass
class Moment:
    """When to kill: after `seconds`, or at the `write`-th atomic write of a run from an empty output."""

    seconds: float | None = None
    write: int | None = None
    what: str = ""  # the write's destination, for the report

    def __str__(self) -> str:
        return f"{self.seconds:.2f} s" if self.seconds is not None else f"write {self.write} ({self.what})"


@dataclass
class CrashReport:
    kills: int = 0
    sequences: int = 0
    equal: int = 0  # sequences whose final outputs equal the clean run's
    kills_equal: int = 0  # kills in those sequences
    runs: int = 0
    clean_s: float = 0.0
    wall_s: float = 0.0
    stray: list[str] = field(default_factory=list)
    differences: list[str] = field(default_factory=list)
    log: list[str] = field(default_factory=list)  # one line per kill or finished run


def run_to_end(launch: Launcher, argv: Sequence[str], log: Path, env: dict[str, str] | None = None,
               timeout: float = 600) -> tuple[int, float]:
    t0 = time.monotonic()
    code = launch(argv, log, env or {}).wait(timeout)
    return code, time.monotonic() - t0


def run_until(launch: Launcher, argv: Sequence[str], log: Path, moment: Moment,
              timeout: float = 600) -> tuple[int | None, float]:
    """Run until `moment` and SIGKILL it then: (None if it was killed, else its exit code, the seconds it ran)."""
    env = {KILL_ENV: str(moment.write)} if moment.write is not None else {}
    t0 = time.monotonic()
    run = launch(argv, log, env)
    if moment.write is not None:
        code = run.wait(timeout)
        return (None if code == -signal.SIGKILL else code), time.monotonic() - t0
    deadline = t0 + moment.seconds
    while run.poll() is None and time.monotonic() < deadline:
        time.sleep(min(0.005, max(0.0, deadline - time.monotonic())))
    if run.poll() is None:
        run.kill()
        code = run.wait(timeout)  # it may have finished just before the signal
        return (None if code == -signal.SIGKILL else code), time.monotonic() - t0
    return run.wait(timeout), time.monotonic() - t0


def record_writes(launch: Launcher, argv: Sequence[str], log: Path, record: Path) -> tuple[list[str], float]:
    """A clean run with its atomic writes recorded: (the destinations in order, the run's seconds)."""
    record.unlink(missing_ok=True)
    code, seconds = run_to_end(launch, argv, log, {RECORD_ENV: str(record)})
    if code != 0:
        raise RuntimeError(f"the clean run failed ({code}); see {log}")
    return record.read_text().splitlines(), seconds


def kill_sequences(launch: Launcher, argv: Sequence[str], reset: Callable[[], None], check: Callable[[], list[str]],
                   moments: list[Moment], log: Path, seconds: float, seed: int = 0) -> CrashReport:
    """Kill `argv` at each of `moments` in sequences (module docstring): `reset` empties the outputs
    before each sequence, `check` lists how the outputs differ from the clean run's after it. A time
    moment that a run from an empty output outlives is drawn again, over that run's length."""
    rng, report, t0 = random.Random(seed), CrashReport(clean_s=seconds), time.monotonic()
    pending = list(moments)
    while pending:
        reset()
        report.sequences += 1
        kills, fresh, finished = 0, True, False
        while pending:
            moment = pending[0]
            if moment.write is not None and not fresh:
                break  # a write moment counts writes from an empty output: it starts the next sequence
            code, ran = run_until(launch, argv, log, moment)
            report.runs += 1
            if code is not None:  # finished before the moment
                if code != 0:
                    report.differences.append(f"a run exited {code} (see {log})")
                    return report
                report.log.append(f"  finished before {moment}")
                if fresh:  # a clean run, shorter than the one measured (a busier machine then): draw again
                    pending[0] = Moment(seconds=rng.uniform(0, ran))
                finished = True
                break
            pending.pop(0)
            kills, fresh = kills + 1, False
            report.log.append(f"  killed at {moment}")
        if not finished:
            report.runs += 1
            code, _ = run_to_end(launch, argv, log)
            if code != 0:
                report.differences.append(f"the final run exited {code} (see {log})")
                return report
        report.kills += kills
        differences = check()
        report.log.append(f"sequence {report.sequences}: {kills} kills, "
                          f"{'equal' if not differences else 'DIFFERENT'}")
        if differences:
            report.differences += differences
        else:
            report.equal += 1
            report.kills_equal += kills
    report.wall_s = time.monotonic() - t0
    return report


def write_index(writes: Sequence[str], key: str, occurrence: int = 0) -> int:
    """The index of the `occurrence`-th write (-1: the last) whose destination contains `key`."""
    found = [i for i, w in enumerate(writes) if key in w]
    if not found:
        raise ValueError(f"no write matches {key!r}: {writes}")
    return found[occurrence]


def plan(writes: Sequence[str], inside: Sequence[int], n: int, seconds: float, seed: int = 0) -> list[Moment]:
    """`n` moments: inside each write of `inside` (indexes into `writes`, a clean run's), then times
    drawn uniformly over `seconds` (seeded)."""
    rng = random.Random(seed)
    out = [Moment(write=i + 1, what=writes[i]) for i in inside]
    return out + [Moment(seconds=rng.uniform(0, seconds)) for _ in range(n - len(out))]


# --- comparing outputs ------------------------------------------------------------------------------

def files(root: Path) -> list[str]:
    """Every file and empty directory under `root`, relative, sorted."""
    out = []
    for dirpath, dirs, names in os.walk(root):
        rel = Path(dirpath).relative_to(root)
        out += [str(rel / n) for n in names]
        if not dirs and not names and Path(dirpath) != root:
            out.append(str(rel) + "/")
    return sorted(out)


def close(a: object, b: object, where: str, tol: float = 1e-6, skip: frozenset[str] = frozenset()) -> Iterator[str]:
    """How two decoded values differ: ints, strings and bools exactly, floats within `tol` (NaN equals
    NaN), containers element by element; keys in `skip` (wall-clock fields) are not compared."""
    if isinstance(a, dict) and isinstance(b, dict):
        if set(a) - skip != set(b) - skip:
            yield f"{where}: keys {sorted(set(a) ^ set(b))} differ"
            return
        for k in a:
            if k not in skip:
                yield from close(a[k], b[k], f"{where}.{k}", tol, skip)
    elif isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        if len(a) != len(b):
            yield f"{where}: length {len(a)} != {len(b)}"
            return
        for i, (x, y) in enumerate(zip(a, b)):
            yield from close(x, y, f"{where}[{i}]", tol, skip)
    elif isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        yield from _arrays(np.asarray(a), np.asarray(b), where, tol)
    elif isinstance(a, float) or isinstance(b, float):
        if not (isinstance(a, (int, float)) and isinstance(b, (int, float))) or not (
                (math.isnan(a) and math.isnan(b)) or abs(a - b) <= tol):
            yield f"{where}: {a!r} != {b!r}"
    elif a != b:
        yield f"{where}: {a!r} != {b!r}"


def _arrays(a: np.ndarray, b: np.ndarray, where: str, tol: float) -> Iterator[str]:
    if a.shape != b.shape or a.dtype != b.dtype:
        yield f"{where}: {a.dtype}{a.shape} != {b.dtype}{b.shape}"
    elif a.dtype.kind == "f":
        if not np.allclose(a, b, rtol=0, atol=tol, equal_nan=True):
            yield f"{where}: differs by up to {np.nanmax(np.abs(a.astype(np.float64) - b)):.3g}"
    elif not np.array_equal(a, b):
        yield f"{where}: {int((a != b).sum())} of {a.size} values differ"


def _decoded(path: Path) -> object:
    """A file's content in a comparable form, by its kind."""
    suffix = path.suffix
    if suffix == ".parquet":
        import pyarrow.parquet as pq

        table = pq.read_table(path)
        return {"schema": str(table.schema), **{c: table.column(c).to_numpy(zero_copy_only=False)
                                                 if table.column(c).type.num_fields == 0
                                                 else table.column(c).to_pylist() for c in table.column_names}}
    if suffix == ".json":
        return json.loads(path.read_text())
    if suffix == ".npz":
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    if suffix == ".npy":
        return np.load(path, allow_pickle=False)
    if suffix == ".mcap":
        return _messages(path)
    if suffix == ".safetensors":
        from safetensors.numpy import load_file

        return load_file(path)
    return path.read_bytes()


def _messages(path: Path) -> list:
    """Every message of an MCAP file, decoded: (topic, log time, fields)."""
    from arm_ros.io.reader import Reader
    from arm_ros.io.typestore import typestore

    store = typestore()
    with Reader(path) as reader:
        return [(c.topic, t, _plain(store.deserialize_cdr(raw, c.msgtype)))
                for c, t, raw in reader.messages()]


def _plain(msg: object) -> object:
    if hasattr(msg, "__dataclass_fields__"):
        return {k: _plain(getattr(msg, k)) for k in msg.__dataclass_fields__}
    if isinstance(msg, (list, tuple)):
        return [_plain(v) for v in msg]
    return msg


def compare_trees(ref: Path, out: Path, skip: frozenset[str] = TIMING_KEYS, tol: float = 1e-6) -> list[str]:
    """How the files under `out` differ from those under `ref`: missing or stray files (temporaries
    included), then each file's decoded content (module docstring)."""
    have, want = files(out), files(ref)
    diffs = [f"{out}: stray {p}" for p in sorted(set(have) - set(want))]
    diffs += [f"{out}: missing {p}" for p in sorted(set(want) - set(have))]
    for rel in sorted(set(have) & set(want)):
        if not rel.endswith("/"):
            diffs += list(close(_decoded(ref / rel), _decoded(out / rel), f"{out.name}/{rel}", tol, skip))
    return diffs


if __name__ == "__main__":
    sys.exit(child_main(sys.argv[1:]))
