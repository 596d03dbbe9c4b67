"""The shipped results: the tiny checkpoint, its evaluation, its training log, the baselines and the ablation
table (issue 6). Everything here reads `checkpoints/tiny/` and `results/` of the repository."""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import matplotlib
import numpy as np
import pytest
import torch

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from minidetra.ablations import DEFAULT_VARIANTS, TABLE_KEYS, VARIANTS, ablation_base, variant_config  # noqa: E402
from minidetra.baselines import (VelocityConfig, cascade_prediction, constant_velocity_traj,  # noqa: E402
                                 trail_speed)
from minidetra.config import get_config, to_dict  # noqa: E402
from minidetra.errors import UsageError  # noqa: E402
from minidetra.explore import ALL_MODES, explore, select_prediction  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "checkpoints" / "tiny"
DATA = ROOT / "data_tiny"


def _close(a, b, tol: float, where: str) -> None:
    """Recursive comparison of JSON values: numbers to `tol`, None/str/bool exactly, dicts/lists by structure."""
    if isinstance(a, dict):
        assert set(a) == set(b), f"{where}: keys {sorted(a)} != {sorted(b)}"
        for k in a:
            _close(a[k], b[k], tol, f"{where}.{k}")
    elif isinstance(a, list):
        assert len(a) == len(b), f"{where}: lengths {len(a)} != {len(b)}"
        for i, (x, y) in enumerate(zip(a, b)):
            _close(x, y, tol, f"{where}[{i}]")
    elif isinstance(a, (int, float)) and not isinstance(a, bool) and a is not None:
        assert b is not None and abs(a - b) <= tol * max(1.0, abs(b)), f"{where}: {a} != {b}"
    else:
        assert a == b, f"{where}: {a!r} != {b!r}"


def _strip_timing(results: dict) -> dict:
    """The evaluation without its (machine-dependent) timing entries."""
    out = json.loads(json.dumps(results))
    out.pop("timing", None)
    for row in out["blocks"] + [out["final"]]:
        row.pop("cum_time_ms", None)
    return out


# ------------------------------------------------------------------------------------------------------------
# the shipped checkpoint
# ------------------------------------------------------------------------------------------------------------
def test_shipped_checkpoint_is_small_safe_and_tiny():
    path = SHIPPED / "model.pt"
    assert path.stat().st_size <= 10 * 1024 * 1024
    data = torch.load(path, map_location="cpu", weights_only=True)          # plain tensors and dicts only
    assert data["format_version"] == 1 and data.get("optimizer") is None and data.get("scheduler") is None
    from minidetra.checkpoint import load_model
    model, cfg, raw = load_model(path)
    assert cfg.model == get_config("tiny").model
    assert raw["step"] == get_config("tiny").train.steps


def test_reevaluation_reproduces_shipped_json():
    from minidetra.evaluate import evaluate_checkpoint
    shipped = json.loads((SHIPPED / "eval_val.json").read_text())
    assert "cum_time_ms" in shipped["blocks"][0] and "baselines" in shipped
    assert shipped["bootstrap"]["resamples"] == 1000 and "ci" in shipped["final"]    # the CLI's default
    again = evaluate_checkpoint(SHIPPED / "model.pt", DATA, "val", baselines=True, bootstrap=1000)
    _close(_strip_timing(again), _strip_timing(shipped), 1e-4, "eval")


def test_evaluation_split_is_the_documented_one_and_its_results_are_whole(tmp_path):
    """The evaluation split is not bundled: regenerate a few of its scenes from the shipped manifest (same seed,
    same bytes), and check the shipped evaluations of it: every block, the baselines, intervals around every
    value, and the rotated copies of the split."""
    from minidetra.config import WorldConfig
    from minidetra.data.io import save_scene, scene_seed
    from minidetra.sim import generate_scene

    manifest = json.loads((SHIPPED / "eval_manifest.json").read_text())
    split = manifest["splits"]["test"]
    assert split["num_scenes"] == 256 == len(split["files"])
    for index in (0, 128, 255):
        entry = split["files"][index]
        assert entry["seed"] == scene_seed(split["base_seed"], "test", index)
        assert save_scene(tmp_path / entry["name"], generate_scene(entry["seed"], WorldConfig())) == entry["sha256"]
    shipped = json.loads((SHIPPED / "eval_test256.json").read_text())
    cfg = get_config("tiny")
    assert len(shipped["blocks"]) == cfg.model.num_blocks + 1 and shipped["final"] == shipped["blocks"][-1]
    assert shipped["bootstrap"] == {"resamples": 1000, "seed": 0, "scenes": 256}
    for row in shipped["blocks"] + [shipped["baselines"]["cv_cascade"]]:
        for key, interval in row["ci"].items():
            if interval is not None:
                assert interval[0] - 1e-12 <= row[key] <= interval[1] + 1e-12, key
    for deg in (30, 45, 90, 180):
        rotated = json.loads((SHIPPED / f"eval_test256_rot{deg}.json").read_text())
        assert rotated["rotation_deg"] == deg and rotated["bootstrap"]["scenes"] == 256


