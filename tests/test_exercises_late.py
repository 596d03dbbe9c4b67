"""The exercise checks of notebooks 06-10 (`minidetra/exercises/nb06.py` ... `nb10.py`) fail on the scaffold and on
plausible wrong answers, with the message that points at the mistake, and pass on a correct answer.

The correct answers live here, not in the notebooks.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

import minidetra.geometry as geo
import minidetra.losses as losses
from minidetra.config import tiny
from minidetra.data import SceneDataset, collate_scenes
from minidetra.exercises import nb06, nb07, nb08, nb09, nb10
from minidetra.map.lane_graph import LaneGraphTransform
from minidetra.metrics.trajap import soft_true_positives
from minidetra.model.lidar_attention import LEVELS
from minidetra.model.map_attention import knn_indices
from minidetra.model.pose_update import headings_from_waypoints

ROOT = Path(__file__).resolve().parents[1]
CFG = tiny().model


def scaffold(*args, **kwargs):
    raise NotImplementedError("exercise: the scaffold")


PASSES = "passes"


def outcome(check, *args) -> str:
    """PASSES, or the failure message of the check."""
    try:
        check(*args)
    except AssertionError as err:
        return f"fails: {err}"
    return PASSES


def expect(expected: str, result: str) -> None:
    """The check passed when `expected` is PASSES, else it failed with a message holding `expected`."""
    if expected == PASSES:
        assert result == PASSES, result
    else:
        assert result.startswith("fails: ") and expected in result, result


# --- notebook 06 ----------------------------------------------------------------------------------------------------

def map_attention_every_step(layer, Q, poses, map_tokens):
    B, N, F_, T, d = Q.shape
    frame = poses.reshape(B, -1, 3)                                         # every step's poses
    index, index_valid = knn_indices(frame[..., :2], map_tokens["pose"][..., :2], map_tokens["valid"], layer.k)
    update = layer.cross(Q.reshape(B, -1, 1, d), frame, map_tokens["tokens"], map_tokens["pose"],
                         map_tokens["valid"], index, index_valid)
    return layer.residual(Q, update.view(Q.shape))


def three_steps_only(layer, Q, poses, map_tokens):
    return layer(Q, poses, map_tokens)


def _offsets(layer, q):
    B, Qn, _ = q.shape
    return layer.sampling_offsets(q).view(B, Qn, layer.heads, LEVELS, layer.points, 2)


def sampling_in_cells(layer, q, frame, level_shapes, roi_half):
    cell = torch.tensor([2 * roi_half / w for _, w in level_shapes])
    return frame[:, :, None, None, None, :2] + _offsets(layer, q) * cell[:, None, None]


def cells_rotated(layer, q, frame, level_shapes, roi_half):
    cell = torch.tensor([2 * roi_half / w for _, w in level_shapes])
    theta = frame[:, :, 2][:, :, None, None, None]
    return frame[:, :, None, None, None, :2] + geo.rotate(_offsets(layer, q) * cell[:, None, None], theta)


def metres_unrotated(layer, q, frame, level_shapes, roi_half):
    return frame[:, :, None, None, None, :2] + _offsets(layer, q)


def metres_rotated(layer, q, frame, level_shapes, roi_half):
    return layer.sampling(q, frame)[0]


def kth_nearest_distance(query_xy, token_xy, token_valid, k):
    dist = torch.cdist(query_xy, token_xy).masked_fill(~token_valid[:, None], math.inf)   # (B, Q, M)
    if k > dist.shape[-1]:
        return torch.full(dist.shape[:2], math.inf, dtype=dist.dtype)
    return dist.sort(dim=-1).values[..., k - 1]


def kth_squared(query_xy, token_xy, token_valid, k):
    return kth_nearest_distance(query_xy, token_xy, token_valid, k) ** 2


def kth_with_padding(query_xy, token_xy, token_valid, k):
    return torch.cdist(query_xy, token_xy).sort(dim=-1).values[..., k - 1]


@pytest.mark.parametrize("answer, expected", [
    (scaffold, "exercise 1 is not written yet"),
    (three_steps_only, "come out unchanged"),
    (map_attention_every_step, PASSES),
])
def test_nb06_exercise_1_map_at_every_step(answer, expected):
    expect(expected, outcome(nb06.check_exercise_1, answer, CFG))


@pytest.mark.parametrize("answer, expected", [
    (scaffold, "exercise 2 is not written yet"),
    (metres_rotated, "these are minidetra's points"),
    (cells_rotated, "do not rotate them by the heading"),
    (metres_unrotated, "one cell of its own level"),
    (sampling_in_cells, PASSES),
])
def test_nb06_exercise_2_offsets_in_cells(answer, expected):
    expect(expected, outcome(nb06.check_exercise_2, answer, CFG))


@pytest.mark.parametrize("answer, expected", [
    (scaffold, "exercise 3 is not written yet"),
    (kth_squared, "squared distances"),
    (kth_with_padding, "among the valid tokens"),
    (kth_nearest_distance, PASSES),
])
def test_nb06_exercise_3_kth_neighbour(answer, expected):
    expect(expected, outcome(nb06.check_exercise_3, answer))


# --- notebook 07 ----------------------------------------------------------------------------------------------------

def smallest_min_disp(xy0, theta0, waypoints):
    path = np.vstack([xy0, waypoints])
    n = len(waypoints)
    diffs = [(path[s + 1] - path[s - 1]) / 2 for s in range(1, n)] + [path[n] - path[n - 1]]
    return max(float(np.hypot(*d)) for d in diffs)


def largest_step(xy0, theta0, waypoints):
    return float(np.hypot(*np.diff(np.vstack([xy0, waypoints]), axis=0).T).max())


def headings_backward(xy0, theta0, waypoints, min_disp):
    path, out, current = np.vstack([xy0, waypoints]), [], theta0
    for s in range(1, len(path)):
        d = path[s] - path[s - 1]
        if np.hypot(*d) >= min_disp:
            current = math.atan2(d[1], d[0])
        out.append(current)
    return np.array(out)


def headings_central(xy0, theta0, waypoints, min_disp):
    return headings_from_waypoints(torch.tensor(xy0), torch.tensor(float(theta0), dtype=torch.float64),
                                   torch.tensor(waypoints), min_disp).numpy()


def block_input_poses(model, batch):
    received = []
    hooks = [blk.register_forward_pre_hook(lambda module, args: received.append(args[1])) for blk in model.blocks]
    try:
        model(batch)
    finally:
        for hook in hooks:
            hook.remove()
    return received


def block_output_poses(model, batch):
    received = []
    hooks = [blk.register_forward_hook(lambda module, args, out: received.append(out[1])) for blk in model.blocks]
    model(batch)
    for hook in hooks:
        hook.remove()
    return received


def hooks_left_on(model, batch):
    received = []
    for blk in model.blocks:
        blk.register_forward_pre_hook(lambda module, args: received.append(args[1]))
    model(batch)
    return received


@pytest.fixture(scope="module")
def scene_batch():
    dataset = SceneDataset(ROOT / "data_tiny", "train", transform=LaneGraphTransform(CFG.map))
    return collate_scenes([dataset[5]])


@pytest.mark.parametrize("answer, expected", [
    (scaffold, "exercise 1 is not written yet"),
    (largest_step, "is more than needed"),
    (smallest_min_disp, PASSES),
])
def test_nb07_exercise_1_smallest_min_disp(answer, expected):
    expect(expected, outcome(nb07.check_exercise_1, answer))


@pytest.mark.parametrize("answer, expected", [
    (scaffold, "exercise 2 is not written yet"),
    (headings_central, "exact tangents"),
    (headings_backward, PASSES),
])
def test_nb07_exercise_2_backward_differences(answer, expected):
    expect(expected, outcome(nb07.check_exercise_2, answer))


@pytest.mark.parametrize("answer, expected", [
    (scaffold, "exercise 3 is not written yet"),
    (block_output_poses, "did you record the block's outputs"),
    (hooks_left_on, "still carry a forward pre-hook"),
    (block_input_poses, PASSES),
])
def test_nb07_exercise_3_frozen_poses(answer, expected, scene_batch):
    expect(expected, outcome(nb07.check_exercise_3, answer, CFG, scene_batch))


# --- notebook 08 ----------------------------------------------------------------------------------------------------

def giou_bbox(a, b):
    ta, tb = torch.tensor(a)[None], torch.tensor(b)[None]
    iou = float(geo.rotated_iou(ta, tb))
    union = (a[2] * a[3] + b[2] * b[3]) / (1 + iou)                         # inter = iou * union
    corners = torch.cat([geo.box_corners(ta), geo.box_corners(tb)], 1)[0].numpy()
    c = np.ptp(corners[:, 0]) * np.ptp(corners[:, 1])
    return iou - (c - union) / c


def giou_hull(a, b):
    return float(geo.rotated_giou(torch.tensor(a)[None], torch.tensor(b)[None]))


TURNED = (np.array([0.0, 0.0, 4.5, 1.9, 0.3]), np.array([0.0, 0.0, 4.5, 1.9, 0.3 + math.pi / 4]))
SAME_AXIS_ALIGNED = (np.array([0.0, 0.0, 4.0, 2.0, 0.0]), np.array([0.0, 0.0, 4.0, 2.0, 0.0]))


def winner_modes_l1(mu, target, valid):
    cost = (mu - target[:, None]).abs().sum(-1)                              # (K, F, Tf)
    cost = torch.where(valid[:, None], cost, torch.zeros_like(cost))
    return (cost.sum(-1) / valid.sum(-1, keepdim=True).clamp_min(1)).argmin(-1)


L1_DIFFERS = (np.array([[[1.0, 1.0]], [[1.6, 0.0]]]), np.zeros((1, 2)))   # L1 2 m vs 1.6 m, L2 1.41 m vs 1.6 m
L1_AGREES = (np.array([[[1.0, 0.0]], [[2.0, 0.0]]]), np.zeros((1, 2)))

S, TF = 64, 10
TIMES = torch.arange(1, TF + 1) * 0.5


def _wta_futures():
    """The notebook's WTA experiment: 60 % straight at 6 m/s, 40 % a left turn of radius 20 m, 0.3 m noise."""
    straight = torch.stack([6.0 * TIMES, torch.zeros(TF)], -1)
    angle = 6.0 * TIMES / 20.0
    left = torch.stack([20 * torch.sin(angle), 20 * (1 - torch.cos(angle))], -1)
    turns = torch.arange(S) < int(0.4 * S)
    g = torch.Generator().manual_seed(0)
    return torch.where(turns[:, None, None], left, straight) + 0.3 * torch.randn(S, TF, 2, generator=g)


