"""Checks of the exercises of notebook 09, the metrics (paper §4 "Metrics", supplementary "Metrics").

Each `check_exercise_<n>` compares the learner's code with minidetra's metrics or a plain loop: TrajAP run with
the learner's labelling in place of the soft one on the notebook's hand example, and a loop (exercise 1);
`forecasting_metrics` at other operating points (exercise 2); `gt_occupancy` / `pred_occupancy` at other cell
sizes (exercise 3); `occupancy_ap` and `detection_ap` of a prediction with halved scores (exercise 4). A check
that fails raises AssertionError with what was expected, what came, and a hint; it never prints the answer.
"""
from __future__ import annotations

from typing import Callable
from unittest import mock

import numpy as np

from minidetra.exercises.nb00 import attempt
from minidetra.metrics import detection_ap, forecasting_metrics, occupancy_ap, traj_ap
from minidetra.metrics.inputs import prediction_arrays, target_arrays
from minidetra.metrics.occupancy import gt_occupancy, pred_occupancy

TF, DT = 10, 0.5                   # the notebook's futures: 10 waypoints at 2 Hz
ROI_HALF = 25.6                    # the occupancy grid covers [-25.6, 25.6]^2 m


def straight_target(boxes, speeds) -> dict:
    """Ground truth driving straight along its heading at constant speeds (m/s): the notebook's helper."""
    boxes = np.asarray(boxes, float).reshape(-1, 5)
    speeds = np.broadcast_to(np.asarray(speeds, float), (len(boxes),))
    head = np.c_[np.cos(boxes[:, 4]), np.sin(boxes[:, 4])]
    fut = boxes[:, None, :2] + speeds[:, None, None] * (DT * np.arange(1, TF + 1))[None, :, None] * head[:, None]
    hist = boxes[:, None, :2] + speeds[:, None, None] * (0.1 * np.arange(-4, 1))[None, :, None] * head[:, None]
    th = lambda n: np.broadcast_to(boxes[:, None, 4:5], (len(boxes), n, 1))
    return {"boxes": boxes, "futures": np.concatenate([fut, th(TF)], -1), "history": np.concatenate([hist, th(5)], -1),
            "future_valid": np.ones((len(boxes), TF), bool), "dynamic": speeds * 5.0 > 1.0}


def _hard_reference(scores: np.ndarray, gt_id: np.ndarray, hit: np.ndarray) -> np.ndarray:
    """Hard-mAP labels by a loop: walking down the ranking, the first hit of a ground truth is a TP, all else FP."""
    is_tp, claimed = np.zeros(len(scores), bool), set()
    for i in np.argsort(-scores, kind="stable"):
        if hit[i] and gt_id[i] >= 0 and gt_id[i] not in claimed:
            claimed.add(int(gt_id[i]))
            is_tp[i] = True
    return is_tp


def check_exercise_1(hard_true_positives: Callable) -> None:
    """Exercise 1: hard-mAP labels, where a second hit of the same ground truth is a false positive.

    hard_true_positives(scores (D,), gt_id (D,), hit (D,) bool) -> (is_tp (D,) bool, keep (D,) bool), like
    `minidetra.metrics.trajap.soft_true_positives`. Checked against a loop on random trajectories, and by running
    `traj_ap` with it on the notebook's hand example of §4 (two cars, two modes each): every combination gives 1/2.
    """
    rng = np.random.default_rng(5)
    scores, gt_id, hit = rng.random(40), rng.integers(-1, 6, 40), rng.random(40) < 0.6
    is_tp, keep = attempt(1, hard_true_positives, scores, gt_id, hit)
    is_tp, keep = np.asarray(is_tp, bool), np.asarray(keep, bool)
    ref = _hard_reference(scores, gt_id, hit)
    assert is_tp.shape == keep.shape == (40,), \
        f"exercise 1: expected is_tp and keep of shape (40,), got {is_tp.shape} and {keep.shape}"
    assert keep.all(), \
        f"exercise 1: {int((~keep).sum())} trajectories are dropped (keep = False). Hint: hard mAP drops nothing: " \
        f"a duplicate hit stays in the ranking as a false positive"
    assert (is_tp == ref).all(), \
        f"exercise 1: {int((is_tp != ref).sum())} of 40 labels differ from a loop down the ranking (e.g. the " \
        f"trajectory with score {scores[np.argmax(is_tp != ref)]:.3f}). Hint: only the highest-scored hit of each " \
        f"ground truth is a TP; a trajectory with gt_id = -1 never is"
    gt = straight_target([[0, 0, 4.5, 2, 0.0], [0, 8, 4.5, 2, np.pi / 2]], 12.0)
    left = np.array([-np.sin(gt["boxes"][:, 4]), np.cos(gt["boxes"][:, 4])])         # (2, M) unit vectors left
    traj = np.repeat(gt["futures"][:, None], 2, axis=1).copy()                          # (M, F, Tf, 3)
    traj[0, 1, :, :2] += 0.5 * left[:, 0]                                               # A mode 1: a second hit
    traj[1, 0, :, :2] += 2.0 * left[:, 1]                                               # B mode 0: a miss
    pred = {"boxes": gt["boxes"], "scores": np.array([1.0, 0.9]), "traj": traj,
            "mode_probs": np.array([[0.6, 0.4], [0.7, 0.3]])}
    with mock.patch("minidetra.metrics.trajap.soft_true_positives", hard_true_positives):
        out = traj_ap([pred], [gt])
    assert abs(out["traj_ap"] - 0.5) < 1e-9, \
        f"exercise 1: TrajAP of the hand example with your labels is {out['traj_ap']:.4f}, hard mAP gives 1/2"
    print("exercise 1 passes: your hard labels give the hand example of §4 a TrajAP of 1/2")


