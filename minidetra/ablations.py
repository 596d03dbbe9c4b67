"""Component ablations of DeTra at toy scale (paper §4 "Ablation studies", Table 4).

    python -m minidetra ablate --out DIR [--steps N] [--jobs 2] [--variants full no_refine ...] [--data DIR]
                               [--val-data DIR] [--split val] [--seeds 0 1 2] [--variant-seeds K]
                               [--device cpu] [--precision fp32]

Every variant is the `tiny` preset with 32 object queries (`ablation_base`) and one switch of `ModelConfig`
changed (the table below), trained with the
*same* budget (steps, batch, learning rate) and seeds by `minidetra.train.train`, then evaluated on a split by
`evaluate_variant`. The full model is trained once per seed, the other variants with the first K seeds: the
spread of the full model's seeds is the noise floor, and the table gives every variant's mean ± half its range
over seeds and marks the differences larger than the noise. DIR/<variant>/seed<S>/ keeps each run's log and
``eval.json`` (the weights are deleted after evaluation unless ``--keep-weights``); DIR/results.json and
DIR/results.md hold the tables: the final block's metrics, plus -- because a short run may never reach the 80 %
recall at which the forecasting metrics are defined -- the forecasting metrics at 50 % recall and the loss terms
on the split. Rerunning the same command reuses every finished run (same job: variant, seed, steps, data,
split, config) and resumes a half-finished one from its last checkpoint (every CKPT_EVERY steps), so a long
ablation can be spread over several sittings. A run folder that holds another job's run is never overwritten
unasked: the command stops first and names it (``--replace`` deletes and retrains such runs).

Variants (paper row in brackets):

    full              the tiny preset, 32 queries                            [DeTra]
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

Differences from the paper: one or two thousand steps on toy scenes instead of full training on AV2, so each
variant is far from converged and only differences beyond the seed-to-seed noise mean anything; the paper's
"learned offsets" initialisation (V2) is not built.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path
from typing import Any, Sequence

import torch

from minidetra.atomic import write_text_atomic
from minidetra.config import Config, from_dict, get_config, to_dict
from minidetra.errors import UsageError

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
CKPT_EVERY = 250          # steps between a variant's checkpoints: an interrupted ablation resumes from the last one
RELAXED_RECALL = 0.5      # a second forecasting operating point, for short runs that never reach 80 % recall
TABLE_KEYS = ("ap@0.3", "ap@0.5", "ap@0.7", "occ_ap", "traj_ap", "mr@1", "mr@6", "ade@1", "ade@6", "fde@1",
              "fde@6", "bfde@6")


ABLATION_QUERIES = 32     # object queries of every variant (the tiny preset has 16 since its 5000-step checkpoint)


def ablation_base() -> Config:
    """What every variant changes one switch of: the `tiny` preset with the 32 object queries it had when the
    shipped grid (`results/ablate1500_v2`) was trained. The preset now has 16 (its shipped checkpoint spends the
    cheaper step on more steps, `checkpoints/tiny/README.md`); the ablation keeps 32, so that its command
    still makes the shipped table's runs and its budget means what the table says."""
    cfg = get_config("tiny")
    return dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, num_queries=ABLATION_QUERIES))


def variant_config(name: str, steps: int, base: Config | None = None, seed: int | None = None,
                   precision: str | None = None) -> Config:
    """`ablation_base()` (or `base`) with variant `name`'s model switch, a budget of `steps` steps and (if given)
    another training seed and another training precision (`TrainConfig.precision`)."""
    if name not in VARIANTS:
        raise ValueError(f"unknown ablation variant {name!r}; choose from {sorted(VARIANTS)}")
    cfg = ablation_base() if base is None else base
    changes = VARIANTS[name][0]
    train = dataclasses.replace(cfg.train, steps=steps, log_every=10, ckpt_every=min(steps, CKPT_EVERY),
                                seed=cfg.train.seed if seed is None else seed,
                                precision=cfg.train.precision if precision is None else precision)
    return dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, **changes), train=train)


