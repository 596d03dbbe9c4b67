"""Map cross-attention: each query attends to its k nearest map tokens (paper §3.2, "Map cross-attention").

The map encoder's graph network already spreads information between neighbouring lane nodes, so a query only
needs the few map tokens near its anchoring pose: with k = `map_neighbours` nearest tokens the cost drops from
O(N_q M) to O(N_q k). Each key / value is the (projected) map token plus an encoding of the token's pose
*relative to the query's pose, in the query's frame*:

    rel_j = ( R(-theta_q) (p_j - p_q) / s,  cos(theta_j - theta_q),  sin(theta_j - theta_q) )
    k_j = W_k (W_m m_j + PE(rel_j)),   v_j = W_v (W_m m_j + PE(rel_j))

so the layer is invariant to rotating and translating the whole scene. Time self-attention carries map
information along each trajectory, so only the time steps t in {0, floor((T-1)/2), T-1} attend to the map; the
other queries pass through the layer unchanged (not even its FFN touches them).

Variants (`cfg.map_attention`): "knn" (the paper's), "global" (every valid map token, the same relative
encoding; memory grows as N_q * M * d) and "none" (the block leaves the layer out).

Differences from the paper: the paper does not describe the positional encoding of map tokens; the relative
pose encoding above (with an MLP, s = 10 m) is our choice. A query with fewer than k valid map tokens attends
to those it has; with none at all it gets a zero update.
"""
from __future__ import annotations

import torch
from torch import nn

from minidetra.config import ModelConfig
from minidetra.model.attention import (RELATIVE_SCALE, AttentionResidual, MultiHeadAttention, PoseEncoding,
                                       relative_pose_features)


