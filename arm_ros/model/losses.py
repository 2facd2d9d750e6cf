"""L_ARM = lambda_int * CE(interval) + lambda_succ * Focal(completion) (paper Sec. 3.2.1, eq. 3)."""
from __future__ import annotations

import torch
from torch.nn import functional as F

IGNORE = -100  # interval targets with this value (unlabelled) do not count


def focal_loss(logits: torch.Tensor, target: torch.Tensor, gamma: float = 2.0, alpha: float = 2.0,
               mask: torch.Tensor | None = None) -> torch.Tensor:
    """Binary focal loss, mean over (masked) elements: -w_t (1 - p_t)^gamma log p_t.

    `alpha` weights the positive (completed) frames, w_t = alpha for target 1 and 1 for target 0:
    the paper's table gives alpha = 2.0, which only makes sense as such a positive weight.
    """
    log_p = F.logsigmoid(logits)
    log_not_p = F.logsigmoid(-logits)
    log_pt = torch.where(target > 0.5, log_p, log_not_p)
    weight = torch.where(target > 0.5, torch.full_like(logits, alpha), torch.ones_like(logits))
    loss = -weight * (1 - log_pt.exp()).pow(gamma) * log_pt
    if mask is not None:
        return (loss * mask).sum() / mask.sum().clamp(min=1)
    return loss.mean()


def arm_loss(interval_logits: torch.Tensor, interval_target: torch.Tensor, completion_logits: torch.Tensor,
             completion_target: torch.Tensor, completion_mask: torch.Tensor, lambda_int: float = 1.0,
             lambda_succ: float = 1.0, gamma: float = 2.0, alpha: float = 2.0,
             interval_weight: torch.Tensor | None = None) -> tuple[torch.Tensor, dict]:
    """Interval targets are class indices (0 regress, 1 stagnant, 2 progress) or IGNORE.

    `completion_mask` weights each completion target and `interval_weight` (same shape as
    `interval_target`, default 1) each interval target: both losses are weighted means, so
    pseudo-labels can count less than a person's labels.
    """
    labelled = interval_target != IGNORE
    weight = labelled.float() if interval_weight is None else interval_weight * labelled
    if weight.sum() > 0:
        per = F.cross_entropy(interval_logits.reshape(-1, 3), interval_target.reshape(-1), ignore_index=IGNORE,
                              reduction="none")
        ce = (per * weight.reshape(-1)).sum() / weight.sum()
    else:
        ce = interval_logits.sum() * 0
    focal = focal_loss(completion_logits, completion_target, gamma, alpha, completion_mask)
    total = lambda_int * ce + lambda_succ * focal
    return total, {"ce": float(ce.detach()), "focal": float(focal.detach())}
