"""Occupancy average precision, OccAP (paper supplementary §A "Metrics", paragraph OccAP).

OccAP judges detection and forecasting together, without any matching: both are drawn into a space-time grid.

1. Ground truth: a (Tf, L, W) grid of 0/1; cell (t, i, j) is 1 when its centre lies inside a ground-truth box
   moved along its future: centre and heading from the future pose at step t, length and width constant
   (those of the t = 0 box). Steps whose future is not valid draw nothing.
2. Prediction: every detection n draws each of its F modes f along its forecast; the box of mode f occupies a
   cell with probability p_nf = c_n * pi_nf (detection confidence times mode probability). Boxes that overlap
   are treated as independent events, so the cell's probability is

       P(cell occupied) = 1 - prod_{(n, f) covering the cell} (1 - p_nf).

3. For 100 thresholds tau evenly spaced in [0, 1], a cell is predicted occupied when P > tau; counting true
   positives, false positives and false negatives over all cells (all time steps, all scenes of the split) gives
   precision(tau) and recall(tau) (strictly greater, so a cell no detection covers is never "occupied", not
   even at tau = 0, and an empty prediction scores 0), and OccAP is the area under that curve,
   sum_k (R_k - R_{k+1}) P_k over thresholds tau_0 < tau_1 < ... in increasing order (recall falls as tau
   rises; R = 0 above the highest threshold).

Rasterisation is vectorised: each box only tests the cell centres of a square window around it
(point-in-rotated-box test in the box frame), so the cost grows with box area, not grid area.

Differences from the paper: the paper rasterises on the LiDAR grid (0.1 m cells over 80 m). We use 0.4 m cells
over the toy world's RoI, [-25.6, 25.6]^2 m (a 128 x 128 grid, the `tiny` BEV grid), because the toy world's
targets live in that RoI and 0.4 m is well below a car's width (`MetricsConfig.occ_cell`, `roi_half`). When a
forecast has no headings (only x, y), they come from backward differences of the waypoints, keeping the previous
heading below 0.1 m of displacement (the t = 0 heading is the detected box's; `backward_difference_headings`).
"""
from __future__ import annotations

import numpy as np

from minidetra.metrics.inputs import load_split

_MAX_TESTS = 2_000_000        # point-in-box tests per vectorised chunk (bounds memory)


def grid_cells(roi_half: float, cell: float) -> int:
    """Cells per side of the square occupancy grid covering [-roi_half, roi_half]^2."""
    return int(round(2 * roi_half / cell))


