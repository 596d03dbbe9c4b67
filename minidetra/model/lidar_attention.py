"""LiDAR cross-attention of the refinement transformer (paper §3.2, "LiDAR cross-attention").

There are tens of thousands of LiDAR tokens (every cell of three BEV maps), so attending to all of them from
every query is unaffordable. DeTra follows Deformable DETR: from each query it predicts l sampling offsets
o (in the supplementary: l "deformable heads") around the query's pose, giving reference points r = P + o,
reads the value maps there by bilinear interpolation (4 cells per point) and sums them with predicted weights.
Only the t = 0 queries attend, because the present pose is where the LiDAR evidence of an object lies; the
other time steps pass through this layer unchanged (their FFN is not applied either).

Per t = 0 query, for every attention head h, level lv and point p:

    loc_hlp = xy_0 + R(theta_0) o_hlp(q)          (offsets predicted in metres, in the object's frame)
    A_h..   = softmax over (lv, p) of a linear map of q
    out     = W_o concat_h sum_lv sum_p A_hlp * bilinear(W_v x_lv, loc_hlp)

so a query reads heads * levels * l * 4 LiDAR tokens instead of all of them. The bilinear sampling is
`minidetra.lidar.deformable.ms_deform_sample` (grid_sample coordinates (x / R, y / R)).

Variants (`cfg.lidar_attention`): "deformable" (the paper's), "global" (ordinary attention of the t = 0 queries
to every token of the coarsest map, L/16, with the token centroid's position relative to the query pose as
positional encoding; `RelativeCrossAttention`) and "none" (the block leaves the layer out).

Differences from the paper: offsets are in metres in the object's frame (rotated into the ego frame by the
heading), so that what a query learns -- e.g. "look at my front bumper" -- does not depend on where the object
points; Deformable DETR predicts them in cells of each level in the image frame. We use l points per head and
level (the paper's l = 4). At initialisation head h looks along direction 2 pi h / heads, point p at
(p + 1) * 0.5 m, with uniform weights.
"""
from __future__ import annotations

import math

import torch
from torch import nn

from minidetra.config import ModelConfig
from minidetra.geometry import rotate
from minidetra.lidar.deformable import ms_deform_sample
from minidetra.model.attention import AttentionResidual
from minidetra.model.map_attention import RelativeCrossAttention

LEVELS = 3            # the LiDAR encoder's maps at L/4, L/8, L/16
OFFSET_INIT = 0.5     # metres between the initial sampling points of a head


def _check_lidar(lidar: dict, batch: int) -> None:
    maps = lidar.get("maps") if isinstance(lidar, dict) else None
    if not isinstance(maps, (list, tuple)) or len(maps) != LEVELS or any(m.dim() != 4 for m in maps):
        raise ValueError(f"LiDAR tokens must be a dict with 'maps': a list of {LEVELS} (B, C, H, W) tensors")
    if any(m.shape[0] != batch for m in maps):
        raise ValueError(f"LiDAR maps have batch sizes {[m.shape[0] for m in maps]}, queries have {batch}")


