"""Checks of the exercises of notebook 06, local cross-attention (paper §3.2, "LiDAR / Map cross-attention").

Each `check_exercise_<n>` runs the learner's function on inputs of its own (random queries, poses and map tokens,
seeded) and compares it with an independent computation: minidetra's own layer on a one-step query volume
(exercise 1), minidetra's `sampling` at heading 0 (exercise 2), a brute-force loop (exercise 3). A check that
fails raises AssertionError with what was expected, what came, and a hint; it never prints the answer.
"""
from __future__ import annotations

import math
from typing import Callable

import torch

from minidetra.config import ModelConfig
from minidetra.exercises.nb00 import attempt, describe
from minidetra.model.lidar_attention import LEVELS, LidarDeformableAttention
from minidetra.model.map_attention import MapCrossAttention


def _inputs(cfg: ModelConfig, seed: int = 0, B: int = 2, N: int = 3) -> tuple[torch.Tensor, torch.Tensor, dict]:
    """A random query volume (B, N, F, T, d), poses (B, N, F, T, 3) and map tokens, scene 1 padded to 5 tokens."""
    g = torch.Generator().manual_seed(seed)
    F, T, d, M = cfg.num_modes, cfg.T, cfg.d, 12
    Q = torch.randn(B, N, F, T, d, generator=g)
    poses = torch.cat([torch.rand(B, N, F, T, 2, generator=g) * 30 - 15,
                       torch.rand(B, N, F, T, 1, generator=g) * 2 * math.pi - math.pi], -1)
    valid = torch.ones(B, M, dtype=torch.bool)
    valid[1, 5:] = False                                                    # padded map tokens
    tokens = {"tokens": torch.randn(B, M, cfg.map.width, generator=g),
              "pose": torch.cat([torch.rand(B, M, 2, generator=g) * 30 - 15,
                                 torch.rand(B, M, 1, generator=g) * 2 * math.pi - math.pi], -1),
              "valid": valid}
    return Q, poses, tokens


def check_exercise_1(map_attention_every_step: Callable, cfg: ModelConfig) -> None:
    """Exercise 1: map attention at every time step.

    map_attention_every_step(layer, Q (B, N, F, T, d), poses (B, N, F, T, 3), map_tokens) -> (B, N, F, T, d).
    Reference: each step t alone through minidetra's `MapCrossAttention` (a one-step volume attends at its only
    step, since map_time_steps(1) == [0]); the update of a step depends on that step's queries and poses only.
    """
    torch.manual_seed(0)
    layer = MapCrossAttention(cfg, "knn").eval()
    Q, poses, tokens = _inputs(cfg)
    with torch.no_grad():
        got = attempt(1, map_attention_every_step, layer, Q, poses, tokens)
    assert isinstance(got, torch.Tensor) and got.shape == Q.shape, \
        f"exercise 1: expected a tensor of shape {tuple(Q.shape)} (B, N, F, T, d), got " \
        f"{describe(got)}"
    with torch.no_grad():
        ref = torch.cat([layer(Q[:, :, :, t:t + 1], poses[:, :, :, t:t + 1], tokens) for t in range(cfg.T)], 3)
    wrong = [t for t in range(cfg.T) if not torch.allclose(got[:, :, :, t], ref[:, :, :, t], atol=1e-5, rtol=1e-5)]
    unchanged = [t for t in wrong if torch.equal(got[:, :, :, t], Q[:, :, :, t])]
    assert not unchanged, \
        f"exercise 1: time steps {unchanged} come out unchanged; every step should attend to the map. Hint: " \
        f"the layer chooses its steps with map_time_steps(T); write the body of MapCrossAttention.forward with " \
        f"all T steps instead"
    assert not wrong, \
        f"exercise 1: at time steps {wrong} the output differs from minidetra's layer applied to that step alone " \
        f"(largest difference {float((got - ref).abs().max()):.2e}). Hint: each step's queries attend to the " \
        f"k map tokens nearest to that step's own pose, in that pose's frame, then pass the residual and FFN"
    N, F, k = Q.shape[1], Q.shape[2], cfg.map_neighbours
    print(f"exercise 1 passes: every time step reads the map. Per object: {F} modes x {cfg.T} steps x k = {k} "
          f"-> {F * cfg.T * k} (query, token) pairs, instead of {F * 3 * k} at the 3 map time steps")


