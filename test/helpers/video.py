"""What a test needs to know about a video file without decoding it."""
from __future__ import annotations

from pathlib import Path

import av
import numpy as np


def minimum_decodes(video: Path, offset_s: float, times_s: list[float]) -> int:
    """The fewest frames a decoder must produce to reach each of these frames (episode times, the episode
    starting at `offset_s` in the file): from the keyframe at or before it up to it, read from the packets'
    keyframe flags."""
    with av.open(str(video)) as container:
        stream = container.streams.video[0]
        packets = sorted((p.pts, p.is_keyframe) for p in container.demux(stream) if p.pts is not None)
        time_base = float(stream.time_base)
    pts = np.array([p for p, _ in packets]) * time_base
    total = 0
    for t in times_s:
        i = int(np.argmin(np.abs(pts - (offset_s + t))))
        total += i - max(k for k in range(i + 1) if packets[k][1]) + 1
    return total
