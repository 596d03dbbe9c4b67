"""Forecasting metrics of detected objects: minADE, minFDE, miss rate, brier-minFDE (paper §4 "Metrics").

The definitions follow Argoverse 2 Motion Forecasting. For one object with ground-truth future positions
g_t and one predicted mode with waypoints y_t (metres, ego frame):

    ADE = mean_t ||y_t - g_t||,     FDE = ||y_T - g_T||

For K modes, the *best* mode is the one with the smallest FDE (AV2's definition); minFDE is its FDE, minADE its
ADE, and brier-minFDE = minFDE + (1 - p_best)^2 adds a penalty for giving the best mode little probability.
K = 1 considers only the most probable mode. A miss is FDE of the chosen mode > 2.0 m (strictly), and the
miss rate (MR) is the fraction of objects that miss.

Which objects count (detection and forecasting are evaluated jointly):
1. Pool the detections of the split and find the score threshold at which recall at IoU 0.5 first reaches
   80 %; keep detections with score >= threshold. If recall never reaches 80 %, every metric is None ("n/a").
2. A kept detection that matched a ground truth (greedy matching by score, IoU >= 0.5, as in AP) is a true
   positive; its forecasts are compared with that ground truth's future.
3. Objects are bucketed by the scene's `dynamic` flag (moves more than 1 m over the horizon); each metric is
   averaged per bucket and the two bucket means are averaged (macro average). An empty bucket is left out.

Differences from the paper / AV2, both because the toy data can lose track of an object before 5 s:
* only valid ground-truth steps count: ADE averages over the valid steps and FDE is measured at the *last
  valid* step (objects with no valid future step are skipped);
* K = 6 means the 6 most probable modes (all modes when F <= 6); probabilities are not renormalised.
"""
from __future__ import annotations

import numpy as np

from minidetra.metrics.detection import (detection_curve, operating_threshold, split_matches)
from minidetra.metrics.inputs import load_split, split_ious

METRIC_KEYS = ("mr@1", "mr@6", "ade@1", "ade@6", "fde@1", "fde@6", "bfde@6")
BUCKETS = ("static", "dynamic")        # the two buckets, in the order of `bucket_means`