FUTURES, KNOWN = _wta_futures(), torch.ones(S, TF, dtype=torch.bool)


def fit_modes_from(kind, heading0, steps=150):
    n = len(heading0)
    mu = (2.0 * TIMES[None, :, None] * torch.stack([heading0.cos(), heading0.sin()], -1)[:, None]).requires_grad_(True)
    log_scale = torch.zeros(n, TF, 2, requires_grad=True)
    logits = torch.zeros(n, requires_grad=True)
    opt = torch.optim.Adam([mu, log_scale, logits], lr=0.3)
    for _ in range(steps):
        m, s = mu.expand(S, n, TF, 2), log_scale.exp().expand(S, n, TF, 2)
        if kind == "wta":
            win = losses.winner_modes(m, FUTURES, KNOWN)
            rows = torch.arange(S)
            loss = losses.laplace_nll(m[rows, win], s[rows, win], FUTURES, KNOWN) + \
                F.cross_entropy(logits.expand(S, n), win)
        else:
            loss = losses.laplace_nll(m, s, FUTURES[:, None].expand(S, n, TF, 2), KNOWN[:, None].expand(S, n, TF))
        opt.zero_grad()
        loss.backward()
        opt.step()
    return mu.detach(), logits.detach().softmax(-1)


def always_three_modes(kind, heading0, steps=150):
    return fit_modes_from(kind, torch.tensor([-0.6, 0.1, 0.9]), steps)


