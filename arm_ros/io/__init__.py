"""Bag and file I/O: reading episodes from rosbag2/MCAP (a recording's files as one, however split,
compressed or missing metadata), writing bags, salvage of damaged ones, `arm reindex`, the one
image decoder, the rosbags typestore, Parquet tables, plots, cutting takeover fragments, and a LeRobot
dataset's episode lengths (`lerobot`).

Names are imported on first use, so `arm_ros.io.images` (used by the sampler) stays light.
"""
from importlib import import_module

_PUBLIC = {
    "EpisodeReader": "reader", "find_bags": "discover", "bag_name": "discover", "BagWriter": "writer",
    "compressed_msg": "writer", "image_msg": "writer", "joint_state_msg": "writer", "decode_image": "images",
    "typestore": "typestore", "write_table": "tables", "open_recording": "recording", "reindex": "reindex",
}
__all__ = sorted(_PUBLIC)


def __getattr__(name: str) -> object:
    if name in _PUBLIC:
        return getattr(import_module(f"arm_ros.io.{_PUBLIC[name]}"), name)
    raise AttributeError(f"module 'arm_ros.io' has no attribute {name!r}")
