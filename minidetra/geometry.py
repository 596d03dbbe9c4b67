"""Rotated bird's-eye-view box geometry: rotation, corners, IoU, generalized IoU, NMS, BEV cell centres and
per-pixel box parameters. Angle wrapping lives in `minidetra.angles` (it needs no torch).

DeTra's losses (paper §3.3 "Learning") and metrics compare *rotated* BEV boxes: the IoU loss of the initial
pose header, the gIoU term of L_det and the IoU of detection AP are all rotated IoUs. This file computes them
differentiably and vectorised over many box pairs, with nothing but tensor operations:

* **Intersection** (Sutherland-Hodgman): clip rectangle A against the four half-planes bounded by the edges of
  rectangle B. A convex polygon cut by one half-plane gains at most one vertex, so the polygon has at most
  4 + 4 = 8 vertices; we keep a fixed-size vertex array with a boolean `valid` mask, the valid vertices packed
  at the front in order. The area follows from the shoelace formula.
* **Enclosing region** of gIoU (Rezatofighi et al. 2019): the convex hull of both boxes' 8 corners, found by
  gift wrapping (Jarvis march) with a fixed number of 8 steps. Only the *choice* of hull vertices is discrete;
  the area is a polynomial in the chosen corners, so gradients flow to the boxes.

Boxes are `(x, y, l, w, theta)`: centre in metres, length `l` along the heading `theta` (radians, CCW from +x),
width `w` across it. Every division is guarded, and no `sqrt`/`atan2` is taken at 0 on the gradient path, so
gradients stay finite for identical, nested and touching boxes.

Differences from the paper: the paper does not say how it computes rotated IoU/gIoU; polygon clipping and a
gift-wrapped hull are our choice. Box sizes are clamped to >= `MIN_SIZE` inside the IoU functions so that a
(badly) predicted negative length cannot flip the corner order.
"""
from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

MIN_SIZE = 1e-4     # m; box sizes are clamped to this before a log and inside IoU computations
LOG_SIZE_RANGE = (-6.0, 6.0)  # decoded log l, log w are clamped to this range (2.5 mm ... 403 m)
MIN_SCALE = 0.01    # m; smallest Laplacian scale of a forecast waypoint (the pose update's sigma, L_for's clamp)
_EPS = 1e-9         # guards areas and unions (m^2)
_DENOM_EPS = 1e-6   # guards the edge/line intersection parameter (m)
_HULL_TOL = 1e-5    # relative tolerance of the "is every point on the left" test of gift wrapping
_CHUNK = 16384      # box pairs processed at once


def rotate(xy: Tensor, theta: Tensor) -> Tensor:
    """Rotate vectors xy (..., 2) counter-clockwise by theta (...) radians (broadcasting) -> (..., 2)."""
    c, s = torch.cos(theta), torch.sin(theta)
    return torch.stack([c * xy[..., 0] - s * xy[..., 1], s * xy[..., 0] + c * xy[..., 1]], dim=-1)


def _check_boxes(boxes: Tensor, name: str = "boxes") -> None:
    if not isinstance(boxes, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(boxes).__name__}")
    if boxes.ndim < 1 or boxes.shape[-1] != 5:
        raise ValueError(f"{name} must have shape (..., 5) = (x, y, l, w, theta), got {tuple(boxes.shape)}")


