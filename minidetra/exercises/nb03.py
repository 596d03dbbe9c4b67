"""Checks of the exercises of notebook 03, the initial poses (paper §3.2 "Pose initialization").

Each `check_exercise_<n>` compares the learner's function or answer with a computation of its own: a per-scene
loop over fillers and grid boxes (exercise 1), a greedy soft-NMS loop and minidetra's rotated IoU (exercise 2),
minidetra's `heatmap_targets` on the learner's two cars (exercise 3). A check that fails raises AssertionError
with what was expected, what came and a hint; it never prints the answer.
"""
from __future__ import annotations

import math
from typing import Callable

import torch

from minidetra.exercises.nb00 import attempt, describe, require
from minidetra.geometry import pairwise_rotated_iou
from minidetra.losses import heatmap_targets
from minidetra.model.header import grid_proposals

# --- exercise 1: fill the leftover queries from a grid ---------------------------------------------------------


def _fill(props: dict, grid: dict, min_distance: float) -> torch.Tensor:
    """The reference boxes: each scene's fillers, in order, take the grid boxes (in grid order) whose centre is
    more than `min_distance` from every survivor's; fillers left over keep their box."""
    boxes = props["boxes"].clone()
    for b in range(len(boxes)):
        survivors = props["boxes"][b][props["from_nms"][b]]
        fillers = torch.nonzero(~props["from_nms"][b] & props["valid"][b]).flatten()
        cells = grid["boxes"][b][grid["valid"][b]]
        if len(survivors):
            cells = cells[torch.cdist(cells[:, :2], survivors[:, :2]).min(1).values > min_distance]
        m = min(len(fillers), len(cells))
        boxes[b, fillers[:m]] = cells[:m]
    return boxes


def _toy_proposals() -> tuple[dict, dict]:
    """Two scenes of N = 6 queries over a 20 m RoI (a 2 x 2 grid at x, y = +-5 m): scene 0 has survivors at
    (-5, -5) and (4, -4), three fillers (more than the two far grid boxes) and an empty query; scene 1 has no
    survivor and two fillers."""
    boxes = torch.tensor([[[-5.0, -5.0, 4.5, 2.0, 0.1], [4.0, -4.0, 4.4, 1.9, 1.0], [-4.8, -5.1, 4.0, 2.0, 0.0],
                           [4.2, -4.1, 4.6, 2.1, 0.9], [3.9, -3.8, 4.3, 1.8, 1.1], [0.0, 0.0, 0.0, 0.0, 0.0]],
                          [[1.0, 2.0, 4.5, 2.0, 0.3], [1.2, 2.1, 4.4, 2.0, 0.2], [0.0] * 5, [0.0] * 5, [0.0] * 5,
                           [0.0] * 5]])
    from_nms = torch.tensor([[True, True, False, False, False, False], [False] * 6])
    valid = torch.tensor([[True] * 5 + [False], [True, True] + [False] * 4])
    logits = torch.linspace(2.0, -3.0, 6).expand(2, -1) * valid
    props = {"boxes": boxes, "logits": logits, "scores": torch.sigmoid(logits) * valid, "valid": valid,
             "from_nms": from_nms, "pixel": torch.arange(6).expand(2, -1).clone()}
    return props, grid_proposals(2, 6, 10.0)


def check_exercise_1(fill_with_grid: Callable, props: dict, grid: dict) -> None:
    """Exercise 1: replace the fillers by grid boxes far from every survivor.

    fill_with_grid(props, grid, min_distance=5.0) -> a new proposals dict with the same keys, whose "boxes" are
    those of `props` except that, in each scene, the fillers (~from_nms & valid), in their order, take the grid's
    valid boxes, in grid order, whose centre lies more than min_distance from the centre of every survivor
    (from_nms); fillers left over keep their box. `props` itself is not changed. Reference: a loop over scenes,
    on the notebook's proposals and on a hand-made case with more fillers than far grid boxes.
    """
    for name, (p, g) in {"the notebook's proposals": (props, grid), "a hand-made case": _toy_proposals()}.items():
        before = {k: v.clone() for k, v in p.items()}
        got = attempt(1, fill_with_grid, p, g)
        require(all(torch.equal(p[k], before[k]) for k in p), 1,
                f"{name}: fill_with_grid changed the proposals it was given",
                "work on a copy: {k: v.clone() for k, v in props.items()}")
        require(isinstance(got, dict) and set(got) == set(p), 1,
                f"{name}: expected a dict with the keys {sorted(p)}, got "
                f"{sorted(got) if isinstance(got, dict) else describe(got)}",
                "return a copy of props with new boxes")
        kept = [k for k in p if k != "boxes" and not torch.equal(got[k], p[k])]
        require(not kept, 1, f"{name}: the entries {kept} changed; only the boxes should",
                "the fillers keep their valid, from_nms, logits, scores and pixel")
        expected = _fill(p, g, 5.0)
        require(got["boxes"].shape == expected.shape, 1,
                f"{name}: expected boxes of shape {tuple(expected.shape)}, got {tuple(got['boxes'].shape)}",
                "keep the (B, N, 5) layout of props['boxes']")
        wrong = (got["boxes"] - expected).abs().amax(-1) > 1e-6                       # (B, N)
        if wrong.any():
            b, n = (int(i) for i in torch.nonzero(wrong)[0])
            role = ("a survivor" if p["from_nms"][b, n] else "a filler" if p["valid"][b, n] else "an empty query")
            require(False, 1, f"{name}: {int(wrong.sum())} queries differ; scene {b}, query {n} ({role}): expected "
                              f"{expected[b, n].numpy().round(2).tolist()}, got "
                              f"{got['boxes'][b, n].numpy().round(2).tolist()}",
                    "only fillers change; the k-th filler of a scene takes the k-th valid grid box whose centre is "
                    "more than 5 m from every survivor's centre; fillers beyond those keep their box")
    print("exercise 1 passes: your fillers equal a loop over scenes, fillers and far grid boxes")


