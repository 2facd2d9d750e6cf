"""`arm label`'s server without a browser: token, frames, saving, resuming, the model's suggestions, errors.

A real uvicorn server on a free port of 127.0.0.1 over a copy of a sample bag, queried with urllib.
"""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from arm_ros.core.errors import ArmError
from arm_ros.core.labels import labels_path, load_labels, write_labels
from arm_ros.core.presets import CAMERAS
from arm_ros.core.sampling import Sampling
from arm_ros.labeler.episodes import DEFAULT_IMAGE_SIZE, LabelSession, labels_dest
from arm_ros.labeler.server import listen
from arm_ros.pipeline.cache import read_steps
from labelkit import BAG, TOKEN, call


def _request(address: str, method: str = "GET", body: object = None, token: str | None = TOKEN,
             etag: str | None = None) -> tuple[int, bytes]:
    """(status, body) of one request, the token where the page puts it (labelkit.call)."""
    r = call(address, method, body, token=token, headers={"If-Match": f'"{etag}"'} if etag else None)
    return r.status, r.body


def test_token_frames_save_and_resume(trossen, bag, serve, tmp_path):
    session = LabelSession.open([bag], trossen, Sampling(), cache_dir=tmp_path / "cache")
    base = serve(session)
    assert _request(base + "/api/episodes", token=None)[0] == 403
    assert _request(base + "/api/episodes", token="wrong")[0] == 403
    assert _request(base + "/", token=None)[0] == 403
    status, page = _request(base + "/")
    assert status == 200 and b"static/app.js?token=test-token" in page
    assert _request(base + "/static/app.js")[0] == 200 and _request(base + "/static/../episodes.py")[0] == 404

    detail = json.loads(_request(base + "/api/episodes/0")[1])
    assert len(detail["t_s"]) == 14 and detail["labels"] == [None] * 13 and detail["suggestion"] is None
    # the frames are exactly the sampler's, at the training input size, losslessly
    steps = read_steps(bag, trossen, DEFAULT_IMAGE_SIZE, Sampling())
    for tick, cam in ((0, "high"), (13, "right_wrist")):
        status, png = _request(base + f"/api/episodes/0/frames/{tick}/{cam}.png")
        rgb = cv2.cvtColor(cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        assert status == 200 and np.array_equal(rgb, steps.images[tick, CAMERAS.index(cam)])
    assert _request(base + "/api/episodes/0/frames/14/high.png")[0] == 404
    assert _request(base + "/api/episodes/1")[0] == 404

    dest = labels_dest(bag)
    for bad, why in (({"labels": [1] * 12, "success": True}, b"12 labels for 13"),
                     ({"labels": [2] * 13, "success": True}, b"must be -1, 0, 1 or null"),
                     ({"labels": [True] * 13, "success": True}, b"must be -1, 0, 1 or null"),
                     ({"labels": [1] * 13, "success": "yes"}, b"expected"), ([1, 2], b"not saved")):
        status, text = _request(base + "/api/episodes/0/labels", "PUT", bad)
        assert status == 400 and why in text, text
    assert not dest.exists()

    typed = [1, 1, None, 0, -1] + [None] * 8
    status, text = _request(base + "/api/episodes/0/labels", "PUT", {"labels": typed, "success": True},
                            etag=detail["etag"])
    assert status == 200 and json.loads(text)["labelled"] == 4
    saved = load_labels(dest)
    assert labels_path(bag) == dest and saved.source == "human" and saved.success
    assert saved.tick_ns.tolist() == steps.tick_ns.tolist()
    assert sorted(p.name for p in bag.iterdir()) == sorted(p.name for p in BAG.iterdir())  # nothing in the bag

    again = LabelSession.open([bag], trossen, Sampling(), cache_dir=tmp_path / "cache")
    assert again.episodes[0].labels == typed and again.episodes[0].success


def test_resume_refuses_labels_it_cannot_extend(trossen, bag, tmp_path):
    steps = read_steps(bag, trossen, DEFAULT_IMAGE_SIZE, Sampling())
    dest = labels_dest(bag)
    write_labels(dest, BAG.name, steps.tick_ns + 1, [None] * 13, False, "human")
    with pytest.raises(ArmError, match="tick times do not match"):
        LabelSession.open([bag], trossen, Sampling())
    write_labels(dest, BAG.name, steps.tick_ns, [1] * 13, False, "pseudo")
    with pytest.raises(ArmError, match="'pseudo' labels"):
        LabelSession.open([bag], trossen, Sampling())
    assert load_labels(dest).source == "pseudo"  # left as it was


def test_suggestions_are_what_arm_annotate_predicts(trossen, bag, tmp_path):
    """With a model, the page's suggestions are `arm annotate`'s advantages for the same bag."""
    import pyarrow.parquet as pq

    from arm_ros.core.resources import resolve_model
    from arm_ros.labeler.episodes import suggestion_json
    from arm_ros.pipeline.annotate import AnnotateOptions, annotate
    from arm_ros.pipeline.engine import load_engine

    engine = load_engine(resolve_model(None), threads=1)
    for mode in ("mimo", "causal"):
        session = LabelSession.open([bag], trossen, Sampling(), engine=engine, mode=mode)
        assert session.image_size == tuple(engine.cfg.image_size)
        sug = suggestion_json(session.episodes[0])
        annotate([bag], tmp_path / mode, engine, trossen, AnnotateOptions(mode=mode, plots=False, mcap=False))
        table = pq.read_table(tmp_path / mode / "progress.parquet").to_pydict()
        assert sug["labels"] == table["advantage"][1:]
        assert np.allclose(sug["progress"], table["progress"], atol=1e-4)
        assert all(1 / 3 <= c <= 1 for c in sug["confidence"])


def test_cli_errors_are_one_line(bag, tmp_path, capsys):
    from arm_ros.cli.main import main

    cases = ([str(tmp_path / "missing")], [str(bag), "--preset", "nosuch"], [str(bag)],  # agilex: no such topics
             [str(bag), "--preset", "trossen_aloha", "--model", str(tmp_path)],
             [str(bag), "--model", "m", "--image-size", "64", "48"])
    for args in cases:
        assert main(["label", *args, "--cache", str(tmp_path / "cache")]) == 2
        err = capsys.readouterr().err.strip()  # after the decoding bar, if it got that far
        assert "Traceback" not in err and err.splitlines()[-1].startswith("arm: error: "), err
    busy = listen("127.0.0.1", 0)
    with pytest.raises(ArmError, match="cannot listen"):
        listen("127.0.0.1", busy.getsockname()[1])
    busy.close()
