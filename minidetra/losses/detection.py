"""Detection refinement loss L_det of one refinement block (paper §3.3 "Detection refinement loss").

After Hungarian matching (`minidetra.losses.matcher`), with K matched (prediction, object) pairs:

    L_det = L_cls + beta * L_L1 + gamma * L_gIoU

* L_cls: binary focal loss on the confidence logit of every valid query, target 1 for matched queries and 0
  for the others, summed and divided by max(K, 1) (DETR's normalisation by the number of boxes);
* L_L1: L1 distance between matched boxes in the representation (x, y, l, w, sin theta, cos theta) (see
  `box_l1_params`), summed over the 6 numbers and divided by max(K, 1);
* L_gIoU: mean over matched pairs of 1 - rotated gIoU.

Differences from the paper: the paper does not say which box parameters the L1 loss uses; we take
(x, y, l, w, sin theta, cos theta), which has no jump at theta = +-pi and tells the front from the back
(the gIoU cannot: a box and its 180-degree turn are the same rectangle).
"""
from __future__ import annotations

import torch
from torch import Tensor

from minidetra.config import Config
from minidetra.geometry import rotated_giou
from minidetra.losses.focal import sigmoid_focal_loss
from minidetra.losses.matcher import box_l1_params


def flatten_matches(matches: list[tuple[Tensor, Tensor]], device=None) -> tuple[Tensor, Tensor, Tensor]:
    """Per-scene (pred_idx, gt_idx) lists -> (batch_idx, pred_idx, gt_idx), each (K,) long."""
    if len(matches) == 0:
        empty = torch.zeros(0, dtype=torch.long, device=device)
        return empty, empty, empty
    batch_idx = torch.cat([torch.full_like(p, b) for b, (p, _) in enumerate(matches)])
    return batch_idx, torch.cat([p for p, _ in matches]), torch.cat([g for _, g in matches])


def detection_loss(block_out: dict, batch: dict, matches: list[tuple[Tensor, Tensor]], cfg: Config,
                   query_valid: Tensor | None = None) -> dict[str, Tensor]:
    """L_det of one block.

    block_out: "boxes" (B, N, 5), "logits" (B, N). batch: "boxes" (B, M, 5). matches: per scene
    (pred_idx, gt_idx) from `HungarianMatcher`. query_valid (B, N) bool or None (all valid); invalid
    queries get no loss. Returns {"cls", "l1", "giou", "loss", "num_matched"}, all scalars.
    """
    boxes, logits = block_out["boxes"], block_out["logits"]
    B, N = logits.shape
    if boxes.shape != (B, N, 5):
        raise ValueError(f"block boxes must be (B, N, 5) = {(B, N, 5)}, got {tuple(boxes.shape)}")
    if len(matches) != B:
        raise ValueError(f"expected matches for {B} scenes, got {len(matches)}")
    if query_valid is None:
        query_valid = torch.ones(B, N, dtype=torch.bool, device=logits.device)
    b_idx, p_idx, g_idx = flatten_matches(matches, logits.device)          # (K,) each
    num = torch.tensor(float(len(b_idx)), device=logits.device).clamp_min(1.0)
    # 1) classification: matched queries are positives, every other valid query a negative
    target = torch.zeros_like(logits)                                      # (B, N)
    target[b_idx, p_idx] = 1.0
    focal = sigmoid_focal_loss(logits, target, cfg.loss.focal_alpha, cfg.loss.focal_gamma)   # (B, N)
    cls = (focal * query_valid).sum() / num
    # 2) box regression on matched pairs
    pred = boxes[b_idx, p_idx]                                              # (K, 5)
    gt = batch["boxes"].to(boxes.dtype)[b_idx, g_idx]                       # (K, 5)
    l1 = (box_l1_params(pred) - box_l1_params(gt)).abs().sum() / num
    giou = (1.0 - rotated_giou(pred, gt)).sum() / num
    loss = cls + cfg.loss.beta * l1 + cfg.loss.gamma * giou
    return {"cls": cls, "l1": l1, "giou": giou, "loss": loss, "num_matched": torch.tensor(float(len(b_idx)))}
