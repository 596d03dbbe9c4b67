"""The lane graph: HD-map lanes -> nodes every 3 m along centrelines, joined by four kinds of edges.

Paper §3.1 "Map encoder" and supplementary §A "Map Encoder": lane centrelines are cut into segments of 3 m,
every segment centre becomes a node with the segment's length, heading, curvature, width, speed limit and
left/right boundary distances and types, and nodes are connected by the map's topology: successors,
predecessors, left neighbours and right neighbours (LaneGCN, Liang et al. 2020).

Edge convention: an edge `(s, r)` of type t says "node r is the t of node s", and messages flow from s to r.
  * SUCCESSOR   (s, r): r follows s (k -> k+1 inside a lane; the last node of lane i -> the first node of every
    lane j with (i, j) in `lane_successors`).
  * PREDECESSOR (s, r): r precedes s -- exactly the successor edges reversed.
  * LEFT        (s, r): r is the nearest node of the left neighbour lane of s's lane.
  * RIGHT       (s, r): r is the nearest node of the right neighbour lane -- exactly the left edges reversed,
    so left and right are mutual.

Viewpoint invariance (GoRela, Cui et al. 2022): `node_features` hold only quantities that do not change when
the whole scene is rotated or translated (lengths, curvature, widths, types, flags). The absolute pose of a node
lives in `node_pose`; the encoder only ever uses poses *relative* to each other.

Differences from the paper
  * The toy world has no separate boundary polylines, so the left/right boundary distances are half the lane
    width; boundary types come from `lane_boundary`.
  * Heading is not a node feature (it is not viewpoint-invariant); it enters the network through the relative
    pose encodings of `minidetra.map.encoder`.
  * Nodes farther than `cfg.node_radius` from the ego (a disc, so a rotation about the ego keeps the same nodes)
    are dropped together with their edges. LaneGCN's dilated (multi-hop) successor edges are not used.
"""
from __future__ import annotations

import math

import numpy as np
import torch

from minidetra import libm
from minidetra.config import MapEncoderConfig

SUCCESSOR, PREDECESSOR, LEFT, RIGHT = 0, 1, 2, 3
EDGE_TYPE_NAMES = ("successor", "predecessor", "left", "right")
NUM_BOUNDARY_TYPES = 4  # minidetra.data.schema.BOUNDARY_NAMES: none, dashed, solid, curb

FEATURE_NAMES = (
    "length", "curvature", "width", "left_boundary_dist", "right_boundary_dist",
    *[f"left_boundary_{n}" for n in ("none", "dashed", "solid", "curb")],
    *[f"right_boundary_{n}" for n in ("none", "dashed", "solid", "curb")],
    "speed_limit", "intersection", "has_left_lane", "has_right_lane",
)
NUM_NODE_FEATURES = len(FEATURE_NAMES)  # Fm = 17
# Typical magnitude of each feature (m, 1/m, m/s, flags); the encoder divides by it so that inputs are O(1).
FEATURE_SCALE = np.array([3.0, 0.1, 3.5, 2.0, 2.0] + [1.0] * 8 + [10.0, 1.0, 1.0, 1.0], dtype=np.float32)

LANE_KEYS = ("lane_points", "lane_offsets", "lane_width", "lane_boundary", "lane_speed_limit",
             "lane_intersection", "lane_successors", "lane_left", "lane_right")


