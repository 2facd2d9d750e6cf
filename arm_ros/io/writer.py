"""Write rosbag2 bags (MCAP or sqlite3) and standalone MCAP files, atomically, with rosbags.

Also builds the sensor_msgs messages the sim recorder and tests write, with the same encoders
the reader's decoder inverts.
"""
from __future__ import annotations

import shutil
from collections.abc import Sequence
from contextlib import ExitStack
from pathlib import Path

import numpy as np
from rosbags.rosbag2 import StoragePlugin, Writer

from arm_ros.core.atomic import atomic_path
from arm_ros.core.images import encode_jpeg, encode_png, to_raw
from arm_ros.io.typestore import COMPRESSED_IMAGE, IMAGE, JOINT_STATE, header, typestore

STORAGES = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}


class BagWriter:
    """A rosbag2 directory written to a temporary path and moved into place on a clean close.

    `standalone=True` keeps only the single .mcap file at `path` (for outputs viewed beside the
    source bag, e.g. in Foxglove). `custom_data` goes into metadata.yaml's `custom_data` map, where
    rosbag2 keeps per-bag strings (the sim writes the task instruction there).
    """

    def __init__(self, path: str | Path, storage: str = "mcap", *, standalone: bool = False,
                 custom_data: dict[str, str] | None = None) -> None:
        if storage not in STORAGES:
            raise ValueError(f"storage must be one of {list(STORAGES)}, got {storage!r}")
        if standalone and storage != "mcap":
            raise ValueError("a standalone bag file must use MCAP storage")
        self.path = Path(path)
        self.standalone = standalone
        self._stack = ExitStack()
        tmp = self._stack.enter_context(atomic_path(self.path, directory=not standalone))
        self._bagdir = tmp.with_name(tmp.name + ".bag") if standalone else tmp
        self._final_tmp = tmp
        self._writer = Writer(self._bagdir, version=9, storage_plugin=STORAGES[storage])
        self._writer.open()
        for key, value in (custom_data or {}).items():  # metadata.yaml's custom_data (e.g. the task instruction)
            self._writer.set_custom_data(key, value)
        self._store = typestore()
        self._connections: dict[str, object] = {}

    def add_topic(self, topic: str, msgtype: str) -> None:
        self._connections[topic] = self._writer.add_connection(topic, msgtype, typestore=self._store)

    def write(self, topic: str, t_ns: int, msg: object) -> None:
        """Serialise `msg` (a rosbags message object) and write it at log time t_ns."""
        self.write_raw(topic, msg.__msgtype__, t_ns, self._store.serialize_cdr(msg, msg.__msgtype__))

    def write_raw(self, topic: str, msgtype: str, t_ns: int, raw: bytes) -> None:
        """Write an already serialised message (copying between bags without decoding)."""
        if topic not in self._connections:
            self.add_topic(topic, msgtype)
        self._writer.write(self._connections[topic], t_ns, raw)

    def close(self) -> None:
        """Finish the bag and move it into place."""
        self._writer.close()
        if self.standalone:
            (mcap,) = self._bagdir.glob("*.mcap")
            mcap.rename(self._final_tmp)
            shutil.rmtree(self._bagdir)
        self._stack.close()

    def abort(self) -> None:
        """Drop everything written; the destination is left as it was."""
        self._writer.close()
        self._stack.__exit__(RuntimeError, RuntimeError("aborted"), None)

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, exc_type: object, *rest: object) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


def image_msg(t_ns: int, rgb: np.ndarray, encoding: str = "rgb8", frame_id: str = "") -> object:
    data, step = to_raw(rgb, encoding)
    return typestore().types[IMAGE](
        header=header(t_ns, frame_id), height=rgb.shape[0], width=rgb.shape[1], encoding=encoding,
        is_bigendian=0, step=step, data=np.frombuffer(data, dtype=np.uint8),
    )


def compressed_msg(t_ns: int, rgb: np.ndarray, fmt: str = "jpeg", quality: int = 90, frame_id: str = "") -> object:
    data = encode_jpeg(rgb, quality) if fmt == "jpeg" else encode_png(rgb)
    return typestore().types[COMPRESSED_IMAGE](
        header=header(t_ns, frame_id), format=fmt, data=np.frombuffer(data, dtype=np.uint8),
    )


def joint_state_msg(t_ns: int, names: Sequence[str], position: Sequence[float]) -> object:
    return typestore().types[JOINT_STATE](
        header=header(t_ns), name=list(names), position=np.asarray(position, dtype=np.float64),
        velocity=np.zeros(0), effort=np.zeros(0),
    )
