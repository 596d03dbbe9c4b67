"""The map encoder: a LaneGCN-style graph network with GoRela pairwise relative positional encodings.

Paper §3.1 "Map encoder" and supplementary §A "Map Encoder": DeTra encodes the lane graph with the graph neural
network of GoRela (Cui et al. 2022), a LaneGCN (Liang et al. 2020) whose messages carry pair-wise relative
geometry, and uses every node embedding as a map token (with the node's pose, for k-nearest map attention).

One layer, for receiver node r with embedding h_r and incoming edges (s -> r) of type t:

    m_{s->r} = MLP_t([h_s, e_{s->r}])                  one message MLP per edge type (LaneGCN)
    a_r      = W_self h_r + sum_{(s -> r)} m_{s->r}    sum aggregation at the receiver
    h_r     <- ReLU(h_r + LN(W_out ReLU(LN(a_r))))     residual update

where e_{s->r} is the pose of the sender expressed in the receiver's frame (GoRela):

    (dx, dy) = R(-theta_r) (p_s - p_r),   e = (dx / l, dy / l, |p_s - p_r| / l, cos(theta_s - theta_r),
                                                sin(theta_s - theta_r)),   l = node spacing (3 m).

Node features are viewpoint-invariant and e only depends on relative poses, so rotating and translating the
whole scene leaves every embedding unchanged (tests check this to float tolerance).

Differences from the paper
  * The number of layers and the width come from `MapEncoderConfig` (tiny: 3 layers of 64; paper: 4 of 128;
    the paper does not state the layer count). LaneGCN's dilated successor/predecessor edges are not used.
  * The relative encoding is fed raw (scaled by the node spacing) into the message MLP instead of through a
    separate positional-encoding MLP; the first linear layer of each message MLP plays that role.
"""
from __future__ import annotations

import torch
from torch import nn

from minidetra.config import MapEncoderConfig
from minidetra.map.lane_graph import EDGE_TYPE_NAMES, FEATURE_SCALE, NUM_NODE_FEATURES

PE_DIM = 5  # (dx, dy, distance, cos dtheta, sin dtheta)
EdgeGroup = tuple[torch.Tensor, torch.Tensor, torch.Tensor]  # senders (E_t,), receivers (E_t,), pe (E_t, 5)


def relative_pose_encoding(sender_pose: torch.Tensor, receiver_pose: torch.Tensor,
                           length_scale: float = 1.0) -> torch.Tensor:
    """Pose of each sender in its receiver's frame: (..., 3) x 2 poses (x, y, heading) -> (..., 5).

    Output (dx, dy, distance) / length_scale with (dx, dy) along and to the left of the receiver's heading, and
    (cos, sin) of the sender's heading minus the receiver's.
    """
    d = sender_pose[..., :2] - receiver_pose[..., :2]                         # (..., 2)
    c, s = torch.cos(receiver_pose[..., 2]), torch.sin(receiver_pose[..., 2])
    dx = c * d[..., 0] + s * d[..., 1]                                         # along the receiver heading
    dy = -s * d[..., 0] + c * d[..., 1]                                        # to the receiver's left
    dist = torch.sqrt(dx * dx + dy * dy + 1e-12)     # eps keeps the gradient finite for coincident nodes
    dth = sender_pose[..., 2] - receiver_pose[..., 2]
    return torch.stack([dx / length_scale, dy / length_scale, dist / length_scale,
                        torch.cos(dth), torch.sin(dth)], dim=-1)              # (..., 5)


def _mlp(d_in: int, d: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d_in, d), nn.LayerNorm(d), nn.ReLU(), nn.Linear(d, d))


