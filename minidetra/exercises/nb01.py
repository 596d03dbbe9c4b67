"""Checks of the exercises of notebook 01, the LiDAR encoder (paper §3.1, supplementary §A.1).

Each `check_exercise_<n>` compares the learner's function with a computation of its own: a per-cell maximum by
`np.maximum.reduceat` and an invariance to duplicated points (exercise 1), the tokens of minidetra's
`LidarEncoder` built at several resolutions (exercise 2), `grid_sample` read one query, head and level at a time
(exercise 3). A check that fails raises AssertionError with what was expected, what came and a hint; it never
prints the answer.
"""
from __future__ import annotations

import dataclasses
from typing import Callable
from unittest import mock

import numpy as np
import torch
import torch.nn.functional as F

from minidetra.config import LidarEncoderConfig, paper
from minidetra.exercises.nb00 import attempt, describe, require
from minidetra.lidar import LidarEncoder

# --- exercise 1: max instead of sum ------------------------------------------------------------------------------


def _cell_max(feats: torch.Tensor, cell: torch.Tensor, num_cells: int) -> torch.Tensor:
    """The reference: (num_cells, C), each occupied cell the channel-wise max over its points, empty cells 0."""
    order = np.argsort(cell.numpy(), kind="stable")
    sorted_cells = cell.numpy()[order]
    starts = np.flatnonzero(np.r_[True, sorted_cells[1:] != sorted_cells[:-1]])
    grid = np.zeros((num_cells, feats.shape[1]), dtype=np.float32)
    grid[sorted_cells[starts]] = np.maximum.reduceat(feats.numpy()[order], starts, axis=0)
    return torch.from_numpy(grid)


def check_exercise_1(aggregate: Callable, agrees_with_sum, feats: torch.Tensor, cell: torch.Tensor,
                     num_cells: int) -> None:
    """Exercise 1: a cell's features as the max over its points, and which cells that leaves equal to the sum.

    aggregate(feats (P, C), cell (P,) long) -> (num_cells, C): the channel-wise max over the points of each cell,
    0 in empty cells. agrees_with_sum: (num_cells,) or (L, L) bool, True where the max equals the sum, written from
    the point count of each cell alone. References: `np.maximum.reduceat` over the points sorted by cell; the sum
    by `index_add_`; and an invariance: duplicating every point leaves the max unchanged.
    """
    with torch.no_grad():
        got = attempt(1, aggregate, feats, cell)
        expected = _cell_max(feats, cell, num_cells)
        summed = torch.zeros(num_cells, feats.shape[1]).index_add_(0, cell, feats)
    require(isinstance(got, torch.Tensor) and got.shape == expected.shape, 1,
            f"expected a grid of shape {tuple(expected.shape)} (L * L cells, C channels), got {describe(got)}",
            "start from torch.zeros(L * L, C) and reduce the points into it")
    if not torch.allclose(got, expected, atol=1e-5, rtol=1e-5):
        if torch.allclose(got, summed, atol=1e-5, rtol=1e-5):
            hint = "this is still the sum: use scatter_reduce_(..., reduce=\"amax\")"
        elif torch.allclose(got, expected.clamp_min(0), atol=1e-5, rtol=1e-5):
            hint = ("the zeros of the empty grid took part in the max, so negative features became 0: pass "
                    "include_self=False to scatter_reduce_")
        else:
            hint = "the max over the points of a cell, channel by channel; empty cells stay 0"
        bad = int(((got - expected).abs() > 1e-5).any(1).sum())
        require(False, 1, f"{bad} cells differ from the channel-wise max over their points (largest difference "
                          f"{float((got - expected).abs().max()):.3g})", hint)
    with torch.no_grad():
        twice = attempt(1, aggregate, torch.cat([feats, feats]), torch.cat([cell, cell]))
    require(torch.allclose(twice, got, atol=1e-6), 1,
            "with every point given twice the max should not change, but yours does",
            "the max of a cell must not depend on how many copies of a point it holds")
    require(agrees_with_sum is not Ellipsis, 1, "agrees_with_sum is still `...`",
            "write it from `count` alone: in which cells is the max of the points equal to their sum?")
    agrees = torch.as_tensor(agrees_with_sum)
    require(agrees.dtype == torch.bool and agrees.numel() == num_cells, 1,
            f"agrees_with_sum should be a bool mask of {num_cells} cells, got {describe(agrees)}",
            "compare `count` (L, L) with a number; flatten it if you like")
    actual = ((expected - summed).abs() <= 1e-5).all(1)                      # (num_cells,)
    wrong = int((agrees.flatten() != actual).sum())
    require(wrong == 0, 1, f"agrees_with_sum is wrong in {wrong} of {num_cells} cells",
            "a sum of several different feature vectors is not their max; how many points does a cell need for "
            "the two to differ? (empty cells hold 0 in both)")
    print(f"exercise 1 passes: your max equals a per-cell maximum, ignores duplicated points, and your mask "
          f"finds the {int(actual.sum())} of {num_cells} cells where it equals the sum")


# --- exercise 2: the number of LiDAR tokens at another resolution ------------------------------------------------

