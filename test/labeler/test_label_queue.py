"""`arm label --model`'s order without a browser: the session serves episodes as `arm queue` ranks them, an
episode a person labelled completely last however informative, and the page's JSON carries each score and
reason, the intervals' uncertainty, the uncertain-first order and which intervals are sure."""
from __future__ import annotations

import shutil
from pathlib import Path

from labelkit import ROOT

from arm_ros.core.images import encode_png
from arm_ros.core.labels import load_labels, write_labels
from arm_ros.core.sampling import Sampling
from arm_ros.labeler.episodes import LabelSession, episode_json, summary_json
from arm_ros.pipeline.cache import read_steps
from arm_ros.pipeline.engine import load_engine

DROP, STALL = "episode_0901_drop", "episode_0902_stall"


def _session(bags: Path, trossen, cache: Path) -> LabelSession:
    engine = load_engine(ROOT / "models" / "arm_sim_cnn", threads=1)
    return LabelSession.open([bags], trossen, Sampling(rate_hz=1.0), cache_dir=cache, engine=engine)


def test_episodes_come_in_the_queue_s_order_and_a_labelled_one_last(tmp_path, trossen):
    bags = tmp_path / "bags"
    for name in (STALL, DROP):  # the stall first on disk: the order served is the ranking's, not the folder's
        shutil.copytree(ROOT / "bags" / name, bags / name)
    session = _session(bags, trossen, tmp_path / "cache")
    summary = summary_json(session)
    assert [s["name"] for s in summary] == [DROP, STALL]
    assert summary[0]["score"] > summary[1]["score"] and summary[0]["reason"].startswith("falls at 7 s")
    suggestion = episode_json(session, 0)["suggestion"]
    assert len(suggestion["uncertainty"]) == len(suggestion["sure"]) == 13
    order = suggestion["order"]
    assert sorted(order) == list(range(13))
    assert [suggestion["uncertainty"][i] for i in order] == sorted(suggestion["uncertainty"], reverse=True)
    assert not all(suggestion["sure"]) and any(suggestion["sure"])
    drop = read_steps(bags / DROP, trossen, session.image_size, session.sampling, cache_dir=tmp_path / "cache")
    assert session.frame_png(0, 5, "high") == encode_png(drop.images[5, 0])  # the decoded steps followed the order

    truth = load_labels(ROOT / "bags" / f"{DROP}.truth.json")
    write_labels(bags / f"{DROP}.labels.json", DROP, truth.tick_ns, truth.labels.tolist(), False, "human")
    summary = summary_json(_session(bags, trossen, tmp_path / "cache"))
    assert [s["name"] for s in summary] == [STALL, DROP]
    assert summary[1]["score"] == 0 and summary[1]["reason"] == "labelled by a person"
