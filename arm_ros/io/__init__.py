"""Bag and file I/O: reading episodes from rosbag2/MCAP (a recording's files as one, however split,
compressed or missing metadata), writing bags, salvage of damaged ones, `arm reindex`, the rosbags
typestore, Parquet tables, plots, cutting takeover fragments, a LeRobot dataset's episode lengths
(`lerobot`) and a LeRobot v3.0 dataset writer (`lerobot_write`). The modules stand in layers: `salvage`
and `mcap_chunks`, then `storage` (one file), `discover` (which files are a recording), `recording` (its
files as one), then `reader` and the rest.

Names are imported on first use, so importing one module (`arm_ros.io.discover`) does not load them all.
"""
from importlib import import_module

_PUBLIC = {
    "EpisodeReader": "reader", "find_bags": "discover", "bag_name": "discover", "BagWriter": "writer",
    "compressed_msg": "writer", "image_msg": "writer", "joint_state_msg": "writer", "typestore": "typestore",
    "write_table": "tables", "open_recording": "recording", "reindex": "reindex", "StorageReader": "storage",
}
__all__ = sorted(_PUBLIC)


def __getattr__(name: str) -> object:
    if name in _PUBLIC:
        return getattr(import_module(f"arm_ros.io.{_PUBLIC[name]}"), name)
    raise AttributeError(f"module 'arm_ros.io' has no attribute {name!r}")
