"""Jobs for tests/test_workers.py, importable by name in the processes `minidetra.workers.run_each` spawns."""
from __future__ import annotations

import signal
import time
from pathlib import Path

from minidetra.errors import Interrupted, MinidetraError


def square(x: int) -> int:
    return x * x


def refuse_two(x: int) -> int:
    if x == 2:
        raise MinidetraError("two is not allowed")
    time.sleep(0.2)
    return x


def work_until_asked_to_stop(path: str) -> str:
    """Like a training: SIGTERM sets a flag, the 'step' under way ends, the work is saved, Interrupted is raised."""
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    Path(path + ".started").touch()
    deadline = time.monotonic() + 60
    while not stop and time.monotonic() < deadline:
        time.sleep(0.02)
    Path(path + ".saved").write_text("step 7\n")
    if stop:
        raise Interrupted("interrupted at step 7")
    return path
