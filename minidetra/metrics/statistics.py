"""Per-scene sufficient statistics of every metric of `evaluate_split`, and the metrics of any weighting of scenes.

Every metric pools a split's scenes, and everything it pools is decided scene by scene: which detection matches
which ground truth, which trajectory hits, which occupancy cells are right. `split_statistics` does that once
(the expensive part: rotated IoU, matching, rasterisation) and keeps, per block:

* detections at each IoU threshold: score, TP flag, scene, #GT per scene (`ranking.RankedItems`);
* OccAP: each scene's TP / FP cell counts at the 100 thresholds and its occupied cells;
* TrajAP: for each (IoU, horizon, bucket), each scene's trajectories with score, detection score and soft-TP
  label (the first hit of a ground truth among the F modes of the one detection matched to it; other hits are
  dropped), and its counted ground truths;
* forecasting: every true positive at IoU 0.5 whose ground truth has a future, with its detection score, bucket
  and per-object errors (`per_object_errors`).

`metric_samples(stats, weights)` then gives every metric for R weightings of the scenes at once (weights (R, S):
how often each scene is drawn), recomputing only the pooling: the detection thresholds (max-F1 for TrajAP, 80 %
recall for forecasting), the curves and the means. A scene drawn twice counts twice -- its ground truths too, as
new objects (the soft-mAP labels are per scene). `evaluate_split` is the weighting "every scene once", so the
point estimate and the bootstrap (`minidetra.metrics.bootstrap`) share this one code path; tests check it against
the plain pooled functions (`detection_ap`, `occupancy_ap`, `traj_ap`, `forecasting_metrics`).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from minidetra.metrics.detection import first_reaching, interpolated_ap, max_f1_index, split_matches
from minidetra.metrics.forecasting import (BUCKETS, METRIC_KEYS, bucket_means, matched_objects, mean_of_buckets,
                                           per_object_errors)
from minidetra.metrics.inputs import load_split, split_ious
from minidetra.metrics.occupancy import occupancy_ap_from_counts, scene_occupancy_counts
from minidetra.metrics.ranking import RankedItems, rank_items, weighted_curves
from minidetra.metrics.trajap import current_speed, scene_trajectories, soft_true_positives


@dataclass(frozen=True)
class SplitStatistics:
    """What the metrics of one block need from a split, scene by scene (see the module docstring).

    cfg: the `MetricsConfig`; detections: IoU -> ranked detections; occupancy: (tp (S, K), fp (S, K),
    occupied (S,)) or None; trajectories: "3s@0.5/static" -> (IoU, ranked trajectories keyed by detection score);
    forecasting: {"scene", "score", "dynamic": (n,), and each of METRIC_KEYS: (n,) per-object values}.
    """
    cfg: Any
    num_scenes: int
    detections: dict[float, RankedItems]
    forecasting: dict[str, np.ndarray]
    occupancy: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
    trajectories: dict[str, tuple[float, RankedItems]] = field(default_factory=dict)


def _cat(parts: list[np.ndarray], dtype: Any = np.float64) -> np.ndarray:
    """np.concatenate that also takes an empty list (a split without scenes)."""
    return np.concatenate(parts) if parts else np.zeros(0, dtype)


def _detections(preds: list[dict], tgts: list[dict], match: list[np.ndarray]) -> RankedItems:
    return rank_items(_cat([p["scores"] for p in preds]), _cat([m >= 0 for m in match], bool),
                      _cat([np.full(len(p["scores"]), s) for s, p in enumerate(preds)], np.int64),
                      [len(t["boxes"]) for t in tgts])


def _forecast_objects(preds: list[dict], tgts: list[dict], match: list[np.ndarray], cfg: Any) -> dict:
    parts: dict[str, list] = {k: [] for k in ("scene", "score", "dynamic", "traj", "probs", "gt", "valid")}
    for s, (p, t, m) in enumerate(zip(preds, tgts, match)):
        det, g = matched_objects(p, t, m)                                          # every score, filtered later
        for key, value in (("scene", np.full(len(det), s)), ("score", p["scores"][det]), ("dynamic", t["dynamic"][g]),
                           ("traj", p["traj"][det, ..., :2]), ("probs", p["mode_probs"][det]),
                           ("gt", t["futures"][g]), ("valid", t["future_valid"][g])):
            parts[key].append(value)
    if not preds:
        return {k: np.zeros(0) for k in ("scene", "score", "dynamic", *METRIC_KEYS)}
    cat = {k: np.concatenate(v) for k, v in parts.items()}
    errors = per_object_errors(cat["traj"], cat["probs"], cat["gt"], cat["valid"], k=6,
                               miss_threshold=cfg.miss_threshold)
    return {"scene": cat["scene"].astype(np.int64), "score": cat["score"], "dynamic": cat["dynamic"], **errors}


def _trajectories(preds: list[dict], tgts: list[dict], match: list[np.ndarray], speeds: list[np.ndarray],
                  horizon: float, cfg: Any, dynamic: bool) -> RankedItems:
    index = int(round(horizon / cfg.future_dt)) - 1
    if tgts and not 0 <= index < tgts[0]["futures"].shape[1]:
        raise ValueError(f"horizon {horizon} s is beyond the {tgts[0]['futures'].shape[1]} future steps")
    cols: dict[str, list] = {"score": [], "is_tp": [], "scene": [], "key": []}
    num_gt = []
    for s, (p, t, m, v) in enumerate(zip(preds, tgts, match, speeds)):
        tr = scene_trajectories(p, t, m, v, index, horizon, dynamic)
        is_tp, keep = soft_true_positives(tr["score"], tr["gt"], tr["hit"])      # per scene: see module docstring
        for key, value in (("score", tr["score"]), ("is_tp", is_tp), ("scene", np.full(len(keep), s)),
                           ("key", tr["det_score"])):
            cols[key].append(value[keep])
        num_gt.append(tr["num_gt"])
    cat = {k: _cat(v) for k, v in cols.items()}
    return rank_items(cat["score"], cat["is_tp"].astype(bool), cat["scene"], num_gt, key=cat["key"])


def split_statistics(predictions: list, targets: list, cfg: Any, forecasting_only: bool = False) -> SplitStatistics:
    """The statistics of one block's predictions on a split (per-scene dicts, see `minidetra.metrics.inputs`).

    cfg: a `MetricsConfig`. forecasting_only: keep only what the forecasting metrics need (no OccAP, TrajAP).
    """
    preds, tgts = load_split(predictions, targets)
    ious = split_ious(preds, tgts)                                                # rotated IoU, once per scene
    needed = {cfg.forecast_iou} if forecasting_only else {*cfg.ap_ious, *cfg.traj_ious, cfg.forecast_iou}
    matches = {thr: split_matches(preds, tgts, ious, thr) for thr in sorted(needed)}
    detections = {thr: _detections(preds, tgts, m) for thr, m in matches.items()}
    forecasting = _forecast_objects(preds, tgts, matches[cfg.forecast_iou], cfg)
    if forecasting_only:
        return SplitStatistics(cfg, len(preds), detections, forecasting)
    thresholds = np.linspace(0.0, 1.0, cfg.occ_thresholds)
    counts = [scene_occupancy_counts(p, t, cfg.roi_half, cfg.occ_cell, thresholds) for p, t in zip(preds, tgts)]
    occupancy = (np.array([c[0] for c in counts], np.float64).reshape(len(preds), len(thresholds)),  # (S, K) TP
                 np.array([c[1] for c in counts], np.float64).reshape(len(preds), len(thresholds)),  # (S, K) FP
                 np.array([c[2] for c in counts], np.float64))                                         # (S,)
    speeds = [current_speed(t, cfg.sweep_dt, cfg.future_dt) for t in tgts]
    trajectories = {f"{h:g}s@{thr:g}/{name}": (thr, _trajectories(preds, tgts, matches[thr], speeds, h, cfg, dyn))
                    for thr in cfg.traj_ious for h in cfg.traj_horizons for name, dyn in zip(BUCKETS, (False, True))}
    return SplitStatistics(cfg, len(preds), detections, forecasting, occupancy, trajectories)


def _ap(curve: tuple[np.ndarray, np.ndarray, np.ndarray]) -> np.ndarray:
    precision, recall, num_gt = curve
    return np.where(num_gt > 0, interpolated_ap(precision, recall), np.nan)      # (R,), NaN: no ground truth


def _threshold(items: RankedItems, index: np.ndarray) -> np.ndarray:
    """(R,) score of point `index` of each resample, NaN where the index is -1 (no threshold)."""
    if len(items.point_score) == 0:
        return np.full(len(index), np.nan)
    return np.where(index >= 0, items.point_score[np.maximum(index, 0)], np.nan)


def forecasting_samples(stats: SplitStatistics, weights: np.ndarray) -> dict[str, dict[str, np.ndarray]]:
    """The forecasting metrics of R weightings: {"macro": {key: (R,)}, "static" / "dynamic": {key: (R,),
    "num_objects": (R,)}} for the keys of METRIC_KEYS, NaN where a metric is None."""
    cfg, obj = stats.cfg, stats.forecasting
    precision, recall, num_gt = weighted_curves(stats.detections[cfg.forecast_iou], weights)
    threshold = _threshold(stats.detections[cfg.forecast_iou], first_reaching(recall, cfg.target_recall))
    out = {name: {key: np.full(len(weights), np.nan) for key in METRIC_KEYS} for name in ("macro", *BUCKETS)}
    for name in BUCKETS:
        out[name]["num_objects"] = np.zeros(len(weights))
    for r, thr in enumerate(threshold):
        if np.isnan(thr):
            continue                                                               # recall never reaches 80 %
        w = weights[r, obj["scene"]]                                               # (n,) multiplicity of each object
        sel = (w > 0) & (obj["score"] >= thr)
        w, dyn = w[sel], obj["dynamic"][sel]
        for d, name in enumerate(BUCKETS):
            out[name]["num_objects"][r] = w[dyn == bool(d)].sum()
        for key in METRIC_KEYS:
            means = bucket_means(obj[key][sel], dyn, w)
            for m, name in zip((mean_of_buckets(means), *means), ("macro", *BUCKETS)):
                out[name][key][r] = np.nan if m is None else m
    return out


def metric_samples(stats: SplitStatistics, weights: np.ndarray) -> dict[str, np.ndarray]:
    """Every metric of `evaluate_split` (keys of RESULT_KEYS but "block") for R weightings of the scenes.

    Args:
        stats: from `split_statistics` (not forecasting_only). weights: (R, S) how often each scene counts (ones:
            the split itself, `minidetra.metrics.evaluate.point_metrics`).
    Returns:
        {key: (R,) float array}, NaN where the metric is None.
    """
    cfg = stats.cfg
    if stats.occupancy is None:
        raise ValueError("metric_samples: these statistics are forecasting_only; use forecasting_samples")
    curves = {thr: weighted_curves(items, weights) for thr, items in stats.detections.items()}
    out = {f"ap@{thr:g}": _ap(curves[thr]) for thr in cfg.ap_ious}
    tp, fp, occupied = stats.occupancy
    out["occ_ap"] = occupancy_ap_from_counts(weights @ tp, weights @ fp, weights @ occupied)[2]
    det_threshold = {}                                                            # TrajAP step 1, per resample
    for thr in cfg.traj_ious:
        precision, recall, num_gt = curves[thr]
        best = np.where(num_gt > 0, max_f1_index(precision, recall), -1)         # -1: no ground truth
        det_threshold[thr] = _threshold(stats.detections[thr], best)
    combos = [_ap(weighted_curves(items, weights, det_threshold[thr])) for thr, items in stats.trajectories.values()]
    combos = np.stack(combos, axis=-1) if combos else np.full((len(weights), 0), np.nan)   # (R, combinations)
    # TrajAP is the mean over the combinations that have ground truth (as in `traj_ap`)
    out["traj_ap"] = np.array([np.mean(row[~np.isnan(row)]) if (~np.isnan(row)).any() else np.nan for row in combos])
    out.update(forecasting_samples(stats, weights)["macro"])
    return out


def as_metric(value: float) -> float | None:
    """A sample as a JSON metric: a float, or None for NaN (undefined)."""
    return None if np.isnan(value) else float(value)