@torch.no_grad()
def evaluate_variant(checkpoint: str | Path, data: str | Path = "data_tiny", split: str = "val",
                     relaxed_recall: float = RELAXED_RECALL, batch_size: int = 4, device: str = "cpu") -> dict:
    """Score one trained variant on a split: the metrics of every block (`evaluate_blocks`), the forecasting
    metrics of the final block at a lower recall point, and the loss terms on the split.

    Returns {"final": row, "block0": row (SPEC §8 rows), "relaxed": {forecasting keys, "recall"},
    "val_loss": {"init", "det", "for"} (the header's loss and the final block's detection / forecasting loss,
    averaged over the split's scenes)}. The forward pass is the one of `minidetra.evaluate.predict_split`, done
    here so that the same outputs also give the losses. `device`: where the forward pass runs (fp32, whatever the
    training precision, so that every variant is scored by the same arithmetic).
    """
    from minidetra.checkpoint import load_model
    from minidetra.data.dataset import SceneDataset, collate_scenes
    from minidetra.devices import resolve_device, to_device
    from minidetra.evaluate import TARGET_KEYS
    from minidetra.losses import total_loss
    from minidetra.map.lane_graph import LaneGraphTransform
    from minidetra.metrics import evaluate_blocks, forecasting_metrics, merge_batches, predictions_from_output
    from minidetra.metrics.forecasting import METRIC_KEYS

    device = resolve_device(device)
    model, cfg, _ = load_model(checkpoint, device)
    dataset = SceneDataset(data, split, transform=LaneGraphTransform(cfg.model.map))
    last = f"block{cfg.model.num_blocks}"
    per_batch, targets, sums = [], [], {"init": 0.0, "det": 0.0, "for": 0.0}
    for start in range(0, len(dataset), batch_size):
        scenes = [dataset[i] for i in range(start, min(start + batch_size, len(dataset)))]
        batch = to_device(collate_scenes(scenes), device)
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


def job_key(job: tuple) -> dict:
    """Everything that decides a run's result: variant, seed, steps, data, evaluation split and the full config
    (the training precision is in it; the device is not, as in a checkpoint)."""
    name, steps, _, data, val_data, _, _, seed, split = job[:9]
    precision = job_options(job)[1]
    return {"name": name, "seed": seed, "steps": steps, "data": str(data), "val_data": str(val_data),
            "split": split, "config": to_dict(variant_config(name, steps, seed=seed, precision=precision))}


def job_options(job: tuple) -> tuple[str, str]:
    """(device, precision) of a job: its optional 10th and 11th entries, "cpu" and "fp32" when left out."""
    given, defaults = tuple(job[9:11]), ("cpu", "fp32")
    return (*given, *defaults[len(given):])


def finished_row(job: tuple) -> dict | None:
    """The stored result of `job` (out/<name>/seed<seed>/eval.json) if it was made for this very job, else None."""
    name, _, out, *_ = job
    done = Path(out) / name / f"seed{job[7]}" / "eval.json"
    if not done.is_file():
        return None
    row = json.loads(done.read_text())
    return row if same_job(row.get("job"), job_key(job)) else None


def same_job(stored: dict | None, key: dict) -> bool:
    """Whether a stored job record is `key`'s job (`job_differences` is empty)."""
    return not job_differences(stored, key)


PATH_KEYS = ("data", "val_data")


def job_differences(stored: dict | None, key: dict) -> list[str]:
    """The fields in which a stored job record differs from `key`, e.g. ["steps 200, not 1500"]; empty for the
    same job. The data folders are compared as the folders they name (so "runs/d" run from the repository and
    "/work/repo/runs/d" are one folder), the configs as `Config`s (so a record written before a config field was
    added -- the field then takes its default -- still matches)."""
    if not isinstance(stored, dict):
        return ["no job record"]
    differ = []
    for k in sorted(set(stored) | set(key)):
        if k == "config":
            continue
        a, b = stored.get(k), key.get(k)
        same = (a is not None and b is not None and Path(a).resolve() == Path(b).resolve()) if k in PATH_KEYS \
            else a == b
        if not same:
            differ.append(f"{k} {a}, not {b}")
    try:
        a, b = (_leaves(to_dict(from_dict(Config, r["config"]))) for r in (stored, key))
    except (KeyError, TypeError, ValueError):            # a field this version does not know: another job
        return differ + ["config"]
    named = {d.split()[0] for d in differ}               # train.steps is said by "steps" already
    return differ + [f"{k} {a.get(k)}, not {b.get(k)}" for k in sorted(set(a) | set(b))
                     if a.get(k) != b.get(k) and k.rsplit(".", 1)[-1] not in named]


