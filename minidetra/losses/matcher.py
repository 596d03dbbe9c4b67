"""DETR-style bipartite (Hungarian) matching of predicted boxes to ground truth (paper §3.3, "Detection
refinement loss": "we first match the detections to the ground truth bounding boxes through bipartite
matching as proposed in DETR").

For one scene with N predictions and M ground-truth boxes the cost of assigning prediction n to object m is

    C[n, m] = w_cls * focal_cost(logit_n) + w_l1 * |b_n - b_m|_1 + w_giou * (-gIoU(b_n, b_m)),

with b = (x, y, l, w, sin theta, cos theta) for the L1 term (see `box_l1_params`) and the rotated gIoU of
`minidetra.geometry`. `scipy.optimize.linear_sum_assignment` then picks min(N, M) pairs, each prediction and
each object used at most once, minimising the summed cost. Unmatched predictions become negatives.

Differences from the paper: the paper does not give the cost weights; ours are `LossConfig.match_*`.
"""
from __future__ import annotations

import torch
from scipy.optimize import linear_sum_assignment
from torch import Tensor

from minidetra.config import LossConfig
from minidetra.geometry import pairwise_rotated_giou
from minidetra.losses.focal import focal_cost


def box_l1_params(boxes: Tensor) -> Tensor:
    """The box representation of the L1 terms: (..., 5) -> (..., 6) = (x, y, l, w, sin theta, cos theta).

    sin/cos instead of theta: no jump at +-pi, while theta and theta + pi (front/back) stay distinct.
    """
    theta = boxes[..., 4]
    return torch.cat([boxes[..., :4], torch.sin(theta)[..., None], torch.cos(theta)[..., None]], dim=-1)


class HungarianMatcher:
    """Matches predictions to ground truth per scene; costs are computed without gradients."""

    def __init__(self, cost_class: float = 1.0, cost_l1: float = 0.2, cost_giou: float = 1.0,
                 focal_alpha: float = 0.25, focal_gamma: float = 2.0) -> None:
        self.cost_class, self.cost_l1, self.cost_giou = cost_class, cost_l1, cost_giou
        self.focal_alpha, self.focal_gamma = focal_alpha, focal_gamma

    @classmethod
    def from_config(cls, cfg: LossConfig) -> "HungarianMatcher":
        return cls(cfg.match_cls, cfg.match_l1, cfg.match_giou, cfg.focal_alpha, cfg.focal_gamma)

    @torch.no_grad()
    def cost_matrix(self, pred_boxes: Tensor, pred_logits: Tensor, gt_boxes: Tensor) -> Tensor:
        """pred_boxes (N, 5), pred_logits (N,), gt_boxes (M, 5) -> cost (N, M).

        C[n, m] = cost_class * focal_cost(logit_n) + cost_l1 * |box_l1_params(b_n) - box_l1_params(g_m)|_1
                  - cost_giou * gIoU(b_n, g_m):
        the classification term `focal_cost(pred_logits, focal_alpha, focal_gamma)` depends on the prediction
        only (broadcast over m); the L1 distance sums the 6 numbers of `box_l1_params`; the rotated gIoU of
        every pair comes from `pairwise_rotated_giou` (imported at the top of this module).
        """
        gt_boxes = gt_boxes.to(pred_boxes.dtype)
        ### BEGIN SOLUTION hungarian_matching
        cls = focal_cost(pred_logits, self.focal_alpha, self.focal_gamma)          # (N,)
        l1 = torch.cdist(box_l1_params(pred_boxes), box_l1_params(gt_boxes), p=1)  # (N, M)
        giou = pairwise_rotated_giou(pred_boxes, gt_boxes)                         # (N, M)
        return self.cost_class * cls[:, None] + self.cost_l1 * l1 - self.cost_giou * giou
        ### END SOLUTION

    @torch.no_grad()
    def __call__(self, pred_boxes: Tensor, pred_logits: Tensor, gt_boxes: Tensor, gt_valid: Tensor,
                 pred_valid: Tensor | None = None) -> list[tuple[Tensor, Tensor]]:
        """Match a batch.

        pred_boxes (B, N, 5), pred_logits (B, N), gt_boxes (B, M, 5), gt_valid (B, M) bool,
        pred_valid (B, N) bool or None (all valid).
        Returns per scene (pred_idx, gt_idx), two long tensors of equal length K <= min(#valid preds,
        #valid objects), indices into the padded N and M axes, sorted by pred_idx.

        Per scene: the cost matrix of the valid predictions and valid objects (rows and columns are positions
        in those valid subsets) is minimised by `scipy.optimize.linear_sum_assignment` on a float64 numpy copy;
        its (rows, cols), sorted by row, are mapped back to indices of the padded axes. A scene without valid
        predictions or objects gives two empty long tensors.
        """
        B, N = pred_logits.shape
        if pred_boxes.shape != (B, N, 5):
            raise ValueError(f"pred_boxes must be (B, N, 5) = {(B, N, 5)}, got {tuple(pred_boxes.shape)}")
        if gt_boxes.ndim != 3 or gt_boxes.shape[0] != B or gt_boxes.shape[2] != 5 \
                or gt_valid.shape != gt_boxes.shape[:2]:
            raise ValueError(f"gt_boxes must be (B, M, 5) with gt_valid (B, M), got {tuple(gt_boxes.shape)} "
                             f"and {tuple(gt_valid.shape)}")
        if pred_valid is None:
            pred_valid = torch.ones(B, N, dtype=torch.bool, device=pred_logits.device)
        matches = []
        for b in range(B):
            pred_ids = pred_valid[b].nonzero().squeeze(1)                  # (Nv,)
            gt_ids = gt_valid[b].nonzero().squeeze(1)                      # (Mv,)
            empty = torch.zeros(0, dtype=torch.long, device=pred_logits.device)
            if len(pred_ids) == 0 or len(gt_ids) == 0:
                matches.append((empty, empty.clone()))
                continue
            cost = self.cost_matrix(pred_boxes[b, pred_ids], pred_logits[b, pred_ids], gt_boxes[b, gt_ids])
            if not torch.isfinite(cost).all():
                raise ValueError("matching cost is not finite: the predictions contain NaN or inf")
            ### BEGIN SOLUTION hungarian_matching
            # scipy's solver runs on the CPU, in float64: move first, then widen (MPS has no float64)
            rows, cols = linear_sum_assignment(cost.cpu().double().numpy())
            rows = torch.as_tensor(rows, dtype=torch.long, device=pred_logits.device)
            cols = torch.as_tensor(cols, dtype=torch.long, device=pred_logits.device)
            matches.append((pred_ids[rows], gt_ids[cols]))
            ### END SOLUTION
        return matches
