"""Focused tests that grade one classroom assignment each (see minidetra/assignments/registry.py).

A grading test must pass or fail on its own assignment's code only. The Hungarian matcher and the forecasting
loss call the rotated IoU (another assignment), so their tests here replace it with an independent oracle,
shapely polygons (`independent_iou`); `python -m minidetra.assignments audit` checks that no grading test runs
another assignment's solution region.
"""
import math

import numpy as np
import pytest
import torch
from shapely.geometry import Polygon

import minidetra.geometry as geometry
import minidetra.losses.forecasting as forecasting
import minidetra.losses.matcher as matcher
from minidetra.geometry import box_corners
from minidetra.lidar import ms_deform_sample
from minidetra.losses import HungarianMatcher, forecasting_loss
from minidetra.metrics import forecasting_metrics
from test_losses import config, forecasting_case
from test_matcher import brute_force, naive_cost, random_boxes
from test_metrics import make_target


# ---------------------------------------------------------------------------------------------- oracles
def shapely_iou_giou(a: torch.Tensor, b: torch.Tensor) -> tuple[float, float]:
    pa, pb = (Polygon(box_corners(x.detach().double()).numpy()) for x in (a, b))
    inter, union = pa.intersection(pb).area, pa.union(pb).area
    hull = pa.union(pb).convex_hull.area
    return inter / union, inter / union - (hull - union) / hull


def _elementwise(index: int):
    def overlap(a, b):
        a, b = torch.broadcast_tensors(a, b)
        flat = [shapely_iou_giou(x, y)[index] for x, y in zip(a.reshape(-1, 5), b.reshape(-1, 5))]
        return torch.tensor(flat, dtype=a.dtype).reshape(a.shape[:-1])
    return overlap


def _pairwise(index: int):
    def overlap(a, b):
        return _elementwise(index)(a[:, None], b[None, :])
    return overlap


@pytest.fixture
def independent_iou(monkeypatch):
    """Rotated IoU / gIoU from shapely wherever the losses (or minidetra.geometry) would compute them."""
    for module in (geometry, matcher, forecasting):
        for name, fn in (("rotated_iou", _elementwise(0)), ("rotated_giou", _elementwise(1)),
                         ("pairwise_rotated_iou", _pairwise(0)), ("pairwise_rotated_giou", _pairwise(1))):
            if hasattr(module, name):
                monkeypatch.setattr(module, name, fn)


# ---------------------------------------------------------------------------------------------- deformable sampling
def cell_centres(H: int, W: int) -> torch.Tensor:
    """(H*W, 2) grid_sample coordinates (u, v) of the cell centres, row-major."""
    rows, cols = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64),
                                indexing="ij")
    return torch.stack([(2 * cols + 1) / W - 1, (2 * rows + 1) / H - 1], -1).reshape(-1, 2)


@pytest.mark.assignment("deformable_sampling")
def test_ms_deform_sample_reads_cell_centres_and_zeros_outside():
    """Two levels, two heads, one point per level. Query q samples cell q of level 0 and, on level 1, either a
    cell centre or a point far outside; weights 1 and 0.5. The output is the sum of those cells' values (zero
    outside), head by head, concatenated head-major."""
    gen = torch.Generator().manual_seed(0)
    shapes, heads, dh = [(3, 4), (2, 2)], 2, 3
    values = torch.randn(1, 12 + 4, heads, dh, generator=gen, dtype=torch.float64)
    Q = 12
    loc = torch.zeros(1, Q, heads, 2, 1, 2, dtype=torch.float64)
    loc[0, :, :, 0, 0] = cell_centres(3, 4)[:, None]                       # level 0: cell q
    centres1 = cell_centres(2, 2)
    level1_cell = torch.arange(Q) % 4
    loc[0, :, :, 1, 0] = centres1[level1_cell][:, None]                    # level 1: cell q mod 4 ...
    outside = torch.arange(Q) >= 8
    loc[0, outside, :, 1, 0] = torch.tensor([3.0, -2.5], dtype=torch.float64)   # ... or far outside
    weights = torch.ones(1, Q, heads, 2, 1, dtype=torch.float64)
    weights[..., 1, 0] = 0.5
    out = ms_deform_sample(values, shapes, loc, weights)
    assert out.shape == (1, Q, heads * dh)
    for q in range(Q):
        for h in range(heads):
            expected = values[0, q, h] + (0.0 if outside[q] else 0.5 * values[0, 12 + level1_cell[q], h])
            torch.testing.assert_close(out[0, q, h * dh:(h + 1) * dh], expected)


