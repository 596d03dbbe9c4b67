"""Training throughput on every device present, at fp32 and bf16, in 1 and 2 processes (`bench scaling`).

Each cell trains the tiny preset through `minidetra.train.train` -- the real loop, with DDP over 2 processes --
for 1 + `steps` steps and reports scenes/s over the steps after the first (which also pays for warm-up), read
from the run's own log. Two processes are spawned ranks joined by gloo (CPU) or nccl (CUDA, when the machine has
2 GPUs), sharing the global batch of 4 (`minidetra.distributed`); on the CPU each rank gets half the threads, so
both columns use the same cores. A cell that cannot run here says why (no bf16 on the device, one GPU, MPS has
no process group).
"""
from __future__ import annotations

import dataclasses
import json
import os
import socket
import tempfile
from pathlib import Path

import torch

from minidetra.config import PRECISIONS


def devices_present() -> list[str]:
    """The device types this machine has: cpu, and cuda / mps where torch finds them."""
    found = ["cpu"]
    if torch.cuda.is_available():
        found.append("cuda")
    if getattr(torch.backends, "mps", None) is not None and torch.backends.mps.is_available():
        found.append("mps")
    return found


def _config(steps: int, precision: str):
    from minidetra.config import tiny

    cfg = tiny()
    return dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, steps=steps + 1, log_every=1,
                                                              ckpt_every=10 ** 9, precision=precision))


def _rank(rank: int, world: int, port: int, device: str, precision: str, steps: int, data: str, out: str,
          threads: int) -> None:
    """One rank of a 2-process cell (top level, so that torch.multiprocessing can spawn it)."""
    from minidetra.train import train

    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world),
                      LOCAL_RANK=str(rank))
    torch.set_num_threads(threads)
    train(_config(steps, precision), out, data, progress=False, device=device)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def why_not(device: str, precision: str, processes: int) -> str | None:
    """Why a cell cannot run on this machine, or None."""
    from minidetra.devices import check_precision, resolve_device
    from minidetra.errors import UsageError

    try:
        check_precision(precision, resolve_device(device))
    except UsageError as err:
        return str(err)
    if processes > 1 and device == "mps":
        return "torch.distributed has no MPS backend"
    if processes > 1 and device == "cuda" and torch.cuda.device_count() < processes:
        return f"{processes} processes need {processes} GPUs; this machine has {torch.cuda.device_count()}"
    return None


def throughput(device: str, precision: str, processes: int, steps: int, data: str | Path, threads: int) -> float:
    """Training scenes per second of one cell (module docstring)."""
    from minidetra.train import LOG_NAME, train

    cfg = _config(steps, precision)
    previous = torch.get_num_threads()
    with tempfile.TemporaryDirectory(prefix="minidetra-scaling-") as tmp:
        out = Path(tmp) / "run"
        if processes == 1:
            torch.set_num_threads(threads)
            try:
                train(cfg, out, data, progress=False, device=device)
            finally:
                torch.set_num_threads(previous)
        else:
            import torch.multiprocessing as mp
            mp.spawn(_rank, args=(processes, _free_port(), device, precision, steps, str(data), str(out),
                                  max(1, threads // processes)), nprocs=processes, join=True)
        log = [json.loads(line) for line in (out / LOG_NAME).read_text().splitlines()]
    seconds = log[-1]["elapsed_s"] - log[0]["elapsed_s"]
    return cfg.train.batch_size * (len(log) - 1) / seconds


def bench_scaling(data: str | Path, steps: int = 5, threads: int = 2) -> list[dict]:
    """One row per (device, precision, processes): scenes/s, or the reason it was not run."""
    rows = []
    for device in devices_present():
        for precision in PRECISIONS:
            for processes in (1, 2):
                reason = why_not(device, precision, processes)
                rate = None if reason else throughput(device, precision, processes, steps, data, threads)
                rows.append({"device": device, "precision": precision, "processes": processes,
                             "scenes_per_s": rate, "not_run": reason})
    return rows


def print_report(rows: list[dict], steps: int, threads: int) -> None:
    print(f"tiny preset, global batch 4, scenes/s over {steps} training step(s) after the first; CPU cells use "
          f"{threads} thread(s) in all (2 processes: {max(1, threads // 2)} each)")
    print(f"{'device':7s} {'precision':9s} {'processes':>9s} {'scenes/s':>9s}")
    for r in rows:
        rate = f"{r['scenes_per_s']:9.2f}" if r["scenes_per_s"] is not None else f"{'n/a':>9s}  ({r['not_run']})"
        print(f"{r['device']:7s} {r['precision']:9s} {r['processes']:9d} {rate}")
