"""Tests of minidetra.metrics: hand-computed cases, naive references, shapely rasters and invariances."""
import json

import numpy as np
import pytest
import torch
from shapely.geometry import Point, Polygon

from minidetra.metrics import (RESULT_KEYS, average_precision, detection_ap, evaluate_blocks, format_table,
                               forecasting_metrics, match_detections, occupancy_ap, per_object_errors, pr_curve,
                               predictions_from_output, traj_ap)
from minidetra.metrics.evaluate import MetricsConfig, evaluate_split
from minidetra.metrics.forecasting import displacement_errors, macro_average
from minidetra.metrics.occupancy import (backward_difference_headings, box_cells, gt_occupancy, occupancy_counts,
                                         pred_occupancy)
from minidetra.metrics.inputs import target_arrays, prediction_arrays
from minidetra.metrics.trajap import miss_thresholds, soft_true_positives, speed_scale, trajectory_hits

TF, H, DT = 10, 5, 0.5


# ------------------------------------------------------------------------------------------------ helpers
def make_target(boxes, speeds, dynamic=None, valid=None):
    """Ground truth moving straight along its heading at constant speed (m/s); history over 0.4 s."""
    boxes = np.asarray(boxes, np.float64).reshape(-1, 5)
    speeds = np.broadcast_to(np.asarray(speeds, np.float64), (len(boxes),))
    head = np.stack([np.cos(boxes[:, 4]), np.sin(boxes[:, 4])], -1)                  # (M, 2)
    t_fut = DT * np.arange(1, TF + 1)                                                  # (Tf,)
    t_hist = 0.1 * np.arange(-(H - 1), 1)                                              # (H,)
    fut_xy = boxes[:, None, :2] + speeds[:, None, None] * t_fut[None, :, None] * head[:, None]
    hist_xy = boxes[:, None, :2] + speeds[:, None, None] * t_hist[None, :, None] * head[:, None]
    th = lambda n: np.broadcast_to(boxes[:, None, 4:5], (len(boxes), n, 1))  # noqa: E731
    return {"boxes": boxes, "futures": np.concatenate([fut_xy, th(TF)], -1),
            "history": np.concatenate([hist_xy, th(H)], -1),
            "future_valid": np.ones((len(boxes), TF), bool) if valid is None else np.asarray(valid, bool),
            "dynamic": speeds * TF * DT > 1.0 if dynamic is None else np.asarray(dynamic, bool)}


def perfect_prediction(target, scores=None, num_modes=6):
    """Detections equal to the ground truth; mode 0 (probability 1) is the true future, the others are off."""
    m = len(target["boxes"])
    traj = np.repeat(target["futures"][:, None], num_modes, axis=1).copy()            # (M, F, Tf, 3)
    traj[:, 1:, :, 1] += 10.0
    probs = np.zeros((m, num_modes))
    probs[:, 0] = 1.0
    scores = np.linspace(0.9, 0.5, m) if scores is None else np.asarray(scores, np.float64)
    return {"boxes": target["boxes"].copy(), "scores": scores, "traj": traj, "mode_probs": probs}


def far_box(i):
    """A box far from every ground truth (a false positive)."""
    return [100.0 + 10 * i, 100.0, 4.0, 2.0, 0.0]


def naive_ap(is_tp_sorted, num_gt):
    """Reference 101-point AP written as plainly as possible (distinct scores, already sorted)."""
    tp = fp = 0
    points = []
    for hit in is_tp_sorted:
        tp, fp = tp + hit, fp + (not hit)
        points.append((tp / num_gt, tp / (tp + fp)))
    total = 0.0
    for k in range(101):
        r = k / 100
        total += max([p for rec, p in points if rec >= r - 1e-12], default=0.0)
    return total / 101


