"""What the metrics read: one scene's predictions and one scene's ground truth, checked and turned into numpy.

Every metric in `minidetra.metrics` takes a list of per-scene **prediction dicts** and a list of per-scene
**target dicts** (same order, one entry per scene). Arrays may be numpy arrays or torch tensors; they are
converted to float64 / bool numpy here, so the metric code itself is plain numpy. All positions are in the
ego frame of the scene at t = 0 (metres, radians).

Prediction dict (one scene, N detections, F modes, Tf future steps at 2 Hz):
    boxes       (N, 5)            detected boxes (x, y, l, w, theta) at t = 0
    scores      (N,)              detection confidence in [0, 1]
    traj        (N, F, Tf, 2|3)   future waypoints (x, y) or poses (x, y, theta) at t = 0.5 s ... 5.0 s
    mode_probs  (N, F)            mode probabilities in [0, 1] (normally summing to 1 over F)
    valid       (N,) bool         optional; False rows (padded queries) are dropped

Target dict (one scene, M ground-truth objects: the scene's arrays, see `minidetra.data.schema`):
    boxes         (M, 5)          ground-truth boxes at t = 0
    futures       (M, Tf, 3)      ground-truth future poses (x, y, theta)
    future_valid  (M, Tf) bool    True where the future pose is known
    dynamic       (M,) bool       True when the object moves more than 1 m over the horizon
    history       (M, H, 3)       optional; past poses at the sweep times (oldest first, last = t = 0),
                                  used for the current speed in TrajAP
"""
from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch

from minidetra.geometry import pairwise_rotated_iou


def as_numpy(x: Any, dtype: Any = np.float64) -> np.ndarray:
    """A numpy copy of a numpy array, torch tensor or nested list, cast to `dtype`."""
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    return np.asarray(x).astype(dtype, copy=False)


def _check_shape(name: str, arr: np.ndarray, ndim: int, tail: tuple, what: str) -> None:
    if arr.ndim != ndim or any(t is not None and arr.shape[i + ndim - len(tail)] != t for i, t in enumerate(tail)):
        raise ValueError(f"{what}: '{name}' must have shape {_fmt(ndim, tail)}, got {tuple(arr.shape)}")


def _fmt(ndim: int, tail: tuple) -> str:
    dims = ["?"] * (ndim - len(tail)) + ["?" if t is None else str(t) for t in tail]
    return "(" + ", ".join(dims) + ")"


def prediction_arrays(pred: Mapping[str, Any]) -> dict[str, np.ndarray]:
    """Check one scene's prediction dict (see the module docstring) and return float64 numpy arrays.

    Rows with `valid == False` are removed. `traj` keeps its last dimension (2 or 3).
    """
    for key in ("boxes", "scores", "traj", "mode_probs"):
        if key not in pred:
            raise ValueError(f"prediction: missing key '{key}'")
    out = {k: as_numpy(pred[k]) for k in ("boxes", "scores", "traj", "mode_probs")}
    _check_shape("boxes", out["boxes"], 2, (5,), "prediction")
    _check_shape("scores", out["scores"], 1, (), "prediction")
    _check_shape("mode_probs", out["mode_probs"], 2, (), "prediction")
    if out["traj"].ndim != 4 or out["traj"].shape[-1] not in (2, 3):
        raise ValueError(f"prediction: 'traj' must have shape (N, F, Tf, 2|3), got {tuple(out['traj'].shape)}")
    n, f = out["mode_probs"].shape
    if out["boxes"].shape[0] != n or out["scores"].shape[0] != n or out["traj"].shape[:2] != (n, f):
        raise ValueError(f"prediction: inconsistent N/F: boxes {out['boxes'].shape}, scores {out['scores'].shape}, "
                         f"traj {out['traj'].shape}, mode_probs {out['mode_probs'].shape}")
    if "valid" in pred and pred["valid"] is not None:
        valid = as_numpy(pred["valid"], bool)
        if valid.shape != (n,):
            raise ValueError(f"prediction: 'valid' must have shape ({n},), got {valid.shape}")
        out = {k: v[valid] for k, v in out.items()}
    for key in ("scores", "mode_probs"):
        v = out[key]
        if v.size and (not np.isfinite(v).all() or v.min() < 0.0 or v.max() > 1.0):
            raise ValueError(f"prediction: '{key}' must be probabilities in [0, 1] (apply sigmoid/softmax first)")
    return out


