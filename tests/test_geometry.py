"""Rotated box geometry against shapely polygons, hand-computed cases and invariances."""
import math

import numpy as np
import pytest
import torch
from shapely.geometry import Polygon

from minidetra.angles import wrap_angle
from minidetra.geometry import (box_corners, decode_box_params, encode_box_params, pairwise_rotated_giou,
                                pairwise_rotated_iou, pixel_centres, points_to_pixels, rotate, rotated_giou,
                                rotated_iou, rotated_nms)


def random_boxes(n, seed, spread=3.0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    xy = (torch.rand(n, 2, generator=g, dtype=dtype) * 2 - 1) * spread
    lw = torch.rand(n, 2, generator=g, dtype=dtype) * 4 + 0.3
    theta = (torch.rand(n, 1, generator=g, dtype=dtype) * 2 - 1) * math.pi
    return torch.cat([xy, lw, theta], dim=-1)                              # (n, 5)


def polygon(box):
    return Polygon(box_corners(torch.as_tensor(box, dtype=torch.float64)).numpy())


def shapely_iou_giou(a, b):
    pa, pb = polygon(a), polygon(b)
    inter = pa.intersection(pb).area
    union = pa.union(pb).area
    hull = pa.union(pb).convex_hull.area
    return inter / union, inter / union - (hull - union) / hull


def t(*values):
    return torch.tensor(values, dtype=torch.float64)


def test_corners_are_counter_clockwise_and_start_front_left():
    box = t(1.0, 2.0, 4.0, 2.0, math.pi / 2)                               # heading +y
    corners = box_corners(box)
    # front-left of a box facing +y is at (x - w/2, y + l/2)
    torch.testing.assert_close(corners[0], t(0.0, 4.0))
    assert polygon(box).exterior.is_ccw
    assert math.isclose(polygon(box).area, 8.0)


@pytest.mark.assignment("rotated_iou")
def test_iou_and_giou_match_shapely_on_random_pairs():
    a, b = random_boxes(200, seed=0), random_boxes(200, seed=1)
    ref = np.array([shapely_iou_giou(x, y) for x, y in zip(a, b)])         # (200, 2)
    assert (ref[:, 0] > 0).sum() > 50                                      # many pairs overlap
    np.testing.assert_allclose(rotated_iou(a, b).numpy(), ref[:, 0], atol=1e-9)
    np.testing.assert_allclose(rotated_giou(a, b).numpy(), ref[:, 1], atol=1e-9)
    # float32 keeps ~1e-6 accuracy
    np.testing.assert_allclose(rotated_iou(a.float(), b.float()).numpy(), ref[:, 0], atol=2e-6)
    np.testing.assert_allclose(rotated_giou(a.float(), b.float()).numpy(), ref[:, 1], atol=2e-6)


def _degenerate_pairs(n: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Pairs whose 8 corners hold near-duplicates -- the cases where gift wrapping can lap the hull twice:
    a box and itself turned by 1e-6 rad, by pi (same rectangle, corners relabelled), a 1e-7 m shift, a box that
    shares a corner with its neighbour, and a box nested in a larger one along the same axes."""
    a = random_boxes(n, seed=seed)
    near = a.clone(); near[:, 4] += 1e-6
    flip = a.clone(); flip[:, 4] -= math.pi
    shift = a.clone(); shift[:, 0] += 1e-7
    corner = a.clone()                                                       # B's rear-right = A's front-left
    c, s = torch.cos(a[:, 4]), torch.sin(a[:, 4])
    corner[:, 0] += c * a[:, 2] - s * a[:, 3]
    corner[:, 1] += s * a[:, 2] + c * a[:, 3]
    nested = a.clone(); nested[:, 2:4] *= 0.5
    big = a.clone(); big[:, 2:4] *= 1.0 + 1e-6
    return (torch.cat([a, a, a, a, a, big]), torch.cat([near, flip, shift, corner, nested, a]))


@pytest.mark.parametrize("dtype, atol", [(torch.float64, 1e-5), (torch.float32, 1e-4)])   # hull tolerance: 1e-5
def test_giou_matches_shapely_on_near_coincident_flipped_and_corner_sharing_pairs(dtype, atol):
    # Regression: the hull walk used to return through a copy of its start point and go round a second time,
    # giving gIoU 0.5 for two (nearly) identical boxes.
    a, b = _degenerate_pairs(60, seed=7)
    ref = np.array([shapely_iou_giou(x, y) for x, y in zip(a, b)])          # (360, 2)
    np.testing.assert_allclose(rotated_giou(a.to(dtype), b.to(dtype)).double().numpy(), ref[:, 1], atol=atol)
    np.testing.assert_allclose(rotated_iou(a.to(dtype), b.to(dtype)).double().numpy(), ref[:, 0], atol=atol)
    g = pairwise_rotated_giou(a[:60].to(dtype), b[60:120].to(dtype)).diagonal()   # the pi-flipped pairs
    torch.testing.assert_close(g.double(), torch.ones(60, dtype=torch.float64), atol=atol, rtol=0)


@pytest.mark.assignment("rotated_iou")
@pytest.mark.parametrize("a, b, expected", [
    ((1.0, 2.0, 4.0, 2.0, 0.3), (1.0, 2.0, 4.0, 2.0, 0.3), 1.0),           # identical
    ((0.0, 0.0, 4.0, 2.0, 0.0), (10.0, 0.0, 4.0, 2.0, 0.0), 0.0),          # disjoint
    ((0.0, 0.0, 2.0, 2.0, 0.4), (0.0, 0.0, 2.0, 2.0, 0.4 + math.pi / 2), 1.0),   # square turned by 90 degrees
    ((0.0, 0.0, 4.0, 2.0, 0.2), (0.3, 0.1, 1.0, 0.5, 1.1), 0.5 / 8.0),     # contained: area ratio
    ((0.0, 0.0, 2.0, 2.0, 0.0), (1.0, 0.0, 2.0, 2.0, 0.0), 2.0 / 6.0),     # half overlap, axis-aligned
    ((0.0, 0.0, 4.0, 2.0, 0.0), (0.0, 2.0, 4.0, 2.0, 0.0), 0.0),           # touching along a side
])
def test_exact_iou_cases(a, b, expected):
    for dtype, tol in ((torch.float64, 1e-12), (torch.float32, 1e-6)):
        iou = rotated_iou(torch.tensor(a, dtype=dtype), torch.tensor(b, dtype=dtype))
        assert abs(float(iou) - expected) < tol


@pytest.mark.assignment("rotated_iou")
def test_iou_is_symmetric_and_invariant_to_a_half_turn():
    a, b = random_boxes(100, seed=2), random_boxes(100, seed=3)
    flipped = b.clone()
    flipped[:, 4] = flipped[:, 4] + math.pi
    torch.testing.assert_close(rotated_iou(a, b), rotated_iou(b, a))
    torch.testing.assert_close(rotated_iou(a, b), rotated_iou(a, flipped))
    torch.testing.assert_close(rotated_giou(a, b), rotated_giou(a, flipped))


@pytest.mark.assignment("rotated_iou")
def test_pairwise_equals_elementwise_and_broadcasting():
    a, b = random_boxes(7, seed=4), random_boxes(5, seed=5)
    iou, giou = pairwise_rotated_iou(a, b), pairwise_rotated_giou(a, b)
    assert iou.shape == giou.shape == (7, 5)
    for i in range(7):
        for j in range(5):
            torch.testing.assert_close(iou[i, j], rotated_iou(a[i], b[j]))
            torch.testing.assert_close(giou[i, j], rotated_giou(a[i], b[j]))
    torch.testing.assert_close(rotated_iou(a[:, None], b[None]), iou)     # broadcasting (7, 1) x (1, 5)
    assert pairwise_rotated_iou(a[:0], b).shape == (0, 5)


@pytest.mark.assignment("rotated_iou")
def test_giou_bounds_and_axis_aligned_formula():
    a, b = random_boxes(300, seed=6, spread=5.0), random_boxes(300, seed=7, spread=5.0)
    iou, giou = rotated_iou(a, b), rotated_giou(a, b)
    assert (giou >= -1).all() and (giou <= 1).all() and (giou <= iou + 1e-12).all()
    assert (giou < 0).any()                                                # some disjoint pairs
    # axis-aligned boxes: the textbook gIoU encloses them in their bounding box, ours in their convex hull;
    # the two agree when the hull fills the bounding box, e.g. for boxes in one row (same y extent)
    a_ax, b_ax = a.clone(), b.clone()
    a_ax[:, 4] = 0.0
    b_ax[:, 4] = 0.0
    b_ax[:, 1], b_ax[:, 3] = a_ax[:, 1], a_ax[:, 3]                        # same y centre and width
    lo_a, hi_a = a_ax[:, :2] - a_ax[:, 2:4] / 2, a_ax[:, :2] + a_ax[:, 2:4] / 2
    lo_b, hi_b = b_ax[:, :2] - b_ax[:, 2:4] / 2, b_ax[:, :2] + b_ax[:, 2:4] / 2
    inter = (torch.minimum(hi_a, hi_b) - torch.maximum(lo_a, lo_b)).clamp_min(0).prod(-1)
    union = a_ax[:, 2:4].prod(-1) + b_ax[:, 2:4].prod(-1) - inter
    enclose = (torch.maximum(hi_a, hi_b) - torch.minimum(lo_a, lo_b)).prod(-1)
    torch.testing.assert_close(rotated_giou(a_ax, b_ax), inter / union - (enclose - union) / enclose)


@pytest.mark.assignment("rotated_iou")
def test_axis_aligned_giou_on_hand_made_pairs():
    # a 2 x 2 square at the origin and one shifted by 3 m along x: hull = bbox = 5 x 2, union = 8, IoU = 0
    giou = rotated_giou(t(0, 0, 2, 2, 0), t(3, 0, 2, 2, 0))
    assert abs(float(giou) - (0.0 - (10.0 - 8.0) / 10.0)) < 1e-12
    # diagonal neighbours: the hull is a hexagon (bbox minus two corner triangles), not the bbox
    giou = rotated_giou(t(0, 0, 2, 2, 0), t(2, 2, 2, 2, 0))
    hull = 16.0 - 2 * 2.0                                                  # 4 x 4 bbox minus two 2 x 2 halves
    assert abs(float(giou) - (0.0 - (hull - 8.0) / hull)) < 1e-12


@pytest.mark.assignment("rotated_iou")
@pytest.mark.parametrize("a, b", [
    ((1.0, 2.0, 4.0, 2.0, 0.3), (1.0, 2.0, 4.0, 2.0, 0.3)),               # identical
    ((0.0, 0.0, 4.0, 2.0, 0.0), (0.0, 0.0, 4.0, 2.0, 0.0)),               # identical, axis-aligned
    ((0.0, 0.0, 4.0, 2.0, 0.0), (0.0, 2.0, 4.0, 2.0, 0.0)),               # touching along a side
    ((0.0, 0.0, 4.0, 2.0, 0.0), (4.0, 0.0, 4.0, 2.0, 0.0)),               # touching end to end
    ((0.0, 0.0, 2.0, 2.0, 0.0), (2.0, 2.0, 2.0, 2.0, 0.0)),               # touching at a corner
    ((0.0, 0.0, 4.0, 2.0, 0.0), (0.5, 0.0, 1.0, 1.0, 0.0)),               # nested
    ((0.0, 0.0, 4.0, 4.0, 0.0), (0.0, 0.0, 1.0, 1.0, 0.7)),               # nested, rotated
    ((0.0, 0.0, 2.0, 2.0, 0.0), (0.0, 0.0, 2.0, 2.0, math.pi / 2)),       # same square, turned
    ((0.0, 0.0, 0.0, 0.0, 0.0), (1.0, 0.0, 2.0, 1.0, 0.0)),               # a degenerate box
])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_gradients_are_finite_in_degenerate_configurations(a, b, dtype):
    a = torch.tensor(a, dtype=dtype, requires_grad=True)
    b = torch.tensor(b, dtype=dtype, requires_grad=True)
    (rotated_iou(a, b) + rotated_giou(a, b)).backward()
    assert torch.isfinite(a.grad).all() and torch.isfinite(b.grad).all()


@pytest.mark.assignment("rotated_iou")
def test_gradients_match_finite_differences():
    a = t(0.1, 0.2, 4.0, 2.0, 0.3).requires_grad_(True)
    b = t(1.0, 0.5, 3.5, 1.8, -0.4).requires_grad_(True)
    assert torch.autograd.gradcheck(rotated_iou, (a, b))
    assert torch.autograd.gradcheck(rotated_giou, (a, b))


def brute_force_nms(boxes, scores, threshold):
    keep = []
    for i in sorted(range(len(scores)), key=lambda k: -scores[k]):
        if all(shapely_iou_giou(boxes[i], boxes[j])[0] <= threshold for j in keep):
            keep.append(i)
    return keep


@pytest.mark.assignment("rotated_iou")
@pytest.mark.parametrize("threshold", [0.1, 0.5])
def test_nms_matches_a_shapely_brute_force(threshold):
    boxes = random_boxes(60, seed=8, spread=6.0)
    scores = torch.rand(60, generator=torch.Generator().manual_seed(9), dtype=torch.float64)
    keep = rotated_nms(boxes, scores, threshold)
    assert keep.dtype == torch.long
    expected = brute_force_nms(boxes, scores.tolist(), threshold)
    assert 1 < len(expected) < 60
    assert keep.tolist() == expected
    assert rotated_nms(boxes[:0], scores[:0], threshold).shape == (0,)


def test_encode_decode_round_trip_and_grid_convention():
    R, h, w = 8.0, 4, 8
    centres = pixel_centres(h, w, R, dtype=torch.float64)                  # (h, w, 2)
    torch.testing.assert_close(centres[1, 5], t(-R + 5.5 * 2 * R / w, -R + 1.5 * 2 * R / h))
    row, col, inside = points_to_pixels(centres, h, w, R)
    assert inside.all()
    assert (row == torch.arange(h)[:, None]).all() and (col == torch.arange(w)[None, :]).all()
    _, _, inside = points_to_pixels(t(R + 0.1, 0.0), h, w, R)
    assert not inside
    box = random_boxes(h * w, seed=10).reshape(1, h, w, 5)                 # (1, h, w, 5)
    params = encode_box_params(box, centres).permute(0, 3, 1, 2)           # (1, 6, h, w)
    torch.testing.assert_close(decode_box_params(params, R, cell_size=2 * R / w), box)
    with pytest.raises(ValueError, match="cell_size"):
        decode_box_params(params, R, cell_size=1.0)


def test_decode_is_differentiable_at_zero_heading_vector():
    params = torch.zeros(1, 6, 2, 2, requires_grad=True)                   # sin = cos = 0 everywhere
    decode_box_params(params, 1.0).sum().backward()
    assert torch.isfinite(params.grad).all()


def test_wrap_angle():
    angles = torch.tensor([0.0, math.pi, -math.pi, 3 * math.pi, -0.5, 7.0], dtype=torch.float64)
    wrapped = wrap_angle(angles)
    assert ((wrapped > -math.pi) & (wrapped <= math.pi)).all()
    torch.testing.assert_close(torch.sin(wrapped), torch.sin(angles))
    torch.testing.assert_close(torch.cos(wrapped), torch.cos(angles))
    assert wrap_angle(-math.pi) == pytest.approx(math.pi)


def test_rotate_is_a_rotation_matrix_and_broadcasts():
    g = torch.Generator().manual_seed(0)
    xy = torch.randn(4, 3, 2, generator=g, dtype=torch.float64)
    theta = torch.randn(4, 1, generator=g, dtype=torch.float64)                # one angle for the 3 vectors
    c, s = torch.cos(theta)[..., None, None], torch.sin(theta)[..., None, None]
    matrix = torch.cat([torch.cat([c, -s], -1), torch.cat([s, c], -1)], -2)    # (4, 1, 2, 2)
    torch.testing.assert_close(rotate(xy, theta), (matrix @ xy[..., None])[..., 0])
    quarter = rotate(torch.tensor([1.0, 0.0]), torch.tensor(math.pi / 2))      # +x turns counter-clockwise to +y
    torch.testing.assert_close(quarter, torch.tensor([0.0, 1.0]))


def test_bad_shapes_raise():
    with pytest.raises(ValueError, match=r"\(\.\.\., 5\)"):
        rotated_iou(torch.zeros(3, 4), torch.zeros(3, 5))
    with pytest.raises(ValueError, match="pairwise"):
        pairwise_rotated_iou(torch.zeros(2, 3, 5), torch.zeros(3, 5))
    with pytest.raises(ValueError, match=r"\(B, 6, h, w\)"):
        decode_box_params(torch.zeros(1, 5, 2, 2), 1.0)
