"""Task instructions in bags and models for tests: a rosbag2 metadata.yaml's custom_data entry, and
a small cnn model that knows several tasks."""
from __future__ import annotations

from pathlib import Path

import torch
import yaml

from arm_ros.model.checkpoint import save_checkpoint
from arm_ros.model.network import ArmModel
from arm_ros.testing.models import small_model


def set_bag_task(bag: Path, task: str) -> Path:
    """Write `custom_data: {task: ...}` into the bag's metadata.yaml, as rosbag2 keeps users' data."""
    meta = Path(bag) / "metadata.yaml"
    data = yaml.safe_load(meta.read_text())
    data["rosbag2_bagfile_information"]["custom_data"] = {"task": task}
    meta.write_text(yaml.safe_dump(data, sort_keys=False))
    return bag


def save_task_model(path: Path, tasks: tuple[str, ...], ref_steps: tuple[float, ...], *,
                    same_embedding: bool = False, never_complete: bool = False, **kw: object) -> ArmModel:
    """A small cnn model of `tasks` with per-task reference step counts `ref_steps`, saved at `path`.
    `same_embedding` gives every task the first one's embedding (identical outputs, so only the
    statistics differ); `never_complete` drives the completion head to 0 (no anchor: progress is the
    accumulated steps over the task's reference count)."""
    model = small_model(tasks=tasks, task_ref_progress_steps=ref_steps,
                        task_regress_fractions=(0.5,) * len(tasks), **kw)
    with torch.no_grad():
        if same_embedding:
            model.encoder.task_embedding.weight[:] = model.encoder.task_embedding.weight[0]
        if never_complete:
            model.aggregator.completion_head[-1].bias.fill_(-20.0)
    save_checkpoint(model, path)
    return model
