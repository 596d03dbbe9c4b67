"""Detection average precision at rotated BEV IoU thresholds (paper §4 "Metrics"; SPEC §4).

The recipe, pooled over every scene of a split (not averaged per scene):

1. In each scene, sort the detections by confidence and let each one take the still-unmatched ground truth
   it overlaps most, provided that IoU >= threshold (greedy matching by score). A detection that takes a
   ground truth is a true positive (TP), every other detection a false positive (FP).
2. Pool all detections of the split and sort them by confidence. Walking down the list gives, at every
   distinct score s, precision(s) = TP / (TP + FP) and recall(s) = TP / #GT for the detections with score >= s.
3. Make precision monotone from the right (the "envelope": p_env(r) = max over r' >= r of p(r')) and average
   it over 101 evenly spaced recall points r = 0, 0.01, ..., 1, with precision 0 beyond the last recall:

       AP = 1/101 * sum_{k=0}^{100} p_env(k / 100)

The same machinery (`pr_curve`, `average_precision`) is reused by TrajAP, and `match_detections` by the
forecasting metrics, so "true positive" means the same thing everywhere.

Differences from the paper / the references: ties in confidence form one point of the curve (all detections
with the same score enter together), so a metric does not depend on the order of tied detections.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from minidetra.metrics.inputs import load_split, split_ious

RECALL_POINTS = np.arange(101) / 100.0      # r = 0, 0.01, ..., 1
_EPS = 1e-9                                 # float slack when comparing recalls with recall points


@dataclass(frozen=True)
class PRCurve:
    """A precision-recall curve, one point per distinct confidence (highest first).

    thresholds (P,): the score s of each point (keep detections with score >= s);
    precision, recall (P,): at that threshold; num_gt: ground truths the recall is counted against.
    """
    thresholds: np.ndarray
    precision: np.ndarray
    recall: np.ndarray
    num_gt: int


def match_detections(scores: np.ndarray, ious: np.ndarray, iou_threshold: float) -> np.ndarray:
    """Greedy matching by score of one scene.

    Args:
        scores: (N,) detection confidences. ious: (N, M) IoU of every detection with every ground truth.
        iou_threshold: minimum IoU for a match (inclusive).
    Returns:
        (N,) int64: the index of the ground truth each detection matched, or -1 (a false positive).
    """
    n, m = ious.shape
    if scores.shape != (n,):
        raise ValueError(f"match_detections: scores {scores.shape} do not fit ious {ious.shape}")
    matched = np.full(n, -1, dtype=np.int64)
    taken = np.zeros(m, dtype=bool)
    for i in np.argsort(-scores, kind="stable"):       # most confident first
        if m == 0:
            break
        cand = np.where(taken, -1.0, ious[i])          # (M,) IoU with the still-free ground truths
        j = int(np.argmax(cand))
        if cand[j] >= iou_threshold:
            matched[i], taken[j] = j, True
    return matched


def pr_curve(scores: np.ndarray, is_tp: np.ndarray, num_gt: int) -> PRCurve:
    """Precision and recall at every distinct score of pooled detections.

    Args:
        scores: (D,) confidences of all detections of a split. is_tp: (D,) bool. num_gt: number of ground truths.
    """
    scores, is_tp = np.asarray(scores, np.float64), np.asarray(is_tp, bool)
    order = np.argsort(-scores, kind="stable")
    s, tp = scores[order], is_tp[order]
    tp_cum = np.cumsum(tp)                                   # (D,)
    fp_cum = np.cumsum(~tp)                                  # (D,)
    last = np.r_[s[1:] != s[:-1], True] if len(s) else np.zeros(0, bool)   # last detection of each score
    tp_cum, fp_cum = tp_cum[last], fp_cum[last]
    precision = tp_cum / np.maximum(tp_cum + fp_cum, 1)
    recall = tp_cum / num_gt if num_gt > 0 else np.zeros_like(precision)
    return PRCurve(thresholds=s[last], precision=precision, recall=recall, num_gt=int(num_gt))


def precision_envelope(precision: np.ndarray) -> np.ndarray:
    """Precision made monotone from the right along the last axis: env[..., i] = max(precision[..., i:])."""
    return np.maximum.accumulate(precision[..., ::-1], axis=-1)[..., ::-1] if precision.shape[-1] else precision


def interpolated_ap(precision: np.ndarray, recall: np.ndarray) -> np.ndarray:
    """101-point interpolated AP of one or many PR curves given as arrays (step 3 above).

    Args:
        precision, recall: (..., P) points of each curve, recall non-decreasing along the last axis.
    Returns:
        (...,) AP in [0, 1] (0 for curves without points).

    Recall point r_k takes the envelope at the first point i with recall_i >= r_k, that is the point where
    `reached` (how many recall points are covered) first exceeds k; recall points never reached take 0. So the
    101 values p_k are the envelope of point i repeated (reached_i - reached_{i-1}) times, then zeros.
    """
    lead, p = precision.shape[:-1], precision.shape[-1]
    num = len(RECALL_POINTS)
    if p == 0:
        return np.zeros(lead)
    prec, rec = precision.reshape(-1, p), recall.reshape(-1, p)                  # (C, P) C curves
    env = precision_envelope(prec)                                               # (C, P)
    reached = np.searchsorted(RECALL_POINTS - _EPS, rec, side="right")          # (C, P) recall points covered
    repeats = np.c_[np.diff(reached, axis=1, prepend=0), num - reached[:, -1]]   # (C, P + 1)
    values = np.c_[env, np.zeros(len(env))]                                      # (C, P + 1)
    p_k = np.repeat(values.ravel(), repeats.ravel()).reshape(-1, num)            # (C, 101)
    return p_k.mean(axis=1).reshape(lead)


def average_precision(curve: PRCurve) -> float | None:
    """101-point interpolated AP of a PR curve; None when there is no ground truth (AP undefined)."""
    if curve.num_gt == 0:
        return None
    return float(interpolated_ap(curve.precision, curve.recall))


def first_reaching(recall: np.ndarray, target_recall: float) -> np.ndarray:
    """Index of the first point whose recall reaches `target_recall`, -1 if none: (..., P) -> (...,) int."""
    hit = recall >= target_recall - _EPS                                          # (..., P)
    if hit.shape[-1] == 0:
        return np.full(hit.shape[:-1], -1)
    return np.where(hit.any(axis=-1), np.argmax(hit, axis=-1), -1)


def max_f1_index(precision: np.ndarray, recall: np.ndarray) -> np.ndarray:
    """Index of the point of highest F1 = 2PR / (P + R) (the first on ties), -1 without points: (..., P) -> (...,)."""
    if precision.shape[-1] == 0:
        return np.full(precision.shape[:-1], -1)
    p, r = precision, recall
    f1 = np.where(p + r > 0, 2 * p * r / np.maximum(p + r, 1e-12), 0.0)          # (..., P)
    return np.argmax(f1, axis=-1)


def operating_threshold(curve: PRCurve, target_recall: float) -> float | None:
    """The highest score at which recall first reaches `target_recall`; None if it never does."""
    i = int(first_reaching(curve.recall, target_recall))
    return float(curve.thresholds[i]) if i >= 0 else None


def max_f1_threshold(curve: PRCurve) -> float | None:
    """The score that maximises F1 = 2PR / (P + R) (the highest such score on ties); None without detections."""
    if len(curve.thresholds) == 0 or curve.num_gt == 0:
        return None
    return float(curve.thresholds[int(max_f1_index(curve.precision, curve.recall))])


def split_matches(preds: list[dict], tgts: list[dict], ious: list[np.ndarray], iou_threshold: float
                  ) -> list[np.ndarray]:
    """`match_detections` for every scene: a list of (N_s,) ground-truth indices (-1 = false positive)."""
    return [match_detections(p["scores"], iou, iou_threshold) for p, iou in zip(preds, ious)]


def detection_curve(preds: list[dict], tgts: list[dict], ious: list[np.ndarray], iou_threshold: float) -> PRCurve:
    """Pooled PR curve of already-converted scenes (see `minidetra.metrics.inputs.load_split`)."""
    matches = split_matches(preds, tgts, ious, iou_threshold)
    scores = np.concatenate([p["scores"] for p in preds]) if preds else np.zeros(0)
    is_tp = np.concatenate([mt >= 0 for mt in matches]) if preds else np.zeros(0, bool)
    return pr_curve(scores, is_tp, sum(len(t["boxes"]) for t in tgts))


def detection_ap(predictions: list, targets: list, iou_threshold: float,
                 ious: list[np.ndarray] | None = None) -> tuple[float | None, PRCurve]:
    """AP at one IoU threshold over a split, and its PR curve (for plotting).

    Args:
        predictions / targets: per-scene dicts (see `minidetra.metrics.inputs`).
        iou_threshold: e.g. 0.3, 0.5, 0.7.
        ious: optional per-scene (N_s, M_s) IoU matrices; default: rotated BEV IoU from `minidetra.geometry`.
    Returns:
        (AP in [0, 1] or None without ground truth, PRCurve).
    """
    preds, tgts = load_split(predictions, targets)
    ious = split_ious(preds, tgts) if ious is None else ious
    curve = detection_curve(preds, tgts, ious, iou_threshold)
    return average_precision(curve), curve
