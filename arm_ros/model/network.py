"""The ARM network (paper Sec. 3.2.1): fused per-step embeddings, a causal Transformer over the
window, an interval head on consecutive hidden states and a completion head per frame."""
from __future__ import annotations

import torch
from torch import nn

from arm_ros.model.config import ModelConfig
from arm_ros.model.encoders import build_encoder


def mlp(d_in: int, d_out: int, d_hidden: int | None = None) -> nn.Sequential:
    d_hidden = d_hidden or d_out
    return nn.Sequential(nn.Linear(d_in, d_hidden), nn.GELU(), nn.Linear(d_hidden, d_out))


class Aggregator(nn.Module):
    """x_i = MLP(v_i) + MLP(s_i) + MLP(g) (eq. 1); {h} = Transformer({x}) with a causal mask (eq. 2).
    With `progress_input`, + MLP(p) for every frame, p the progress before the window's first frame."""

    def __init__(self, cfg: ModelConfig, vis_dim: int, task_dim: int, n_interval: int = 3) -> None:
        super().__init__()
        d = cfg.d_model
        self.vis_proj = mlp(vis_dim, d)
        self.state_proj = mlp(cfg.state_dim, d)
        self.task_proj = mlp(task_dim, d)
        self.progress_proj = mlp(1, d) if cfg.progress_input else None
        self.pos = nn.Parameter(torch.zeros(cfg.window, d))
        layer = nn.TransformerEncoderLayer(d, cfg.n_heads, 4 * d, cfg.dropout, activation="gelu",
                                           batch_first=True, norm_first=True)
        self.transformer = nn.TransformerEncoder(layer, cfg.n_layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(d)
        self.interval_head = mlp(2 * d, n_interval, d)  # on (h_i, h_i+1)
        self.completion_head = mlp(d, 1, d)

    def hidden(self, vis: torch.Tensor, state: torch.Tensor, task: torch.Tensor,
               progress: torch.Tensor | None = None) -> torch.Tensor:
        """(B, T, Dv), (B, T, S), (B, Dg) and, with `progress_input`, the (B,) progress before each window
        -> (B, T, d); output t sees frames <= t only."""
        t = vis.shape[1]
        x = self.vis_proj(vis) + self.state_proj(state) + self.task_proj(task)[:, None] + self.pos[:t]
        if self.progress_proj is not None:
            if progress is None:
                raise ValueError("this model takes the progress before each window (progress_input)")
            x = x + self.progress_proj(progress.to(x.dtype)[:, None, None])
        mask = nn.Transformer.generate_square_subsequent_mask(t, device=x.device, dtype=x.dtype)
        return self.norm(self.transformer(x, mask=mask, is_causal=True))

    def forward(self, vis: torch.Tensor, state: torch.Tensor, task: torch.Tensor,
                progress: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Interval logits (B, T-1, 3) for (frame i, frame i+1) and completion logits (B, T)."""
        h = self.hidden(vis, state, task, progress)
        interval = self.interval_head(torch.cat([h[:, :-1], h[:, 1:]], dim=-1))
        return interval, self.completion_head(h).squeeze(-1)


class ArmModel(nn.Module):
    """Encoder + aggregator. `encode_steps` runs once per step (cacheable); `forward` per window."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.encoder = build_encoder(cfg)
        self.aggregator = Aggregator(cfg, self.encoder.feature_dim, self.encoder.task_dim)
        self.register_buffer("state_mean", torch.tensor(cfg.state_mean, dtype=torch.float32), persistent=False)
        self.register_buffer("state_std", torch.tensor(cfg.state_std, dtype=torch.float32), persistent=False)

    def encode_steps(self, images: torch.Tensor) -> torch.Tensor:
        """uint8 (N, cameras, H, W, 3) -> (N, feature_dim)."""
        return self.encoder.encode(images)

    def forward(self, feats: torch.Tensor, state: torch.Tensor, task_index: torch.Tensor,
                progress: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Step features (B, T, Dv), raw states (B, T, 14), task indices (B,) and, with `progress_input`,
        the (B,) progress before each window -> (interval, completion) logits."""
        state = (state - self.state_mean) / self.state_std
        return self.aggregator(feats, state, self.encoder.encode_task(task_index), progress)

    def trainable_state_dict(self) -> dict[str, torch.Tensor]:
        """What a checkpoint stores: everything but a frozen encoder (CLIP comes from clip_path)."""
        return {k: v for k, v in self.state_dict().items()
                if self.encoder.trainable or not k.startswith("encoder.clip.")}
