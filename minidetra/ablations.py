"""Component ablations of DeTra at toy scale (paper §4 "Ablation studies", Table 4).

    python -m minidetra ablate --out DIR [--steps N] [--jobs 2] [--variants full no_refine ...] [--data DIR]
                               [--val-data DIR] [--split val] [--seeds 0 1 2]

Every variant is the `tiny` preset with one switch of `ModelConfig` changed (the table below), trained with the
*same* budget (steps, batch, learning rate) and the *same* seed by `minidetra.train.train`, then evaluated on the
val split by `minidetra.evaluate.evaluate_checkpoint`. DIR/<variant>/ keeps each run's log and ``eval.json``
(the weights are deleted after evaluation unless ``--keep-weights``); DIR/results.json and DIR/results.md hold
the table: the final block's metrics, plus -- because a short run may never reach the 80 % recall at which the
forecasting metrics are defined -- the forecasting metrics at 50 % recall and the loss terms on val. A variant whose ``eval.json`` exists is not trained again, so an interrupted run can be restarted.

Variants (paper row in brackets):

    full              the tiny preset                                        [DeTra]
    grid_init         P^(0) from a regular grid, not the header              [V1]
    no_refine         every block is fed P^(0) (queries still flow)          [V3]
    no_lidar_attn     no LiDAR cross-attention                               [V4]
    global_lidar_attn LiDAR cross-attention to every LiDAR token             [V5]
    no_map_attn       no map cross-attention                                 [V6]
    global_map_attn   map cross-attention to every map token (not default)   [V7]
    no_time_attn      no time self-attention                                 [V8]
    no_mode_attn      no mode self-attention                                 [V9]
    no_object_attn    no object self-attention                               [V10]
    one_block         B = 1 refinement block instead of 3                    [supplementary]

Differences from the paper: a few hundred steps on data_tiny instead of full training on AV2, so each variant
is far from converged and differences of a point or two are within the run-to-run noise of one seed; the
paper's "learned offsets" initialisation (V2) is not built.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path
from typing import Any, Sequence

import torch

from minidetra.config import Config, get_config, to_dict

# name -> (ModelConfig changes, paper row, description)
VARIANTS: dict[str, tuple[dict[str, Any], str, str]] = {
    "full": ({}, "DeTra", "the tiny preset"),
    "grid_init": ({"pose_init": "grid"}, "V1", "grid pose initialisation"),
    "no_refine": ({"refine": False}, "V3", "no pose refinement (every block gets P^(0))"),
    "no_lidar_attn": ({"lidar_attention": "none"}, "V4", "no LiDAR attention"),
    "global_lidar_attn": ({"lidar_attention": "global"}, "V5", "global LiDAR attention"),
    "no_map_attn": ({"map_attention": "none"}, "V6", "no map attention"),
    "global_map_attn": ({"map_attention": "global"}, "V7", "global map attention"),
    "no_time_attn": ({"attention_order": "LMFO"}, "V8", "no time self-attention"),
    "no_mode_attn": ({"attention_order": "LMTO"}, "V9", "no mode self-attention"),
    "no_object_attn": ({"attention_order": "LMTF"}, "V10", "no object self-attention"),
    "one_block": ({"num_blocks": 1}, "supp.", "B = 1 refinement block"),
}
DEFAULT_VARIANTS = ("full", "grid_init", "no_refine", "no_lidar_attn", "global_lidar_attn", "no_map_attn",
                    "no_time_attn", "no_mode_attn", "no_object_attn", "one_block")
DEFAULT_STEPS = 200
RELAXED_RECALL = 0.5      # a second forecasting operating point, for short runs that never reach 80 % recall
TABLE_KEYS = ("ap@0.3", "ap@0.5", "ap@0.7", "occ_ap", "traj_ap", "mr@1", "mr@6", "ade@1", "ade@6", "fde@1",
              "fde@6", "bfde@6")


def variant_config(name: str, steps: int, base: Config | None = None, seed: int | None = None) -> Config:
    """The `tiny` preset (or `base`) with variant `name`'s model switch, a budget of `steps` steps and (if given)
    another training seed."""
    if name not in VARIANTS:
        raise ValueError(f"unknown ablation variant {name!r}; choose from {sorted(VARIANTS)}")
    cfg = get_config("tiny") if base is None else base
    changes = VARIANTS[name][0]
    train = dataclasses.replace(cfg.train, steps=steps, log_every=10, ckpt_every=steps,
                                seed=cfg.train.seed if seed is None else seed)
    return dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, **changes), train=train)


@torch.no_grad()
def evaluate_variant(checkpoint: str | Path, data: str | Path = "data_tiny", split: str = "val",
                     relaxed_recall: float = RELAXED_RECALL, batch_size: int = 4) -> dict:
    """Score one trained variant on a split: the metrics of every block (`evaluate_blocks`), the forecasting
    metrics of the final block at a lower recall point, and the loss terms on the split.

    Returns {"final": row, "block0": row (SPEC §8 rows), "relaxed": {forecasting keys, "recall"},
    "val_loss": {"init", "det", "for"} (the header's loss and the final block's detection / forecasting loss,
    averaged over the split's scenes)}. The forward pass is the one of `minidetra.evaluate.predict_split`, done
    here so that the same outputs also give the losses.
    """
    from minidetra.checkpoint import load_model
    from minidetra.data.dataset import SceneDataset, collate_scenes
    from minidetra.evaluate import TARGET_KEYS
    from minidetra.losses import total_loss
    from minidetra.map.lane_graph import LaneGraphTransform
    from minidetra.metrics import evaluate_blocks, forecasting_metrics, merge_batches, predictions_from_output
    from minidetra.metrics.forecasting import METRIC_KEYS

    model, cfg, _ = load_model(checkpoint)
    dataset = SceneDataset(data, split, transform=LaneGraphTransform(cfg.model.map))
    last = f"block{cfg.model.num_blocks}"
    per_batch, targets, sums = [], [], {"init": 0.0, "det": 0.0, "for": 0.0}
    for start in range(0, len(dataset), batch_size):
        scenes = [dataset[i] for i in range(start, min(start + batch_size, len(dataset)))]
        batch = collate_scenes(scenes)
        outputs = model(batch)
        per_batch.append(predictions_from_output(outputs))
        targets += [{k: s[k] for k in TARGET_KEYS} for s in scenes]
        _, terms = total_loss(outputs, batch, cfg)
        for key, term in (("init", "init"), ("det", f"{last}/det"), ("for", f"{last}/for")):
            sums[key] += float(terms[term]) * len(scenes)
    predictions = merge_batches(per_batch)
    results = evaluate_blocks(predictions, targets, cfg)
    relaxed = forecasting_metrics(predictions[-1], targets, target_recall=relaxed_recall)
    return {"final": results["final"], "block0": results["blocks"][0],
            "relaxed": {"recall": relaxed_recall, **{k: relaxed[k] for k in METRIC_KEYS}},
            "val_loss": {k: v / len(dataset) for k, v in sums.items()}}


def run_variant(job: tuple) -> dict:
    """Train and evaluate one variant with one seed (top level, so a worker process can run it); returns its row.

    job = (name, steps, out, data, val_data, threads, keep_weights, seed, split). The run lives in
    out/<name>/seed<seed>/. Its ``eval.json`` is reused only when its ``job`` record -- everything that decides
    the result: variant, seed, steps, data, evaluation split and the full config -- equals this job's; otherwise
    (another --steps, --data, ...) the variant is trained again.
    """
    from minidetra.model.detra import DeTra, count_parameters
    from minidetra.train import train

    name, steps, out, data, val_data, threads, keep_weights, seed, split = job
    torch.set_num_threads(threads)
    cfg = variant_config(name, steps, seed=seed)
    key = {"name": name, "seed": seed, "steps": steps, "data": str(data), "val_data": str(val_data),
           "split": split, "config": to_dict(cfg)}
    run = Path(out) / name / f"seed{seed}"
    done = run / "eval.json"
    if done.is_file():
        row = json.loads(done.read_text())
        if row.get("job") == key:
            return row
    if run.exists():                                     # half-finished or made for another job: start again
        for f in run.iterdir():
            if f.is_file():
                f.unlink()
    run.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    records = train(cfg, run, data, progress=False)
    train_s = time.perf_counter() - start
    results = evaluate_variant(run / "last.pt", val_data, split)
    row = {"name": name, "seed": seed, "paper_row": VARIANTS[name][1], "description": VARIANTS[name][2],
           "changes": VARIANTS[name][0], "params": count_parameters(DeTra(cfg.model))["total"],
           "steps": steps, "train_s": round(train_s, 1), "threads": threads,
           "final_loss": records[-1]["total"] if records else None,
           **results, "job": key}
    if not keep_weights:
        for f in run.glob("*.pt"):
            f.unlink()
    done.write_text(json.dumps(row, indent=2) + "\n")
    return row


def run_ablations(out: str | Path, steps: int = DEFAULT_STEPS, variants: Sequence[str] = DEFAULT_VARIANTS,
                  jobs: int = 2, data: str | Path = "data_tiny", keep_weights: bool = False,
                  val_data: str | Path = "data_tiny", seeds: Sequence[int] = (0,), split: str = "val") -> dict:
    """Train `variants` (each with every seed of `seeds`) on data/train and evaluate them on val_data/split (in
    `jobs` processes of one thread each); write results.json (a row per variant and seed) and results.md."""
    for name in variants:
        variant_config(name, steps)                      # fail early on an unknown name
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    threads = 1 if jobs > 1 else 2
    work = [(name, steps, str(out), str(data), str(val_data), threads, keep_weights, seed, split)
            for name in variants for seed in seeds]
    start = time.perf_counter()
    if jobs == 1:
        rows = [run_variant(job) for job in work]
    else:
        import multiprocessing
        with multiprocessing.get_context("spawn").Pool(jobs) as pool:
            rows = []
            for row in pool.imap(run_variant, work):     # imap keeps the order of the variants
                rows.append(row)
                print(f"  {row['name']} seed {row['seed']}: AP@0.5 {row['final']['ap@0.5']}, trained in "
                      f"{row['train_s']} s", flush=True)
    results = {"steps": steps, "seed": seeds[0], "seeds": list(seeds), "data": str(data),
               "val_data": str(val_data), "split": split,
               "batch_size": get_config("tiny").train.batch_size, "jobs": jobs,
               "wall_s": round(time.perf_counter() - start, 1),
               "command": f"python -m minidetra ablate --out {out} --steps {steps} --jobs {jobs}"
                          + ("" if str(data) == "data_tiny" else f" --data {data}")
                          + ("" if str(val_data) == "data_tiny" else f" --val-data {val_data}")
                          + ("" if tuple(variants) == DEFAULT_VARIANTS else " --variants " + " ".join(variants))
                          + ("" if tuple(seeds) == (0,) else " --seeds " + " ".join(map(str, seeds)))
                          + ("" if split == "val" else f" --split {split}"),
               "variants": rows}
    (out / "results.json").write_text(json.dumps(results, indent=2) + "\n")
    (out / "results.md").write_text(format_markdown(results))
    return results


def _cell(key: str, value: float | None) -> str:
    if value is None:
        return "n/a"
    return f"{100 * value:.1f}" if key.startswith(("ap", "occ", "traj", "mr")) else f"{value:.2f}"


def _label(row: dict, results: dict) -> str:
    """A row's variant name, with its seed when the table holds several seeds."""
    return f"{row['name']} (seed {row['seed']})" if len(results.get("seeds", [0])) > 1 else row["name"]


def format_markdown(results: dict) -> str:
    """One markdown table: a row per variant, the final block's metrics (AP, MR in %; distances in metres)."""
    head = ["variant", "paper", "OccAP", "TrajAP", "AP@0.3", "AP@0.5", "AP@0.7", "MR K=1", "MR K=6", "ADE K=1",
            "ADE K=6", "FDE K=1", "FDE K=6", "bFDE K=6"]
    order = ("occ_ap", "traj_ap", "ap@0.3", "ap@0.5", "ap@0.7", "mr@1", "mr@6", "ade@1", "ade@6", "fde@1",
             "fde@6", "bfde@6")
    lines = [f"Ablations of tiny DeTra: {results['steps']} steps of batch {results['batch_size']}, seed "
             f"{results['seed']}, trained on {results['data']}/train, evaluated on "
             f"{results.get('val_data', results['data'])}/{results['split']} "
             f"(final block). `n/a`: recall never reaches 80 %.", "",
             f"Command: `{results['command']}` ({results['wall_s'] / 60:.0f} min)", "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row in results["variants"]:
        cells = [_label(row, results), row["paper_row"]] + [_cell(k, row["final"][k]) for k in order]
        lines.append("| " + " | ".join(cells) + " |")
    recall = results["variants"][0]["relaxed"]["recall"] if results["variants"] else RELAXED_RECALL
    lines += ["", f"Forecasting of the final block at {100 * recall:.0f} % recall (a looser operating point than the "
              f"paper's 80 %, so that short runs can be compared), and the loss terms on val (header L_init, final "
              f"block L_det and L_for; lower is better):", "",
              "| variant | MR K=6 | ADE K=1 | ADE K=6 | FDE K=6 | val L_init | val L_det | val L_for |",
              "|---|---|---|---|---|---|---|---|"]
    for row in results["variants"]:
        rel, loss = row["relaxed"], row["val_loss"]
        cells = [_label(row, results)] + [_cell(k, rel[k]) for k in ("mr@6", "ade@1", "ade@6", "fde@6")] + \
                [f"{loss[k]:.3f}" for k in ("init", "det", "for")]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------------------------------------------------
# command line (registered in minidetra.cli)
# ------------------------------------------------------------------------------------------------------------
def run_ablate(args: argparse.Namespace) -> int:
    if args.steps < 1 or args.jobs < 1:
        print("error: --steps and --jobs must be >= 1", file=sys.stderr)
        return 1
    unknown = [v for v in args.variants if v not in VARIANTS]
    if unknown:
        print(f"error: unknown variants {unknown}; choose from {sorted(VARIANTS)}", file=sys.stderr)
        return 1
    results = run_ablations(args.out, args.steps, args.variants, args.jobs, args.data, args.keep_weights,
                            args.val_data, args.seeds, args.split)
    print((args.out / "results.md").read_text())
    print(f"wrote {args.out / 'results.json'} and {args.out / 'results.md'} in {results['wall_s'] / 60:.1f} min")
    return 0


def add_ablate_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("ablate", help="train and evaluate the component ablations (paper Table 4)",
                       description="Train every variant of tiny DeTra with the same budget and seed, evaluate "
                                   "each on val, and write DIR/results.json and DIR/results.md.")
    p.add_argument("--out", required=True, type=Path, help="output folder DIR")
    p.add_argument("--steps", type=int, default=DEFAULT_STEPS, help=f"steps per variant (default {DEFAULT_STEPS})")
    p.add_argument("--jobs", type=int, default=2, help="variants trained at once, one thread each (default 2)")
    p.add_argument("--variants", nargs="+", default=list(DEFAULT_VARIANTS), metavar="NAME",
                   help=f"which variants (default: {' '.join(DEFAULT_VARIANTS)}; also: global_map_attn)")
    p.add_argument("--data", type=Path, default=Path("data_tiny"),
                   help="data folder whose train split trains the variants (default data_tiny)")
    p.add_argument("--val-data", type=Path, default=Path("data_tiny"),
                   help="data folder whose val split evaluates them (default data_tiny)")
    p.add_argument("--keep-weights", action="store_true", help="keep each variant's last.pt")
    p.add_argument("--seeds", nargs="+", type=int, default=[0], metavar="S",
                   help="training seeds: every variant is trained once per seed (default 0); their spread is "
                        "the noise floor of the table")
    p.add_argument("--split", default="val", help="split of --val-data that evaluates the variants (default val)")
    p.set_defaults(func=run_ablate)