def box_cells(boxes: np.ndarray, roi_half: float, cell: float) -> tuple[np.ndarray, np.ndarray]:
    """Which grid cells have their centre inside which box.

    Args:
        boxes: (K, 5) boxes (x, y, l, w, theta), metres / radians, ego frame.
        roi_half, cell: grid extent and cell size (m). Cell (i, j) has centre (-R + (j + .5) v, -R + (i + .5) v).
    Returns:
        (box_index (E,), flat_cell (E,)) int64 pairs, flat_cell = i * W + j, for every (box, covered cell).
    """
    size = grid_cells(roi_half, cell)
    finite = np.isfinite(boxes).all(axis=1)
    half_diag = np.where(finite, 0.5 * np.hypot(boxes[:, 2], boxes[:, 3]), 0.0)
    reach = np.minimum(np.ceil(half_diag / cell).astype(np.int64) + 1, size)       # (K,) window half-size
    reach = 2 ** np.ceil(np.log2(np.maximum(reach, 1))).astype(np.int64)           # few distinct window sizes
    out_box, out_cell = [], []
    for h in np.unique(reach[finite]):
        off = np.arange(-h, h + 1)                                                 # (S,)
        members = np.nonzero(finite & (reach == h))[0]
        step = max(1, _MAX_TESTS // len(off) ** 2)
        for start in range(0, len(members), step):
            k = members[start:start + step]
            x, y, l, w, th = (boxes[k, c][:, None, None] for c in range(5))        # (k, 1, 1) each
            ii = np.floor((y + roi_half) / cell).astype(np.int64) + off[None, :, None]   # (k, S, 1) rows (y)
            jj = np.floor((x + roi_half) / cell).astype(np.int64) + off[None, None, :]   # (k, 1, S) cols (x)
            dx = -roi_half + (jj + 0.5) * cell - x                                 # (k, 1, S)
            dy = -roi_half + (ii + 0.5) * cell - y                                 # (k, S, 1)
            along = dx * np.cos(th) + dy * np.sin(th)                              # (k, S, S) box frame
            across = -dx * np.sin(th) + dy * np.cos(th)                            # (k, S, S)
            inside = (np.abs(along) <= l / 2) & (np.abs(across) <= w / 2)
            inside &= (ii >= 0) & (ii < size) & (jj >= 0) & (jj < size)
            b, r, c = np.nonzero(inside)
            out_box.append(k[b])
            out_cell.append((ii[b, r, 0] * size + jj[b, 0, c]))
    if not out_box:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    return np.concatenate(out_box), np.concatenate(out_cell)


def backward_difference_headings(start: np.ndarray, xy: np.ndarray, min_step: float = 0.1) -> np.ndarray:
    """Headings of waypoints from backward differences, keeping the previous heading when barely moving.

    The heading at step t is that of the displacement from the last position where the object moved (the start
    before its first move); a step that moves no more than `min_step` keeps the previous heading. (The pose
    update's `minidetra.model.pose_update.headings_from_waypoints` follows another rule: central differences,
    0.25 m.)

    Args:
        start: (N, 3) pose (x, y, theta) at t = 0. xy: (N, F, Tf, 2) future waypoints. min_step: metres.
    Returns:
        (N, F, Tf) headings in radians.
    """
    n, f, tf, _ = xy.shape
    prev_xy = np.broadcast_to(start[:, None, :2], (n, f, 2))
    heading = np.broadcast_to(start[:, None, 2], (n, f)).copy()                   # (N, F)
    out = np.zeros((n, f, tf))
    for t in range(tf):
        d = xy[:, :, t] - prev_xy                                                  # (N, F, 2)
        moving = np.hypot(d[..., 0], d[..., 1]) > min_step
        heading = np.where(moving, np.arctan2(d[..., 1], d[..., 0]), heading)
        prev_xy = np.where(moving[..., None], xy[:, :, t], prev_xy)
        out[:, :, t] = heading
    return out


def gt_occupancy(target: dict, roi_half: float, cell: float) -> np.ndarray:
    """(Tf, L, W) bool ground-truth occupancy of one scene (converted target dict)."""
    futures, valid, dims = target["futures"], target["future_valid"], target["boxes"][:, 2:4]
    tf, size = futures.shape[1], grid_cells(roi_half, cell)
    m_idx, t_idx = np.nonzero(valid)                                               # (K,) valid (object, step)
    boxes = np.concatenate([futures[m_idx, t_idx, :2], dims[m_idx], futures[m_idx, t_idx, 2:3]], axis=1)
    b, c = box_cells(boxes, roi_half, cell)
    occ = np.zeros(tf * size * size, dtype=bool)
    occ[t_idx[b] * size * size + c] = True
    return occ.reshape(tf, size, size)


def pred_occupancy(pred: dict, roi_half: float, cell: float, tf: int | None = None) -> np.ndarray:
    """(Tf, L, W) predicted occupancy probability of one scene (converted prediction dict)."""
    traj, det = pred["traj"], pred["boxes"]
    n, f, tf_pred = traj.shape[:3]
    tf = tf_pred if tf is None else tf                                             # (an empty scene may differ)
    size = grid_cells(roi_half, cell)
    if traj.shape[-1] >= 3:
        heading = traj[..., 2]                                                      # (N, F, Tf)
    else:
        heading = backward_difference_headings(det[:, [0, 1, 4]], traj[..., :2])
    dims = np.broadcast_to(det[:, None, None, 2:4], (n, f, tf_pred, 2))
    boxes = np.concatenate([traj[..., :2], dims, heading[..., None]], axis=-1).reshape(-1, 5)  # (N*F*Tf, 5)
    prob = np.broadcast_to((pred["scores"][:, None] * pred["mode_probs"])[..., None], (n, f, tf_pred)).reshape(-1)
    t_idx = np.broadcast_to(np.arange(tf_pred), (n, f, tf_pred)).reshape(-1)
    b, c = box_cells(boxes, roi_half, cell)
    free = np.ones(tf * size * size)                                               # prod of (1 - p)
    np.multiply.at(free, t_idx[b] * size * size + c, 1.0 - prob[b])
    return (1.0 - free).reshape(tf, size, size)


def occupancy_counts(prob: np.ndarray, gt: np.ndarray, thresholds: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per threshold, how many occupied / free ground-truth cells have prob > threshold: two (K,) arrays."""
    level = np.searchsorted(thresholds, prob.ravel(), side="left")                 # thresholds < p
    k = len(thresholds)
    hits = np.bincount(level[gt.ravel()], minlength=k + 1)[::-1].cumsum()[::-1][1:]      # (K,) TP
    false = np.bincount(level[~gt.ravel()], minlength=k + 1)[::-1].cumsum()[::-1][1:]    # (K,) FP
    return hits, false


def scene_occupancy_counts(pred: dict, tgt: dict, roi_half: float, cell: float, thresholds: np.ndarray
                           ) -> tuple[np.ndarray, np.ndarray, int]:
    """One scene's contribution to OccAP (converted dicts): (TP (K,), FP (K,), occupied ground-truth cells)."""
    gt = gt_occupancy(tgt, roi_half, cell)                                         # (Tf, L, W)
    prob = pred_occupancy(pred, roi_half, cell, tf=gt.shape[0])                    # (Tf, L, W)
    hits, false = occupancy_counts(prob, gt, thresholds)
    return hits, false, int(gt.sum())


def occupancy_ap_from_counts(tp: np.ndarray, fp: np.ndarray, num_occupied: np.ndarray
                             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Precision, recall and OccAP (step 3) from cell counts pooled over a split, for one or many splits.

    Args:
        tp, fp: (..., K) true / false positive cells per threshold (increasing thresholds).
        num_occupied: (...,) occupied ground-truth cells.
    Returns:
        precision (..., K), recall (..., K), OccAP (...,) (NaN where no cell is occupied).
    """
    num_occupied = np.asarray(num_occupied)
    precision = np.where(tp + fp > 0, tp / np.maximum(tp + fp, 1), 1.0)
    recall = tp / np.maximum(num_occupied, 1)[..., None]
    rec_desc, prec_desc = recall[..., ::-1], precision[..., ::-1]                  # highest threshold first
    ap = np.sum(np.diff(rec_desc, axis=-1, prepend=0.0) * prec_desc, axis=-1)
    return precision, recall, np.where(num_occupied > 0, ap, np.nan)


def occupancy_ap(predictions: list, targets: list, roi_half: float = 25.6, cell: float = 0.4,
                 num_thresholds: int = 100) -> dict:
    """OccAP over a split.

    Args:
        predictions / targets: per-scene dicts (see `minidetra.metrics.inputs`); all detections are used.
        roi_half, cell: occupancy grid (metres); num_thresholds: evenly spaced in [0, 1].
    Returns:
        {"occ_ap": float or None (no occupied ground-truth cell), "thresholds", "precision", "recall": (K,)}.
    """
    preds, tgts = load_split(predictions, targets)
    thresholds = np.linspace(0.0, 1.0, num_thresholds)
    tp = np.zeros(num_thresholds, np.int64)
    fp = np.zeros(num_thresholds, np.int64)
    num_occupied = 0
    for p, t in zip(preds, tgts):
        hits, false, occupied = scene_occupancy_counts(p, t, roi_half, cell, thresholds)
        tp, fp, num_occupied = tp + hits, fp + false, num_occupied + occupied
    precision, recall, ap = occupancy_ap_from_counts(tp, fp, num_occupied)
    return {"occ_ap": None if num_occupied == 0 else float(ap), "thresholds": thresholds, "precision": precision,
            "recall": recall}
