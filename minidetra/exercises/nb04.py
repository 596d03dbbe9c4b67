"""Checks of the exercises of notebook 04, the query and pose volumes (paper §3.2).

Each `check_exercise_<n>` compares the learner's function or answer with a computation of its own: an einsum of
the parameters and the ranks of its tables (exercise 1), minidetra's `anchor_poses` and an invariance to whole
turns of the headings (exercise 2), minidetra's `RefinementBlock` run on the learner's boxes (exercise 3). A
check that fails raises AssertionError with what was expected, what came and a hint; it never prints the answer.
"""
from __future__ import annotations

import math
from typing import Callable

import torch

from minidetra.exercises.nb00 import attempt, describe, require
from minidetra.model import RefinementBlock, anchor_poses, boxes_to_det, initial_pose_volume

# --- exercise 1: a product of mode and time parameters ----------------------------------------------------------


def check_exercise_1(product_volume: Callable, rank_sum, rank_product, mode_params: torch.Tensor,
                     time_params: torch.Tensor) -> None:
    """Exercise 1: Q0 = F_f * T_t (element-wise) instead of F_f + T_t, and the ranks of one channel's table.

    product_volume(mode_params (1, F, 1, d), time_params (1, 1, T, d), B, N) -> (B, N, F, T, d), the object axis
    expanded without a copy (stride 0). rank_sum, rank_product: ints, the matrix ranks of the F x T tables of
    channel 0 of the sum and of the product. References: an einsum of the parameters; torch.linalg.matrix_rank.
    """
    B, N = 2, 5
    got = attempt(1, product_volume, mode_params, time_params, B, N)
    expected = torch.einsum("fd,td->ftd", mode_params[0, :, 0], time_params[0, 0]).expand(B, N, -1, -1, -1)
    require(isinstance(got, torch.Tensor) and got.shape == expected.shape, 1,
            f"expected a volume of shape {tuple(expected.shape)} (B, N, F, T, d) for B = {B}, N = {N}, got "
            f"{describe(got)}", "broadcast (1, F, 1, d) against (1, 1, T, d), add the object axis, expand it")
    if not torch.allclose(got, expected, atol=1e-6):
        hint = ("this is the sum of the paper; the exercise multiplies" if
                torch.allclose(got, (mode_params + time_params).unsqueeze(0).expand(B, N, -1, -1, -1), atol=1e-6)
                else "Q0[b, n, f, t, c] = mode_params[0, f, 0, c] * time_params[0, 0, t, c] for every object n")
        require(False, 1, f"the volume differs from F_f * T_t by up to {float((got - expected).abs().max()):.3g}",
                hint)
    require(got.stride(1) == 0, 1, f"the object axis of your volume is a copy (stride {got.stride(1)})",
            "use .expand(B, N, F, T, d) as the notebook does: all N objects read the same F x T x d numbers")
    for name, value, table in [("rank_sum", rank_sum, (mode_params + time_params)[0, :, :, 0]),
                               ("rank_product", rank_product, (mode_params * time_params)[0, :, :, 0])]:
        require(value is not Ellipsis, 1, f"{name} is still `...`",
                "compute it with torch.linalg.matrix_rank of the F x T table of channel 0")
        require(int(value) == int(torch.linalg.matrix_rank(table)), 1,
                f"{name} = {int(value)} is not the rank of the F x T table of channel 0",
                "the table of one channel is Q0[0, 0, :, :, 0]; compute torch.linalg.matrix_rank of it")
    print("exercise 1 passes: your product volume equals F_f * T_t, expanded over the objects, and your ranks "
          "are those of channel 0's tables")


# --- exercise 2: the circular mean of headings over modes ------------------------------------------------------

def _wrap(a: torch.Tensor) -> torch.Tensor:
    return torch.atan2(torch.sin(a), torch.cos(a))