@pytest.mark.assignment("deformable_sampling")
def test_ms_deform_sample_gradients_match_finite_differences():
    gen = torch.Generator().manual_seed(1)
    shapes = [(3, 4), (2, 3)]
    values = torch.randn(2, 18, 2, 2, generator=gen, dtype=torch.float64).requires_grad_(True)
    # locations inside the maps, away from cell centres (where bilinear interpolation has kinks)
    loc = (torch.rand(2, 3, 2, 2, 2, 2, generator=gen, dtype=torch.float64) * 1.6 - 0.8).requires_grad_(True)
    weights = torch.rand(2, 3, 2, 2, 2, generator=gen, dtype=torch.float64).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda v, l, w: ms_deform_sample(v, shapes, l, w), (values, loc, weights))


# ---------------------------------------------------------------------------------------------- matching
@pytest.mark.assignment("hungarian_matching")
def test_matching_cost_matches_a_naive_loop(independent_iou):
    gen = torch.Generator().manual_seed(0)
    m = HungarianMatcher(cost_class=0.7, cost_l1=0.3, cost_giou=1.4, focal_alpha=0.25, focal_gamma=2.0)
    boxes, gt = random_boxes(5, gen), random_boxes(3, gen)
    logits = torch.randn(5, generator=gen, dtype=torch.float64)
    cost = m.cost_matrix(boxes, logits, gt)
    assert cost.shape == (5, 3)
    np.testing.assert_allclose(cost.numpy(), naive_cost(m, boxes, logits, gt), atol=1e-9)


@pytest.mark.assignment("hungarian_matching")
@pytest.mark.parametrize("n, m", [(1, 1), (4, 4), (2, 5), (5, 2)])
def test_matching_equals_brute_force(independent_iou, n, m):
    gen = torch.Generator().manual_seed(10 * n + m)
    match = HungarianMatcher()
    for _ in range(3):
        boxes, gt = random_boxes(n, gen)[None], random_boxes(m, gen)[None]
        logits = torch.randn(1, n, generator=gen, dtype=torch.float64)
        (pred_idx, gt_idx), = match(boxes, logits, gt, torch.ones(1, m, dtype=torch.bool))
        assert pred_idx.dtype == gt_idx.dtype == torch.long
        best, pairs = brute_force(naive_cost(match, boxes[0], logits[0], gt[0]))
        assert sorted(zip(pred_idx.tolist(), gt_idx.tolist())) == pairs
        assert pred_idx.tolist() == sorted(pred_idx.tolist())


@pytest.mark.assignment("hungarian_matching")
def test_matching_recovers_a_permutation(independent_iou):
    gen = torch.Generator().manual_seed(3)
    gt = random_boxes(5, gen, spread=15.0)[None]                           # well separated
    perm = torch.tensor([3, 0, 4, 1, 2])
    (pred_idx, gt_idx), = HungarianMatcher()(gt[:, perm], torch.zeros(1, 5, dtype=torch.float64), gt,
                                             torch.ones(1, 5, dtype=torch.bool))
    assert pred_idx.tolist() == [0, 1, 2, 3, 4] and gt_idx.tolist() == perm.tolist()


@pytest.mark.assignment("hungarian_matching")
def test_matching_with_padding_and_empty_scenes(independent_iou):
    gen = torch.Generator().manual_seed(4)
    B, N, M = 3, 6, 4
    boxes, gt = random_boxes(B * N, gen).reshape(B, N, 5), random_boxes(B * M, gen).reshape(B, M, 5)
    logits = torch.randn(B, N, generator=gen, dtype=torch.float64)
    gt_valid = torch.tensor([[True, False, True, True], [False] * 4, [True, True, False, False]])
    pred_valid = torch.tensor([[True, True, False, True, False, True], [True] * 6, [False] * 6])
    match = HungarianMatcher()
    matches = match(boxes, logits, gt, gt_valid, pred_valid)
    assert len(matches) == B
    pv, gv = pred_valid[0].nonzero().squeeze(1), gt_valid[0].nonzero().squeeze(1)
    _, pairs = brute_force(naive_cost(match, boxes[0, pv], logits[0, pv], gt[0, gv]))
    expected = sorted((int(pv[i]), int(gv[j])) for i, j in pairs)          # indices into the padded axes
    assert sorted(zip(matches[0][0].tolist(), matches[0][1].tolist())) == expected
    assert len(matches[1][0]) == len(matches[1][1]) == 0                   # no objects
    assert len(matches[2][0]) == len(matches[2][1]) == 0                   # no valid predictions