def knn_indices(query_xy: torch.Tensor, token_xy: torch.Tensor, token_valid: torch.Tensor,
                k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The k valid tokens nearest to each query (Euclidean distance in the BEV plane), nearest first.

    Args:
        query_xy: (B, Q, 2) query positions (metres); token_xy: (B, M, 2) token positions (metres).
        token_valid: (B, M) bool, True = real token. k: neighbours wanted.
    Returns:
        index (B, Q, k) long into the M tokens, and valid (B, Q, k) bool. When fewer than k valid tokens exist
        the trailing entries have valid = False (and index 0).

    Every query compares its distance to every token of its scene; invalid tokens are never neighbours. k may
    exceed M or the number of valid tokens: the missing neighbours are (index 0, valid False) at the end.
    """
    if query_xy.dim() != 3 or token_xy.dim() != 3 or query_xy.shape[-1] != 2 or token_xy.shape[-1] != 2:
        raise ValueError(f"knn_indices: expected query_xy (B, Q, 2) and token_xy (B, M, 2), got "
                         f"{tuple(query_xy.shape)} and {tuple(token_xy.shape)}")
    if token_valid.shape != token_xy.shape[:2]:
        raise ValueError(f"knn_indices: token_valid must be {tuple(token_xy.shape[:2])}, "
                         f"got {tuple(token_valid.shape)}")
    ### BEGIN SOLUTION knn_map_attention
    B, Q, M = query_xy.shape[0], query_xy.shape[1], token_xy.shape[1]
    dist2 = ((query_xy[:, :, None, :] - token_xy[:, None, :, :]) ** 2).sum(-1)      # (B, Q, M)
    dist2 = dist2.masked_fill(~token_valid[:, None, :], float("inf"))
    k_have = min(k, M)
    best, index = torch.topk(dist2, k_have, dim=-1, largest=False, sorted=True)    # (B, Q, k_have)
    valid = torch.isfinite(best)                                                   # (B, Q, k_have)
    index = index.masked_fill(~valid, 0)
    if k_have < k:
        pad = (B, Q, k - k_have)
        index = torch.cat([index, index.new_zeros(pad)], dim=-1)                   # (B, Q, k)
        valid = torch.cat([valid, valid.new_zeros(pad)], dim=-1)                   # (B, Q, k)
    return index, valid
    ### END SOLUTION


def gather_tokens(x: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """x (B, M, ...) gathered at index (B, Q, K) -> (B, Q, K, ...): out[b, q, k] = x[b, index[b, q, k]]."""
    ### BEGIN SOLUTION knn_map_attention
    batch = torch.arange(x.shape[0], device=x.device)[:, None, None]               # (B, 1, 1)
    return x[batch, index]
    ### END SOLUTION


def map_time_steps(T_q: int) -> list[int]:
    """The time steps that attend to the map: {0, floor((T - 1) / 2), T - 1}, sorted, without repeats."""
    return sorted({0, (T_q - 1) // 2, T_q - 1})


class RelativeCrossAttention(nn.Module):
    """Cross-attention to posed tokens, with each token's pose relative to the query's pose as positional
    encoding added to keys and values (shared by the map attention and the global LiDAR attention).

    forward(q (B, Q, G, d), frame (B, Q, 3), tokens (B, M, d_tokens), token_pose (B, M, 3) or (B, M, 2)
    [no heading], token_valid (B, M), index (B, Q, K) or None [all M tokens], index_valid (B, Q, K) or None)
    -> (B, Q, G, d). The G queries of one group share the frame `frame` and the same keys (e.g. the F modes of
    an object at t = 0).
    """

    def __init__(self, d: int, d_tokens: int, heads: int, dropout: float = 0.0,
                 length_scale: float = RELATIVE_SCALE) -> None:
        super().__init__()
        self.length_scale = length_scale
        self.token_proj = nn.Linear(d_tokens, d)
        self.pos = PoseEncoding(d)
        self.attn = MultiHeadAttention(d, heads, dropout=dropout)

    def forward(self, q: torch.Tensor, frame: torch.Tensor, tokens: torch.Tensor, token_pose: torch.Tensor,
                token_valid: torch.Tensor, index: torch.Tensor | None = None,
                index_valid: torch.Tensor | None = None) -> torch.Tensor:
        B, Qn = q.shape[:2]
        t = self.token_proj(tokens)                                                 # (B, M, d)
        if index is None:                                                           # global: every token
            M = tokens.shape[1]
            t = t[:, None].expand(B, Qn, M, -1)                                     # (B, Q, M, d)
            pose = token_pose[:, None].expand(B, Qn, M, -1)                         # (B, Q, M, 2|3)
            valid = token_valid[:, None].expand(B, Qn, M)                           # (B, Q, M)
        else:
            t, pose = gather_tokens(t, index), gather_tokens(token_pose, index)     # (B, Q, K, d), (B, Q, K, .)
            valid = gather_tokens(token_valid, index) & index_valid                 # (B, Q, K)
        theta = pose[..., 2] if pose.shape[-1] == 3 else None
        rel = relative_pose_features(frame[:, :, None], pose[..., :2], theta, self.length_scale)  # (B, Q, K, 4)
        kv = t + self.pos(rel)                                                      # (B, Q, K, d)
        return self.attn(q, kv, kv, valid[:, :, None, :])                           # (B, Q, G, d)


class MapCrossAttention(nn.Module):
    """Eq. (1)-(2) around map cross-attention, for the time steps of `map_time_steps` only.

    forward(Q (B, N, F, T, d), poses (B, N, F, T, 3), map_tokens {"tokens": (B, M, d_map), "pose": (B, M, 3),
    "valid": (B, M)}) -> (B, N, F, T, d). `mode` is "knn" or "global".
    """

    def __init__(self, cfg: ModelConfig, mode: str = "knn") -> None:
        super().__init__()
        if mode not in ("knn", "global"):
            raise ValueError(f"MapCrossAttention: mode must be 'knn' or 'global', got {mode!r}")
        self.mode, self.k = mode, cfg.map_neighbours
        self.cross = RelativeCrossAttention(cfg.d, cfg.map.width, cfg.heads, cfg.dropout)
        self.residual = AttentionResidual(cfg.d, cfg.ffn_mult, cfg.dropout)

    def forward(self, Q: torch.Tensor, poses: torch.Tensor, map_tokens: dict[str, torch.Tensor]) -> torch.Tensor:
        tokens, token_pose, token_valid = map_tokens["tokens"], map_tokens["pose"], map_tokens["valid"]
        if tokens.dim() != 3 or token_pose.shape != (*tokens.shape[:2], 3) or token_valid.shape != tokens.shape[:2]:
            raise ValueError(f"MapCrossAttention: map tokens must be tokens (B, M, d), pose (B, M, 3), valid (B, M); "
                             f"got {tuple(tokens.shape)}, {tuple(token_pose.shape)}, {tuple(token_valid.shape)}")
        B, N, F_, T, d = Q.shape
        steps = map_time_steps(T)
        steps_t = torch.tensor(steps, device=Q.device)
        q = Q.index_select(3, steps_t)                                              # (B, N, F, S, d)
        frame = poses.index_select(3, steps_t).reshape(B, -1, 3)                    # (B, N*F*S, 3)
        index = index_valid = None
        if self.mode == "knn":
            index, index_valid = knn_indices(frame[..., :2], token_pose[..., :2], token_valid, self.k)
        update = self.cross(q.reshape(B, -1, 1, d), frame, tokens, token_pose, token_valid,
                            index, index_valid)                                     # (B, N*F*S, 1, d)
        new = self.residual(q, update.view(q.shape))                                # (B, N, F, S, d)
        return Q.index_copy(3, steps_t, new)                                        # (B, N, F, T, d)