@pytest.fixture(scope="module")
def fits():
    return {kind: fit_modes_from(kind, torch.tensor([-0.6, 0.1, 0.9])) for kind in ("wta", "average")}


@pytest.mark.parametrize("answer, pair, expected", [
    (scaffold, TURNED, "exercise 1 is not written yet"),
    (giou_hull, TURNED, "returns the convex-hull gIoU"),
    (giou_bbox, SAME_AXIS_ALIGNED, "differ by only"),
    (giou_bbox, None, "set pair_that_differs"),
    (giou_bbox, TURNED, PASSES),
])
def test_nb08_exercise_1_bounding_box_giou(answer, pair, expected):
    expect(expected, outcome(nb08.check_exercise_1, answer, pair))


@pytest.mark.parametrize("answer, example, expected", [
    (scaffold, L1_DIFFERS, "exercise 2 is not written yet"),
    (losses.winner_modes, L1_DIFFERS, "mean-L2 winners"),
    (winner_modes_l1, L1_AGREES, "both criteria pick"),
    (winner_modes_l1, L1_DIFFERS, PASSES),
])
def test_nb08_exercise_2_l1_winner(answer, example, expected):
    expect(expected, outcome(nb08.check_exercise_2, answer, example))


@pytest.mark.parametrize("answer, expected", [
    (scaffold, "exercise 3 is not written yet"),
    (always_three_modes, "expected 1 mode"),
    (fit_modes_from, PASSES),
])
def test_nb08_exercise_3_more_modes(answer, expected, fits):
    expect(expected, outcome(nb08.check_exercise_3, answer, fits))


# --- notebook 09 ----------------------------------------------------------------------------------------------------

