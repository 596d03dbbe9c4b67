"""Hungarian matching against brute force over all assignments, and its bookkeeping (padding, empty scenes)."""
import itertools
import math

import numpy as np
import pytest
import torch
from shapely.geometry import Polygon

from minidetra.config import LossConfig
from minidetra.geometry import box_corners
from minidetra.losses import HungarianMatcher


def random_boxes(n, gen, spread=4.0):
    xy = (torch.rand(n, 2, generator=gen, dtype=torch.float64) * 2 - 1) * spread
    lw = torch.rand(n, 2, generator=gen, dtype=torch.float64) * 3 + 1
    theta = (torch.rand(n, 1, generator=gen, dtype=torch.float64) * 2 - 1) * math.pi
    return torch.cat([xy, lw, theta], -1)


def shapely_giou(a, b):
    pa, pb = (Polygon(box_corners(x).numpy()) for x in (a, b))
    inter, union = pa.intersection(pb).area, pa.union(pb).area
    hull = pa.union(pb).convex_hull.area
    return inter / union - (hull - union) / hull


def naive_cost(matcher, boxes, logits, gt):
    """The cost matrix written out entry by entry."""
    a, g = 0.25, 2.0
    cost = np.zeros((len(boxes), len(gt)))
    for n in range(len(boxes)):
        p = 1 / (1 + math.exp(-float(logits[n])))
        cls = a * (1 - p) ** g * -math.log(p) - (1 - a) * p ** g * -math.log(1 - p)
        for m in range(len(gt)):
            bn, bm = boxes[n].tolist(), gt[m].tolist()
            vn = bn[:4] + [math.sin(bn[4]), math.cos(bn[4])]
            vm = bm[:4] + [math.sin(bm[4]), math.cos(bm[4])]
            l1 = sum(abs(x - y) for x, y in zip(vn, vm))
            cost[n, m] = matcher.cost_class * cls + matcher.cost_l1 * l1 - matcher.cost_giou * shapely_giou(
                boxes[n], gt[m])
    return cost


def brute_force(cost):
    """Minimum-cost assignment of min(N, M) pairs by enumerating all of them."""
    n, m = cost.shape
    best, best_pairs = math.inf, None
    if n <= m:
        for cols in itertools.permutations(range(m), n):
            total = sum(cost[i, j] for i, j in zip(range(n), cols))
            if total < best:
                best, best_pairs = total, sorted(zip(range(n), cols))
    else:
        for rows in itertools.permutations(range(n), m):
            total = sum(cost[i, j] for i, j in zip(rows, range(m)))
            if total < best:
                best, best_pairs = total, sorted(zip(rows, range(m)))
    return best, best_pairs


def test_cost_matrix_matches_a_naive_loop():
    gen = torch.Generator().manual_seed(0)
    matcher = HungarianMatcher.from_config(LossConfig())
    boxes, gt = random_boxes(4, gen), random_boxes(3, gen)
    logits = torch.randn(4, generator=gen, dtype=torch.float64)
    cost = matcher.cost_matrix(boxes, logits, gt)
    np.testing.assert_allclose(cost.numpy(), naive_cost(matcher, boxes, logits, gt), atol=1e-9)


@pytest.mark.parametrize("n, m", [(1, 1), (3, 3), (5, 5), (2, 5), (5, 2), (4, 3), (3, 4)])
def test_matching_equals_brute_force(n, m):
    gen = torch.Generator().manual_seed(10 * n + m)
    matcher = HungarianMatcher()
    for _ in range(3):
        boxes, gt = random_boxes(n, gen)[None], random_boxes(m, gen)[None]
        logits = torch.randn(1, n, generator=gen, dtype=torch.float64)
        (pred_idx, gt_idx), = matcher(boxes, logits, gt, torch.ones(1, m, dtype=torch.bool))
        cost = matcher.cost_matrix(boxes[0], logits[0], gt[0]).numpy()
        best, pairs = brute_force(cost)
        assert len(pred_idx) == min(n, m)
        assert math.isclose(cost[pred_idx, gt_idx].sum(), best, abs_tol=1e-9)
        assert sorted(zip(pred_idx.tolist(), gt_idx.tolist())) == pairs


