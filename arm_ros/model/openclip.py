"""Load an OpenCLIP checkpoint (open_clip's state-dict layout, e.g. ViT-B-32 `open_clip_pytorch_model.bin`)
into the Hugging Face CLIPModel the clip encoder uses, without the open_clip package.

The architecture is read off the weights' shapes (width, layers, patch and image size, context
length; heads = width / 64 as in every released CLIP ViT). OpenCLIP checkpoints carry no
tokenizer: put the CLIP BPE files `vocab.json` and `merges.txt` (as in any Hugging Face CLIP
directory) beside the checkpoint. `quick_gelu` follows the OpenAI-trained weights; pass
`activation="gelu"` for LAION-trained ones.
"""
from __future__ import annotations

import re
from pathlib import Path

import torch

from arm_ros.core.errors import ArmError

SUFFIXES = (".pt", ".pth", ".bin", ".safetensors")
_BLOCK = {"ln_1": "layer_norm1", "ln_2": "layer_norm2", "mlp.c_fc": "mlp.fc1", "mlp.c_proj": "mlp.fc2",
          "attn.out_proj": "self_attn.out_proj"}


def _read_state_dict(path: Path) -> dict[str, torch.Tensor]:
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        state = load_file(path)
    else:
        state = torch.load(path, map_location="cpu", weights_only=True)
    if isinstance(state, dict) and "state_dict" in state:
        state = state["state_dict"]
    return {k.removeprefix("module."): v for k, v in state.items()}


def _tower(state: dict, src: str, dst: str, out: dict) -> int:
    """Copy one transformer's blocks; returns the number of layers."""
    layers = {int(m.group(1)) for k in state if (m := re.match(rf"{re.escape(src)}\.(\d+)\.", k))}
    for i in sorted(layers):
        a, b = f"{src}.{i}.", f"{dst}.{i}."
        for old, new in _BLOCK.items():
            for p in ("weight", "bias"):
                out[f"{b}{new}.{p}"] = state[f"{a}{old}.{p}"]
        for p in ("weight", "bias"):
            q, k, v = state[f"{a}attn.in_proj_{p}"].chunk(3)
            out[f"{b}self_attn.q_proj.{p}"], out[f"{b}self_attn.k_proj.{p}"], out[f"{b}self_attn.v_proj.{p}"] = q, k, v
    return len(layers)