def hard_true_positives(scores, gt_id, hit):
    order = np.argsort(-scores, kind="stable")
    is_tp = np.zeros(len(scores), bool)
    hits = order[hit[order] & (gt_id[order] >= 0)]
    _, first = np.unique(gt_id[hits], return_index=True)
    is_tp[hits[first]] = True
    return is_tp, np.ones(len(scores), bool)


KINDS = [("tp", 0, 0.5), ("tp", 1, 1.0), ("fp",), ("tp", 2, 0.5), ("tp", 3, 1.5), ("tp", 4, 0.5), ("fp",),
         ("tp", 5, 1.0), ("tp", 6, 0.5), ("tp", 7, 9.0), ("fp",)]          # the notebook's ranking of §2


def _counted(kinds, scores, num_gt, target_recall, at_or_above=True):
    recall = np.cumsum([k[0] == "tp" for k in kinds]) / num_gt
    if not (recall >= target_recall - 1e-12).any():
        return None
    threshold = scores[int(np.argmax(recall >= target_recall - 1e-12))]
    return [k[2] for k, s in zip(kinds, scores) if k[0] == "tp" and (s >= threshold if at_or_above else s > threshold)]


def counted_errors(kinds, scores, num_gt, target_recall):
    return _counted(kinds, scores, num_gt, target_recall)


def counted_strictly_above(kinds, scores, num_gt, target_recall):
    return _counted(kinds, scores, num_gt, target_recall, at_or_above=False)


def occupancy_grids(scene, pred, cell, roi_half=25.6):
    n = int(round(2 * roi_half / cell))
    centres = -roi_half + (np.arange(n) + 0.5) * cell
    cx, cy = np.meshgrid(centres, centres)

    def inside(x, y, l, w, th):
        dx, dy = cx - x, cy - y
        along, across = dx * np.cos(th) + dy * np.sin(th), -dx * np.sin(th) + dy * np.cos(th)
        return (np.abs(along) <= l / 2) & (np.abs(across) <= w / 2)

    tf = scene["futures"].shape[1]
    gt = np.zeros((tf, n, n), bool)
    for m in range(len(scene["boxes"])):
        for t in np.nonzero(scene["future_valid"][m])[0]:
            gt[t] |= inside(*scene["futures"][m, t, :2], *scene["boxes"][m, 2:4], scene["futures"][m, t, 2])
    free = np.ones((tf, n, n))
    for i in range(len(pred["boxes"])):
        for f in range(pred["traj"].shape[1]):
            p = pred["scores"][i] * pred["mode_probs"][i, f]
            for t in range(tf):
                free[t] *= 1 - p * inside(*pred["traj"][i, f, t, :2], *pred["boxes"][i, 2:4], pred["traj"][i, f, t, 2])
    return gt, 1 - free


def grids_at_04(scene, pred, cell):
    return occupancy_grids(scene, pred, 0.4)


def with_scores_times(pred, factor):
    return dict(pred, scores=pred["scores"] * factor)


def scores_times_in_place(pred, factor):
    pred["scores"] *= factor
    return pred


def _fake_prediction(scene, rng):
    """The notebook's §3 made-up model: noisy boxes, three modes (true future + a random walk / standing still /
    turned by 20 degrees, probabilities 0.7 / 0.2 / 0.1) and two false positives."""
    gt, fut = scene["boxes"].astype(float), scene["futures"].astype(float)
    m = len(gt)
    boxes = gt + np.c_[rng.normal(0, 0.3, (m, 2)), np.zeros((m, 2)), rng.normal(0, 0.03, m)]
    true = fut[..., :2] - gt[:, None, :2]
    rot = np.array([[np.cos(0.35), -np.sin(0.35)], [np.sin(0.35), np.cos(0.35)]])
    walk = np.cumsum(rng.normal(0, 0.2, true.shape), axis=1)
    xy = boxes[:, None, None, :2] + np.stack([true + walk, np.zeros_like(true), true @ rot.T], 1)
    traj = np.concatenate([xy, np.broadcast_to(fut[:, None, :, 2:3], xy.shape[:3] + (1,))], -1)
    fp_boxes = np.array([[-15.0, 18.0, 4.5, 2.0, 0.3], [12.0, -20.0, 4.5, 2.0, -1.2]])
    fp_traj = np.broadcast_to(np.c_[fp_boxes[:, :2], fp_boxes[:, 4:]][:, None, None], (2, 3, TF, 3))
    return {"boxes": np.r_[boxes, fp_boxes], "scores": np.r_[rng.uniform(0.75, 0.95, m), [0.5, 0.3]],
            "traj": np.r_[traj, fp_traj], "mode_probs": np.tile([0.7, 0.2, 0.1], (m + 2, 1))}