class MapGraphLayer(nn.Module):
    """One LaneGCN-style message-passing layer with a separate message MLP per edge type."""

    def __init__(self, d: int, num_edge_types: int = len(EDGE_TYPE_NAMES)):
        super().__init__()
        self.message = nn.ModuleList([_mlp(d + PE_DIM, d) for _ in range(num_edge_types)])
        self.self_proj = nn.Linear(d, d)
        self.norm1 = nn.LayerNorm(d)
        self.out = nn.Linear(d, d)
        self.norm2 = nn.LayerNorm(d)

    def forward(self, h: torch.Tensor, edges: list[EdgeGroup]) -> torch.Tensor:
        """h: (M', d) embeddings of all nodes of the batch (flattened). edges[t] = (senders, receivers, pe)
        of edge type t, indices into h. Returns the updated (M', d)."""
        agg = self.self_proj(h)                                                # (M', d)
        for mlp, (snd, rcv, pe) in zip(self.message, edges):
            if snd.numel() == 0:
                continue
            msg = mlp(torch.cat([h[snd], pe], dim=-1))                         # (E_t, d)
            agg = agg.index_add(0, rcv, msg)                                   # sum at the receivers
        y = self.norm2(self.out(torch.relu(self.norm1(agg))))                  # (M', d)
        return torch.relu(h + y)


class MapEncoder(nn.Module):
    """Lane graph -> map tokens with poses.

    forward(lane_graph) takes the dict of `collate_lane_graphs`: node_features (B, M, Fm), node_pose (B, M, 3),
    node_valid (B, M), edge_index (B, E, 2) (sender, receiver) indices into the same scene, edge_type (B, E),
    edge_valid (B, E). Returns {"tokens": (B, M, d) (zero at padded nodes), "pose": (B, M, 3) (x, y, heading in
    the ego frame, m / rad), "valid": (B, M) bool}. Padded nodes and edges never change real tokens.
    """

    def __init__(self, cfg: MapEncoderConfig):
        super().__init__()
        self.cfg = cfg
        d = cfg.width
        self.register_buffer("feature_scale", torch.as_tensor(FEATURE_SCALE), persistent=False)
        self.embed = _mlp(NUM_NODE_FEATURES, d)
        self.layers = nn.ModuleList([MapGraphLayer(d) for _ in range(cfg.num_layers)])

    def forward(self, lane_graph: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        feats, pose = lane_graph["node_features"], lane_graph["node_pose"]
        node_valid, edge_valid = lane_graph["node_valid"], lane_graph["edge_valid"]
        edge_index, edge_type = lane_graph["edge_index"], lane_graph["edge_type"]
        if feats.ndim != 3 or feats.shape[-1] != NUM_NODE_FEATURES:
            raise ValueError(f"MapEncoder: node_features must be (B, M, {NUM_NODE_FEATURES}), got "
                             f"{tuple(feats.shape)}")
        B, M, _ = feats.shape
        if pose.shape != (B, M, 3) or node_valid.shape != (B, M) or edge_index.shape[:2] != edge_valid.shape \
                or edge_index.shape[-1] != 2 or edge_type.shape != edge_valid.shape or edge_valid.shape[0] != B:
            raise ValueError("MapEncoder: lane_graph shapes disagree (see collate_lane_graphs)")

        # 1) embed the invariant node features
        h = self.embed(feats / self.feature_scale).reshape(B * M, -1)          # (B*M, d)

        # 2) flatten the batch: node m of scene b becomes b*M + m; keep only real edges
        offset = (torch.arange(B, device=feats.device) * M)[:, None]           # (B, 1)
        snd = (edge_index[..., 0] + offset)[edge_valid]                        # (E',)
        rcv = (edge_index[..., 1] + offset)[edge_valid]                        # (E',)
        etype = edge_type[edge_valid]                                          # (E',)
        flat_valid = node_valid.reshape(-1)
        if snd.numel() and (edge_index[edge_valid].min() < 0 or edge_index[edge_valid].max() >= M
                            or not bool(flat_valid[snd].all() and flat_valid[rcv].all())):
            raise ValueError("MapEncoder: a valid edge points at a padded or missing node")

        # 3) GoRela relative pose of each sender in its receiver's frame, computed once for all layers
        flat_pose = pose.reshape(B * M, 3)
        pe = relative_pose_encoding(flat_pose[snd], flat_pose[rcv], self.cfg.node_spacing)  # (E', 5)
        groups = [(snd[etype == t], rcv[etype == t], pe[etype == t]) for t in range(len(EDGE_TYPE_NAMES))]

        # 4) message passing
        for layer in self.layers:
            h = layer(h, groups)                                               # (B*M, d)
        tokens = h.reshape(B, M, -1) * node_valid[..., None]                   # (B, M, d)
        return {"tokens": tokens, "pose": pose, "valid": node_valid}
