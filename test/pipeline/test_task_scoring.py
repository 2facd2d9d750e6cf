"""Each episode scored as its own task: the instruction reaches the network (swapping it changes the
outputs), each task's reconstruction statistics are used (MIMO and causal), a mixed folder annotated
gives each bag its own task, a cnn model refuses an instruction it does not know and a clip model
embeds one."""
from __future__ import annotations

import shutil

import numpy as np
import pyarrow.parquet as pq
import pytest

from arm_ros.cli import main
from arm_ros.core.errors import ArmError
from arm_ros.core.progress import accumulate
from arm_ros.core.sampling import Sampling
from arm_ros.model.checkpoint import save_checkpoint
from arm_ros.pipeline.annotate import AnnotateOptions, EncodedEpisode, annotate_episodes
from arm_ros.pipeline.cache import read_steps
from arm_ros.pipeline.engine import load_engine
from arm_ros.testing.clip_random import save_random_clip
from arm_ros.testing.models import small_model
from arm_ros.testing.synthetic import SyntheticSpec, write_synthetic
from arm_ros.testing.tasks import save_task_model, set_bag_task

TASKS = ("insert the peg", "transfer the cube")


@pytest.fixture(scope="module")
def steps(tmp_path_factory, trossen):
    bag = write_synthetic(tmp_path_factory.mktemp("bag") / "ep", trossen, SyntheticSpec(duration_s=9.0))
    return read_steps(bag, trossen, (32, 24), Sampling())


def test_swapping_the_instruction_changes_the_output(tmp_path, steps):
    save_task_model(tmp_path / "m", TASKS, (5.0, 5.0))
    engine = load_engine(tmp_path / "m")
    feats = engine.encode(steps.images)[None, :5]
    states = steps.state[None, :5]
    a = engine.forward(feats, states, engine.task_of(TASKS[0]).index)
    b = engine.forward(feats, states, engine.task_of(TASKS[1]).index)
    assert np.abs(a[0] - b[0]).max() > 1e-4 and np.abs(a[1] - b[1]).max() > 1e-4
    again = engine.forward(feats, states, 0)
    np.testing.assert_array_equal(a[0], again[0])


def test_each_task_statistics_are_used_offline_and_causally(tmp_path, steps):
    """Identical network outputs for both tasks (one embedding), no completion anchor: the progress is the
    accumulated steps over each task's own reference count, 4 and 12."""
    save_task_model(tmp_path / "m", TASKS, (4.0, 12.0), same_embedding=True, never_complete=True)
    engine = load_engine(tmp_path / "m")
    episode = EncodedEpisode("ep", steps, engine.encode(steps.images))
    for mode in ("mimo", "causal"):
        a, b = (annotate_episodes(engine, [EncodedEpisode(**{**episode.__dict__, "task": t})], AnnotateOptions(mode))[0]
                for t in TASKS)
        np.testing.assert_allclose(a.probs, b.probs, atol=1e-6)
        raw = accumulate(np.nan_to_num(a.probs[1:]), 0.5)
        np.testing.assert_allclose(a.progress, np.clip(raw / 4, 0, 1), atol=1e-5)
        np.testing.assert_allclose(b.progress, np.clip(raw / 12, 0, 1), atol=1e-5)
        assert b.progress[-1] < a.progress[-1] and (a.task, b.task) == TASKS


