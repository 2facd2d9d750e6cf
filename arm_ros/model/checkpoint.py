"""Checkpoints: a directory with `model.safetensors` (weights) and `config.json` (ModelConfig plus
training provenance). Loading checks the config against the weights and against what the caller
expects, naming the field that differs."""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from arm_ros.core.atomic import atomic_path
from arm_ros.core.errors import ArmError
from arm_ros.model.config import ModelConfig
from arm_ros.model.network import ArmModel

WEIGHTS, CONFIG = "model.safetensors", "config.json"


def save_checkpoint(model: ArmModel, path: str | Path, extra: dict | None = None) -> Path:
    path = Path(path)
    with atomic_path(path, directory=True) as tmp:
        tmp.mkdir()
        state = {k: v.detach().contiguous().to(torch.float32) for k, v in model.trainable_state_dict().items()}
        save_file(state, tmp / WEIGHTS)
        (tmp / CONFIG).write_text(json.dumps({"config": model.cfg.to_dict(), **(extra or {})}, indent=2))
    return path


def model_id(path: str | Path) -> str:
    """Checkpoint name plus the first 8 hex digits of its weights' sha256."""
    path = Path(path)
    digest = hashlib.sha256((path / WEIGHTS).read_bytes()).hexdigest()[:8]
    return f"{path.name}@{digest}"


def load_config(path: str | Path) -> tuple[ModelConfig, dict]:
    path = Path(path)
    if not (path / CONFIG).is_file() or not (path / WEIGHTS).is_file():
        raise ArmError(f"{path}: not an arm_ros checkpoint (needs {CONFIG} and {WEIGHTS})")
    try:
        meta = json.loads((path / CONFIG).read_text())
        cfg = ModelConfig.from_dict(meta["config"])
    except (ValueError, KeyError, TypeError) as exc:
        raise ArmError(f"{path / CONFIG}: bad checkpoint config: {exc}") from None
    return cfg, meta


def _plain(value: object) -> object:
    return tuple(value) if isinstance(value, (list, tuple)) else value


def load_checkpoint(path: str | Path, expect: dict | None = None, clip_path: str | None = None) -> ArmModel:
    """Load a checkpoint; `expect` maps config fields to the values the caller needs (e.g. cameras)."""
    path = Path(path)
    cfg, _ = load_config(path)
    if clip_path:
        cfg.clip_path = clip_path
    for key, value in (expect or {}).items():
        have = getattr(cfg, key)
        if _plain(have) != _plain(value):
            raise ArmError(f"{path}: checkpoint config field {key!r} is {have!r}, expected {value!r}")
    model = ArmModel(cfg)
    weights = load_file(path / WEIGHTS)
    own = model.trainable_state_dict()
    missing = sorted(set(own) - set(weights))
    unexpected = sorted(set(weights) - set(own))
    if missing or unexpected:
        raise ArmError(f"{path}: weights do not match config.json (missing {missing[:3]}, unexpected {unexpected[:3]})")
    for key, tensor in weights.items():
        if tensor.shape != own[key].shape:
            raise ArmError(f"{path}: weight {key} has shape {tuple(tensor.shape)}, config implies "
                           f"{tuple(own[key].shape)} (check d_model, n_layers, cnn_width, image_size)")
    model.load_state_dict(weights, strict=False)
    return model.eval()
