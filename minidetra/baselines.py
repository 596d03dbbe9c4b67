"""Baselines for DeTra's evaluation: the detector alone, and a detect-then-forecast cascade (paper §1, §4).

The paper argues that a cascade -- detect, then forecast from the detections -- loses information that a model
refining detections and forecasts together keeps. Two baselines make that concrete at toy scale, scored with
exactly the metrics of `minidetra.metrics` (so they sit in the same table as DeTra's blocks):

* **header + stationary** -- the initial pose header's boxes with every future equal to the present pose. This
  is DeTra's own block i = 0 (`P^(0)`), so it needs no extra computation: it is the first row of the table.
* **header + constant velocity (the cascade)** -- the same boxes, and a forecast from the LiDAR *motion trail*
  of each box: points of a moving car smear along its heading over the H = 5 sweeps (all sweeps are in the
  t = 0 ego frame). For a box with centre c, heading u = (cos theta, sin theta), length l and width w:

  1) keep the non-ground points (z > `min_height`) near the box;
  2) search the speed v on a grid: for each v, move the box back in time to c + v t_h u for every sweep time
     t_h <= 0 and count the points of sweep h inside it (box enlarged by `pad`; each sweep's count capped at
     the newest sweep's, since a car leaves about as many points in every sweep); of the speeds within
     `tolerance` of the best count, take the contiguous run nearest to v = 0 (standing still wins a tie), and
     in it the middle of its best speeds;
  3) refine by least squares: s_h = a + v t_h, where s_h is the along-heading coordinate of the centroid of the
     points of sweep h inside the box found in 2); when v = 0 was among the good speeds of 2) and the fit gives
     less than `snap_speed`, the car is taken to stand still (the centroids of a parked car drift as the ego
     drives past and sees other parts of it);
  4) extrapolate along the heading: x_k = c + v (k dt) u, k = 1 ... T_f (dt = 0.5 s), heading kept.

  One mode with probability 1. When a box holds points of fewer than two sweeps the speed is 0.

  Measured on data_tiny val with the *true* boxes: the speed error has a median of 0.5 m/s on dynamic cars and is
  more than 1 m/s for 35 % of them and for 16 % of the static ones (a parked car half hidden by passing traffic
  changes its point count from sweep to sweep, which can fool the search); even the true current speed gives a
  5 s miss rate of 75 % on dynamic cars: constant velocity cannot follow curves, braking or queues.

Differences from the paper: the paper compares with published cascades (trackers + learned forecasters on AV2);
a hand-made constant-velocity forecaster from the same LiDAR is the simplest cascade that needs no extra
training. It only models motion along the box heading (no turning), and a box heading flipped by 180 degrees
gives a negative speed, which extrapolates the right way.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from minidetra.angles import wrap_angle
from minidetra.metrics.bootstrap import percentile_intervals, resample_weights
from minidetra.metrics.evaluate import MetricsConfig, point_metrics, with_intervals
from minidetra.metrics.forecasting import METRIC_KEYS
from minidetra.metrics.inputs import as_numpy
from minidetra.metrics.statistics import SplitStatistics, as_metric, forecasting_samples, split_statistics


@dataclass(frozen=True)
class VelocityConfig:
    min_height: float = 0.3           # points at or below this height (m) are ground and are ignored
    pad: float = 0.3                  # box enlarged by this margin on every side when counting points (m)
    max_speed: float = 20.0           # speeds searched in [-max_speed, max_speed] (m/s)
    speed_step: float = 0.25          # grid step of the speed search (m/s)
    tolerance: float = 0.1            # speeds whose count is within this fraction of the best count are "as good"
    min_points: int = 1               # a sweep enters the least-squares fit with at least this many points
    snap_speed: float = 2.0           # a fitted speed below this (m/s) becomes 0 when v = 0 was as good (step 3)


def box_local(points_xy: np.ndarray, box: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Coordinates of points (P, 2) along and across a box's heading, relative to its centre: (P,), (P,)."""
    c, s = np.cos(box[4]), np.sin(box[4])
    rel = points_xy - box[:2]                                                  # (P, 2)
    return rel[:, 0] * c + rel[:, 1] * s, -rel[:, 0] * s + rel[:, 1] * c