def box_corners(boxes: Tensor) -> Tensor:
    """Corners of rotated boxes, counter-clockwise: front-left, rear-left, rear-right, front-right.

    boxes: (..., 5) = (x, y, l, w, theta) in metres / radians (l, w >= 0).
    Returns (..., 4, 2) corner coordinates (x, y) in the boxes' frame.
    """
    _check_boxes(boxes)
    x, y, l, w, theta = boxes.unbind(-1)                                   # each (...)
    half_l = 0.5 * l.unsqueeze(-1) * boxes.new_tensor([1.0, -1.0, -1.0, 1.0])   # (..., 4)
    half_w = 0.5 * w.unsqueeze(-1) * boxes.new_tensor([1.0, 1.0, -1.0, -1.0])   # (..., 4)
    c, s = torch.cos(theta).unsqueeze(-1), torch.sin(theta).unsqueeze(-1)
    cx = x.unsqueeze(-1) + c * half_l - s * half_w                         # (..., 4)
    cy = y.unsqueeze(-1) + s * half_l + c * half_w                         # (..., 4)
    return torch.stack([cx, cy], dim=-1)                                   # (..., 4, 2)


def _cross(u: Tensor, v: Tensor) -> Tensor:
    """z-component of the 2-D cross product u x v over the last dim."""
    return u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]


def _gather_vertices(poly: Tensor, index: Tensor) -> Tensor:
    """poly (P, K, 2), index (P, J) -> (P, J, 2)."""
    return torch.gather(poly, 1, index.unsqueeze(-1).expand(*index.shape, 2))


def _next_index(valid: Tensor) -> Tensor:
    """Index of the next vertex (cyclically) of polygons whose valid vertices are packed at the front."""
    k = torch.arange(valid.shape[1], device=valid.device)                 # (K,)
    count = valid.sum(-1, keepdim=True)                                    # (P, 1)
    return torch.where(k + 1 < count, k + 1, torch.zeros_like(k))          # (P, K)


def _shoelace(poly: Tensor, valid: Tensor) -> Tensor:
    """Area of CCW polygons (P, K, 2) with front-packed `valid` (P, K) vertices -> (P,)."""
    nxt = _gather_vertices(poly, _next_index(valid))                       # (P, K, 2)
    return 0.5 * (_cross(poly, nxt) * valid).sum(-1)                      # (P,)


def _clip_half_plane(poly: Tensor, valid: Tensor, a: Tensor, b: Tensor) -> tuple[Tensor, Tensor]:
    """One Sutherland-Hodgman step: keep the part of each polygon left of the directed line a -> b.

    poly (P, K, 2), valid (P, K) front-packed; a, b (P, 2). Returns (P, K + 1, 2) and its mask.

    For every polygon at once (no Python loop over the P polygons):
    * signed distance of a vertex p to the line, d(p) = cross(b - a, p - a) / max(|b - a|, MIN_SIZE);
      p is inside when d(p) >= 0 (a point on the line counts as inside);
    * walk the edges p -> q (q = the next valid vertex, cyclically: `_next_index`); emit p if it is inside,
      then, if exactly one of p, q is inside, the point where the edge meets the line, p + t (q - p) with
      t = d(p) / (d(p) - d(q)), the denominator kept at |d(p) - d(q)| >= _DENOM_EPS (same sign);
    * return the emitted points in that order, packed at the front of K + 1 slots (a convex polygon cut by
      a line gains at most one vertex), and a mask that is True exactly for them. Unused slots may hold any
      finite point. Invalid input vertices emit nothing; gradients flow to poly, a and b.
    """
    ### BEGIN SOLUTION rotated_iou
    edge = b - a                                                           # (P, 2)
    length = edge.norm(dim=-1, keepdim=True).clamp_min(MIN_SIZE)           # (P, 1), edges are box sides
    dist = _cross(edge.unsqueeze(1), poly - a.unsqueeze(1)) / length       # (P, K) signed distance, > 0 inside
    nxt = _next_index(valid)                                               # (P, K)
    q = _gather_vertices(poly, nxt)                                        # (P, K, 2) edge end points
    dist_q = torch.gather(dist, 1, nxt)                                    # (P, K)
    inside = dist >= 0
    keep_vertex = valid & inside                                           # vertex p survives
    crossing = valid & (inside != (dist_q >= 0))                           # edge p -> q crosses the line
    denom = dist - dist_q                                                  # nonzero where crossing
    denom = torch.where(crossing, denom, torch.ones_like(denom))
    denom = torch.where(denom >= 0, denom.clamp_min(_DENOM_EPS), denom.clamp_max(-_DENOM_EPS))
    t = (dist / denom).unsqueeze(-1)                                       # (P, K, 1) in [0, 1]
    meet = poly + t * (q - poly)                                           # (P, K, 2) intersection points
    # candidates in polygon order: vertex 0, crossing on edge 0, vertex 1, crossing on edge 1, ...
    cand = torch.stack([poly, meet], dim=2).flatten(1, 2)                  # (P, 2K, 2)
    cand_valid = torch.stack([keep_vertex, crossing], dim=2).flatten(1, 2)  # (P, 2K)
    # pack the valid candidates at the front (stable, so the order is kept); K + 1 slots suffice
    order = torch.argsort((~cand_valid).to(torch.uint8), dim=1, stable=True)[:, : poly.shape[1] + 1]
    return _gather_vertices(cand, order), torch.gather(cand_valid, 1, order)
    ### END SOLUTION


