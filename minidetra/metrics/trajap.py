"""Trajectory average precision, TrajAP (paper supplementary §A "Metrics", paragraph TrajAP).

TrajAP is the Waymo Open Motion "soft mAP", extended so that detection errors count too. For one IoU
threshold, one horizon (3 s or 5 s) and one bucket (static or dynamic objects):

1. Detections: pool the split's detections, find the score that maximises detection F1 at this IoU threshold
   and keep the detections with score >= it. Match them to ground truth greedily by score (as in AP).
2. Every kept detection n contributes F trajectories, one per mode f, with score c_n * pi_nf.
3. A trajectory is a **hit** when its detection matched a ground truth g and its waypoint at the horizon is
   close to g's pose there, measured in g's heading frame (Waymo's trajectory match):

       [lon, lat] = R(-theta_g) (y_h - g_h),   hit  <=>  |lat| <= s * lat_thr  and  |lon| <= s * lon_thr

   with (lat_thr, lon_thr) = (1.0, 2.0) m at 3 s and (1.8, 3.6) m at 5 s, and a speed scale s = 0.5 below
   1.4 m/s, 1.0 above 11 m/s, linear in between, from g's current speed (slow objects need tighter forecasts).
4. Ranking all trajectories of the split by score: the first hit of each ground truth is a true positive;
   later hits of an already-claimed ground truth are *ignored* (this is what makes the mAP "soft"); every other
   trajectory (unmatched detection, or matched but not a hit) is a false positive. Recall counts the bucket's
   ground truths with a valid pose at the horizon.
5. Bucket: objects of the other bucket are "ignore" labels, and trajectories whose detection matched an
   ignored object are dropped (neither TP nor FP). AP uses the same 101-point envelope as detection AP.

TrajAP is the macro average over {3 s, 5 s} x {IoU 0.5, 0.7} x {static, dynamic} (combinations without any
ground truth are left out).

Differences from the paper / Waymo: the current speed comes from the history (displacement over the H sweeps;
the first future step when no history is given). A ground truth whose pose at the horizon is not valid is
treated like an ignored object for that horizon. Waymo integrates its own PR curve; we reuse detection's
101-point interpolation.
"""
from __future__ import annotations

import numpy as np

from minidetra.metrics.detection import (average_precision, detection_curve, max_f1_threshold, pr_curve,
                                         split_matches, PRCurve)
from minidetra.metrics.inputs import load_split, split_ious

# (lateral, longitudinal) miss thresholds of the Waymo Open Motion metrics, metres, by horizon in seconds.
BASE_THRESHOLDS: dict[float, tuple[float, float]] = {3.0: (1.0, 2.0), 5.0: (1.8, 3.6)}


def speed_scale(speed: np.ndarray) -> np.ndarray:
    """Waymo's threshold scale: 0.5 below 1.4 m/s, 1.0 above 11 m/s, linear in between. (M,) -> (M,)."""
    return np.clip(0.5 + 0.5 * (np.asarray(speed, np.float64) - 1.4) / (11.0 - 1.4), 0.5, 1.0)


