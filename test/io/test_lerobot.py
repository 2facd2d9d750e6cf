"""A LeRobot dataset's episodes as --dataset-episodes reads them: index ranges where the table has them,
the fps from meta/info.json only inside a dataset, and one clear line for a broken info.json."""
from __future__ import annotations

import pytest

from arm_ros.core.errors import ArmError
from arm_ros.io.lerobot import DatasetEpisode, dataset_episodes, dataset_fps


def test_index_ranges_come_with_the_lengths_where_the_table_has_them(tmp_path):
    (tmp_path / "ranges.csv").write_text("episode_index,length,dataset_from_index,dataset_to_index\n"
                                         "1,4,3,7\n0,3,0,3\n")
    assert dataset_episodes(tmp_path / "ranges.csv") == [DatasetEpisode(3, 0, 3), DatasetEpisode(4, 3, 7)]
    (tmp_path / "plain.csv").write_text("length\n10\n")
    assert dataset_episodes(tmp_path / "plain.csv") == [DatasetEpisode(10, None, None)]
    assert dataset_fps(tmp_path / "plain.csv") is None  # a table outside a dataset has no rate


def test_fps_is_read_from_the_datasets_info_json_from_any_path_in_it(tmp_path):
    meta = tmp_path / "ds" / "meta"
    (meta / "episodes" / "chunk-000").mkdir(parents=True)
    (meta / "info.json").write_text('{"fps": 50}')
    table = meta / "episodes" / "chunk-000" / "file-000.parquet"
    for path in (tmp_path / "ds", meta, meta / "episodes", table):
        assert dataset_fps(path) == (meta / "info.json", 50.0)
    (meta / "info.json").write_text('{"codebase_version": "v3.0"}')
    with pytest.raises(ArmError, match=r"info.json: no fps in this LeRobot info.json \(KeyError"):
        dataset_fps(tmp_path / "ds")
