"""The attention layer of the refinement transformer and its factorized self-attentions (paper §3.2, Eq. (1)-(2)
and "Self-attention").

Every attention layer of a refinement block updates the query volume Q (B, N, F, T, d) the same way:

    Q_att = LN(Q + Attn(Q, .))              (1)
    Q'    = LN(Q_att + FFN(Q_att))          (2)

`AttentionResidual` is Eq. (1)-(2) around any attention result. Self-attention over all N*F*T queries at once
would cost (N F T)^2; DeTra factorizes it into three cheap attentions, each over one axis of the volume with
the other axes folded into the batch:

    TimeSelfAttention    sequence T, batch B*N*F   (same object, same mode)
    ModeSelfAttention    sequence F, batch B*N*T   (same object, same time step)
    ObjectSelfAttention  sequence N, batch B*F*T   (same mode, same time step; padded objects are masked)

Cost per layer: N F T (N + F + T) query-key pairs instead of (N F T)^2.

Queries are "spatially anchored" to poses P (B, N, F, T, 3). The self-attentions see the poses through a
positional encoding added to queries and keys (not values), as DETR does:

* time and mode attention: the pose relative to the object's own t = 0 pose, in its frame (dx, dy, cos, sin of
  the heading change) -- where this waypoint lies relative to where the object is now;
* object attention: the absolute pose in the ego frame (x, y, cos theta, sin theta), so that objects can
  tell near neighbours from far ones.

Differences from the paper: the paper does not say whether (or how) its self-attentions use positional
information; the encodings above are our choice. Object attention masks padded keys but lets every query also
attend to itself, so that a padded query never sees an all-masked row (which would give NaN); real queries are
unaffected because their own key is real anyway.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from minidetra.geometry import rotate

RELATIVE_SCALE = 10.0  # metres: relative offsets are divided by this before a positional-encoding MLP


def relative_pose_features(frame: torch.Tensor, xy: torch.Tensor, theta: torch.Tensor | None,
                           length_scale: float) -> torch.Tensor:
    """Pose of (xy, theta) seen from the pose `frame`, as 4 features (dx / s, dy / s, cos dtheta, sin dtheta).

    Args:
        frame: (..., 3) reference poses (x, y, theta) in the ego frame (metres, radians).
        xy: (..., 2) positions in the ego frame (metres), broadcastable against frame[..., :2].
        theta: (...) headings (radians), or None for tokens without a heading (then dtheta := 0).
        length_scale: s in metres.
    Returns:
        (..., 4): (dx, dy) = R(-theta_frame) (xy - xy_frame) divided by s, and the heading change's cos, sin.
    """
    d = rotate(xy - frame[..., :2], -frame[..., 2]) / length_scale                  # (..., 2)
    if theta is None:
        dtheta = torch.zeros_like(d[..., 0])
    else:
        dtheta = theta - frame[..., 2]
    return torch.cat([d, torch.cos(dtheta)[..., None], torch.sin(dtheta)[..., None]], dim=-1)  # (..., 4)


class PoseEncoding(nn.Module):
    """A small MLP that turns 4 pose features (see `relative_pose_features`) into a d-dimensional encoding."""

    def __init__(self, d: int) -> None:
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(4, d), nn.ReLU(), nn.Linear(d, d))

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.mlp(features)                                                   # (..., d)


class MultiHeadAttention(nn.Module):
    """Multi-head scaled dot-product attention over the last-but-one axis, with any number of batch axes.

    forward(query (..., Lq, d), key (..., Lk, d_kv), value (..., Lk, d_kv), valid) -> (..., Lq, d), where
    `valid` (bool, True = may attend) broadcasts to (..., Lq, Lk). A query whose keys are all invalid gets a
    zero output (instead of NaN).
    """

    def __init__(self, d: int, heads: int, d_kv: int | None = None, dropout: float = 0.0) -> None:
        super().__init__()
        if d % heads:
            raise ValueError(f"MultiHeadAttention: d={d} must be divisible by heads={heads}")
        d_kv = d if d_kv is None else d_kv
        self.heads, self.dropout = heads, dropout
        self.q_proj, self.k_proj, self.v_proj = nn.Linear(d, d), nn.Linear(d_kv, d), nn.Linear(d_kv, d)
        self.out_proj = nn.Linear(d, d)

    def _split(self, x: torch.Tensor) -> torch.Tensor:
        return x.unflatten(-1, (self.heads, -1)).transpose(-2, -3)                   # (..., heads, L, dh)

    def forward(self, query: torch.Tensor, key: torch.Tensor, value: torch.Tensor,
                valid: torch.Tensor | None = None) -> torch.Tensor:
        q = self._split(self.q_proj(query))                                         # (..., h, Lq, dh)
        k = self._split(self.k_proj(key))                                           # (..., h, Lk, dh)
        v = self._split(self.v_proj(value))                                         # (..., h, Lk, dh)
        any_valid = None
        if valid is not None:
            any_valid = valid.any(dim=-1, keepdim=True)                             # (..., Lq, 1)
            valid = (valid | ~any_valid).unsqueeze(-3)                              # (..., 1, Lq, Lk)
        out = _attention(q, k, v, valid, self.dropout if self.training else 0.0)   # (..., h, Lq, dh)
        out = self.out_proj(out.transpose(-2, -3).flatten(-2))                      # (..., Lq, d)
        if any_valid is not None:
            out = out * any_valid.to(out.dtype)
        return out


def _attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, valid: torch.Tensor | None,
               dropout: float) -> torch.Tensor:
    """`F.scaled_dot_product_attention` on (..., h, L, dh) tensors with any number of batch axes.

    The batch axes are folded into one first: PyTorch's fused CPU kernel (flash attention) only takes 4-D
    inputs, and on anything else it falls back to the unfused "math" path, which materialises the score tensor
    and is about 2x slower for the factorized attentions here (notebook 05 times both). Same result up to float
    rounding (tests/test_attention.py compares it with the unfolded call).
    """
    batch = q.shape[:-3]
    if len(batch) == 1:
        return F.scaled_dot_product_attention(q, k, v, attn_mask=valid, dropout_p=dropout)
    n = math.prod(batch)
    fold = lambda x: x.reshape(n, *x.shape[-3:])                                    # noqa: E731
    mask = None if valid is None else fold(valid.expand(*batch, *valid.shape[-3:]))  # (prod(batch), 1|h, Lq, Lk)
    out = F.scaled_dot_product_attention(fold(q), fold(k.expand(*batch, *k.shape[-3:])),
                                         fold(v.expand(*batch, *v.shape[-3:])), attn_mask=mask, dropout_p=dropout)
    return out.reshape(*batch, *out.shape[-3:])                                     # (..., h, Lq, dh)


class AttentionResidual(nn.Module):
    """Eq. (1)-(2): Q = LN(Q + update); Q = LN(Q + FFN(Q)), with FFN = Linear-ReLU-Linear of width ffn_mult*d."""

    def __init__(self, d: int, ffn_mult: int, dropout: float = 0.0) -> None:
        super().__init__()
        self.norm_attn = nn.LayerNorm(d)
        self.ffn = nn.Sequential(nn.Linear(d, ffn_mult * d), nn.ReLU(), nn.Dropout(dropout),
                                 nn.Linear(ffn_mult * d, d))
        self.norm_ffn = nn.LayerNorm(d)
        self.drop = nn.Dropout(dropout)

    def forward(self, q: torch.Tensor, update: torch.Tensor) -> torch.Tensor:
        q = self.norm_attn(q + self.drop(update))                                   # Eq. (1)
        return self.norm_ffn(q + self.drop(self.ffn(q)))                            # Eq. (2)


def _check_volume(name: str, Q: torch.Tensor, poses: torch.Tensor) -> None:
    if Q.dim() != 5 or poses.shape != (*Q.shape[:4], 3):
        raise ValueError(f"{name}: expected Q (B, N, F, T, d) and poses (B, N, F, T, 3), got "
                         f"{tuple(Q.shape)} and {tuple(poses.shape)}")


class FactorizedSelfAttention(nn.Module):
    """Self-attention along one axis of the query volume (1 objects, 2 modes, 3 time steps).

    forward(Q (B, N, F, T, d), poses (B, N, F, T, 3), query_valid (B, N) bool) -> (B, N, F, T, d).
    Subclasses pick the axis and the positional encoding of the poses.
    """

    axis: int = 0

    def __init__(self, d: int, heads: int, ffn_mult: int, dropout: float = 0.0,
                 length_scale: float = RELATIVE_SCALE) -> None:
        super().__init__()
        self.length_scale = length_scale
        self.pos = PoseEncoding(d)
        self.attn = MultiHeadAttention(d, heads, dropout=dropout)
        self.residual = AttentionResidual(d, ffn_mult, dropout)

    def pose_features(self, poses: torch.Tensor) -> torch.Tensor:
        """(B, N, F, T, 3) -> (B, N, F, T, 4): relative to the object's t = 0 pose of the same mode."""
        return relative_pose_features(poses[:, :, :, :1], poses[..., :2], poses[..., 2], self.length_scale)

    def key_valid(self, query_valid: torch.Tensor) -> torch.Tensor | None:
        """Boolean mask broadcastable to (..., L, L) in the axis-last layout, or None (all valid)."""
        return None

    def forward(self, Q: torch.Tensor, poses: torch.Tensor, query_valid: torch.Tensor) -> torch.Tensor:
        """Q (B, N, F, T, d), poses (B, N, F, T, 3), query_valid (B, N) bool -> (B, N, F, T, d).

        1) x = Q + self.pos(self.pose_features(poses)): the pose encoding goes into queries and keys, not values;
        2) move `self.axis` to dim 3, so x and Q read (B, ., ., L, d): the attended axis is the sequence, the
           two other axes are batch axes (no reshape into one joint sequence of N*F*T queries);
        3) out = self.attn(x, x, Q, self.key_valid(query_valid)) (query, key, value, mask) in that layout;
        4) move the axis back and apply Eq. (1)-(2): self.residual(Q, out).
        """
        _check_volume(type(self).__name__, Q, poses)
        ### BEGIN SOLUTION factorized_attention
        x = Q + self.pos(self.pose_features(poses))                                 # (B, N, F, T, d)
        # move the sequence axis next to the channels: (..., L, d) with the other axes as batch
        xs, vs = x.movedim(self.axis, 3), Q.movedim(self.axis, 3)                   # (B, ., ., L, d)
        out = self.attn(xs, xs, vs, self.key_valid(query_valid))                    # (B, ., ., L, d)
        return self.residual(Q, out.movedim(3, self.axis))                          # (B, N, F, T, d)
        ### END SOLUTION