def displacement_errors(traj: np.ndarray, gt: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """ADE and FDE of every mode of every object, over valid ground-truth steps.

    Args:
        traj: (N, F, Tf, >=2) predicted waypoints (only x, y are used). gt: (N, Tf, >=2) ground-truth futures.
        valid: (N, Tf) bool; every object needs at least one valid step.
    Returns:
        ade, fde: (N, F) in metres; FDE at each object's last valid step.

    err_t = ||traj_t[:2] - gt_t[:2]|| per object, mode and step; ADE is its mean over the object's valid steps,
    FDE its value at the object's last valid step (later invalid steps are ignored). No Python loops over
    objects or modes; N = 0 gives (0, F) arrays.
    """
    if len(traj) and not valid.any(axis=1).all():
        raise ValueError("displacement_errors: every object needs at least one valid future step")
    ### BEGIN SOLUTION forecasting_metrics
    err = np.linalg.norm(traj[..., :2] - gt[:, None, :, :2], axis=-1)        # (N, F, Tf)
    w = valid[:, None, :].astype(np.float64)                                 # (N, 1, Tf)
    ade = (err * w).sum(-1) / np.maximum(w.sum(-1), 1.0)                     # (N, F)
    last = valid.shape[1] - 1 - np.argmax(valid[:, ::-1], axis=1)            # (N,) last valid index
    fde = np.take_along_axis(err, last[:, None, None], axis=2)[..., 0]       # (N, F)
    return ade, fde
    ### END SOLUTION


def per_object_errors(traj: np.ndarray, mode_probs: np.ndarray, gt: np.ndarray, valid: np.ndarray,
                      k: int = 6, miss_threshold: float = 2.0) -> dict[str, np.ndarray]:
    """The K = 1 and K = k metrics of each object (before averaging).

    Args:
        traj: (N, F, Tf, >=2); mode_probs: (N, F); gt: (N, Tf, >=2); valid: (N, Tf).
    Returns:
        dict of (N,) arrays with the keys of METRIC_KEYS ("mr@*" are 0/1 misses).

    From `displacement_errors`: K = 1 uses the most probable mode (argmax of mode_probs, the first on ties);
    K = k uses the *best* of the k most probable modes (stable sort by decreasing probability; k is capped at
    F), the one with the smallest FDE. For each chosen mode: "ade@*" its ADE, "fde@*" its FDE, "mr@*" 1.0 if
    its FDE > miss_threshold (strictly) else 0.0, and "bfde@6" = FDE_best + (1 - p_best)^2 with p_best the
    probability of the best mode. (The keys say 6 for K = k.)
    """
    ### BEGIN SOLUTION forecasting_metrics
    ade, fde = displacement_errors(traj, gt, valid)                          # (N, F) each
    rows = np.arange(len(traj))
    top1 = np.argmax(mode_probs, axis=1)                                     # (N,) most probable mode
    k = min(k, mode_probs.shape[1])
    topk = np.argsort(-mode_probs, axis=1, kind="stable")[:, :k]             # (N, k)
    best = topk[rows, np.argmin(np.take_along_axis(fde, topk, axis=1), axis=1)]  # (N,) min-FDE mode among top k
    return {
        "mr@1": (fde[rows, top1] > miss_threshold).astype(np.float64),
        "mr@6": (fde[rows, best] > miss_threshold).astype(np.float64),
        "ade@1": ade[rows, top1], "ade@6": ade[rows, best],
        "fde@1": fde[rows, top1], "fde@6": fde[rows, best],
        "bfde@6": fde[rows, best] + (1.0 - mode_probs[rows, best]) ** 2,
    }
    ### END SOLUTION


def bucket_means(values: np.ndarray, dynamic: np.ndarray, weights: np.ndarray | None = None
                 ) -> tuple[float | None, float | None]:
    """(static mean, dynamic mean) of per-object values, None for an empty bucket.

    weights: optional (n,) object multiplicities (a scene drawn twice by the bootstrap counts twice); a bucket
    whose weights sum to 0 is empty.
    """
    means = []
    for d in (False, True):
        sel = dynamic == d
        if weights is None:
            means.append(float(values[sel].mean()) if sel.any() else None)
        else:
            w = weights[sel]
            total = w.sum()
            means.append(float((w * values[sel]).sum() / total) if total > 0 else None)
    return means[0], means[1]


def mean_of_buckets(means: tuple[float | None, float | None]) -> float | None:
    """The macro average of `bucket_means`' output: the mean of the non-empty buckets' means, None if both empty."""
    present = [m for m in means if m is not None]
    return float(np.mean(present)) if present else None


def macro_average(values: np.ndarray, dynamic: np.ndarray, weights: np.ndarray | None = None) -> float | None:
    """Mean of the static bucket and mean of the dynamic bucket, averaged; empty buckets are left out."""
    return mean_of_buckets(bucket_means(values, dynamic, weights))


def matched_objects(pred: dict, tgt: dict, match: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The detections of one scene that matched a ground truth with a valid future step (step 2, any score).

    Returns (detection index (n,), ground-truth index (n,)), detections in increasing index.
    """
    det = np.nonzero(match >= 0)[0]
    det = det[tgt["future_valid"].any(axis=1)[match[det]]]
    return det, match[det]


def forecasting_metrics(predictions: list, targets: list, iou_threshold: float = 0.5, target_recall: float = 0.8,
                        miss_threshold: float = 2.0, ious: list[np.ndarray] | None = None) -> dict:
    """minADE / minFDE / MR / brier-minFDE at K = 1 and 6 at the 80 % recall operating point, over a split.

    Args:
        predictions / targets: per-scene dicts (see `minidetra.metrics.inputs`).
        iou_threshold: IoU for true positives and for the recall of the operating point (0.5).
        target_recall: recall that fixes the score threshold (0.8).
        ious: optional per-scene IoU matrices (default: rotated BEV IoU).
    Returns:
        dict with the keys of METRIC_KEYS (metres, miss rates in [0, 1]; None when recall never reaches
        `target_recall` or no true positive has a valid future), "threshold" (the score threshold or None)
        "num_objects" (true positives evaluated, per bucket: {"static": n, "dynamic": n}) and, when any object
        was evaluated, "by_bucket" ({"static": {...}, "dynamic": {...}}: each metric's mean within one bucket,
        None for an empty bucket).
    """
    preds, tgts = load_split(predictions, targets)
    ious = split_ious(preds, tgts) if ious is None else ious
    threshold = operating_threshold(detection_curve(preds, tgts, ious, iou_threshold), target_recall)
    out: dict = {key: None for key in METRIC_KEYS}
    out.update(threshold=threshold, num_objects={"static": 0, "dynamic": 0})
    if threshold is None:
        return out
    traj, probs, gt, valid, dyn = [], [], [], [], []
    for p, t, match in zip(preds, tgts, split_matches(preds, tgts, ious, iou_threshold)):
        det, g = matched_objects(p, t, match)
        keep = p["scores"][det] >= threshold                                 # true positives above threshold
        det, g = det[keep], g[keep]
        traj.append(p["traj"][det, ..., :2]); probs.append(p["mode_probs"][det])
        gt.append(t["futures"][g]); valid.append(t["future_valid"][g]); dyn.append(t["dynamic"][g])
    dyn = np.concatenate(dyn)
    out["num_objects"] = {"static": int((~dyn).sum()), "dynamic": int(dyn.sum())}
    if len(dyn) == 0:
        return out
    errors = per_object_errors(np.concatenate(traj), np.concatenate(probs), np.concatenate(gt),
                               np.concatenate(valid), k=6, miss_threshold=miss_threshold)
    out.update({key: macro_average(errors[key], dyn) for key in METRIC_KEYS})
    # the two buckets on their own (the macro average above is their mean): {"static": {...}, "dynamic": {...}}
    means = {key: bucket_means(errors[key], dyn) for key in METRIC_KEYS}
    out["by_bucket"] = {name: {key: means[key][d] for key in METRIC_KEYS} for d, name in enumerate(BUCKETS)}
    return out
