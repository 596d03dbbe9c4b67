"""Initial pose loss L_init (paper §3.3 "Initial pose loss", supplementary §A "Initial pose header").

The header predicts, on a BEV grid of h x w pixels, a score heatmap and 6 box parameters per pixel
(dx, dy, log l, log w, sin theta, cos theta; see `minidetra.geometry.encode_box_params`).

* Heatmap: binary focal loss against a target that is 1 at every pixel holding a ground-truth box centre and
  0 elsewhere, summed over pixels and divided by the number of positive pixels (at least 1).
* Boxes: IoU loss 1 - IoU(decoded box, ground-truth box) at each object's centre pixel, averaged over objects.

* Box parameters (only where `LossConfig.init_l1` > 0): the L1 distance between the decoded and the
  ground-truth box in the representation of L_det (x, y, l, w, sin theta, cos theta; `box_l1_params`), summed
  over the 6 numbers and averaged over objects.

* Direction (only with the header's direction branch, `ModelConfig.direction_head`): the L1 distance between the
  branch's vector d at the centre pixel and the heading (cos theta, sin theta), summed over the 2 numbers and
  averaged over objects. The branch alone decides which end of a box is the front (`minidetra.model.header`), so
  the L1 term above then compares theta with whichever of theta_gt and theta_gt + pi is nearer: the box's own
  parameters are asked for the right axis and size, never to turn round.

L_init = focal + IoU loss + init_l1 * L1 + init_direction * direction. Objects whose centre falls outside the grid
are ignored.

Why the L1 term (not in the paper, whose L_init is focal + IoU: `paper` has init_l1 = 0). The IoU loss only sees
the rectangle, and one rectangle has four parametrisations: (l, w, theta), (l, w, theta + pi), and
(w, l, theta +- pi/2). Trained on rotated scenes with the IoU loss alone, the first tiny checkpoint's header
settled on one of them per direction: right for cars along the ego's x axis, (w, l, theta - pi/2) for cars along
y (median heading error 80 degrees, length and width swapped; measured by rotating the evaluation split by 90
degrees). Every block anchors its waypoints and pose encodings on that heading, and the blocks' own L1 term
(weight beta = 0.01) never turned it. The L1 term is zero only for the parametrisation whose theta is the heading of
the car (front included) and whose l is its length. (Which end is the front it cannot teach: the direction
term below does, checkpoints/tiny/README.md, "Front and back".)

Why the direction term. No term on (sin theta, cos theta) can turn a box that points backwards: the IoU loss is
the same for theta and theta + pi and worst in between, at theta + pi/2, so gradient descent from the wrong end
stays there (`tests/test_losses.py` shows it on one pixel). A tiny header trained with the L1 term alone pointed
half of the cars that move faster than 5 m/s backwards, although its 5 sweeps show where they go. The direction
vector d is not seen by the IoU loss, so it has no such barrier.

Differences from the paper: the L1 and direction terms above (tiny: init_l1 > 0 and the direction branch with
init_direction > 0); when two objects share a pixel, each still supervises that pixel's box with its own box (the
paper does not say).
"""
from __future__ import annotations

import math

import torch
from torch import Tensor

from minidetra.config import Config
from minidetra.geometry import decode_box_vector, pixel_centres, points_to_pixels, rotated_iou
from minidetra.losses.focal import sigmoid_focal_loss
from minidetra.losses.matcher import box_l1_params


