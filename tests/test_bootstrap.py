"""Tests of the scene bootstrap: per-scene statistics against the pooled metric functions, resamples against
duplicated scene lists (brute force), and the intervals' shape, width and JSON contract."""
import json

import numpy as np
import pytest

from minidetra.baselines import evaluate_baselines
from minidetra.metrics import (RESULT_KEYS, detection_ap, evaluate_blocks, format_table, forecasting_metrics,
                               occupancy_ap, traj_ap)
from minidetra.metrics.bootstrap import percentile_intervals, resample_weights, weights_from_indices
from minidetra.metrics.detection import (average_precision, first_reaching, interpolated_ap, max_f1_index,
                                         max_f1_threshold, operating_threshold, pr_curve)
from minidetra.metrics.evaluate import MetricsConfig, evaluate_split
from minidetra.metrics.forecasting import METRIC_KEYS
from minidetra.metrics.ranking import rank_items, weighted_curves
from minidetra.metrics.statistics import forecasting_samples, metric_samples, split_statistics
from test_metrics import TF, make_target

METRICS = RESULT_KEYS[1:]
LOW_RECALL = MetricsConfig(target_recall=0.5)      # the forecasting metrics are defined on most small splits


# ------------------------------------------------------------------------------------------------ helpers
def random_split(seed: int, scenes: int = 5, modes: int = 6) -> tuple[list, list]:
    """Scenes of 0-6 vehicles (some without a future, some static), each detected with probability 0.85, plus
    duplicates and far false positives; scores rounded so that they tie, sometimes uniform mode probabilities
    (tied trajectory scores)."""
    rng = np.random.default_rng(seed)
    preds, tgts = [], []
    for _ in range(scenes):
        m = int(rng.integers(0, 7))
        boxes = np.c_[-24 + 8 * np.arange(m), rng.uniform(-20, 20, m), rng.uniform(3.5, 5.5, m),
                      rng.uniform(1.7, 2.2, m), rng.uniform(-np.pi, np.pi, m)]
        valid = np.arange(TF)[None] < rng.integers(0, TF + 1, m)[:, None]
        tgt = make_target(boxes, rng.uniform(0, 12, m) * (rng.random(m) < 0.6), valid=valid)
        src = np.r_[np.nonzero(rng.random(m) < 0.85)[0], rng.integers(0, m, int(rng.integers(0, 3)) if m else 0)]
        num_fp = int(rng.integers(0, 3))
        det = np.r_[boxes[src] + np.c_[rng.normal(0, 0.3, (len(src), 2)), np.zeros((len(src), 3))],
                    np.tile([60.0, 60.0, 4.0, 2.0, 0.0], (num_fp, 1))]             # (n, 5), false positives last
        future = np.r_[tgt["futures"][src], np.zeros((num_fp, TF, 3))]
        n = len(det)
        traj = future[:, None] + rng.normal(0, 1.5, (n, modes, TF, 3)) * [1, 1, 0.1]
        probs = np.full((n, modes), 1 / modes) if rng.random() < 0.3 else rng.dirichlet(np.ones(modes), n)
        preds.append({"boxes": det, "scores": np.round(rng.random(n), 1), "traj": traj, "mode_probs": probs})
        tgts.append(tgt)
    return preds, tgts


def pooled_metrics(preds: list, tgts: list, cfg: MetricsConfig) -> dict:
    """Every metric from the pooled functions, scene lists taken as they are (the reference)."""
    out = {f"ap@{t:g}": detection_ap(preds, tgts, t)[0] for t in cfg.ap_ious}
    out["occ_ap"] = occupancy_ap(preds, tgts, cfg.roi_half, cfg.occ_cell, cfg.occ_thresholds)["occ_ap"]
    out["traj_ap"] = traj_ap(preds, tgts, cfg.traj_ious, cfg.traj_horizons, cfg.future_dt, cfg.sweep_dt)["traj_ap"]
    fc = forecasting_metrics(preds, tgts, cfg.forecast_iou, cfg.target_recall, cfg.miss_threshold)
    return {**out, **{k: fc[k] for k in METRIC_KEYS}}


def assert_same(values: dict, reference: dict, rel: float = 0.0) -> None:
    for key, ref in reference.items():
        got = values[key]
        if ref is None:
            assert got is None or np.isnan(got), key
        else:
            assert got == pytest.approx(ref, rel=rel, abs=rel), key


