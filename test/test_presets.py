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


@pytest.mark.parametrize(
    "body, match",
    [
        ("cameras: {high: /a}\nstate: []\n", "cameras"),
        ("cameras: {high: /a, left_wrist: /b, right_wrist: /c}\nstate: [{topic: /js, indices: [0, 1]}]\n",
         "selects 2 values, ARM needs 14"),
        ("cameras: {high: /a, left_wrist: /b, right_wrist: /c}\nstate: [{topic: /js}]\n", "names' or 'indices"),
        ("cameras: [\n", "cannot read preset"),
    ],
)
def test_bad_user_yaml_names_file_and_field(tmp_path: Path, body: str, match: str):
    path = tmp_path / "bad.yaml"
    path.write_text(body)
    with pytest.raises(PresetError, match=match) as info:
        load_preset(path)
    assert str(path) in str(info.value)