def ranking_scene(kinds: list, n_gt: int) -> tuple[dict, dict]:
    """The notebook's §2 scene: GT i at (10 i, 0), parked; `kinds`, best first: ("tp", gt, error in m) or ("fp",)."""
    tgt = straight_target([[10.0 * i, 0, 4.5, 2, 0] for i in range(n_gt)], 0.0)
    boxes, traj = [], []
    for j, kind in enumerate(kinds):
        if kind[0] == "tp":
            boxes.append(tgt["boxes"][kind[1]])
            traj.append(tgt["futures"][kind[1], :, :2] + [kind[2], 0.0])
        else:
            boxes.append([5.0 + 10 * j, 30.0, 4.5, 2, 0])
            traj.append(np.zeros((TF, 2)))
    n = len(kinds)
    return {"boxes": np.array(boxes), "scores": np.round(0.95 - 0.08 * np.arange(n), 2),
            "traj": np.array(traj)[:, None], "mode_probs": np.ones((n, 1))}, tgt


def check_exercise_2(counted_errors: Callable, kinds: list) -> None:
    """Exercise 2: which true positives the forecasting metrics count at another operating point.

    counted_errors(kinds, scores (n,), num_gt, target_recall) -> the forecast errors (m) of the counted true
    positives, or None when recall never reaches target_recall. Checked on the notebook's ranking `kinds` (8
    ground truths) and on its first 6 detections against `forecasting_metrics(..., target_recall=...)`: how many
    objects it counts and their mean ADE.
    """
    cases = [(kinds, r) for r in (0.6, 0.8, 0.5, 1.0)] + [(kinds[:6], 0.8), (kinds[:6], 0.6)]
    for ks, recall in cases:
        pred, gt = ranking_scene(ks, 8)
        got = attempt(2, counted_errors, ks, pred["scores"], 8, recall)
        ref = forecasting_metrics([pred], [gt], target_recall=recall)
        case = f"{len(ks)} detections, target_recall = {recall}"
        if ref["ade@1"] is None:
            assert got is None, f"exercise 2 ({case}): recall never reaches {recall}, so the metrics are n/a: " \
                                f"expected None, got {got!r}"
            continue
        assert got is not None, f"exercise 2 ({case}): expected a list of errors, got None; recall does reach {recall}"
        got = [float(e) for e in got]
        count = ref["num_objects"]["static"] + ref["num_objects"]["dynamic"]
        assert len(got) == count and abs(np.mean(got) - ref["ade@1"]) < 1e-9, \
            f"exercise 2 ({case}): you count {len(got)} true positives (mean error {np.mean(got):.3f} m), the " \
            f"metrics count {count} (mean ADE {ref['ade@1']:.3f} m). Hint: the threshold is the score of the first " \
            f"detection at which recall >= target_recall; every true positive scored at or above it counts"
    print("exercise 2 passes: your operating points match forecasting_metrics at recall 0.5, 0.6, 0.8 and 1.0")