class LidarDeformableAttention(nn.Module):
    """Eq. (1)-(2) around deformable attention of the t = 0 queries to the three LiDAR maps.

    forward(Q (B, N, F, T, d), poses (B, N, F, T, 3), lidar {"maps": [(B, C, L/4, W/4), (B, C, L/8, W/8),
    (B, C, L/16, W/16)], ...}) -> (B, N, F, T, d), with only Q[:, :, :, 0] changed.
    """

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.d, self.heads, self.points = cfg.d, cfg.heads, cfg.lidar_offsets
        self.roi_half = cfg.lidar.roi_half
        if cfg.d % cfg.heads:
            raise ValueError(f"LidarDeformableAttention: d={cfg.d} must be divisible by heads={cfg.heads}")
        self.value_proj = nn.Linear(cfg.lidar.channels, cfg.d)                      # C -> d, shared by levels
        self.sampling_offsets = nn.Linear(cfg.d, cfg.heads * LEVELS * cfg.lidar_offsets * 2)
        self.attention_weights = nn.Linear(cfg.d, cfg.heads * LEVELS * cfg.lidar_offsets)
        self.output_proj = nn.Linear(cfg.d, cfg.d)
        self.residual = AttentionResidual(cfg.d, cfg.ffn_mult, cfg.dropout)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        nn.init.zeros_(self.sampling_offsets.weight)
        angles = torch.arange(self.heads, dtype=torch.float32) * (2 * math.pi / self.heads)
        ring = torch.stack([angles.cos(), angles.sin()], dim=-1)                    # (heads, 2)
        radius = OFFSET_INIT * torch.arange(1, self.points + 1, dtype=torch.float32)
        bias = ring[:, None, None, :] * radius[None, None, :, None]                 # (heads, 1, points, 2)
        with torch.no_grad():
            self.sampling_offsets.bias.copy_(bias.expand(-1, LEVELS, -1, -1).reshape(-1))
        nn.init.zeros_(self.attention_weights.weight)
        nn.init.zeros_(self.attention_weights.bias)

    def sampling(self, q: torch.Tensor, frame: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Where each t = 0 query looks and how strongly.

        Args:
            q: (B, Q, d) queries; frame: (B, Q, 3) their t = 0 poses (ego frame, metres / radians).
        Returns:
            xy (B, Q, heads, levels, points, 2) sampling points in the ego frame (metres) and weights
            (B, Q, heads, levels, points) summing to 1 over (levels, points) per head.
        """
        B, Qn, _ = q.shape
        offsets = self.sampling_offsets(q).view(B, Qn, self.heads, LEVELS, self.points, 2)  # object frame, m
        theta = frame[:, :, 2][:, :, None, None, None]                              # (B, Q, 1, 1, 1)
        xy = frame[:, :, None, None, None, :2] + rotate(offsets, theta)             # (B, Q, h, lv, p, 2)
        logits = self.attention_weights(q).view(B, Qn, self.heads, LEVELS * self.points)
        weights = logits.softmax(-1).view(B, Qn, self.heads, LEVELS, self.points)   # (B, Q, h, lv, p)
        return xy, weights

    def forward(self, Q: torch.Tensor, poses: torch.Tensor, lidar: dict) -> torch.Tensor:
        B, N, F_, T, d = Q.shape
        _check_lidar(lidar, B)
        maps = lidar["maps"]
        shapes = [tuple(m.shape[-2:]) for m in maps]
        # 1) values: every cell of every level, projected to d and split into heads
        flat = torch.cat([m.flatten(2).transpose(1, 2) for m in maps], dim=1)        # (B, S, C)
        values = self.value_proj(flat).view(B, -1, self.heads, d // self.heads)     # (B, S, h, dh)
        # 2) sampling points around the t = 0 pose and their weights
        q0 = Q[:, :, :, 0].reshape(B, N * F_, d)                                    # (B, N*F, d)
        frame = poses[:, :, :, 0].reshape(B, N * F_, 3)                             # (B, N*F, 3)
        xy, weights = self.sampling(q0, frame)
        # 3) bilinear reads; grid_sample coordinates are (x / R, y / R) (docs/design.md)
        sampled = ms_deform_sample(values, shapes, xy / self.roi_half, weights)     # (B, N*F, d)
        update = self.output_proj(sampled).view(B, N, F_, d)                        # (B, N, F, d)
        new = self.residual(Q[:, :, :, 0], update)                                  # (B, N, F, d)
        return torch.cat([new[:, :, :, None], Q[:, :, :, 1:]], dim=3)               # (B, N, F, T, d)


class LidarGlobalAttention(nn.Module):
    """The "global" ablation: t = 0 queries attend to *every* token of the coarsest LiDAR map (L/16), with
    the token centroid relative to the query's t = 0 pose as positional encoding.

    forward(Q (B, N, F, T, d), poses (B, N, F, T, 3), lidar {"maps": [...], "centroids": [..., (M, 2)]})
    -> (B, N, F, T, d), with only Q[:, :, :, 0] changed. Memory grows as N * M * d.
    """

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cross = RelativeCrossAttention(cfg.d, cfg.lidar.channels, cfg.heads, cfg.dropout)
        self.residual = AttentionResidual(cfg.d, cfg.ffn_mult, cfg.dropout)

    def forward(self, Q: torch.Tensor, poses: torch.Tensor, lidar: dict) -> torch.Tensor:
        B, N, F_, T, d = Q.shape
        _check_lidar(lidar, B)
        coarse = lidar["maps"][-1]                                                  # (B, C, L/16, W/16)
        tokens = coarse.flatten(2).transpose(1, 2)                                  # (B, M, C)
        centroids = lidar["centroids"][-1].to(tokens.dtype)                         # (M, 2)
        if centroids.shape != (tokens.shape[1], 2):
            raise ValueError(f"LidarGlobalAttention: centroids {tuple(centroids.shape)} do not match "
                             f"{tokens.shape[1]} tokens of the coarsest map")
        token_xy = centroids[None].expand(B, -1, -1)                                # (B, M, 2)
        valid = torch.ones(tokens.shape[:2], dtype=torch.bool, device=tokens.device)  # (B, M)
        frame = poses[:, :, 0, 0]                                                   # (B, N, 3) shared by modes
        update = self.cross(Q[:, :, :, 0], frame, tokens, token_xy, valid)          # (B, N, F, d)
        new = self.residual(Q[:, :, :, 0], update)                                  # (B, N, F, d)
        return torch.cat([new[:, :, :, None], Q[:, :, :, 1:]], dim=3)               # (B, N, F, T, d)