def _leaves(tree: dict, prefix: str = "") -> dict[str, Any]:
    """{"model.num_blocks": 3, ...}: the leaves of a nested dict by their dotted paths."""
    out: dict[str, Any] = {}
    for k, v in tree.items():
        out.update(_leaves(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}": v})
    return out


def conflict(job: tuple) -> str | None:
    """Why the run folder of `job` holds another job's run (finished, or stopped half-way with its checkpoints),
    in one line naming the folder; None when the folder is empty, missing or holds this very job."""
    run = Path(job[2]) / job[0] / f"seed{job[7]}"
    for record, what in (("eval.json", "finished"), ("job.json", "half-done")):
        if (run / record).is_file():
            stored = json.loads((run / record).read_text())
            differ = job_differences(stored.get("job") if record == "eval.json" else stored, job_key(job))
            return f"{run} holds a {what} run of another job ({'; '.join(differ)})" if differ else None
    return None


def clear_run(job: tuple) -> None:
    """Delete what an earlier ablation run wrote into `job`'s run folder (its records, log and weights), so that
    it trains afresh; a file of another name there is a `UsageError`, and then nothing is deleted."""
    from minidetra.train import CONFIG_NAME, DATA_NAME, LAST_NAME, LOCK_NAME, LOG_NAME

    run = Path(job[2]) / job[0] / f"seed{job[7]}"
    ours = {"eval.json", "job.json", CONFIG_NAME, DATA_NAME, LAST_NAME, LOG_NAME}
    # (a training's lock stays: `train` takes over a stale one and refuses a live one)
    files = sorted(f for f in run.iterdir() if f.name != LOCK_NAME) if run.is_dir() else []
    strangers = [f for f in files if not (f.name in ours or (f.name.startswith("ckpt_") and f.suffix == ".pt"))]
    if strangers:
        raise UsageError(f"{strangers[0]} was not written by ablate; {run} is not replaced (move it away first)")
    for f in files:
        f.unlink()


def run_variant(job: tuple) -> dict:
    """Train and evaluate one variant with one seed (top level, so a worker process can run it); returns its row.

    job = (name, steps, out, data, val_data, threads, keep_weights, seed, split[, device, precision]). The run lives in
    out/<name>/seed<seed>/. Its ``eval.json`` is reused only when its ``job`` record -- everything that decides
    the result: variant, seed, steps, data, evaluation split and the full config -- equals this job's. A folder
    that holds another job's run (another --steps, --data, ...) is a `UsageError`, and nothing in it is touched:
    `run_ablations(..., replace=True)` clears it first.
    """
    from minidetra.model.detra import DeTra, count_parameters
    from minidetra.train import train

    name, steps, out, data, val_data, threads, keep_weights, seed, split = job[:9]
    device, precision = job_options(job)
    torch.set_num_threads(threads)
    cfg, key = variant_config(name, steps, seed=seed, precision=precision), job_key(job)
    run = Path(out) / name / f"seed{seed}"
    done, started = run / "eval.json", run / "job.json"
    row = finished_row(job)
    if row is not None:
        return row
    why = conflict(job)
    if why is not None:                                  # hours of someone's training: never deleted unasked
        raise UsageError(why)
    # a run of this very job that stopped half-way (Ctrl-C, end of a session) continues from its last checkpoint
    resume = started.is_file() and (run / "last.pt").is_file()
    run.mkdir(parents=True, exist_ok=True)
    if not resume:
        write_text_atomic(started, json.dumps(key, indent=2) + "\n")
    where = {} if device == "cpu" else {"device": device}       # (the default: the calls as they always were)
    train(cfg, run, data, resume=resume, progress=False, **where)
    log = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]
    results = evaluate_variant(run / "last.pt", val_data, split, **where)
    row = {"name": name, "seed": seed, "paper_row": VARIANTS[name][1], "description": VARIANTS[name][2],
           "changes": VARIANTS[name][0], "params": count_parameters(DeTra(cfg.model))["total"],
           "steps": steps, "train_s": round(logged_seconds(log), 1), "threads": threads, "resumed": resume,
           "final_loss": log[-1]["total"] if log else None,
           **results, "job": key}
    if not keep_weights:
        for f in run.glob("*.pt"):
            f.unlink()
    write_text_atomic(done, json.dumps(row, indent=2) + "\n")
    return row


def logged_seconds(log: list[dict]) -> float:
    """Training time of a run from its log records: `elapsed_s` restarts at 0 when a run is resumed, so the time
    is the sum of the last `elapsed_s` of every stretch (steps after a stretch's last logged one are not counted)."""
    total, prev = 0.0, 0.0
    for rec in log:
        if rec["elapsed_s"] < prev:                      # a resumed stretch begins
            total += prev
        prev = rec["elapsed_s"]
    return total + prev


