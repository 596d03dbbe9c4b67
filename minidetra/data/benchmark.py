"""Benchmark of the data pipeline (issue 2): generating scenes, the size of a data folder, loading a batch.

    python -m minidetra.data.benchmark --data data_tiny --scenes 100

What is measured, on this machine:
* `generate_s`: wall-clock seconds of `python -m minidetra generate-data --split train --scenes N` into a fresh
  temporary folder (one worker; includes interpreter start-up and writing the files);
* `data_mb`: bytes of all files under the data folder (what `du` counts, without block rounding), in MB;
* `load_collate_s`: seconds to load `batch` scenes of the train split (reading, decompressing, validating) and
  collate them into a padded batch, the minimum and the median over `repeats` runs (the minimum is the better
  estimate on a shared machine; the median shows the noise).
"""
from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from minidetra.data.dataset import SceneDataset, collate_scenes


def bench_generate(scenes: int = 100) -> float:
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        subprocess.run([sys.executable, "-m", "minidetra", "generate-data", "--split", "train", "--scenes",
                        str(scenes), "--seed", "0", "--out", tmp], check=True, capture_output=True)
        return time.perf_counter() - start


def bench_load_collate(root: str | Path, batch: int = 8, repeats: int = 5) -> dict[str, float]:
    dataset = SceneDataset(root, "train")
    times = []
    for r in range(repeats):
        start = time.perf_counter()
        collate_scenes([dataset[(r * batch + k) % len(dataset)] for k in range(batch)])
        times.append(time.perf_counter() - start)
    return {"min": min(times), "median": statistics.median(times)}


def folder_megabytes(root: str | Path) -> float:
    return sum(p.stat().st_size for p in Path(root).rglob("*") if p.is_file()) / 1e6


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default="data_tiny")
    parser.add_argument("--scenes", type=int, default=100)
    parser.add_argument("--batch", type=int, default=8)
    args = parser.parse_args(argv)
    load = bench_load_collate(args.data, args.batch)
    print(f"data folder {args.data}: {folder_megabytes(args.data):.1f} MB")
    print(f"load + collate {args.batch} scenes: {load['min']:.3f} s (min), {load['median']:.3f} s (median)")
    print(f"generate {args.scenes} scenes: {bench_generate(args.scenes):.1f} s")


if __name__ == "__main__":
    main()