def _check_lanes(scene: dict) -> int:
    """Validate the lane arrays of a scene (schema of `minidetra.data.schema`); return the number of lanes."""
    missing = [k for k in LANE_KEYS if k not in scene]
    if missing:
        raise ValueError(f"build_lane_graph: scene lacks lane arrays {missing}")
    pts, off = np.asarray(scene["lane_points"]), np.asarray(scene["lane_offsets"])
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ValueError(f"build_lane_graph: lane_points must be (S, 2), got {pts.shape}")
    if off.ndim != 1 or off.size < 1 or off[0] != 0 or off[-1] != len(pts) or np.any(np.diff(off) < 2):
        raise ValueError("build_lane_graph: lane_offsets must start at 0, end at len(lane_points) and give "
                         "every lane >= 2 points")
    n_lanes = off.size - 1
    for k in ("lane_width", "lane_speed_limit", "lane_intersection", "lane_left", "lane_right"):
        if np.asarray(scene[k]).shape != (n_lanes,):
            raise ValueError(f"build_lane_graph: {k} must have shape ({n_lanes},), got {np.shape(scene[k])}")
    if np.asarray(scene["lane_boundary"]).shape != (n_lanes, 2):
        raise ValueError(f"build_lane_graph: lane_boundary must be ({n_lanes}, 2)")
    boundary = np.asarray(scene["lane_boundary"])
    if boundary.size and (boundary.min() < 0 or boundary.max() >= NUM_BOUNDARY_TYPES):
        raise ValueError(f"build_lane_graph: lane_boundary types must be in 0..{NUM_BOUNDARY_TYPES - 1}")
    for k in ("lane_left", "lane_right"):
        nb = np.asarray(scene[k])
        if nb.size and (nb.min() < -1 or nb.max() >= n_lanes):
            raise ValueError(f"build_lane_graph: {k} must be -1 or a lane index < {n_lanes}")
    succ = np.asarray(scene["lane_successors"]).reshape(-1, 2)
    if succ.size and (succ.min() < 0 or succ.max() >= n_lanes):
        raise ValueError("build_lane_graph: lane_successors refers to a lane that does not exist")
    return n_lanes


def resample_lane(points: np.ndarray, spacing: float) -> dict[str, np.ndarray]:
    """Cut one centreline polyline into segments of `spacing` metres by arc length (the last may be shorter).

    points: (S, 2) centreline in driving direction (m). Returns, per segment k (n = ceil(length / spacing)):
    `centre (n, 2)` the point at the segment's middle arc length, `start`/`end (n, 2)`, `length (n,)` (m),
    `arclength (n,)` of the centre (m), `heading (n,)` of the chord start -> end (rad), `curvature (n,)` the
    signed curvature (1/m, > 0 turning left) of the circle through the start, middle and end of a window of one
    spacing centred on the node (shifted to stay inside the lane).
    """
    pts = np.asarray(points, dtype=np.float64)
    step = np.hypot(*np.diff(pts, axis=0).T)                               # (S-1,)
    pts = pts[np.concatenate([[True], step > 1e-9])]                        # drop repeated points
    cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(pts, axis=0).T))])  # (S,) arc length
    total = cum[-1]
    if total <= 1e-6:
        raise ValueError("resample_lane: lane has zero length")
    n = max(1, math.ceil(total / spacing - 1e-6))
    s0 = np.arange(n) * spacing                                             # (n,) segment starts
    s1 = np.minimum(s0 + spacing, total)                                    # (n,) segment ends
    sm = 0.5 * (s0 + s1)

    def at(s: np.ndarray) -> np.ndarray:                                    # point at arc length s
        return np.stack([np.interp(s, cum, pts[:, 0]), np.interp(s, cum, pts[:, 1])], axis=-1)

    p0, pm, p1 = at(s0), at(sm), at(s1)                                     # (n, 2) each
    chord = p1 - p0
    # curvature over a window of one spacing centred on the node, shifted to stay inside the lane (a short last
    # segment alone would divide float noise by tiny distances)
    w0 = np.clip(sm - 0.5 * spacing, 0.0, max(total - spacing, 0.0))
    w1 = np.minimum(w0 + spacing, total)
    q0, qm, q1 = at(w0), at(0.5 * (w0 + w1)), at(w1)
    a, b = qm - q0, q1 - qm
    cross = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    denom = np.hypot(*a.T) * np.hypot(*b.T) * np.hypot(*(q1 - q0).T)
    curvature = np.where(denom > 1e-9, 2.0 * cross / np.maximum(denom, 1e-12), 0.0)   # Menger curvature
    return {"centre": pm, "start": p0, "end": p1, "length": s1 - s0, "arclength": sm,
            "heading": libm.arctan2(chord[:, 1], chord[:, 0]), "curvature": curvature}


def _nearest_pairs(src: np.ndarray, dst: np.ndarray, pos: np.ndarray) -> np.ndarray:
    """(len(src), 2) pairs (u, nearest v in dst) by Euclidean distance of node positions. Near-ties (within
    1 mm) go to the first candidate, so float noise from rotating the scene cannot flip the choice."""
    d = np.linalg.norm(pos[src][:, None, :] - pos[dst][None, :, :], axis=-1)  # (|src|, |dst|)
    near = d <= d.min(axis=1, keepdims=True) + 1e-3
    return np.stack([src, dst[near.argmax(axis=1)]], axis=1)