@pytest.fixture(scope="module")
def metric_scene():
    val = SceneDataset(ROOT / "data_tiny", "val")
    scene = max((val[i] for i in range(min(len(val), 8))), key=lambda s: int(s["dynamic"].sum()))
    return scene, _fake_prediction(scene, np.random.default_rng(0))


@pytest.mark.parametrize("answer, expected", [
    (scaffold, "exercise 1 is not written yet"),
    (soft_true_positives, "are dropped"),
    (hard_true_positives, PASSES),
])
def test_nb09_exercise_1_hard_map(answer, expected):
    expect(expected, outcome(nb09.check_exercise_1, answer))


@pytest.mark.parametrize("answer, expected", [
    (scaffold, "exercise 2 is not written yet"),
    (counted_strictly_above, "every true positive scored at or above it counts"),
    (counted_errors, PASSES),
])
def test_nb09_exercise_2_operating_point(answer, expected):
    expect(expected, outcome(nb09.check_exercise_2, answer, KINDS))


@pytest.mark.parametrize("answer, expected", [
    (scaffold, "exercise 3 is not written yet"),
    (grids_at_04, "expected grids of shape (10, 64, 64)"),
    (occupancy_grids, PASSES),
])
def test_nb09_exercise_3_resolution(answer, expected, metric_scene):
    expect(expected, outcome(nb09.check_exercise_3, answer, *metric_scene))


@pytest.mark.parametrize("answer, occ_changes, ap_changes, expected", [
    (scaffold, True, False, "exercise 4 is not written yet"),
    (scores_times_in_place, True, False, "changed the prediction it was given"),
    (with_scores_times, None, None, "set occ_ap_changes to True or False"),
    (with_scores_times, False, False, "your answer for OccAP"),
    (with_scores_times, True, True, "your answer for detection AP"),
    (with_scores_times, True, False, PASSES),
])
def test_nb09_exercise_4_confidence(answer, occ_changes, ap_changes, expected, metric_scene):
    scene, pred = metric_scene
    pred = {k: v.copy() for k, v in pred.items()}                            # the in-place answer may change it
    expect(expected, outcome(nb09.check_exercise_4, answer, occ_changes, ap_changes, scene, pred))


# --- notebook 10 ----------------------------------------------------------------------------------------------------

def anytime_tradeoff(rows, times_ms, block, key="ade@6"):
    first, here, last = rows[0][key], rows[block][key], rows[-1][key]
    kept = None if None in (first, here, last) or first == last else (first - here) / (first - last)
    return kept, 1 - times_ms[block] / times_ms[-1]


def time_fraction_spent(rows, times_ms, block, key="ade@6"):
    return anytime_tradeoff(rows, times_ms, block, key)[0], times_ms[block] / times_ms[-1]


def ratio_to_final(rows, times_ms, block, key="ade@6"):
    return rows[-1][key] / rows[block][key], anytime_tradeoff(rows, times_ms, block, key)[1]


def lsq_velocity(times, centroids):
    times, centroids = np.asarray(times, float), np.asarray(centroids, float)
    if len(np.unique(times)) < 2:
        return np.zeros(2)
    design = np.c_[np.ones_like(times), times]                               # (H, 2): intercept, slope
    return np.linalg.lstsq(design, centroids, rcond=None)[0][1]


def first_and_last(times, centroids):
    if len(times) < 2:
        return np.zeros(2)
    return (np.asarray(centroids)[-1] - np.asarray(centroids)[0]) / (times[-1] - times[0])


@pytest.fixture(scope="module")
def shipped_table():
    import json
    return json.loads((ROOT / "checkpoints" / "tiny" / "eval_test256.json").read_text())


@pytest.mark.parametrize("answer, expected", [
    (scaffold, "exercise 1 is not written yet"),
    (time_fraction_spent, "saved should be a share"),
    (ratio_to_final, "is not the share of the block-0 -> final change"),
    (anytime_tradeoff, PASSES),
])
def test_nb10_exercise_1_anytime(answer, expected, shipped_table):
    expect(expected, outcome(nb10.check_exercise_1, answer, shipped_table, [37.0, 62.0, 85.0, 109.0]))


@pytest.mark.parametrize("answer, expected", [
    (scaffold, "exercise 2 is not written yet"),
    (first_and_last, "first and last centroids only"),
    (lsq_velocity, PASSES),
])
def test_nb10_exercise_2_lsq_velocity(answer, expected):
    expect(expected, outcome(nb10.check_exercise_2, answer))
