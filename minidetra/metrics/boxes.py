"""How each ground-truth box is fitted: heading, length and width of the prediction that overlaps it most.

AP only asks how much a predicted rectangle overlaps a ground-truth box. It cannot see which of a rectangle's four
parametrisations the model chose: (l, w, theta), (l, w, theta + pi) and (w, l, theta +- pi/2) are one rectangle.
The refinement blocks and the forecasts read the heading (waypoints are decoded in the object's frame), so a model
can score well on AP and still face its cars sideways. `box_fit_errors` measures that:

    for every ground-truth box g of every scene: p = the prediction (score >= min_score) with the largest
    rotated IoU with g, if that IoU is > 0;  heading error = |wrap(theta_p - theta_g)| in [0, pi],
    length error = l_p - l_g, width error = w_p - w_g (metres).

A swapped parametrisation shows as a heading error near pi/2 with length and width errors of opposite signs,
a flipped one as a heading error near pi. "displacement" says how far each car goes (the distance from its box
centre to its last known future position), so that moving and parked cars can be told apart: a parked cuboid
shows no front, a moving one shows where it goes in its LiDAR sweeps.
"""
from __future__ import annotations

import numpy as np

from minidetra.angles import wrap_angle
from minidetra.metrics.inputs import scene_ious


def box_fit_errors(predictions: list[dict], targets: list[dict], min_score: float = 0.0) -> dict[str, np.ndarray]:
    """Per ground-truth box of a split: {"iou", "heading_error" (rad, in [0, pi]), "length_error",
    "width_error" (m)} of its best-overlapping prediction, and the box's own "displacement" (m; NaN without a
    known future), as (K,) arrays over the K boxes that some prediction overlaps. predictions[s]: "boxes" (N, 5),
    "scores" (N,); targets[s]: "boxes" (M, 5) (x, y, l, w, theta), optionally "futures" (M, Tf, 3) and
    "future_valid" (M, Tf)."""
    if len(predictions) != len(targets):
        raise ValueError(f"box_fit_errors: {len(predictions)} prediction scenes but {len(targets)} target scenes")
    rows = []
    for pred, target in zip(predictions, targets):
        boxes = np.asarray(pred["boxes"], dtype=np.float64)[np.asarray(pred["scores"]) >= min_score]
        gt = np.asarray(target["boxes"], dtype=np.float64)
        if len(boxes) == 0 or len(gt) == 0:
            continue
        iou = scene_ious(boxes, gt)                                                 # (N, M)
        best = iou.argmax(axis=0)                                                   # (M,)
        hit = iou[best, np.arange(len(gt))] > 0
        p, g = boxes[best[hit]], gt[hit]
        rows.append(np.stack([iou[best[hit], np.arange(len(gt))[hit]],
                              np.abs(wrap_angle(p[:, 4] - g[:, 4])), p[:, 2] - g[:, 2], p[:, 3] - g[:, 3],
                              displacements(target)[hit]], 1))
    table = np.concatenate(rows) if rows else np.zeros((0, 5))
    return dict(zip(("iou", "heading_error", "length_error", "width_error", "displacement"), table.T))


def displacements(target: dict) -> np.ndarray:
    """(M,) distance (m) from each box centre to its last valid future position; NaN where none is known."""
    gt = np.asarray(target["boxes"], dtype=np.float64).reshape(-1, 5)
    if "futures" not in target:
        return np.full(len(gt), np.nan)
    futures = np.asarray(target["futures"], dtype=np.float64)                    # (M, Tf, 3)
    valid = np.asarray(target["future_valid"], dtype=bool)                        # (M, Tf)
    last = valid.shape[1] - 1 - np.argmax(valid[:, ::-1], axis=1)                 # (M,) last valid step
    end = futures[np.arange(len(gt)), last, :2]
    return np.where(valid.any(1), np.linalg.norm(end - gt[:, :2], axis=1), np.nan)