def _hull_area(points: Tensor) -> Tensor:
    """Area of the convex hull of each point set (P, K, 2) -> (P,), by gift wrapping in K steps."""
    P, K = points.shape[:2]
    rows = torch.arange(P, device=points.device)
    with torch.no_grad():  # choosing the hull vertices is discrete; only the area below carries gradients
        tol = _HULL_TOL * (1.0 + points.abs().amax(dim=(1, 2)))            # (P,) metres
        rel = points.unsqueeze(1) - points.unsqueeze(2)                    # (P, Ki, Kj, 2): point j - point i
        dist = rel.norm(dim=-1)                                            # (P, Ki, Kj)
        # j follows i on the CCW hull if no point r lies right of i -> j; among those, take the farthest
        side = _cross(rel.unsqueeze(3), rel.unsqueeze(2))                  # (P, Ki, Kj, Kr)
        ok = (side >= -(tol[:, None, None, None] * dist.unsqueeze(-1))).all(-1)   # (P, Ki, Kj)
        successor = torch.where(ok, dist, torch.full_like(dist, -1.0)).argmax(dim=-1)   # (P, K)
        # walk from the leftmost point (always on the hull) until we are back; K steps at most. "Back" means
        # at the start point *or at a copy of it*: boxes that share a corner (a box and its theta - pi copy,
        # two nearly identical boxes) put two points on one spot, and the walk may return through the other
        # one -- without this test it would go round the hull a second time and double the area.
        start = points[..., 0].argmin(dim=1)                               # (P,)
        start_xy = points[rows, start]                                     # (P, 2)
        walk, done = [start], torch.zeros(P, dtype=torch.bool, device=points.device)
        for _ in range(K):
            nxt = torch.where(done, start, successor[rows, walk[-1]])      # (P,) stays at start once back
            at_start = (points[rows, nxt] - start_xy).abs().amax(dim=-1) <= tol   # (P,) the start or its copy
            done = done | at_start
            walk.append(nxt)
        walk.append(start)                                                 # closes the polygon if not yet back
        walk = torch.stack(walk, dim=1)                                    # (P, K + 2)
    vertices = _gather_vertices(points, walk)                              # (P, K + 2, 2), carries gradients
    return 0.5 * _cross(vertices[:, :-1], vertices[:, 1:]).sum(-1)         # shoelace along the walk


