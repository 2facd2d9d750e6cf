"""A preset's `lerobot:` section (core.presets): a LeRobot dataset's feature keys in the shape of the topics,
checked by the same schema, without changing what the other presets are."""
from __future__ import annotations

import pytest

from arm_ros.core.errors import PresetError
from arm_ros.core.presets import available_presets, load_preset, parse_preset


def test_lerobot_aloha_maps_the_features_and_keeps_trossens_topics():
    preset, trossen = load_preset("lerobot_aloha"), load_preset("trossen_aloha")
    assert (preset.cameras, preset.state) == (trossen.cameras, trossen.state)
    assert preset.lerobot.cameras == {c: f"observation.images.cam_{c}" for c in ("high", "left_wrist", "right_wrist")}
    (state,) = preset.lerobot.state
    assert state.topic == "observation.state" and state.names[0] == "left_waist" and state.names[-1] == "right_gripper"
    assert preset.lerobot.name == "lerobot_aloha" and preset.lerobot.lerobot is None
    assert all(load_preset(name).lerobot is None for name in available_presets() if name != "lerobot_aloha")


def test_a_bad_lerobot_section_is_refused_naming_the_key():
    base = {"cameras": {"high": "/a", "left_wrist": "/b", "right_wrist": "/c"},
            "state": [{"topic": "/j", "indices": list(range(14))}]}
    with pytest.raises(PresetError, match=r"p.yaml: lerobot: state: expected 14 selected joint values in all.*, found 7"):
        parse_preset({**base, "lerobot": {**base, "state": [{"topic": "observation.state", "indices": list(range(7))}]}},
                     "p.yaml")
    with pytest.raises(PresetError, match=r"p.yaml: lerobot: unknown key 'leader'"):
        parse_preset({**base, "lerobot": {**base, "leader": []}}, "p.yaml")
