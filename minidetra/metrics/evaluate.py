"""Every metric for every refinement block, the JSON of SPEC §8 and the paper-style table (paper Table 3).

`evaluate_blocks` evaluates the outputs of blocks i = 0 ... B (i = 0 being the initial poses) on a whole split:
detection AP at IoU 0.3 / 0.5 / 0.7, OccAP, TrajAP, and the forecasting metrics at the 80 % recall point.
All metrics pool the split's scenes (they are not averaged per scene). `predictions_from_output` turns a
`DeTra` forward pass into the per-block, per-scene prediction dicts the metrics read.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch

from minidetra.metrics.detection import average_precision, detection_curve
from minidetra.metrics.forecasting import forecasting_metrics
from minidetra.metrics.inputs import load_split, split_ious
from minidetra.metrics.occupancy import occupancy_ap
from minidetra.metrics.trajap import traj_ap

# The keys of one row of SPEC §8's JSON, in table order.
RESULT_KEYS = ("block", "ap@0.3", "ap@0.5", "ap@0.7", "occ_ap", "traj_ap", "mr@1", "mr@6",
               "ade@1", "ade@6", "fde@1", "fde@6", "bfde@6")


@dataclass(frozen=True)
class MetricsConfig:
    roi_half: float = 25.6            # occupancy grid covers [-roi_half, roi_half]^2 (m): the toy world's RoI
    occ_cell: float = 0.4             # occupancy cell size (m); the paper uses its 0.1 m LiDAR grid
    occ_thresholds: int = 100         # OccAP thresholds evenly spaced in [0, 1]
    ap_ious: tuple[float, ...] = (0.3, 0.5, 0.7)    # detection AP thresholds
    forecast_iou: float = 0.5         # true positives of the forecasting metrics
    target_recall: float = 0.8        # recall that fixes the forecasting operating point
    miss_threshold: float = 2.0       # metres; a miss is FDE > miss_threshold
    traj_ious: tuple[float, ...] = (0.5, 0.7)       # TrajAP detection IoU thresholds
    traj_horizons: tuple[float, ...] = (3.0, 5.0)   # TrajAP horizons (s)
    future_dt: float = 0.5            # seconds between future waypoints
    sweep_dt: float = 0.1             # seconds between history sweeps (current speed in TrajAP)

    @classmethod
    def from_config(cls, cfg: Any) -> "MetricsConfig":
        """Metric settings that follow a model `Config` (its BEV RoI and waypoint spacing), or defaults."""
        if cfg is None:
            return cls()
        if isinstance(cfg, MetricsConfig):
            return cfg
        model = getattr(cfg, "model", cfg)
        return cls(roi_half=model.lidar.roi_half, future_dt=model.future_dt)


def evaluate_split(predictions: list, targets: list, cfg: MetricsConfig | Any = None) -> dict[str, float | None]:
    """All metrics of one set of per-scene predictions (one block) over a split; keys of RESULT_KEYS but 'block'."""
    mc = MetricsConfig.from_config(cfg)
    preds, tgts = load_split(predictions, targets)
    ious = split_ious(preds, tgts)                                             # rotated IoU, once per scene
    out: dict[str, float | None] = {}
    for thr in mc.ap_ious:
        out[f"ap@{thr:g}"] = average_precision(detection_curve(preds, tgts, ious, thr))
    out["occ_ap"] = occupancy_ap(preds, tgts, mc.roi_half, mc.occ_cell, mc.occ_thresholds)["occ_ap"]
    out["traj_ap"] = traj_ap(preds, tgts, mc.traj_ious, mc.traj_horizons, mc.future_dt, mc.sweep_dt,
                             ious=ious)["traj_ap"]
    fc = forecasting_metrics(preds, tgts, mc.forecast_iou, mc.target_recall, mc.miss_threshold, ious=ious)
    out.update({k: fc[k] for k in RESULT_KEYS if k in fc})
    return out


def evaluate_blocks(predictions: list[list[dict]], targets: list[dict], cfg: MetricsConfig | Any = None) -> dict:
    """Evaluate every block's predictions on a split.

    Args:
        predictions: predictions[i][s] is block i's prediction dict for scene s (see `minidetra.metrics.inputs`).
        targets: targets[s] is scene s's target dict (the scene's arrays).
        cfg: a `MetricsConfig`, a model `Config` (RoI and waypoint spacing taken from it) or None (defaults).
    Returns:
        {"blocks": [{"block": i, "ap@0.3": ..., ..., "bfde@6": ...}, ...], "final": {...the last block...}}
        with plain floats (AP in [0, 1], distances in metres, miss rates in [0, 1]) and None where unavailable.
    """
    if not predictions:
        raise ValueError("evaluate_blocks: no blocks to evaluate")
    blocks = []
    for i, block_preds in enumerate(predictions):
        row = {"block": i, **evaluate_split(block_preds, targets, cfg)}
        blocks.append({k: row[k] for k in RESULT_KEYS})
    return {"blocks": blocks, "final": dict(blocks[-1])}


def predictions_from_output(output: dict, query_valid: torch.Tensor | None = None) -> list[list[dict]]:
    """Per-block, per-scene prediction dicts from a `DeTra` forward pass (see docs/design.md, "Model").

    Each block entry holds `boxes (B, N, 5)`, `logits (B, N)`, `traj (B, N, F, Tf, 3)`, `mode_logits (B, N, F)`;
    scores are sigmoid(logits), mode probabilities softmax(mode_logits); padded queries are dropped.
    """
    valid = output.get("query_valid") if query_valid is None else query_valid
    result = []
    for blk in output["blocks"]:
        b = blk["boxes"].shape[0]
        v = torch.ones(blk["boxes"].shape[:2], dtype=torch.bool) if valid is None else valid.bool()
        scores = torch.sigmoid(blk["logits"].detach().float())                  # (B, N)
        probs = torch.softmax(blk["mode_logits"].detach().float(), dim=-1)     # (B, N, F)
        result.append([{"boxes": blk["boxes"][s][v[s]].detach().cpu().numpy(),
                        "scores": scores[s][v[s]].cpu().numpy(),
                        "traj": blk["traj"][s][v[s]].detach().cpu().numpy(),
                        "mode_probs": probs[s][v[s]].cpu().numpy()} for s in range(b)])
    return result


def merge_batches(per_batch: list[list[list[dict]]]) -> list[list[dict]]:
    """Concatenate the scene lists of several batches, block by block: [batch][block][scene] -> [block][scene]."""
    if not per_batch:
        return []
    return [sum((batch[i] for batch in per_batch), []) for i in range(len(per_batch[0]))]


def _cell(value: float | None, percent: bool) -> str:
    if value is None:
        return "n/a"
    return f"{100 * value:.1f}" if percent else f"{value:.2f}"


def format_table(results: dict) -> str:
    """The paper-style table (paper Table 3): one row per block; AP and MR in %, distances in metres.

    A row with a "name" is labelled by it (baselines); when every row has "cum_time_ms" (see
    `minidetra.anytime`) a last column gives the forward time until that block's output.
    """
    head = ("block", "OccAP", "TrajAP", "AP@0.3", "AP@0.5", "AP@0.7", "MR K=1", "MR K=6", "ADE K=1", "ADE K=6",
            "FDE K=1", "FDE K=6", "bFDE K=6")
    timed = all("cum_time_ms" in r for r in results["blocks"])     # anytime prediction: ms until block i's output
    head = head + ("ms (cum.)",) if timed else head
    rows = [head]
    for r in results["blocks"]:
        rows.append((r["name"] if "name" in r else f"i={r['block']}", _cell(r["occ_ap"], True),
                     _cell(r["traj_ap"], True),
                     *(_cell(r[f"ap@{t}"], True) for t in ("0.3", "0.5", "0.7")),
                     _cell(r["mr@1"], True), _cell(r["mr@6"], True),
                     *(_cell(r[k], False) for k in ("ade@1", "ade@6", "fde@1", "fde@6", "bfde@6")))
                    + ((f"{r['cum_time_ms']:.0f}",) if timed else ()))
    widths = [max(len(row[c]) for row in rows) for c in range(len(head))]
    lines = ["  ".join(cell.rjust(w) for cell, w in zip(row, widths)) for row in rows]
    lines.insert(1, "-" * len(lines[0]))
    return "\n".join(lines)
