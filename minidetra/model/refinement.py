"""One refinement block of DeTra's refinement transformer (paper §3.2, "Detection and Forecasting as Trajectory
Refinement").

A block applies its attention layers in the order `cfg.attention_order` -- letters L (LiDAR cross-attention),
M (map cross-attention), T (time), F (mode) and O (object self-attention); the paper's order is "LMTFO" -- each
as Q = LN(Q + Attn(Q, .)); Q = LN(Q + FFN(Q)), and then the pose update:

    Q^(i+1) = layers(Q^(i), P^(i)),    (P^(i+1), D^(i+1)) = U(Q^(i+1), P^(i), D^(i))

Gradients do not flow through the poses from one block to the next (paper §3.3: "We stop the gradients of the
poses P^(i) from flowing in between refinement transformer blocks"): the block detaches its input poses and
detection. Gradients still reach earlier blocks through the queries Q.

Ablations read from the config: `lidar_attention` / `map_attention` = "none" drop the L / M layers,
"global" swaps in global attention; leaving a letter out of `attention_order` drops that self-attention;
`query_modes` / `query_time` shrink the query volume (the layers then see the poses of `anchor_poses`;
mode / time self-attention over a single query would be a mere linear map, so it is left out).

Differences from the paper: detaching covers the whole detection D, confidence logit included (its residual
chain would otherwise carry gradients between blocks too).
"""
from __future__ import annotations

import torch
from torch import nn

from minidetra.config import ModelConfig
from minidetra.model.attention import ModeSelfAttention, ObjectSelfAttention, TimeSelfAttention
from minidetra.model.lidar_attention import LidarDeformableAttention, LidarGlobalAttention
from minidetra.model.map_attention import MapCrossAttention
from minidetra.model.pose_update import PoseUpdate
from minidetra.model.queries import anchor_poses, query_volume_dims

LAYER_LETTERS = {"L": "lidar", "M": "map", "T": "time", "F": "mode", "O": "object"}


def _make_layer(letter: str, cfg: ModelConfig) -> nn.Module | None:
    if letter == "L":
        if cfg.lidar_attention == "none":
            return None
        return (LidarDeformableAttention if cfg.lidar_attention == "deformable" else LidarGlobalAttention)(cfg)
    if letter == "M":
        return None if cfg.map_attention == "none" else MapCrossAttention(cfg, cfg.map_attention)
    F_q, T_q = query_volume_dims(cfg)
    if (letter == "T" and T_q == 1) or (letter == "F" and F_q == 1):
        return None                     # a sequence of one query: nothing to attend to
    if letter == "O":
        return ObjectSelfAttention(cfg.d, cfg.heads, cfg.ffn_mult, cfg.dropout, length_scale=cfg.lidar.roi_half)
    cls = {"T": TimeSelfAttention, "F": ModeSelfAttention}[letter]
    return cls(cfg.d, cfg.heads, cfg.ffn_mult, cfg.dropout)


class RefinementBlock(nn.Module):
    """Attention layers in `cfg.attention_order`, then the pose update.

    forward(Q (B, N, F_q, T_q, d), poses (B, N, F, T, 3), det (B, N, 6), query_valid (B, N) bool,
            lidar {"maps": [3 x (B, C, H_l, W_l)], "centroids": [3 x (H_l * W_l, 2)]},
            map_tokens {"tokens": (B, M, d_map), "pose": (B, M, 3), "valid": (B, M)})
        -> (Q (B, N, F_q, T_q, d), poses (B, N, F, T, 3), det (B, N, 6), outputs)

    det is (x, y, log l, log w, theta, confidence logit) (see `pose_update.boxes_to_det`); outputs holds
    "boxes", "logits", "traj", "scale", "mode_logits" (see `PoseUpdate`). Poses: ego frame, metres, radians.
    """

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        bad = set(cfg.attention_order) - set(LAYER_LETTERS)
        if bad:
            raise ValueError(f"attention_order {cfg.attention_order!r} has unknown letters {sorted(bad)}; "
                             f"use {''.join(LAYER_LETTERS)}")
        self.F_q, self.T_q = query_volume_dims(cfg)
        self.F, self.T = cfg.num_modes, cfg.T
        kept = [(letter, _make_layer(letter, cfg)) for letter in cfg.attention_order]
        kept = [(letter, layer) for letter, layer in kept if layer is not None]
        self.order = "".join(letter for letter, _ in kept)                          # the layers really built
        self.layers = nn.ModuleList(layer for _, layer in kept)
        self.pose_update = PoseUpdate(cfg)

    def forward(self, Q: torch.Tensor, poses: torch.Tensor, det: torch.Tensor, query_valid: torch.Tensor,
                lidar: dict, map_tokens: dict) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, dict]:
        B, N = query_valid.shape
        if Q.shape[:4] != (B, N, self.F_q, self.T_q):
            raise ValueError(f"RefinementBlock: Q must be (B={B}, N={N}, {self.F_q}, {self.T_q}, d), "
                             f"got {tuple(Q.shape)}")
        if poses.shape != (B, N, self.F, self.T, 3) or det.shape != (B, N, 6):
            raise ValueError(f"RefinementBlock: expected poses {(B, N, self.F, self.T, 3)} and det {(B, N, 6)}, "
                             f"got {tuple(poses.shape)} and {tuple(det.shape)}")
        if query_valid.dtype != torch.bool:
            raise ValueError(f"RefinementBlock: query_valid must be bool, got {query_valid.dtype}")
        # stop gradients through the poses between blocks (paper §3.3)
        poses, det = poses.detach(), det.detach()
        anchors = anchor_poses(poses, self.F_q, self.T_q)                           # (B, N, F_q, T_q, 3)
        for letter, layer in zip(self.order, self.layers):
            if letter == "L":
                Q = layer(Q, anchors, lidar)
            elif letter == "M":
                Q = layer(Q, anchors, map_tokens)
            else:
                Q = layer(Q, anchors, query_valid)                                  # (B, N, F_q, T_q, d)
        poses, det, outputs = self.pose_update(Q, poses, det)
        return Q, poses, det, outputs
