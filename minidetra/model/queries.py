"""The query volume Q^(0) and the pose volume P it is anchored to (paper §3.2, "Query initialization" and
"Pose initialization").

Query volume: learnable *mode parameters* (1, F, 1, d) and *time parameters* (1, 1, T, d) are summed with
broadcasting into (F, T, d) and expanded over the batch and the N objects:

    Q^(0)[b, n, f, t] = mode[f] + time[t]          -> (B, N, F, T, d)

So every object starts with the *same* features; objects differ only through their poses P (B, N, F, T, 3),
which steer every attention layer (where the LiDAR is sampled, which map tokens are near, the positional
encodings of the self-attentions). That is what "spatially anchored" queries means.

Pose volume: the initial poses P^(0) put each object's t = 0 box pose at every time step and mode (the object
is assumed static until the refinement blocks move it).

Query-volume ablations (supplementary, "different learnable query volume dimensions"): the query volume may
have F_q = 1 mode and/or T_q = 1 time step while the outputs keep F modes and T steps; the pose update's output
MLP then predicts several modes / steps per query (see `pose_update.py`). `anchor_poses` gives the pose each
query of such a smaller volume is anchored to.

Differences from the paper: the paper does not say how a smaller query volume is anchored. We anchor an F_q = 1
volume to the mean pose over modes (mean position, circular-mean heading) and a T_q = 1 volume to the t = 0
pose. Parameters are initialised N(0, 1/2) each, so that their sum has unit variance like a LayerNorm output.
"""
from __future__ import annotations

import math

import torch
from torch import nn

from minidetra.config import ModelConfig


def query_volume_dims(cfg: ModelConfig) -> tuple[int, int]:
    """(F_q, T_q): modes and time steps of the query volume (F_q in {1, F}, T_q in {1, T})."""
    F_q = cfg.num_modes if cfg.query_modes is None else cfg.query_modes
    T_q = cfg.T if cfg.query_time is None else cfg.query_time
    if F_q not in (1, cfg.num_modes):
        raise ValueError(f"query_modes must be None, 1 or num_modes={cfg.num_modes}, got {cfg.query_modes}")
    if T_q not in (1, cfg.T):
        raise ValueError(f"query_time must be None, 1 or T={cfg.T}, got {cfg.query_time}")
    return F_q, T_q


class QueryVolume(nn.Module):
    """Learnable mode and time parameters; forward(batch_size, num_queries) -> Q^(0) (B, N, F_q, T_q, d).

    The result is a broadcast view (`expand`, no copy): all B*N objects share the same memory.
    """

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        F_q, T_q = query_volume_dims(cfg)
        self.mode_params = nn.Parameter(torch.randn(1, F_q, 1, cfg.d) / math.sqrt(2.0))  # (1, F, 1, d)
        self.time_params = nn.Parameter(torch.randn(1, 1, T_q, cfg.d) / math.sqrt(2.0))  # (1, 1, T, d)

    def forward(self, batch_size: int, num_queries: int) -> torch.Tensor:
        q = self.mode_params + self.time_params                                     # (1, F, T, d)
        return q.unsqueeze(0).expand(batch_size, num_queries, -1, -1, -1)           # (B, N, F, T, d)


def initial_pose_volume(boxes: torch.Tensor, num_modes: int, num_steps: int) -> torch.Tensor:
    """P^(0): the t = 0 pose (x, y, theta) of each box copied to every mode and time step.

    Args:
        boxes: (B, N, 5) boxes (x, y, l, w, theta), ego frame, metres / radians.
        num_modes: F; num_steps: T (= 1 + T_future).
    Returns:
        (B, N, F, T, 3) poses (a contiguous copy, so that callers may edit it).
    """
    if boxes.dim() != 3 or boxes.shape[-1] != 5:
        raise ValueError(f"initial_pose_volume: boxes must be (B, N, 5), got {tuple(boxes.shape)}")
    pose = boxes[..., [0, 1, 4]]                                                    # (B, N, 3)
    return pose[:, :, None, None, :].expand(-1, -1, num_modes, num_steps, -1).clone()  # (B, N, F, T, 3)


def anchor_poses(poses: torch.Tensor, F_q: int, T_q: int) -> torch.Tensor:
    """The poses the queries of an (F_q, T_q) query volume are anchored to.

    Args:
        poses: (B, N, F, T, 3) the pose volume.
        F_q: 1 or F; T_q: 1 or T.
    Returns:
        (B, N, F_q, T_q, 3): `poses` itself for a full volume; the mode-mean pose when F_q = 1 (mean x, y and
        the circular mean of theta); the t = 0 pose when T_q = 1.
    """
    B, N, F_, T, _ = poses.shape
    if F_q not in (1, F_) or T_q not in (1, T):
        raise ValueError(f"anchor_poses: cannot anchor a ({F_q}, {T_q}) query volume to poses {tuple(poses.shape)}")
    if T_q == 1:
        poses = poses[:, :, :, :1]                                                  # (B, N, F, 1, 3)
    if F_q == 1 and F_ > 1:
        xy = poses[..., :2].mean(dim=2, keepdim=True)                               # (B, N, 1, T, 2)
        theta = torch.atan2(poses[..., 2].sin().mean(2, keepdim=True),
                            poses[..., 2].cos().mean(2, keepdim=True))              # (B, N, 1, T)
        poses = torch.cat([xy, theta[..., None]], dim=-1)                           # (B, N, 1, T, 3)
    return poses
