"""Binary focal loss (Lin et al., ICCV 2017), used by DeTra for the score heatmap and the detection
confidences (paper §3.3 "Initial pose loss" and "Detection refinement loss").

With p = sigmoid(logit) and a target t in {0, 1} (soft targets in [0, 1] also work), let
p_t = p t + (1 - p)(1 - t) and alpha_t = alpha t + (1 - alpha)(1 - t). Then

    FL = -alpha_t (1 - p_t)^gamma log(p_t),

i.e. the cross-entropy down-weighted by (1 - p_t)^gamma, so the many easy negatives of a dense heatmap or of
unmatched queries do not swamp the few positives.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor


def sigmoid_focal_loss(logits: Tensor, targets: Tensor, alpha: float | None = 0.25, gamma: float = 2.0,
                       reduction: str = "none") -> Tensor:
    """Binary focal loss on logits.

    logits, targets: same shape (...); targets in [0, 1] (1 = positive). alpha weights the positives
    (None: no weighting), gamma focuses on hard examples. reduction: "none" -> (...), "sum" or "mean" -> ().
    """
    if logits.shape != targets.shape:
        raise ValueError(f"logits {tuple(logits.shape)} and targets {tuple(targets.shape)} must have the same shape")
    if reduction not in ("none", "sum", "mean"):
        raise ValueError(f"reduction must be 'none', 'sum' or 'mean', got {reduction!r}")
    targets = targets.to(logits.dtype)
    p = torch.sigmoid(logits)
    ce = F.binary_cross_entropy_with_logits(logits, targets, reduction="none")   # = -log(p_t), stable
    p_t = p * targets + (1 - p) * (1 - targets)
    loss = ce * (1 - p_t) ** gamma
    if alpha is not None:
        loss = loss * (alpha * targets + (1 - alpha) * (1 - targets))
    if reduction == "sum":
        return loss.sum()
    if reduction == "mean":
        return loss.mean()
    return loss


def focal_cost(logits: Tensor, alpha: float = 0.25, gamma: float = 2.0) -> Tensor:
    """Matching cost of calling each prediction a positive, as in Deformable DETR: (...) -> (...).

    cost = FL(logit, target=1) - FL(logit, target=0): negative for confident predictions, so the Hungarian
    matcher prefers them; an unconfident prediction is cheap to leave unmatched.
    """
    ones = torch.ones_like(logits)
    return (sigmoid_focal_loss(logits, ones, alpha, gamma)
            - sigmoid_focal_loss(logits, torch.zeros_like(logits), alpha, gamma))
