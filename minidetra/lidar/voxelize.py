"""Voxelization + PointNet: LiDAR points -> a BEV feature grid (paper §3.1, supplementary §A.1 "Voxelization").

The H = 5 sweeps arrive as one set of points (x, y, z, t) in the ego frame of the last sweep. Each point falls
in the BEV cell below it,

    col j = floor((x + R) / v),   row i = floor((y + R) / v),   0 <= i < L, 0 <= j < W,

(R = RoI half-size, v = voxel size; rows run along y, columns along x, see docs/design.md). A small MLP (a
PointNet shared over points) turns every point into a C-vector, and each cell's feature is the **sum** of the
vectors of its points; empty cells are zero. The result is a (B, C, L, W) image the 2D backbone can read.

A point is dropped, never clamped or wrapped into an edge cell, when it is padding (`points_valid` False) or
its cell index lies outside [0, L) x [0, W). Testing the *integer index* rather than the coordinate makes
"inside" and "has a cell" the same statement, also at the float-rounding edge x = R - epsilon.

Differences from the paper
* Per-point input features: the paper uses (x, y, z, t). We feed them scaled to O(1) --- (x / R, y / R,
  z / 2 m, t / 0.5 s) --- and, when `LidarEncoderConfig.point_offsets` is True, append the offset of the point
  from its cell centre in cell units, ((x - x_c) / v, (y - y_c) / v), as VoxelNet does: it tells the network
  where inside a (tiny preset: 0.4 m) cell the point lies.
* The PointNet is Linear -> ReLU -> Linear (no normalisation; the backbone's first conv is followed by BN).
"""
from __future__ import annotations

import torch
from torch import nn

from minidetra.config import LidarEncoderConfig

HEIGHT_SCALE = 2.0     # m; z is divided by this
TIME_SCALE = 0.5       # s; t is divided by this (the 0.5 s LiDAR history, paper §3.1)


def bev_cell_index(xy: torch.Tensor, roi_half: float, voxel_size: float) -> tuple[torch.Tensor, torch.Tensor,
                                                                                   torch.Tensor]:
    """BEV cell of each point.

    Args:
        xy: (..., 2) point positions (x, y) in metres, ego frame.
    Returns:
        row (...,) long (along y), col (...,) long (along x), inside (...,) bool: True when 0 <= row, col < L.
        Outside points get row/col values that must not be used.
    """
    size = int(round(2 * roi_half / voxel_size))
    cell = torch.floor((xy + roi_half) / voxel_size).long()            # (..., 2) = (col, row)
    col, row = cell[..., 0], cell[..., 1]
    inside = (col >= 0) & (col < size) & (row >= 0) & (row < size)
    return row, col, inside


def scatter_to_bev(features: torch.Tensor, batch_index: torch.Tensor, row: torch.Tensor, col: torch.Tensor,
                   batch_size: int, size: int) -> torch.Tensor:
    """Sum per-point features into their cells.

    Args:
        features: (Pk, C) features of the kept points.
        batch_index, row, col: (Pk,) long; the scene and cell of each point (all in range).
        batch_size: B; size: L = W.
    Returns:
        (B, C, L, W) grid; cell (b, :, i, j) = sum of the features of the points with (b, i, j).
    """
    C = features.shape[-1]
    flat = (batch_index * size + row) * size + col                     # (Pk,) index into B * L * W cells
    grid = features.new_zeros(batch_size * size * size, C)              # (B*L*W, C)
    grid.index_add_(0, flat, features)                                  # sum aggregation
    return grid.view(batch_size, size, size, C).permute(0, 3, 1, 2).contiguous()   # (B, C, L, W)


class PointNetVoxelizer(nn.Module):
    """Points (B, P, 4) + points_valid (B, P) -> BEV features (B, C, L, W), L = W = cfg.grid_size."""

    def __init__(self, cfg: LidarEncoderConfig) -> None:
        super().__init__()
        if cfg.point_features != 4:
            raise ValueError(f"PointNetVoxelizer: points are (x, y, z, t), got point_features={cfg.point_features}")
        self.roi_half, self.voxel_size, self.size = cfg.roi_half, cfg.voxel_size, cfg.grid_size
        self.point_offsets = cfg.point_offsets
        in_features = 6 if cfg.point_offsets else 4
        self.mlp = nn.Sequential(nn.Linear(in_features, cfg.pointnet_hidden), nn.ReLU(inplace=True),
                                 nn.Linear(cfg.pointnet_hidden, cfg.channels))

    def point_inputs(self, points: torch.Tensor, row: torch.Tensor, col: torch.Tensor) -> torch.Tensor:
        """The MLP's input for each point: (Pk, 4) points + their cells -> (Pk, 4 or 6) scaled features."""
        R, v = self.roi_half, self.voxel_size
        feats = [points[:, 0:1] / R, points[:, 1:2] / R, points[:, 2:3] / HEIGHT_SCALE, points[:, 3:4] / TIME_SCALE]
        if self.point_offsets:
            x_c = -R + (col.to(points.dtype) + 0.5) * v                     # (Pk,) cell centre x
            y_c = -R + (row.to(points.dtype) + 0.5) * v                     # (Pk,) cell centre y
            feats += [((points[:, 0] - x_c) / v)[:, None], ((points[:, 1] - y_c) / v)[:, None]]
        return torch.cat(feats, dim=1)                                     # (Pk, 4 or 6)

    def forward(self, points: torch.Tensor, points_valid: torch.Tensor) -> torch.Tensor:
        if points.dim() != 3 or points.shape[-1] != 4:
            raise ValueError(f"PointNetVoxelizer: points must be (B, P, 4), got {tuple(points.shape)}")
        if points_valid.shape != points.shape[:2] or points_valid.dtype != torch.bool:
            raise ValueError(f"PointNetVoxelizer: points_valid must be bool (B, P) = {tuple(points.shape[:2])}, "
                             f"got {points_valid.dtype} {tuple(points_valid.shape)}")
        B = points.shape[0]
        row, col, inside = bev_cell_index(points[..., :2], self.roi_half, self.voxel_size)   # (B, P) each
        keep = inside & points_valid                                        # (B, P)
        batch_index = torch.arange(B, device=points.device)[:, None].expand_as(keep)[keep]  # (Pk,)
        row, col, kept = row[keep], col[keep], points[keep]                  # (Pk,), (Pk,), (Pk, 4)
        feats = self.mlp(self.point_inputs(kept, row, col))                 # (Pk, C)
        return scatter_to_bev(feats, batch_index, row, col, B, self.size)   # (B, C, L, W)
