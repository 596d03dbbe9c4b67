"""Benchmark of the data pipeline: generating scenes, the size of a data folder, loading a batch.

    python -m minidetra bench data [--data data_tiny] [--scenes 100] [--batch 8]

What is measured, on this machine:
* `data_mb`: bytes of all files under the data folder (what `du` counts, without block rounding), in MB;
* `load_collate_s`: seconds to load `batch` scenes of the train split (reading, decompressing, validating) and
  collate them into a padded batch, the minimum and the median per call from `timing.time_call` (at least
  `repeats` timed calls after one warm-up, each call on the next `batch` scenes; the minimum is the better
  estimate on a shared machine, the median shows the noise);
* `generate_s`: wall-clock seconds of `python -m minidetra generate-data --split train --scenes N` into a fresh
  temporary folder (one worker; includes interpreter start-up and writing the files). It is one run of a
  subprocess, so it is timed once with `time.perf_counter`;
* what those generated scenes hold: compressed KB per scene (mean, min, max), LiDAR points and targets per scene.
"""
from __future__ import annotations

import itertools
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from minidetra.benchmarks.timing import time_call
from minidetra.data.dataset import SceneDataset, collate_scenes
from minidetra.data.io import load_scene


def bench_generate(scenes: int = 100) -> dict[str, float]:
    """Seconds to generate `scenes` train scenes with the command line, and per-scene figures of the files."""
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        subprocess.run([sys.executable, "-m", "minidetra", "generate-data", "--split", "train", "--scenes",
                        str(scenes), "--seed", "0", "--out", tmp], check=True, capture_output=True)
        seconds = time.perf_counter() - start
        files = sorted((Path(tmp) / "train").glob("*.npz"))
        kb = np.array([f.stat().st_size / 1e3 for f in files])
        points, targets = [], []
        for f in files:
            scene = load_scene(f)                         # the project's validated reader
            points.append(len(scene["points"]))
            targets.append(len(scene["boxes"]))
    return {"generate_s": seconds, "kb_mean": float(kb.mean()), "kb_min": float(kb.min()),
            "kb_max": float(kb.max()), "points": float(np.mean(points)), "targets": float(np.mean(targets))}


def bench_load_collate(root: str | Path, batch: int = 8, repeats: int = 5) -> dict[str, float]:
    """Seconds to load and collate `batch` train scenes: {"min", "median"} per call (see the module docstring)."""
    dataset = SceneDataset(root, "train")
    calls = itertools.count()

    def load_next_batch() -> None:
        r = next(calls)
        collate_scenes([dataset[(r * batch + k) % len(dataset)] for k in range(batch)])

    timing = time_call(load_next_batch, runs=repeats)
    return {"min": timing.min, "median": timing.median}


def folder_megabytes(root: str | Path) -> float:
    return sum(p.stat().st_size for p in Path(root).rglob("*") if p.is_file()) / 1e6


def print_report(root: str | Path, batch: int, scenes: int) -> None:
    """Measure everything above for data folder `root` and print one line per figure."""
    load = bench_load_collate(root, batch)
    print(f"data folder {root}: {folder_megabytes(root):.1f} MB")
    print(f"load + collate {batch} scenes: {load['min']:.3f} s (min), {load['median']:.3f} s (median)")
    gen = bench_generate(scenes)
    print(f"generate {scenes} scenes: {gen['generate_s']:.1f} s")
    print(f"generated scenes: {gen['kb_mean']:.0f} KB/scene (min {gen['kb_min']:.0f}, max {gen['kb_max']:.0f}); "
          f"{gen['points']:.0f} points/scene; {gen['targets']:.1f} targets/scene")