# ------------------------------------------------------------------------------------------------ (1) point estimate
@pytest.mark.parametrize("cfg", [MetricsConfig(), LOW_RECALL])
def test_statistics_reproduce_the_pooled_metrics_exactly(cfg):
    defined = 0
    for seed in range(6):
        preds, tgts = random_split(seed, scenes=3 + seed)
        reference = pooled_metrics(preds, tgts, cfg)
        assert_same(evaluate_split(preds, tgts, cfg), reference)               # bit for bit
        defined += reference["ade@6"] is not None
        fc = forecasting_metrics(preds, tgts, cfg.forecast_iou, cfg.target_recall)
        buckets = forecasting_samples(split_statistics(preds, tgts, cfg), np.ones((1, len(tgts))))
        for name in ("static", "dynamic"):
            assert_same({k: v[0] for k, v in buckets[name].items()},
                        {**(fc.get("by_bucket") or {}).get(name, dict.fromkeys(METRIC_KEYS)),
                         "num_objects": fc["num_objects"][name]})
    assert cfg.target_recall == 0.8 or defined >= 3                            # the forecasting path ran


def test_weighted_curves_equal_pr_curve_of_repeated_items():
    """Weights 0, 1, 2, 3 per scene, tied scores: AP and both thresholds equal those of the repeated item list."""
    rng = np.random.default_rng(0)
    for _ in range(40):
        s, n = int(rng.integers(1, 6)), int(rng.integers(0, 30))
        scene, score, tp = rng.integers(0, s, n), np.round(rng.random(n), 1), rng.random(n) < 0.4
        num_gt = rng.integers(0, 5, s) + np.bincount(scene[tp], minlength=s)
        w = rng.integers(0, 4, (3, s)).astype(float)
        precision, recall, total_gt = weighted_curves(rank_items(score, tp, scene, num_gt), w)
        points = np.sort(score[tp])[::-1]
        for r in range(len(w)):
            reps = w[r, scene].astype(int)
            curve = pr_curve(np.repeat(score, reps), np.repeat(tp, reps), int(w[r] @ num_gt))
            ap = average_precision(curve)
            assert (ap is None) == (total_gt[r] == 0)
            if ap is not None:
                assert float(interpolated_ap(precision[r], recall[r])) == ap
                if tp[reps > 0].any():                         # F1 > 0 somewhere (else any threshold keeps no TP)
                    assert points[int(max_f1_index(precision[r], recall[r]))] == max_f1_threshold(curve)
            for target in (0.3, 0.8):
                j = int(first_reaching(recall[r], target))
                assert (points[j] if j >= 0 else None) == operating_threshold(curve, target)


# ------------------------------------------------------------------------------------------------ (2) brute force
def test_resamples_equal_the_duplicated_scene_lists():
    preds, tgts = random_split(11, scenes=5)
    stats = split_statistics(preds, tgts, LOW_RECALL)
    draws = np.array([[0, 0, 2, 3, 3], [4, 4, 4, 1, 0], [1, 2, 3, 4, 0], [2, 2, 2, 2, 2], [3, 0, 3, 1, 3]])
    samples = metric_samples(stats, weights_from_indices(draws, len(tgts)))
    defined = 0
    for r, idx in enumerate(draws):
        reference = pooled_metrics([preds[i] for i in idx], [tgts[i] for i in idx], LOW_RECALL)
        assert_same({k: v[r] for k, v in samples.items()}, reference, rel=1e-12)
        defined += sum(v is not None for v in reference.values())
    assert defined >= 40                                                         # most metrics were compared


def test_a_duplicated_scene_brings_new_ground_truths_to_traj_ap():
    """Soft mAP ignores a second hit of one ground truth; a scene drawn twice is two sets of ground truths."""
    tgt = make_target([[0, 0, 4.5, 2, 0.0]], 8.0)
    traj = np.repeat(tgt["futures"][:, None], 2, axis=1)                          # two modes, both hit
    pred = {"boxes": tgt["boxes"], "scores": np.array([0.9]), "traj": traj, "mode_probs": np.array([[0.6, 0.4]])}
    stats = split_statistics([pred], [tgt], MetricsConfig())
    twice = metric_samples(stats, np.array([[2.0]]))["traj_ap"][0]
    assert twice == pytest.approx(traj_ap([pred, pred], [tgt, tgt])["traj_ap"]) == pytest.approx(1.0)


