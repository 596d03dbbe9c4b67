"""`python -m minidetra bench [SUITE ...]`: run the benchmarks (speed and memory figures live here, not in tests).

Suites and what they print:
    encoders   LiDAR and map encoders of both presets: parameters, forward / forward+backward time, memory
    attention  factorized vs joint self-attention, deformable vs global LiDAR, k-nearest vs global map attention
    model      whole DeTra: tiny forward+backward on a batch of 4, paper forward on one scene, training
               throughput, evaluation time on the val split
    train      the tiny training step stage by stage, GFLOP per step and the share of the matmul rate;
               `bench train --compare REV` also times git revision REV side by side
    metrics    time to score predictions
    data       generation, loading and collating scenes
Run one suite's module directly for its own options, e.g. `python -m minidetra.benchmarks.lidar --help`.
"""
from __future__ import annotations

import argparse
import importlib

SUITES: dict[str, list[tuple[str, list[str]]]] = {
    "encoders": [("minidetra.benchmarks.lidar", ["--preset", "tiny", "--data", "data_tiny"]),
                 ("minidetra.benchmarks.lidar", ["--preset", "paper", "--no-backward", "--repeats", "1",
                                                 "--data", "data_tiny"]),
                 ("minidetra.benchmarks.map", [])],
    "attention": [("minidetra.benchmarks.attention", ["--preset", "tiny"]),
                  ("minidetra.benchmarks.attention", ["--preset", "paper", "--repeats", "1"])],
    "model": [("minidetra.benchmarks.model", [])],
    "train": [("minidetra.benchmarks.train", [])],
    "metrics": [("minidetra.benchmarks.metrics", ["--data", "data_tiny"])],
    "data": [("minidetra.data.benchmark", [])],
}


def run_suite(name: str, extra: list[str] | None = None) -> None:
    """Run every module of suite `name`; `extra` options are appended to each module's own argv."""
    for module_name, argv in SUITES[name]:
        argv = [*argv, *(extra or [])]
        print(f"\n=== {name}: python -m {module_name} {' '.join(argv)}", flush=True)
        importlib.import_module(module_name).main(argv)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m minidetra bench", description=__doc__.splitlines()[0])
    parser.add_argument("suites", nargs="*", metavar="SUITE",
                        help=f"which suites: {', '.join(SUITES)} (default: all)")
    args, extra = parser.parse_known_args(argv)
    unknown = [s for s in args.suites if s not in SUITES]
    if unknown:
        parser.error(f"unknown suite(s) {', '.join(unknown)}; choose from {', '.join(SUITES)}")
    if extra and len(args.suites) != 1:
        parser.error(f"options {' '.join(extra)} need exactly one suite to go to")
    for name in args.suites or list(SUITES):
        run_suite(name, extra)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