def miss_thresholds(speed: np.ndarray, horizon_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Scaled (lateral, longitudinal) thresholds in metres for ground truths moving at `speed` (m/s)."""
    if horizon_s not in BASE_THRESHOLDS:
        raise ValueError(f"no TrajAP thresholds for a {horizon_s} s horizon; known: {sorted(BASE_THRESHOLDS)}")
    lat, lon = BASE_THRESHOLDS[horizon_s]
    s = speed_scale(speed)
    return lat * s, lon * s


def current_speed(target: dict, sweep_dt: float = 0.1, future_dt: float = 0.5) -> np.ndarray:
    """(M,) speed in m/s at t = 0: displacement over the history, else towards the first future step."""
    if "history" in target and target["history"].shape[1] >= 2:
        hist = target["history"]                                                   # (M, H, 3), last = t = 0
        return np.linalg.norm(hist[:, -1, :2] - hist[:, 0, :2], axis=-1) / ((hist.shape[1] - 1) * sweep_dt)
    step = np.linalg.norm(target["futures"][:, 0, :2] - target["boxes"][:, :2], axis=-1) / future_dt
    return np.where(target["future_valid"][:, 0], step, 0.0)


def trajectory_hits(pred_xy: np.ndarray, gt_pose: np.ndarray, lat_thr: np.ndarray, lon_thr: np.ndarray
                    ) -> np.ndarray:
    """Waymo's trajectory match at one horizon.

    Args:
        pred_xy: (D, F, 2) predicted waypoints at the horizon. gt_pose: (D, 3) ground-truth pose (x, y, theta)
        at the horizon. lat_thr, lon_thr: (D,) thresholds in metres.
    Returns:
        (D, F) bool: True when |lateral| <= lat_thr and |longitudinal| <= lon_thr in the ground truth's frame.
    """
    err = pred_xy - gt_pose[:, None, :2]                                           # (D, F, 2)
    c, s = np.cos(gt_pose[:, None, 2]), np.sin(gt_pose[:, None, 2])                # (D, 1)
    lon = err[..., 0] * c + err[..., 1] * s                                        # (D, F) along the heading
    lat = -err[..., 0] * s + err[..., 1] * c                                       # (D, F) to the left
    return (np.abs(lat) <= lat_thr[:, None]) & (np.abs(lon) <= lon_thr[:, None])


def soft_true_positives(scores: np.ndarray, gt_id: np.ndarray, hit: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Soft-mAP labels of pooled trajectories: (is_tp, keep), both (D,) bool.

    The highest-scored hit of each ground truth is a TP; other hits of it are dropped (keep = False); the rest
    are false positives. gt_id: (D,) split-wide ground-truth id of the trajectory's detection (-1: none).
    """
    order = np.argsort(-scores, kind="stable")
    is_tp, keep = np.zeros(len(scores), bool), np.ones(len(scores), bool)
    hits = order[hit[order] & (gt_id[order] >= 0)]                                 # hits, best first
    _, first = np.unique(gt_id[hits], return_index=True)
    is_tp[hits[first]] = True
    keep[hits] = False
    keep[hits[first]] = True
    return is_tp, keep


def scene_trajectories(pred: dict, tgt: dict, match: np.ndarray, speed: np.ndarray, horizon_index: int,
                       horizon_s: float, dynamic: bool) -> dict:
    """One scene's trajectories in one (horizon, bucket) evaluation, before the detection threshold (steps 2, 3, 5).

    Args:
        pred, tgt: converted dicts; match: (N,) ground truth of each detection (-1: none); speed: (M,) m/s.
    Returns:
        {"det_score", "score", "gt", "hit": (D * F,) each -- the detection's confidence, c_n * pi_nf, the scene's
         ground-truth index (-1: none) and the hit flag of every mode of the D detections not matched to an
         ignored object, detection-major; "num_gt": ground truths this evaluation counts}.
    """
    counted = (tgt["dynamic"] == dynamic) & tgt["future_valid"][:, horizon_index]  # (M,) GT in this evaluation
    kept = np.ones(len(match), bool)
    if len(counted):
        kept &= (match < 0) | counted[np.maximum(match, 0)]                       # drop matches to ignored GT
    g = match[kept]                                                                # (D,) GT index, -1 = none
    f = pred["mode_probs"].shape[1]
    h = np.zeros((len(g), f), bool)                                                # (D, F) hits
    on = g >= 0
    if on.any():
        lat, lon = miss_thresholds(speed[g[on]], horizon_s)
        h[on] = trajectory_hits(pred["traj"][kept][on, :, horizon_index, :2], tgt["futures"][g[on], horizon_index],
                                lat, lon)
    return {"det_score": np.repeat(pred["scores"][kept], f),
            "score": (pred["scores"][kept, None] * pred["mode_probs"][kept]).ravel(),     # (D * F,)
            "gt": np.repeat(g, f), "hit": h.ravel(), "num_gt": int(counted.sum())}


def trajectory_curve(preds: list[dict], tgts: list[dict], matches: list[np.ndarray], det_threshold: float | None,
                     horizon_index: int, horizon_s: float, dynamic: bool, speeds: list[np.ndarray]) -> PRCurve:
    """Pooled soft-AP PR curve of one (IoU, horizon, bucket) combination of converted scenes."""
    scores, gt_id, hit, num_gt, offset = [], [], [], 0, 0
    for p, t, match, speed in zip(preds, tgts, matches, speeds):
        tr = scene_trajectories(p, t, match, speed, horizon_index, horizon_s, dynamic)
        num_gt += tr["num_gt"]
        kept = tr["det_score"] >= det_threshold if det_threshold is not None else np.zeros(len(tr["gt"]), bool)
        g = tr["gt"][kept]
        scores.append(tr["score"][kept])
        gt_id.append(np.where(g >= 0, g + offset, -1))                             # split-wide ground-truth ids
        hit.append(tr["hit"][kept])
        offset += len(t["boxes"])
    scores, gt_id, hit = (np.concatenate(x) if x else np.zeros(0) for x in (scores, gt_id, hit))
    is_tp, keep = soft_true_positives(scores, gt_id.astype(np.int64), hit.astype(bool))
    return pr_curve(scores[keep], is_tp[keep], num_gt)


def traj_ap(predictions: list, targets: list, iou_thresholds: tuple[float, ...] = (0.5, 0.7),
            horizons_s: tuple[float, ...] = (3.0, 5.0), future_dt: float = 0.5, sweep_dt: float = 0.1,
            ious: list[np.ndarray] | None = None) -> dict:
    """TrajAP over a split.

    Args:
        predictions / targets: per-scene dicts (see `minidetra.metrics.inputs`).
        iou_thresholds, horizons_s: the combinations to average; future_dt: seconds per future step (horizon
        3 s -> step index 3 / 0.5 - 1 = 5); sweep_dt: seconds between history sweeps.
        ious: optional per-scene IoU matrices (default: rotated BEV IoU).
    Returns:
        {"traj_ap": macro average or None, "per_combo": {"3s@0.5/static": AP or None, ...},
         "det_threshold": {iou: max-F1 score threshold or None}}.
    """
    preds, tgts = load_split(predictions, targets)
    ious = split_ious(preds, tgts) if ious is None else ious
    speeds = [current_speed(t, sweep_dt, future_dt) for t in tgts]
    per_combo, det_thresholds = {}, {}
    for iou_thr in iou_thresholds:
        det_thr = max_f1_threshold(detection_curve(preds, tgts, ious, iou_thr))
        det_thresholds[iou_thr] = det_thr
        matches = split_matches(preds, tgts, ious, iou_thr)
        for horizon in horizons_s:
            index = int(round(horizon / future_dt)) - 1
            if tgts and not 0 <= index < tgts[0]["futures"].shape[1]:
                raise ValueError(f"horizon {horizon} s is beyond the {tgts[0]['futures'].shape[1]} future steps")
            for name, dynamic in (("static", False), ("dynamic", True)):
                curve = trajectory_curve(preds, tgts, matches, det_thr, index, horizon, dynamic, speeds)
                per_combo[f"{horizon:g}s@{iou_thr:g}/{name}"] = average_precision(curve)
    values = [v for v in per_combo.values() if v is not None]
    return {"traj_ap": float(np.mean(values)) if values else None, "per_combo": per_combo,
            "det_threshold": det_thresholds}