# ------------------------------------------------------------------------------------------------ detection AP
def test_ap_perfect_detections_is_one():
    tgt = make_target([[0, 0, 4.5, 2, 0.3], [10, 5, 5, 2.2, -1.0], [-8, 3, 4, 1.8, 2.0]], 5.0)
    for thr in (0.3, 0.5, 0.7):
        ap, curve = detection_ap([perfect_prediction(tgt)], [tgt], thr)
        assert ap == pytest.approx(1.0)
        assert curve.recall[-1] == pytest.approx(1.0)


def test_ap_hand_made_ranking():
    """3 GT; detections ranked TP, FP, TP, FP, TP.

    precision 1, 1/2, 2/3, 2/4, 3/5 at recall 1/3, 1/3, 2/3, 2/3, 1. Envelope: 1 for r <= 1/3 (r = 0 ... 0.33,
    34 points), 2/3 for 1/3 < r <= 2/3 (0.34 ... 0.66, 33 points), 3/5 for r > 2/3 (0.67 ... 1, 34 points).
    AP = (34 * 1 + 33 * 2/3 + 34 * 3/5) / 101 = 76.4 / 101.
    """
    tgt = make_target([[0, 0, 4, 2, 0], [10, 0, 4, 2, 0], [20, 0, 4, 2, 0]], 0.0)
    boxes = np.array([tgt["boxes"][0], far_box(0), tgt["boxes"][1], far_box(1), tgt["boxes"][2]])
    pred = {"boxes": boxes, "scores": np.array([0.9, 0.8, 0.7, 0.6, 0.5]),
            "traj": np.zeros((5, 1, TF, 2)), "mode_probs": np.ones((5, 1))}
    ap, _ = detection_ap([pred], [tgt], 0.5)
    assert ap == pytest.approx(76.4 / 101)
    assert ap == pytest.approx(naive_ap([1, 0, 1, 0, 1], 3))


def test_ap_matches_naive_reference_on_random_rankings():
    rng = np.random.default_rng(0)
    for _ in range(20):
        n, num_gt = int(rng.integers(1, 15)), int(rng.integers(1, 10))
        is_tp = rng.random(n) < 0.5
        is_tp[np.cumsum(is_tp) > num_gt] = False
        scores = rng.permutation(n) / n + 0.01                       # distinct
        curve = pr_curve(scores, is_tp, num_gt)
        order = np.argsort(-scores)
        assert average_precision(curve) == pytest.approx(naive_ap(list(is_tp[order]), num_gt))


def test_ap_without_ground_truth_or_detections():
    empty_tgt = make_target(np.zeros((0, 5)), 0.0)
    empty_pred = {"boxes": np.zeros((0, 5)), "scores": np.zeros(0), "traj": np.zeros((0, 6, TF, 3)),
                  "mode_probs": np.zeros((0, 6))}
    tgt = make_target([[0, 0, 4, 2, 0]], 0.0)
    assert detection_ap([empty_pred], [tgt], 0.5)[0] == 0.0                      # GT but no detections
    assert detection_ap([perfect_prediction(tgt)], [empty_tgt], 0.5)[0] is None  # no GT: undefined
    assert detection_ap([empty_pred], [empty_tgt], 0.5)[0] is None


def test_greedy_matching_by_score():
    """The most confident detection takes the GT even with a lower IoU; the better-overlapping one is an FP."""
    ious = np.array([[0.6, 0.0], [0.9, 0.55]])
    assert match_detections(np.array([0.9, 0.8]), ious, 0.5).tolist() == [0, 1]
    assert match_detections(np.array([0.9, 0.8]), ious, 0.58).tolist() == [0, -1]
    assert match_detections(np.array([0.7, 0.8]), ious, 0.5).tolist() == [-1, 0]


def test_ap_is_pooled_over_scenes_not_averaged():
    """Scene A: TP (0.9); scene B: FP (0.95), TP (0.5). Pooled ranking FP, TP, TP over 2 GT."""
    ta, tb = make_target([[0, 0, 4, 2, 0]], 0.0), make_target([[5, 5, 4, 2, 0]], 0.0)
    pa = {"boxes": ta["boxes"], "scores": np.array([0.9]), "traj": np.zeros((1, 1, TF, 2)),
          "mode_probs": np.ones((1, 1))}
    pb = {"boxes": np.array([far_box(0), tb["boxes"][0]]), "scores": np.array([0.95, 0.5]),
          "traj": np.zeros((2, 1, TF, 2)), "mode_probs": np.ones((2, 1))}
    assert detection_ap([pa, pb], [ta, tb], 0.5)[0] == pytest.approx(naive_ap([0, 1, 1], 2))


