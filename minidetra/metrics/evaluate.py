"""Every metric for every refinement block, the JSON of SPEC §8 and the paper-style table (paper Table 3).

`evaluate_blocks` evaluates the outputs of blocks i = 0 ... B (i = 0 being the initial poses) on a whole split:
detection AP at IoU 0.3 / 0.5 / 0.7, OccAP, TrajAP, and the forecasting metrics at the 80 % recall point.
All metrics pool the split's scenes (they are not averaged per scene). Each block's per-scene statistics are
computed once (`minidetra.metrics.statistics`); the point estimate is the split itself, and `bootstrap=R` adds
95 % intervals from R resamples of the scenes (`minidetra.metrics.bootstrap`). `predictions_from_output` turns a
`DeTra` forward pass into the per-block, per-scene prediction dicts the metrics read.
"""
from __future__ import annotations

from typing import Any

import numpy as np
import torch

from minidetra.config import MetricsConfig                  # noqa: F401 -- its home is minidetra.config
from minidetra.metrics.bootstrap import bootstrap_record, percentile_intervals, resample_weights
from minidetra.metrics.statistics import SplitStatistics, as_metric, metric_samples, split_statistics

# The keys of one row of SPEC §8's JSON, in table order.
RESULT_KEYS = ("block", "ap@0.3", "ap@0.5", "ap@0.7", "occ_ap", "traj_ap", "mr@1", "mr@6",
               "ade@1", "ade@6", "fde@1", "fde@6", "bfde@6")
PERCENT_KEYS = ("ap@0.3", "ap@0.5", "ap@0.7", "occ_ap", "traj_ap", "mr@1", "mr@6")   # shown in % in tables


def point_metrics(stats: SplitStatistics) -> dict[str, float | None]:
    """The metrics of the split itself (every scene once) from a block's statistics; keys of RESULT_KEYS but 'block'."""
    samples = metric_samples(stats, np.ones((1, stats.num_scenes)))
    return {k: as_metric(samples[k][0]) for k in RESULT_KEYS if k != "block"}


def evaluate_split(predictions: list, targets: list, cfg: MetricsConfig | Any = None) -> dict[str, float | None]:
    """All metrics of one set of per-scene predictions (one block) over a split; keys of RESULT_KEYS but 'block'."""
    return point_metrics(split_statistics(predictions, targets, MetricsConfig.from_config(cfg)))


def with_intervals(row: dict, stats: SplitStatistics, weights: np.ndarray | None) -> dict:
    """`row` (a point estimate) with "ci": {key: [lo, hi] or None} from the resamples `weights` (R, S), if any."""
    if weights is None:
        return row
    return {**row, "ci": percentile_intervals(
        {k: v for k, v in metric_samples(stats, weights).items() if k in row}, row)}


def evaluate_blocks(predictions: list[list[dict]], targets: list[dict], cfg: MetricsConfig | Any = None,
                    bootstrap: int = 0, seed: int = 0) -> dict:
    """Evaluate every block's predictions on a split.

    Args:
        predictions: predictions[i][s] is block i's prediction dict for scene s (see `minidetra.metrics.inputs`).
        targets: targets[s] is scene s's target dict (the scene's arrays).
        cfg: a `MetricsConfig`, a model `Config` (RoI and waypoint spacing taken from it) or None (defaults).
        bootstrap: R > 0 adds 95 % intervals from R resamples of the scenes; seed: their random seed.
    Returns:
        {"blocks": [{"block": i, "ap@0.3": ..., ..., "bfde@6": ...}, ...], "final": {...the last block...}}
        with plain floats (AP in [0, 1], distances in metres, miss rates in [0, 1]) and None where unavailable.
        With `bootstrap`, every row also holds "ci": {"ap@0.3": [lo, hi] or None, ...} (same units) and the
        dict holds "bootstrap": {"resamples": R, "seed": seed, "scenes": S}.
    """
    if not predictions:
        raise ValueError("evaluate_blocks: no blocks to evaluate")
    mc = MetricsConfig.from_config(cfg)
    weights = resample_weights(len(targets), bootstrap, seed) if bootstrap > 0 else None
    blocks = []
    for i, block_preds in enumerate(predictions):
        stats = split_statistics(block_preds, targets, mc)
        row = {"block": i, **point_metrics(stats)}
        blocks.append(with_intervals({k: row[k] for k in RESULT_KEYS}, stats, weights))
    final = {k: (dict(v) if isinstance(v, dict) else v) for k, v in blocks[-1].items()}
    results = {"blocks": blocks, "final": final}
    if weights is not None:
        results["bootstrap"] = bootstrap_record(bootstrap, seed, len(targets))
    return results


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


def format_cell(value: float | None, percent: bool, ci: dict | None = None, key: str = "") -> str:
    """One table cell: in % when `percent` (AP, MR), else in metres; "n/a" for None.

    ci: the row's "ci" dict (None: no bootstrap, the value alone); then the cell reads "value ±h", h the
    half-width of ci[key] = [lo, hi], or "value ±n/a" when that interval is None.
    """
    if value is None:
        return "n/a"
    scale, digits = (100.0, 1) if percent else (1.0, 2)
    text = f"{scale * value:.{digits}f}"
    if ci is None:
        return text
    interval = ci.get(key)
    return text + (" ±n/a" if interval is None else f" ±{scale * (interval[1] - interval[0]) / 2:.{digits}f}")


def format_table(results: dict) -> str:
    """The paper-style table (paper Table 3): one row per block; AP and MR in %, distances in metres.

    A row with a "name" is labelled by it (baselines); when every row has "cum_time_ms" (see
    `minidetra.anytime`) a last column gives the forward time until that block's output. Rows with "ci"
    (`evaluate_blocks(..., bootstrap=R)`) show "value ±h", h the half-width of the 95 % interval, and a note.
    """
    head = ("block", "OccAP", "TrajAP", "AP@0.3", "AP@0.5", "AP@0.7", "MR K=1", "MR K=6", "ADE K=1", "ADE K=6",
            "FDE K=1", "FDE K=6", "bFDE K=6")
    timed = all("cum_time_ms" in r for r in results["blocks"])     # anytime prediction: ms until block i's output
    head = head + ("ms (cum.)",) if timed else head
    keys = ("occ_ap", "traj_ap", "ap@0.3", "ap@0.5", "ap@0.7", "mr@1", "mr@6", "ade@1", "ade@6", "fde@1", "fde@6",
            "bfde@6")
    rows = [head]
    for r in results["blocks"]:
        rows.append((r["name"] if "name" in r else f"i={r['block']}",
                     *(format_cell(r[k], k in PERCENT_KEYS, r.get("ci"), k) for k in keys))
                    + ((f"{r['cum_time_ms']:.0f}",) if timed else ()))
    widths = [max(len(row[c]) for row in rows) for c in range(len(head))]
    lines = ["  ".join(cell.rjust(w) for cell, w in zip(row, widths)) for row in rows]
    lines.insert(1, "-" * len(lines[0]))
    if any("ci" in r for r in results["blocks"]):
        lines.append(interval_note(results.get("bootstrap")))
    return "\n".join(lines)


def interval_note(record: dict | None) -> str:
    """The line under a table with intervals: what "±" means."""
    drawn = f" ({record['resamples']} resamples of the {record['scenes']} scenes)" if record else ""
    return f"±: half-width of the 95 % bootstrap interval over scenes{drawn}"
