"""The ARM network: shapes, causality, losses, checkpoints and both encoders."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from arm_ros.core.errors import ArmError
from arm_ros.model.checkpoint import load_checkpoint, save_checkpoint
from arm_ros.model.config import ModelConfig
from arm_ros.model.losses import IGNORE, arm_loss, focal_loss
from arm_ros.model.network import ArmModel
from arm_ros.testing.clip_random import save_random_clip
from arm_ros.testing.models import SMALL, small_model


def inputs(model: ArmModel, b: int = 2, t: int = 5):
    g = torch.Generator().manual_seed(1)
    w, h = model.cfg.image_size
    images = torch.randint(0, 256, (b * t, 3, h, w, 3), dtype=torch.uint8, generator=g)
    feats = model.encode_steps(images).reshape(b, t, -1)
    return feats, torch.randn(b, t, 14, generator=g), torch.zeros(b, dtype=torch.long)


def test_shapes():
    model = small_model()
    feats, state, task = inputs(model)
    assert feats.shape == (2, 5, 3 * 4 * 8 * 9)
    interval, completion = model(feats, state, task)
    assert interval.shape == (2, 4, 3) and completion.shape == (2, 5)
    assert ModelConfig().n_layers == 8 and ModelConfig().window == 5 and ModelConfig().rate_hz == 1.0


def test_causal_mask_no_output_depends_on_a_later_frame():
    model = small_model()
    feats, state, task = inputs(model)
    interval, completion = model(feats, state, task)
    for t in range(5):
        f2, s2 = feats.clone(), state.clone()
        f2[:, t + 1:] += 5 * torch.randn_like(f2[:, t + 1:])
        s2[:, t + 1:] += 5
        i2, c2 = model(f2, s2, task)
        assert torch.allclose(completion[:, : t + 1], c2[:, : t + 1], atol=1e-5)
        assert torch.allclose(interval[:, :t], i2[:, :t], atol=1e-5)  # interval t uses frames t, t+1
        if t < 4:
            assert not torch.allclose(completion[:, t + 1:], c2[:, t + 1:], atol=1e-3)


def test_prefix_window_equals_short_window():
    """Before five steps exist the node runs a shorter window: it must give the prefix's outputs."""
    model = small_model()
    feats, state, task = inputs(model)
    interval, completion = model(feats, state, task)
    i3, c3 = model(feats[:, :3], state[:, :3], task)
    assert torch.allclose(completion[:, :3], c3, atol=1e-5) and torch.allclose(interval[:, :2], i3, atol=1e-5)


def test_focal_loss_values():
    logits = torch.tensor([0.0, 2.0, -1.0])
    target = torch.tensor([1.0, 0.0, 0.0])
    p = torch.sigmoid(logits)
    expected = [
        -2.0 * (1 - p[0]) ** 2 * math.log(p[0]),  # positive, weighted by alpha = 2
        -(p[1]) ** 2 * math.log(1 - p[1]),  # negative: p_t = 1 - p
        -(p[2]) ** 2 * math.log(1 - p[2]),
    ]
    assert torch.isclose(focal_loss(logits, target), torch.tensor(expected).mean(), atol=1e-6)
    assert torch.isclose(focal_loss(logits, target, gamma=0.0, alpha=1.0),
                         torch.nn.functional.binary_cross_entropy_with_logits(logits, target), atol=1e-6)
    # an easy, well-classified example costs far less than under cross-entropy
    easy = focal_loss(torch.tensor([6.0]), torch.tensor([1.0]))
    assert easy < 1e-4


def test_arm_loss_ignores_unlabelled_intervals():
    interval = torch.randn(1, 4, 3)
    target = torch.tensor([[2, IGNORE, 0, 1]])
    comp = torch.zeros(1, 5)
    total, parts = arm_loss(interval, target, comp, torch.zeros(1, 5), torch.ones(1, 5))
    ce = torch.nn.functional.cross_entropy(interval[0, [0, 2, 3]], target[0, [0, 2, 3]])
    assert math.isclose(parts["ce"], float(ce), rel_tol=1e-5)
    assert math.isclose(float(total), parts["ce"] + parts["focal"], rel_tol=1e-5)


