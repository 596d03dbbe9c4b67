"""Benchmark of `minidetra.metrics.evaluate_blocks` (every metric, every block) on this machine's CPU.

`python -m minidetra.benchmarks.metrics [--scenes 40] [--blocks 4] [--queries 32] [--threads 1]` builds a split
of synthetic scenes (up to 18 ground-truth vehicles, as in the toy world) and, per block, `queries` noisy
detections with F = 6 forecasts (the `tiny` preset's N = 32); it prints the wall-clock seconds of one
`evaluate_blocks` call and its share per metric family for one block. Targets come from `--data DIR/val` when
that folder holds a dataset.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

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


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=40)
    parser.add_argument("--blocks", type=int, default=4)
    parser.add_argument("--queries", type=int, default=32)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--data", type=str, default=None)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(0)
    if args.data and (Path(args.data) / "manifest.json").is_file():
        from minidetra.data.dataset import SceneDataset
        ds = SceneDataset(args.data, "val")
        targets = [ds[i] for i in range(min(args.scenes, len(ds)))]
    else:
        targets = [synthetic_target(rng) for _ in range(args.scenes)]
    blocks = [[synthetic_prediction(rng, t, args.queries) for t in targets] for _ in range(args.blocks)]
    start = time.perf_counter()
    evaluate_blocks(blocks, targets)
    total = time.perf_counter() - start
    preds, tgts = load_split(blocks[-1], targets)
    parts = {}
    t0 = time.perf_counter(); ious = split_ious(preds, tgts); parts["rotated IoU"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    for thr in (0.3, 0.5, 0.7):
        detection_curve(preds, tgts, ious, thr)
    parts["AP x3"] = time.perf_counter() - t0
    t0 = time.perf_counter(); occupancy_ap(preds, tgts); parts["OccAP"] = time.perf_counter() - t0
    t0 = time.perf_counter(); traj_ap(preds, tgts, ious=ious); parts["TrajAP"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    forecasting_metrics(preds, tgts, ious=ious)
    parts["forecasting"] = time.perf_counter() - t0
    print(f"evaluate_blocks: {len(targets)} scenes x {args.blocks} blocks x {args.queries} queries: {total:.2f} s "
          f"({total / (len(targets) * args.blocks) * 1e3:.1f} ms per scene and block, {args.threads} thread(s))")
    print("one block: " + ", ".join(f"{k} {v:.2f} s" for k, v in parts.items()))


if __name__ == "__main__":
    main()