def test_recovers_a_permutation_of_perfect_predictions():
    gen = torch.Generator().manual_seed(3)
    gt = random_boxes(5, gen, spread=15.0)[None]                           # (1, 5, 5), well separated
    perm = torch.tensor([3, 0, 4, 1, 2])
    (pred_idx, gt_idx), = HungarianMatcher()(gt[:, perm], torch.zeros(1, 5, dtype=torch.float64), gt,
                                             torch.ones(1, 5, dtype=torch.bool))
    assert pred_idx.tolist() == [0, 1, 2, 3, 4]
    assert gt_idx.tolist() == perm.tolist()


def test_padding_and_empty_scenes():
    gen = torch.Generator().manual_seed(4)
    B, N, M = 3, 6, 4
    boxes, gt = random_boxes(B * N, gen).reshape(B, N, 5), random_boxes(B * M, gen).reshape(B, M, 5)
    logits = torch.randn(B, N, generator=gen, dtype=torch.float64)
    gt_valid = torch.tensor([[True, False, True, True], [False] * 4, [True, True, False, False]])
    pred_valid = torch.tensor([[True, True, False, True, False, True], [True] * 6, [False] * 6])
    matcher = HungarianMatcher()
    matches = matcher(boxes, logits, gt, gt_valid, pred_valid)
    assert len(matches) == B
    for b, (p, g) in enumerate(matches):
        assert p.dtype == g.dtype == torch.long and len(p) == len(g)
        assert len(p) == min(int(pred_valid[b].sum()), int(gt_valid[b].sum()))
        assert pred_valid[b, p].all() and gt_valid[b, g].all()             # padding is never matched
        assert p.tolist() == sorted(p.tolist())
    # the first scene equals matching its valid entries alone
    pv, gv = pred_valid[0].nonzero().squeeze(1), gt_valid[0].nonzero().squeeze(1)
    (p_alone, g_alone), = matcher(boxes[:1, pv], logits[:1, pv], gt[:1, gv], torch.ones(1, len(gv), dtype=torch.bool))
    assert matches[0][0].tolist() == pv[p_alone].tolist() and matches[0][1].tolist() == gv[g_alone].tolist()
    # scenes 1 (no objects) and 2 (no valid queries) give empty matches
    assert len(matches[1][0]) == 0 and len(matches[2][0]) == 0


def test_non_finite_predictions_raise():
    boxes = torch.zeros(1, 2, 5)
    boxes[0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="not finite"):
        HungarianMatcher()(boxes, torch.zeros(1, 2), torch.ones(1, 1, 5), torch.ones(1, 1, dtype=torch.bool))


def test_the_cost_leaves_its_device_before_it_becomes_float64():
    """On Apple's MPS there is no float64: `cost.double().cpu()` failed there. The cost must go to the CPU first.
    Recorded with a TorchFunctionMode: the first `cpu` call comes before the first `double` call."""
    from torch.overrides import TorchFunctionMode

    calls = []

    class Record(TorchFunctionMode):
        def __torch_function__(self, func, types, args=(), kwargs=None):
            name = getattr(func, "__name__", "")
            if name in ("cpu", "double"):
                calls.append(name)
            return func(*args, **(kwargs or {}))

    boxes = torch.tensor([[[0.0, 0.0, 4.0, 2.0, 0.0], [10.0, 0.0, 4.0, 2.0, 0.0]]])
    logits = torch.zeros(1, 2)
    matcher = HungarianMatcher.from_config(LossConfig())
    with Record():
        matches = matcher(boxes, logits, boxes.flip(1), torch.ones(1, 2, dtype=torch.bool))
    assert calls[:2] == ["cpu", "double"], calls
    assert matches[0][1].tolist() == [1, 0]                       # and the matching is right: prediction 0 -> gt 1
