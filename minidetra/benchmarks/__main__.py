"""`python -m minidetra bench [SUITE ...] [options]`: run the benchmarks (speed and memory figures live here, not
in tests).

Suites and what they print:
    encoders   LiDAR and map encoders of both presets: parameters, forward / forward+backward time, memory
    attention  factorized vs joint self-attention, deformable vs global LiDAR, k-nearest vs global map attention
    model      whole DeTra: tiny forward+backward on a batch of 4, paper forward on one scene, training
               throughput, evaluation time on the val split
    train      the tiny training step stage by stage, GFLOP per step and the share of the matmul rate;
               `bench train --compare REV` also times git revision REV side by side
    scaling    training scenes/s on every device present, fp32 and bf16, in 1 and 2 processes (DDP)
    metrics    time to score predictions
    data       generation, loading and collating scenes

No suite named: all of them. Options go to the suites that read them (each option's help lists them); an option
that none of the chosen suites reads is an error. Every repeated timing is `minidetra.benchmarks.timing.time_call`.
Quick runs (smoke tests, nothing timed seriously): `encoders --preset tiny --repeats 1 --no-backward`,
`attention --preset tiny --repeats 1 --no-memory`, `model --preset tiny`, `train --steps 1`,
`scaling --steps 1`, `metrics --scenes 2 --blocks 1`, `data --scenes 1 --batch 1`.
"""
from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

from minidetra.devices import DEVICES, PRECISIONS
from minidetra.errors import UsageError

PRESETS = ("tiny", "paper")


def _presets(args: argparse.Namespace) -> tuple[str, ...]:
    return (args.preset,) if args.preset else PRESETS


def _encoders(args: argparse.Namespace) -> None:
    import torch

    from minidetra.benchmarks import lidar, map as map_bench
    for preset in _presets(args):
        print(f"\n=== encoders: LiDAR encoder, preset {preset}", flush=True)
        paper = preset == "paper"                       # the paper grid: forward only, one timed run by default
        lidar.print_report(lidar.bench_lidar_encoder(
            preset, batch=4, backward=not (paper or args.no_backward), repeats=args.repeats or (1 if paper else 5),
            threads=args.threads or 2, data=str(args.data)))
    print("\n=== encoders: map encoder", flush=True)
    if args.threads:
        torch.set_num_threads(args.threads)
    for preset in _presets(args):
        batch = 1 if preset == "paper" else 4
        map_bench.print_report(map_bench.bench_map_encoder(preset, batch, args.data, repeats=args.repeats or 5))


def _attention(args: argparse.Namespace) -> None:
    from minidetra.benchmarks.attention import bench_attention, format_rows
    for preset in _presets(args):
        print(f"\n=== attention: preset {preset}", flush=True)
        rows = bench_attention(preset, repeats=args.repeats or (1 if preset == "paper" else 3),
                               threads=args.threads or 1, memory=not args.no_memory,
                               memory_budget_gb=args.memory_budget_gb or 3.0)
        print(format_rows(rows))


def _model(args: argparse.Namespace) -> None:
    from minidetra.benchmarks.model import bench_model
    print("\n=== model", flush=True)
    bench_model(args.data, args.threads or 2, args.checkpoint, _presets(args))


def _train(args: argparse.Namespace) -> None:
    from minidetra.benchmarks.train import bench_train, compare, print_compare, print_report
    from minidetra.devices import check_precision, resolve_device
    threads, steps = args.threads or 2, args.steps or 5
    device, precision = args.device or "cpu", args.precision or "fp32"
    if args.compare is not None and (device, precision) != ("cpu", "fp32"):
        raise UsageError("--compare times the fp32 CPU step of two revisions; leave out --device and --precision")
    check_precision(precision, resolve_device(device))                 # one line before anything is printed
    print("\n=== train", flush=True)
    where = {} if (device, precision) == ("cpu", "fp32") else {"device": device, "precision": precision}
    queries = {} if args.queries is None else {"num_queries": args.queries}
    print_report(bench_train(args.data, threads, steps, args.checkpoint, **where, **queries))
    if args.compare is not None:
        print_compare(compare(args.compare, args.data, threads, steps, **queries), threads, steps)


def _scaling(args: argparse.Namespace) -> None:
    from minidetra.benchmarks.scaling import bench_scaling, print_report
    threads, steps = args.threads or 2, args.steps or 5
    print("\n=== scaling", flush=True)
    print_report(bench_scaling(args.data, steps, threads), steps, threads)


def _metrics(args: argparse.Namespace) -> None:
    from minidetra.benchmarks.metrics import bench_metrics, print_report
    print("\n=== metrics", flush=True)
    print_report(bench_metrics(args.scenes or 40, args.blocks or 4, args.queries or 32, args.threads or 1,
                               args.data))