def trail_speed(points: np.ndarray, box: np.ndarray, cfg: VelocityConfig = VelocityConfig()) -> float:
    """Speed (m/s) along the box heading that best explains the box's LiDAR motion trail (steps 1-3 above).

    Args:
        points: (P, 4) LiDAR points (x, y, z, t) of all sweeps in the t = 0 ego frame; t <= 0 in seconds.
        box: (5,) box (x, y, l, w, theta) at t = 0, same frame.
    Returns:
        v in m/s (positive: moving along +heading); 0.0 when fewer than two sweeps have points in the box.
    """
    points = np.asarray(points, dtype=np.float64)
    box = np.asarray(box, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 4 or box.shape != (5,):
        raise ValueError(f"trail_speed: points must be (P, 4) and box (5,), got {points.shape} and {box.shape}")
    half_l, half_w = box[2] / 2 + cfg.pad, box[3] / 2 + cfg.pad
    t_min = float(points[:, 3].min()) if len(points) else 0.0
    reach = half_l + half_w + cfg.max_speed * abs(t_min)                        # farthest a trail point can be
    near = (points[:, 2] > cfg.min_height) & (np.abs(points[:, :2] - box[:2]).max(axis=1) <= reach)
    pts = points[near]                                                         # (P', 4)
    if len(pts) == 0:
        return 0.0
    along, across = box_local(pts[:, :2], box)                                 # (P',), (P',)
    t = pts[:, 3]                                                              # (P',)
    # 2) grid search: the box moved to c + v t u at each point's sweep time must contain the point
    speeds = np.arange(-cfg.max_speed, cfg.max_speed + 1e-9, cfg.speed_step)  # (V,)
    inside = (np.abs(along[None] - speeds[:, None] * t[None]) <= half_l) & (np.abs(across) <= half_w)[None]
    sweeps = np.unique(t)                                                      # (H',) ascending, last = newest
    per_sweep = np.stack([inside[:, t == th].sum(axis=1) for th in sweeps], axis=1)   # (V, H')
    # a car leaves about as many points in every sweep as in the newest one: cap each sweep's count there, so
    # that a box dragged over a dense wall or a neighbour does not win
    counts = np.minimum(per_sweep, per_sweep[:, -1:]).sum(axis=1)              # (V,)
    good = np.nonzero(counts >= (1.0 - cfg.tolerance) * counts.max())[0]       # speeds almost as good as the best
    runs = np.split(good, np.nonzero(np.diff(good) > 1)[0] + 1)                # ... in contiguous runs
    run = min(runs, key=lambda r: np.abs(speeds[r]).min())                     # the run nearest to standing still
    top = run[counts[run] == counts[run].max()]                                # its best speeds
    # 3) least squares on the per-sweep centroids inside the box found above
    keep = inside[top[len(top) // 2]]
    times, cents = [], []
    for th in np.unique(t[keep]):
        sel = keep & (t == th)
        if sel.sum() >= cfg.min_points:
            times.append(th)
            cents.append(along[sel].mean())
    if len(times) < 2:                                                         # one sweep: the speed is unseen
        return 0.0
    slope, _ = np.polyfit(np.asarray(times), np.asarray(cents), 1)
    if np.any(speeds[run] == 0.0) and abs(slope) < cfg.snap_speed:              # standing still explains it
        return 0.0
    return float(slope)


def constant_velocity_traj(boxes: np.ndarray, speeds: np.ndarray, future_steps: int, future_dt: float) -> np.ndarray:
    """Futures (N, 1, Tf, 3) = (x, y, theta) moving each box along its heading at its speed (step 4 above)."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 5)
    times = future_dt * np.arange(1, future_steps + 1)                         # (Tf,) seconds
    u = np.stack([np.cos(boxes[:, 4]), np.sin(boxes[:, 4])], axis=1)          # (N, 2)
    xy = boxes[:, None, :2] + np.asarray(speeds)[:, None, None] * times[None, :, None] * u[:, None]  # (N, Tf, 2)
    theta = np.broadcast_to(boxes[:, None, 4:5], xy.shape[:2] + (1,))         # (N, Tf, 1)
    return np.concatenate([xy, theta], axis=-1)[:, None]                       # (N, 1, Tf, 3)


def cascade_prediction(detections: dict[str, Any], points: np.ndarray, future_steps: int, future_dt: float,
                       cfg: VelocityConfig = VelocityConfig()) -> dict[str, np.ndarray]:
    """One scene's cascade prediction: the given detections with constant-velocity futures from the LiDAR.

    Args:
        detections: a prediction dict with at least "boxes" (N, 5) and "scores" (N,) (e.g. DeTra's block 0).
        points: (P, 4) the scene's LiDAR points (x, y, z, t).
    Returns:
        {"boxes" (N, 5), "scores" (N,), "traj" (N, 1, Tf, 3), "mode_probs" (N, 1) = 1, "speed" (N,) m/s}.
    """
    boxes = as_numpy(detections["boxes"]).reshape(-1, 5)
    pts = as_numpy(points)
    speeds = np.array([trail_speed(pts, b, cfg) for b in boxes], dtype=np.float64)  # (N,)
    return {"boxes": boxes, "scores": as_numpy(detections["scores"]).reshape(-1),
            "traj": constant_velocity_traj(boxes, speeds, future_steps, future_dt),
            "mode_probs": np.ones((len(boxes), 1)), "speed": speeds}


def bucket_row(stats: SplitStatistics, bucket: str = "dynamic", weights: np.ndarray | None = None) -> dict:
    """Forecasting metrics of one bucket of objects ("dynamic" or "static") at the 80 % recall point.

    stats: a block's `split_statistics`; weights: optional (R, S) bootstrap resamples, which add "ci".
    Returns the keys of `METRIC_KEYS` (None when unavailable), "num_objects" (true positives of the bucket) and,
    with weights, "ci": {key: [lo, hi] or None}.
    """
    point = forecasting_samples(stats, np.ones((1, stats.num_scenes)))[bucket]
    row: dict = {key: as_metric(point[key][0]) for key in METRIC_KEYS}
    row["num_objects"] = int(point["num_objects"][0])
    if weights is not None:
        samples = forecasting_samples(stats, weights)[bucket]
        row["ci"] = percentile_intervals({key: samples[key] for key in METRIC_KEYS}, row)
    return row


def bucket_metrics(predictions: list, targets: list, bucket: str = "dynamic") -> dict:
    """`bucket_row` of per-scene predictions and targets (default metric settings)."""
    return bucket_row(split_statistics(predictions, targets, MetricsConfig(), forecasting_only=True), bucket)


def evaluate_baselines(predictions: list[list[dict]], targets: list[dict], scene_points: Sequence[np.ndarray],
                       cfg: Any = None, velocity: VelocityConfig = VelocityConfig(), bootstrap: int = 0,
                       seed: int = 0) -> dict:
    """Score both baselines, and DeTra's blocks on dynamic objects only.

    Args:
        predictions: predictions[i][s] of DeTra (blocks i = 0 ... B), as `minidetra.evaluate.predict_split`.
        targets: targets[s], the scenes' ground truth.
        scene_points: scene_points[s], the (P_s, 4) LiDAR points of scene s.
        cfg: the model `Config` (RoI, waypoint spacing) or None.
        bootstrap, seed: R > 0 adds "ci" to every row, from R resamples of the scenes drawn with `seed` (the same
            draws as `evaluate_blocks` with that seed, so intervals are paired with DeTra's).
    Returns:
        {"header_static": row, "cv_cascade": row  (rows with the metric keys of SPEC §8 but "block"),
         "dynamic_objects": {"blocks": [row of block i, ...], "header_static": row, "cv_cascade": row}
             (rows: the forecasting keys and "num_objects", on objects that move > 1 m),
         "dynamic_by_heading": {"along" | "across": {"final": row, "cv_cascade": row}} (the same rows for the
             moving cars heading along / across the ego's x axis, `heading_groups`)}.
    """
    mc = MetricsConfig.from_config(cfg)
    if len(scene_points) != len(targets):
        raise ValueError(f"evaluate_baselines: {len(scene_points)} point clouds for {len(targets)} scenes")
    weights = resample_weights(len(targets), bootstrap, seed) if bootstrap > 0 else None
    header = predictions[0]
    future_steps = as_numpy(targets[0]["futures"]).shape[1] if targets else 0
    cascade = [cascade_prediction(p, pts, future_steps, mc.future_dt, velocity) for p, pts in zip(header, scene_points)]
    stats = {name: split_statistics(preds, targets, mc) for name, preds in (("header_static", header),
                                                                             ("cv_cascade", cascade))}
    out: dict = {name: with_intervals(point_metrics(st), st, weights) for name, st in stats.items()}
    blocks = [split_statistics(p, targets, mc, forecasting_only=True) for p in predictions]
    out["dynamic_objects"] = {"blocks": [{"block": i, **bucket_row(st, "dynamic", weights)}
                                         for i, st in enumerate(blocks)],
                              **{name: bucket_row(st, "dynamic", weights) for name, st in stats.items()}}
    out["dynamic_by_heading"] = {
        group: {"final": bucket_row(split_statistics(predictions[-1], tgts, mc, forecasting_only=True), "dynamic",
                                    weights),
                "cv_cascade": bucket_row(split_statistics(cascade, tgts, mc, forecasting_only=True), "dynamic",
                                         weights)}
        for group, tgts in heading_groups(targets).items()}
    return out


ACROSS_DEG = 45.0   # a car heads "across" the ego's axis when its heading is more than this from the ego's x axis


def heading_groups(targets: list[dict], across_deg: float = ACROSS_DEG) -> dict[str, list[dict]]:
    """The targets twice, with the dynamic flag kept only for cars along / across the ego's x axis.

    A car's angle to the axis is its t = 0 heading folded into [0, 90] degrees (driving towards or away from the
    ego counts alike); "across" means more than `across_deg`. Detection and the 80 % recall operating point are
    those of all objects; only which objects count as "dynamic" changes, so `bucket_row(..., "dynamic")` of
    either copy scores the moving cars of one group.
    """
    out: dict[str, list[dict]] = {"along": [], "across": []}
    for t in targets:
        theta = np.abs(wrap_angle(as_numpy(t["boxes"])[:, 4]))              # (M,) in [0, pi]
        across = np.degrees(np.minimum(theta, np.pi - theta)) > across_deg   # (M,)
        dynamic = as_numpy(t["dynamic"], bool)
        out["along"].append({**t, "dynamic": dynamic & ~across})
        out["across"].append({**t, "dynamic": dynamic & across})
    return out


def format_baselines(results: dict) -> str:
    """Two small tables: the baselines beside DeTra's final block, then dynamic objects only."""
    from minidetra.metrics.evaluate import PERCENT_KEYS, format_cell, format_table

    base = results["baselines"]
    final = results["blocks"][-1]
    rows = [{**base["header_static"], "name": "header + stationary (= i=0)"},
            {**base["cv_cascade"], "name": "header + const. velocity"},
            {**{k: v for k, v in final.items() if k != "cum_time_ms"}, "name": f"DeTra i={final['block']}"}]
    text = format_table({"blocks": rows, "bootstrap": results.get("bootstrap")})   # with a "±" note if any "ci"
    dyn = base["dynamic_objects"]
    head = ("dynamic objects only", "n", "MR K=1", "MR K=6", "ADE K=1", "ADE K=6", "FDE K=1", "FDE K=6")
    lines = [head]
    for name, row in ([("header + stationary (= i=0)", dyn["header_static"]),
                       ("header + const. velocity", dyn["cv_cascade"])]
                      + [(f"DeTra i={r['block']}", r) for r in dyn["blocks"]]):
        cells = [name, str(row["num_objects"])]
        cells += [format_cell(row[key], key in PERCENT_KEYS, row.get("ci"), key)
                  for key in ("mr@1", "mr@6", "ade@1", "ade@6", "fde@1", "fde@6")]
        lines.append(tuple(cells))
    by_heading = base.get("dynamic_by_heading", {})
    for group, rows_ in by_heading.items():
        for name, row in (("header + const. velocity", rows_["cv_cascade"]), (f"DeTra i={final['block']}",
                                                                             rows_["final"])):
            cells = [f"{name}, {group} ego x", str(row["num_objects"])]
            cells += [format_cell(row[key], key in PERCENT_KEYS, row.get("ci"), key)
                      for key in ("mr@1", "mr@6", "ade@1", "ade@6", "fde@1", "fde@6")]
            lines.append(tuple(cells))
    widths = [max(len(r[c]) for r in lines) for c in range(len(head))]
    table = ["  ".join(c.rjust(w) for c, w in zip(r, widths)) for r in lines]
    table.insert(1, "-" * len(table[0]))
    if by_heading:
        table.append(f"(along / across ego x: the car's heading within / more than {ACROSS_DEG:g} degrees of the "
                     f"ego's x axis)")
    return text + "\n\n" + "\n".join(table)