def _overlaps(a: Tensor, b: Tensor, with_giou: bool) -> tuple[Tensor, Tensor | None]:
    """IoU (and gIoU) of box pairs a[k], b[k]; a, b (P, 5) -> (P,) each.

    Intersection: start from the 4 corners of A (counter-clockwise, all valid) and clip them successively by
    the half-plane left of each directed edge of B, corner k -> corner (k + 1) % 4 (`_clip_half_plane`, 4
    steps, at most 8 vertices); its area is the `_shoelace` area of the result, clamped at 0. The union is
    area_a + area_b - intersection with the areas of the clamped sizes, clamped to >= _EPS; IoU = inter / union.
    gIoU encloses both boxes in the convex hull of their 8 corners (`_hull_area`, at least the union):
    gIoU = IoU - (hull - union) / hull.
    """
    sizes_a = a[:, 2:4].clamp_min(MIN_SIZE)
    sizes_b = b[:, 2:4].clamp_min(MIN_SIZE)
    origin = a[:, :2].detach()                                             # work near the origin: less rounding
    a = torch.cat([a[:, :2] - origin, sizes_a, a[:, 4:]], dim=-1)
    b = torch.cat([b[:, :2] - origin, sizes_b, b[:, 4:]], dim=-1)
    ca, cb = box_corners(a), box_corners(b)                                # (P, 4, 2) each
    ### BEGIN SOLUTION rotated_iou
    poly = ca
    valid = torch.ones(poly.shape[:2], dtype=torch.bool, device=a.device)  # (P, 4)
    for k in range(4):  # clip A by the half-plane left of each (CCW) edge of B
        poly, valid = _clip_half_plane(poly, valid, cb[:, k], cb[:, (k + 1) % 4])   # (P, 5..8, 2)
    inter = _shoelace(poly, valid).clamp_min(0.0)                          # (P,)
    area_a, area_b = sizes_a.prod(-1), sizes_b.prod(-1)
    union = (area_a + area_b - inter).clamp_min(_EPS)
    iou = inter / union
    ### END SOLUTION
    if not with_giou:
        return iou, None
    hull = _hull_area(torch.cat([ca, cb], dim=1))                          # (P,)
    hull = torch.maximum(hull, union)                                      # the hull encloses the union
    giou = iou - (hull - union) / hull
    return iou, giou


def _elementwise(a: Tensor, b: Tensor, with_giou: bool) -> tuple[Tensor, Tensor | None]:
    _check_boxes(a, "a")
    _check_boxes(b, "b")
    a, b = torch.broadcast_tensors(a, b)
    shape = a.shape[:-1]
    if a.numel() == 0:
        zero = a.new_zeros(shape) + 0.0 * (a.sum() + b.sum())
        return zero, zero
    a, b = a.reshape(-1, 5), b.reshape(-1, 5)                              # (P, 5)
    # chunks of pairs bound the memory of the intermediates (the hull test is (P, 8, 8, 8))
    parts = [_overlaps(a[k:k + _CHUNK], b[k:k + _CHUNK], with_giou) for k in range(0, len(a), _CHUNK)]
    iou = torch.cat([p[0] for p in parts]).reshape(shape)
    giou = torch.cat([p[1] for p in parts]).reshape(shape) if with_giou else None
    return iou, giou


def rotated_iou(a: Tensor, b: Tensor) -> Tensor:
    """Rotated BEV IoU of box pairs, elementwise with broadcasting: a (..., 5), b (..., 5) -> (...) in [0, 1]."""
    return _elementwise(a, b, with_giou=False)[0]


def rotated_giou(a: Tensor, b: Tensor) -> Tensor:
    """Rotated generalized IoU = IoU - |hull \\ union| / |hull|, elementwise with broadcasting -> (...) in [-1, 1].

    The enclosing region is the convex hull of both boxes' corners.
    """
    return _elementwise(a, b, with_giou=True)[1]


def _pairwise(a: Tensor, b: Tensor, with_giou: bool) -> tuple[Tensor, Tensor | None]:
    _check_boxes(a, "a")
    _check_boxes(b, "b")
    if a.ndim != 2 or b.ndim != 2:
        raise ValueError(f"pairwise IoU needs a (N, 5) and b (M, 5), got {tuple(a.shape)} and {tuple(b.shape)}")
    n, m = a.shape[0], b.shape[0]
    aa = a.unsqueeze(1).expand(n, m, 5)                                   # (N, M, 5)
    bb = b.unsqueeze(0).expand(n, m, 5)                                   # (N, M, 5)
    return _elementwise(aa, bb, with_giou)