def run_ablations(out: str | Path, steps: int = DEFAULT_STEPS, variants: Sequence[str] = DEFAULT_VARIANTS,
                  jobs: int = 2, data: str | Path = "data_tiny", keep_weights: bool = False,
                  val_data: str | Path = "data_tiny", seeds: Sequence[int] = (0,), split: str = "val",
                  variant_seeds: int | None = None, collect: bool = False, device: str = "cpu",
                  precision: str = "fp32", replace: bool = False) -> dict:
    """Train `variants` on data/train and evaluate them on val_data/split (in `jobs` processes of one thread
    each); write results.json (a row per variant and seed) and results.md.

    The full model is trained once per seed of `seeds` (its spread is the noise floor); every other variant with
    the first `variant_seeds` of them (default: all). The full model's seeds run first, then the variants seed by
    seed, so that an ablation stopped half-way (and rerun: finished runs are reused, a half-done one resumes)
    has its noise floor first and then a whole table per seed. With `collect`, nothing is trained: the tables
    hold the runs of this job that are finished, and ``missing`` lists the others. `device` and `precision` go to
    every variant's training (`minidetra.train.train`; the precision through the config) and `device` to its
    evaluation. A run folder that holds another job's run stops the ablation before anything is trained (a
    `UsageError` naming the folder and what differs), unless `replace`: then that run is deleted and trained again.
    """
    for name in variants:
        variant_config(name, steps)                      # fail early on an unknown name
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    threads = 1 if jobs > 1 else 2
    k = len(seeds) if variant_seeds is None else variant_seeds
    if not 1 <= k <= len(seeds):
        raise ValueError(f"variant_seeds must be between 1 and the {len(seeds)} seeds given, got {variant_seeds}")
    order = [("full", seed) for seed in seeds if "full" in variants]
    order += [(name, seed) for seed in seeds[:k] for name in variants if name != "full"]
    work = [(name, steps, str(out), str(data), str(val_data), threads, keep_weights, seed, split, device, precision)
            for name, seed in order]
    if not collect:
        clashes = [(job, why) for job in work if (why := conflict(job)) is not None]
        if clashes and not replace:
            more = f" (and {len(clashes) - 1} more)" if len(clashes) > 1 else ""
            raise UsageError(f"{clashes[0][1]}{more}: give another --out, or --replace to delete and train again")
        for job, _ in clashes:
            clear_run(job)
    start = time.perf_counter()

    def report(row: dict) -> dict:
        print(f"  {row['name']} seed {row['seed']}: AP@0.5 {row['final']['ap@0.5']}, trained in "
              f"{row['train_s']} s", flush=True)
        return row

    missing: list[str] = []
    if collect:                                          # the table of the runs finished so far; nothing trained
        found = [(job, finished_row(job)) for job in work]
        rows = [row for _, row in found if row is not None]
        missing = [f"{job[0]} seed {job[7]}" for job, row in found if row is None]
    elif jobs == 1:
        rows = [report(run_variant(job)) for job in work]
    else:                                                # each variant in a process of its own (one thread)
        from minidetra.workers import run_each
        rows = run_each(run_variant, work, jobs, name=lambda job: f"{job[0]} seed {job[7]}", on_result=report,
                        resume_hint="run the same command again to go on from there")
    results = {"steps": steps, "seed": seeds[0], "seeds": list(seeds), "variant_seeds": k, "data": str(data),
               "val_data": str(val_data), "split": split,
               "batch_size": get_config("tiny").train.batch_size, "jobs": jobs,
               # train_s: the training of every run in the table, whether trained by this command or reused;
               # wall_s: how long this command ran (a rerun that reuses finished runs takes only the rest)
               "train_s": round(sum(row["train_s"] for row in rows), 1),
               "wall_s": round(time.perf_counter() - start, 1),
               "command": f"python -m minidetra ablate --out {out} --steps {steps} --jobs {jobs}"
                          + ("" if str(data) == "data_tiny" else f" --data {data}")
                          + ("" if str(val_data) == "data_tiny" else f" --val-data {val_data}")
                          + ("" if tuple(variants) == DEFAULT_VARIANTS else " --variants " + " ".join(variants))
                          + ("" if tuple(seeds) == (0,) else " --seeds " + " ".join(map(str, seeds)))
                          + ("" if variant_seeds is None else f" --variant-seeds {variant_seeds}")
                          + ("" if split == "val" else f" --split {split}")
                          + ("" if device == "cpu" else f" --device {device}")
                          + ("" if precision == "fp32" else f" --precision {precision}"),
               "variants": rows, "summary": summarize(rows), "missing": missing}
    write_text_atomic(out / "results.json", json.dumps(results, indent=2) + "\n")
    write_text_atomic(out / "results.md", format_markdown(results))
    return results


