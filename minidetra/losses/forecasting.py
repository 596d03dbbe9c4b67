"""Forecasting refinement loss L_for of one refinement block (paper §3.3 "Forecasting refinement loss").

Each waypoint of each mode is a Laplacian with location mu = (mu_x, mu_y) and one scale per axis of the ego frame,
sigma = (sigma_x, sigma_y) (independent along x and y, so not isotropic); the mode logits weight the mixture. Winner-takes-all (WTA):

1. only true-positive detections are supervised: matched predictions whose IoU with their object is > tp_iou;
2. the *winner* mode f* is the one whose centroids mu are closest to the ground truth (mean L2 distance over
   the object's valid future steps);
3. L_nll = Laplacian negative log-likelihood of the ground truth under the winner mode only,
       -log p(e) = sum over x, y of log(2 sigma) + |e| / sigma,   e = target - mu,
   averaged over all valid (object, step) pairs; the other modes get no gradient, so they stay free to cover
   other futures;
4. L_cls = cross-entropy of the mode logits with f* as the label, averaged over objects.

L_for = L_nll + L_cls; zero supervised objects give a zero loss that still has a gradient graph.

Differences from the paper: the winner is chosen by mean L2 distance over valid steps (the main text says
"closest", the supplementary's baselines use L1 on the centroids); headings are not supervised (the paper's
poses take them from finite differences of the waypoints).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from minidetra.config import Config
from minidetra.geometry import MIN_SCALE, rotated_iou
from minidetra.losses.detection import flatten_matches


def laplace_nll(mu: Tensor, scale: Tensor, target: Tensor, valid: Tensor | None = None,
                min_scale: float = MIN_SCALE, reduction: str = "mean") -> Tensor:
    """Negative log-likelihood of an axis-wise Laplacian, summed over the last (x, y) axis.

    mu, scale, target: (..., 2) in metres (scale > 0; clamped to >= min_scale). valid: (...) bool or None.
    reduction: "none" -> (...) with 0 at invalid entries; "sum" -> sum over valid entries; "mean" -> that
    sum divided by the number of valid entries (>= 1).
    """
    if not (mu.shape == scale.shape == target.shape) or mu.shape[-1] != 2:
        raise ValueError(f"mu, scale, target must share a shape (..., 2), got {tuple(mu.shape)}, "
                         f"{tuple(scale.shape)}, {tuple(target.shape)}")
    if reduction not in ("none", "sum", "mean"):
        raise ValueError(f"reduction must be 'none', 'sum' or 'mean', got {reduction!r}")
    if valid is None:
        valid = torch.ones(mu.shape[:-1], dtype=torch.bool, device=mu.device)
    if valid.shape != mu.shape[:-1]:
        raise ValueError(f"valid must have shape {tuple(mu.shape[:-1])}, got {tuple(valid.shape)}")
    scale = scale.clamp_min(min_scale)
    error = torch.where(valid[..., None], target - mu, torch.zeros_like(mu))   # no NaN from padded targets
    nll = (torch.log(2.0 * scale) + error.abs() / scale).sum(-1)               # (...)
    nll = torch.where(valid, nll, torch.zeros_like(nll))
    if reduction == "none":
        return nll
    if reduction == "sum":
        return nll.sum()
    return nll.sum() / valid.sum().clamp_min(1)


def winner_modes(mu: Tensor, target: Tensor, valid: Tensor) -> Tensor:
    """Index of the mode closest to the ground truth: mu (K, F, Tf, 2), target (K, Tf, 2), valid (K, Tf) -> (K,).

    Closeness = mean over valid steps of the L2 distance between the mode's centroids and the target. Invalid
    steps count for nothing (their targets may hold NaN); ties, and objects without a valid step, go to the
    lowest mode index. Computed without gradients (the choice is discrete).
    """
    ### BEGIN SOLUTION wta_loss
    with torch.no_grad():
        dist = (mu - target[:, None]).norm(dim=-1)                             # (K, F, Tf)
        dist = torch.where(valid[:, None], dist, torch.zeros_like(dist))
        mean_dist = dist.sum(-1) / valid.sum(-1, keepdim=True).clamp_min(1)    # (K, F)
        return mean_dist.argmin(dim=-1)                                        # (K,)
    ### END SOLUTION


def forecasting_loss(block_out: dict, batch: dict, matches: list[tuple[Tensor, Tensor]],
                     cfg: Config) -> dict[str, Tensor]:
    """Winner-takes-all L_for of one block.

    block_out: "boxes" (B, N, 5), "traj" (B, N, F, Tf, 3) future poses (x, y, theta) in the t = 0 ego frame,
    "scale" (B, N, F, Tf, 2) Laplacian scales in metres, "mode_logits" (B, N, F). batch: "boxes" (B, M, 5),
    "futures" (B, M, Tf, 3), "future_valid" (B, M, Tf). matches: per scene (pred_idx, gt_idx).
    Returns {"nll", "cls", "loss", "num_tp"}, all scalars.

    Steps (the formulas are in the module docstring): 1) supervise the matched predictions whose rotated IoU
    with their object is > cfg.loss.tp_iou and whose object has a valid future step; 2) the winner mode of each
    (`winner_modes` on the (x, y) waypoints); 3) nll = `laplace_nll` of the winner's waypoints and scales against
    the ground truth over the valid steps (the mean over valid (object, step) pairs); 4) cls = cross-entropy of
    the mode logits with the winner as the label (mean over objects); loss = nll + cls; num_tp = the number of
    supervised objects (a float tensor).
    """
    traj, scale, mode_logits = block_out["traj"], block_out["scale"], block_out["mode_logits"]
    if scale is None:
        raise ValueError("forecasting_loss needs Laplacian scales; block 0 (the initial poses) has none")
    if traj.ndim != 5 or scale.shape != traj.shape[:-1] + (2,) or mode_logits.shape != traj.shape[:3]:
        raise ValueError(f"need traj (B, N, F, Tf, 3), scale (B, N, F, Tf, 2), mode_logits (B, N, F); got "
                         f"{tuple(traj.shape)}, {tuple(scale.shape)}, {tuple(mode_logits.shape)}")
    futures, future_valid = batch["futures"].to(traj.dtype), batch["future_valid"]
    if futures.shape[-2] != traj.shape[-2]:
        raise ValueError(f"predicted horizon {traj.shape[-2]} != ground-truth horizon {futures.shape[-2]}")
    b_idx, p_idx, g_idx = flatten_matches(matches, traj.device)            # (K,) each
    # 1) true positives only, and only objects with at least one known future step
    with torch.no_grad():
        iou = rotated_iou(block_out["boxes"][b_idx, p_idx], batch["boxes"].to(traj.dtype)[b_idx, g_idx])
        keep = (iou > cfg.loss.tp_iou) & future_valid[b_idx, g_idx].any(-1)   # (K,)
    b_idx, p_idx, g_idx = b_idx[keep], p_idx[keep], g_idx[keep]
    if len(b_idx) == 0:
        zero = 0.0 * (traj.sum() + scale.sum() + mode_logits.sum())
        return {"nll": zero, "cls": zero, "loss": zero, "num_tp": torch.tensor(0.0)}
    mu = traj[b_idx, p_idx, ..., :2]                                       # (K, F, Tf, 2)
    sigma = scale[b_idx, p_idx]                                            # (K, F, Tf, 2)
    target = futures[b_idx, g_idx, :, :2]                                  # (K, Tf, 2)
    valid = future_valid[b_idx, g_idx]                                     # (K, Tf)
    # 2) the winner mode of each object
    ### BEGIN SOLUTION wta_loss
    winner = winner_modes(mu, target, valid)                               # (K,)
    rows = torch.arange(len(winner), device=traj.device)
    # 3) Laplacian NLL of the winner only, over valid steps; 4) cross-entropy on the mode logits
    nll = laplace_nll(mu[rows, winner], sigma[rows, winner], target, valid)   # mean over valid (object, step)
    cls = F.cross_entropy(mode_logits[b_idx, p_idx], winner)
    return {"nll": nll, "cls": cls, "loss": nll + cls, "num_tp": torch.tensor(float(len(b_idx)))}
    ### END SOLUTION
