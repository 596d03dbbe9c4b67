"""Benchmark of `minidetra.metrics.evaluate_blocks` (every metric, every block) on this machine's CPU.

`python -m minidetra bench metrics [--scenes 40] [--blocks 4] [--queries 32] [--threads 1]` builds a split
of synthetic scenes (up to 18 ground-truth vehicles, as in the toy world) and, per block, `queries` noisy
detections with F = 6 forecasts (32: the `tiny` preset's N before it went to 16, twice today's); it prints the
seconds of one `evaluate_blocks` call and its share per metric family for one block. Targets come from
`--data DIR/val` when that folder holds a dataset. Times are medians per call from `timing.time_call` (one
warm-up call, then at least one timed call).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from minidetra.benchmarks.timing import time_call
from minidetra.metrics.detection import detection_curve
from minidetra.metrics.evaluate import evaluate_blocks
from minidetra.metrics.forecasting import forecasting_metrics
from minidetra.metrics.inputs import load_split, split_ious
from minidetra.metrics.occupancy import occupancy_ap
from minidetra.metrics.trajap import traj_ap


def synthetic_target(rng: np.random.Generator, tf: int = 10) -> dict:
    m = int(rng.integers(6, 19))
    boxes = np.c_[rng.uniform(-24, 24, (m, 2)), rng.uniform(3.8, 5.2, m), rng.uniform(1.7, 2.1, m),
                  rng.uniform(-np.pi, np.pi, m)]
    speed = rng.uniform(0, 12, m) * (rng.random(m) < 0.6)
    head = np.c_[np.cos(boxes[:, 4]), np.sin(boxes[:, 4])]
    t = 0.5 * np.arange(1, tf + 1)
    fut = boxes[:, None, :2] + speed[:, None, None] * t[None, :, None] * head[:, None]
    hist = boxes[:, None, :2] + speed[:, None, None] * (0.1 * np.arange(-4, 1))[None, :, None] * head[:, None]
    th = lambda n: np.broadcast_to(boxes[:, None, 4:5], (m, n, 1))  # noqa: E731
    return {"boxes": boxes, "futures": np.concatenate([fut, th(tf)], -1), "history": np.concatenate([hist, th(5)], -1),
            "future_valid": np.ones((m, tf), bool), "dynamic": speed * 5.0 > 1.0}


def synthetic_prediction(rng: np.random.Generator, tgt: dict, n: int, f: int = 6) -> dict:
    m, tf = tgt["futures"].shape[:2]
    src = rng.integers(0, m, n)
    boxes = tgt["boxes"][src] + np.c_[rng.normal(0, 0.5, (n, 2)), np.zeros((n, 3))]
    boxes[m:, :2] += rng.uniform(-20, 20, (max(n - m, 0), 2))                   # the rest are false positives
    traj = tgt["futures"][src][:, None] + rng.normal(0, 1.0, (n, f, tf, 3)) * [1, 1, 0.1]
    return {"boxes": boxes, "scores": rng.random(n), "traj": traj, "mode_probs": rng.dirichlet(np.ones(f), n)}


def bench_metrics(scenes: int = 40, blocks: int = 4, queries: int = 32, threads: int = 1,
                  data: str | Path | None = None) -> dict:
    """Seconds of one `evaluate_blocks` call over `blocks` blocks of `queries` detections per scene, and of each
    metric family for one block. Returns {"scenes", "blocks", "queries", "threads", "total_s", "parts_s"}."""
    rng = np.random.default_rng(0)
    if data and (Path(data) / "manifest.json").is_file():
        from minidetra.data.dataset import SceneDataset
        ds = SceneDataset(data, "val")
        targets = [ds[i] for i in range(min(scenes, len(ds)))]
    else:
        targets = [synthetic_target(rng) for _ in range(scenes)]
    predictions = [[synthetic_prediction(rng, t, queries) for t in targets] for _ in range(blocks)]

    def seconds(fn) -> float:
        return time_call(fn, runs=1, threads=threads).median

    total = seconds(lambda: evaluate_blocks(predictions, targets))
    preds, tgts = load_split(predictions[-1], targets)
    ious = split_ious(preds, tgts)
    parts = {"rotated IoU": seconds(lambda: split_ious(preds, tgts)),
             "AP x3": seconds(lambda: [detection_curve(preds, tgts, ious, thr) for thr in (0.3, 0.5, 0.7)]),
             "OccAP": seconds(lambda: occupancy_ap(preds, tgts)),
             "TrajAP": seconds(lambda: traj_ap(preds, tgts, ious=ious)),
             "forecasting": seconds(lambda: forecasting_metrics(preds, tgts, ious=ious))}
    return {"scenes": len(targets), "blocks": blocks, "queries": queries, "threads": threads, "total_s": total,
            "parts_s": parts}


def print_report(r: dict) -> None:
    """Print a `bench_metrics` result: the whole call, then one block's share per metric family."""
    total = r["total_s"]
    print(f"evaluate_blocks: {r['scenes']} scenes x {r['blocks']} blocks x {r['queries']} queries: {total:.2f} s "
          f"({total / (r['scenes'] * r['blocks']) * 1e3:.1f} ms per scene and block, {r['threads']} thread(s))")
    print("one block: " + ", ".join(f"{k} {v:.2f} s" for k, v in r["parts_s"].items()))
