"""DeTra, assembled: encoders, initial pose header, query volume and B refinement blocks (paper §3, Fig. 2).

    batch (docs/design.md "Data": points, points_valid, lane_graph, ...)
      1) LiDAR encoder   points -> LiDAR tokens {"maps": [f4, f8, f16], "centroids"}      [minidetra.lidar]
      2) map encoder     lane graph -> map tokens {"tokens", "pose", "valid"}             [minidetra.map]
      3) header          f4, f8, f16 -> heatmap + box params -> NMS -> top N = P^(0)_{t=0} [header.py]
      4) P^(0)           the t = 0 pose copied to every mode and future step (static objects)
         Q^(0)           mode parameters + time parameters, expanded over the N objects    [queries.py]
      5) for i = 1..B:   Q^(i), P^(i), D^(i) = Block_i(Q^(i-1), P^(i-1), D^(i-1), LiDAR, map) [refinement.py]
      -> {"header", "proposals", "blocks" (B + 1 entries: i = 0 ... B), "query_valid"}

The poses P^(0) carry no gradient (the header's boxes are selected under no_grad), and each block detaches the
poses it receives (paper §3.3), so the refinement learns through the queries and the header through L_init.

Ablation switches of `ModelConfig` (paper Table 4, supplementary tables), all handled here or in the blocks:
`refine=False` feeds P^(0) (and D^(0)) to every block instead of the previous block's poses -- the queries
still flow from block to block; `pose_init="grid"` starts from a regular grid (`header.grid_proposals`);
`lidar_attention` / `map_attention` in {"deformable"/"knn", "global", "none"}; `attention_order` (leaving
T, F or O out drops that self-attention); `num_blocks`; `query_modes` / `query_time` = 1.

Differences from the paper: with `pose_init="grid"` the header is still built and trained by L_init (it costs
little), so the losses and the block-0 row of the metrics stay defined; the grid boxes' confidence logit is 0.
With `map_attention="none"` the map encoder is not built at all (nothing would read its tokens).
"""
from __future__ import annotations

from typing import Any

import torch
from torch import nn

from minidetra.config import ModelConfig
from minidetra.lidar import LidarEncoder
from minidetra.map import MapEncoder
from minidetra.model.header import InitialPoseHeader, grid_proposals, select_proposals
from minidetra.model.pose_update import boxes_to_det
from minidetra.model.queries import QueryVolume, initial_pose_volume
from minidetra.model.refinement import RefinementBlock

class DeTra(nn.Module):
    """The whole model; `forward(batch) -> dict` as in docs/design.md "Model".

    Output dict (B scenes, N queries, F modes, Tf future steps, h x w = L/4 x W/4 header grid):
        "header": {"heatmap": (B, 1, h, w) logits, "box_params": (B, 6, h, w)} -- with gradients, for L_init.
        "proposals": {"boxes" (B, N, 5), "scores" (B, N), "logits" (B, N), "valid" (B, N), "from_nms" (B, N),
                      "pixel" (B, N)} -- P^(0) at t = 0 (see `header.select_proposals`), no gradients.
        "blocks": B + 1 dicts {"boxes" (B, N, 5), "logits" (B, N), "traj" (B, N, F, Tf, 3),
                  "scale" (B, N, F, Tf, 2) or None for entry 0, "mode_logits" (B, N, F)}; entry 0 holds the
                  initial poses (static futures, uniform modes), entry i the output of block i.
        "query_valid": (B, N) bool, False for queries that do not exist.
    Boxes (x, y, l, w, theta) and poses (x, y, theta) are in the ego frame at t = 0 (metres, radians).
    """

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        if cfg.num_blocks < 1:
            raise ValueError(f"num_blocks must be >= 1, got {cfg.num_blocks}")
        self.cfg = cfg
        self.lidar_encoder = LidarEncoder(cfg.lidar)
        self.map_encoder = MapEncoder(cfg.map) if cfg.map_attention != "none" else None
        self.header = InitialPoseHeader(cfg)
        self.query_volume = QueryVolume(cfg)
        self.blocks = nn.ModuleList([RefinementBlock(cfg) for _ in range(cfg.num_blocks)])

    def initial_poses(self, header: dict[str, torch.Tensor], batch_size: int) -> dict[str, torch.Tensor]:
        """P^(0) at t = 0: the header's NMS proposals, or the grid of the `pose_init="grid"` ablation."""
        cfg = self.cfg
        if cfg.pose_init == "grid":
            return grid_proposals(batch_size, cfg.num_queries, cfg.lidar.roi_half, header["heatmap"].device)
        return select_proposals(header["heatmap"], header["box_params"], cfg.lidar.roi_half, cfg.num_queries,
                                cfg.nms_iou, cfg.pre_nms_topk)

    def forward(self, batch: dict[str, Any]) -> dict[str, Any]:
        cfg = self.cfg
        points, points_valid = batch["points"], batch["points_valid"]
        if points.dim() != 3 or points.shape[-1] != 4 or points_valid.shape != points.shape[:2]:
            raise ValueError(f"DeTra: points must be (B, P, 4) with points_valid (B, P), got "
                             f"{tuple(points.shape)} and {tuple(points_valid.shape)}")
        B = points.shape[0]
        # 1) LiDAR tokens and 2) map tokens
        lidar = self.lidar_encoder(points, points_valid)                          # maps [(B, C, L/s, W/s)]
        map_tokens = None
        if self.map_encoder is not None:
            if "lane_graph" not in batch:
                raise ValueError("DeTra: the batch has no 'lane_graph'; load scenes with "
                                 "minidetra.map.lane_graph.LaneGraphTransform before collate_scenes")
            map_tokens = self.map_encoder(batch["lane_graph"])                    # tokens (B, M, d_map)
        # 3) the header and the initial poses (no gradients into P^(0))
        header = self.header(lidar["maps"])                                       # (B, 1, h, w), (B, 6, h, w)
        proposals = self.initial_poses(header, B)                                 # boxes (B, N, 5)
        query_valid = proposals["valid"]                                          # (B, N)
        # 4) P^(0), D^(0), Q^(0)
        poses0 = initial_pose_volume(proposals["boxes"], cfg.num_modes, cfg.T)    # (B, N, F, T, 3)
        det0 = boxes_to_det(proposals["boxes"], proposals["logits"])              # (B, N, 6)
        blocks = [{"boxes": proposals["boxes"], "logits": proposals["logits"], "traj": poses0[:, :, :, 1:],
                   "scale": None,
                   "mode_logits": poses0.new_zeros(B, cfg.num_queries, cfg.num_modes)}]   # uniform modes
        Q = self.query_volume(B, cfg.num_queries)                                 # (B, N, F_q, T_q, d)
        # 5) the refinement blocks
        poses, det = poses0, det0
        for block in self.blocks:
            Q, poses_next, det_next, outputs = block(Q, poses, det, query_valid, lidar, map_tokens)
            blocks.append(outputs)
            if cfg.refine:                                                        # refine=False: always P^(0)
                poses, det = poses_next, det_next
        return {"header": header, "proposals": proposals, "blocks": blocks, "query_valid": query_valid}


def count_parameters(model: nn.Module) -> dict[str, int]:
    """Trainable parameters per top-level part of the model (and "total")."""
    counts = {name: sum(p.numel() for p in child.parameters() if p.requires_grad)
              for name, child in model.named_children()}
    counts["total"] = sum(counts.values())
    return counts