# ---------------------------------------------------------------------------------------------- WTA loss
@pytest.mark.assignment("wta_loss")
def test_wta_supervises_only_the_closest_mode(independent_iou):
    block, batch, matches = forecasting_case()
    out = forecasting_loss(block, batch, matches, config())
    mu, target = block["traj"][0, 0, 1, :, :2], batch["futures"][0, 0, :, :2]    # mode 1 is 0.2 m off: it wins
    nll = -torch.distributions.Laplace(mu, block["scale"][0, 0, 1]).log_prob(target).sum(-1).mean()
    torch.testing.assert_close(out["nll"], nll)
    torch.testing.assert_close(out["cls"], -torch.log_softmax(block["mode_logits"][0, 0], -1)[1])
    torch.testing.assert_close(out["loss"], out["nll"] + out["cls"])
    assert float(out["num_tp"]) == 1
    out["loss"].backward()
    grad = block["traj"].grad[0, 0, ..., :2].abs().sum((-1, -2))           # (F,)
    assert grad[1] > 0 and grad[0] == 0 and grad[2] == 0                   # only the winner learns
    assert (block["scale"].grad[0, 0, [0, 2]] == 0).all()


@pytest.mark.assignment("wta_loss")
def test_wta_ignores_invalid_steps_and_non_tp_detections(independent_iou):
    block, batch, matches = forecasting_case()
    batch["future_valid"][0, 0, 2:] = False
    batch["futures"][0, 0, 2:] = float("nan")                              # unknown steps hold garbage
    out = forecasting_loss(block, batch, matches, config())
    mu, target = block["traj"][0, 0, 1, :2, :2], batch["futures"][0, 0, :2, :2]
    nll = -torch.distributions.Laplace(mu, block["scale"][0, 0, 1, :2]).log_prob(target).sum(-1).mean()
    torch.testing.assert_close(out["nll"], nll)
    far = dict(block, boxes=batch["boxes"] + torch.tensor([3.0, 0, 0, 0, 0], dtype=torch.float64))
    zero = forecasting_loss(far, batch, matches, config())                 # IoU 0.2 <= tp_iou: not a TP
    assert zero["loss"].item() == 0 and float(zero["num_tp"]) == 0


