"""The bundled default checkpoint, used wherever `--model` (or the `model_path` parameter) is omitted."""
from __future__ import annotations

from pathlib import Path

from arm_ros.errors import ArmError
from arm_ros.resources import share_dir

DEFAULT_MODEL = "arm_sim_cnn"


def resolve_model(path: str | Path | None) -> Path:
    if path:
        return Path(path).expanduser()
    bundled = share_dir() / "models" / DEFAULT_MODEL
    if not bundled.is_dir():
        raise ArmError(f"bundled model {bundled} is missing; pass --model CHECKPOINT")
    return bundled
