"""The command line: `python -m minidetra COMMAND ...` (SPEC §8, the public contract).

Commands (each is one `_add_<command>` function in `COMMANDS` that registers a sub-parser and points it at a
`run_<command>`; `train`, `evaluate`, `bench` and `ablate` register parsers that live beside their code):

    python -m minidetra generate-data --split {train,val,test} --scenes N --seed S --out DIR [--workers 1]
    python -m minidetra check-data DIR
    python -m minidetra render SCENE.npz --out PNG
    python -m minidetra train --config {tiny,paper,av2} --out RUN_DIR [--data DIR | --generate N] [--resume]
    python -m minidetra evaluate --checkpoint CKPT [--data DIR] [--split val] [--json FILE]
    python -m minidetra bench [SUITE ...] [options]
    python -m minidetra ablate --out DIR [--variants NAME ...] [--steps N]
    python -m minidetra convert-av2 LOG_DIR [LOG_DIR ...] --out DIR [--every K] [--workers W]

Errors (`minidetra.errors.MinidetraError`: bad data, an unusable run folder or checkpoint, a file that cannot be
written, an option out of range) are one line on stderr, `error: <message>` (for a file `error: <file>: <problem>`),
and exit status 1; a command stopped by Ctrl-C says what it kept and exits with status 130. `main` turns these
errors into the line and the status.
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from pathlib import Path
from typing import Callable, Sequence

from minidetra.atomic import WriteError, atomic_write
from minidetra.config import WorldConfig
from minidetra.data.io import (DataError, MANIFEST_NAME, SPLITS, check_data, manifest_text, manifest_world,
                               new_manifest, read_manifest, save_scene, scene_file_name, scene_seed)
from minidetra.errors import Interrupted, MinidetraError, UsageError


# ------------------------------------------------------------------------------------------------------------
# generate-data
# ------------------------------------------------------------------------------------------------------------
def _generate_one(job: tuple[str, int, int, WorldConfig]) -> dict:
    """Generate and save one scene; returns its manifest entry. Top-level so worker processes can run it."""
    from minidetra.sim import generate_scene          # lazy: the other commands do not need the simulator
    path, index, seed, world = job
    sha = save_scene(path, generate_scene(seed, world))
    return {"name": scene_file_name(index), "seed": seed, "sha256": sha}


def _generate_all(jobs: list[tuple], workers: int, split: str) -> list[dict]:
    """Run the generation jobs (in `workers` processes) with a progress bar; the manifest entries in order."""
    from minidetra.workers import ordered_map

    return ordered_map(_generate_one, jobs, workers, f"generate {split}")


def run_generate_data(args: argparse.Namespace) -> int:
    """Generate a split into a temporary folder and swap it in, so that an interrupted or failed run leaves the
    data folder as it was; files the manifest does not list are never replaced or deleted."""
    if args.scenes < 0 or args.seed < 0 or args.workers < 1:
        raise UsageError("--scenes and --seed must be >= 0 and --workers >= 1")
    out: Path = args.out
    world = WorldConfig()
    manifest_path = out / MANIFEST_NAME
    if manifest_path.exists():
        manifest = read_manifest(out)
        if manifest["generator"]["world"] != dataclasses.asdict(world):
            raise DataError(manifest_path, "was generated with other world settings; use a new --out folder")
    else:
        manifest = new_manifest(world)
    split_dir = out / args.split
    existing = sorted(split_dir.glob("*.npz")) if split_dir.is_dir() else []
    if (args.split in manifest["splits"] or existing) and not args.overwrite:
        raise DataError(split_dir, f"split '{args.split}' already exists; pass --overwrite to replace it")
    owned = {f["name"] for f in manifest["splits"].get(args.split, {}).get("files", [])}
    strangers = [p.name for p in existing if p.name not in owned]
    if strangers:                                      # not ours to replace or delete
        raise DataError(split_dir, f"holds {len(strangers)} scene file(s) the manifest does not list "
                                   f"({', '.join(strangers[:3])}{', ...' if len(strangers) > 3 else ''}); "
                                   f"move them away first")
    # 1) generate into a temporary folder beside the split: an interruption leaves the old split as it was
    tmp = out / f".{args.split}.generating-{os.getpid()}"
    tmp.mkdir(parents=True)
    jobs = [(tmp / scene_file_name(i), i, scene_seed(args.seed, args.split, i), world) for i in range(args.scenes)]
    start = time.perf_counter()
    untouched = f"{split_dir} and {manifest_path} are as they were"
    try:
        files = _generate_all(jobs, args.workers, args.split)
        manifest["splits"][args.split] = {"base_seed": args.seed, "num_scenes": len(files), "files": files}
        # 2) swap in. The new manifest's bytes are written first (a full disk fails here, before any old scene
        # is replaced); the renames that follow need no space; the manifest's own rename comes last
        with atomic_write(manifest_path) as f:
            f.write(manifest_text(out, manifest).encode("utf-8"))
            f.flush()
            split_dir.mkdir(parents=True, exist_ok=True)
            for entry in files:
                os.replace(tmp / entry["name"], split_dir / entry["name"])
    except BaseException as err:
        for path in tmp.iterdir():                     # only what this run wrote
            path.unlink()
        tmp.rmdir()
        if isinstance(err, KeyboardInterrupt):
            raise Interrupted(f"interrupted; {untouched}") from None
        if isinstance(err, WriteError):                # name the file as the user knows it, not the temporary one
            raise WriteError(split_dir / err.path.name if err.path.parent == tmp else err.path, err.reason,
                             untouched) from None
        raise
    tmp.rmdir()
    for name in owned - {entry["name"] for entry in files}:
        (split_dir / name).unlink(missing_ok=True)
    size = sum((split_dir / f["name"]).stat().st_size for f in files)
    print(f"wrote {len(files)} {args.split} scenes ({size / 1e6:.1f} MB) to {split_dir} in "
          f"{time.perf_counter() - start:.1f} s; manifest: {manifest_path}")
    return 0


def _add_generate_data(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("generate-data", help="simulate scenes of the toy world into a data folder",
                       description="Simulate scenes with minidetra.sim and write DIR/SPLIT/scene_XXXXX.npz, "
                                   "then record the split (seeds, checksums) in DIR/manifest.json.")
    p.add_argument("--split", required=True, choices=SPLITS)
    p.add_argument("--scenes", required=True, type=int, help="number of scenes N")
    p.add_argument("--seed", required=True, type=int, help="base seed S of the split (scene seeds derive from it)")
    p.add_argument("--out", required=True, type=Path, help="data folder DIR")
    p.add_argument("--workers", type=int, default=1, help="worker processes (default 1)")
    p.add_argument("--overwrite", action="store_true", help="replace the split if DIR already holds it")
    p.set_defaults(func=run_generate_data)


# ------------------------------------------------------------------------------------------------------------
# check-data
# ------------------------------------------------------------------------------------------------------------
def run_check_data(args: argparse.Namespace) -> int:
    summary = check_data(args.dir)
    print(f"{args.dir}: ok (format version {summary['format_version']}, {summary['bytes'] / 1e6:.1f} MB)")
    for split, s in summary["splits"].items():
        print(f"  {split}: {s['scenes']} scenes, {s['objects']} objects, {s['points']} points")
    return 0


def _add_check_data(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("check-data", help="verify a data folder against its manifest",
                       description="Check the manifest, every scene's checksum and contents, and that no "
                                   "scene is missing or unlisted. Exit 0 when sound, else 1 with one line.")
    p.add_argument("dir", type=Path, help="data folder (holds manifest.json)")
    p.set_defaults(func=run_check_data)


# ------------------------------------------------------------------------------------------------------------
# render
# ------------------------------------------------------------------------------------------------------------
def _scene_world(scene: Path) -> WorldConfig:
    """The settings of the data folder a scene file lies in (DIR/<split>/scene.npz): its RoI is drawn. A scene
    outside a data folder gets the toy world's."""
    folder = scene.resolve().parent.parent
    if not (folder / MANIFEST_NAME).is_file():
        return WorldConfig()
    return manifest_world(read_manifest(folder))