class TimeSelfAttention(FactorizedSelfAttention):
    """Each query attends to the queries of the same object and mode: sequence T, batch B*N*F."""

    axis = 3


class ModeSelfAttention(FactorizedSelfAttention):
    """Each query attends to the queries of the same object and time step: sequence F, batch B*N*T."""

    axis = 2


class ObjectSelfAttention(FactorizedSelfAttention):
    """Each query attends to the queries of all real objects at the same mode and time step: sequence N,
    batch B*F*T. Positional encoding: the absolute pose in the ego frame, lengths divided by `length_scale`."""

    axis = 1

    def pose_features(self, poses: torch.Tensor) -> torch.Tensor:
        origin = torch.zeros_like(poses)
        return relative_pose_features(origin, poses[..., :2], poses[..., 2], self.length_scale)

    def key_valid(self, query_valid: torch.Tensor) -> torch.Tensor:
        """query_valid (B, N) -> (B, 1, 1, N, N) bool, broadcast over the F and T axes of the layout
        (B, F, T, N, d): query i may attend to key j when object j is real, or when j = i (so that a padded
        query never has an all-masked row)."""
        ### BEGIN SOLUTION factorized_attention
        N = query_valid.shape[1]
        self_pair = torch.eye(N, dtype=torch.bool, device=query_valid.device)       # (N, N)
        valid = query_valid[:, None, :] | self_pair                                 # (B, N, N)
        return valid[:, None, None]                                                 # (B, 1, 1, N, N)
        ### END SOLUTION
