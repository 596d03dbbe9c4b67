"""Benchmark of the LiDAR encoder: parameters, time per scene and peak memory on this machine.

    python -m minidetra bench encoders [--preset tiny] [--repeats 5] [--threads 2] [--no-backward]

What is measured
* time: the median and the minimum per run of
  - forward: `model.eval()` under `torch.no_grad()` (inference), and
  - forward + backward: `model.train()`, forward, then backward of the sum of all three maps,
  divided by the batch size (seconds per scene), from `timing.time_call` at `threads` torch threads (at least
  `repeats` timed runs after the memory pass below and the timer's own warm-up run). On a machine shared
  with other jobs the median can be far above the minimum (a descheduled OpenMP thread stalls the others);
  the minimum is the better estimate of the cost on idle cores.
* memory: each measurement runs in a fresh process (multiprocessing "spawn"). Peak memory is the process's
  peak resident set size (`resource.getrusage(RUSAGE_SELF).ru_maxrss`, Linux: KiB) after the first pass,
  minus its resident set size just before it (model and inputs already built). It is the extra RAM the pass
  needs on top of the weights and inputs, as the operating system sees it (it includes allocator slack).
  `tracemalloc` cannot see torch's allocations, and torch's CUDA memory statistics do not exist on CPU.

Inputs are synthetic unless `data` names a data folder: `points_per_scene` points uniform in the RoI square
with z in [-0.3, 2.5] m and t among the 5 sweep times, all valid. The toy world's scenes hold a few tens of
thousands of points each; pass `data="data_tiny"` to use real scenes instead (`bench encoders` does).
"""
from __future__ import annotations

import concurrent.futures
import multiprocessing
import resource

import torch

from minidetra.benchmarks.timing import time_call
from minidetra.config import get_config
from minidetra.lidar import LidarEncoder


def _rss_kib() -> int:
    """Current resident set size of this process in KiB (Linux /proc)."""
    with open("/proc/self/statm") as f:
        pages = int(f.read().split()[1])
    return pages * resource.getpagesize() // 1024


def _inputs(preset: str, batch: int, points_per_scene: int, data: str | None) -> tuple[torch.Tensor, torch.Tensor]:
    if data is not None:
        from minidetra.data.dataset import SceneDataset, collate_scenes
        dataset = SceneDataset(data, "train")
        scenes = [dataset[i % len(dataset)] for i in range(batch)]
        collated = collate_scenes(scenes)
        return collated["points"], collated["points_valid"]
    R = get_config(preset).model.lidar.roi_half
    gen = torch.Generator().manual_seed(0)
    u = torch.rand(batch, points_per_scene, 4, generator=gen)
    t = -0.1 * torch.randint(0, 5, (batch, points_per_scene), generator=gen).float()
    points = torch.stack([(2 * u[..., 0] - 1) * R, (2 * u[..., 1] - 1) * R, 2.8 * u[..., 2] - 0.3, t], dim=-1)
    return points, torch.ones(batch, points_per_scene, dtype=torch.bool)


def _measure(preset: str, batch: int, points_per_scene: int, data: str | None, backward: bool, repeats: int,
             threads: int) -> dict:
    """One measurement in this (fresh) process: returns seconds per scene and peak extra memory in MiB."""
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    model = LidarEncoder(get_config(preset).model.lidar)
    points, valid = _inputs(preset, batch, points_per_scene, data)

    def run() -> None:
        if backward:
            out = model(points, valid)
            sum(m.sum() for m in out["maps"]).backward()
            model.zero_grad(set_to_none=True)
        else:
            with torch.no_grad():
                model(points, valid)

    model.train(backward)
    before = _rss_kib()
    run()                                                      # the memory pass (also a warm-up)
    peak_mib = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) / 1024
    timing = time_call(run, runs=max(repeats, 1), threads=threads)
    return {"seconds_per_scene": timing.median / batch, "min_seconds_per_scene": timing.min / batch,
            "peak_mib": peak_mib, "points_per_scene": float(valid.sum()) / batch}


def bench_lidar_encoder(preset: str, batch: int, points_per_scene: int = 40_000, backward: bool = True,
                        repeats: int = 5, threads: int = 2, data: str | None = None) -> dict:
    """Parameters, forward and forward+backward seconds per scene, and peak extra memory (see module doc).

    Returns a dict with keys preset, batch, threads, points_per_scene, grid, params, forward_s_per_scene
    (median), forward_min_s_per_scene, forward_peak_mib, and the same three for forward_backward (None when
    backward=False).
    """
    cfg = get_config(preset).model.lidar
    params = sum(p.numel() for p in LidarEncoder(cfg).parameters())
    result = {"preset": preset, "batch": batch, "threads": threads, "grid": cfg.grid_size, "params": params,
              "forward_backward_s_per_scene": None, "forward_backward_min_s_per_scene": None,
              "forward_backward_peak_mib": None}
    spawn = multiprocessing.get_context("spawn")
    for with_backward in ([False, True] if backward else [False]):
        with concurrent.futures.ProcessPoolExecutor(max_workers=1, mp_context=spawn) as pool:
            m = pool.submit(_measure, preset, batch, points_per_scene, data, with_backward, repeats,
                            threads).result()
        key = "forward_backward" if with_backward else "forward"
        result[f"{key}_s_per_scene"] = m["seconds_per_scene"]
        result[f"{key}_min_s_per_scene"] = m["min_seconds_per_scene"]
        result[f"{key}_peak_mib"] = m["peak_mib"]
        result["points_per_scene"] = m["points_per_scene"]
    return result


def print_report(r: dict) -> None:
    """Print a `bench_lidar_encoder` result: one header line, one line per measured pass."""
    print(f"LiDAR encoder, preset {r['preset']}: grid {r['grid']} x {r['grid']}, {r['params']:,} parameters, "
          f"batch {r['batch']}, {r['points_per_scene']:.0f} points/scene, {r['threads']} threads")
    for key, name in (("forward", "forward (eval, no_grad)"), ("forward_backward", "forward + backward (train)")):
        if r[f"{key}_s_per_scene"] is not None:
            print(f"  {name}: median {r[f'{key}_s_per_scene']:.3f} s/scene, min {r[f'{key}_min_s_per_scene']:.3f} "
                  f"s/scene (min {r[f'{key}_min_s_per_scene'] * r['batch']:.3f} s/batch), "
                  f"peak +{r[f'{key}_peak_mib']:.0f} MiB")
