"""The pooled PR curve of any weighting of a split's scenes from per-scene counts (for the scene bootstrap).

Detection AP, TrajAP and the score thresholds of TrajAP and of the forecasting metrics all walk down a PR curve
of items (detections or trajectories) pooled over a split (`minidetra.metrics.detection`, steps 2-3). A bootstrap
resample draws the split's scenes with replacement, so its pooled curve is that of the split with scene s counted
w_s times (w_s = 0, 1, 2, ...). Matching and ranking once, the curves of R weightings cost two matrix products:

1. The points that matter are the true positives. Between two true positives only false positives join, which
   lower precision and F1 at unchanged recall, so the precision envelope, the F1 maximum and the first point
   reaching a recall are all attained at a true positive (at the end of its group of tied scores).
2. Tables: for scene s and true positive i (P of them, by decreasing score), how many items of s, and how many
   true positives of s, score >= score_i: two (S, P) count tables.
3. For weights W (R, S): TP_i = (W @ tp_table)_i and TP_i + FP_i = (W @ all_table)_i; precision and recall follow
   as in `pr_curve` (the counts are whole numbers, so W = 1, the split itself, gives `pr_curve`'s values exactly).
   The point of a true positive whose scene is drawn 0 times holds the counts of the curve's last point above it
   (or (0, 0)), a point the curve already has, so it changes neither AP nor the thresholds.

Items can also take part only above a per-resample threshold on a `key` (TrajAP keeps the trajectories of
detections scoring >= the max-F1 threshold of that resample); resamples sharing a threshold share tables.

Differences from `pr_curve` + `max_f1_threshold`: a curve without any true positive has no max-F1 threshold here
(None), where `max_f1_threshold` returns its top score; either keeps no true positive, so TrajAP is the same.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class RankedItems:
    """Pooled items of a split (detections or trajectories), ready to be re-weighted by scene.

    scene (n,) int: the scene of each item; key (n,): compared with a threshold (the detection's score);
    is_tp (n,) bool; first_point (n,) int: the item scores >= the true positives first_point ... P - 1;
    point_score (P,): the scores of the true positives, decreasing; num_gt (S,): ground truths of each scene.
    """
    scene: np.ndarray
    key: np.ndarray
    is_tp: np.ndarray
    first_point: np.ndarray
    point_score: np.ndarray
    num_gt: np.ndarray


def rank_items(score: np.ndarray, is_tp: np.ndarray, scene: np.ndarray, num_gt: np.ndarray,
               key: np.ndarray | None = None) -> RankedItems:
    """Rank pooled items (any order) by their true positives.

    Args:
        score, is_tp, scene: (n,) confidence, true-positive flag and scene index of every item.
        num_gt: (S,) ground truths of each scene. key: (n,) threshold key (default: the score itself).
    """
    score, is_tp = np.asarray(score, np.float64), np.asarray(is_tp, bool)
    point_score = np.sort(score[is_tp])[::-1]                                     # (P,) decreasing
    first_point = np.searchsorted(-point_score, -score, side="left")              # (n,) points scoring > item
    return RankedItems(scene=np.asarray(scene, np.int64), key=score if key is None else np.asarray(key, np.float64),
                       is_tp=is_tp, first_point=first_point, point_score=point_score,
                       num_gt=np.asarray(num_gt, np.float64))


def weighted_curves(items: RankedItems, weights: np.ndarray, threshold: np.ndarray | None = None
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Steps 2-3: the pooled PR curve, at the true positives, of every weighting of the scenes.

    Args:
        items: from `rank_items`. weights: (R, S) multiplicity of each scene in each resample.
        threshold: optional (R,): resample r uses only the items with key >= threshold[r] (NaN: none).
    Returns:
        precision (R, P), recall (R, P) (0 where there is no ground truth) and num_gt (R,).

    The count tables are linear in the items, so they are kept as "first point" counts (S, P + 1), the cumulative
    sum over points is taken after the product with the weights, and for thresholds taken in decreasing order
    each group of resamples only adds the items its lower threshold lets in.
    """
    s, p, r = len(items.num_gt), len(items.point_score), len(weights)
    cell = items.scene * (p + 1) + items.first_point                             # (n,) item's first (scene, point)
    order = np.argsort(-items.key, kind="stable")                                  # items by decreasing key
    if threshold is None:
        groups = [(np.ones(r, bool), len(order))]
    else:
        levels = np.unique(threshold[~np.isnan(threshold)])[::-1]                  # decreasing thresholds
        groups = [(threshold == t, int(np.searchsorted(-items.key[order], -t, side="right"))) for t in levels]
    first_tp, first_all = np.zeros(s * (p + 1)), np.zeros(s * (p + 1))           # counts of included items
    tp, total = np.zeros((r, p + 1)), np.zeros((r, p + 1))
    done = 0
    for rows, upto in groups:
        new = order[done:upto]                                                      # items this threshold adds
        np.add.at(first_all, cell[new], 1.0)
        np.add.at(first_tp, cell[new[items.is_tp[new]]], 1.0)
        done = upto
        tp[rows] = weights[rows] @ first_tp.reshape(s, p + 1)                      # (R', P + 1)
        total[rows] = weights[rows] @ first_all.reshape(s, p + 1)
    tp, total = tp.cumsum(axis=1)[:, :p], total.cumsum(axis=1)[:, :p]              # (R, P) items scoring >= point
    num_gt = weights @ items.num_gt                                                 # (R,)
    precision = tp / np.maximum(total, 1)
    recall = np.where(num_gt[:, None] > 0, tp / np.maximum(num_gt, 1)[:, None], 0.0)
    return precision, recall, num_gt