def run_render(args: argparse.Namespace) -> int:
    import matplotlib
    matplotlib.use("Agg")                               # files only, no display needed
    import matplotlib.pyplot as plt

    from minidetra.data.io import load_scene
    from minidetra.viz import plot_scene

    scene = load_scene(args.scene)
    fig, ax = plt.subplots(figsize=(7, 7))
    plot_scene(scene, ax, roi_half=_scene_world(args.scene).roi_half, history=args.history, legend=True,
               title=f"{args.scene.name}: {len(scene['boxes'])} vehicles")
    fig.savefig(args.out, dpi=args.dpi, bbox_inches="tight")
    plt.close(fig)
    print(f"wrote {args.out}")
    return 0


def _add_render(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("render", help="draw a scene from above (BEV) into a PNG",
                       description="Bird's-eye view of one scene: LiDAR sweeps, lanes, boxes, futures.")
    p.add_argument("scene", type=Path, help="a scene file SCENE.npz")
    p.add_argument("--out", required=True, type=Path, help="output picture (PNG)")
    p.add_argument("--dpi", type=int, default=120)
    p.add_argument("--history", action="store_true", help="also mark the past poses of each vehicle")
    p.set_defaults(func=run_render)


# ------------------------------------------------------------------------------------------------------------
# train / evaluate / bench / ablate: their parsers live beside their code
# ------------------------------------------------------------------------------------------------------------
def _add_train(sub: argparse._SubParsersAction) -> None:
    from minidetra.train import add_train_parser
    add_train_parser(sub)


def _add_evaluate(sub: argparse._SubParsersAction) -> None:
    from minidetra.evaluate import add_evaluate_parser
    add_evaluate_parser(sub)


def _add_bench(sub: argparse._SubParsersAction) -> None:
    from minidetra.benchmarks.__main__ import add_bench_parser
    add_bench_parser(sub)


def _add_ablate(sub: argparse._SubParsersAction) -> None:
    from minidetra.ablations import add_ablate_parser
    add_ablate_parser(sub)


def _add_convert_av2(sub: argparse._SubParsersAction) -> None:
    from minidetra.data.av2_convert import add_convert_av2_parser
    add_convert_av2_parser(sub)


COMMANDS: list[Callable[[argparse._SubParsersAction], None]] = [_add_generate_data, _add_check_data, _add_render,
                                                                 _add_train, _add_evaluate, _add_bench, _add_ablate,
                                                                 _add_convert_av2]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m minidetra",
                                     description="minidetra: joint detection and forecasting (DeTra) at toy scale")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for add in COMMANDS:
        add(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run one command; minidetra's errors become one line on stderr and an exit status (module docstring)."""
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except Interrupted as err:                          # not a failure: the message says what was kept
        print(err, file=sys.stderr)
        return Interrupted.exit_code
    except KeyboardInterrupt:                           # a second Ctrl-C, or one a command does not handle
        print(f"stopped at once (Ctrl-C) during {args.command}; files are written atomically, so each one is "
              f"either as it was or complete", file=sys.stderr)
        return Interrupted.exit_code
    except MinidetraError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    except OSError as err:                              # e.g. an unreadable file (writes raise WriteError)
        where = f"{err.filename}: " if getattr(err, "filename", None) else ""
        print(f"error: {where}{err.strerror or err}", file=sys.stderr)
        return 1