# --- exercise 2: soft-NMS, and how many vehicles the top boxes cover ------------------------------------------

def _soft_nms(scores: torch.Tensor, iou: torch.Tensor, sigma: float, top: int) -> torch.Tensor:
    """The reference: Gaussian soft-NMS (Bodla et al. 2017) as a plain loop."""
    current, picked = scores.double().clone(), []
    for _ in range(top):
        i = max((j for j in range(len(current)) if j not in picked), key=lambda j: (float(current[j]), -j))
        picked.append(i)
        for j in range(len(current)):
            if j not in picked:
                current[j] *= math.exp(-float(iou[i, j]) ** 2 / sigma)
    return torch.tensor(picked)


def _hard_nms(scores: torch.Tensor, iou: torch.Tensor, threshold: float, top: int) -> torch.Tensor:
    order, kept = scores.argsort(descending=True).tolist(), []
    for i in order:
        if all(float(iou[k, i]) <= threshold for k in kept):
            kept.append(i)
    return torch.tensor(kept[:top])


def _covered(boxes: torch.Tensor, gt: torch.Tensor, tau: float) -> int:
    if len(boxes) == 0 or len(gt) == 0:
        return 0
    return int((pairwise_rotated_iou(gt, boxes).max(1).values >= tau).sum())


def check_exercise_2(soft_nms: Callable, vehicles_covered: Callable, scores: torch.Tensor, iou: torch.Tensor,
                     boxes: torch.Tensor, gt: torch.Tensor) -> None:
    """Exercise 2: Gaussian soft-NMS, and the vehicles the first boxes cover.

    soft_nms(scores (k,) in [0, 1], iou (k, k), sigma=0.5, top=10) -> (top,) long: `top` times, pick the box not
    picked yet with the highest current score (the lowest index on a tie), then multiply the current score of
    every box not picked yet by exp(-iou[picked, j]^2 / sigma); the picked indices in order.
    vehicles_covered(boxes (n, 5), gt (M, 5), tau=0.5) -> int: the ground-truth boxes whose best rotated IoU with
    one of `boxes` is at least tau (0 when `boxes` is empty). References: a plain loop; minidetra's rotated IoU.
    """
    g = torch.Generator().manual_seed(0)
    rand_iou = torch.rand(20, 20, generator=g, dtype=torch.float64) ** 2
    rand_iou = ((rand_iou + rand_iou.T) / 2).fill_diagonal_(1.0)                 # symmetric, IoU 1 with itself
    rand_scores = 0.5 + 0.2 * torch.rand(20, generator=g, dtype=torch.float64)   # close: the decays decide
    for name, s, m, top in [("the notebook's candidates", scores, iou, 10), ("random scores and IoUs", rand_scores,
                                                                              rand_iou, 10)]:
        got = attempt(2, soft_nms, s, m, 0.5, top)
        expected = _soft_nms(s, m, 0.5, top)
        require(isinstance(got, torch.Tensor) and got.shape == expected.shape, 2,
                f"{name}: soft_nms should return {top} indices, a tensor of shape {tuple(expected.shape)}, got "
                f"{describe(got)}", "collect the picked indices in a list and return torch.tensor(picked)")
        if not torch.equal(got.long(), expected):
            if torch.equal(got.long(), s.argsort(descending=True)[:top]):
                hint = "these are just the best scores: decay the others' scores after every pick"
            elif torch.equal(got.long(), _hard_nms(s, m, 0.1, top)[:top]):
                hint = "this is hard NMS; soft-NMS keeps every box and only lowers scores"
            elif torch.equal(got.long(), _soft_nms(s, m ** 0.5, 0.5, top)):
                hint = "the decay is exp(-IoU^2 / sigma), with the IoU squared"
            else:
                hint = ("after each pick, multiply the *current* score of every box not yet picked by "
                        "exp(-IoU(picked, box)^2 / 0.5); the next pick is the highest current score")
            k = int((got.long() != expected).nonzero()[0]) if got.shape == expected.shape else 0
            require(False, 2, f"{name}: pick {k + 1} should be box {int(expected[k])}, yours is {int(got[k])} "
                              f"(expected order {expected.tolist()}, got {got.tolist()})", hint)
    for name, b, tau in [("the first 10 candidates", boxes[:10], 0.5), ("all candidates at IoU 0.7", boxes, 0.7),
                         ("no boxes", boxes[:0], 0.5)]:
        got = attempt(2, vehicles_covered, b, gt, tau)
        expected = _covered(b, gt, tau)
        require(isinstance(got, int) or (hasattr(got, "ndim") and got.ndim == 0), 2,
                f"vehicles_covered should return one number, got {describe(got)}", "return int(...)")
        require(int(got) == expected, 2, f"{name}: expected {expected} of the {len(gt)} vehicles covered, "
                                         f"got {int(got)}",
                "a vehicle is covered when its best IoU with one of the boxes is >= tau: the max over boxes of "
                "pairwise_rotated_iou(gt, boxes), per vehicle")
    print("exercise 2 passes: your soft-NMS equals a plain loop, and your coverage count minidetra's IoU")