def check_exercise_2(sampling_in_cells: Callable, cfg: ModelConfig) -> None:
    """Exercise 2: Deformable DETR's offsets, in cells of each level along the ego axes.

    sampling_in_cells(layer, q (B, Q, d), frame (B, Q, 3), level_shapes [(H_l, W_l)], roi_half) ->
    xy (B, Q, heads, levels, points, 2) in metres. Reference: minidetra's `layer.sampling` at heading 0 gives
    the raw offsets o (they are not rotated there); the exercise's points are xy_0 + o * (2 R / W_l).
    """
    torch.manual_seed(0)
    layer = LidarDeformableAttention(cfg).eval()
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        layer.sampling_offsets.weight.copy_(0.05 * torch.randn(layer.sampling_offsets.weight.shape, generator=g))
    R, side = cfg.lidar.roi_half, cfg.lidar.grid_size // 4                     # the L/4 map: side x side cells
    level_shapes = [(side // 2 ** l, side // 2 ** l) for l in range(LEVELS)]
    q = torch.randn(1, 1, cfg.d, generator=g).expand(1, 5, cfg.d)            # one query for five objects
    frame = torch.cat([torch.rand(1, 5, 2, generator=g) * 20 - 10,
                       torch.tensor([[0.0, 0.7, -1.9, 2.8, math.pi / 2]])[..., None]], -1)   # varied headings
    with torch.no_grad():
        got = attempt(2, sampling_in_cells, layer, q, frame, level_shapes, R)
    with torch.no_grad():
        flat = torch.cat([frame[..., :2], torch.zeros_like(frame[..., 2:])], -1)
        xy0, _ = layer.sampling(q, flat)                                        # heading 0: centre + o, metres
        metres_object_frame, _ = layer.sampling(q, frame)                       # minidetra's convention
    offsets = xy0 - frame[:, :, None, None, None, :2]                           # (B, Q, heads, levels, points, 2)
    cell = torch.tensor([2 * R / w for _, w in level_shapes])                   # (levels,) metres per cell
    ref = frame[:, :, None, None, None, :2] + offsets * cell[:, None, None]
    assert isinstance(got, torch.Tensor) and got.shape == ref.shape, \
        f"exercise 2: expected xy of shape {tuple(ref.shape)} (B, Q, heads, levels, points, 2), got " \
        f"{describe(got)}"
    if torch.allclose(got, metres_object_frame, atol=1e-5):
        raise AssertionError("exercise 2: these are minidetra's points (offsets in metres, rotated by the heading). "
                             "Hint: read the offsets as cells of each level, along the ego axes")
    rel = got - frame[:, :, None, None, None, :2]
    turns = [i for i in range(1, 5) if not torch.allclose(rel[0, i], rel[0, 0], atol=1e-4)]
    assert not turns, \
        f"exercise 2: the same query gives a different pattern around objects {turns} than around object 0, " \
        f"which has another heading. Hint: in Deformable DETR's convention the offsets live in the image (ego) " \
        f"frame: do not rotate them by the heading"
    off = [l for l in range(LEVELS) if not torch.allclose(got[..., l, :, :], ref[..., l, :, :], atol=1e-4, rtol=1e-4)]
    assert not off, \
        f"exercise 2: the points of levels {off} are off by up to {float((got - ref).abs().max()):.3f} m. Hint: " \
        f"an offset of 1 is one cell of its own level, 2 R / W_l metres " \
        f"({', '.join(f'{float(c):.1f}' for c in cell)} m for the levels here)"
    print("exercise 2 passes: offsets in cells of each level, along the ego axes (Deformable DETR's convention)")


def check_exercise_3(kth_nearest_distance: Callable) -> None:
    """Exercise 3: the distance to the k-th nearest valid map token.

    kth_nearest_distance(query_xy (B, Q, 2), token_xy (B, M, 2), token_valid (B, M), k) -> (B, Q) metres, inf
    where a scene has fewer than k valid tokens. Reference: a plain loop over the valid tokens of each query.
    """
    g = torch.Generator().manual_seed(2)
    query_xy = torch.rand(2, 7, 2, generator=g, dtype=torch.float64) * 40 - 20
    token_xy = torch.rand(2, 9, 2, generator=g, dtype=torch.float64) * 40 - 20
    token_valid = torch.ones(2, 9, dtype=torch.bool)
    token_valid[0, [1, 4]] = False                                          # padding inside scene 0
    token_valid[1, 3:] = False                                              # scene 1: only 3 valid tokens
    for k in (1, 4):
        with torch.no_grad():
            got = attempt(3, kth_nearest_distance, query_xy, token_xy, token_valid, k)
        ref = torch.full((2, 7), math.inf, dtype=torch.float64)
        for b in range(2):
            for q in range(7):
                d = sorted(math.dist(query_xy[b, q].tolist(), token_xy[b, m].tolist())
                           for m in range(9) if token_valid[b, m])
                if len(d) >= k:
                    ref[b, q] = d[k - 1]
        assert isinstance(got, torch.Tensor) and got.shape == ref.shape, \
            f"exercise 3: expected distances of shape {tuple(ref.shape)} (B, Q), got " \
            f"{describe(got)}"
        got = got.double()
        if torch.equal(torch.isinf(got), torch.isinf(ref)) and \
                torch.allclose(got[~torch.isinf(ref)], ref[~torch.isinf(ref)] ** 2, rtol=1e-4):
            raise AssertionError(f"exercise 3 (k = {k}): these are squared distances; the exercise asks for metres")
        assert torch.equal(torch.isinf(got), torch.isinf(ref)), \
            f"exercise 3 (k = {k}): expected inf exactly where a scene has fewer than k valid tokens " \
            f"({int(torch.isinf(ref).sum())} queries), got inf for {int(torch.isinf(got).sum())}. Hint: padded " \
            f"tokens (valid = False) are not map tokens; give them an infinite distance before sorting"
        finite = ~torch.isinf(ref)
        assert torch.allclose(got[finite], ref[finite], rtol=1e-4, atol=1e-4), \
            f"exercise 3 (k = {k}): distances differ from a brute-force loop by up to " \
            f"{float((got[finite] - ref[finite]).abs().max()):.3f} m. Hint: the k-th nearest, counted from 1 " \
            f"(k = 1 is the nearest), among the valid tokens of the query's own scene"
    print("exercise 3 passes: the distance to the k-th nearest valid map token, inf where there are fewer")