def build_lane_graph(scene: dict, cfg: MapEncoderConfig) -> dict[str, np.ndarray]:
    """Build the lane graph of one scene (numpy arrays, ego frame of t = 0).

    scene: a scene dict with the lane arrays of `minidetra.data.schema` (`lane_points` CSR by `lane_offsets`,
    `lane_width`, `lane_boundary`, `lane_speed_limit`, `lane_intersection`, `lane_successors`, `lane_left`,
    `lane_right`). Returns
      node_features (M, Fm) float32  viewpoint-invariant features, columns named by FEATURE_NAMES
      node_pose     (M, 3)  float32  (x, y, heading) of each segment centre (m, rad)
      node_lane     (M,)    int64    index of the lane the node belongs to
      edge_index    (E, 2)  int64    (sender, receiver) node indices
      edge_type     (E,)    int64    SUCCESSOR, PREDECESSOR, LEFT or RIGHT
    Nodes farther than cfg.node_radius from the ego (the origin) are dropped with their edges.
    """
    n_lanes = _check_lanes(scene)
    if n_lanes == 0:
        return {"node_features": np.zeros((0, NUM_NODE_FEATURES), np.float32),
                "node_pose": np.zeros((0, 3), np.float32), "node_lane": np.zeros(0, np.int64),
                "edge_index": np.zeros((0, 2), np.int64), "edge_type": np.zeros(0, np.int64)}
    pts, off = np.asarray(scene["lane_points"]), np.asarray(scene["lane_offsets"])
    width = np.asarray(scene["lane_width"], dtype=np.float64)
    boundary = np.asarray(scene["lane_boundary"]).astype(np.int64)
    speed = np.asarray(scene["lane_speed_limit"], dtype=np.float64)
    inter = np.asarray(scene["lane_intersection"]).astype(np.float64)
    left, right = np.asarray(scene["lane_left"]).astype(np.int64), np.asarray(scene["lane_right"]).astype(np.int64)

    # 1) resample every lane into ~3 m segments; one node per segment
    segs = [resample_lane(pts[off[i]:off[i + 1]], cfg.node_spacing) for i in range(n_lanes)]
    counts = np.array([len(s["length"]) for s in segs], dtype=np.int64)
    first = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)     # (Ln,) first node of each lane
    last = first + counts - 1
    lane = np.repeat(np.arange(n_lanes), counts)                                # (M,)
    cat = {k: np.concatenate([s[k] for s in segs]) for k in ("centre", "length", "heading", "curvature")}
    pose = np.concatenate([cat["centre"], cat["heading"][:, None]], axis=1)    # (M, 3)

    # 2) invariant node features
    onehot = np.eye(NUM_BOUNDARY_TYPES)
    feats = np.concatenate([
        cat["length"][:, None], cat["curvature"][:, None], width[lane, None],
        0.5 * width[lane, None], 0.5 * width[lane, None],
        onehot[boundary[lane, 0]], onehot[boundary[lane, 1]],
        speed[lane, None], inter[lane, None], (left[lane] >= 0)[:, None], (right[lane] >= 0)[:, None],
    ], axis=1).reshape(-1, NUM_NODE_FEATURES)                                  # (M, Fm)

    # 3) edges on the full graph
    within = np.flatnonzero(lane[1:] == lane[:-1])                             # node k -> k+1, same lane
    succ_pairs = [np.stack([within, within + 1], axis=1)]
    succ_lanes = np.asarray(scene["lane_successors"]).reshape(-1, 2).astype(np.int64)
    succ_pairs.append(np.stack([last[succ_lanes[:, 0]], first[succ_lanes[:, 1]]], axis=1))
    succ = np.concatenate(succ_pairs).reshape(-1, 2)
    lat = [np.zeros((0, 2), np.int64)]                       # (u, v): v is the left neighbour of u
    for i in range(n_lanes):
        nodes_i = np.arange(first[i], last[i] + 1)
        if left[i] >= 0:                                     # each node of i -> nearest node of its left lane
            j = left[i]
            lat.append(_nearest_pairs(nodes_i, np.arange(first[j], last[j] + 1), pose[:, :2]))
        if right[i] >= 0:                                    # seen from the right lane: (nearest u, node of i)
            j = right[i]
            lat.append(_nearest_pairs(nodes_i, np.arange(first[j], last[j] + 1), pose[:, :2])[:, ::-1])
    lat = np.concatenate(lat)
    per_type = [succ, succ[:, ::-1], lat, lat[:, ::-1]]
    per_type = [np.unique(e.reshape(-1, 2), axis=0) for e in per_type]        # sorted, no duplicates
    edges = np.concatenate(per_type).astype(np.int64).reshape(-1, 2)           # (E, 2)
    etype = np.concatenate([np.full(len(e), t, np.int64) for t, e in enumerate(per_type)])

    # 4) crop to a disc of radius node_radius around the ego and re-index
    keep = np.hypot(pose[:, 0], pose[:, 1]) <= cfg.node_radius                   # (M,)
    new_id = np.cumsum(keep) - 1
    ekeep = keep[edges[:, 0]] & keep[edges[:, 1]]                              # (E,)
    return {
        "node_features": feats[keep].astype(np.float32),
        "node_pose": pose[keep].astype(np.float32),
        "node_lane": lane[keep].astype(np.int64),
        "edge_index": new_id[edges[ekeep]].astype(np.int64).reshape(-1, 2),
        "edge_type": etype[ekeep].astype(np.int64),
    }


