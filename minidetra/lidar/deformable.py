"""Multi-scale deformable attention (Zhu et al., "Deformable DETR", ICLR 2021), as used by DeTra's LiDAR
backbone to fuse its three BEV scales (supplementary §A.1) and by the refinement transformer's LiDAR
cross-attention (paper §3.2).

Ordinary attention compares a query with *every* key. Deformable attention lets each query look at only a few
places: for head h, level l and point k it predicts, from the query alone, a sampling offset Delta p_hlk and a
weight A_hlk, reads the (value-projected) feature map of level l at its reference point plus that offset by
bilinear interpolation, and sums:

    MSDeformAttn(z_q, p_q, {x_l}) = W_o concat_h [ sum_l sum_k A_hlqk * W_v x_l( p_q + Delta p_hlqk ) ]
    with  sum_l sum_k A_hlqk = 1   (a softmax over the levels x points of each head).

The cost is O(Q * heads * levels * points), independent of the size of the maps.

Coordinates (one convention everywhere in minidetra): sampling locations are **grid_sample coordinates in
[-1, 1]**, (u, v) with u along the width (columns) and v along the height (rows), align_corners=False: -1 and
+1 are the *outer edges* of the first and last cell. For a BEV map of half-size R (docs/design.md: rows = y,
columns = x) this is simply (u, v) = (x / R, y / R) with x, y in metres in the ego frame. Locations outside
[-1, 1] read zeros (padding_mode="zeros").

`ms_deform_sample` is the parameter-free core (reusable with any reference points, e.g. object poses);
`MSDeformAttn` is the module with the value / offset / weight / output projections.

Differences from Zhu et al.: the reference point is one (u, v) per query shared by all levels (our maps all
cover the same RoI, so no per-level "valid ratio" rescaling is needed); sampling offsets are predicted in units
of *cells of each level*, as in Deformable DETR.
"""
from __future__ import annotations

import math
from typing import Sequence

import torch
import torch.nn.functional as F
from torch import nn


def _shapes_list(shapes: Sequence[Sequence[int]] | torch.Tensor) -> list[tuple[int, int]]:
    if isinstance(shapes, torch.Tensor):
        shapes = shapes.tolist()
    return [(int(h), int(w)) for h, w in shapes]


def flatten_levels(maps: Sequence[torch.Tensor]) -> tuple[torch.Tensor, list[tuple[int, int]]]:
    """[(B, C, H_l, W_l)] maps -> (tokens (B, S, C), shapes [(H_l, W_l)]), S = sum_l H_l W_l, row-major per level.

    The layout `ms_deform_sample` and `MSDeformAttn` expect (LiDAR tokens in the order of their centroids)."""
    shapes = [(int(m.shape[-2]), int(m.shape[-1])) for m in maps]
    tokens = torch.cat([m.flatten(2).transpose(1, 2) for m in maps], dim=1)              # (B, S, C)
    return tokens, shapes


