"""Checks of the exercises of notebook 02, the map encoder (paper §3.1 "Map encoder"; LaneGCN, GoRela).

Each `check_exercise_<n>` compares the learner's function with a computation of its own: the encoding's formula
on random poses and minidetra's `MapEncoder` run with the learner's encoding on a moved scene (exercise 1), a
boolean matrix power of the adjacency and scipy's shortest paths (exercise 2). A check that fails raises
AssertionError with what was expected, what came and a hint; it never prints the answer.
"""
from __future__ import annotations

import dataclasses
from typing import Callable
from unittest import mock

import numpy as np
import torch
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import shortest_path

from minidetra.config import MapEncoderConfig
from minidetra.exercises.nb00 import attempt, describe, require
from minidetra.map import PREDECESSOR, SUCCESSOR, MapEncoder, build_lane_graph, collate_lane_graphs
from minidetra.map.examples import rigid_transform_lanes

# --- exercise 1: the relative encoding without the receiver's rotation ------------------------------------------


def _plain(ps: torch.Tensor, pr: torch.Tensor, scale: float) -> torch.Tensor:
    """The reference: (dx, dy, distance) / scale in the ego frame, and cos, sin of the heading difference."""
    d = ps[:, :2] - pr[:, :2]
    dth = ps[:, 2] - pr[:, 2]
    return torch.cat([d / scale, d.norm(dim=1, keepdim=True) / scale, dth.cos()[:, None], dth.sin()[:, None]], 1)


def _token_shift(encoding: Callable, encoder: MapEncoder, scene: dict, cfg: MapEncoderConfig,
                 angle: float, shift: tuple[float, float]) -> float:
    """Max |token change| of `encoder` using `encoding` when the scene's lanes move rigidly (no cropping)."""
    whole = dataclasses.replace(cfg, node_radius=1e3)
    graphs = [build_lane_graph(scene, whole), build_lane_graph(rigid_transform_lanes(scene, angle, shift), whole)]
    with mock.patch("minidetra.map.encoder.relative_pose_encoding", encoding), torch.no_grad():
        before, after = (encoder(collate_lane_graphs([g]))["tokens"] for g in graphs)
    return float((after - before).abs().max())


def check_exercise_1(rel_pose_plain: Callable, scene: dict, cfg: MapEncoderConfig, encoder: MapEncoder) -> None:
    """Exercise 1: GoRela's encoding without the rotation into the receiver's frame.

    rel_pose_plain(ps (E, 3), pr (E, 3), scale) -> (E, 5): ((x_s - x_r) / scale, (y_s - y_r) / scale,
    |p_s - p_r| / scale, cos(theta_s - theta_r), sin(theta_s - theta_r)). References: that formula on random
    poses; then `encoder` run with it in place of `relative_pose_encoding` on the scene moved by a translation and
    by a rotation + translation (the invariances of the notebook's section 5).
    """
    g = torch.Generator().manual_seed(0)
    ps, pr = (torch.cat([torch.rand(20, 2, generator=g) * 60 - 30, torch.rand(20, 1, generator=g) * 6 - 3], 1)
              for _ in range(2))
    got = attempt(1, rel_pose_plain, ps, pr, cfg.node_spacing)
    expected = _plain(ps, pr, cfg.node_spacing)
    require(isinstance(got, torch.Tensor) and got.shape == expected.shape, 1,
            f"expected an encoding of shape {tuple(expected.shape)} (E, 5), got {describe(got)}",
            "stack the five features along dim 1, as rel_pose_inline does")
    wrong = [k for k in range(5) if not torch.allclose(got[:, k], expected[:, k], atol=1e-5, rtol=1e-5)]
    if wrong:
        hint = ("(dx, dy) are the plain difference p_s - p_r in the ego frame, not rotated by -theta_r"
                if wrong[0] < 2 else "keep the distance and the heading features of rel_pose_inline unchanged")
        require(False, 1, f"features {wrong} (of dx, dy, distance, cos, sin) differ from the plain encoding by up "
                          f"to {float((got - expected).abs().max()):.3g}", hint)
    moved = _token_shift(rel_pose_plain, encoder, scene, cfg, 0.0, (-35.0, 18.0))
    turned = _token_shift(rel_pose_plain, encoder, scene, cfg, 2.1, (-35.0, 18.0))
    require(moved < 1e-3, 1, f"a translation of the scene moves the tokens by up to {moved:.3g} with your "
                             f"encoding", "the encoding should depend on p_s - p_r only, not on p_s or p_r")
    require(turned > 0.1, 1, f"a rotation of the scene moves the tokens by only {turned:.3g}",
            "(dx, dy) should be the difference in the ego frame, which turns with the scene")
    print(f"exercise 1 passes: with your encoding a translation of the scene moves the tokens by {moved:.1e}, "
          f"a rotation by {turned:.2f}")


# --- exercise 2: dilated edges and the layers a message needs ---------------------------------------------------

def _adjacency(edges: np.ndarray, num_nodes: int) -> csr_matrix:
    return csr_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(num_nodes, num_nodes))