def test_a_mixed_folder_gives_each_bag_its_own_task(tmp_path, trossen, capsys):
    save_task_model(tmp_path / "m", TASKS, (4.0, 12.0))
    folder = tmp_path / "mixed"
    for name in ("ins_1", "cube_1", "cube_2"):
        write_synthetic(folder / name, trossen, SyntheticSpec(duration_s=7.0))
    set_bag_task(folder / "ins_1", TASKS[0])
    set_bag_task(folder / "cube_1", TASKS[1])
    task_map = tmp_path / "tasks.yaml"
    task_map.write_text(f"'cube_*': {TASKS[1]}\n'ins_1': {TASKS[1]}\n")  # metadata says ins_1 is insertion ...
    out = tmp_path / "out"
    common = ["--model", str(tmp_path / "m"), "--preset", "trossen_aloha", "--cache", str(tmp_path / "cache"),
              "--no-plots", "--no-mcap"]
    shutil.move(folder / "cube_2", tmp_path / "cube_2")  # ... cube_2 waits: it has no task of its own
    assert main(["annotate", str(folder), "--out", str(out), *common]) == 0
    printed = capsys.readouterr().out
    assert f"task '{TASKS[0]}': 1 episode\n" in printed and f"task '{TASKS[1]}': 1 episode\n" in printed
    engine = load_engine(tmp_path / "m")

    def scored_as(out, name, task):
        """The bag's progress in `out` is what the engine gives it scored as `task`."""
        table = pq.read_table(out / "progress.parquet").to_pydict()
        s = read_steps(folder / name, trossen, (32, 24), Sampling())
        (want,) = annotate_episodes(engine, [EncodedEpisode(name, s, engine.encode(s.images), task=task)],
                                    AnnotateOptions())
        got = [p for e, p in zip(table["episode"], table["progress"]) if e == name]
        return np.allclose(got, want.progress, atol=1e-6)

    assert scored_as(out, "ins_1", TASKS[0]) and scored_as(out, "cube_1", TASKS[1])
    assert not scored_as(out, "ins_1", TASKS[1])
    shutil.move(tmp_path / "cube_2", folder / "cube_2")
    assert main(["annotate", str(folder), "--out", str(tmp_path / "out2"), *common]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "cube_2: no task instruction" in err and TASKS[0] in err
    assert main(["annotate", str(folder), "--out", str(tmp_path / "out3"), "--task-map", str(task_map), *common]) == 0
    assert "task '" not in capsys.readouterr().out  # one task: the summary stays as before
    assert scored_as(tmp_path / "out3", "ins_1", TASKS[1])  # the map wins over ins_1's metadata
    assert scored_as(tmp_path / "out3", "cube_2", TASKS[1])


def test_a_cnn_model_refuses_an_unknown_instruction_in_one_line_naming_the_known_ones(tmp_path):
    save_task_model(tmp_path / "m", TASKS, (4.0, 12.0))
    engine = load_engine(tmp_path / "m")
    with pytest.raises(ArmError) as err:
        engine.task_of("fold the towel")
    assert "'fold the towel' is not one of the checkpoint's tasks" in str(err.value)
    assert all(t in str(err.value) for t in TASKS) and "\n" not in str(err.value)
    with pytest.raises(ArmError, match="not one of the checkpoint's tasks"):
        load_engine(tmp_path / "m", task="fold the towel")
    with pytest.raises(ArmError, match="no task given and the checkpoint has 2"):
        engine.task_of()


def test_a_clip_model_embeds_a_new_instruction_with_the_pooled_statistics(tmp_path, steps):
    clip = save_random_clip(tmp_path / "clip")
    model = small_model(encoder="clip", clip_path=str(clip), image_size=(32, 32), tasks=TASKS,
                        task_ref_progress_steps=(4.0, 12.0), task_regress_fractions=(0.3, 0.6),
                        ref_progress_steps=7.0, regress_fraction=0.5)
    save_checkpoint(model, tmp_path / "m")
    engine = load_engine(tmp_path / "m", task="fold the towel")
    new = engine.default_task
    assert new.index == 2 and (new.ref_steps, new.regress_fraction) == (7.0, 0.5)
    assert "not one of the checkpoint's tasks" in new.note and "CLIP" in new.note
    assert engine.task_of("fold the towel") is new and engine.task_of(TASKS[1]).ref_steps == 12.0
    expect = engine.model.encoder.embed_text(["fold the towel"])[0]
    assert np.allclose(engine.model.encoder.task_features[2].numpy(), expect.numpy(), atol=1e-6)
    rng = np.random.default_rng(0)
    feats = engine.encode(rng.integers(0, 256, (5, 3, 32, 32, 3), dtype=np.uint8))[None]
    states = rng.normal(size=(1, 5, 14)).astype(np.float32)
    assert np.abs(engine.forward(feats, states, 2)[1] - engine.forward(feats, states, 0)[1]).max() > 1e-5
