"""Metrics of DeTra's paper (§4 "Metrics" and supplementary §A "Metrics"), evaluated for every refinement block.

* `detection`   — rotated-BEV-IoU average precision (AP@0.3/0.5/0.7) and its precision-recall curve
* `forecasting` — minADE / minFDE / miss rate / brier-minFDE at K = 1 and 6, at the 80 % recall point
* `occupancy`   — OccAP: detections and forecasts rasterised into a space-time occupancy grid
* `trajap`      — TrajAP: Waymo's soft mAP of trajectories, extended to penalise detection errors
* `evaluate`    — all of them for blocks i = 0 ... B, SPEC §8's JSON and the paper-style table
* `statistics`  — every metric's per-scene sufficient statistics, and the metrics of any weighting of the scenes
* `ranking`     — the pooled PR curve of any weighting of the scenes from per-scene counts (used by `statistics`)
* `bootstrap`   — 95 % intervals from resampling the scenes (`evaluate_blocks(..., bootstrap=R)`)

`inputs` documents the per-scene prediction and target dicts every metric reads.
"""
from minidetra.metrics.bootstrap import percentile_intervals, resample_weights, weights_from_indices
from minidetra.metrics.detection import PRCurve, average_precision, detection_ap, match_detections, pr_curve
from minidetra.metrics.evaluate import (RESULT_KEYS, MetricsConfig, evaluate_blocks, evaluate_split, format_table,
                                        merge_batches, predictions_from_output)
from minidetra.metrics.forecasting import forecasting_metrics, per_object_errors
from minidetra.metrics.occupancy import gt_occupancy, occupancy_ap, pred_occupancy
from minidetra.metrics.statistics import SplitStatistics, metric_samples, split_statistics
from minidetra.metrics.trajap import traj_ap

__all__ = [
    "PRCurve", "average_precision", "detection_ap", "match_detections", "pr_curve",
    "RESULT_KEYS", "MetricsConfig", "evaluate_blocks", "evaluate_split", "format_table", "merge_batches",
    "predictions_from_output", "forecasting_metrics", "per_object_errors",
    "gt_occupancy", "occupancy_ap", "pred_occupancy", "traj_ap",
    "SplitStatistics", "metric_samples", "split_statistics", "percentile_intervals", "resample_weights",
    "weights_from_indices",
]