def _dilated(edges: np.ndarray, num_nodes: int, hops: int) -> set[tuple[int, int]]:
    """The reference: pairs (s, r) joined by a walk of exactly `hops` edges (the boolean power of A)."""
    A = _adjacency(edges, num_nodes)
    power = csr_matrix(np.eye(num_nodes))
    for _ in range(hops):
        power = ((power @ A) > 0).astype(float)
    s, r = power.nonzero()
    return set(zip(s.tolist(), r.tolist()))


def _layers(edge_sets: list[np.ndarray], num_nodes: int, sender: int) -> np.ndarray:
    """The reference: shortest unweighted paths from `sender` over the union of the edge sets (-1: never)."""
    union = np.concatenate([np.asarray(e).reshape(-1, 2) for e in edge_sets])
    dist = shortest_path(_adjacency(union, num_nodes), directed=True, unweighted=True, indices=sender)
    return np.where(np.isinf(dist), -1, dist).astype(np.int64)


def _edges_of(graph: dict, edge_type: int) -> np.ndarray:
    return np.asarray(graph["edge_index"])[np.asarray(graph["edge_type"]) == edge_type]


def check_exercise_2(dilated: Callable, layers_needed: Callable, graph: dict) -> None:
    """Exercise 2: LaneGCN's dilated edges, and how many layers a message needs to travel.

    dilated(edges (E, 2) senders -> receivers, hops) -> (E', 2) ints: every pair (s, r), once, such that r is
    reached from s by following exactly `hops` edges. layers_needed(edge_sets [(E_t, 2)], num_nodes, sender) ->
    (num_nodes,) ints: after how many message-passing layers each node has heard from `sender` over the union of
    the edge sets (0 for the sender, -1 never). References: the boolean `hops`-th power of the adjacency matrix
    and scipy's unweighted shortest paths, on two hand-made graphs and on `graph`'s successor and predecessor
    edges.
    """
    num_nodes = len(graph["node_pose"])
    chain, branch = np.array([[0, 1], [1, 2], [2, 3], [3, 4]]), np.array([[0, 1], [1, 2], [1, 3], [3, 4]])
    cases = [("the chain 0 -> 1 -> 2 -> 3 -> 4", chain, 5, 2), ("a branching graph", branch, 5, 2),
             ("the chain", chain, 5, 5), ("the lane graph's predecessor edges", _edges_of(graph, PREDECESSOR),
                                          num_nodes, 4),
             ("the lane graph's successor edges", _edges_of(graph, SUCCESSOR), num_nodes, 10)]
    for name, edges, n, hops in cases:
        got = attempt(2, dilated, edges, hops)
        got = np.asarray(got).reshape(-1, 2) if hasattr(got, "__len__") else got
        require(isinstance(got, np.ndarray) and got.ndim == 2, 2,
                f"dilated should return (E', 2) pairs, got {describe(got)}", "np.array of [sender, receiver] rows")
        pairs, expected = set(map(tuple, got.tolist())), _dilated(edges, n, hops)
        require(len(pairs) == len(got), 2, f"{name}, {hops} hops: {len(got) - len(pairs)} pairs come twice",
                "two walks can join the same pair (s, r): keep each pair once (np.unique(..., axis=0))")
        if pairs != expected:
            shown = f"{sorted(expected)}" if len(expected) <= 6 else f"{len(expected)} pairs"
            require(False, 2, f"{name}, {hops} hops: expected {shown}, got "
                              f"{sorted(pairs) if len(pairs) <= 6 else f'{len(pairs)} pairs'} "
                              f"({len(pairs - expected)} not expected, {len(expected - pairs)} missing)",
                    "r belongs to s when a walk of exactly `hops` edges leads from s to r: compose the edge "
                    "relation with itself `hops` times (a boolean matrix power of the adjacency)")
    pred = _edges_of(graph, PREDECESSOR)
    far = np.array(sorted(_dilated(pred, num_nodes, 10)))
    sets = {"predecessor edges": [pred],
            "predecessor + 2- and 4-hop edges": [pred] + [np.array(sorted(_dilated(pred, num_nodes, k)))
                                                          for k in (2, 4)]}
    senders = [0, 3] + ([int(far[0, 0]), int(far[len(far) // 2, 0])] if len(far) else [])
    for name, edge_sets in sets.items():
        for sender in senders:
            got = attempt(2, layers_needed, edge_sets, num_nodes, sender)
            expected = _layers(edge_sets, num_nodes, sender)
            require(hasattr(got, "__len__") and len(got) == num_nodes, 2,
                    f"layers_needed should give one count per node ({num_nodes}), got {describe(got)}",
                    "an array of num_nodes ints, -1 for nodes that never hear from the sender")
            got = np.asarray(got)
            if not np.array_equal(got, expected):
                wrong = np.flatnonzero(got != expected)
                k = int(wrong[0])
                require(False, 2, f"{name}, sender {sender}: node {k} hears from it after {int(expected[k])} "
                                  f"layers, you say {int(got[k])} ({len(wrong)} nodes differ)",
                        "a breadth-first search from the sender over all edge sets together: one layer moves "
                        "a message one edge, from sender to receiver; 0 for the sender, -1 if never")
    print("exercise 2 passes: your dilated edges equal a boolean matrix power and your layer counts a "
          "shortest-path search")
