"""gym-aloha's models (transfer cube, insertion) with the three ALOHA cameras added and shadows off.

gym-aloha's own `left_wrist`/`right_wrist` cameras track a point in front of the gripper from far
behind; real ALOHA wrist cameras sit on the gripper, looking along it at the fingers. We add
`arm_high` (overhead, in front of the robot) and `arm_left_wrist`/`arm_right_wrist` (fixed to the
gripper links, with a near clip of a few mm so the fingers stay visible), plus a grip site between
the fingertips for the IK. Bodies, joints, actuators and contacts are untouched.

Where the cameras sit is a `Rig`. `default` is the rig the sample bags and the bundled model were
recorded with; `moved` puts every camera elsewhere (the overhead camera to the robot's right and
lower, the wrist cameras nearer the fingers, turned and narrower), for checking that a
model trained on one rig is not needed on another (docs/training.md's cold-start check).
"""
from __future__ import annotations

import atexit
import shutil
import tempfile
from dataclasses import dataclass
from functools import cache
from pathlib import Path

CAMERAS = {"high": "arm_high", "left_wrist": "arm_left_wrist", "right_wrist": "arm_right_wrist"}
GRIP_SITES = ("arm_left_grip", "arm_right_grip")


@dataclass(frozen=True)
class Rig:
    """Camera placement: the overhead camera in the world, the wrist cameras in the gripper frame."""

    high_pos: str = "0 0.25 0.85"
    high_fovy: int = 58
    wrist_pos: str = "-0.04 0 0.1"
    wrist_xyaxes: str = "0 -1 0 0.555 0 0.832"
    wrist_fovy: int = 75


RIGS = {
    "default": Rig(),
    "moved": Rig(high_pos="0.3 0.15 0.6", high_fovy=62, wrist_pos="-0.015 0.02 0.075",
                 wrist_xyaxes="0.17 -0.985 0 0.7 0.12 0.7", wrist_fovy=68),
}

_WRIST = (
    '<camera name="arm_{side}_wrist" pos="{pos}" fovy="{fovy}" mode="fixed" '
    'xyaxes="{xyaxes}"/>\n'
    '<site name="arm_{side}_grip" pos="0.105 0 0" size="0.005" rgba="0 1 0 0"/>\n'
)
_HIGH = '<camera name="arm_high" pos="{pos}" fovy="{fovy}" mode="targetbody" target="table"/>\n'


def _patch(text: str, old: str, new: str, path: Path) -> str:
    if old not in text:
        raise RuntimeError(f"gym-aloha asset {path.name} changed: cannot find {old!r}")
    return text.replace(old, new, 1)


def model_path(rig: str = "default", xml: str = "bimanual_viperx_transfer_cube.xml") -> Path:
    """Path of gym-aloha's model `xml` (transfer cube, insertion) patched with a rig's cameras: the assets,
    which every task's model includes, are patched once per process and rig in a temporary directory,
    removed when the process exits (a sim worker each, so they would pile up in /tmp)."""
    return _patched_assets(rig) / xml


@cache
def _patched_assets(rig: str) -> Path:
    from gym_aloha.constants import ASSETS_DIR

    if rig not in RIGS:
        raise ValueError(f"unknown rig {rig!r}; choose from {', '.join(RIGS)}")
    cams = RIGS[rig]
    out = Path(tempfile.mkdtemp(prefix=f"arm_ros_aloha_{rig}_"))
    atexit.register(shutil.rmtree, out, ignore_errors=True)
    shutil.copytree(ASSETS_DIR, out, dirs_exist_ok=True)
    scene = out / "scene.xml"
    text = scene.read_text()
    text = _patch(text, '<quality shadowsize="4096" offsamples="4"/>', '<quality shadowsize="0" offsamples="0"/>', scene)
    text = _patch(text, 'znear="0.1"', 'znear="0.002"', scene)
    text = text.replace("<light directional='true'", "<light castshadow='false' directional='true'")
    high = _HIGH.format(pos=cams.high_pos, fovy=cams.high_fovy)
    text = _patch(text, '<camera name="left_pillar"', high + '        <camera name="left_pillar"', scene)
    scene.write_text(text)
    for side in ("left", "right"):
        arm = out / f"vx300s_{side}.xml"
        tag = f'<body name="vx300s_{side}/gripper_link" pos="0.069744 0 0">'
        wrist = _WRIST.format(side=side, pos=cams.wrist_pos, fovy=cams.wrist_fovy, xyaxes=cams.wrist_xyaxes)
        arm.write_text(_patch(arm.read_text(), tag, tag + "\n" + wrist, arm))
    return out