def test_readme_tables_are_the_shipped_json():
    """checkpoints/tiny/README.md's tables are generated from the JSON beside it (`minidetra.report`)."""
    from minidetra.report import MARKER, main
    text = (SHIPPED / "README.md").read_text()
    assert len(MARKER.findall(text)) >= 5
    assert main([str(SHIPPED / "README.md"), "--check"]) == 0
    assert main([str(ROOT / "README.md"), "--check"]) == 0                     # the targets table of the README
    # the experiments' records
    records = ("direction_head", "without_direction_head", "quarter_share_0.5", "steps_2500_seed0", "steps_2500_seed1",
               "steps_2500_seed2", "steps_3500_seed1", "steps_3500_seed2", "steps_3500_seed0_fused",
               "queries_16", "steps_3500_seed0", "steps_5000_seed1")
    for record in records:
        assert main([str(ROOT / "results" / record / "README.md"), "--check"]) == 0


def _training_scene(index: int, folder: Path, manifest: dict) -> dict:
    """Scene `index` of the documented training split, made again by the simulator (checked by its sha256)."""
    from minidetra.config import WorldConfig
    from minidetra.data.io import load_scene, save_scene, scene_seed
    from minidetra.sim import generate_scene

    split = manifest["splits"]["train"]
    entry = split["files"][index]
    assert entry["seed"] == scene_seed(split["base_seed"], "train", index)
    path = folder / entry["name"]
    assert save_scene(path, generate_scene(entry["seed"], WorldConfig())) == entry["sha256"]
    scene = load_scene(path)
    scene["scene_name"] = f"train/{path.stem}"
    return scene