def test_checkpoint_round_trip(tmp_path: Path):
    model = small_model(ref_progress_steps=7.5)
    save_checkpoint(model, tmp_path / "ckpt", {"note": "test"})
    loaded = load_checkpoint(tmp_path / "ckpt")
    assert loaded.cfg == model.cfg and loaded.cfg.ref_progress_steps == 7.5
    feats, state, task = inputs(model)
    for a, b in zip(model(feats, state, task), loaded(feats, state, task)):
        assert torch.allclose(a, b)


def test_checkpoint_mismatch_names_the_field(tmp_path: Path):
    save_checkpoint(small_model(), tmp_path / "ckpt")
    with pytest.raises(ArmError, match="field 'window' is 5, expected 4"):
        load_checkpoint(tmp_path / "ckpt", expect={"window": 4})
    with pytest.raises(ArmError, match="not an arm_ros checkpoint"):
        load_checkpoint(tmp_path)
    cfg_file = tmp_path / "ckpt" / "config.json"
    cfg_file.write_text(cfg_file.read_text().replace('"d_model": 32', '"d_model": 64'))
    with pytest.raises(ArmError, match="has shape .* config implies"):
        load_checkpoint(tmp_path / "ckpt")


def test_clip_encoder_from_a_hugging_face_directory(tmp_path: Path):
    clip_dir = save_random_clip(tmp_path / "tiny_clip")
    model = small_model(encoder="clip", clip_path=str(clip_dir), image_size=(32, 32))
    feats, state, task = inputs(model)
    assert feats.shape == (2, 5, 3 * 16)
    assert torch.allclose(feats.reshape(-1, 16).norm(dim=-1), torch.ones(30), atol=1e-4)  # unit CLIP embeddings
    assert model.encoder.task_features.shape == (1, 16)
    interval, completion = model(feats, state, task)
    assert interval.shape == (2, 4, 3)
    # the checkpoint holds the aggregator only; CLIP comes back from clip_path
    save_checkpoint(model, tmp_path / "ckpt")
    from safetensors.torch import load_file

    assert not any(k.startswith("encoder.clip.") for k in load_file(tmp_path / "ckpt" / "model.safetensors"))
    loaded = load_checkpoint(tmp_path / "ckpt")
    assert torch.allclose(loaded(feats, state, task)[1], completion, atol=1e-5)


@pytest.mark.parametrize("problem, match", [("missing", "needs clip_path"), ("empty", "no config.json"),
                                            ("size", "CLIP takes 32x32 images")])
def test_clip_path_errors(tmp_path: Path, problem: str, match: str):
    if problem == "missing":
        kw = {"clip_path": ""}
    elif problem == "empty":
        (tmp_path / "empty").mkdir()
        kw = {"clip_path": str(tmp_path / "empty")}
    else:
        kw = {"clip_path": str(save_random_clip(tmp_path / "c")), "image_size": (64, 64)}
    with pytest.raises(ArmError, match=match):
        ArmModel(ModelConfig(**{**SMALL, "encoder": "clip", **kw}))


def test_state_normalisation_is_applied():
    model = small_model(state_mean=tuple([1.0] * 14), state_std=tuple([2.0] * 14))
    feats, state, task = inputs(model)
    ref = small_model()
    with torch.no_grad():
        a = model(feats, state, task)[1]
        b = ref(feats, (state - 1.0) / 2.0, task)[1]
    assert torch.allclose(a, b, atol=1e-5)
    assert np.isfinite(a.numpy()).all()


