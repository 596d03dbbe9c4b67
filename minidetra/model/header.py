"""The initial pose header: P^(0) from a light single-shot detector (paper §3.2 "Pose initialization",
supplementary §A "Initial pose header").

    maps f4, f8, f16 (B, C, L/s, W/s)   the fused LiDAR maps of the encoder
      1) FPN: lateral 1x1 convs, top-down nearest upsampling and sums, 3x3 smoothing  -> (B, C_h, L/4, W/4)
      2) score tower (conv3x3 + BN + ReLU) x n + conv3x3                            -> heatmap logits (B, 1, h, w)
         box tower   (conv3x3 + BN + ReLU) x n + conv3x3                            -> box params (B, 6, h, w)
      3) decode every pixel into a rotated box (`minidetra.geometry.decode_box_params`)
      4) keep the `pre_nms_topk` best pixels, rotated NMS at IoU `nms_iou`, the top N by score  -> P^(0)_{t=0}

The header's goal is *recall*: the refinement blocks turn its boxes into precise detections. Its boxes are
inputs to the refinement, not outputs that learn through it: they are computed under `torch.no_grad()`, so no
gradient flows into P^(0) (the header learns from its own loss L_init only).

**Filling the N queries.** NMS may keep fewer than N boxes. The remaining queries take the best-scoring pre-NMS
boxes that NMS suppressed, in score order (`from_nms = False` marks them). They are near-duplicates of kept
boxes; Hungarian matching in L_det teaches the refinement to give such duplicates low confidence, and they are
a second chance for an object whose kept box is poor. Only when even the pre-NMS pool is smaller than N (a tiny
grid) are queries left empty: `valid = False`, zero boxes, and the refinement masks them out.

**Which end is the front** (`ModelConfig.direction_head`; not in the paper, on in tiny). A box and its
copy turned by pi are the same rectangle, so the IoU loss cannot tell them apart, and an L1 term on (sin theta,
cos theta) cannot turn a box that points backwards: turning it means passing through theta + pi/2, where the IoU
loss is worst (a tiny header trained without the branch pointed half of the cars faster than 5 m/s backwards).
With the branch, a second output per pixel, a direction vector d = (d_x, d_y), learns the heading on its own (an
L1 loss to (cos theta, sin theta), no IoU loss on it), and the header turns the box by pi wherever d points
against it:

    theta = atan2(sin, cos)            if d . (cos theta, sin theta) >= 0,
            atan2(sin, cos) + pi       otherwise (sin and cos change sign in `box_params`).

The boxes' own parameters then only need the right axis: L_init's box terms do not see the front
(`minidetra.losses.init_loss`). Everything that reads `box_params` gets the turned boxes. Trained on tiny
(results/direction_head/README.md) with the direction term at weight 1 it pointed 1 % of the moving cars backwards
instead of 38 %, but placed the boxes worse (AP@0.7 58 % against 75 %); at weight 0.2 (tiny's `init_direction`),
5 % and AP@0.7 77 % (both with half the training scenes quarter-turned: results/quarter_share_0.5/). The shipped
checkpoint has the branch at weight 0.2.

**Grid ablation** (`pose_init="grid"`, paper Table 4 V1): P^(0) is a regular g x g grid over the RoI with
g = floor(sqrt(N)) (paper: 20 x 20 = 400 = N), heading 0, a typical car size `GRID_BOX_SIZE`, confidence logit 0;
the N - g^2 queries left over are invalid.

Differences from the paper: the paper gives four layers per tower at C = 128; tiny uses `header_tower_layers`
= 2 at `header_channels` = 48. The paper does not say how many pixels enter NMS (we take `pre_nms_topk`), nor what
fills the queries NMS leaves over (see above), nor how a box's front is found (the direction branch above is
ours), nor how the box branch is initialised (its output bias starts at a 4.5 m x 2 m box heading along +x; the
score bias at a prior probability of 0.01, as RetinaNet does).
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from minidetra.config import ModelConfig
from minidetra.geometry import decode_box_params, pixel_centres, rotated_nms

GRID_BOX_SIZE = (4.5, 2.0)   # (length, width) in metres of the grid ablation's boxes and of the initial box bias
SCORE_PRIOR = 0.01           # initial heatmap probability (RetinaNet's prior for focal loss)


def _tower(channels: int, layers: int) -> nn.Sequential:
    """`layers` x (3x3 conv + BatchNorm + ReLU), keeping the width and the resolution."""
    mods: list[nn.Module] = []
    for _ in range(layers):
        mods += [nn.Conv2d(channels, channels, 3, padding=1, bias=False), nn.BatchNorm2d(channels),
                 nn.ReLU(inplace=True)]
    return nn.Sequential(*mods)


def decode_boxes(box_params: Tensor, roi_half: float) -> Tensor:
    """Per-pixel boxes from the header's box parameters.

    box_params: (B, 6, h, w) = (dx, dy, log l, log w, sin theta, cos theta) relative to each pixel's BEV centre
        (see `minidetra.geometry.encode_box_params`); roi_half: R, the grid covers [-R, R]^2 (metres).
    Returns (B, h, w, 5) boxes (x, y, l, w, theta) in the ego frame.
    """
    return decode_box_params(box_params, roi_half)


class InitialPoseHeader(nn.Module):
    """Small FPN + two conv towers: fused LiDAR maps -> score heatmap logits and per-pixel box parameters."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        c_in, c = cfg.lidar.channels, cfg.header_channels
        self.lateral = nn.ModuleList([nn.Conv2d(c_in, c, 1) for _ in range(3)])   # one per scale 4, 8, 16
        self.smooth = nn.Conv2d(c, c, 3, padding=1)
        self.score_tower = _tower(c, cfg.header_tower_layers)
        self.score_out = nn.Conv2d(c, 1, 3, padding=1)
        self.box_tower = _tower(c, cfg.header_tower_layers)
        self.box_out = nn.Conv2d(c, 6, 3, padding=1)
        # the direction branch (module docstring): d = (d_x, d_y) per pixel, read from the box tower
        self.direction_out = nn.Conv2d(c, 2, 3, padding=1) if cfg.direction_head else None
        nn.init.constant_(self.score_out.bias, -math.log((1.0 - SCORE_PRIOR) / SCORE_PRIOR))
        nn.init.normal_(self.box_out.weight, std=0.01)
        with torch.no_grad():   # (dx, dy, log l, log w, sin, cos) of a typical car heading along +x
            self.box_out.bias.copy_(torch.tensor([0.0, 0.0, math.log(GRID_BOX_SIZE[0]),
                                                  math.log(GRID_BOX_SIZE[1]), 0.0, 1.0]))
        if self.direction_out is not None:   # d starts along +x too, as the box bias does
            nn.init.normal_(self.direction_out.weight, std=0.01)
            with torch.no_grad():
                self.direction_out.bias.copy_(torch.tensor([1.0, 0.0]))

    def fpn(self, maps: list[Tensor]) -> Tensor:
        """maps [f4, f8, f16], each (B, C, L/s, W/s) -> fused (B, C_h, L/4, W/4)."""
        if len(maps) != 3:
            raise ValueError(f"the header expects 3 LiDAR maps (strides 4, 8, 16), got {len(maps)}")
        top = self.lateral[2](maps[2])                                              # (B, C_h, L/16, W/16)
        for level in (1, 0):                                                        # top-down: 16 -> 8 -> 4
            lateral = self.lateral[level](maps[level])                              # (B, C_h, L/s, W/s)
            top = lateral + F.interpolate(top, size=lateral.shape[-2:], mode="nearest")
        return self.smooth(top)                                                     # (B, C_h, L/4, W/4)

    def forward(self, maps: list[Tensor]) -> dict[str, Tensor]:
        """Returns {"heatmap": (B, 1, L/4, W/4) logits, "box_params": (B, 6, L/4, W/4)}, and with the direction
        branch also "direction": (B, 2, L/4, W/4), the vectors d that turned the boxes of "box_params"."""
        x = self.fpn(maps)                                                          # (B, C_h, h, w)
        heatmap = self.score_out(self.score_tower(x))                               # (B, 1, h, w)
        features = self.box_tower(x)                                                # (B, C_h, h, w)
        box_params = self.box_out(features)                                         # (B, 6, h, w)
        if self.direction_out is None:
            return {"heatmap": heatmap, "box_params": box_params}
        direction = self.direction_out(features)                                    # (B, 2, h, w)
        return {"heatmap": heatmap, "box_params": face_direction(box_params, direction), "direction": direction}


