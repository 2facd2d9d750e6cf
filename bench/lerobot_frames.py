"""Cut the frames of annotated bags into per-episode .npz files for bench/lerobot_weighted_act.py, which
writes them into a LeRobot dataset with LeRobot's own writer (in a LeRobot environment, which cannot read
bags). A stand-in for `arm export lerobot` (issue 24, part 2) for the ACT bench only: the frames are those
of the annotation's mapping.json (`arm annotate --fps F`), each camera's and arm's latest message at or
before the frame's time (the causal rule), images resized to --size; the action is the next frame's
follower state (the sample bags record no leader arms).

    .venv/bin/python bench/lerobot_frames.py OUT_DIR --annotation out/rabc [--size 64] [--cameras high]
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np
from rosbags.highlevel import AnyReader

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from arm_ros.core.presets import load_preset  # noqa: E402
from arm_ros.core.time import stamp_ns  # noqa: E402
from arm_ros.io.typestore import typestore  # noqa: E402


def stream(reader: AnyReader, topic: str, decode) -> tuple[np.ndarray, list]:
    """(header stamps, decoded values) of every message on `topic`, in stamp order."""
    conns = [c for c in reader.connections if c.topic == topic]
    if not conns:
        raise SystemExit(f"{reader.paths[0]}: no topic {topic}")
    items = [(stamp_ns(m.header.stamp), decode(m))
             for c, _, raw in reader.messages(connections=conns) for m in [reader.deserialize(raw, c.msgtype)]]
    items.sort(key=lambda x: x[0])
    return np.array([t for t, _ in items], np.int64), [v for _, v in items]


def at(stamps: np.ndarray, values: list, times: np.ndarray) -> np.ndarray:
    """Each time's latest value at or before it (the first value before the stream starts)."""
    return np.stack([values[k] for k in np.maximum(np.searchsorted(stamps, times, side="right") - 1, 0)])


def episode(bag: Path, entry: dict, preset, cameras: list[str], size: int) -> dict:
    times = entry["t0_ns"] + np.round(np.arange(entry["frames"]) * 1e9 / entry["fps"]).astype(np.int64)
    out = {}
    with AnyReader([bag], default_typestore=typestore()) as reader:
        arms = []
        for s in preset.state:
            pick = lambda m, s=s: np.array([m.position[list(m.name).index(n)] for n in s.names], np.float32)  # noqa: E731
            arms.append(at(*stream(reader, s.topic, pick), times))
        state = np.concatenate(arms, axis=1)
        for cam in cameras:
            decode = lambda m: cv2.resize(cv2.cvtColor(cv2.imdecode(np.frombuffer(m.data, np.uint8),  # noqa: E731
                                                                    cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB),
                                          (size, size), interpolation=cv2.INTER_AREA)
            images = stream(reader, preset.cameras[cam] + "/compressed", decode)
            out[f"observation.images.{cam}"] = at(*images, times)
    out["observation.state"] = state
    out["action"] = np.concatenate([state[1:], state[-1:]])
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("--annotation", type=Path, required=True, help="an `arm annotate --fps F` output folder")
    parser.add_argument("--preset", default="trossen_aloha")
    parser.add_argument("--cameras", nargs="+", default=["high"])
    parser.add_argument("--size", type=int, default=64)
    parser.add_argument("--task", default="transfer the cube")
    args = parser.parse_args()
    preset = load_preset(args.preset)
    mapping = json.loads((args.annotation / "mapping.json").read_text())
    args.out.mkdir(parents=True, exist_ok=True)
    for entry in mapping["episodes"]:
        frames = episode(Path(entry["bag"]), entry, preset, args.cameras, args.size)
        np.savez(args.out / f"{entry['episode_index']:06d}_{entry['episode']}.npz", task=args.task, **frames)
        print(f"{entry['episode']}: {entry['frames']} frames")


if __name__ == "__main__":
    main()