def convert(state: dict[str, torch.Tensor]) -> tuple[dict, dict]:
    """OpenCLIP state dict -> (HF CLIPModel state dict, CLIPConfig kwargs)."""
    try:
        out: dict[str, torch.Tensor] = {}
        v_layers = _tower(state, "visual.transformer.resblocks", "vision_model.encoder.layers", out)
        t_layers = _tower(state, "transformer.resblocks", "text_model.encoder.layers", out)
        conv = state["visual.conv1.weight"]
        width, patch = conv.shape[0], conv.shape[-1]
        n_pos = state["visual.positional_embedding"].shape[0]
        out.update({
            "vision_model.embeddings.patch_embedding.weight": conv,
            "vision_model.embeddings.class_embedding": state["visual.class_embedding"],
            "vision_model.embeddings.position_embedding.weight": state["visual.positional_embedding"],
            "vision_model.pre_layrnorm.weight": state["visual.ln_pre.weight"],
            "vision_model.pre_layrnorm.bias": state["visual.ln_pre.bias"],
            "vision_model.post_layernorm.weight": state["visual.ln_post.weight"],
            "vision_model.post_layernorm.bias": state["visual.ln_post.bias"],
            "visual_projection.weight": state["visual.proj"].T.contiguous(),
            "text_model.embeddings.token_embedding.weight": state["token_embedding.weight"],
            "text_model.embeddings.position_embedding.weight": state["positional_embedding"],
            "text_model.final_layer_norm.weight": state["ln_final.weight"],
            "text_model.final_layer_norm.bias": state["ln_final.bias"],
            "text_projection.weight": state["text_projection"].T.contiguous(),
            "logit_scale": state["logit_scale"],
        })
    except KeyError as exc:
        raise ArmError(f"not an OpenCLIP CLIP state dict (missing {exc})") from None
    t_width = state["token_embedding.weight"].shape[1]
    config = {
        "vision_config": {"hidden_size": width, "intermediate_size": state["visual.transformer.resblocks.0.mlp.c_fc.weight"].shape[0],
                          "num_hidden_layers": v_layers, "num_attention_heads": max(1, width // 64), "patch_size": patch,
                          "image_size": int(round((n_pos - 1) ** 0.5)) * patch},
        "text_config": {"hidden_size": t_width, "intermediate_size": state["transformer.resblocks.0.mlp.c_fc.weight"].shape[0],
                        "num_hidden_layers": t_layers, "num_attention_heads": max(1, t_width // 64),
                        "vocab_size": state["token_embedding.weight"].shape[0],
                        "max_position_embeddings": state["positional_embedding"].shape[0]},
        "projection_dim": state["visual.proj"].shape[1],
    }
    return out, config


def to_openclip(hf_state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The inverse of `convert` (exporting an HF CLIP in OpenCLIP's layout)."""
    out = {}
    for k, v in hf_state.items():
        m = re.match(r"(vision_model|text_model)\.encoder\.layers\.(\d+)\.(.+)", k)
        if m:
            tower, i, rest = m.groups()
            base = f"{'visual.' if tower == 'vision_model' else ''}transformer.resblocks.{i}."
            for old, new in _BLOCK.items():
                if rest.startswith(new + "."):
                    out[base + old + rest[len(new):]] = v
            if rest.startswith("self_attn.q_proj."):
                p = rest.rsplit(".", 1)[1]
                prefix = k.rsplit("self_attn", 1)[0]
                out[f"{base}attn.in_proj_{p}"] = torch.cat([hf_state[f"{prefix}self_attn.{x}_proj.{p}"] for x in "qkv"])
    names = {"vision_model.embeddings.patch_embedding.weight": "visual.conv1.weight",
             "vision_model.embeddings.class_embedding": "visual.class_embedding",
             "vision_model.embeddings.position_embedding.weight": "visual.positional_embedding",
             "vision_model.pre_layrnorm.weight": "visual.ln_pre.weight", "vision_model.pre_layrnorm.bias": "visual.ln_pre.bias",
             "vision_model.post_layernorm.weight": "visual.ln_post.weight",
             "vision_model.post_layernorm.bias": "visual.ln_post.bias",
             "text_model.embeddings.token_embedding.weight": "token_embedding.weight",
             "text_model.embeddings.position_embedding.weight": "positional_embedding",
             "text_model.final_layer_norm.weight": "ln_final.weight", "text_model.final_layer_norm.bias": "ln_final.bias",
             "logit_scale": "logit_scale"}
    out.update({new: hf_state[old] for old, new in names.items()})
    out["visual.proj"] = hf_state["visual_projection.weight"].T.contiguous()
    out["text_projection"] = hf_state["text_projection.weight"].T.contiguous()
    return out


def load_openclip(path: Path, activation: str = "quick_gelu"):
    from transformers import CLIPConfig, CLIPModel, CLIPTokenizer

    tok_dir = path.parent
    if not (tok_dir / "vocab.json").is_file() or not (tok_dir / "merges.txt").is_file():
        raise ArmError(f"{path}: an OpenCLIP checkpoint has no tokenizer; put CLIP's vocab.json and merges.txt "
                       f"beside it in {tok_dir}")
    try:
        state = _read_state_dict(path)
    except Exception as exc:  # torch and safetensors raise several types for unreadable files
        raise ArmError(f"{path}: cannot read checkpoint: {exc}") from None
    try:
        hf_state, cfg = convert(state)
    except ArmError as exc:
        raise ArmError(f"{path}: {exc}") from None
    tokenizer = CLIPTokenizer(str(tok_dir / "vocab.json"), str(tok_dir / "merges.txt"))
    vocab = tokenizer.get_vocab()
    cfg["text_config"].update(hidden_act=activation, bos_token_id=vocab.get("<|startoftext|>", 0),
                              eos_token_id=vocab.get("<|endoftext|>", 2))
    cfg["vision_config"]["hidden_act"] = activation
    model = CLIPModel(CLIPConfig(**cfg))
    missing, unexpected = model.load_state_dict(hf_state, strict=False)
    missing = [k for k in missing if not k.endswith("position_ids")]
    if missing or unexpected:
        raise ArmError(f"{path}: weights do not fit CLIP ViT (missing {missing[:3]}, unexpected {unexpected[:3]})")
    return model, tokenizer