def face_direction(box_params: Tensor, direction: Tensor) -> Tensor:
    """Turn each pixel's box by pi where its direction vector points against it (module docstring).

    box_params (B, 6, h, w) = (dx, dy, log l, log w, sin, cos); direction (B, 2, h, w) = (d_x, d_y).
    Returns box_params with (sin, cos) negated where d_x cos + d_y sin < 0. The choice is not differentiated
    (a sign); the gradient reaches box_params through the product, and none reaches direction.
    """
    with torch.no_grad():
        along = direction[:, 0] * box_params[:, 5] + direction[:, 1] * box_params[:, 4]   # (B, h, w)
        sign = torch.where(along < 0, -1.0, 1.0).to(box_params.dtype)[:, None]          # (B, 1, h, w)
    return torch.cat([box_params[:, :4], box_params[:, 4:] * sign], dim=1)


@torch.no_grad()
def select_proposals(heatmap: Tensor, box_params: Tensor, roi_half: float, num_queries: int,
                     nms_iou: float, pre_nms_topk: int) -> dict[str, Tensor]:
    """Turn header outputs into N proposals per scene: top-k pixels, rotated NMS, top N, then filling.

    Args:
        heatmap: (B, 1, h, w) score logits; box_params: (B, 6, h, w).
        roi_half: R in metres (the heatmap covers [-R, R]^2); num_queries: N.
        nms_iou: a box is suppressed by a better kept box with IoU > nms_iou.
        pre_nms_topk: pixels per scene entering NMS (at least N are taken when the grid has that many).

    Returns (all detached from the graph):
        boxes (B, N, 5), logits (B, N) heatmap logits, scores (B, N) = sigmoid(logits), valid (B, N) bool,
        from_nms (B, N) bool: True for boxes kept by NMS, False for fillers (suppressed boxes) and empty queries;
        pixel (B, N) long: the flat pixel index (row * w + col) each proposal came from, -1 when empty.
    Proposals are sorted: NMS survivors by descending score, then fillers by descending score.
    """
    B, _, h, w = heatmap.shape
    boxes_all = decode_boxes(box_params, roi_half).reshape(B, h * w, 5)           # (B, h*w, 5)
    logits_all = heatmap.reshape(B, h * w)                                         # (B, h*w)
    k = min(h * w, max(pre_nms_topk, num_queries))
    top_logits, top_pix = logits_all.topk(k, dim=1)                                # (B, k) sorted, descending
    out_boxes = heatmap.new_zeros(B, num_queries, 5)
    out_logits = heatmap.new_zeros(B, num_queries)
    from_nms = torch.zeros(B, num_queries, dtype=torch.bool, device=heatmap.device)
    valid = torch.zeros_like(from_nms)
    pixel = torch.full((B, num_queries), -1, dtype=torch.long, device=heatmap.device)
    for b in range(B):   # NMS is a per-scene greedy pass
        cand = boxes_all[b, top_pix[b]]                                            # (k, 5)
        keep = rotated_nms(cand, top_logits[b], nms_iou)[:num_queries]             # (n_keep,) by score
        suppressed = torch.ones(k, dtype=torch.bool, device=heatmap.device)
        suppressed[keep] = False
        fill = suppressed.nonzero(as_tuple=True)[0][: num_queries - keep.numel()]  # by score (top_pix is sorted)
        order = torch.cat([keep, fill])                                            # (n,) n <= N
        n = order.numel()
        out_boxes[b, :n] = cand[order]
        out_logits[b, :n] = top_logits[b, order]
        pixel[b, :n] = top_pix[b, order]
        valid[b, :n] = True
        from_nms[b, : keep.numel()] = True
    return {"boxes": out_boxes, "logits": out_logits, "scores": torch.sigmoid(out_logits) * valid,
            "valid": valid, "from_nms": from_nms, "pixel": pixel}