# ------------------------------------------------------------------------------------------------ (3), (4) intervals
def test_identical_scenes_give_zero_width_intervals():
    preds, tgts = random_split(2, scenes=10)
    s = next(i for i, (p, t) in enumerate(zip(preds, tgts)) if len(p["scores"]) and len(t["boxes"]) >= 3)
    results = evaluate_blocks([[preds[s]] * 8], [tgts[s]] * 8, LOW_RECALL, bootstrap=30)
    row = results["final"]
    for key in METRICS:
        if row[key] is None:
            assert row["ci"][key] is None
        else:
            lo, hi = row["ci"][key]
            assert lo == pytest.approx(row[key], abs=1e-12) and hi == pytest.approx(row[key], abs=1e-12), key


def test_intervals_contain_the_point_and_follow_the_seed():
    preds, tgts = random_split(5, scenes=16)
    first = evaluate_blocks([preds], tgts, LOW_RECALL, bootstrap=200, seed=3)["final"]
    again = evaluate_blocks([preds], tgts, LOW_RECALL, bootstrap=200, seed=3)["final"]
    other = evaluate_blocks([preds], tgts, LOW_RECALL, bootstrap=200, seed=4)["final"]
    assert first == again and first["ci"] != other["ci"]
    checked = 0
    for key in METRICS:
        if first["ci"][key] is not None:
            lo, hi = first["ci"][key]
            assert lo <= first[key] + 1e-12 and first[key] <= hi + 1e-12, key
            checked += 1
    assert checked >= 8
    assert all(first["ci"][k][0] < first["ci"][k][1] for k in ("ap@0.3", "ap@0.5", "occ_ap", "traj_ap", "ade@6"))


def test_weights_and_percentiles():
    w = resample_weights(7, 50, seed=1)
    assert w.shape == (50, 7) and (w.sum(axis=1) == 7).all() and (w == resample_weights(7, 50, seed=1)).all()
    np.testing.assert_array_equal(weights_from_indices([[0, 0, 3]], 4), [[2, 0, 0, 1]])
    ci = percentile_intervals({"a": np.arange(1001.0), "b": np.array([1.0, np.nan]), "c": np.ones(3)},
                              {"a": 500.0, "b": 1.0, "c": None})
    assert ci["a"] == pytest.approx([25.0, 975.0]) and ci["b"] is None and ci["c"] is None


# ------------------------------------------------------------------------------------------------ (5) JSON and table
def test_json_keeps_every_old_key_and_adds_ci():
    preds, tgts = random_split(7, scenes=6)
    blocks = [preds, random_split(8, scenes=6)[0]]
    plain = evaluate_blocks(blocks, tgts, LOW_RECALL)
    boot = evaluate_blocks(blocks, tgts, LOW_RECALL, bootstrap=25, seed=2)
    json.loads(json.dumps(boot))                                                  # plain JSON types
    assert boot["bootstrap"] == {"resamples": 25, "seed": 2, "scenes": 6} and "bootstrap" not in plain
    for old, new in zip(plain["blocks"] + [plain["final"]], boot["blocks"] + [boot["final"]]):
        assert tuple(new) == RESULT_KEYS + ("ci",) and {k: new[k] for k in RESULT_KEYS} == old
        assert tuple(new["ci"]) == METRICS
        assert all(v is None or (len(v) == 2 and v[0] <= v[1]) for v in new["ci"].values())
    assert boot["final"] == boot["blocks"][-1]
    table = format_table(boot)
    assert "±" in table and len(table.splitlines()) == len(format_table(plain).splitlines()) + 1
    assert "±" not in format_table(plain)


def test_baseline_rows_get_intervals_paired_with_the_blocks():
    preds, tgts = random_split(9, scenes=6)
    results = evaluate_blocks([preds], tgts, bootstrap=20, seed=5)
    base = evaluate_baselines([preds], tgts, [np.zeros((0, 4))] * len(tgts), bootstrap=20, seed=5)
    assert base["header_static"] == {k: v for k, v in results["blocks"][0].items() if k != "block"}   # same draws
    for row in (base["header_static"], base["cv_cascade"]):
        assert tuple(row["ci"]) == METRICS
    for row in (base["dynamic_objects"]["header_static"], base["dynamic_objects"]["cv_cascade"],
                *base["dynamic_objects"]["blocks"]):
        assert tuple(row["ci"]) == METRIC_KEYS and "num_objects" in row
    plain = evaluate_baselines([preds], tgts, [np.zeros((0, 4))] * len(tgts))
    strip = lambda r: {k: v for k, v in r.items() if k != "ci"}  # noqa: E731
    assert strip(base["cv_cascade"]) == plain["cv_cascade"]
    assert strip(base["dynamic_objects"]["blocks"][0]) == plain["dynamic_objects"]["blocks"][0]
