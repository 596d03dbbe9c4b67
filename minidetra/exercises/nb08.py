"""Checks of the exercises of notebook 08, learning (paper §3.3, "Learning").

Each `check_exercise_<n>` compares the learner's function with an independent computation: the gIoU with a
bounding-box enclosure rebuilt from minidetra's `rotated_iou` and `box_corners` (exercise 1), a plain loop over
objects and modes (exercise 2), the notebook's own 3-mode fits and the fact that one mode makes winner-takes-all
and averaging the same loss (exercise 3). A check that fails raises AssertionError with what was expected, what
came, and a hint; it never prints the answer.
"""
from __future__ import annotations

import math
from typing import Callable

import numpy as np
import torch

import minidetra.geometry as geo
from minidetra.exercises.nb00 import attempt, describe
from minidetra.losses import winner_modes


def _random_boxes(n: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """n random box pairs (n, 5) each, float64, as in the notebook's §1: centres in [-3, 3] m, sizes 0.5-4.5 m."""
    g = torch.Generator().manual_seed(seed)
    a = torch.cat([torch.rand(n, 2, generator=g, dtype=torch.float64) * 6 - 3,
                   torch.rand(n, 2, generator=g, dtype=torch.float64) * 4 + 0.5,
                   torch.rand(n, 1, generator=g, dtype=torch.float64) * 2 * math.pi - math.pi], -1)
    return a, a[torch.randperm(n, generator=g)]


def _bbox_giou(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """gIoU of box pairs (P, 5) with the axis-aligned bounding box of the 8 corners as the enclosure C."""
    iou = geo.rotated_iou(a, b)
    areas = a[:, 2] * a[:, 3] + b[:, 2] * b[:, 3]
    union = areas / (1 + iou)                                           # from inter = iou * union
    corners = torch.cat([geo.box_corners(a), geo.box_corners(b)], 1)   # (P, 8, 2)
    extent = corners.amax(1) - corners.amin(1)                          # (P, 2)
    c = extent[:, 0] * extent[:, 1]
    return iou - (c - union) / c


def check_exercise_1(giou_bbox: Callable, pair_that_differs) -> None:
    """Exercise 1: gIoU with an axis-aligned bounding box as the enclosure, and a pair where it differs.

    giou_bbox(a (5,), b (5,)) -> float, numpy boxes (x, y, l, w, theta). pair_that_differs: (a, b), two boxes
    whose bounding-box gIoU and convex-hull gIoU (minidetra's `rotated_giou`) differ by more than 0.01.
    """
    a, b = _random_boxes(40, seed=7)
    a = torch.cat([a, torch.tensor([[0.0, 0.0, 4.0, 2.0, 0.0]], dtype=torch.float64)])   # plus an exact match
    b = torch.cat([b, a[-1:]])
    got = torch.tensor([float(attempt(1, giou_bbox, x.numpy(), y.numpy())) for x, y in zip(a, b)],
                       dtype=torch.float64)
    ref, hull = _bbox_giou(a, b), geo.rotated_giou(a, b)
    if torch.allclose(got, hull, atol=1e-9) and not torch.allclose(got, ref, atol=1e-9):
        raise AssertionError("exercise 1: your function returns the convex-hull gIoU (the notebook's giou_inline). "
                             "Hint: replace the hull's area by the area of the axis-aligned bounding box of the 8 "
                             "corners, (max x - min x) (max y - min y)")
    bad = (got - ref).abs() > 1e-6
    assert not bad.any(), \
        f"exercise 1: on {int(bad.sum())} of {len(a)} random pairs your gIoU differs from IoU - (C - union) / C " \
        f"with C the bounding box of the 8 corners (e.g. got {float(got[bad][0]):.4f}, expected " \
        f"{float(ref[bad][0]):.4f}). Hint: the union is area A + area B - intersection, not the enclosure"
    assert pair_that_differs is not None and len(pair_that_differs) == 2, \
        "exercise 1: set pair_that_differs = (box_a, box_b), two boxes whose two gIoUs differ"
    pa, pb = (torch.as_tensor(np.asarray(x, dtype=np.float64)).reshape(1, 5) for x in pair_that_differs)
    gap = float(geo.rotated_giou(pa, pb) - _bbox_giou(pa, pb))
    assert gap > 0.01, \
        f"exercise 1: for pair_that_differs the hull gIoU and the bounding-box gIoU differ by only {gap:.4f}. " \
        f"Hint: an axis-aligned box fits axis-aligned boxes well; turn one box by 45 degrees"
    print(f"exercise 1 passes: bounding-box gIoU right on {len(a)} pairs; your pair differs by {gap:.3f}")


def _l1_winners(mu: torch.Tensor, target: torch.Tensor, valid: torch.Tensor) -> list[int]:
    """The mode with the smallest mean L1 distance |dx| + |dy| over the valid steps, per object (a plain loop;
    ties and objects without a valid step go to mode 0)."""
    winners = []
    for k in range(mu.shape[0]):
        steps = [t for t in range(mu.shape[2]) if valid[k, t]]
        costs = [sum(float((mu[k, f, t] - target[k, t]).abs().sum()) for t in steps) / max(len(steps), 1)
                 for f in range(mu.shape[1])]
        winners.append(min(range(len(costs)), key=lambda f: (costs[f], f)))
    return winners


def check_exercise_2(winner_modes_l1: Callable, l1_differs) -> None:
    """Exercise 2: the winner mode by the mean L1 distance of the centroids, and a case where it differs.

    winner_modes_l1(mu (K, F, Tf, 2), target (K, Tf, 2), valid (K, Tf) bool) -> (K,) long, like
    `minidetra.losses.winner_modes`. l1_differs: (mu (F, Tf, 2), target (Tf, 2)), one object, all steps valid,
    whose L1 winner is not minidetra's mean-L2 winner.
    """
    g = torch.Generator().manual_seed(3)
    K, F, Tf = 6, 4, 10
    mu = torch.randn(K, F, Tf, 2, generator=g, dtype=torch.float64) * 3
    target = torch.randn(K, Tf, 2, generator=g, dtype=torch.float64) * 3
    valid = torch.rand(K, Tf, generator=g) > 0.3
    valid[0] = False                                                    # an object without a valid step
    mu[2] = target[2] + 10.0                                            # object 2: L1 and L2 disagree
    mu[2, 0] = target[2] + torch.tensor([1.0, 1.0], dtype=torch.float64)
    mu[2, 1] = target[2] + torch.tensor([1.6, 0.0], dtype=torch.float64)
    target = torch.where(valid[..., None], target, torch.full_like(target, float("nan")))   # as padded data
    mu[1, 2] = mu[1, 1]                                                 # a tie: the lower mode index wins
    got = attempt(2, winner_modes_l1, mu, target, valid)
    ref = _l1_winners(mu, target, valid)
    assert isinstance(got, torch.Tensor) and got.shape == (K,), \
        f"exercise 2: expected a (K,) = ({K},) tensor of mode indices, got " \
        f"{describe(got)}"
    if got.tolist() != ref and got.tolist() == winner_modes(mu, target, valid).tolist():
        raise AssertionError("exercise 2: these are minidetra's mean-L2 winners. Hint: per step, |dx| + |dy| "
                             "instead of the Euclidean norm")
    wrong = [k for k in range(K) if int(got[k]) != ref[k]]
    assert not wrong, \
        f"exercise 2: objects {wrong}: expected winner modes {[ref[k] for k in wrong]}, got " \
        f"{[int(got[k]) for k in wrong]}. Hint: average over the valid steps only (padded targets are NaN); an " \
        f"object without a valid step, and a tie, go to the lowest mode index"
    assert l1_differs is not None and len(l1_differs) == 2, \
        "exercise 2: set l1_differs = (mu (F, Tf, 2), target (Tf, 2)) for one object"
    m1, t1 = (torch.as_tensor(x, dtype=torch.float64) for x in l1_differs)
    assert m1.dim() == 3 and m1.shape[-1] == 2 and t1.shape == m1.shape[1:], \
        f"exercise 2: l1_differs needs mu (F, Tf, 2) and target (Tf, 2), got {tuple(m1.shape)} and {tuple(t1.shape)}"
    all_valid = torch.ones(1, t1.shape[0], dtype=torch.bool)
    w_l1, w_l2 = _l1_winners(m1[None], t1[None], all_valid)[0], int(winner_modes(m1[None], t1[None], all_valid)[0])
    assert w_l1 != w_l2, \
        f"exercise 2: in l1_differs both criteria pick mode {w_l1}. Hint: L1 charges an error spread over both " \
        f"axes more than L2 does, |dx| + |dy| against sqrt(dx^2 + dy^2)"
    print(f"exercise 2 passes: L1 winners right on {K} objects; in your example L1 picks mode {w_l1}, L2 mode {w_l2}")


def check_exercise_3(fit_modes_from: Callable, fits: dict) -> None:
    """Exercise 3: the winner-takes-all experiment with any number of modes.

    fit_modes_from(kind, heading0 (F,), steps=150) -> (mu (F, Tf, 2), probs (F,)): the notebook's fit_modes with
    the starting headings as an argument. fits: the notebook's fit_modes results, {"wta" | "average": (mu, probs)}
    for heading0 = [-0.6, 0.1, 0.9]. Checked: the same numbers with those headings; one mode gives the same fit
    with both kinds (one mode always wins, the cross-entropy of one class is 0); six modes give six.
    """
    heading3 = torch.tensor([-0.6, 0.1, 0.9])
    for kind in ("wta", "average"):
        mu, probs = attempt(3, fit_modes_from, kind, heading3)
        mu_ref, probs_ref = fits[kind]
        assert tuple(mu.shape) == tuple(mu_ref.shape) and tuple(probs.shape) == (3,), \
            f"exercise 3 ({kind}, 3 modes): expected mu {tuple(mu_ref.shape)} and probs (3,), got " \
            f"{tuple(mu.shape)} and {tuple(probs.shape)}"
        assert torch.allclose(mu, mu_ref, atol=1e-4) and torch.allclose(probs, probs_ref, atol=1e-4), \
            f"exercise 3 ({kind}): with heading0 = {heading3.tolist()} the fit differs from the notebook's " \
            f"fit_modes by up to {float((mu - mu_ref).abs().max()):.3f} m. Hint: keep everything of fit_modes " \
            f"but the starting headings (their number sets the number of modes)"
    for F, heading0 in ((1, torch.tensor([0.1])), (6, torch.linspace(-0.6, 0.9, 6))):
        mu, probs = attempt(3, fit_modes_from, "wta", heading0, steps=30)
        assert tuple(mu.shape)[:1] == (F,) and tuple(probs.shape) == (F,), \
            f"exercise 3: with {F} starting heading(s) expected {F} mode(s), got mu {tuple(mu.shape)} and probs " \
            f"{tuple(probs.shape)}. Hint: replace the 3 in fit_modes by len(heading0)"
        assert abs(float(probs.sum()) - 1) < 1e-5, f"exercise 3 ({F} modes): probabilities sum to {float(probs.sum())}"
    mu_avg, _ = attempt(3, fit_modes_from, "average", torch.tensor([0.1]), steps=30)
    mu_wta, probs_wta = attempt(3, fit_modes_from, "wta", torch.tensor([0.1]), steps=30)
    assert torch.allclose(mu_wta, mu_avg, atol=1e-5) and abs(float(probs_wta[0]) - 1) < 1e-6, \
        "exercise 3: with one mode, winner-takes-all and the average should fit the same trajectory (one mode " \
        "always wins) with probability 1"
    print("exercise 3 passes: your fit reproduces the notebook's with 3 modes, and runs with 1 and 6")