def grid_proposals(batch_size: int, num_queries: int, roi_half: float,
                   device: torch.device | str | None = None) -> dict[str, Tensor]:
    """The grid ablation's P^(0): a g x g grid of boxes over [-R, R]^2, g = floor(sqrt(N)).

    Box (r, c) sits at the centre of grid cell (r, c) (`pixel_centres`): x = -R + (c + 0.5) 2R / g,
    y = -R + (r + 0.5) 2R / g, heading 0, size `GRID_BOX_SIZE`. Returns the same keys as `select_proposals`;
    queries g^2 .. N-1 are invalid.
    """
    g = math.isqrt(num_queries)
    centres = pixel_centres(g, g, roi_half, device=device)                         # (g, g, 2), rows along y
    grid = torch.zeros(num_queries, 5, device=device)
    grid[: g * g, :2] = centres.reshape(g * g, 2)
    grid[: g * g, 2], grid[: g * g, 3] = GRID_BOX_SIZE
    valid = torch.zeros(num_queries, dtype=torch.bool, device=device)
    valid[: g * g] = True
    logits = torch.zeros(batch_size, num_queries, device=device)
    return {"boxes": grid.expand(batch_size, -1, -1).clone(), "logits": logits,
            "scores": torch.sigmoid(logits) * valid, "valid": valid.expand(batch_size, -1).clone(),
            "from_nms": torch.zeros(batch_size, num_queries, dtype=torch.bool, device=device),
            "pixel": torch.full((batch_size, num_queries), -1, dtype=torch.long, device=device)}