def test_first_logged_training_steps_reproduce(tmp_path):
    """Replay the first 4 steps of the documented training run (every 2nd step is logged) step by step with the
    pieces of `minidetra.train`, on scenes regenerated by the simulator, and compare the logged losses."""
    cfg = get_config("tiny")
    tc = cfg.train
    assert tc.log_every == 2
    manifest = json.loads((SHIPPED / "train_manifest.json").read_text())
    shipped = [json.loads(line) for line in (SHIPPED / "train_log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in shipped] == list(range(2, tc.steps + 1, 2))        # each logged step once

    # The shipped run used 2 threads (checkpoints/tiny/README.md). Float sums are split differently at another
    # thread count, and after a few steps such last-bit differences change which header boxes survive NMS (an
    # earlier checkpoint, trained at 2 threads and replayed at 1: step 2 agreed to 1e-4, step 4's box L1 differed
    # by ~2 %); at the run's own thread count, on the machine it was trained on, a replay agrees to 1e-5. Another
    # CPU runs other torch kernels, which round differently: the shipped log's first steps were made on an
    # AVX2-only AMD EPYC, and replayed on an AVX-512 EPYC step 2's losses agreed to 4.2e-6 and its gradient norm
    # to 8e-8, step 4's values to 7.8e-3 (the checkpoint before, the other way round: 5e-6, 1.1e-4 and 2.5e-3).
    # Hence the tolerances: at step 2 1e-4 for the losses and 1e-3 for the gradient norm, at step 4 1e-2.
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        replayed = _replay(cfg, manifest, tmp_path, steps=4)
    finally:
        torch.set_num_threads(threads)
    for old in shipped[:2]:
        new = replayed[old["step"]]
        assert set(new) == set(old) - {"step", "elapsed_s"}
        for key, value in new.items():
            rel = 1e-2 if old["step"] == 4 else 1e-3 if key == "grad_norm" else 1e-4
            assert value == pytest.approx(old[key], rel=rel, abs=1e-6), f"step {old['step']}: {key}"


def _replay(cfg, manifest: dict, folder: Path, steps: int) -> dict[int, dict]:
    """The first `steps` steps of `minidetra.train.train`, written out: {step: logged values}."""
    from minidetra.config import WorldConfig
    from minidetra.data.augment import SceneAugment
    from minidetra.data.dataset import collate_scenes
    from minidetra.losses import total_loss
    from minidetra.map.lane_graph import LaneGraphTransform
    from minidetra.model.detra import DeTra
    from minidetra.train import batch_indices, build_optimizer, cosine_schedule

    tc = cfg.train
    num_scenes = manifest["splits"]["train"]["num_scenes"]
    torch.manual_seed(tc.seed)                               # as `train`: seed, then build the model
    model = DeTra(cfg.model)
    optimizer = build_optimizer(model, tc)
    scheduler = cosine_schedule(optimizer, tc.steps)
    lane_graph = LaneGraphTransform(cfg.model.map)
    augment = SceneAugment.for_training(WorldConfig(), tc)
    cache: dict[int, dict] = {}
    replayed = {}
    for step in range(steps):
        indices = batch_indices(step, num_scenes, tc.batch_size, tc.seed)
        for i in indices:
            if i not in cache:
                cache[i] = _training_scene(i, folder, manifest)
        # as `SceneCache.batch`: scene k of the batch of `step` is rotated with the seed (train seed, step, k)
        batch = collate_scenes([lane_graph(augment(cache[i], (tc.seed, step, k))) for k, i in enumerate(indices)])
        model.train()
        loss, terms = total_loss(model(batch), batch, cfg)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = float(torch.nn.utils.clip_grad_norm_(model.parameters(), tc.grad_clip))
        lr = optimizer.param_groups[0]["lr"]
        optimizer.step()
        scheduler.step()
        replayed[step + 1] = {"lr": lr, "grad_norm": grad_norm, **{k: float(v) for k, v in terms.items()}}
    return replayed


# ------------------------------------------------------------------------------------------------------------
# the constant-velocity cascade
# ------------------------------------------------------------------------------------------------------------
def _moving_car(speed: float, theta: float, centre=(3.0, -4.0), size=(4.4, 1.9), seed: int = 0) -> tuple:
    """LiDAR points (P, 4) of a rigid car moving at `speed` along `theta` over the sweeps -0.4 ... 0 s, plus
    ground points and a wall; and its box at t = 0."""
    rng = np.random.default_rng(seed)
    u = np.array([np.cos(theta), np.sin(theta)])
    n = np.array([-u[1], u[0]])
    # an L-shaped outline (rear and one side) as a LiDAR sees it, in the car's frame
    local = np.concatenate([np.stack([np.full(15, -size[0] / 2), np.linspace(-size[1] / 2, size[1] / 2, 15)], 1),
                            np.stack([np.linspace(-size[0] / 2, size[0] / 2, 25), np.full(25, size[1] / 2)], 1)])
    sweeps = []
    for t in (-0.4, -0.3, -0.2, -0.1, 0.0):
        c = np.asarray(centre) + speed * t * u
        xy = c + local[:, :1] * u + local[:, 1:] * n
        z = rng.uniform(0.5, 1.4, (len(xy), 1))
        sweeps.append(np.concatenate([xy, z, np.full((len(xy), 1), t)], 1))
        ground = np.concatenate([rng.uniform(-20, 20, (200, 2)), np.zeros((200, 1)), np.full((200, 1), t)], 1)
        wall = np.stack([np.full(60, 20.0), np.linspace(-20, 20, 60), np.full(60, 1.0), np.full(60, t)], 1)
        sweeps += [ground, wall]
    box = np.array([*centre, *size, theta])
    return np.concatenate(sweeps), box


@pytest.mark.parametrize("speed,theta", [(7.3, 0.4), (0.0, -1.2), (12.05, np.pi), (-2.6, 2.0)])
def test_trail_speed_is_exact_for_a_rigid_moving_car(speed, theta):
    points, box = _moving_car(speed, theta)
    assert trail_speed(points, box) == pytest.approx(speed, abs=1e-9)


def test_constant_velocity_futures_are_exact():
    points, box = _moving_car(7.3, 0.4)
    pred = cascade_prediction({"boxes": box[None], "scores": np.array([0.9])}, points, future_steps=10,
                              future_dt=0.5)
    times = 0.5 * np.arange(1, 11)
    expected = box[:2] + 7.3 * times[:, None] * np.array([np.cos(0.4), np.sin(0.4)])      # (10, 2)
    assert pred["traj"].shape == (1, 1, 10, 3) and pred["mode_probs"].tolist() == [[1.0]]
    np.testing.assert_allclose(pred["traj"][0, 0, :, :2], expected, atol=1e-9)
    np.testing.assert_allclose(pred["traj"][0, 0, :, 2], 0.4)
    # a speed of 0 keeps the box in place; an empty point cloud gives speed 0
    np.testing.assert_allclose(constant_velocity_traj(box[None], np.zeros(1), 3, 0.5)[0, 0, :, :2],
                               np.repeat(box[None, :2], 3, 0))
    assert trail_speed(np.zeros((0, 4)), box) == 0.0


def test_trail_speed_rejects_bad_shapes():
    with pytest.raises(ValueError, match="points must be"):
        trail_speed(np.zeros((5, 3)), np.zeros(5), VelocityConfig())


# ------------------------------------------------------------------------------------------------------------
# the ablation table
# ------------------------------------------------------------------------------------------------------------
def test_ablation_table_lists_every_variant():
    results = json.loads((ROOT / "results" / "ablations.json").read_text())
    names = [row["name"] for row in results["variants"]]
    assert names == list(DEFAULT_VARIANTS)
    for row in results["variants"]:
        assert set(TABLE_KEYS) <= set(row["final"]) and row["steps"] == results["steps"]
        assert set(row["val_loss"]) == {"init", "det", "for"} and row["relaxed"]["recall"] == 0.5
        assert row["changes"] == VARIANTS[row["name"]][0]
        for key in ("ap@0.3", "ap@0.5", "ap@0.7"):
            assert 0.0 <= row["final"][key] <= 1.0
    table = (ROOT / "results" / "ablations.md").read_text()
    assert all(f"| {name} |" in table for name in names)


def test_variant_configs_change_one_switch():
    """Every variant is the tiny preset with the 32 queries of the shipped grid and its one switch."""
    tiny = get_config("tiny")
    base = ablation_base()
    assert base.model == dataclasses.replace(tiny.model, num_queries=32) and base.train == tiny.train
    for name in VARIANTS:
        cfg = variant_config(name, 7)
        assert cfg.train.steps == 7 and cfg.train.seed == base.train.seed and cfg.loss == base.loss
        changed = {k for k in vars(base.model) if getattr(cfg.model, k) != getattr(base.model, k)}
        assert changed == set(VARIANTS[name][0])
    with pytest.raises(ValueError, match="unknown ablation variant"):
        variant_config("no_such_thing", 7)


# ------------------------------------------------------------------------------------------------------------
# the explorer of notebook 10, at its slider extremes
# ------------------------------------------------------------------------------------------------------------
def _fake_predictions(blocks: int, scenes: int, n: int = 5, f: int = 6, tf: int = 10) -> list:
    rng = np.random.default_rng(0)
    return [[{"boxes": np.c_[rng.uniform(-20, 20, (n, 2)), np.full((n, 1), 4.5), np.full((n, 1), 2.0),
                             rng.uniform(-3, 3, (n, 1))],
              "scores": np.linspace(0.1, 0.9, n), "traj": rng.normal(size=(n, f, tf, 3)),
              "mode_probs": np.full((n, f), 1.0 / f)} for _ in range(scenes)] for _ in range(blocks)]


def test_explorer_at_slider_extremes():
    from minidetra.data.dataset import SceneDataset
    scenes = SceneDataset(DATA, "val")
    scenes = [scenes[0], scenes[len(scenes) - 1]]
    preds = _fake_predictions(blocks=4, scenes=2)
    for scene in (0, 1):
        for block in (0, 3, -1):
            for mode in (ALL_MODES, 0, 5):
                fig = explore(scenes, preds, scene=scene, block=block, mode=mode, min_score=0.0)
                assert f"block i = {block % 4}" in fig.axes[0].get_title()
                plt.close(fig)
    shown = select_prediction(preds[0][0], mode=5, min_score=0.6)          # scores 0.1 ... 0.9: the last two
    assert shown["traj"].shape == (2, 1, 10, 3) and shown["boxes"].shape == (2, 5)
    np.testing.assert_array_equal(shown["traj"][:, 0], preds[0][0]["traj"][3:, 5])
    with pytest.raises(IndexError):
        explore(scenes, preds, scene=2)
    with pytest.raises(IndexError):
        explore(scenes, preds, block=4)
    with pytest.raises(ValueError):
        select_prediction(preds[0][0], mode=6)


# ------------------------------------------------------------------------------------------------------------
# anytime prediction
# ------------------------------------------------------------------------------------------------------------
def test_block_times_are_cumulative_and_leave_no_hooks():
    from minidetra.anytime import add_block_times, block_times
    from minidetra.checkpoint import load_model
    from minidetra.data.dataset import SceneDataset
    from minidetra.map.lane_graph import LaneGraphTransform

    model, cfg, _ = load_model(SHIPPED / "model.pt")
    dataset = SceneDataset(DATA, "val", transform=LaneGraphTransform(cfg.model.map))
    timing = block_times(model, [dataset[0], dataset[1]], warmup=0)
    times = timing["cum_time_ms"]
    assert len(times) == cfg.model.num_blocks + 1 and timing["scenes"] == 2
    assert all(0 < a <= b for a, b in zip(times, times[1:])) and times[-1] <= timing["total_ms"]
    assert all(not b._forward_hooks and not b._forward_pre_hooks for b in model.blocks)
    results = {"blocks": [{"block": i} for i in range(len(times))], "final": {"block": len(times) - 1}}
    add_block_times(results, timing)
    assert [r["cum_time_ms"] for r in results["blocks"]] == times and results["timing"]["threads"] >= 1
    with pytest.raises(ValueError, match="no scenes"):
        block_times(model, [])


def test_heading_groups_split_moving_cars_along_and_across_the_ego_axis():
    from minidetra.baselines import heading_groups
    deg = np.array([0.0, 30.0, 44.0, 46.0, 90.0, 135.0, 170.0, -100.0, -178.0])
    boxes = np.zeros((len(deg), 5))
    boxes[:, 4] = np.radians(deg)
    dynamic = np.ones(len(deg), bool)
    dynamic[0] = False                                                    # a parked car stays out of both groups
    target = {"boxes": boxes, "dynamic": dynamic, "futures": np.zeros((len(deg), 10, 3)),
              "future_valid": np.ones((len(deg), 10), bool)}
    groups = heading_groups([target])
    # folded angle to the x axis: 0, 30, 44, 46, 90, 45, 10, 80, 2 degrees
    np.testing.assert_array_equal(groups["along"][0]["dynamic"], [0, 1, 1, 0, 0, 1, 1, 0, 1])
    np.testing.assert_array_equal(groups["across"][0]["dynamic"], [0, 0, 0, 1, 1, 0, 0, 1, 0])
    assert target["dynamic"].sum() == 8                                   # the input is untouched


def test_target_checks_and_report_cells_on_hand_made_results():
    from minidetra.report import cell, rotations_table, target_checks

    def row(block, ap5, ap7, ade6, **extra):
        return {"block": block, "ap@0.5": ap5, "ap@0.7": ap7, "ade@6": ade6, "mr@6": 0.1, "ade@1": 1.0,
                "fde@1": 2.0, "mr@1": 0.3, **extra}
    blocks = [row(0, 0.96, 0.70, 8.0), row(1, 0.96, 0.74, 1.2), row(2, 0.97, 0.73, 0.9)]
    fc = {"ade@1": 1.5, "fde@1": 1.0, "mr@1": 0.5}
    results = {"blocks": blocks, "final": blocks[-1],
               "baselines": {"cv_cascade": fc, "dynamic_objects": {"blocks": blocks, "cv_cascade": fc},
                             "dynamic_by_heading": {"along": {"final": {"ade@6": 1.0}},
                                                    "across": {"final": {"ade@6": 1.6}}}}}
    turned = {"rotation_deg": 90, "final": row(2, 0.90, 0.6, 0.95)}
    got = {name: ok for name, _, ok in target_checks(results, [turned])}
    assert got["AP@0.5 >= 95 % (final block)"] and got["AP@0.7 final >= block 0 + 3 points"]
    assert got["AP@0.7 never below the block before"] is False                  # 0.74 -> 0.73
    assert got["minADE@6 better at each block than the one before"] and got["minADE@6 <= 1.0 m"]
    assert got["ADE@1 below the constant-velocity cascade (all objects)"]
    assert got["FDE@1 below the constant-velocity cascade (all objects)"] is False    # 2.0 vs 1.0
    assert got["moving cars across ego x: minADE@6 <= 1.5 x those along it"] is False  # 1.6 > 1.5
    assert got["rotated 90°: AP@0.5 within 3 points"] is False and got["rotated 90°: minADE@6 within 10 %"]
    assert cell({"ap@0.5": 0.9512, "ci": {"ap@0.5": [0.94, 0.96]}}, "ap@0.5") == "95.1 [94.0, 96.0]"
    assert cell({"ade@6": None}, "ade@6") == "n/a"
    assert "(-7.0)" in rotations_table([results, turned])                      # AP@0.5 97 -> 90: -7 points


def test_report_names_a_missing_json_in_one_line_and_keeps_the_readme(tmp_path, capsys):
    from minidetra.report import main
    readme = tmp_path / "README.md"
    text = "# r\n\n<!-- table: blocks nowhere.json -->\nold table\n<!-- end table -->\n"
    readme.write_text(text)
    assert main([str(readme)]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(readme) in err and "nowhere.json" in err
    assert readme.read_text() == text


def test_runs_table_rows_are_each_folders_json(tmp_path):
    """`runs` tables: one row per run folder, its figures read from that folder's JSON (hand-made here: two runs,
    one meeting the cross-traffic target and one not), labelled by the path without its leading ../"""
    from minidetra.report import RUN_ANGLES, render

    def run(folder, ap5, ap45, across):
        folder.mkdir(parents=True)
        row = {"block": 1, "ap@0.5": ap5, "ap@0.7": 0.7, "ade@6": 1.5, "mr@6": 0.3, "ade@1": 3.0, "fde@1": 6.0,
               "mr@1": 0.4}
        base = {"ade@1": 4.0, "fde@1": 8.0, "mr@1": 0.5}
        res = {"blocks": [{**row, "block": 0, "ade@6": 7.0}, row], "final": row,
               "baselines": {"cv_cascade": base, "dynamic_objects": {"blocks": [row], "cv_cascade": base},
                             "dynamic_by_heading": {"along": {"final": {"ade@6": 2.0}},
                                                    "across": {"final": {"ade@6": across}}}}}
        (folder / "eval_test256.json").write_text(json.dumps(res))
        for deg in RUN_ANGLES:
            turned = {"rotation_deg": deg, "final": {**row, "ap@0.5": ap45 if deg == 45 else ap5}}
            (folder / f"eval_test256_rot{deg}.json").write_text(json.dumps(turned))

    run(tmp_path / "a" / "good", 0.96, 0.95, 2.8)
    run(tmp_path / "b", 0.90, 0.80, 3.2)
    (tmp_path / "readme").mkdir()                                          # the README's own folder
    table = render("runs ../a/good ../b", tmp_path / "readme").splitlines()
    assert len(table) == 4 and table[0].startswith("| run | AP@0.5 |")
    good, bad = (line.split(" | ") for line in table[2:])
    assert good[0] == "| a/good" and good[1] == "96.0" and good[5] == "95.0" and good[6] == "1.40x"
    assert bad[0] == "| b" and bad[1] == "90.0" and bad[5] == "80.0" and bad[6] == "1.60x"
    # both miss AP@0.7's +3 points, minADE@6 <= 1 m and MR@6 <= 20 %; b also AP@0.5 >= 95 %, cross traffic (1.6x)
    # and AP@0.5 at 45° (10 points down)
    assert good[7] == "18 of 21 |" and bad[7] == "15 of 21 |"


def test_ablation_runs_are_reused_only_for_the_same_job(tmp_path, monkeypatch):
    """A variant's eval.json is reused for the same job (its data folders named relatively or absolutely); a
    folder holding another --steps stops the ablation, its files untouched, unless --replace trains it again."""
    import minidetra.ablations as ablations
    import minidetra.train as train_module

    trained = []

    def fake_train(cfg, run, data, resume=False, progress=False):
        trained.append((cfg.train.steps, cfg.train.seed))
        (Path(run) / "last.pt").write_bytes(b"weights")
        (Path(run) / "log.jsonl").write_text(json.dumps({"elapsed_s": 2.0, "total": 1.0}) + "\n")
        return [{"total": 1.0}]

    monkeypatch.setattr(train_module, "train", fake_train)
    monkeypatch.setattr(ablations, "evaluate_variant", lambda ckpt, data, split: {"final": {"ap@0.5": 0.5}})
    job = lambda steps, seed: ("full", steps, str(tmp_path), "data_tiny", "data_tiny", 1, False, seed, "val")
    first = ablations.run_variant(job(5, 0))
    assert ablations.run_variant(job(5, 0)) == first and trained == [(5, 0)]     # same job: reused
    monkeypatch.chdir(ROOT)
    absolute = ("full", 5, str(tmp_path), str(DATA), str(DATA), 1, False, 0, "val")
    assert ablations.run_variant(absolute) == first and trained == [(5, 0)]      # the same folders, named apart
    done = tmp_path / "full" / "seed0" / "eval.json"
    before = done.read_bytes()
    monkeypatch.setattr(ablations, "format_markdown", lambda results: "")
    with pytest.raises(UsageError, match=r"full/seed0 holds a finished run of another job \(steps 5, not 7;"):
        ablations.run_variant(job(7, 0))                                          # another budget: refused ...
    with pytest.raises(UsageError, match="--replace"):
        ablations.run_ablations(tmp_path, 7, ("full",), jobs=1, data="data_tiny", seeds=(0,))
    assert done.read_bytes() == before and trained == [(5, 0)]                    # ... and nothing lost
    (tmp_path / "full" / "seed0" / "notes.txt").write_text("mine")
    with pytest.raises(UsageError, match="notes.txt was not written by ablate"):    # --replace deletes only ours
        ablations.run_ablations(tmp_path, 7, ("full",), jobs=1, data="data_tiny", seeds=(0,), replace=True)
    assert done.read_bytes() == before
    (tmp_path / "full" / "seed0" / "notes.txt").unlink()
    ablations.run_ablations(tmp_path, 7, ("full",), jobs=1, data="data_tiny", seeds=(0,), replace=True)
    ablations.run_variant(job(5, 1))                                              # another seed: its own run
    assert trained == [(5, 0), (7, 0), (5, 1)]
    assert json.loads(done.read_text())["steps"] == 7
    assert not list(tmp_path.glob("full/seed*/*.pt"))                             # weights removed by default
    partial = ablations.run_ablations(tmp_path, 7, ("full",), jobs=1, seeds=(0, 1), collect=True)
    assert trained == [(5, 0), (7, 0), (5, 1)]                                    # --collect trains nothing
    assert [row["seed"] for row in partial["variants"]] == [0] and partial["missing"] == ["full seed 1"]


def test_an_interrupted_ablation_run_resumes_exactly(tmp_path, monkeypatch):
    """A variant run stopped half-way (Ctrl-C, the end of a session) continues from its last checkpoint when the
    same job is run again, and logs the losses of an uninterrupted run; a run of another job starts afresh."""
    import minidetra.ablations as ablations
    import minidetra.train as train_module

    real_train, calls = train_module.train, []

    def stop_once(cfg, run, data, resume=False, progress=False):
        calls.append(resume)
        if len(calls) == 1:                              # the first call is interrupted after 2 of 4 steps
            real_train(cfg, run, data, resume=resume, stop_after=2, progress=False)
            raise train_module.TrainingInterrupted("interrupted at step 2")
        return real_train(cfg, run, data, resume=resume, progress=False)

    monkeypatch.setattr(train_module, "train", stop_once)
    monkeypatch.setattr(ablations, "evaluate_variant", lambda ckpt, data, split: {"final": {"ap@0.5": 0.5}})
    job = lambda out: ("one_block", 4, str(out), "data_tiny", "data_tiny", 2, False, 0, "val")
    with pytest.raises(train_module.TrainingInterrupted):
        ablations.run_variant(job(tmp_path / "a"))
    assert (tmp_path / "a" / "one_block" / "seed0" / "last.pt").is_file()
    other = ("one_block", 6, str(tmp_path / "a"), "data_tiny", "data_tiny", 2, False, 0, "val")
    with pytest.raises(UsageError, match=r"holds a half-done run of another job \(steps 4, not 6"):
        ablations.run_variant(other)                                              # its checkpoints are kept
    row = ablations.run_variant(job(tmp_path / "a"))
    assert calls == [False, True] and row["resumed"] is True
    monkeypatch.setattr(train_module, "train", real_train)
    whole = ablations.run_variant(job(tmp_path / "b"))                            # uninterrupted
    logs = [[json.loads(line) for line in (tmp_path / d / "one_block" / "seed0" / "log.jsonl").read_text().splitlines()]
            for d in ("a", "b")]
    assert [r["step"] for r in logs[0]] == [2, 4] and [r["step"] for r in logs[1]] == [4]   # log at the end
    assert logs[0][-1]["total"] == logs[1][-1]["total"]
    assert row["final_loss"] == whole["final_loss"] and whole["resumed"] is False
    assert ablations.logged_seconds([{"elapsed_s": 1.0}, {"elapsed_s": 3.0}, {"elapsed_s": 0.5},
                                     {"elapsed_s": 2.0}]) == 5.0


def test_ablation_order_runs_the_noise_floor_first(tmp_path, monkeypatch):
    """The full model's seeds first, then the other variants seed by seed, each with the first K seeds."""
    import minidetra.ablations as ablations

    order = []

    def fake_run(job):
        order.append((job[0], job[7]))
        return {"name": job[0], "seed": job[7], "paper_row": "", "train_s": 0.0, "final": {"ap@0.5": 0.5}}

    monkeypatch.setattr(ablations, "run_variant", fake_run)
    monkeypatch.setattr(ablations, "format_markdown", lambda results: "")
    ablations.run_ablations(tmp_path, 3, ("full", "no_refine", "one_block"), jobs=1, seeds=(0, 1, 2),
                            variant_seeds=2)
    assert order == [("full", 0), ("full", 1), ("full", 2), ("no_refine", 0), ("one_block", 0),
                     ("no_refine", 1), ("one_block", 1)]
    from minidetra.ablations import job_key, same_job
    key = job_key(("full", 3, str(tmp_path), "data_tiny", "data_tiny", 2, False, 0, "val"))
    older = json.loads(json.dumps(key))
    del older["config"]["train"]["grad_clip"]                  # a record from before a field was added
    assert same_job(older, key) and same_job(key, key)
    assert not same_job({**key, "steps": 4}, key) and not same_job(None, key)
    older["config"]["train"]["no_such_field"] = 1              # a field this version does not know
    assert not same_job(older, key)
    with pytest.raises(ValueError, match="variant_seeds"):
        ablations.run_ablations(tmp_path, 3, ("full",), jobs=1, seeds=(0,), variant_seeds=2)


def test_ablation_table_counts_the_training_of_reused_runs(tmp_path, monkeypatch):
    """A rerun that reuses finished runs (an ablation trained over several sittings) still reports the training of
    every run in the table, not only how long the last sitting took (it used to write that as 'min of training')."""
    import minidetra.ablations as ablations

    seconds = {0: 600.0, 1: 900.0}                       # as if trained in earlier sittings: run_variant reuses them
    monkeypatch.setattr(ablations, "run_variant", lambda job: {
        "name": job[0], "seed": job[7], "paper_row": "DeTra", "train_s": seconds[job[7]], "final": {"ap@0.5": 0.5}})
    monkeypatch.setattr(ablations, "format_markdown", lambda results: "")
    results = ablations.run_ablations(tmp_path, 3, ("full",), jobs=1, seeds=(0, 1))
    assert results["train_s"] == 1500.0 and results["wall_s"] < 60
    assert ablations.training_minutes(results) == "25 min of training in all, 2 runs"
    assert ablations.training_minutes({"wall_s": 120.0}) == "2 min of training"    # a table from before train_s


def test_multi_seed_table_gives_mean_spread_and_marks_only_differences_beyond_the_noise():
    from minidetra.ablations import format_markdown, resolved, summarize

    def row(name, seed, ap, ade):
        final = {k: 0.5 for k in TABLE_KEYS} | {"ap@0.5": ap, "ade@6": ade}
        return {"name": name, "seed": seed, "paper_row": "V", "final": final,
                "relaxed": {"recall": 0.5, "mr@6": 0.1, "ade@1": 1.0, "ade@6": 1.0, "fde@6": 1.0},
                "val_loss": {"init": 1.0, "det": 1.0, "for": 1.0}}

    rows = [row("full", 0, 0.80, 1.0), row("full", 1, 0.84, 1.2), row("full", 2, 0.82, None),
            row("no_refine", 0, 0.70, 1.1), row("no_refine", 1, 0.72, 1.3),      # AP range below full's
            row("one_block", 0, 0.79, 1.0), row("one_block", 1, 0.81, 1.0)]      # overlaps full's range
    summary = summarize(rows)
    assert summary["full"]["seeds"] == [0, 1, 2] and summary["full"]["ade@6"] is None   # one seed has no value
    assert summary["full"]["ap@0.5"]["mean"] == pytest.approx(0.82)
    assert summary["full"]["ap@0.5"]["half_range"] == pytest.approx(0.02)
    assert resolved(summary["no_refine"]["ap@0.5"], summary["full"]["ap@0.5"])
    assert not resolved(summary["one_block"]["ap@0.5"], summary["full"]["ap@0.5"])
    assert not resolved({"values": [0.1]}, {"values": [0.9, 0.95]})            # one seed: no noise estimate
    table = format_markdown({"steps": 9, "seed": 0, "seeds": [0, 1, 2], "data": "d", "val_data": "v",
                             "split": "test", "batch_size": 4, "command": "c", "wall_s": 60, "variants": rows})
    line = {cells.split(" | ")[0].strip("| "): cells for cells in table.splitlines() if cells.startswith("| ")}
    assert "| 82.0 ± 2.0 |" in line["full"] and "| 71.0 ± 1.0 * |" in line["no_refine"]
    assert "| 80.0 ± 1.0 |" in line["one_block"] and "*" not in line["one_block"]
    assert "| full (seed 2) |" in table                                         # and a row per run


def test_runs_of_todays_ablation_grid_are_reused_by_its_command():
    """results/ablate1500_v2 (its README): every finished run there is a run of today's preset that the grid's
    command would reuse instead of training it again, and its log ran the whole 1500 steps."""
    from minidetra.ablations import finished_row

    store = ROOT / "results" / "ablate1500_v2"
    runs = sorted(store.glob("*/seed*/eval.json"))
    assert runs
    for done in runs:
        name, seed = done.parent.parent.name, int(done.parent.name.removeprefix("seed"))
        job = (name, 1500, str(store), "runs/data_train2048", "runs/data_eval256", 1, False, seed, "test")
        row = finished_row(job)                                                  # today's preset's job
        assert row is not None, done
        log = [json.loads(line) for line in (done.parent / "log.jsonl").read_text().splitlines()]
        assert log[-1]["step"] == 1500 and row["final_loss"] == log[-1]["total"], done
        forecast = [row["final"][k] for k in ("mr@1", "mr@6", "ade@1", "ade@6", "fde@1", "fde@6", "bfde@6")]
        assert all(v is None for v in forecast) or None not in forecast, done   # all n/a, or all measured
        if name == "full":                                                      # the full model reaches 80 %
            assert None not in forecast, done                                   # recall (a weak variant, such
                                                                                # as grid_init, need not)
    from minidetra.ablations import format_markdown                            # its table (--collect)
    table = json.loads((store / "results.json").read_text())                   # is of exactly these runs
    assert sorted((r["name"], r["seed"]) for r in table["variants"]) == sorted(
        (d.parent.parent.name, int(d.parent.name.removeprefix("seed"))) for d in runs)
    assert (store / "results.md").read_text() == format_markdown(table)


def test_long_ablation_state_is_what_its_command_collects():
    """results/ablations_1500.json (`ablate ... --collect`): every row was made for the job its command names,
    rows and missing runs together are that command's work in its order, and the markdown is the JSON's."""
    from minidetra.ablations import format_markdown, job_key, same_job, summarize

    results = json.loads((ROOT / "results" / "ablations_1500.json").read_text())
    seeds, k = results["seeds"], results["variant_seeds"]
    work = [("full", s) for s in seeds] + [(n, s) for s in seeds[:k] for n in DEFAULT_VARIANTS if n != "full"]
    finished = [(row["name"], row["seed"]) for row in results["variants"]]
    missing = [tuple(m.rsplit(" seed ", 1)) for m in results["missing"]]
    assert sorted(finished + [(n, int(s)) for n, s in missing]) == sorted(work)
    assert finished == [job for job in work if job in finished]                   # the command's order
    # The table was trained before L_init got its L1 term (LossConfig.init_l1, minidetra/losses/init_loss.py),
    # before the quarter turns of the augmentation (TrainConfig.augment_quarter) and before the header's direction
    # branch (ModelConfig.direction_head): its rows are the jobs of the tiny preset of then, and so not jobs of
    # today's preset (notebook 11 says so). A run without the branch ignores init_direction, and the rows hold its
    # default.
    tiny = ablation_base()
    before = dataclasses.replace(tiny, model=dataclasses.replace(tiny.model, direction_head=False),
                                 loss=dataclasses.replace(tiny.loss, init_l1=0.0, init_direction=1.0),
                                 train=dataclasses.replace(tiny.train, augment_quarter=0.0))
    assert tiny.loss.init_l1 > 0 and tiny.train.augment_quarter > 0 and tiny.model.direction_head
    for row in results["variants"]:
        job = (row["name"], results["steps"], "unused", results["data"], results["val_data"], 2, False,
               row["seed"], results["split"])
        then = {**job_key(job), "config": to_dict(variant_config(row["name"], results["steps"], base=before,
                                                                 seed=row["seed"]))}
        assert same_job(row["job"], then), row["name"]
        assert not same_job(row["job"], job_key(job)), row["name"]
    assert json.loads(json.dumps(summarize(results["variants"]))) == results["summary"]
    assert (ROOT / "results" / "ablations_1500.md").read_text() == format_markdown(results)
