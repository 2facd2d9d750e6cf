from pathlib import Path

import pytest

from arm_ros.core.errors import PresetError
from arm_ros.core.presets import available_presets, load_preset


def test_bundled_presets_load():
    assert {"agilex", "trossen_aloha", "joint_states14"} <= set(available_presets())
    agilex = load_preset("agilex")
    assert agilex.cameras["high"] == "/camera_f/color/image_raw"
    assert agilex.state_topics == ["/puppet/joint_left", "/puppet/joint_right"]
    assert agilex.state[0].indices == tuple(range(7))
    trossen = load_preset("trossen_aloha")
    assert trossen.state[1].names[-1] == "gripper"
    assert load_preset("joint_states14").state[0].size == 14


def test_default_preset_is_agilex():
    assert load_preset().name == "agilex"


def test_unknown_preset_names_the_known_ones():
    with pytest.raises(PresetError, match="unknown preset 'nope'.*agilex"):
        load_preset("nope")


def test_user_yaml(tmp_path: Path):
    path = tmp_path / "mine.yaml"
    path.write_text(
        "cameras: {high: /a, left_wrist: /b, right_wrist: /c}\n"
        "state: [{topic: /js, indices: [0,1,2,3,4,5,6,7,8,9,10,11,12,13]}]\n"
    )
    preset = load_preset(path)
    assert preset.name == "mine" and preset.camera_topics == ["/a", "/b", "/c"]


CAMS = "cameras: {high: /a, left_wrist: /b, right_wrist: /c}\n"
STATE14 = "state: [{topic: /js, indices: [0,1,2,3,4,5,6,7,8,9,10,11,12,13]}]\n"


@pytest.mark.parametrize(
    "body, message",
    [
        # the three malformed presets of issue 13: each names the key, what was expected and what was found
        (CAMS + "state: [{topic: /js, indices: [0, 1, x]}]\n",
         "state[0].indices[2]: expected a joint index (an integer >= 0), found 'x' (str)"),
        (CAMS + "state: [{topic: /js, indices: 14}]\n",
         "state[0].indices: expected a list of joint indices (integers >= 0), found 14 (int)"),
        (CAMS + "state: [{topic: /l, names: gripper}, {topic: /r, indices: [0, 1, 2, 3, 4, 5, 6]}]\n",
         "state[0].names: expected a list of joint names, found 'gripper' (str)"),
        (CAMS + STATE14 + "leader: /master/joint_left\n",
         "leader: expected a list of topic names, found '/master/joint_left' (str)"),
        # unknown keys are refused with the known ones, at every level
        ("camera: {}\n" + STATE14, "unknown key 'camera'; known keys: name, cameras, state, leader"),
        ("cameras: {high: /a, left_wrist: /b, right_wrist: /c, front: /d}\n" + STATE14,
         "cameras: unknown key 'front'; known keys: high, left_wrist, right_wrist"),
        (CAMS + "state: [{topic: /js, index: [0]}]\n", "state[0]: unknown key 'index'; known keys: topic, names"),
        ("cameras: {high: /a, left_wrist: /b}\n" + STATE14,
         "cameras.right_wrist: expected a base topic name (string), found nothing (the key is missing)"),
        (CAMS + "state: []\n", "state: expected a non-empty list of JointState sources"),
        (CAMS + "state: [{topic: /js, indices: [0, 1]}]\n",
         "state: expected 14 selected joint values in all (ARM's state), found 2"),
        (CAMS + "state: [{topic: /js}]\n", "state[0]: expected either 'names' or 'indices' (a non-empty list), "
         "found neither"),
        (CAMS + "state: [{topic: /js, indices: [0,1,2,3,4,5,6,7,8,9,10,11,12,12]}]\n",
         "state[0].indices: expected distinct joint indices, found 12 twice"),
        (CAMS + "state: [{topic: /js, indices: [0,1,2,3,4,5,6,7,8,9,10,11,12,true]}]\n",
         "state[0].indices[13]: expected a joint index (an integer >= 0), found True (bool)"),
        # the camera transport is the node's `transport` parameter, not the preset's
        (CAMS + STATE14 + "transport: raw\n", "unknown key 'transport'; known keys: name, cameras, state, leader"),
        ("", "expected a mapping with 'cameras' and 'state', found None (null)"),
        ("cameras: [\n", "cannot read preset"),
    ],
)
def test_bad_user_yaml_names_file_key_expected_and_found(tmp_path: Path, body: str, message: str):
    path = tmp_path / "bad.yaml"
    path.write_text(body)
    with pytest.raises(PresetError) as info:
        load_preset(path)
    text = str(info.value)
    assert text.startswith(f"{path}: ") and message in text and "\n" not in text


def test_leader_list_and_name(tmp_path: Path):
    path = tmp_path / "mine.yaml"
    path.write_text(CAMS + STATE14 + "leader: [/l1, /l2]\nname: robot\n")
    preset = load_preset(path)
    assert preset.leader == ("/l1", "/l2") and preset.name == "robot"
