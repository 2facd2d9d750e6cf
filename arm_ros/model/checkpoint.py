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


def frozen_encoder_digest(model: ArmModel) -> str:
    """sha256 of a frozen encoder's tensors (CLIP's weights and task embedding), which the checkpoint
    does not store: swapping the CLIP weights behind a clip_path changes it; "" for a trained encoder,
    whose weights are in model.safetensors."""
    if model.encoder.trainable:
        return ""
    h = hashlib.sha256()
    tensors = {**dict(model.encoder.named_parameters()), **dict(model.encoder.named_buffers())}
    for name, tensor in sorted(tensors.items()):
        h.update(name.encode())
        h.update(tensor.detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy())
    return h.hexdigest()


# config fields added after checkpoints were published: left out of model_id while empty (their default),
# so an old checkpoint keeps its id
ADDED_FIELDS = ("task_ref_progress_steps", "task_regress_fractions", "step_scale", "task_step_scales", "progress_input",
                "task_success_thresholds")


def model_id(path: str | Path, model: ArmModel | None = None) -> str:
    """Checkpoint name plus 8 hex digits of a sha256 over everything its outputs depend on: the weights,
    the config (less clip_path, a machine's own path, state_order, documentation, and ADDED_FIELDS at
    their empty default) and, given the
    loaded `model`, a frozen encoder's own weights. Published with every ArmReward, so equal ids mean
    equal outputs across machines."""
    path = Path(path)
    h = hashlib.sha256((path / WEIGHTS).read_bytes())
    cfg, _ = load_config(path)
    if model is not None:
        cfg = model.cfg
    h.update(json.dumps({k: v for k, v in cfg.to_dict().items()
                         if k not in ("clip_path", "state_order") and not (k in ADDED_FIELDS and not v)},
                        sort_keys=True).encode())
    if model is not None:
        h.update(frozen_encoder_digest(model).encode())
    return f"{path.name}@{h.hexdigest()[:8]}"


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


ARM_KIND = "arm"
# what each kind of checkpoint is for, to say so when one is given where the other belongs
KIND_USE = {ARM_KIND: "an ARM model (--model)", "stage_baseline": "a stage baseline from `arm train "
            "--stage-baseline` (--baseline)"}


def check_kind(path: Path, meta: dict, kind: str) -> None:
    """Refuse a checkpoint of another kind (an ARM model given as a stage baseline, or the reverse)
    instead of loading the weights it shares and running heads it does not have."""
    have = str(meta.get("kind", ARM_KIND))
    if have != kind:
        raise ArmError(f"{path}: this checkpoint is {KIND_USE.get(have, repr(have))}, not "
                       f"{KIND_USE.get(kind, repr(kind))}")


def load_checkpoint(path: str | Path, expect: dict | None = None, clip_path: str | None = None,
                    kind: str = ARM_KIND) -> ArmModel:
    """Load a checkpoint of `kind`; `expect` maps config fields to the values the caller needs (e.g. cameras)."""
    path = Path(path)
    cfg, meta = load_config(path)
    check_kind(path, meta, kind)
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
