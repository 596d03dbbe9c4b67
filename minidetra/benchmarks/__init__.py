"""Benchmarks (not timed tests): parameters, time per scene and peak memory of minidetra's pieces on this
machine. Each module has a `bench_*` function and a command line, e.g. `python -m minidetra.benchmarks.lidar`."""
