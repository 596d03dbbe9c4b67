"""Small configs and random inputs shared by the refinement-transformer tests (not a test file itself)."""
from __future__ import annotations

import dataclasses

import torch

from minidetra.config import ModelConfig, tiny
from minidetra.lidar.encoder import bev_centroids
from minidetra.model import boxes_to_det, initial_pose_volume
from minidetra.model.queries import query_volume_dims


def small_cfg(**overrides) -> ModelConfig:
    """A very small model: d = 16, 2 heads, F = 3 modes, T = 5 steps, C = 8 LiDAR channels on a 64 x 64 grid."""
    base = tiny().model
    lidar = dataclasses.replace(base.lidar, roi_half=12.8, voxel_size=0.4, channels=8)
    mapc = dataclasses.replace(base.map, width=12)
    cfg = dataclasses.replace(base, lidar=lidar, map=mapc, d=16, heads=2, num_queries=5, num_modes=3,
                              future_steps=4, ffn_mult=2, lidar_offsets=2, map_neighbours=3)
    return dataclasses.replace(cfg, **overrides)


def random_inputs(cfg: ModelConfig, B: int = 2, N: int = 5, M: int = 9, seed: int = 0,
                  moving: bool = True) -> dict:
    """Random block inputs: Q (random), poses with random futures, det, query_valid
    (the last object of each scene padded), LiDAR maps with centroids, map tokens (some padded)."""
    g = torch.Generator().manual_seed(seed)
    R, G, C = cfg.lidar.roi_half, cfg.lidar.grid_size, cfg.lidar.channels
    sizes = [G // s for s in (4, 8, 16)]
    lidar = {"maps": [torch.randn(B, C, s, s, generator=g) for s in sizes],
             "centroids": [bev_centroids(R, s) for s in sizes]}
    xy = (torch.rand(B, N, 2, generator=g) * 2 - 1) * 0.8 * R
    lw = torch.stack([4 + torch.rand(B, N, generator=g), 1.8 + 0.3 * torch.rand(B, N, generator=g)], -1)
    theta = (torch.rand(B, N, 1, generator=g) * 2 - 1) * 3.0
    boxes = torch.cat([xy, lw, theta], dim=-1)                                     # (B, N, 5)
    poses = initial_pose_volume(boxes, cfg.num_modes, cfg.T)                       # (B, N, F, T, 3)
    if moving:
        poses[:, :, :, 1:, :2] += torch.randn(B, N, cfg.num_modes, cfg.future_steps, 2, generator=g).cumsum(3)
    det = boxes_to_det(boxes, torch.randn(B, N, generator=g))
    F_q, T_q = query_volume_dims(cfg)
    Q = torch.randn(B, N, F_q, T_q, cfg.d, generator=g)                            # (B, N, F_q, T_q, d)
    query_valid = torch.ones(B, N, dtype=torch.bool)
    query_valid[:, N - 1:] = False                                                 # the last object is padding
    map_tokens = {"tokens": torch.randn(B, M, cfg.map.width, generator=g),
                  "pose": torch.cat([(torch.rand(B, M, 2, generator=g) * 2 - 1) * R,
                                     (torch.rand(B, M, 1, generator=g) * 2 - 1) * 3.0], dim=-1),
                  "valid": torch.rand(B, M, generator=g) > 0.25}
    map_tokens["valid"][:, 0] = True
    return {"Q": Q, "poses": poses, "det": det, "query_valid": query_valid, "lidar": lidar,
            "map_tokens": map_tokens}