def check_exercise_2(num_tokens: Callable, cfg: LidarEncoderConfig) -> None:
    """Exercise 2: how many LiDAR tokens the encoder makes for a config.

    num_tokens(lidar_cfg) -> int, computed from the config alone. Reference: the cells of minidetra's
    `LidarEncoder(lidar_cfg)` (its centroids), for `cfg`, `cfg` at voxels of 0.2 and 0.8 m, at half the RoI, and
    the paper's config.
    """
    configs = {"this notebook's config": cfg,
               "voxel_size = 0.2": dataclasses.replace(cfg, voxel_size=0.2),
               "voxel_size = 0.8": dataclasses.replace(cfg, voxel_size=0.8),
               "half the RoI": dataclasses.replace(cfg, roi_half=cfg.roi_half / 2),
               "the paper's config": paper().model.lidar}
    for name, c in configs.items():
        got = attempt(2, num_tokens, c)
        expected = sum(len(x) for x in LidarEncoder(c).centroids)
        if got != expected:
            L = c.grid_size
            if got == L * L:
                hint = "that is the voxel grid; the tokens are the cells of the encoder's output maps"
            elif got == (L // 4) ** 2:
                hint = "that is the finest output map only; every cell of each of the three maps is a token"
            else:
                hint = ("the encoder keeps three maps, at strides 4, 8 and 16 of the L x L voxel grid (L = "
                        "lidar_cfg.grid_size)")
            require(False, 2, f"{name} (grid {L} x {L}): expected {expected} tokens, got {got!r}", hint)
    print("exercise 2 passes: your token count equals LidarEncoder's at five resolutions")


# --- exercise 3: deformable sampling by hand -------------------------------------------------------------------

def _inputs(seed: int = 0) -> tuple[torch.Tensor, list[tuple[int, int]], torch.Tensor, torch.Tensor]:
    """Random values (B, S, heads, dh) over two levels, locations (some outside the maps, one on a cell centre)
    and softmax weights."""
    g = torch.Generator().manual_seed(seed)
    B, heads, dh, Q, points, shapes = 2, 2, 3, 4, 3, [(4, 5), (2, 3)]
    S = sum(h * w for h, w in shapes)
    values = torch.randn(B, S, heads, dh, generator=g, dtype=torch.float64)
    loc = torch.rand(B, Q, heads, len(shapes), points, 2, generator=g, dtype=torch.float64) * 2.6 - 1.3
    loc[0, 0, 0, 0, 0] = torch.tensor([(2 * 1 + 1) / 5 - 1, (2 * 2 + 1) / 4 - 1])   # the centre of cell (2, 1)
    logits = torch.randn(B, Q, heads, len(shapes) * points, generator=g, dtype=torch.float64)
    weights = logits.softmax(-1).view(B, Q, heads, len(shapes), points)
    return values, shapes, loc, weights


def _reference(values, shapes, loc, weights, b, q, h, align_corners=False) -> torch.Tensor:
    """Query q of scene b, head h: grid_sample of each level at its points, weighted and summed -> (dh,)."""
    out, start = torch.zeros(values.shape[-1], dtype=values.dtype), 0
    for l, (H, W) in enumerate(shapes):
        value_map = values[b, start:start + H * W, h].T.reshape(1, -1, H, W)          # (1, dh, H, W)
        samples = F.grid_sample(value_map, loc[b, q, h, l][None, None], mode="bilinear",
                                padding_mode="zeros", align_corners=align_corners)[0, :, 0]   # (dh, points)
        out = out + samples @ weights[b, q, h, l]
        start += H * W
    return out


def check_exercise_3(sample_by_hand: Callable) -> None:
    """Exercise 3: one query's deformable sampling with the four bilinear weights written out.

    sample_by_hand(values (B, S, heads, dh), shapes [(H_l, W_l)], loc (B, Q, heads, levels, points, 2),
    weights (B, Q, heads, levels, points), b, q, h) -> (dh,): head h's part of ms_deform_sample's output for
    query q of scene b. Reference: `grid_sample` of each level at that query's points (bilinear, zeros outside,
    align_corners=False), weighted and summed. While the learner's function runs, `grid_sample` is switched off.
    """
    values, shapes, loc, weights = _inputs()

    def no_grid_sample(*args, **kwargs):
        raise AssertionError("exercise 3: write the four bilinear weights by hand; grid_sample is switched off "
                             "while the check runs your function")

    for b, q, h in [(0, 0, 0), (0, 2, 1), (1, 1, 0), (1, 3, 1)]:
        expected = _reference(values, shapes, loc, weights, b, q, h)
        with mock.patch("torch.nn.functional.grid_sample", no_grid_sample):
            got = attempt(3, sample_by_hand, values, shapes, loc, weights, b, q, h)
        require(isinstance(got, torch.Tensor) and got.shape == expected.shape, 3,
                f"expected head {h}'s {expected.shape[0]} channels, a tensor of shape {tuple(expected.shape)}, "
                f"got {describe(got)}", "sum over levels and points of weight x bilinear sample (dh,)")
        got = got.to(expected.dtype)
        if not torch.allclose(got, expected, atol=1e-6, rtol=1e-6):
            if torch.allclose(got, _reference(values, shapes, loc, weights, b, q, h, align_corners=True),
                              atol=1e-6):
                hint = ("u = -1 is the left *edge* of the map, not the centre of its first cell "
                        "(align_corners=False): column x = (u + 1) W / 2 - 0.5")
            else:
                hint = ("column x = (u + 1) W / 2 - 0.5 and row y = (v + 1) H / 2 - 0.5; the four cells around "
                        "(x, y) get weights (1 - ax)(1 - ay), ax (1 - ay), (1 - ax) ay, ax ay with ax = x - "
                        "floor(x); a cell outside the map reads 0; level l's cells are values[b, start_l:"
                        "start_l + H_l W_l, h] in row-major order")
            require(False, 3, f"scene {b}, query {q}, head {h}: expected {expected.numpy().round(4).tolist()}, "
                              f"got {got.numpy().round(4).tolist()}", hint)
    print("exercise 3 passes: your hand-written bilinear sampling equals grid_sample for 4 queries and heads, "
          "with points inside, on a cell centre and outside the maps")