def test_clip_encoder_from_an_openclip_checkpoint(tmp_path: Path):
    """The same weights in OpenCLIP's layout give the same features as the HF directory."""
    from transformers import CLIPModel

    from arm_ros.model.openclip import to_openclip

    hf_dir = save_random_clip(tmp_path / "hf")
    oc_dir = tmp_path / "openclip"
    oc_dir.mkdir()
    for name in ("vocab.json", "merges.txt"):
        (oc_dir / name).write_bytes((hf_dir / name).read_bytes())
    hf = CLIPModel.from_pretrained(hf_dir)
    torch.save(to_openclip(hf.state_dict()), oc_dir / "open_clip_pytorch_model.bin")
    via_hf = small_model(encoder="clip", clip_path=str(hf_dir), image_size=(32, 32))
    via_oc = small_model(encoder="clip", clip_path=str(oc_dir / "open_clip_pytorch_model.bin"), image_size=(32, 32))
    images = torch.randint(0, 256, (4, 3, 32, 32, 3), dtype=torch.uint8)
    assert torch.allclose(via_hf.encode_steps(images), via_oc.encode_steps(images), atol=1e-5)
    assert torch.allclose(via_hf.encoder.task_features, via_oc.encoder.task_features, atol=1e-5)
    (oc_dir / "merges.txt").unlink()
    with pytest.raises(ArmError, match="has no tokenizer"):
        small_model(encoder="clip", clip_path=str(oc_dir / "open_clip_pytorch_model.bin"), image_size=(32, 32))


@pytest.mark.parametrize("field, value, match", [
    ("window", 1, "window must be an integer >= 2 \\(the interval head compares consecutive frames\\)"),
    ("encoder", "vit", "encoder must be one of cnn, clip"),
    ("d_model", 31, "d_model \\(31\\) must be divisible by n_heads"),
    ("cnn_width", 12, "cnn_width must be a multiple of 8"),
    ("image_size", (4, 4), "image_size must be \\(width, height\\)"),
    ("dropout", 1.0, "dropout must be in \\[0, 1\\)"),
    ("anchor_hold", 0, "anchor_hold must be an integer >= 1"),
    ("regress_fraction", 1.5, "regress_fraction must be in \\[0, 1\\]"),
    ("state_std", (1.0,) * 13, "state_mean and state_std need 14 values each"),
])
def test_model_config_names_the_bad_field(tmp_path: Path, field, value, match):
    with pytest.raises(ArmError, match=match):
        ModelConfig(**{field: value})
    save_checkpoint(small_model(), tmp_path / "ckpt")  # the same check guards a checkpoint's config.json
    cfg_file = tmp_path / "ckpt" / "config.json"
    data = json.loads(cfg_file.read_text())
    data["config"][field] = list(value) if isinstance(value, tuple) else value
    cfg_file.write_text(json.dumps(data))
    with pytest.raises(ArmError, match=f"config.json: bad checkpoint config: .*{match}"):
        load_checkpoint(tmp_path / "ckpt")


def test_arm_loss_weights_intervals_and_completions():
    """Pseudo-labels count less: both loss terms are weighted means over their targets."""
    torch.manual_seed(0)
    interval, completion = torch.randn(2, 4, 3), torch.randn(2, 5)
    y_int, y_comp = torch.tensor([[2, 1, 0, IGNORE], [1, 1, 2, 0]]), torch.zeros(2, 5)
    w = torch.tensor([[1.0], [0.25]])
    _, parts = arm_loss(interval, y_int, completion, y_comp, w.expand(2, 5), interval_weight=w.expand(2, 4))
    per = torch.nn.functional.cross_entropy(interval.reshape(-1, 3), y_int.reshape(-1), ignore_index=IGNORE,
                                            reduction="none").reshape(2, 4)
    weights = torch.tensor([[1.0, 1, 1, 0], [0.25, 0.25, 0.25, 0.25]])
    assert math.isclose(parts["ce"], float((per * weights).sum() / weights.sum()), rel_tol=1e-5)
    _, unweighted = arm_loss(interval, y_int, completion, y_comp, torch.ones(2, 5))
    assert not math.isclose(parts["ce"], unweighted["ce"], rel_tol=1e-3)