# ------------------------------------------------------------------------------------------------ forecasting
@pytest.mark.assignment("forecasting_metrics")
def test_ade_fde_hand_computed_and_valid_steps():
    gt = np.zeros((1, 4, 3))
    gt[0, :, 0] = [1, 2, 3, 4]
    traj = gt[:, None, :, :2].copy()
    traj[0, 0, :, 1] += [0.0, 1.0, 2.0, 4.0]                     # errors 0, 1, 2, 4
    ade, fde = displacement_errors(traj, gt, np.ones((1, 4), bool))
    assert ade[0, 0] == pytest.approx(7 / 4) and fde[0, 0] == pytest.approx(4.0)
    ade, fde = displacement_errors(traj, gt, np.array([[True, True, True, False]]))
    assert ade[0, 0] == pytest.approx(1.0) and fde[0, 0] == pytest.approx(2.0)   # last valid step: index 2
    ade, fde = displacement_errors(traj, gt, np.array([[False, True, False, False]]))
    assert ade[0, 0] == pytest.approx(1.0) and fde[0, 0] == pytest.approx(1.0)


@pytest.mark.assignment("forecasting_metrics")
def test_k1_picks_most_probable_mode_and_k6_the_min_fde_mode():
    """Mode 0: constant offset 3 (ADE 3, FDE 3). Mode 1: offset 0 then 2.5 at the end (ADE 0.625, FDE 2.5).
    Mode 2: offset (3, 4) -> 5 everywhere, most probable (0.5). K = 1 -> mode 2; K = 6 -> mode 1 (min FDE)."""
    gt = np.zeros((1, 4, 3))
    traj = np.zeros((1, 3, 4, 2))
    traj[0, 0, :, 0] = 3.0
    traj[0, 1, 3, 0] = 2.5
    traj[0, 2] = [3.0, 4.0]
    probs = np.array([[0.2, 0.3, 0.5]])
    e = per_object_errors(traj, probs, gt, np.ones((1, 4), bool))
    assert e["ade@1"][0] == pytest.approx(5.0) and e["fde@1"][0] == pytest.approx(5.0) and e["mr@1"][0] == 1
    assert e["ade@6"][0] == pytest.approx(0.625) and e["fde@6"][0] == pytest.approx(2.5) and e["mr@6"][0] == 1
    assert e["bfde@6"][0] == pytest.approx(2.5 + 0.7 ** 2)


@pytest.mark.assignment("forecasting_metrics")
def test_miss_is_strictly_greater_than_two_metres():
    gt = np.zeros((2, 2, 3))
    traj = np.zeros((2, 1, 2, 2))
    traj[0, 0, :, 0] = 2.0                                      # FDE exactly 2.0: not a miss
    traj[1, 0, :, 0] = 2.0 + 1e-6                               # just above: a miss
    e = per_object_errors(traj, np.ones((2, 1)), gt, np.ones((2, 2), bool))
    assert e["mr@1"].tolist() == [0.0, 1.0] and e["mr@6"].tolist() == [0.0, 1.0]


def test_macro_average_of_static_and_dynamic_buckets():
    values = np.array([1.0, 1.0, 1.0, 3.0])
    assert macro_average(values, np.array([False, False, False, True])) == pytest.approx(2.0)   # micro: 1.5
    assert macro_average(values, np.zeros(4, bool)) == pytest.approx(1.5)                       # one bucket
    assert macro_average(np.zeros(0), np.zeros(0, bool)) is None


