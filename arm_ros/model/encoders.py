"""Image and instruction encoders behind one interface.

- `cnn`: a small convolutional encoder trained with the aggregator, for data where no CLIP weights
  exist (the sim, the bundled default); the instruction maps through a learned embedding per task.
- `clip`: CLIP ViT-B/32, frozen, loaded from a local path (a Hugging Face model directory in the
  `openai/clip-vit-base-patch32` layout, or an OpenCLIP checkpoint file, see `openclip.py`);
  vision tower for images, text tower for the instruction, which may be one the checkpoint was not
  trained on (`ClipEncoder.add_task`).

`encode(images)` takes uint8 frames (N, cameras, H, W, 3) at `image_size` and returns one feature
vector per step (N, feature_dim): the per-camera features concatenated, so each step is encoded
once and cached.
"""
from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

from arm_ros.core.errors import ArmError
from arm_ros.model.config import ModelConfig

CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)


class CnnEncoder(nn.Module):
    trainable = True

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        w = cfg.cnn_width

        def block(cin: int, cout: int, k: int, stride: int) -> list[nn.Module]:
            return [nn.Conv2d(cin, cout, k, stride, k // 2), nn.GroupNorm(8, cout), nn.GELU()]

        self.net = nn.Sequential(
            *block(3, w, 5, 2), *block(w, 2 * w, 3, 2), *block(2 * w, 4 * w, 3, 2), *block(4 * w, 4 * w, 3, 2),
            nn.AdaptiveAvgPool2d(3), nn.Flatten(),  # a 3x3 grid keeps where the cube and grippers are
        )
        self.n_cameras = len(cfg.cameras)
        self.feature_dim = self.n_cameras * 4 * w * 9
        self.n_tasks = len(cfg.tasks)
        self.task_embedding = nn.Embedding(self.n_tasks, 64)
        self.task_dim = 64

    def encode(self, images: torch.Tensor) -> torch.Tensor:
        n = images.shape[0]
        x = images.flatten(0, 1).permute(0, 3, 1, 2).float() / 127.5 - 1.0
        return self.net(x).reshape(n, -1)

    def encode_task(self, task_index: torch.Tensor) -> torch.Tensor:
        return self.task_embedding(task_index)


class ClipEncoder(nn.Module):
    trainable = False

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.clip, self.tokenizer = load_clip(cfg.clip_path)
        self.clip.eval().requires_grad_(False)
        side = self.clip.config.vision_config.image_size
        if tuple(cfg.image_size) != (side, side):
            raise ArmError(f"{cfg.clip_path}: CLIP takes {side}x{side} images but config image_size is "
                           f"{tuple(cfg.image_size)}")
        self.n_cameras = len(cfg.cameras)
        dim = self.clip.config.projection_dim
        self.feature_dim = self.n_cameras * dim
        self.task_dim = dim
        self.register_buffer("mean", torch.tensor(CLIP_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(CLIP_STD).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("task_features", self.embed_text(list(cfg.tasks)), persistent=False)

    @torch.no_grad()
    def embed_text(self, texts: list[str]) -> torch.Tensor:
        """The text tower's unit-norm embedding of each instruction (float32, (len(texts), task_dim))."""
        tokens = self.tokenizer(texts, padding=True, truncation=True, return_tensors="pt")
        text = self.clip.get_text_features(**{k: v.to(self.mean.device) for k, v in tokens.items()})
        text = (text if isinstance(text, torch.Tensor) else text.pooler_output).float()
        return text / text.norm(dim=-1, keepdim=True)

    def add_task(self, instruction: str) -> int:
        """Embed an instruction the checkpoint was not trained on and return its task index: what lets a
        clip model score a new task without retraining (how well that works: docs/training.md)."""
        features = self.embed_text([instruction]).to(self.task_features.dtype)
        self.task_features = torch.cat([self.task_features, features])
        return len(self.task_features) - 1

    @torch.no_grad()
    def encode(self, images: torch.Tensor) -> torch.Tensor:
        n = images.shape[0]
        x = images.flatten(0, 1).permute(0, 3, 1, 2).float() / 255.0
        x = ((x - self.mean) / self.std).to(next(self.clip.parameters()).dtype)
        feats = self.clip.get_image_features(pixel_values=x)
        feats = feats if isinstance(feats, torch.Tensor) else feats.pooler_output
        feats = feats.float()
        return (feats / feats.norm(dim=-1, keepdim=True)).reshape(n, -1)

    def encode_task(self, task_index: torch.Tensor) -> torch.Tensor:
        return self.task_features[task_index]


def load_clip(path: str):
    """CLIPModel and tokenizer from a local Hugging Face directory or an OpenCLIP checkpoint file."""
    if not path:
        raise ArmError("encoder 'clip' needs clip_path: a local CLIP ViT-B/32 directory "
                       "(openai/clip-vit-base-patch32 layout: config.json, model.safetensors, tokenizer files) "
                       "or an OpenCLIP checkpoint file with vocab.json and merges.txt beside it")
    p = Path(path).expanduser()
    if p.is_file():
        from arm_ros.model.openclip import SUFFIXES, load_openclip

        if p.suffix not in SUFFIXES:
            raise ArmError(f"{p}: not a checkpoint file (expected one of {', '.join(SUFFIXES)})")
        return load_openclip(p)
    if not (p / "config.json").is_file():
        raise ArmError(f"{p}: not a Hugging Face CLIP directory (no config.json)")
    from transformers import CLIPModel, CLIPTokenizer
    from transformers.utils import logging as hf_logging

    hf_logging.disable_progress_bar()  # no per-tensor loading bar in node logs
    try:
        model = CLIPModel.from_pretrained(p, local_files_only=True)
        tokenizer = CLIPTokenizer.from_pretrained(p, local_files_only=True)
    except (OSError, ValueError) as exc:
        raise ArmError(f"{p}: cannot load CLIP: {exc}") from None
    if model.config.model_type != "clip":
        raise ArmError(f"{p}: model_type is {model.config.model_type!r}, expected 'clip'")
    return model, tokenizer


def build_encoder(cfg: ModelConfig) -> CnnEncoder | ClipEncoder:
    if cfg.encoder == "cnn":
        return CnnEncoder(cfg)
    if cfg.encoder == "clip":
        return ClipEncoder(cfg)
    raise ArmError(f"unknown encoder {cfg.encoder!r} (choose cnn or clip)")