def _cell(key: str, value: float | None) -> str:
    if value is None:
        return "n/a"
    return f"{100 * value:.1f}" if key.startswith(("ap", "occ", "traj", "mr")) else f"{value:.2f}"


def _label(row: dict, results: dict) -> str:
    """A row's variant name, with its seed when the table holds several seeds."""
    return f"{row['name']} (seed {row['seed']})" if len(results.get("seeds", [0])) > 1 else row["name"]


def summarize(rows: Sequence[dict], section: str = "final") -> dict[str, dict]:
    """Mean and spread over seeds of every variant's metrics in `section` ("final" or "relaxed").

    Returns {variant: {"seeds": [...], "paper_row": str, key: {"mean", "half_range", "values"} or None}} in the
    order the variants first appear; a key is None when any seed has no value (e.g. recall never reached 80 %).
    The spread is half the range over the seeds (for 2 seeds: each seed's distance from the mean).
    """
    out: dict[str, dict] = {}
    for row in rows:
        entry = out.setdefault(row["name"], {"seeds": [], "paper_row": row.get("paper_row", ""), "values": {}})
        entry["seeds"].append(row["seed"])
        for key, value in row[section].items():
            entry["values"].setdefault(key, []).append(value)
    for entry in out.values():
        for key, values in entry.pop("values").items():
            if any(v is None for v in values) or key == "recall":
                entry[key] = None
                continue
            entry[key] = {"mean": sum(values) / len(values), "half_range": (max(values) - min(values)) / 2,
                          "values": values}
    return out


def resolved(a: dict | None, b: dict | None) -> bool:
    """Whether two summarized metrics differ by more than their seed-to-seed noise: their ranges over the seeds
    do not overlap (each needs at least 2 seeds; one seed says nothing about noise)."""
    if a is None or b is None or len(a["values"]) < 2 or len(b["values"]) < 2:
        return False
    return min(a["values"]) > max(b["values"]) or min(b["values"]) > max(a["values"])


def _spread_cell(key: str, stat: dict | None) -> str:
    if stat is None:
        return "n/a"
    scale, digits = (100, 1) if key.startswith(("ap", "occ", "traj", "mr")) else (1, 2)
    mean = f"{scale * stat['mean']:.{digits}f}"
    return mean if len(stat["values"]) < 2 else f"{mean} ± {scale * stat['half_range']:.{digits}f}"


def _mark(key: str, stat: dict | None, full: dict | None, name: str) -> str:
    """The cell of a variant, with * where it differs from the full model by more than the noise."""
    cell = _spread_cell(key, stat)
    return cell + " *" if name != "full" and resolved(stat, full) else cell


TABLE_ORDER = ("occ_ap", "traj_ap", "ap@0.3", "ap@0.5", "ap@0.7", "mr@1", "mr@6", "ade@1", "ade@6", "fde@1",
               "fde@6", "bfde@6")


def training_minutes(results: dict) -> str:
    """'N min of training in all, R runs'. A table written before `train_s` was recorded has only the wall clock
    of the one command that trained all its runs (`wall_s`)."""
    if "train_s" not in results:
        return f"{results['wall_s'] / 60:.0f} min of training"
    return f"{results['train_s'] / 60:.0f} min of training in all, {len(results['variants'])} runs"


