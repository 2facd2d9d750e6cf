"""Random-init CLIP models in the Hugging Face on-disk format.

No CLIP weights can be downloaded where this project is built and tested, so the clip encoder's
loading code is exercised on models made here: `tiny` for tests, `vit-b-32` (the real ViT-B/32
architecture, random weights) for throughput benchmarks, which do not depend on the weights. The
tokenizer is character-level (no BPE merges): fine for the code path, not for real instructions.
"""
from __future__ import annotations

import json
from pathlib import Path

SIZES = {
    # heads of 64 dimensions, as in every released CLIP (the OpenCLIP loader relies on it)
    "tiny": {"text": {"hidden_size": 64, "intermediate_size": 128, "num_hidden_layers": 2, "num_attention_heads": 1},
             "vision": {"image_size": 32, "patch_size": 8, "hidden_size": 64, "intermediate_size": 128,
                        "num_hidden_layers": 2, "num_attention_heads": 1},
             "projection_dim": 16},
    "vit-b-32": {"text": {}, "vision": {"image_size": 224, "patch_size": 32}, "projection_dim": 512},
}


def _bytes_to_unicode() -> dict[int, str]:
    """CLIP's reversible byte -> printable character map."""
    bs = list(range(ord("!"), ord("~") + 1)) + list(range(ord("¡"), ord("¬") + 1)) + list(range(ord("®"), ord("ÿ") + 1))
    cs = bs[:]
    n = 0
    for b in range(256):
        if b not in bs:
            bs.append(b)
            cs.append(256 + n)
            n += 1
    return dict(zip(bs, map(chr, cs)))


def save_random_clip(path: str | Path, size: str = "tiny", seed: int = 0) -> Path:
    import torch
    from transformers import CLIPConfig, CLIPModel, CLIPTokenizer

    spec = SIZES[size]
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    chars = list(_bytes_to_unicode().values())
    vocab = {t: i for i, t in enumerate(chars + [c + "</w>" for c in chars] + ["<|startoftext|>", "<|endoftext|>"])}
    (path / "vocab.json").write_text(json.dumps(vocab))
    (path / "merges.txt").write_text("#version: 0.2\n")
    tokenizer = CLIPTokenizer(str(path / "vocab.json"), str(path / "merges.txt"))
    config = CLIPConfig(
        text_config={"vocab_size": len(vocab), "max_position_embeddings": 77, "bos_token_id": vocab["<|startoftext|>"],
                     "eos_token_id": vocab["<|endoftext|>"], **spec["text"]},
        vision_config=spec["vision"], projection_dim=spec["projection_dim"])
    torch.manual_seed(seed)
    CLIPModel(config).save_pretrained(path)
    tokenizer.save_pretrained(path)
    return path