def _ranking_scene(kinds, n_gt):
    """GT i at (10 i, 0); `kinds` lists detections best-first: ('tp', gt, fde) or ('fp',). Static GT, Tf = 10."""
    tgt = make_target([[10.0 * i, 0, 4, 2, 0] for i in range(n_gt)], 0.0)
    boxes, traj = [], []
    for j, kind in enumerate(kinds):
        if kind[0] == "tp":
            boxes.append(tgt["boxes"][kind[1]])
            tr = tgt["futures"][kind[1], :, :2].copy()
            tr[:, 0] += kind[2]                                 # constant offset: ADE = FDE = kind[2]
        else:
            boxes.append(far_box(j))
            tr = np.zeros((TF, 2))
        traj.append(tr[None])
    n = len(kinds)
    return {"boxes": np.array(boxes), "scores": 1.0 - 0.1 * np.arange(n), "traj": np.array(traj),
            "mode_probs": np.ones((n, 1))}, tgt


def test_80_percent_recall_operating_point():
    """5 GT; ranking TP, TP, FP, TP, TP, FP, TP. Recall reaches 4/5 = 80 % at the 5th detection (score 0.6), so
    the operating point keeps the first 5 detections: TPs with errors 1, 1, 1, 1 (the late TP's 9 m and the
    FPs are ignored)."""
    kinds = [("tp", 0, 1.0), ("tp", 1, 1.0), ("fp",), ("tp", 2, 1.0), ("tp", 3, 1.0), ("fp",), ("tp", 4, 9.0)]
    pred, tgt = _ranking_scene(kinds, 5)
    out = forecasting_metrics([pred], [tgt])
    assert out["threshold"] == pytest.approx(0.6)
    assert out["num_objects"] == {"static": 4, "dynamic": 0}
    assert out["ade@1"] == pytest.approx(1.0) and out["fde@6"] == pytest.approx(1.0) and out["mr@1"] == 0.0


def test_forecasting_is_na_when_recall_never_reaches_80_percent():
    kinds = [("tp", 0, 0.0), ("fp",), ("tp", 1, 0.0), ("tp", 2, 0.0)]           # recall 3/4 < 80 %
    pred, tgt = _ranking_scene(kinds, 4)
    out = forecasting_metrics([pred], [tgt])
    assert out["threshold"] is None and all(out[k] is None for k in ("mr@1", "ade@6", "bfde@6"))


def test_forecasting_macro_averages_buckets():
    tgt = make_target([[0, 0, 4, 2, 0], [10, 0, 4, 2, 0], [20, 0, 4, 2, 0], [30, 0, 4, 2, 0]], 0.0,
                      dynamic=[False, False, False, True])
    pred = perfect_prediction(tgt, num_modes=1)
    pred["traj"][:, 0, :, 1] += np.array([1.0, 1.0, 1.0, 3.0])[:, None]
    out = forecasting_metrics([pred], [tgt])
    assert out["ade@1"] == pytest.approx(2.0) and out["mr@1"] == pytest.approx(0.5)


# ------------------------------------------------------------------------------------------------ OccAP
def test_box_cells_match_shapely():
    rng = np.random.default_rng(1)
    roi, cell = 5.0, 0.5
    boxes = np.c_[rng.uniform(-6, 6, (12, 2)), rng.uniform(0.5, 5, (12, 2)), rng.uniform(-np.pi, np.pi, 12)]
    b, c = box_cells(boxes, roi, cell)
    got = {(int(i), int(j)) for i, j in zip(b, c)}
    size = 20
    want = set()
    for k, (x, y, l, w, th) in enumerate(boxes):
        corners = [(x + np.cos(th) * u - np.sin(th) * v, y + np.sin(th) * u + np.cos(th) * v)
                   for u, v in ((l / 2, w / 2), (-l / 2, w / 2), (-l / 2, -w / 2), (l / 2, -w / 2))]
        poly = Polygon(corners)
        for i in range(size):
            for j in range(size):
                if poly.covers(Point(-roi + (j + 0.5) * cell, -roi + (i + 0.5) * cell)):
                    want.add((k, i * size + j))
    assert got == want and len(got) > 50


