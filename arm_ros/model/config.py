"""One dataclass holds every choice a checkpoint depends on; it is saved beside the weights."""
from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields

from arm_ros.core.presets import CAMERAS, STATE_DIM


@dataclass
class ModelConfig:
    # encoders: "cnn" (small, trained with the model) or "clip" (frozen ViT-B/32 from clip_path)
    encoder: str = "cnn"
    clip_path: str = ""
    image_size: tuple[int, int] = (96, 96)  # (width, height) fed to the encoder; CLIP uses 224x224
    cnn_width: int = 32
    cameras: tuple[str, ...] = CAMERAS
    state_dim: int = STATE_DIM
    state_order: tuple[str, ...] = ()  # joint order the state vector follows (documentation for users)
    # aggregator (paper: 8-layer Transformer, causal 5-frame window at 1 Hz)
    window: int = 5
    rate_hz: float = 1.0
    d_model: int = 512
    n_layers: int = 8
    n_heads: int = 8
    dropout: float = 0.1
    # task instructions: for cnn a learned embedding per task; for clip the text tower's embedding
    tasks: tuple[str, ...] = ("transfer the cube from the right gripper to the left gripper",)
    # normalisation and reconstruction statistics measured on the training set
    state_mean: tuple[float, ...] = field(default_factory=lambda: (0.0,) * STATE_DIM)
    state_std: tuple[float, ...] = field(default_factory=lambda: (1.0,) * STATE_DIM)
    ref_progress_steps: float = 10.0  # mean number of progressive steps in successful episodes
    regress_fraction: float = 0.5  # mean fraction of the progress lost in one regressive step

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> ModelConfig:
        known = {f.name: f for f in fields(cls)}
        unknown = set(data) - set(known)
        if unknown:
            raise ValueError(f"unknown config fields {sorted(unknown)}")
        kwargs = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()}
        return cls(**kwargs)
