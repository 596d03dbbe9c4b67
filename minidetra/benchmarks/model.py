"""Timings of the whole model against the budgets of SPEC §6.

    python -m minidetra bench model [--data data_tiny] [--threads 2] [--preset tiny] [--checkpoint CKPT]

Measures, on the CPU and thread count given:

* ``tiny`` forward + backward (with the full loss) on a batch of 4 scenes -- budget: < 2 s on 2 cores;
* ``paper`` forward on one scene under `torch.no_grad()` (N = 400, F = 6, T = 11, d = 128, B = 3, an 800 x 800
  BEV grid), with the process's peak resident memory;
* ``tiny`` training throughput in scenes per second (the real training step: forward, loss, backward, gradient
  clipping, AdamW; the scenes cached in memory as `minidetra.train` does);
* evaluation of the val split with a ``tiny`` model (a checkpoint if given, else untrained weights): the
  forward passes and every metric of every block -- budget: < 1 min on 2 cores.

Timings are medians per call from `timing.time_call` (at least 3 timed calls after one warm-up; 1 for the
paper forward); the evaluation is one end-to-end run of the `evaluate` command's code, so it is timed once with
`time.perf_counter`, cold caches included, as a user would see it. All vary with the machine and with whatever
else runs on it. This is a benchmark, not a test: nothing here asserts.
"""
from __future__ import annotations

import resource
import time
from pathlib import Path
from typing import Callable

import torch

from minidetra.benchmarks.timing import time_call
from minidetra.config import get_config
from minidetra.data.dataset import SceneDataset, collate_scenes
from minidetra.losses import total_loss
from minidetra.map.lane_graph import LaneGraphTransform
from minidetra.model.detra import DeTra, count_parameters


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0   # Linux reports KiB


def tiny_forward_backward(data: Path, repeats: int = 3) -> dict:
    """Seconds for one tiny forward + loss + backward on a batch of 4 train scenes."""
    cfg = get_config("tiny")
    torch.manual_seed(0)
    model = DeTra(cfg.model).train()
    ds = SceneDataset(data, "train", transform=LaneGraphTransform(cfg.model.map))
    batch = collate_scenes([ds[i] for i in range(min(4, len(ds)))])

    def step() -> None:
        model.zero_grad(set_to_none=True)
        loss, _ = total_loss(model(batch), batch, cfg)
        loss.backward()

    def forward() -> None:
        with torch.no_grad():
            model(batch)

    return {"tiny_fwd_bwd_s": time_call(step, runs=repeats).median,
            "tiny_fwd_s": time_call(forward, runs=repeats).median,
            "tiny_params": count_parameters(model)["total"]}


def paper_forward(data: Path, repeats: int = 1) -> dict:
    """Seconds (and peak memory) for one paper-preset forward pass on one scene, no gradients."""
    cfg = get_config("paper")
    torch.manual_seed(0)
    model = DeTra(cfg.model).eval()
    ds = SceneDataset(data, "train", transform=LaneGraphTransform(cfg.model.map))
    batch = collate_scenes([ds[0]])

    def forward() -> None:
        with torch.no_grad():
            model(batch)

    return {"paper_fwd_s": time_call(forward, runs=repeats).median, "paper_params": count_parameters(model)["total"],
            "peak_rss_mb_after_paper": _peak_rss_mb()}


def training_throughput(data: Path, steps: int = 5) -> dict:
    """Scenes per second of the tiny training step (batch of the preset's size); `minidetra.benchmarks.train`
    breaks the same step down by stage."""
    from minidetra.benchmarks.train import bench_train

    result = bench_train(data, torch.get_num_threads(), steps)
    return {"train_scenes_per_s": result["scenes_per_s"], "train_step_s": result["stages_s"]["step"]}


def evaluation_time(data: Path, checkpoint: Path | None = None, split: str = "val") -> dict:
    """Seconds to predict and score a whole split with a tiny model (checkpoint or untrained)."""
    from minidetra.checkpoint import load_model
    from minidetra.evaluate import predict_split
    from minidetra.metrics import evaluate_blocks

    if checkpoint is not None:
        model, cfg, _ = load_model(checkpoint)
    else:
        cfg = get_config("tiny")
        torch.manual_seed(0)
        model = DeTra(cfg.model).eval()
    ds = SceneDataset(data, split, transform=LaneGraphTransform(cfg.model.map))
    start = time.perf_counter()
    predictions, targets = predict_split(model, ds, batch_size=4)
    predicted = time.perf_counter()
    evaluate_blocks(predictions, targets, cfg)
    done = time.perf_counter()
    return {"eval_scenes": len(ds), "eval_forward_s": predicted - start, "eval_metrics_s": done - predicted,
            "eval_total_s": done - start}


def bench_model(data: Path = Path("data_tiny"), threads: int = 2, checkpoint: Path | None = None,
                presets: tuple[str, ...] = ("tiny", "paper")) -> dict:
    """Run the timings above of `presets` with `threads` torch threads, print one line per measurement, return
    them all."""
    torch.set_num_threads(threads)
    results: dict = {"threads": threads}
    measurements: list[tuple[str, Callable[[], dict]]] = []
    if "tiny" in presets:
        measurements += [("tiny forward/backward", lambda: tiny_forward_backward(data)),
                         ("tiny training throughput", lambda: training_throughput(data)),
                         ("evaluation (val split)", lambda: evaluation_time(data, checkpoint))]
    if "paper" in presets:
        measurements.append(("paper forward", lambda: paper_forward(data)))
    for name, fn in measurements:
        out = fn()
        results.update(out)
        print(f"{name:28s} " + ", ".join(f"{k} = {v:.3g}" if isinstance(v, float) else f"{k} = {v}"
                                          for k, v in out.items()), flush=True)
    return results