def heatmap_targets(gt_boxes: Tensor, gt_valid: Tensor, h: int, w: int,
                    roi_half: float) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Pixels of ground-truth centres on an (h, w) grid over [-roi_half, roi_half]^2.

    gt_boxes (B, M, 5), gt_valid (B, M). Returns target (B, 1, h, w) float (1 at centre pixels), and per
    object row (B, M), col (B, M) (long) and used (B, M) bool = valid and inside the grid.
    """
    B = gt_boxes.shape[0]
    row, col, inside = points_to_pixels(gt_boxes[..., :2], h, w, roi_half)   # (B, M) each
    used = gt_valid & inside
    target = gt_boxes.new_zeros(B, 1, h, w)
    batch_idx = torch.arange(B, device=gt_boxes.device)[:, None].expand_as(row)
    target[batch_idx[used], 0, row[used], col[used]] = 1.0
    return target, row, col, used


def init_loss(header_outputs: dict[str, Tensor], batch: dict, cfg: Config) -> dict[str, Tensor]:
    """L_init of the initial pose header.

    header_outputs: {"heatmap": (B, 1, h, w) logits, "box_params": (B, 6, h, w)}, and "direction" (B, 2, h, w)
    when the header has the direction branch; the grid covers [-R, R]^2 with R = cfg.model.lidar.roi_half, rows
    along y, columns along x (docs/design.md).
    batch: "boxes" (B, M, 5), "boxes_valid" (B, M).
    Returns {"cls": focal term, "iou": IoU term, "l1": L1 term (unweighted), "dir": direction term (unweighted; 0
    without the branch), "loss": cls + iou + init_l1 * l1 + init_direction * dir, "num_pos": positive pixels}, all
    scalars.
    """
    heatmap, params = header_outputs["heatmap"], header_outputs["box_params"]
    if heatmap.ndim != 4 or heatmap.shape[1] != 1:
        raise ValueError(f"heatmap must be (B, 1, h, w), got {tuple(heatmap.shape)}")
    B, _, h, w = heatmap.shape
    if params.shape != (B, 6, h, w):
        raise ValueError(f"box_params must be (B, 6, h, w) = {(B, 6, h, w)}, got {tuple(params.shape)}")
    direction = header_outputs.get("direction")
    if direction is not None and direction.shape != (B, 2, h, w):
        raise ValueError(f"direction must be (B, 2, h, w) = {(B, 2, h, w)}, got {tuple(direction.shape)}")
    roi_half = cfg.model.lidar.roi_half
    gt_boxes, gt_valid = batch["boxes"].to(heatmap.dtype), batch["boxes_valid"]
    # 1) heatmap: focal loss against the centre-pixel target, normalised by the number of positives
    target, row, col, used = heatmap_targets(gt_boxes, gt_valid, h, w, roi_half)   # (B, 1, h, w), (B, M) x 3
    num_pos = target.sum()
    cls = sigmoid_focal_loss(heatmap, target, cfg.loss.focal_alpha, cfg.loss.focal_gamma,
                             reduction="sum") / num_pos.clamp_min(1.0)
    # 2) boxes: decode the parameters at each object's centre pixel and compare with its box
    b_idx, m_idx = used.nonzero(as_tuple=True)                              # (K,) each
    if len(b_idx) == 0:
        iou_loss = l1 = 0.0 * params.sum()
        dir_loss = 0.0 * direction.sum() if direction is not None else torch.zeros((), device=params.device)
    else:
        r, c = row[b_idx, m_idx], col[b_idx, m_idx]                         # (K,) each
        pixel_params = params[b_idx, :, r, c]                               # (K, 6)
        centres = pixel_centres(h, w, roi_half, device=params.device, dtype=params.dtype)[r, c]   # (K, 2)
        pred, gt = decode_box_vector(pixel_params, centres), gt_boxes[b_idx, m_idx]   # (K, 5) each
        iou_loss = (1.0 - rotated_iou(pred, gt)).mean()
        # 3) which of the rectangle's parametrisations: L1 in L_det's box representation (module docstring)
        #    (with the direction branch, not which end: the nearer of theta_gt and theta_gt + pi)
        if direction is not None:
            gt = nearer_end(gt, pred[:, 4].detach())
        l1 = (box_l1_params(pred) - box_l1_params(gt)).abs().sum(-1).mean()
        # 4) the front: the direction vector against the heading (cos theta, sin theta) of the ground truth
        if direction is None:
            dir_loss = torch.zeros((), device=params.device)
        else:
            heading = gt_boxes[b_idx, m_idx, 4]
            unit = torch.stack([torch.cos(heading), torch.sin(heading)], dim=-1)    # (K, 2)
            dir_loss = (direction[b_idx, :, r, c] - unit).abs().sum(-1).mean()
    loss = cls + iou_loss + cfg.loss.init_l1 * l1 + cfg.loss.init_direction * dir_loss
    return {"cls": cls, "iou": iou_loss, "l1": l1, "dir": dir_loss, "loss": loss, "num_pos": num_pos.detach()}


def nearer_end(gt: Tensor, theta: Tensor) -> Tensor:
    """gt (K, 5) with each heading turned by pi where that brings it nearer to theta (K,): cos(theta - theta_gt) < 0."""
    back = torch.cos(theta - gt[:, 4]) < 0
    return torch.cat([gt[:, :4], torch.where(back, gt[:, 4] + math.pi, gt[:, 4])[:, None]], dim=-1)
