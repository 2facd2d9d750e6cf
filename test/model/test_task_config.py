"""Per-task reconstruction statistics in the model config: one pair per task, checked when made, and
old checkpoints (one pooled pair, like the bundled model) applying it to every task with their id kept."""
from __future__ import annotations

import json
import shutil

import pytest

from arm_ros.core.resources import resolve_model
from arm_ros.model.checkpoint import load_config, model_id
from arm_ros.model.config import ConfigError, ModelConfig

TASKS = ("insert the peg", "transfer the cube")


def test_each_task_has_its_pair_and_an_unknown_instruction_the_pooled_one():
    cfg = ModelConfig(tasks=TASKS, task_ref_progress_steps=(8.0, 30.0), task_regress_fractions=(0.4, 0.7),
                      ref_progress_steps=19.0, regress_fraction=0.55)
    assert cfg.task_statistics(0) == (8.0, 0.4) and cfg.task_statistics(1) == (30.0, 0.7)
    assert cfg.task_statistics(None) == (19.0, 0.55)
    assert ModelConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg


@pytest.mark.parametrize("kw, match", [
    (dict(task_ref_progress_steps=(8.0,), task_regress_fractions=(0.4,)), "one value per task"),
    (dict(task_ref_progress_steps=(8.0, 0.0), task_regress_fractions=(0.4, 0.5)), "must be positive"),
    (dict(tasks=("a", "a")), "distinct non-empty instructions")])
def test_bad_per_task_fields_name_the_field(kw, match):
    with pytest.raises(ConfigError, match=match):
        ModelConfig(**{"tasks": TASKS, **kw})


def test_an_old_checkpoint_applies_its_pair_to_every_task_and_keeps_its_id(tmp_path):
    bundled = resolve_model(None)
    cfg, _ = load_config(bundled)
    assert cfg.task_ref_progress_steps == () and cfg.task_statistics(0) == (cfg.ref_progress_steps, cfg.regress_fraction)
    assert model_id(bundled) == "arm_sim_cnn@a83adad0"  # the id README's demo output shows
    copy = shutil.copytree(bundled, tmp_path / "arm_sim_cnn")
    meta = json.loads((copy / "config.json").read_text())
    meta["config"].update(task_ref_progress_steps=[cfg.ref_progress_steps], task_regress_fractions=[0.5])
    (copy / "config.json").write_text(json.dumps(meta))
    assert model_id(copy) != model_id(bundled)  # once set, the per-task pairs are part of the id