def check_exercise_3(occupancy_grids: Callable, scene: dict, pred: dict) -> None:
    """Exercise 3: the §3 occupancy grids at any cell size.

    occupancy_grids(scene, pred, cell) -> (gt (Tf, n, n) bool, occ (Tf, n, n) probabilities), n = 2 R / cell,
    the notebook's by-hand grids with the cell size as an argument. Checked against minidetra's `gt_occupancy`
    and `pred_occupancy` at 0.8 m and 0.2 m.
    """
    tgt_np, pred_np = target_arrays(scene), prediction_arrays(pred)
    for cell in (0.8, 0.2):
        gt, occ = attempt(3, occupancy_grids, scene, pred, cell)
        gt_ref, occ_ref = gt_occupancy(tgt_np, ROI_HALF, cell), pred_occupancy(pred_np, ROI_HALF, cell)
        gt, occ = np.asarray(gt), np.asarray(occ)
        assert gt.shape == gt_ref.shape and occ.shape == occ_ref.shape, \
            f"exercise 3 (cell {cell} m): expected grids of shape {gt_ref.shape} (Tf, n, n) with n = 2 R / cell = " \
            f"{gt_ref.shape[1]}, got {gt.shape} and {occ.shape}. Hint: the cell centres -R + (i + 1/2) cell depend " \
            f"on the cell size too"
        assert (gt.astype(bool) == gt_ref).all(), \
            f"exercise 3 (cell {cell} m): {int((gt.astype(bool) != gt_ref).sum())} ground-truth cells differ from " \
            f"gt_occupancy. Hint: a cell is occupied when its centre lies inside a box at its future pose"
        assert np.allclose(occ, occ_ref, atol=1e-9), \
            f"exercise 3 (cell {cell} m): predicted occupancy differs from pred_occupancy by up to " \
            f"{np.abs(occ - occ_ref).max():.3f}. Hint: P(cell) = 1 - prod over the covering modes of (1 - c pi)"
    print("exercise 3 passes: your grids equal minidetra's at 0.8 m and 0.2 m cells")


def check_exercise_4(with_scores_times: Callable, occ_ap_changes, ap_changes, scene: dict, pred: dict) -> None:
    """Exercise 4: does halving every confidence change OccAP, and detection AP?

    with_scores_times(pred, factor) -> a new prediction dict whose scores are multiplied by factor (the input
    unchanged). occ_ap_changes, ap_changes: True or False, your answers. Checked by computing `occupancy_ap` and
    `detection_ap` (IoU 0.5) of the §3 prediction with its scores and with half of them.
    """
    before = {k: np.array(v, copy=True) for k, v in pred.items()}
    half = attempt(4, with_scores_times, pred, 0.5)
    assert all(np.array_equal(before[k], pred[k]) for k in before), \
        "exercise 4: with_scores_times changed the prediction it was given. Hint: copy the dict (and the scores " \
        "array) before changing it"
    assert isinstance(half, dict) and set(half) >= set(before), \
        f"exercise 4: expected a prediction dict with the keys {sorted(before)}, got {type(half).__name__}"
    assert np.allclose(half["scores"], 0.5 * before["scores"]) and all(
        np.array_equal(np.asarray(half[k]), before[k]) for k in before if k != "scores"), \
        "exercise 4: expected the same prediction with every score multiplied by 0.5 and nothing else changed"
    for name, answer in (("occ_ap_changes", occ_ap_changes), ("ap_changes", ap_changes)):
        assert isinstance(answer, (bool, np.bool_)), f"exercise 4: set {name} to True or False, got {answer!r}"
    occ = [occupancy_ap([p], [scene])["occ_ap"] for p in (pred, half)]
    ap = [detection_ap([p], [scene], 0.5)[0] for p in (pred, half)]
    assert bool(occ_ap_changes) == (abs(occ[1] - occ[0]) > 1e-9), \
        "exercise 4: your answer for OccAP is not what the metric does -- print occupancy_ap of both predictions. " \
        "Hint: OccAP compares the probabilities c pi with fixed thresholds in [0, 1]"
    assert bool(ap_changes) == (abs(ap[1] - ap[0]) > 1e-9), \
        "exercise 4: your answer for detection AP is not what the metric does -- print detection_ap of both. " \
        "Hint: which detections are true positives, and the order in which they come, is all AP uses"
    print("exercise 4 passes: both answers agree with the metrics")