def pairwise_rotated_iou(a: Tensor, b: Tensor) -> Tensor:
    """Rotated IoU of every pair: a (N, 5), b (M, 5) -> (N, M)."""
    return _pairwise(a, b, with_giou=False)[0]


def pairwise_rotated_giou(a: Tensor, b: Tensor) -> Tensor:
    """Rotated generalized IoU of every pair: a (N, 5), b (M, 5) -> (N, M)."""
    return _pairwise(a, b, with_giou=True)[1]


def rotated_nms(boxes: Tensor, scores: Tensor, iou_threshold: float) -> Tensor:
    """Greedy non-maximum suppression with rotated IoU.

    boxes (N, 5), scores (N,). A box is dropped when its IoU with a higher-scoring kept box is > iou_threshold.
    Returns the kept indices (long), by descending score.
    """
    _check_boxes(boxes)
    if boxes.ndim != 2 or scores.shape != boxes.shape[:1]:
        raise ValueError(f"rotated_nms needs boxes (N, 5) and scores (N,), got {tuple(boxes.shape)} and "
                         f"{tuple(scores.shape)}")
    if not 0.0 <= iou_threshold <= 1.0:
        raise ValueError(f"iou_threshold must lie in [0, 1], got {iou_threshold}")
    n = boxes.shape[0]
    if n == 0:
        return torch.zeros(0, dtype=torch.long, device=boxes.device)
    with torch.no_grad():
        order = torch.argsort(scores, descending=True, stable=True)       # (N,)
        sorted_boxes = boxes[order]
        # only pairs whose circumscribed circles meet can overlap: compute IoU for those pairs only
        radius = 0.5 * sorted_boxes[:, 2:4].clamp_min(0).norm(dim=-1)    # (N,)
        gap = torch.cdist(sorted_boxes[:, :2], sorted_boxes[:, :2])      # (N, N)
        near = torch.triu(gap < radius[:, None] + radius[None, :], diagonal=1)
        i, j = near.nonzero(as_tuple=True)
        overlap = torch.zeros(n, n, dtype=torch.bool, device=boxes.device)
        overlap[i, j] = rotated_iou(sorted_boxes[i], sorted_boxes[j]) > iou_threshold
        overlap = overlap.cpu().numpy()
        removed = np.zeros(n, dtype=bool)
        keep = []
        for k in range(n):  # greedy pass in score order
            if removed[k]:
                continue
            keep.append(k)
            removed |= overlap[k]
    return order[torch.as_tensor(keep, dtype=torch.long, device=boxes.device)]


# --------------------------------------------------------------------------------------------------------
# Per-pixel box parameters of the initial pose header (supplementary §A "Initial pose header").
# Grid convention (docs/design.md): rows run along y, columns along x, cell (i, j) has its centre at
# x = -R + (j + 0.5) v, y = -R + (i + 0.5) v.
# --------------------------------------------------------------------------------------------------------
def pixel_centres(h: int, w: int, roi_half: float, device=None, dtype=torch.float32) -> Tensor:
    """BEV centres (x, y) in metres of an (h, w) grid covering [-roi_half, roi_half]^2 -> (h, w, 2)."""
    ys = -roi_half + (torch.arange(h, device=device, dtype=dtype) + 0.5) * (2.0 * roi_half / h)   # (h,)
    xs = -roi_half + (torch.arange(w, device=device, dtype=dtype) + 0.5) * (2.0 * roi_half / w)   # (w,)
    grid_y, grid_x = torch.meshgrid(ys, xs, indexing="ij")                 # (h, w) each
    return torch.stack([grid_x, grid_y], dim=-1)                           # (h, w, 2)