def collate_lane_graphs(graphs: list[dict]) -> dict[str, torch.Tensor]:
    """Pad a list of `build_lane_graph` outputs into batched tensors.

    Returns node_features (B, M, Fm) float32, node_pose (B, M, 3) float32, node_lane (B, M) int64 (-1 padded),
    node_valid (B, M) bool, edge_index (B, E, 2) int64 (indices into the same scene's nodes; 0 on padding),
    edge_type (B, E) int64, edge_valid (B, E) bool. M and E are the largest counts in the batch, at least 1
    so that downstream code never meets a zero-size dimension.
    """
    if not graphs:
        raise ValueError("collate_lane_graphs: empty list")
    B = len(graphs)
    M = max(1, max(len(g["node_pose"]) for g in graphs))
    E = max(1, max(len(g["edge_type"]) for g in graphs))
    out = {
        "node_features": torch.zeros(B, M, NUM_NODE_FEATURES),
        "node_pose": torch.zeros(B, M, 3),
        "node_lane": torch.full((B, M), -1, dtype=torch.int64),
        "node_valid": torch.zeros(B, M, dtype=torch.bool),
        "edge_index": torch.zeros(B, E, 2, dtype=torch.int64),
        "edge_type": torch.zeros(B, E, dtype=torch.int64),
        "edge_valid": torch.zeros(B, E, dtype=torch.bool),
    }
    for b, g in enumerate(graphs):
        m, e = len(g["node_pose"]), len(g["edge_type"])
        if g["node_features"].shape != (m, NUM_NODE_FEATURES):
            raise ValueError(f"collate_lane_graphs: graph {b} has node_features {g['node_features'].shape}, "
                             f"expected ({m}, {NUM_NODE_FEATURES})")
        out["node_features"][b, :m] = torch.as_tensor(g["node_features"], dtype=torch.float32)
        out["node_pose"][b, :m] = torch.as_tensor(g["node_pose"], dtype=torch.float32)
        out["node_lane"][b, :m] = torch.as_tensor(g["node_lane"], dtype=torch.int64)
        out["node_valid"][b, :m] = True
        out["edge_index"][b, :e] = torch.as_tensor(g["edge_index"], dtype=torch.int64).reshape(e, 2)
        out["edge_type"][b, :e] = torch.as_tensor(g["edge_type"], dtype=torch.int64)
        out["edge_valid"][b, :e] = True
    return out


class LaneGraphTransform:
    """Dataset transform `scene -> scene` that adds `scene["lane_graph"] = build_lane_graph(scene, cfg)`.

    The input dict is not modified; a shallow copy with the extra key is returned. `collate_scenes` batches the
    key with `collate_lane_graphs`.
    """

    def __init__(self, cfg: MapEncoderConfig):
        self.cfg = cfg

    def __call__(self, scene: dict) -> dict:
        return {**scene, "lane_graph": build_lane_graph(scene, self.cfg)}

    def __repr__(self) -> str:
        return f"LaneGraphTransform(node_spacing={self.cfg.node_spacing}, node_radius={self.cfg.node_radius})"
