"""`arm annotate --ray` on a real local Ray cluster (2 CPUs, one cluster for the module): the outputs equal
the single-process run's, a worker killed mid-bag is retried, a corrupt bag is reported once, resume
skips finished bags."""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import ray

from arm_ros.cli import main
from arm_ros.core.resources import resolve_model
from arm_ros.pipeline.annotate import AnnotateOptions, annotate
from arm_ros.pipeline.distributed import CRASH_ENV, RayRunner
from arm_ros.pipeline.engine import load_engine

pytestmark = pytest.mark.ray

BAGS = Path(__file__).resolve().parents[2] / "bags"
TABLES = ("progress.parquet", "awbc_weights.parquet", "sarm_progress.parquet")
SAMPLES = ["episode_0900_regrasp", "episode_0901_drop", "episode_0902_stall"]


@pytest.fixture(scope="module")
def cluster():
    """One local cluster for every test here; `--ray local` finds Ray initialised and uses it."""
    ray.init(num_cpus=2, include_dashboard=False, object_store_memory=100 * 2**20, log_to_driver=False)
    yield ray
    ray.shutdown()


@pytest.fixture(scope="module")
def bags(tmp_path_factory):
    root = tmp_path_factory.mktemp("bags")
    for name in SAMPLES:
        shutil.copytree(BAGS / name, root / name)
    return root


def _annotate(bags: Path, out: Path, cache: Path, *extra: str) -> int:
    """The CLI over the bags, with its own step/feature cache so each run decodes and encodes itself."""
    return main(["annotate", str(bags), "--preset", "trossen_aloha", "--out", str(out), "--cache", str(cache),
                 "--no-plots", *extra])


@pytest.fixture(scope="module")
def single(tmp_path_factory, bags):
    """The reference: the single-process run."""
    out = tmp_path_factory.mktemp("single")
    assert _annotate(bags, out, out / "cache") == 0
    return out


def assert_same_tables(a: Path, b: Path) -> None:
    """Every column of the three tables: integers and strings exactly, floats within 1e-6 (NaN where NaN)."""
    for table in TABLES:
        ta, tb = pq.read_table(a / table), pq.read_table(b / table)
        assert ta.schema.equals(tb.schema) and ta.num_rows == tb.num_rows > 0, table
        for col in ta.column_names:
            x, y = ta.column(col).to_numpy(zero_copy_only=False), tb.column(col).to_numpy(zero_copy_only=False)
            if x.dtype.kind == "f":
                assert np.array_equal(np.isnan(x), np.isnan(y)), f"{table}:{col} NaN positions"
                assert np.nanmax(np.abs(x - y), initial=0.0) <= 1e-6, f"{table}:{col}"
            else:
                assert (x == y).all(), f"{table}:{col}"


def test_ray_local_equals_single_process(cluster, bags, single, tmp_path):
    out = tmp_path / "ray"
    assert _annotate(bags, out, tmp_path / "cache", "--ray", "local") == 0
    assert_same_tables(single, out)
    assert not (out / ".parts").exists() and not (single / ".parts").exists()  # all done: nothing to resume
    assert all((out / f"{n}.mcap").stat().st_size > 1000 for n in SAMPLES)


def test_worker_killed_mid_bag_is_retried(cluster, bags, single, tmp_path, monkeypatch):
    marker = tmp_path / "crashed"
    monkeypatch.setenv(CRASH_ENV, f"episode_0901_drop:{marker}")
    out = tmp_path / "ray"
    assert _annotate(bags, out, tmp_path / "cache", "--ray", "local") == 0
    assert marker.is_file()  # the worker did exit on the bag's first try
    assert_same_tables(single, out)


def test_worker_dying_past_its_retries_fails_that_bag_only(cluster, bags, trossen, tmp_path, monkeypatch):
    engine = load_engine(resolve_model(None))
    monkeypatch.setenv(CRASH_ENV, f"episode_0901_drop:{tmp_path / 'crashed'}")
    runner = RayRunner("local", max_retries=0)
    annotations, failures = annotate([bags], tmp_path / "out", engine, trossen, AnnotateOptions(plots=False),
                                     cache_dir=tmp_path / "cache", runner=runner)
    assert [a.episode for a in annotations] == ["episode_0900_regrasp", "episode_0902_stall"]
    (bag, error), = failures.items()
    assert bag.endswith("episode_0901_drop") and "a Ray worker died on every try (1 of 1" in error
    assert "\n" not in error


def test_corrupt_bag_is_reported_once(cluster, bags, tmp_path, capsys):
    mixed = tmp_path / "mixed"
    shutil.copytree(bags / "episode_0901_drop", mixed / "good")
    (mixed / "broken.mcap").write_bytes(b"\x89MCAP0\r\n" + b"\x00" * 64)
    assert _annotate(mixed, tmp_path / "out", tmp_path / "cache", "--ray", "local") == 1
    err = capsys.readouterr().err
    assert err.count("skipped ") == 1 and "broken.mcap: cannot open bag" in err
    assert pq.read_table(tmp_path / "out" / "progress.parquet").column("episode").unique().to_pylist() == ["good"]


class Interrupted(Exception):
    pass


def test_interrupted_run_resumes_with_only_the_unfinished_bags(cluster, bags, single, trossen, tmp_path):
    out, engine, opts = tmp_path / "out", load_engine(resolve_model(None)), AnnotateOptions(plots=False)

    def interrupt(_):
        raise Interrupted  # as Ctrl-C would, right after the first bag's part file is saved

    with pytest.raises(Interrupted):
        annotate([bags], out, engine, trossen, opts, cache_dir=tmp_path / "cache",
                 runner=RayRunner("local"), on_episode=interrupt)
    first = [p.name.split(".")[0] for p in (out / ".parts").glob("*.npz")]
    assert len(first) == 1
    seen = []
    annotate([bags], out, engine, trossen, opts, cache_dir=tmp_path / "cache",
             runner=RayRunner("local"), on_episode=lambda a: seen.append(a.episode))
    assert sorted(seen + first) == SAMPLES and len(seen) == 2
    assert_same_tables(single, out)