def format_markdown(results: dict) -> str:
    """Markdown tables of the final block's metrics (AP, MR in %; distances in metres): with one seed a row per
    variant; with several, a row per variant with mean ± half the range over its seeds, * marking a variant whose
    range does not overlap the full model's, then a row per run."""
    head = ["variant", "paper", "OccAP", "TrajAP", "AP@0.3", "AP@0.5", "AP@0.7", "MR K=1", "MR K=6", "ADE K=1",
            "ADE K=6", "FDE K=1", "FDE K=6", "bFDE K=6"]
    seeds = results.get("seeds", [results["seed"]])
    lines = [f"Ablations of tiny DeTra: {results['steps']} steps of batch {results['batch_size']}, seeds "
             f"{', '.join(map(str, seeds))}, trained on {results['data']}/train, evaluated on "
             f"{results.get('val_data', results['data'])}/{results['split']} "
             f"(final block). `n/a`: recall never reaches 80 % (in at least one seed).", "",
             f"Command: `{results['command']}` ({training_minutes(results)})", ""]
    if results.get("missing"):
        lines += [f"**Partial table**: {len(results['missing'])} run(s) not finished yet "
                  f"({', '.join(results['missing'])}); rerun the command to train them.", ""]
    rows = results["variants"]
    if len(seeds) > 1:
        summary = summarize(rows)
        full = summary.get("full", {})
        lines += [f"Mean ± half the range over each variant's seeds (the full model's range is the noise floor); "
                  f"`*`: the variant's range over its seeds and the full model's do not overlap.", "",
                  "| " + " | ".join(head[:2] + ["seeds"] + head[2:]) + " |", "|" + "---|" * (len(head) + 1)]
        for name, entry in summary.items():
            cells = [name, entry["paper_row"], str(len(entry["seeds"]))]
            cells += [_mark(k, entry[k], full.get(k), name) for k in TABLE_ORDER]
            lines.append("| " + " | ".join(cells) + " |")
        lines += ["", "Every run:", ""]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row in rows:
        cells = [_label(row, results), row["paper_row"]] + [_cell(k, row["final"][k]) for k in TABLE_ORDER]
        lines.append("| " + " | ".join(cells) + " |")
    recall = rows[0]["relaxed"]["recall"] if rows else RELAXED_RECALL
    lines += ["", f"Forecasting of the final block at {100 * recall:.0f} % recall (a looser operating point than the "
              f"paper's 80 %, so that short runs can be compared), and the loss terms on the evaluation split "
              f"(header L_init, final block L_det and L_for; lower is better):", "",
              "| variant | MR K=6 | ADE K=1 | ADE K=6 | FDE K=6 | L_init | L_det | L_for |",
              "|---|---|---|---|---|---|---|---|"]
    for row in rows:
        rel, loss = row["relaxed"], row["val_loss"]
        cells = [_label(row, results)] + [_cell(k, rel[k]) for k in ("mr@6", "ade@1", "ade@6", "fde@6")] + \
                [f"{loss[k]:.3f}" for k in ("init", "det", "for")]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------------------------------------------------
# command line (registered in minidetra.cli)
# ------------------------------------------------------------------------------------------------------------
def run_ablate(args: argparse.Namespace) -> int:
    from minidetra.devices import check_precision, resolve_device

    if int(os.environ.get("WORLD_SIZE", "1")) > 1:
        raise UsageError("ablate trains each variant in one process (--jobs of them at once); "
                         "start it without torchrun")
    check_precision(args.precision, resolve_device(args.device))        # a missing device: one line, before training
    if args.steps < 1 or args.jobs < 1:
        print("error: --steps and --jobs must be >= 1", file=sys.stderr)
        return 1
    if args.variant_seeds is not None and not 1 <= args.variant_seeds <= len(args.seeds):
        print(f"error: --variant-seeds must be between 1 and the {len(args.seeds)} seeds of --seeds", file=sys.stderr)
        return 1
    unknown = [v for v in args.variants if v not in VARIANTS]
    if unknown:
        print(f"error: unknown variants {unknown}; choose from {sorted(VARIANTS)}", file=sys.stderr)
        return 1
    results = run_ablations(args.out, args.steps, args.variants, args.jobs, args.data, args.keep_weights,
                            args.val_data, args.seeds, args.split, args.variant_seeds, args.collect,
                            args.device, args.precision, args.replace)
    print((args.out / "results.md").read_text())
    print(f"wrote {args.out / 'results.json'} and {args.out / 'results.md'} "
          f"({training_minutes(results)}; this command ran {results['wall_s'] / 60:.1f} min)")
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
    p.add_argument("--variant-seeds", type=int, default=None, metavar="K",
                   help="train the variants other than full with the first K seeds only (default: all seeds)")
    p.add_argument("--collect", action="store_true",
                   help="train nothing: write the tables of the runs of this job finished so far (a partial table "
                        "lists the missing runs)")
    p.add_argument("--replace", action="store_true",
                   help="delete and train again the runs in DIR made for another job (another --steps, --data, "
                        "...); without it such a run stops the ablation before anything is trained")
    p.add_argument("--split", default="val", help="split of --val-data that evaluates the variants (default val)")
    from minidetra.devices import add_device_options
    add_device_options(p)
    p.set_defaults(func=run_ablate)