def test_occ_ap_perfect_is_one_and_shifted_is_lower():
    tgt = make_target([[0, 0, 4.5, 2, 0.3], [10, 5, 5, 2.2, -1.0], [-8, 3, 4, 1.8, 2.0]], [6.0, 0.0, 3.0])
    pred = perfect_prediction(tgt)
    assert occupancy_ap([pred], [tgt])["occ_ap"] == pytest.approx(1.0)
    shifted = {**pred, "traj": pred["traj"] + np.array([0.0, 1.5, 0.0])}
    low = occupancy_ap([shifted], [tgt])["occ_ap"]
    assert low < 0.8
    unsure = {**pred, "mode_probs": np.full((3, 6), 1 / 6)}     # right future, but only 1/6 of the mass on it
    mid = occupancy_ap([unsure], [tgt])["occ_ap"]
    assert low < mid < 1.0


def test_occupancy_counts_match_a_loop_over_thresholds():
    rng = np.random.default_rng(2)
    prob = np.round(rng.random((3, 8, 8)), 2)                     # many values exactly on a threshold
    gt = rng.random((3, 8, 8)) < 0.3
    thresholds = np.linspace(0, 1, 100)
    tp, fp = occupancy_counts(prob, gt, thresholds)
    assert tp.tolist() == [int(((prob > t) & gt).sum()) for t in thresholds]
    assert fp.tolist() == [int(((prob > t) & ~gt).sum()) for t in thresholds]


def test_occ_ap_of_no_predictions_is_zero():
    tgt = make_target([[0, 0, 4, 2, 0]], 3.0)
    empty = {"boxes": np.zeros((0, 5)), "scores": np.zeros(0), "traj": np.zeros((0, 6, TF, 3)),
             "mode_probs": np.zeros((0, 6))}
    assert occupancy_ap([empty], [tgt])["occ_ap"] == 0.0
    assert occupancy_ap([empty], [make_target(np.zeros((0, 5)), 0.0)])["occ_ap"] is None


def test_pred_occupancy_combines_overlaps_as_independent_events():
    tgt = target_arrays(make_target([[0, 0, 3.9, 1.9, 0]], 0.0))
    traj = np.repeat(tgt["futures"][:, None], 2, axis=1)                 # two identical modes
    pred = prediction_arrays({"boxes": tgt["boxes"], "scores": np.array([0.8]), "traj": traj,
                              "mode_probs": np.array([[0.5, 0.5]])})
    occ = pred_occupancy(pred, 25.6, 0.4)
    gt = gt_occupancy(tgt, 25.6, 0.4)
    assert occ.shape == gt.shape == (TF, 128, 128)
    np.testing.assert_allclose(occ[gt], 1 - (1 - 0.4) ** 2)              # p = 0.8 * 0.5 per mode
    assert occ[~gt].max() == 0.0
    # row = y, column = x: cell centres at +-0.2, +-0.6, ... m: 3.9 m along x -> 10 columns, 1.9 m -> 4 rows
    assert gt[0].any(axis=0).sum() == 10 and gt[0].any(axis=1).sum() == 4
    assert gt[0, 62:66, 59:69].all() and gt[0].sum() == 40


def test_backward_difference_headings_keep_previous_when_stationary():
    start = np.array([[0.0, 0.0, 0.3]])
    xy = np.zeros((1, 1, 4, 2))
    xy[0, 0, 2:] = [[0.0, 1.0], [0.0, 2.0]]                    # still, still -> moves along +y
    np.testing.assert_allclose(backward_difference_headings(start, xy)[0, 0], [0.3, 0.3, np.pi / 2, np.pi / 2])


