"""gym-aloha's transfer-cube model with the three ALOHA cameras added and shadows off.

gym-aloha's own `left_wrist`/`right_wrist` cameras track a point in front of the gripper from far
behind; real ALOHA wrist cameras sit on the gripper, looking along it at the fingers. We add
`arm_high` (overhead, in front of the robot) and `arm_left_wrist`/`arm_right_wrist` (fixed to the
gripper links, with a near clip of a few mm so the fingers stay visible), plus a grip site between
the fingertips for the IK. Bodies, joints, actuators and contacts are untouched.
"""
from __future__ import annotations

import shutil
import tempfile
from functools import lru_cache
from pathlib import Path

CAMERAS = {"high": "arm_high", "left_wrist": "arm_left_wrist", "right_wrist": "arm_right_wrist"}
GRIP_SITES = ("arm_left_grip", "arm_right_grip")

_WRIST = (
    '<camera name="arm_{side}_wrist" pos="-0.04 0 0.1" fovy="75" mode="fixed" '
    'xyaxes="0 -1 0 0.555 0 0.832"/>\n'
    '<site name="arm_{side}_grip" pos="0.105 0 0" size="0.005" rgba="0 1 0 0"/>\n'
)
_HIGH = '<camera name="arm_high" pos="0 0.25 0.85" fovy="58" mode="targetbody" target="table"/>\n'


def _patch(text: str, old: str, new: str, path: Path) -> str:
    if old not in text:
        raise RuntimeError(f"gym-aloha asset {path.name} changed: cannot find {old!r}")
    return text.replace(old, new, 1)


@lru_cache(maxsize=1)
def model_path() -> Path:
    """Path of the patched transfer-cube XML (built once per process in a temporary directory)."""
    from gym_aloha.constants import ASSETS_DIR

    out = Path(tempfile.mkdtemp(prefix="arm_ros_aloha_"))
    shutil.copytree(ASSETS_DIR, out, dirs_exist_ok=True)
    scene = out / "scene.xml"
    text = scene.read_text()
    text = _patch(text, '<quality shadowsize="4096" offsamples="4"/>', '<quality shadowsize="0" offsamples="0"/>', scene)
    text = _patch(text, 'znear="0.1"', 'znear="0.002"', scene)
    text = text.replace("<light directional='true'", "<light castshadow='false' directional='true'")
    text = _patch(text, '<camera name="left_pillar"', _HIGH + '        <camera name="left_pillar"', scene)
    scene.write_text(text)
    for side in ("left", "right"):
        arm = out / f"vx300s_{side}.xml"
        tag = f'<body name="vx300s_{side}/gripper_link" pos="0.069744 0 0">'
        arm.write_text(_patch(arm.read_text(), tag, tag + "\n" + _WRIST.format(side=side), arm))
    return out / "bimanual_viperx_transfer_cube.xml"
