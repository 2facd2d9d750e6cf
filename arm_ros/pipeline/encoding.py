"""What every encoder backend offers (`StepEncoder`), and features gathered chunk by chunk (`StepEncoding`).

A leaf without torch: the caches (pipeline.cache) take an encoder by this interface, the backends
(pipeline.backends: torch, OpenVINO) implement it, and the labeller reads bags without loading torch.
"""
from __future__ import annotations

from typing import TYPE_CHECKING, Protocol

import numpy as np

if TYPE_CHECKING:
    import torch

ENCODE_BATCH = 64  # steps per encoder call (a compiled torch encoder pads every batch to it)
BACKENDS = ("torch", "openvino")
PRECISIONS = ("fp32", "bf16", "fp16", "int8", "auto")  # what --precision takes (pipeline.backends resolves auto)


class ChunkRun(Protocol):
    """A backend's run over chunks of steps (model.openvino.TowerRun, backends.TorchRun)."""

    steps: int  # steps added so far

    def add(self, steps: np.ndarray) -> None: ...

    def result(self) -> np.ndarray: ...


class StepEncoding:
    """Features of consecutive chunks of steps: `add` hands one over, `features` gathers them all in order.

    Torch encodes a chunk as it is added. OpenVINO's tower queues it on its streams and `add` returns,
    so a caller that reads the next chunk meanwhile (pipeline.cache.read_encoded) overlaps the two,
    and the streams never wait for each other between chunks.
    """

    def __init__(self, run: ChunkRun, feature_dim: int) -> None:
        self.run, self.feature_dim = run, feature_dim

    def add(self, images: np.ndarray) -> None:
        for k in range(0, len(images), ENCODE_BATCH):
            self.run.add(np.ascontiguousarray(images[k:k + ENCODE_BATCH]))

    def features(self) -> np.ndarray:
        """float32 (steps, feature_dim), once every chunk is encoded."""
        return self.run.result() if self.run.steps else np.zeros((0, self.feature_dim), np.float32)


class StepEncoder(Protocol):
    """What turns steps' frames into features, and what those features depend on
    (pipeline.backends.select_encoder picks one)."""

    id: str  # backends.features_id: the encoder's weights and how they are computed (the features cache's key)
    backend: str  # one of BACKENDS
    precision: str  # the one in use, after auto and the gate's fallbacks
    device: torch.device  # where the features are computed
    notes: list[str]  # what auto picked, what the equivalence gate refused
    image_size: tuple[int, int]  # (width, height) of the frames it takes: the checkpoint's
    feature_dim: int
    batch_steps: int | None  # the chunk a caller should hand over (a compiled torch encoder pads to it); None: any

    def encoding(self) -> StepEncoding: ...


def encode(encoder: StepEncoder, images: np.ndarray) -> np.ndarray:
    """uint8 steps (N, cameras, H, W, 3) at the encoder's image size -> float32 features (N, feature_dim),
    in one encoding: all cameras of a chunk of steps go through the encoder as one batch."""
    encoding = encoder.encoding()
    encoding.add(images)
    return encoding.features()