# ------------------------------------------------------------------------------------------------ TrajAP
def test_speed_scale_and_thresholds():
    np.testing.assert_allclose(speed_scale([0.0, 1.4, 6.2, 11.0, 20.0]), [0.5, 0.5, 0.75, 1.0, 1.0])
    lat, lon = miss_thresholds(np.array([0.0, 20.0]), 3.0)
    np.testing.assert_allclose(lat, [0.5, 1.0])
    np.testing.assert_allclose(lon, [1.0, 2.0])
    lat, lon = miss_thresholds(np.array([6.2]), 5.0)
    np.testing.assert_allclose([lat[0], lon[0]], [1.8 * 0.75, 3.6 * 0.75])
    # error of 0.7 m to the left of a GT heading along +y (a -x offset): a hit when fast, a miss when slow
    gt = np.array([[0.0, 0.0, np.pi / 2]] * 2)
    pred = np.array([[[-0.7, 0.0]], [[-0.7, 0.0]]])
    lat, lon = miss_thresholds(np.array([20.0, 0.0]), 3.0)
    assert trajectory_hits(pred, gt, lat, lon)[:, 0].tolist() == [True, False]
    pred_lon = np.array([[[0.0, 1.9]], [[0.0, 1.9]]])             # 1.9 m ahead: within lon 2.0 but not 1.0
    assert trajectory_hits(pred_lon, gt, lat, lon)[:, 0].tolist() == [True, False]


def _two_bucket_target():
    return make_target([[0, 0, 4.5, 2, 0.3], [10, 5, 5, 2.2, -1.0], [-8, 3, 4, 1.8, 2.0], [5, -10, 4, 2, 1.0]],
                       [8.0, 0.0, 3.0, 0.0])


def test_traj_ap_perfect_is_one_and_shifted_is_lower():
    tgt = _two_bucket_target()
    pred = perfect_prediction(tgt)
    out = traj_ap([pred], [tgt])
    assert out["traj_ap"] == pytest.approx(1.0) and len(out["per_combo"]) == 8
    shifted = {**pred, "traj": pred["traj"] + np.array([0.0, 1.2, 0.0])}     # misses laterally at 3 s
    assert traj_ap([shifted], [tgt])["traj_ap"] < 0.6


def test_soft_ap_ignores_duplicate_matches():
    """GT A's detection (score 1) has two modes that both hit (0.6, 0.4); GT B's detection (score 0.3) one mode.
    Ranking: A/0.6 TP, A/0.4 duplicate, B/0.3 TP. Soft AP ignores the duplicate -> 1; as an FP it would be < 1."""
    is_tp, keep = soft_true_positives(np.array([0.6, 0.4, 0.3]), np.array([0, 0, 1]), np.array([True, True, True]))
    assert is_tp.tolist() == [True, False, True] and keep.tolist() == [True, False, True]
    tgt = make_target([[0, 0, 4, 2, 0], [10, 0, 4, 2, 0]], 5.0)
    traj = np.repeat(tgt["futures"][:, None], 2, axis=1)
    pred = {"boxes": tgt["boxes"], "scores": np.array([1.0, 0.3]), "traj": traj,
            "mode_probs": np.array([[0.6, 0.4], [1.0, 0.0]])}
    out = traj_ap([pred], [tgt])
    assert out["traj_ap"] == pytest.approx(1.0)
    assert out["per_combo"]["3s@0.5/static"] is None                          # no static GT: left out
    hard = pr_curve(np.array([0.6, 0.4, 0.3, 0.0]), np.array([True, False, True, False]), 2)
    assert average_precision(hard) < 0.99


def test_traj_ap_drops_predictions_matched_to_the_ignored_bucket():
    """A static GT with a confidently wrong forecast does not hurt the dynamic bucket (it is dropped there)."""
    tgt = make_target([[0, 0, 4, 2, 0], [10, 0, 4, 2, 0]], [5.0, 0.0])          # dynamic, static
    pred = perfect_prediction(tgt, scores=[0.5, 0.9])
    pred["traj"][1, 0, :, 1] += 5.0                                           # static one's best mode is wrong
    out = traj_ap([pred], [tgt])["per_combo"]
    assert out["3s@0.5/dynamic"] == pytest.approx(1.0) and out["5s@0.7/dynamic"] == pytest.approx(1.0)
    assert out["3s@0.5/static"] < 0.5


