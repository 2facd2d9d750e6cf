"""Synthetic ALOHA-shaped bags with known content, for tests and benchmarks.

Frame k of every camera is a smooth gradient whose brightness encodes k, so a reader's choice of
frame can be checked after any lossy codec; joint j at time t has the value `joint_value(j, t)`.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from arm_ros.core.presets import CAMERAS, Preset
from arm_ros.core.time import NS
from arm_ros.io.writer import BagWriter, compressed_msg, image_msg, joint_state_msg

ARM_JOINTS = ("waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate", "gripper")


def frame_level(k: int) -> int:
    """Brightness of frame k: 40 distinct levels 5 apart, robust to JPEG."""
    return 30 + 5 * (k % 40)


def synthetic_frame(k: int, width: int, height: int, camera: int = 0) -> np.ndarray:
    x = np.linspace(0, 30, width, dtype=np.float32)[None, :, None]
    y = np.linspace(0, 30, height, dtype=np.float32)[:, None, None]
    base = frame_level(k) + 0 * x + 0 * y
    img = np.concatenate([base + x, base + y, base + 10 * camera + 0 * x], axis=2)
    return np.clip(img, 0, 255).astype(np.uint8)


def joint_value(j: int, t_ns: int) -> float:
    return 0.1 * j + np.sin(t_ns / NS + j)


@dataclass
class SyntheticSpec:
    duration_s: float = 3.0
    camera_hz: float = 10.0
    joint_hz: float = 50.0
    width: int = 64
    height: int = 48
    encoding: str = "rgb8"  # an Image encoding, or "jpeg" / "png" for CompressedImage
    storage: str = "mcap"
    start_ns: int = 1_700_000_000 * NS
    latency_ns: int = 2_000_000  # receive time = stamp + latency
    stop_camera_after_s: dict[str, float] = field(default_factory=dict)  # camera -> stop time


def write_synthetic(path: str | Path, preset: Preset, spec: SyntheticSpec = SyntheticSpec(),
                    standalone: bool = False) -> Path:
    """Write a synthetic episode with the preset's topics; return the bag path."""
    path = Path(path)
    events: list[tuple[int, str, object]] = []
    n_frames = int(spec.duration_s * spec.camera_hz)
    for c, cam in enumerate(CAMERAS):
        base = preset.cameras[cam]
        stop = spec.stop_camera_after_s.get(cam, spec.duration_s)
        for k in range(n_frames):
            t = spec.start_ns + round(k * NS / spec.camera_hz)
            if (t - spec.start_ns) / NS >= stop:
                break
            img = synthetic_frame(k, spec.width, spec.height, c)
            if spec.encoding in ("jpeg", "png"):
                events.append((t, f"{base}/compressed", compressed_msg(t, img, spec.encoding)))
            else:
                events.append((t, base, image_msg(t, img, spec.encoding)))
    offset = 0
    for src in preset.state:
        names = list(src.names) or [f"joint{i}" for i in range(max(src.indices) + 1)]
        for k in range(int(spec.duration_s * spec.joint_hz)):
            t = spec.start_ns + round(k * NS / spec.joint_hz)
            values = [joint_value(offset + i, t) for i in range(len(names))]
            events.append((t, src.topic, joint_state_msg(t, names, values)))
        offset += src.size
    events.sort(key=lambda e: e[0])
    with BagWriter(path, spec.storage, standalone=standalone) as writer:
        for t, topic, msg in events:
            writer.write(topic, t + spec.latency_ns, msg)
    return path