def _data(args: argparse.Namespace) -> None:
    from minidetra.benchmarks.data import print_report
    print("\n=== data", flush=True)
    print_report(args.data, args.batch or 8, args.scenes or 100)


@dataclass(frozen=True)
class Suite:
    run: Callable[[argparse.Namespace], None]
    options: tuple[str, ...]             # the options (argparse dests) it reads, besides --data


SUITES: dict[str, Suite] = {
    "encoders": Suite(_encoders, ("threads", "repeats", "preset", "no_backward")),
    "attention": Suite(_attention, ("threads", "repeats", "preset", "no_memory", "memory_budget_gb")),
    "model": Suite(_model, ("threads", "preset", "checkpoint")),
    "train": Suite(_train, ("threads", "steps", "checkpoint", "compare", "queries", "device", "precision")),
    "scaling": Suite(_scaling, ("threads", "steps")),
    "metrics": Suite(_metrics, ("threads", "scenes", "blocks", "queries")),
    "data": Suite(_data, ("scenes", "batch")),
}


def add_bench_parser(sub: argparse._SubParsersAction) -> None:
    """Register `bench` with the command line (`minidetra.cli`); every option defaults to None (or False), which
    means "the suite's own default"."""
    p = sub.add_parser("bench", help="speed and memory benchmarks (not tests)",
                       description=__doc__.split("\n\n")[0], epilog="\n\n".join(__doc__.split("\n\n")[1:]),
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("suites", nargs="*", metavar="SUITE", help=f"which suites: {', '.join(SUITES)} (default: all)")
    p.add_argument("--data", type=Path, default=Path("data_tiny"), metavar="DIR",
                   help="data folder (all suites; default data_tiny)")
    p.add_argument("--threads", type=int, metavar="N",
                   help="torch intra-op threads (encoders, model, train, scaling: default 2; attention, metrics: 1; "
                        "the map encoder: torch's choice)")
    p.add_argument("--repeats", type=int, metavar="N",
                   help="at least this many timed calls per figure after one warm-up (encoders: 5, attention: 3; "
                        "1 at the paper preset)")
    p.add_argument("--preset", choices=PRESETS,
                   help="only this preset's measurements (encoders, attention, model; default both)")
    p.add_argument("--checkpoint", type=Path, metavar="CKPT",
                   help="tiny checkpoint: the weights evaluated (model) or trained from (train); default untrained")
    p.add_argument("--steps", type=int, metavar="N",
                   help="timed training steps after one warm-up step (train, scaling; default 5)")
    p.add_argument("--compare", metavar="REV",
                   help="also time git revision REV side by side with the working tree and print the ratio (train)")
    p.add_argument("--no-backward", action="store_true",
                   help="only time the LiDAR encoder's forward pass (encoders; the paper preset always does)")
    p.add_argument("--no-memory", action="store_true",
                   help="skip the profiler-based memory measurement (attention)")
    p.add_argument("--memory-budget-gb", type=float, metavar="GB",
                   help="skip global variants estimated above this (attention; default 3)")
    p.add_argument("--scenes", type=int, metavar="N",
                   help="scenes scored (metrics; default 40) or generated (data; 100)")
    p.add_argument("--blocks", type=int, metavar="N", help="blocks of predictions scored (metrics; default 4)")
    p.add_argument("--queries", type=int, metavar="N",
                   help="detections per scene and block (metrics; default 32); object queries of the model timed "
                        "(train; default the preset's)")
    p.add_argument("--batch", type=int, metavar="N", help="scenes loaded and collated per call (data; default 8)")
    p.add_argument("--device", choices=DEVICES, help="where to time the training step: auto, cpu (default), cuda, "
                                                     "mps (train)")
    p.add_argument("--precision", choices=PRECISIONS, help="fp32 (default) or bf16 autocast (train)")
    p.set_defaults(func=run_bench)


def run_bench(args: argparse.Namespace) -> int:
    """Run the suites named in `args.suites` (all when none) with the options of `add_bench_parser`."""
    unknown = [s for s in args.suites if s not in SUITES]
    if unknown:
        raise UsageError(f"unknown suite(s) {', '.join(unknown)}; choose from {', '.join(SUITES)}")
    names = args.suites or list(SUITES)
    read = {dest for name in names for dest in SUITES[name].options}
    every = dict.fromkeys(dest for suite in SUITES.values() for dest in suite.options)
    unread = [f"--{dest.replace('_', '-')}" for dest in every
              if getattr(args, dest) not in (None, False) and dest not in read]
    if unread:
        raise UsageError(f"{', '.join(unread)}: read by none of the chosen suites ({', '.join(names)})")
    for name in names:
        SUITES[name].run(args)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """`python -m minidetra.benchmarks ...` is `python -m minidetra bench ...`."""
    from minidetra.cli import main as cli_main
    return cli_main(["bench", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    raise SystemExit(main())