# ------------------------------------------------------------------------------------------------ whole split
def _random_split(seed, scenes=3):
    rng = np.random.default_rng(seed)
    preds, tgts = [], []
    for _ in range(scenes):
        m = int(rng.integers(2, 6))
        boxes = np.c_[rng.uniform(-20, 20, (m, 2)) + np.arange(m)[:, None] * 0.0, rng.uniform(3.5, 5.5, m),
                      rng.uniform(1.7, 2.2, m), rng.uniform(-np.pi, np.pi, m)]
        boxes[:, 0] = -20 + 9 * np.arange(m)                                  # no overlapping GT
        tgt = make_target(boxes, rng.uniform(0, 12, m))
        pred = perfect_prediction(tgt, scores=rng.uniform(0.2, 1.0, m))
        pred["boxes"] = pred["boxes"] + np.c_[rng.normal(0, 0.4, (m, 2)), np.zeros((m, 3))]
        pred["traj"] = pred["traj"] + rng.normal(0, 1.0, pred["traj"].shape) * [1, 1, 0]
        pred["mode_probs"] = rng.dirichlet(np.ones(6), m)
        fp = np.array([far_box(i) for i in range(2)])
        pred = {"boxes": np.r_[pred["boxes"], fp], "scores": np.r_[pred["scores"], rng.uniform(0.1, 0.9, 2)],
                "traj": np.r_[pred["traj"], np.zeros((2, 6, TF, 3))],
                "mode_probs": np.r_[pred["mode_probs"], np.full((2, 6), 1 / 6)]}
        preds.append(pred)
        tgts.append(tgt)
    return preds, tgts


def test_permuting_detections_does_not_change_metrics():
    preds, tgts = _random_split(3)
    cfg = MetricsConfig(target_recall=0.5)
    base = evaluate_split(preds, tgts, cfg)
    rng = np.random.default_rng(4)
    permuted = []
    for p in preds:
        order = rng.permutation(len(p["scores"]))
        permuted.append({k: v[order] for k, v in p.items()})
    again = evaluate_split(permuted[::-1], tgts[::-1], cfg)                   # scene order too
    assert base.keys() == again.keys()
    for k in base:
        assert (base[k] is None and again[k] is None) or base[k] == pytest.approx(again[k]), k


def test_evaluate_blocks_returns_every_key_and_a_table():
    preds, tgts = _random_split(5)
    perfect = [perfect_prediction(t) for t in tgts]
    results = evaluate_blocks([preds, perfect], tgts)
    json.dumps(results)                                                       # plain JSON types
    assert len(results["blocks"]) == 2 and results["final"] == results["blocks"][-1]
    for row in results["blocks"]:
        assert tuple(row) == RESULT_KEYS
        for k in ("ap@0.3", "ap@0.5", "ap@0.7", "occ_ap", "traj_ap"):
            assert 0.0 <= row[k] <= 1.0
    final = results["final"]
    assert final["ap@0.7"] == pytest.approx(1.0) and final["occ_ap"] == pytest.approx(1.0)
    assert final["traj_ap"] == pytest.approx(1.0) and final["ade@1"] == pytest.approx(0.0)
    assert final["bfde@6"] == pytest.approx(0.0) and final["mr@6"] == 0.0
    table = format_table(results)
    assert len(table.splitlines()) == 2 + 2 and "i=1" in table and "100.0" in table


def test_predictions_from_model_output_and_torch_inputs():
    b, n, f = 2, 3, 6
    out = {"blocks": [{"boxes": torch.randn(b, n, 5), "logits": torch.zeros(b, n), "traj": torch.randn(b, n, f, TF, 3),
                       "mode_logits": torch.zeros(b, n, f)}],
           "query_valid": torch.tensor([[True, True, False], [True, False, False]])}
    preds = predictions_from_output(out)
    assert [len(p["scores"]) for p in preds[0]] == [2, 1]
    np.testing.assert_allclose(preds[0][0]["scores"], 0.5)
    np.testing.assert_allclose(preds[0][0]["mode_probs"], 1 / 6)
    tgt = make_target([[0, 0, 4, 2, 0]], 2.0)
    torch_pred = {k: torch.as_tensor(v) for k, v in perfect_prediction(tgt).items()}
    assert detection_ap([torch_pred], [{k: torch.as_tensor(v) for k, v in tgt.items()}], 0.7)[0] == pytest.approx(1.0)


