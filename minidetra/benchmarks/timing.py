"""The one timer of the benchmarks: `torch.utils.benchmark.Timer` at a fixed thread count.

`time_call(fn, runs=3, threads=2)` returns the median and the minimum seconds per call of `fn()`. The timer sets
torch's intra-op thread count for the measurement and restores it afterwards, and `blocked_autorange` makes one
untimed warm-up call (its block-size estimate) before it times anything. Calls under about 10 ms are timed in
blocks of 10, 100, ... calls, so one timer reading never drowns in the timer's own overhead; the block's mean
then counts as one sample.

Medians and minima both matter on a shared machine: the minimum estimates the cost on idle cores, the distance
to the median shows the noise (a descheduled OpenMP thread stalls the others).

Timings of a one-off run (a whole evaluation, a subprocess, the stages inside one training step) cannot be
repeated by a timer; those few places use `time.perf_counter` directly and say so.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch
from torch.utils.benchmark import Measurement, Timer


@dataclass(frozen=True)
class Timing:
    """Seconds per call of a timed function."""
    median: float
    min: float
    runs: int                        # calls timed (the warm-up call not counted)
    threads: int                     # torch intra-op threads during the measurement


def time_call(fn: Callable[[], object], runs: int = 3, threads: int | None = None,
              min_run_time: float = 0.2) -> Timing:
    """Time `fn()` with `torch.utils.benchmark.Timer.blocked_autorange` at `threads` torch threads (default:
    the current count).

    Calls are timed until `min_run_time` seconds have been spent and at least `runs` calls have been timed:
    after the first round, which stops at `min_run_time`, slow calls get a second round (with its own warm-up
    call) sized by the first round's median.
    """
    threads = threads or torch.get_num_threads()
    timer = Timer(stmt="fn()", globals={"fn": fn}, num_threads=threads)
    rounds = [timer.blocked_autorange(min_run_time=min_run_time)]
    while (timed := sum(len(m.raw_times) * m.number_per_run for m in rounds)) < runs:
        rounds.append(timer.blocked_autorange(min_run_time=(runs - timed - 0.5) * rounds[0].median))
    merged = Measurement.merge(rounds)[0]                      # (one task) per-call times of every round
    return Timing(median=merged.median, min=min(merged.times), runs=timed, threads=threads)
