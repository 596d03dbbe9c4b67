"""The LiDAR encoder: points -> multi-scale BEV LiDAR tokens with centroids (paper §3.1, supplementary §A.1).

    points (B, P, 4), points_valid (B, P)
      1) voxelize + PointNet, sum per cell            -> BEV grid (B, C, L, W)            [voxelize.py]
      2) 2D ResNet with dynamic conv and SE           -> f4, f8, f16 at L/4, L/8, L/16     [backbone.py]
      3) multi-scale deformable attention fusion      -> three maps of the same shapes     [deformable.py]
      -> {"maps": [f4, f8, f16], "centroids": [c4, c8, c16]}

Every cell of every map is a LiDAR token; its centroid is the BEV centre of the cell in metres in the ego frame
(docs/design.md): cell (i, j) of the map at stride s has x = -R + (j + 0.5) v s, y = -R + (i + 0.5) v s, and
centroid row i * W_s + j (row-major, rows = y).

The fusion (step 3) is one Deformable-DETR encoder layer over the tokens of all three scales: every token is a
query, its reference point is its own centroid, it samples `deform_points` points per head in *each* of the
three maps, so information flows between scales (coarse context into fine maps and fine detail into coarse ones):

    q = x + pos(c) + level_l,   x <- LN(x + Dropout(MSDeformAttn(q, c / R, x))),   x <- LN(x + FFN(x))

Differences from the paper (it only says the three maps are "fused with multiscale deformable attention"):
one fusion layer; the position embedding is a small MLP of the normalised centroid (c / R) rather than
Deformable DETR's fixed sines; a learned embedding per level; an FFN of width `fusion_ffn_mult * C`.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from minidetra.config import LidarEncoderConfig
from minidetra.geometry import pixel_centres
from minidetra.lidar.backbone import LidarBackbone
from minidetra.lidar.deformable import MSDeformAttn, flatten_levels
from minidetra.lidar.voxelize import PointNetVoxelizer

STRIDES = (4, 8, 16)    # strides of the three output maps w.r.t. the voxel grid


def bev_centroids(roi_half: float, size: int) -> torch.Tensor:
    """The LiDAR tokens' centroids of a (size x size) BEV map over [-R, R]^2: the cell centres of
    `minidetra.geometry.pixel_centres`, computed in float64 and rounded once to float32, flattened row-major
    -> (size * size, 2). Row i runs along y, column j along x: centroid[i * size + j] = (-R + (j + 0.5) s,
    -R + (i + 0.5) s) with cell size s = 2 R / size.
    """
    centres = pixel_centres(size, size, roi_half, dtype=torch.float64).float()                # (size, size, 2)
    return centres.reshape(size * size, 2)                                                # (size*size, 2)


class MultiScaleFusion(nn.Module):
    """One deformable-attention encoder layer over the tokens of all levels; maps in, maps of the same shapes out."""

    def __init__(self, channels: int, heads: int, points: int, levels: int, ffn_mult: int, dropout: float) -> None:
        super().__init__()
        self.attn = MSDeformAttn(channels, heads, levels, points)
        self.level_embed = nn.Parameter(torch.randn(levels, channels) * 0.02)
        self.pos_embed = nn.Sequential(nn.Linear(2, channels), nn.ReLU(inplace=True), nn.Linear(channels, channels))
        self.norm1 = nn.LayerNorm(channels)
        self.ffn = nn.Sequential(nn.Linear(channels, ffn_mult * channels), nn.ReLU(inplace=True),
                                 nn.Linear(ffn_mult * channels, channels))
        self.norm2 = nn.LayerNorm(channels)
        self.dropout = nn.Dropout(dropout)

    def queries(self, tokens: torch.Tensor, ref: torch.Tensor, level_of_token: torch.Tensor) -> torch.Tensor:
        """q = x + pos(c / R) + level embedding: (B, S, C), (S, 2), (S,) -> (B, S, C).

        The level embedding is read as one_hot(level) @ level_embed rather than level_embed[level]: the same
        values, but the gradient is then a matrix product instead of a multi-threaded indexed add, whose float
        sums come out in a different order from run to run (training would not repeat at 2 threads).
        """
        one_hot = F.one_hot(level_of_token, self.level_embed.shape[0]).to(tokens.dtype)         # (S, levels)
        return tokens + (self.pos_embed(ref) + one_hot @ self.level_embed)[None]

    def forward(self, maps: list[torch.Tensor], ref: torch.Tensor) -> list[torch.Tensor]:
        """maps: [(B, C, H_l, W_l)]; ref: (S, 2) all centroids / R, in [-1, 1] grid coordinates."""
        tokens, shapes = flatten_levels(maps)                                              # (B, S, C)
        B = tokens.shape[0]
        level_of_token = torch.cat([torch.full((h * w,), l, dtype=torch.long, device=ref.device)
                                    for l, (h, w) in enumerate(shapes)])                   # (S,)
        q = self.queries(tokens, ref, level_of_token)                                      # (B, S, C)
        x = self.norm1(tokens + self.dropout(self.attn(q, ref.expand(B, -1, -1), tokens, shapes)))  # (B, S, C)
        x = self.norm2(x + self.dropout(self.ffn(x)))                                      # (B, S, C)
        out, start = [], 0
        for h, w in shapes:
            out.append(x[:, start:start + h * w].transpose(1, 2).reshape(B, -1, h, w))     # (B, C, H_l, W_l)
            start += h * w
        return out


class LidarEncoder(nn.Module):
    """LiDAR points -> multi-scale BEV feature maps (LiDAR tokens) and their centroids.

    forward(points (B, P, 4) float (x, y, z, t) in metres / seconds, ego frame of the last sweep;
            points_valid (B, P) bool, True = real point)
    -> {"maps": [f4 (B, C, L/4, W/4), f8 (B, C, L/8, W/8), f16 (B, C, L/16, W/16)],
        "centroids": [c4 (L/4 * W/4, 2), c8, c16]}  centroids (x, y) in metres, row-major (rows = y).
    Points outside the RoI [-R, R)^2 or padded are ignored.
    """

    def __init__(self, cfg: LidarEncoderConfig) -> None:
        super().__init__()
        if cfg.grid_size % 16:
            raise ValueError(f"LidarEncoder: grid size {cfg.grid_size} (2 roi_half / voxel_size) must be divisible "
                             f"by 16")
        self.cfg = cfg
        self.voxelizer = PointNetVoxelizer(cfg)
        self.backbone = LidarBackbone(cfg.channels, cfg.num_res_layers, cfg.dynamic_kernels, cfg.dynamic_reduction,
                                      cfg.se_reduction, cfg.dynamic_temperature, cfg.dropout)
        self.fusion = MultiScaleFusion(cfg.channels, cfg.deform_heads, cfg.deform_points, len(STRIDES),
                                       cfg.fusion_ffn_mult, cfg.dropout)
        for s in STRIDES:
            cents = bev_centroids(cfg.roi_half, cfg.grid_size // s)
            self.register_buffer(f"centroids_{s}", cents, persistent=False)               # (L/s * W/s, 2)

    @property
    def centroids(self) -> list[torch.Tensor]:
        """[c4, c8, c16]: (L/s * W/s, 2) cell centres (x, y) in metres."""
        return [getattr(self, f"centroids_{s}") for s in STRIDES]

    def forward(self, points: torch.Tensor, points_valid: torch.Tensor) -> dict[str, list[torch.Tensor]]:
        bev = self.voxelizer(points, points_valid)                     # (B, C, L, W)
        maps = self.backbone(bev)                                      # [(B, C, L/s, W/s)] s = 4, 8, 16
        ref = torch.cat(self.centroids, dim=0) / self.cfg.roi_half     # (S, 2) grid coordinates in [-1, 1]
        maps = self.fusion(maps, ref)                                  # same shapes
        return {"maps": maps, "centroids": self.centroids}