def check_exercise_2(mode_mean_pose: Callable) -> None:
    """Exercise 2: the pose an F_q = 1 query volume is anchored to.

    mode_mean_pose(poses (B, N, F, T, 3)) -> (B, N, 1, T, 3): the mean (x, y) over modes and the circular mean
    of the headings. References: minidetra's `anchor_poses(poses, 1, T)` on random poses and on two modes facing
    theta = 3.1 and -3.1; an invariance: adding whole turns (2 pi k) to headings changes nothing.
    """
    g = torch.Generator().manual_seed(0)
    poses = torch.cat([torch.randn(2, 3, 4, 5, 2, generator=g) * 10,
                       torch.rand(2, 3, 4, 5, 1, generator=g) * 2 * math.pi - math.pi], -1)
    poses[0, 0, :, :, 2] = _wrap(2.8 + 0.4 * torch.randn(4, 5, generator=g))    # headings across the +-pi seam
    opposite = torch.tensor([[1.0, 2.0, 3.1], [3.0, 2.0, -3.1]]).reshape(1, 1, 2, 1, 3)   # one object, two modes
    turns = poses.clone()
    turns[..., 2] += 2 * math.pi * torch.randint(-2, 3, poses.shape[:-1], generator=g)
    for name, p, reference in [("random poses", poses, poses), ("two modes at theta = 3.1 and -3.1", opposite,
                                                                opposite),
                               ("headings plus whole turns", turns, poses)]:
        got = attempt(2, mode_mean_pose, p)
        expected = anchor_poses(reference, 1, reference.shape[3])
        require(isinstance(got, torch.Tensor) and got.shape == expected.shape, 2,
                f"{name}: expected a pose of shape {tuple(expected.shape)} (B, N, 1, T, 3), got {describe(got)}",
                "average over the mode axis (dim 2) with keepdim=True")
        require(torch.allclose(got[..., :2], expected[..., :2], atol=1e-4), 2,
                f"{name}: the mean position differs by up to {float((got - expected)[..., :2].abs().max()):.3g} m",
                "x and y are the plain mean over the modes")
        err = _wrap(got[..., 2] - expected[..., 2]).abs().max()
        if err > 1e-4:
            plain = p[..., 2].mean(2, keepdim=True)
            hint = ("this is the plain mean of the angles: the mean of 3.1 and -3.1 is 0, the opposite direction "
                    "of both modes" if torch.allclose(got[..., 2], plain, atol=1e-4) else
                    "average the unit vectors (cos theta, sin theta) over the modes, then take atan2 of the mean "
                    "sin and the mean cos")
            require(False, 2, f"{name}: the mean heading is off by up to {float(err):.3f} rad", hint)
    print("exercise 2 passes: your mode mean equals anchor_poses, also across the +-pi seam and with whole turns "
          "added")


# --- exercise 3: a duplicate moved by 1 cm ---------------------------------------------------------------------

def _t0_features(block: RefinementBlock, volume: Callable, lidar: dict, map_tokens: dict,
                 boxes: torch.Tensor, F: int, T: int) -> torch.Tensor:
    """The reference: the mode-mean t = 0 features (n, d) of scene 0 after one block from Q0 and P0(boxes)."""
    B, n = boxes.shape[:2]
    with torch.no_grad():
        Q1, *_ = block(volume(B, n), initial_pose_volume(boxes, F, T), boxes_to_det(boxes, torch.zeros(B, n)),
                       torch.ones(B, n, dtype=torch.bool), lidar, map_tokens)
    return Q1[0, :, :, 0].mean(1)


def check_exercise_3(t0_features: Callable, boxes_dup: torch.Tensor, block: RefinementBlock, volume: Callable,
                     lidar: dict, map_tokens: dict, F: int, T: int) -> None:
    """Exercise 3: the features of a duplicate after one block, as a function of the boxes.

    t0_features(boxes (1, n, 5)) -> (n, d): run the notebook's block once on volume(1, n), initial_pose_volume(
    boxes, F, T), boxes_to_det(boxes, zeros) with every query valid, and return the t = 0 features of scene 0
    averaged over the modes. Reference: the same block run here, on `boxes_dup` and on it with the duplicate
    (its last box) moved by 1 cm and by 1 m along x.
    """
    for shift in (0.0, 0.01, 1.0):
        boxes = boxes_dup.clone()
        boxes[0, -1, 0] += shift
        got = attempt(3, t0_features, boxes)
        expected = _t0_features(block, volume, lidar, map_tokens, boxes, F, T)
        require(isinstance(got, torch.Tensor) and got.shape == expected.shape, 3,
                f"expected features of shape {tuple(expected.shape)} (n, d), got {describe(got)}",
                "Q1[0, :, :, 0].mean(1): scene 0, every object, all modes at t = 0, averaged over modes")
        require(torch.allclose(got, expected, atol=1e-5, rtol=1e-4), 3,
                f"with the duplicate moved by {shift} m your features differ from the block's by up to "
                f"{float((got - expected).abs().max()):.3g}",
                "call block(volume(1, n), initial_pose_volume(boxes, F, T), boxes_to_det(boxes, torch.zeros(1, n)), "
                "torch.ones(1, n, dtype=torch.bool), lidar, map_tokens) under torch.no_grad(), as in section 3")
    print("exercise 3 passes: your t0_features equal the block's for the duplicate at 0, 1 cm and 1 m")