def test_bad_inputs_raise_clear_errors():
    tgt = make_target([[0, 0, 4, 2, 0]], 2.0)
    pred = perfect_prediction(tgt)
    with pytest.raises(ValueError, match="'boxes' must have shape"):
        detection_ap([{**pred, "boxes": np.zeros((1, 4))}], [tgt], 0.5)
    with pytest.raises(ValueError, match="probabilities in"):
        detection_ap([{**pred, "scores": np.array([3.0])}], [tgt], 0.5)
    with pytest.raises(ValueError, match="missing key 'traj'"):
        detection_ap([{k: v for k, v in pred.items() if k != "traj"}], [tgt], 0.5)
    with pytest.raises(ValueError, match="prediction scenes"):
        detection_ap([pred, pred], [tgt], 0.5)


def test_box_fit_errors_see_the_parametrisation_that_iou_cannot():
    """Hand-made scene: one car predicted exactly, one as its (w, l, theta + pi/2) copy, one as its theta + pi copy,
    and one found only by a prediction below min_score. IoU is 1 for the three fits, and only the heading / size
    errors tell them apart (by hand)."""
    from minidetra.metrics.boxes import box_fit_errors

    gt = np.array([[0.0, 0.0, 4.0, 2.0, 0.3], [10.0, 0.0, 4.5, 1.8, -1.2], [0.0, 10.0, 4.0, 2.0, 2.9],
                   [-15.0, -15.0, 4.0, 2.0, 0.0]])
    pred = {"boxes": np.array([[0.0, 0.0, 4.0, 2.0, 0.3], [10.0, 0.0, 1.8, 4.5, -1.2 + np.pi / 2],
                               [0.0, 10.0, 4.0, 2.0, 2.9 - np.pi], [-15.0, -15.0, 4.0, 2.0, 0.0]]),
            "scores": np.array([0.9, 0.8, 0.7, 0.1])}
    out = box_fit_errors([pred], [{"boxes": gt}], min_score=0.5)
    np.testing.assert_allclose(out["iou"], [1.0, 1.0, 1.0], atol=1e-9)
    np.testing.assert_allclose(out["heading_error"], [0.0, np.pi / 2, np.pi], atol=1e-9)
    np.testing.assert_allclose(out["length_error"], [0.0, -2.7, 0.0], atol=1e-12)
    np.testing.assert_allclose(out["width_error"], [0.0, 2.7, 0.0], atol=1e-12)
    everything = box_fit_errors([pred], [{"boxes": gt}])           # min_score 0: the fourth car is found too
    np.testing.assert_allclose(everything["heading_error"], [0.0, np.pi / 2, np.pi, 0.0], atol=1e-9)
    assert len(box_fit_errors([{"boxes": np.zeros((0, 5)), "scores": np.zeros(0)}], [{"boxes": gt}])["iou"]) == 0
    assert np.isnan(out["displacement"]).all()                      # no futures given
    # how far each car goes: to its last valid future position (car 0: 3 m along x then unknown; car 1: never known)
    futures = np.zeros((4, 3, 3))
    futures[0, :, :2] = [[1.0, 0.0], [3.0, 0.0], [99.0, 99.0]]
    futures[2, :, :2] = [[0.0, 10.0], [0.0, 10.0], [6.0, 18.0]]
    futures[3, :, :2] = -15.0
    valid = np.array([[True, True, False], [False, False, False], [True, True, True], [True, True, True]])
    moved = box_fit_errors([pred], [{"boxes": gt, "futures": futures, "future_valid": valid}])["displacement"]
    np.testing.assert_allclose(moved, [3.0, np.nan, 10.0, 0.0], atol=1e-12)
