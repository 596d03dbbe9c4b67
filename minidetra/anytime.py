"""Anytime prediction: how long DeTra takes until each refinement block's output (paper §4, "Self-improvement
across refinement blocks": the model "can be used as an anytime predictor ... with multiple exits").

Every block i = 0 ... B yields complete detections and forecasts, so a system short of time can stop after any
block. `block_times` measures the cumulative forward time at each exit on a split:

* exit 0 -- the initial poses P^(0) are ready: LiDAR encoder, map encoder, header, NMS, P^(0) / Q^(0) built
  (measured when the first refinement block is entered, with a forward *pre*-hook);
* exit i -- block i has returned (a forward hook on block i).

Hooks keep `DeTra.forward` untouched: the times are those of the ordinary forward pass. Each scene runs alone
(batch 1, the latency of one scene) under `torch.no_grad()` in eval mode, after one warm-up pass; the times
are averaged over the split's scenes. Loading a scene and building its lane graph (data preparation) are not
timed. Times depend on the machine and on `torch.get_num_threads()`, which the result records.
"""
from __future__ import annotations

import time
from typing import Any, Sequence

import numpy as np
import torch
from torch import nn

from minidetra.data.dataset import collate_scenes


@torch.no_grad()
def block_times(model: nn.Module, scenes: Sequence[dict[str, Any]], warmup: int = 1) -> dict[str, Any]:
    """Cumulative forward time (ms) until each exit i = 0 ... B, averaged over `scenes` (one scene per pass).

    Args:
        model: a `DeTra` (anything with a `blocks` ModuleList called in order inside `forward`).
        scenes: scene dicts as the dataset yields them (lane graph included), at least one.
        warmup: untimed passes on the first scene before timing (allocations, caches).
    Returns:
        {"cum_time_ms": [t_0, ..., t_B] (non-decreasing), "total_ms": the whole forward,
         "threads": torch.get_num_threads(), "batch_size": 1, "scenes": len(scenes)}.
    """
    if len(scenes) == 0:
        raise ValueError("block_times: no scenes to time")
    blocks = getattr(model, "blocks", None)
    if not isinstance(blocks, nn.ModuleList) or len(blocks) == 0:
        raise ValueError("block_times: the model has no refinement blocks (`model.blocks`)")
    stamps: list[float] = []
    hooks = [blocks[0].register_forward_pre_hook(lambda *_: stamps.append(time.perf_counter()))]
    hooks += [b.register_forward_hook(lambda *_: stamps.append(time.perf_counter())) for b in blocks]
    was_training = model.training
    model.eval()
    try:
        batches = [collate_scenes([s]) for s in scenes]
        for _ in range(warmup):
            model(batches[0])
        rows = []
        for batch in batches:
            stamps.clear()
            start = time.perf_counter()
            model(batch)
            end = time.perf_counter()
            if len(stamps) != len(blocks) + 1:
                raise RuntimeError(f"block_times: expected {len(blocks) + 1} exits, saw {len(stamps)}")
            rows.append([1000.0 * (s - start) for s in stamps] + [1000.0 * (end - start)])
    finally:
        for h in hooks:
            h.remove()
        model.train(was_training)
    mean = np.mean(np.asarray(rows), axis=0)                                   # (B + 2,)
    return {"cum_time_ms": [round(float(v), 2) for v in mean[:-1]], "total_ms": round(float(mean[-1]), 2),
            "threads": torch.get_num_threads(), "batch_size": 1, "scenes": len(scenes)}


def add_block_times(results: dict, timing: dict) -> dict:
    """Write `timing["cum_time_ms"][i]` into row i of `results["blocks"]` (and "final"), and `timing` itself
    under results["timing"]; returns `results` (changed in place)."""
    times = timing["cum_time_ms"]
    if len(times) != len(results["blocks"]):
        raise ValueError(f"add_block_times: {len(times)} exits timed, {len(results['blocks'])} blocks evaluated")
    for row, t in zip(results["blocks"], times):
        row["cum_time_ms"] = t
    results["final"]["cum_time_ms"] = times[-1]
    results["timing"] = {k: v for k, v in timing.items() if k != "cum_time_ms"}
    return results
