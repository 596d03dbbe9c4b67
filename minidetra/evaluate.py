"""Evaluating a checkpoint on a split: every block's detections and forecasts, the paper's metrics (paper §4
"Metrics", Table 3; SPEC §4, §8).

    python -m minidetra evaluate --checkpoint CKPT [--data DIR] [--split val] [--json OUT] [--batch-size B]
                                 [--baselines] [--timing] [--bootstrap R] [--bootstrap-seed S] [--rotate DEG]
                                 [--device cpu] [--precision fp32]

The model runs over the split in eval mode without gradients. Every entry of its ``blocks`` list (i = 0, the
initial poses, to i = B) becomes per-scene prediction dicts -- scores = sigmoid(logits), mode probabilities =
softmax(mode_logits), only the queries that exist (`query_valid`) -- and `minidetra.metrics.evaluate_blocks`
scores them against the scenes' ground truth. The command prints the paper-style table (one row per block) and
writes the JSON of SPEC §8: ``{"blocks": [{"block": 0, "ap@0.3": ..., ...}, ...], "final": {...}}`` with
``null`` where a metric is not available (e.g. forecasting metrics when recall never reaches 80 %).
``--device`` and ``--precision`` choose where the forward pass runs and whether it autocasts to bf16
(`minidetra.devices`); the outputs are cast to fp32 before they become the metrics' numpy arrays (numpy has no
bf16, and the metrics compare distances in metres with thresholds), and the metrics run on the CPU.

Extensions of that JSON (keys added, none renamed): ``--timing`` adds ``"cum_time_ms"`` to every row (the forward
time until that block's output, `minidetra.anytime`) and a ``"timing"`` entry (threads, scenes); ``--baselines``
adds ``"baselines"``: the header with stationary futures, the constant-velocity cascade and the forecasting
metrics on dynamic objects only (`minidetra.baselines`); ``--bootstrap R`` (default 1000, 0: off) adds to every
row, baselines included, ``"ci": {"ap@0.5": [lo, hi], ...}`` -- the 95 % interval of each metric from R resamples
of the split's scenes (`minidetra.metrics.bootstrap`; null where undefined) -- and a top-level ``"bootstrap":
{"resamples": R, "seed": S, "scenes": n}``; the table then shows "value ±half-width".
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
import warnings
from pathlib import Path

import torch

from minidetra.atomic import write_text_atomic
from minidetra.checkpoint import load_model
from minidetra.config import waypoint_mismatch
from minidetra.data.dataset import SceneDataset, collate_scenes
from minidetra.data.io import MANIFEST_NAME, DataError
from minidetra.devices import add_device_options, as_fp32, autocast_forward, check_precision, resolve_device, \
    to_device
from minidetra.errors import UsageError
from minidetra.map.lane_graph import LaneGraphTransform
from minidetra.metrics import evaluate_blocks, format_table
from minidetra.metrics.evaluate import merge_batches, predictions_from_output

TARGET_KEYS = ("boxes", "futures", "future_valid", "dynamic", "history")   # what the metrics read of a scene


@torch.no_grad()
def predict_split(model: torch.nn.Module, dataset: SceneDataset, batch_size: int = 4,
                  progress: bool = False, precision: str = "fp32") -> tuple[list[list[dict]], list[dict]]:
    """Run `model` over every scene of `dataset`, on the model's device, in `precision` ("fp32" or "bf16").

    Returns:
        predictions[i][s]: block i's prediction dict of scene s (boxes (N', 5), scores (N',), traj (N', F, Tf, 3),
            mode_probs (N', F) as numpy, N' = the scene's valid queries);
        targets[s]: scene s's ground-truth arrays (TARGET_KEYS).
    """
    from tqdm import tqdm

    model.eval()
    device = next(model.parameters()).device
    per_batch, targets = [], []
    starts = range(0, len(dataset), batch_size)
    for start in tqdm(starts, desc="evaluate", unit="batch", disable=not progress):
        scenes = [dataset[i] for i in range(start, min(start + batch_size, len(dataset)))]
        with autocast_forward(model, device, precision):
            outputs = model(to_device(collate_scenes(scenes), device))
        per_batch.append(predictions_from_output(as_fp32(outputs)))        # metrics in fp32 (module docstring)
        targets += [{k: s[k] for k in TARGET_KEYS} for s in scenes]
    return merge_batches(per_batch), targets


def scene_transform(cfg, world, rotate_deg: float = 0.0):
    """The dataset transform of evaluation: the lane graph, after rotating the whole scene about the ego by
    `rotate_deg` degrees when it is not 0 (`minidetra.data.augment.rotate_scene` -- a physically valid scene: the
    sensor sits at the origin; targets and points are kept to the data's labelled RoI). A rotated split tests
    that the model does not depend on the toy world's roads running along the ego's x axis."""
    lane_graph = LaneGraphTransform(cfg.model.map)
    if not rotate_deg:
        return lane_graph
    from minidetra.data.augment import rotate_scene

    angle = math.radians(rotate_deg)
    return lambda scene: lane_graph(rotate_scene(scene, angle, world.roi_half, world.sweep_dt))


class RoIMismatchWarning(UserWarning):
    """A checkpoint evaluated on data whose targets cover another region than its model sees."""


def roi_mismatch(cfg, world, checkpoint: str | Path, data_dir: str | Path) -> str | None:
    """A warning when the checkpoint's model sees another region than the data's targets cover (e.g. a `paper`
    checkpoint, +-40 m, on the toy world's +-25.6 m): its detections outside the data's RoI count as false
    positives, or the targets outside its grid as misses, so the metrics say little about the model."""
    model_half, data_half = cfg.model.lidar.roi_half, world.roi_half
    if abs(model_half - data_half) < 1e-6:
        return None
    return (f"{checkpoint} sees +-{model_half:g} m around the ego but the targets of {data_dir} lie within "
            f"+-{data_half:g} m: its metrics here are not comparable to those on its own kind of data")


def evaluate_checkpoint(checkpoint: str | Path, data_dir: str | Path = "data_tiny", split: str = "val",
                        batch_size: int = 4, progress: bool = False, baselines: bool = False,
                        timing: bool = False, bootstrap: int = 0, bootstrap_seed: int = 0,
                        rotate_deg: float = 0.0, device: str | torch.device = "cpu", precision: str = "fp32") -> dict:
    """Load a checkpoint, predict a split and compute every block's metrics (`evaluate_blocks`' dict).

    baselines: also score the baselines of `minidetra.baselines` (key "baselines").
    timing: also time every block exit (`minidetra.anytime.block_times`; rows gain "cum_time_ms").
    rotate_deg: rotate every scene about the ego by this angle first (`scene_transform`; key "rotation_deg").
    bootstrap: R > 0 adds 95 % intervals ("ci") to every row from R resamples of the scenes drawn with
    `bootstrap_seed` (0 here, so the plain dict of SPEC §8 stays the default of the Python API; the CLI uses 1000).
    device, precision: where the forward pass runs and in which precision (`minidetra.devices`); `timing` measures
    the CPU only.
    """
    device = resolve_device(device) if isinstance(device, str) else device
    check_precision(precision, device)
    if timing and (device.type != "cpu" or precision != "fp32"):
        raise UsageError("--timing measures the fp32 forward pass on the CPU; leave out --device and --precision")
    model, cfg, _ = load_model(checkpoint, device)
    dataset = SceneDataset(data_dir, split)
    if len(dataset) == 0:
        raise DataError(Path(data_dir) / MANIFEST_NAME, f"split '{split}' holds no scenes; nothing to evaluate")
    other_waypoints = waypoint_mismatch(cfg.model, dataset.world)
    if other_waypoints:
        raise DataError(Path(data_dir) / MANIFEST_NAME, f"{other_waypoints} ({checkpoint})")
    dataset.transform = scene_transform(cfg, dataset.world, rotate_deg)
    mismatch = roi_mismatch(cfg, dataset.world, checkpoint, data_dir)
    if mismatch:
        warnings.warn(mismatch, RoIMismatchWarning, stacklevel=2)
    predictions, targets = predict_split(model, dataset, batch_size, progress, precision)
    results = evaluate_blocks(predictions, targets, cfg, bootstrap=bootstrap, seed=bootstrap_seed)
    if mismatch:
        results["warnings"] = [mismatch]
    if rotate_deg:
        results["rotation_deg"] = rotate_deg
    scenes = [dataset[i] for i in range(len(dataset))] if (timing or baselines) else []
    if timing:
        from minidetra.anytime import add_block_times, block_times
        add_block_times(results, block_times(model, scenes))
    if baselines:
        from minidetra.baselines import evaluate_baselines
        results["baselines"] = evaluate_baselines(predictions, targets, [s["points"] for s in scenes], cfg,
                                                  bootstrap=bootstrap, seed=bootstrap_seed)
    return results


def run_evaluate(args: argparse.Namespace) -> int:
    """`python -m minidetra evaluate`: exit 0 when done; a bad checkpoint, data folder or option raises a
    `MinidetraError`, which `minidetra.cli.main` turns into one `error: ...` line and exit status 1."""
    if args.batch_size < 1:
        raise UsageError("--batch-size must be >= 1")
    if args.bootstrap < 0:
        raise UsageError("--bootstrap must be >= 0 (0 turns the intervals off)")
    start = time.perf_counter()
    with warnings.catch_warnings():                      # the CLI prints them as "warning: ..." lines below
        warnings.simplefilter("ignore", RoIMismatchWarning)
        results = evaluate_checkpoint(args.checkpoint, args.data, args.split, args.batch_size, progress=True,
                                      baselines=args.baselines, timing=args.timing, bootstrap=args.bootstrap,
                                      bootstrap_seed=args.bootstrap_seed, rotate_deg=args.rotate,
                                      device=args.device, precision=args.precision)
    for line in results.get("warnings", []):
        print(f"warning: {line}", file=sys.stderr)
    print(format_table(results))
    if args.timing:
        t = results["timing"]
        print(f"ms (cum.): forward time until each block's output, one scene per pass, mean of {t['scenes']} "
              f"scenes, {t['threads']} thread(s)")
    if args.baselines:
        from minidetra.baselines import format_baselines
        print("\n" + format_baselines(results))
    print(f"({args.split} split of {args.data}, {time.perf_counter() - start:.1f} s)")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        write_text_atomic(args.json, json.dumps(results, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0


def add_evaluate_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("evaluate", help="score a checkpoint on a split (every refinement block)",
                       description="Run a checkpoint over a split and print detection, forecasting and joint "
                                   "metrics for every block (rows), like the paper's Table 3.")
    p.add_argument("--checkpoint", required=True, type=Path, help="a checkpoint file (e.g. RUN_DIR/last.pt)")
    p.add_argument("--data", type=Path, default=Path("data_tiny"), help="data folder (default data_tiny)")
    p.add_argument("--split", default="val", help="split to evaluate (default val)")
    p.add_argument("--json", type=Path, default=None, help="also write the metrics as JSON here")
    p.add_argument("--batch-size", type=int, default=4, help="scenes per forward pass (default 4)")
    p.add_argument("--baselines", action="store_true",
                   help="also score the header + stationary and header + constant-velocity baselines")
    p.add_argument("--timing", action="store_true",
                   help="also time the forward pass up to each block (anytime prediction)")
    p.add_argument("--bootstrap", type=int, default=1000, metavar="R",
                   help="95%% intervals of every metric from R resamples of the scenes (default 1000; 0: off)")
    p.add_argument("--bootstrap-seed", type=int, default=0, metavar="S",
                   help="random seed of the bootstrap resamples (default 0)")
    p.add_argument("--rotate", type=float, default=0.0, metavar="DEG",
                   help="rotate every scene about the ego by DEG degrees before predicting (default 0)")
    add_device_options(p)
    p.set_defaults(func=run_evaluate)
