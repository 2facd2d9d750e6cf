"""A small ARM network for tests: the real model code at a size that trains and runs in milliseconds."""
from __future__ import annotations

import torch

from arm_ros.model.config import ModelConfig
from arm_ros.model.network import ArmModel

SMALL = dict(d_model=32, n_layers=2, n_heads=2, cnn_width=8, image_size=(32, 24), dropout=0.0)


def small_model(**kw: object) -> ArmModel:
    """A seeded ArmModel of SMALL's size (keyword arguments override ModelConfig fields), in eval mode."""
    torch.manual_seed(0)
    return ArmModel(ModelConfig(**{**SMALL, **kw})).eval()