@pytest.mark.assignment("wta_loss")
def test_wta_batched_equals_per_object_loop(independent_iou):
    """Two scenes, four matches (one not a true positive), random valid steps: the loss equals a plain loop."""
    gen = torch.Generator().manual_seed(7)
    B, N, M, F, Tf = 2, 3, 3, 4, 5
    gt = torch.tensor([[0.0, 0.0, 4.0, 2.0, 0.0], [10.0, 0.0, 4.5, 2.0, 0.5], [0.0, 9.0, 4.0, 1.8, -1.0]],
                      dtype=torch.float64).expand(B, M, 5).clone()
    boxes = gt.clone()
    boxes[..., :2] += 0.1
    boxes[1, 2, 0] += 5.0                                                  # far from its match: not a TP
    futures = gt[:, :, None, [0, 1, 4]] + torch.randn(B, M, Tf, 3, generator=gen, dtype=torch.float64).cumsum(2)
    valid = torch.rand(B, M, Tf, generator=gen) > 0.3
    valid[..., 0] = True
    traj = futures[:, :, None].repeat(1, 1, F, 1, 1) + torch.randn(B, N, F, Tf, 3, generator=gen,
                                                                   dtype=torch.float64) * 2
    block = {"boxes": boxes, "traj": traj,
             "scale": torch.rand(B, N, F, Tf, 2, generator=gen, dtype=torch.float64) + 0.2,
             "mode_logits": torch.randn(B, N, F, generator=gen, dtype=torch.float64)}
    batch = {"boxes": gt, "futures": futures, "future_valid": valid}
    matches = [(torch.tensor([0, 2]), torch.tensor([0, 2])), (torch.tensor([1, 2]), torch.tensor([1, 2]))]
    out = forecasting_loss(block, batch, matches, config())

    nll_sum, steps, ce = 0.0, 0, []
    for b, (preds, gts) in enumerate(matches):
        for p, g in zip(preds.tolist(), gts.tolist()):
            if shapely_iou_giou(boxes[b, p], gt[b, g])[0] <= 0.5:
                continue
            v = valid[b, g]
            dists = [float((traj[b, p, f, v, :2] - futures[b, g, v, :2]).norm(dim=-1).mean()) for f in range(F)]
            win = int(np.argmin(dists))
            lap = torch.distributions.Laplace(traj[b, p, win, v, :2], block["scale"][b, p, win, v])
            nll_sum = nll_sum - float(lap.log_prob(futures[b, g, v, :2]).sum())
            steps += int(v.sum())
            ce.append(-float(torch.log_softmax(block["mode_logits"][b, p], -1)[win]))
    assert float(out["num_tp"]) == len(ce) == 3
    assert math.isclose(float(out["nll"]), nll_sum / steps, rel_tol=1e-9)
    assert math.isclose(float(out["cls"]), float(np.mean(ce)), rel_tol=1e-9)


# ---------------------------------------------------------------------------------------------- metrics
@pytest.mark.assignment("forecasting_metrics")
def test_forecasting_metrics_match_a_naive_loop():
    """Ten objects detected exactly (IoU given as the identity), scores falling: recall reaches 80 % at the
    8th detection, so the 8 best-scored objects are evaluated, with 8 modes (K = 6 takes the 6 most probable)
    and missing future steps; every metric equals a loop written from the definitions."""
    rng = np.random.default_rng(0)
    M, F, TF = 10, 8, 10
    tgt = make_target([[12.0 * i, 0.0, 4.0, 2.0, 0.0] for i in range(M)], rng.uniform(0, 6, M))
    tgt["dynamic"] = np.array([True, False] * 5)
    last = rng.integers(1, TF + 1, M)                                      # the last valid step of each object
    tgt["future_valid"] = np.arange(TF)[None] < last[:, None]
    traj = tgt["futures"][:, None, :, :2] + rng.normal(0, 1.5, (M, F, TF, 2)).cumsum(2)
    probs = rng.dirichlet(np.ones(F), M)
    pred = {"boxes": tgt["boxes"], "scores": np.linspace(0.95, 0.5, M), "traj": traj, "mode_probs": probs}
    out = forecasting_metrics([pred], [tgt], ious=[np.eye(M)])

    per_object = {key: [] for key in ("ade@1", "ade@6", "fde@1", "fde@6", "mr@1", "mr@6", "bfde@6")}
    for n in range(8):                                                     # the kept true positives
        steps = list(range(last[n]))
        ade = [np.mean([np.hypot(*(traj[n, f, t] - tgt["futures"][n, t, :2])) for t in steps]) for f in range(F)]
        fde = [np.hypot(*(traj[n, f, steps[-1]] - tgt["futures"][n, steps[-1], :2])) for f in range(F)]
        top1 = int(np.argmax(probs[n]))
        top6 = sorted(range(F), key=lambda f: -probs[n, f])[:6]
        best = min(top6, key=lambda f: fde[f])
        for k, mode in (("1", top1), ("6", best)):
            per_object[f"ade@{k}"].append(ade[mode])
            per_object[f"fde@{k}"].append(fde[mode])
            per_object[f"mr@{k}"].append(float(fde[mode] > 2.0))
        per_object["bfde@6"].append(fde[best] + (1 - probs[n, best]) ** 2)
    dynamic = tgt["dynamic"][:8]
    assert out["num_objects"] == {"static": 4, "dynamic": 4}
    for key, values in per_object.items():
        values = np.array(values)
        expected = (values[dynamic].mean() + values[~dynamic].mean()) / 2
        assert out[key] == pytest.approx(expected, rel=1e-9, abs=1e-12), key