def encode_box_params(boxes: Tensor, centres: Tensor) -> Tensor:
    """Box parameters relative to pixel centres: boxes (..., 5), centres (..., 2) -> (..., 6).

    The 6 parameters are (dx, dy, log l, log w, sin theta, cos theta); (dx, dy) is the box centre minus the
    pixel centre in metres. Broadcasts boxes against centres.
    """
    _check_boxes(boxes)
    x, y, l, w, theta = boxes.unbind(-1)
    parts = [x - centres[..., 0], y - centres[..., 1], torch.log(l.clamp_min(MIN_SIZE)),
             torch.log(w.clamp_min(MIN_SIZE)), torch.sin(theta), torch.cos(theta)]
    return torch.stack(torch.broadcast_tensors(*parts), dim=-1)           # (..., 6)


def decode_box_vector(params: Tensor, centres: Tensor) -> Tensor:
    """Inverse of `encode_box_params`: params (..., 6), centres (..., 2) -> boxes (..., 5).

    log l and log w are clamped to LOG_SIZE_RANGE before exp (sizes 2.5 mm ... 403 m), so an untrained header cannot
    overflow; theta = atan2(sin, cos) (the pair need not be normalised).
    """
    if params.shape[-1] != 6:
        raise ValueError(f"box parameters must have shape (..., 6), got {tuple(params.shape)}")
    dx, dy, log_l, log_w, sin_t, cos_t = params.unbind(-1)
    both_zero = (sin_t == 0) & (cos_t == 0)                                # atan2(0, 0) has no gradient
    cos_t = torch.where(both_zero, torch.ones_like(cos_t), cos_t)
    return torch.stack([centres[..., 0] + dx, centres[..., 1] + dy,
                        torch.exp(log_l.clamp(*LOG_SIZE_RANGE)), torch.exp(log_w.clamp(*LOG_SIZE_RANGE)),
                        torch.atan2(sin_t, cos_t)], dim=-1)


def decode_box_params(params: Tensor, roi_half: float, cell_size: float | None = None) -> Tensor:
    """Decode the header's per-pixel box parameters into boxes.

    params (B, 6, h, w) = (dx, dy, log l, log w, sin theta, cos theta) per pixel; roi_half R in metres; the
    grid covers [-R, R]^2 so cell_size (if given, as a check) must equal 2 R / w.
    Returns (B, h, w, 5) boxes (x, y, l, w, theta) in the ego frame; theta = atan2(sin, cos).
    """
    if params.ndim != 4 or params.shape[1] != 6:
        raise ValueError(f"box_params must have shape (B, 6, h, w), got {tuple(params.shape)}")
    h, w = params.shape[-2:]
    if cell_size is not None and not math.isclose(cell_size, 2.0 * roi_half / w, rel_tol=1e-6):
        raise ValueError(f"cell_size {cell_size} does not match the grid: 2 * roi_half / w = {2 * roi_half / w}")
    centres = pixel_centres(h, w, roi_half, device=params.device, dtype=params.dtype)   # (h, w, 2)
    return decode_box_vector(params.permute(0, 2, 3, 1), centres)          # (B, h, w, 5)


def points_to_pixels(xy: Tensor, h: int, w: int, roi_half: float) -> tuple[Tensor, Tensor, Tensor]:
    """Grid cell holding each point: xy (..., 2) metres -> (row, col, inside) each (...); row/col are long.

    Points outside [-roi_half, roi_half)^2 get inside = False (their row/col are clamped into the grid).
    """
    col = torch.floor((xy[..., 0] + roi_half) / (2.0 * roi_half / w)).long()
    row = torch.floor((xy[..., 1] + roi_half) / (2.0 * roi_half / h)).long()
    inside = (col >= 0) & (col < w) & (row >= 0) & (row < h)
    return row.clamp(0, h - 1), col.clamp(0, w - 1), inside
