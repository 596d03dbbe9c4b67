"""The `convert-av2` command: many AV2 logs -> one minidetra data folder with its manifest and sources.

    python -m minidetra convert-av2 LOG_DIR [LOG_DIR ...] --out DIR [--every K] [--workers W]
                                    [--split {train,val,test}] [--overwrite]

Each LOG_DIR is an AV2 Sensor log (`<root>/sensor/<split>/<log_id>/`, see `minidetra.data.av2`). Every K-th LiDAR
sweep of a log becomes a scene (`minidetra.data.av2.convert_scene`); the split is the log's parent folder name
(train / val / test) unless `--split` says otherwise. What DIR holds afterwards:

    DIR/manifest.json        the manifest `check-data` reads (`minidetra.data.io`): format version, the
                             `AV2_WORLD` settings, per split base seed 0 and each file's sha256
    DIR/av2_sources.json     where every scene came from: log id, t0 and slot timestamps (ns), which slots have
                             LiDAR points, extrapolated ego waypoints, the AV2 track uuid of every object and lane
                             id of every lane; every skipped sweep with its reason; the conversion settings
    DIR/<split>/scene_XXXXX.npz

Why two files: the manifest is what every command reads (its generator names this converter, not the simulator,
and its world settings are the ones the conversion used); the provenance of every scene, which the manifest's format
has no room for, goes to av2_sources.json.

Order and bytes: logs in the order given, sweeps in time order; same input -> same bytes (scene files, manifest
and sources; nothing records the time or the folder of the run). Scenes are planned first (which sweeps make a
scene), so that every scene's name and seed are known before any is converted, and W worker processes convert
them. Everything is written into a temporary folder beside DIR and renamed into place at the end, so an
interrupted or failed run leaves DIR as it was. An existing DIR is replaced only with `--overwrite`, and only when
it holds an earlier conversion (its av2_sources.json).
"""
from __future__ import annotations

import argparse
import functools
import json
import os
import shutil
import time
from pathlib import Path
from typing import Sequence

import numpy as np

from minidetra.atomic import write_text_atomic
from minidetra.config import WorldConfig
from minidetra.data.av2 import (AV2_WORLD, OTHER_CATEGORIES, VEHICLE_CATEGORIES, WORLD_FIELDS_THAT_APPLY,
                                convert_scene, open_log, plan_log)
from minidetra.data.av2_map import DEFAULT_SPEED_LIMIT
from minidetra.data.io import (CONVERTERS, DataError, MANIFEST_NAME, SPLITS, new_manifest, save_scene,
                               scene_file_name, scene_seed, write_manifest)
from minidetra.errors import Interrupted, UsageError

SOURCES_NAME = "av2_sources.json"
BASE_SEED = 0
CONVERTER = CONVERTERS[0]                                 # what manifest.json names as the data's generator
LICENCE = ("Argoverse 2 data: CC BY-NC-SA 4.0 (attribution, non-commercial, share-alike). Attribution: "
           "Argoverse 2 (Wilson et al., NeurIPS Datasets and Benchmarks 2021).")


def _log_split(log_dir: Path, split: str | None) -> str:
    if split is not None:
        return split
    if log_dir.parent.name in SPLITS:
        return log_dir.parent.name
    raise UsageError(f"cannot tell the split of {log_dir} (its folder is {log_dir.parent.name!r}, not one of "
                     f"{', '.join(SPLITS)}); pass --split")


@functools.lru_cache(maxsize=2)
def _cached_log(log_dir: str):
    """One open log per worker process (the jobs of one log come one after another)."""
    return open_log(log_dir)


def _convert_job(job: tuple[str, int, list[int], str, int, Path, WorldConfig]) -> dict:
    """Convert and save one scene; returns its record. Top-level so that worker processes can run it."""
    log_dir, t0, slots, split, index, folder, world = job
    seed = scene_seed(BASE_SEED, split, index)
    scene, record = convert_scene(_cached_log(log_dir), t0, np.array(slots, dtype=np.int64), seed, world)
    sha = save_scene(folder / split / scene_file_name(index), scene)
    return {"name": scene_file_name(index), "seed": seed, "sha256": sha, **record}