def target_arrays(tgt: Mapping[str, Any]) -> dict[str, np.ndarray]:
    """Check one scene's target dict (see the module docstring) and return numpy arrays."""
    for key in ("boxes", "futures", "future_valid", "dynamic"):
        if key not in tgt:
            raise ValueError(f"target: missing key '{key}'")
    out = {"boxes": as_numpy(tgt["boxes"]), "futures": as_numpy(tgt["futures"]),
           "future_valid": as_numpy(tgt["future_valid"], bool), "dynamic": as_numpy(tgt["dynamic"], bool)}
    _check_shape("boxes", out["boxes"], 2, (5,), "target")
    _check_shape("futures", out["futures"], 3, (3,), "target")
    m, tf = out["futures"].shape[:2]
    if out["boxes"].shape[0] != m or out["future_valid"].shape != (m, tf) or out["dynamic"].shape != (m,):
        raise ValueError(f"target: inconsistent M/Tf: boxes {out['boxes'].shape}, futures {out['futures'].shape}, "
                         f"future_valid {out['future_valid'].shape}, dynamic {out['dynamic'].shape}")
    if tgt.get("history") is not None:
        out["history"] = as_numpy(tgt["history"])
        _check_shape("history", out["history"], 3, (3,), "target")
        if out["history"].shape[0] != m:
            raise ValueError(f"target: 'history' has {out['history'].shape[0]} objects, boxes have {m}")
    return out


def check_pair(pred: dict[str, np.ndarray], tgt: dict[str, np.ndarray]) -> None:
    """Predictions and targets of one scene must share the future horizon Tf."""
    if pred["traj"].shape[2] != tgt["futures"].shape[1] and pred["traj"].shape[0] and tgt["futures"].shape[0]:
        raise ValueError(f"prediction has Tf = {pred['traj'].shape[2]} future steps, "
                         f"target has Tf = {tgt['futures'].shape[1]}")


def load_split(predictions: list, targets: list) -> tuple[list[dict], list[dict]]:
    """Check and convert a whole split: `predictions[s]` and `targets[s]` describe scene s."""
    if len(predictions) != len(targets):
        raise ValueError(f"{len(predictions)} prediction scenes but {len(targets)} target scenes")
    preds = [prediction_arrays(p) for p in predictions]
    tgts = [target_arrays(t) for t in targets]
    for p, t in zip(preds, tgts):
        check_pair(p, t)
    return preds, tgts


def scene_ious(pred_boxes: np.ndarray, gt_boxes: np.ndarray) -> np.ndarray:
    """Rotated BEV IoU of every detection with every ground truth of one scene: (N, 5), (M, 5) -> (N, M)."""
    n, m = len(pred_boxes), len(gt_boxes)
    if n == 0 or m == 0:
        return np.zeros((n, m))
    with torch.no_grad():
        iou = pairwise_rotated_iou(torch.as_tensor(pred_boxes, dtype=torch.float64),
                                   torch.as_tensor(gt_boxes, dtype=torch.float64))  # (N, M)
    return iou.numpy().astype(np.float64)


def split_ious(preds: list[dict], tgts: list[dict]) -> list[np.ndarray]:
    """`scene_ious` for every scene of a split (computed once, shared by every metric)."""
    return [scene_ious(p["boxes"], t["boxes"]) for p, t in zip(preds, tgts)]