def ms_deform_sample(values: torch.Tensor, shapes: Sequence[Sequence[int]] | torch.Tensor,
                     sampling_locations: torch.Tensor, attention_weights: torch.Tensor) -> torch.Tensor:
    """The core of multi-scale deformable attention: weighted bilinear samples of multi-level maps.

    Args:
        values: (B, S, heads, dh) the per-head values of all levels, flattened; S = sum_l H_l * W_l and level l
            occupies rows [sum_{m<l} H_m W_m, ... + H_l W_l) in row-major (row, col) order.
        shapes: the (H_l, W_l) of each level (a list of pairs or a (levels, 2) long tensor).
        sampling_locations: (B, Q, heads, levels, points, 2) grid_sample coordinates (u, v) in [-1, 1]
            (u along columns / x, v along rows / y; align_corners=False; outside reads zero).
        attention_weights: (B, Q, heads, levels, points); usually a softmax over levels x points per head.
    Returns:
        (B, Q, heads * dh): per query, the heads' weighted sums, concatenated head-major
        (channels h * dh ... (h + 1) * dh - 1 belong to head h).

    out[b, q, head h] = sum_l sum_k A[b, q, h, l, k] * x_lh(u, v), where x_lh is level l's (H_l, W_l) map of
    head h's dh channels and x_lh(u, v) its bilinear interpolation at the location (u, v) = sampling_locations
    [b, q, h, l, k]: in pixel units the point sits at column (u + 1) W_l / 2 - 0.5 and row (v + 1) H_l / 2 - 0.5,
    it mixes the 4 surrounding cell centres, and cells outside the map count as zeros -- exactly
    `F.grid_sample(..., mode="bilinear", padding_mode="zeros", align_corners=False)`. Differentiable in values,
    locations and weights.
    """
    level_shapes = _shapes_list(shapes)
    if values.dim() != 4:
        raise ValueError(f"ms_deform_sample: values must be (B, S, heads, dh), got {tuple(values.shape)}")
    B, S, heads, dh = values.shape
    if sum(h * w for h, w in level_shapes) != S:
        raise ValueError(f"ms_deform_sample: shapes {level_shapes} cover {sum(h * w for h, w in level_shapes)} "
                         f"cells but values hold S = {S}")
    if sampling_locations.dim() != 6 or sampling_locations.shape[-1] != 2 \
            or sampling_locations.shape[0] != B or sampling_locations.shape[2] != heads \
            or sampling_locations.shape[3] != len(level_shapes):
        raise ValueError(f"ms_deform_sample: sampling_locations must be (B={B}, Q, heads={heads}, "
                         f"levels={len(level_shapes)}, points, 2), got {tuple(sampling_locations.shape)}")
    if attention_weights.shape != sampling_locations.shape[:-1]:
        raise ValueError(f"ms_deform_sample: attention_weights must be {tuple(sampling_locations.shape[:-1])}, "
                         f"got {tuple(attention_weights.shape)}")
    ### BEGIN SOLUTION deformable_sampling
    Q, points = sampling_locations.shape[1], sampling_locations.shape[4]
    # grid_sample wants (N, dh, H, W) inputs and (N, Q, points, 2) grids; fold heads into the batch.
    grids = sampling_locations.permute(0, 2, 1, 3, 4, 5).reshape(B * heads, Q, len(level_shapes), points, 2)
    samples = []
    start = 0
    for l, (H, W) in enumerate(level_shapes):
        value_l = values[:, start:start + H * W]                                   # (B, H*W, heads, dh)
        value_l = value_l.permute(0, 2, 3, 1).reshape(B * heads, dh, H, W)         # (B*heads, dh, H, W)
        samples.append(F.grid_sample(value_l, grids[:, :, l], mode="bilinear", padding_mode="zeros",
                                     align_corners=False))                         # (B*heads, dh, Q, points)
        start += H * W
    sampled = torch.stack(samples, dim=3)                                          # (B*heads, dh, Q, lv, pts)
    weights = attention_weights.permute(0, 2, 1, 3, 4).reshape(B * heads, 1, Q, len(level_shapes), points)
    out = (sampled * weights).sum(dim=(3, 4))                                      # (B*heads, dh, Q)
    return out.view(B, heads * dh, Q).transpose(1, 2)                              # (B, Q, heads*dh)
    ### END SOLUTION