def plan(log_dirs: Sequence[Path], every: int, num_sweeps: int, split: str | None
         ) -> tuple[list[tuple], list[dict], list[dict]]:
    """(jobs without a folder, skipped sweeps, one summary per log): which sweeps of which logs make scenes."""
    jobs, skipped, logs, count = [], [], [], {s: 0 for s in SPLITS}
    for log_dir in log_dirs:
        log, name = open_log(log_dir), _log_split(Path(log_dir), split)
        scenes = 0
        for t0, slots in plan_log(log, every, num_sweeps):
            if isinstance(slots, str):
                skipped.append({"log_id": log.log_id, "t0_ns": t0, "reason": slots})
                continue
            jobs.append((str(log_dir), t0, [int(s) for s in slots], name, count[name]))
            count[name] += 1
            scenes += 1
        city = log.map_path.stem.split("____")[-1].split("_")[0]
        logs.append({"log_id": log.log_id, "split": name, "city": city, "lidar_sweeps": len(log.lidar_ns),
                     "annotated_sweeps": len(log.annotated_ns), "scenes": scenes,
                     "lanes": len(log.lanes.ids), "map_dropped": log.lanes.dropped})
    return jobs, skipped, logs


def _run_jobs(jobs: list[tuple], workers: int, progress: bool) -> list[dict]:
    """The records of every job, in job order, converted in `workers` processes."""
    from minidetra.workers import ordered_map

    return ordered_map(_convert_job, jobs, workers, "convert-av2", progress)


def _sources(records: list[dict], skipped: list[dict], logs: list[dict], every: int, world: WorldConfig) -> dict:
    """The content of av2_sources.json (module docstring)."""
    splits: dict[str, list] = {}
    for r in records:
        splits.setdefault(r["split"], []).append({k: v for k, v in r.items() if k not in ("split", "seed", "sha256")})
    return {
        "converter": "minidetra.data.av2 (python -m minidetra convert-av2)",
        "note": "These scenes were converted from Argoverse 2 Sensor logs, not simulated (manifest.json names the "
                "converter). Its world settings carry the whole WorldConfig because the format requires one; "
                f"only {', '.join(WORLD_FIELDS_THAT_APPLY)} describe these data.",
        "licence": LICENCE,
        "settings": {"every": every, "num_sweeps": world.num_sweeps, "roi_half": world.roi_half,
                     "map_half": world.map_half, "keep_half": world.keep_half,
                     "vehicle_categories": list(VEHICLE_CATEGORIES), "other_categories": list(OTHER_CATEGORIES),
                     "speed_limit_m_s": DEFAULT_SPEED_LIMIT},
        "logs": logs, "scenes": splits, "skipped": skipped,
    }


def _clear_previous(out: Path, overwrite: bool) -> None:
    """Refuse a non-empty DIR unless --overwrite and it holds an earlier conversion; then remove exactly that."""
    if not out.exists() or (out.is_dir() and not any(out.iterdir())):
        return
    if not overwrite:
        raise DataError(out, "already exists and is not empty; pass --overwrite to replace an earlier conversion")
    sources = out / SOURCES_NAME
    if not sources.is_file():
        raise DataError(out, f"holds no {SOURCES_NAME}: not an earlier convert-av2 output, so it is not replaced")
    listed = json.loads(sources.read_text(encoding="utf-8")).get("scenes", {})
    strangers = [p for p in out.rglob("*") if p.is_file() and p.name not in (MANIFEST_NAME, SOURCES_NAME)
                 and not (p.parent.parent == out and p.name in {s["name"] for s in listed.get(p.parent.name, [])})]
    if strangers:
        raise DataError(strangers[0], f"not written by convert-av2; {out} is not replaced (move it away first)")
    shutil.rmtree(out)