# --- exercise 3: two cars in one header pixel ----------------------------------------------------------------

def check_exercise_3(two_cars, predicted_positives, predicted_box_terms, h: int, w: int, roi_half: float) -> None:
    """Exercise 3: what the heatmap target and the box loss make of two cars whose centres share a pixel.

    two_cars: (2, 5) boxes (x, y, l, w, theta) of two different cars whose centres fall into the same pixel of
    the (h, w) header grid over [-roi_half, roi_half]^2; predicted_positives, predicted_box_terms: ints, the
    learner's prediction of the positive pixels of `heatmap_targets` and of the IoU-loss terms of `init_loss` for
    them. Reference: the pixel of each centre, floor((x + R) / v), and minidetra's `heatmap_targets`.
    """
    for name, value in [("two_cars", two_cars), ("predicted_positives", predicted_positives),
                        ("predicted_box_terms", predicted_box_terms)]:
        require(value is not Ellipsis, 3, f"{name} is still `...`", "fill in the scaffold's three answers")
    cars = torch.as_tensor(two_cars, dtype=torch.float32)
    require(cars.shape == (2, 5), 3, f"two_cars should be (2, 5) boxes, got {describe(cars)}",
            "torch.tensor([[x1, y1, l1, w1, theta1], [x2, y2, l2, w2, theta2]])")
    require(not torch.equal(cars[0], cars[1]), 3, "your two cars are the same box",
            "two different cars: move one a little, within the same pixel")
    v = 2 * roi_half / w
    col, row = torch.floor((cars[:, 0] + roi_half) / v).long(), torch.floor((cars[:, 1] + roi_half) / v).long()
    require(bool(((col >= 0) & (col < w) & (row >= 0) & (row < h)).all()), 3,
            f"a centre lies outside the grid [-{roi_half}, {roi_half}]^2", "put both cars inside the RoI")
    require(col[0] == col[1] and row[0] == row[1], 3,
            f"the centres fall into pixels (row, col) = ({int(row[0])}, {int(col[0])}) and ({int(row[1])}, "
            f"{int(col[1])}), not into one", f"a pixel is {v:.1f} m wide: centres less than that apart, in one cell")
    target, _, _, used = heatmap_targets(cars[None], torch.ones(1, 2, dtype=torch.bool), h, w, roi_half)
    require(int(predicted_positives) == int(target.sum()), 3,
            f"heatmap_targets writes a different number of positive pixels for your two cars than your "
            f"prediction {int(predicted_positives)}",
            "read heatmap_targets: what does `target[b, 0, row, col] = 1.0` do when two objects share (row, col)?")
    require(int(predicted_box_terms) == int(used.sum()), 3,
            f"init_loss's IoU term averages a different number of terms for your two cars than your prediction "
            f"{int(predicted_box_terms)}",
            "read init_loss: one IoU term per *object* in `used`, each decoded at that object's centre pixel")
    print("exercise 3 passes: your two cars share a pixel, and your predictions match heatmap_targets and "
          "init_loss")