class MSDeformAttn(nn.Module):
    """Multi-scale deformable attention with learned projections.

    Args:
        d_model: query and value width d (divisible by heads).
        heads, levels, points: attention heads, feature levels, sampling points per head and level.

    forward(query (B, Q, d), reference_points (B, Q, 2) in [-1, 1] grid coordinates, values (B, S, d) the
    flattened levels, shapes [(H_l, W_l)]) -> (B, Q, d).
    """

    def __init__(self, d_model: int, heads: int, levels: int, points: int) -> None:
        super().__init__()
        if d_model % heads:
            raise ValueError(f"MSDeformAttn: d_model={d_model} must be divisible by heads={heads}")
        self.d_model, self.heads, self.levels, self.points = d_model, heads, levels, points
        self.sampling_offsets = nn.Linear(d_model, heads * levels * points * 2)
        self.attention_weights = nn.Linear(d_model, heads * levels * points)
        self.value_proj = nn.Linear(d_model, d_model)
        self.output_proj = nn.Linear(d_model, d_model)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Deformable DETR's initialisation: at start, head h looks along direction 2 pi h / heads, point k at
        distance k + 1 cells, with (nearly) uniform attention weights; projections are Xavier-initialised.

        Deformable DETR sets the offset and weight layers' *weights* to exactly zero; we draw them small
        (std 0.01) instead, so that the query already steers sampling at step 0 and gradients reach the query's
        inputs (e.g. position embeddings) from the first backward pass."""
        nn.init.normal_(self.sampling_offsets.weight, std=0.01)
        angles = torch.arange(self.heads, dtype=torch.float32) * (2 * math.pi / self.heads)
        ring = torch.stack([angles.cos(), angles.sin()], dim=-1)                    # (heads, 2)
        ring = ring / ring.abs().max(dim=-1, keepdim=True).values                   # on the unit square
        scale = torch.arange(1, self.points + 1, dtype=torch.float32)[:, None]      # (points, 1)
        bias = ring[:, None, None, :] * scale[None, None, :, :]                     # (heads, 1, points, 2)
        with torch.no_grad():
            self.sampling_offsets.bias.copy_(bias.expand(-1, self.levels, -1, -1).reshape(-1))
        nn.init.normal_(self.attention_weights.weight, std=0.01)
        nn.init.zeros_(self.attention_weights.bias)
        for lin in (self.value_proj, self.output_proj):
            nn.init.xavier_uniform_(lin.weight)
            nn.init.zeros_(lin.bias)

    def sampling(self, query: torch.Tensor, reference_points: torch.Tensor,
                 shapes: Sequence[Sequence[int]] | torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Where and how strongly each query looks.

        Returns sampling_locations (B, Q, heads, levels, points, 2) in [-1, 1] grid coordinates and
        attention_weights (B, Q, heads, levels, points), which sum to 1 over (levels, points) per head.
        """
        level_shapes = _shapes_list(shapes)
        if len(level_shapes) != self.levels:
            raise ValueError(f"MSDeformAttn: built for {self.levels} levels, got shapes {level_shapes}")
        if reference_points.shape != (*query.shape[:2], 2):
            raise ValueError(f"MSDeformAttn: reference_points must be {(*query.shape[:2], 2)}, "
                             f"got {tuple(reference_points.shape)}")
        B, Q, _ = query.shape
        offsets = self.sampling_offsets(query).view(B, Q, self.heads, self.levels, self.points, 2)
        logits = self.attention_weights(query).view(B, Q, self.heads, self.levels * self.points)
        weights = torch.softmax(logits, dim=-1).view(B, Q, self.heads, self.levels, self.points)
        # an offset of one cell of level l moves 2 / W_l in u and 2 / H_l in v
        cells = query.new_tensor([[w, h] for h, w in level_shapes])                 # (levels, 2) = (W_l, H_l)
        locations = reference_points[:, :, None, None, None, :] \
            + 2.0 * offsets / cells[None, None, None, :, None, :]                     # (B, Q, heads, lv, pts, 2)
        return locations, weights

    def forward(self, query: torch.Tensor, reference_points: torch.Tensor, values: torch.Tensor,
                shapes: Sequence[Sequence[int]] | torch.Tensor) -> torch.Tensor:
        if query.dim() != 3 or query.shape[-1] != self.d_model:
            raise ValueError(f"MSDeformAttn: query must be (B, Q, {self.d_model}), got {tuple(query.shape)}")
        if values.dim() != 3 or values.shape[0] != query.shape[0] or values.shape[-1] != self.d_model:
            raise ValueError(f"MSDeformAttn: values must be ({query.shape[0]}, S, {self.d_model}), "
                             f"got {tuple(values.shape)}")
        B, S, d = values.shape
        v = self.value_proj(values).view(B, S, self.heads, d // self.heads)          # (B, S, heads, dh)
        locations, weights = self.sampling(query, reference_points, shapes)
        out = ms_deform_sample(v, shapes, locations, weights)                         # (B, Q, d)
        return self.output_proj(out)                                                  # (B, Q, d)