def convert_logs(log_dirs: Sequence[str | Path], out: str | Path, every: int = 1, workers: int = 1,
                 split: str | None = None, overwrite: bool = False, progress: bool = False) -> dict:
    """Convert AV2 logs into the data folder `out` (module docstring); returns the av2_sources.json dict.

    Raises `DataError` for a bad log (one line naming the file) or an `out` that may not be replaced,
    `UsageError` for an option out of range, `Interrupted` on Ctrl-C (then `out` is as it was).
    """
    if every < 1 or workers < 1:
        raise UsageError("--every and --workers must be >= 1")
    out, world = Path(out), AV2_WORLD
    jobs, skipped, logs = plan([Path(d) for d in log_dirs], every, world.num_sweeps, split)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.converting-{os.getpid()}"
    try:
        for name in {j[3] for j in jobs}:
            (tmp / name).mkdir(parents=True)
        tmp.mkdir(exist_ok=True)
        records = [{**r, "split": j[3]} for r, j in zip(_run_jobs([(*j, tmp, world) for j in jobs], workers,
                                                                   progress), jobs)]
        manifest = new_manifest(world, converter=CONVERTER)
        for name in sorted({j[3] for j in jobs}, key=SPLITS.index):
            files = [{"name": r["name"], "seed": r["seed"], "sha256": r["sha256"]} for r in records
                     if r["split"] == name]
            manifest["splits"][name] = {"base_seed": BASE_SEED, "num_scenes": len(files), "files": files}
        write_manifest(tmp, manifest)
        sources = _sources(records, skipped, logs, every, world)
        write_text_atomic(tmp / SOURCES_NAME, json.dumps(sources, indent=1) + "\n")
        _clear_previous(out, overwrite)
        os.replace(tmp, out)
    except BaseException as err:
        shutil.rmtree(tmp, ignore_errors=True)              # only this run's temporary folder
        if isinstance(err, KeyboardInterrupt):
            raise Interrupted(f"interrupted; {out} is as it was") from None
        raise
    return sources


# ------------------------------------------------------------------------------------------------------------
# command line (registered in minidetra.cli)
# ------------------------------------------------------------------------------------------------------------
def run_convert_av2(args: argparse.Namespace) -> int:
    start = time.perf_counter()
    sources = convert_logs(args.logs, args.out, every=args.every, workers=args.workers, split=args.split,
                           overwrite=args.overwrite, progress=True)
    seconds = time.perf_counter() - start
    scenes = sum(len(v) for v in sources["scenes"].values())
    for skip in sources["skipped"]:
        print(f"skipped {skip['log_id']} sweep {skip['t0_ns']}: {skip['reason']}")
    per_scene = f" ({seconds / scenes:.2f} s per scene)" if scenes else ""
    print(f"converted {scenes} scenes from {len(sources['logs'])} logs ({len(sources['skipped'])} sweeps skipped) "
          f"in {seconds:.1f} s{per_scene} to {args.out}; {MANIFEST_NAME}, {SOURCES_NAME}")
    return 0


def add_convert_av2_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("convert-av2", help="convert Argoverse 2 Sensor logs into a data folder",
                       description="Turn AV2 Sensor logs (LOG_DIR = .../sensor/<split>/<log_id>) into minidetra "
                                   "scenes, one per chosen LiDAR sweep, with manifest.json and av2_sources.json.")
    p.add_argument("logs", nargs="+", type=Path, metavar="LOG_DIR", help="AV2 log folders")
    p.add_argument("--out", required=True, type=Path, help="data folder DIR to write")
    p.add_argument("--every", type=int, default=1, help="use every K-th LiDAR sweep of a log as t0 (default 1)")
    p.add_argument("--workers", type=int, default=1, help="worker processes (default 1)")
    p.add_argument("--split", choices=SPLITS, default=None,
                   help="split of every log (default: each log's parent folder name)")
    p.add_argument("--overwrite", action="store_true", help="replace DIR if it holds an earlier conversion")
    p.set_defaults(func=run_convert_av2)
