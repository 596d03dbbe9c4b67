"""Jobs in worker processes, results in job order, with a progress bar: the one loop behind `generate-data
--workers` and `convert-av2 --workers` (it needs no torch)."""
from __future__ import annotations

import sys
from typing import Callable, Sequence


def ordered_map(fn: Callable, jobs: Sequence, workers: int, desc: str, progress: bool = True) -> list:
    """[fn(job) for job in jobs], in `workers` spawned processes when workers > 1 (fn must be importable at top
    level); the bar goes to stderr."""
    from tqdm import tqdm

    results = []
    with tqdm(total=len(jobs), desc=desc, unit="scene", file=sys.stderr, disable=not progress) as bar:
        if workers == 1:
            outputs = map(fn, jobs)
            pool = None
        else:
            import multiprocessing
            pool = multiprocessing.get_context("spawn").Pool(workers)
            outputs = pool.imap(fn, jobs)                # imap keeps the order of the jobs
        try:
            for out in outputs:
                results.append(out)
                bar.update()
        finally:
            if pool is not None:
                pool.terminate()
    return results
