"""Initial pose header: decoding, rotated NMS against a shapely brute force, top-N, filling, grid init."""
import dataclasses
import math

import numpy as np
import pytest
import torch
from shapely.geometry import Polygon

from minidetra.config import paper, tiny
from minidetra.geometry import encode_box_params, pixel_centres
from minidetra.model.header import (GRID_BOX_SIZE, InitialPoseHeader, decode_boxes, face_direction,
                                    grid_proposals, select_proposals)

R = 8.0   # RoI half-size of the small hand-made grids below (metres)


def shapely_box(b):
    x, y, l, w, t = (float(v) for v in b)
    c, s = math.cos(t), math.sin(t)
    pts = [(x + c * dl - s * dw, y + s * dl + c * dw) for dl, dw in
           ((l / 2, w / 2), (-l / 2, w / 2), (-l / 2, -w / 2), (l / 2, -w / 2))]
    return Polygon(pts)


def brute_force_nms(boxes, scores, iou_threshold):
    """Greedy NMS written independently: shapely polygon IoU, Python loops."""
    polys = [shapely_box(b) for b in boxes]
    order = sorted(range(len(boxes)), key=lambda i: -float(scores[i]))
    keep = []
    for i in order:
        ok = True
        for j in keep:
            inter = polys[i].intersection(polys[j]).area
            if inter / (polys[i].area + polys[j].area - inter) > iou_threshold:
                ok = False
                break
        if ok:
            keep.append(i)
    return keep


def random_header_output(seed, B=2, h=8, w=8):
    g = torch.Generator().manual_seed(seed)
    heatmap = torch.randn(B, 1, h, w, generator=g)
    params = torch.randn(B, 6, h, w, generator=g)
    params[:, 0:2] *= 1.5                                   # centres move up to a few metres off their pixel
    params[:, 2] = math.log(4.0) + 0.3 * params[:, 2]        # lengths around 4 m: neighbours overlap
    params[:, 3] = math.log(2.0) + 0.3 * params[:, 3]
    return heatmap, params


def test_decode_inverts_encode_and_uses_the_grid_convention():
    h, w = 4, 8
    centres = pixel_centres(h, w, R)                                         # (h, w, 2)
    # pixel (row 1, col 5): x = -R + 5.5 * 2R/w, y = -R + 1.5 * 2R/h
    assert torch.allclose(centres[1, 5], torch.tensor([-R + 5.5 * 2 * R / w, -R + 1.5 * 2 * R / h]))
    g = torch.Generator().manual_seed(0)
    boxes = torch.cat([torch.rand(2, h, w, 2, generator=g) * 2 * R - R, torch.rand(2, h, w, 2, generator=g) * 4 + 1,
                       (torch.rand(2, h, w, 1, generator=g) * 2 - 1) * math.pi], -1)   # (2, h, w, 5)
    params = encode_box_params(boxes, centres).permute(0, 3, 1, 2)          # (2, 6, h, w)
    torch.testing.assert_close(decode_boxes(params, R), boxes, atol=1e-5, rtol=1e-5)


def test_nms_matches_shapely_brute_force():
    heatmap, params = random_header_output(1)
    k, n = 64, 80            # all 8 x 8 pixels enter NMS (k = max(pre_nms_topk, N) capped by the grid), N > k
    out = select_proposals(heatmap, params, R, num_queries=n, nms_iou=0.1, pre_nms_topk=40)
    boxes = decode_boxes(params, R).reshape(2, -1, 5)
    for b in range(2):
        logits = heatmap[b].flatten()
        top = torch.argsort(logits, descending=True)[:k].tolist()
        keep = brute_force_nms(boxes[b, top].numpy(), logits[top].numpy(), 0.1)
        n_keep = len(keep)
        assert 1 < n_keep < k                                                # the case is not trivial
        # survivors: exactly the brute-force set, in score order, flagged from_nms
        assert out["pixel"][b, :n_keep].tolist() == [top[i] for i in keep]
        assert out["from_nms"][b, :n_keep].all() and not out["from_nms"][b, n_keep:].any()
        # fillers: the suppressed candidates, best score first; then empty (invalid) queries
        suppressed = [top[i] for i in range(k) if i not in keep]
        assert out["pixel"][b, n_keep:k].tolist() == suppressed
        assert out["valid"][b, :k].all() and not out["valid"][b, k:].any()
        assert (out["pixel"][b, k:] == -1).all() and (out["boxes"][b, k:] == 0).all()
        torch.testing.assert_close(out["boxes"][b, :k], boxes[b, out["pixel"][b, :k]])
        torch.testing.assert_close(out["logits"][b, :k], logits[out["pixel"][b, :k]])
        torch.testing.assert_close(out["scores"][b, :k], torch.sigmoid(logits[out["pixel"][b, :k]]))


def test_top_n_keeps_the_best_survivors():
    heatmap, params = random_header_output(2)
    wide = select_proposals(heatmap, params, R, num_queries=64, nms_iou=0.1, pre_nms_topk=64)
    few = select_proposals(heatmap, params, R, num_queries=5, nms_iou=0.1, pre_nms_topk=64)
    assert few["boxes"].shape == (2, 5, 5)
    assert few["from_nms"].all() and few["valid"].all()
    torch.testing.assert_close(few["boxes"], wide["boxes"][:, :5])
    assert (few["scores"][:, :-1] >= few["scores"][:, 1:]).all()            # sorted by score


def test_hand_made_heatmap_recovers_its_objects():
    """Three peaks with exact boxes and a flat background: the three boxes come first, in peak order."""
    h = w = 16
    centres = pixel_centres(h, w, R)
    gt = torch.tensor([[-3.1, 2.2, 4.5, 1.9, 0.3], [4.0, -5.0, 5.0, 2.1, -1.2], [0.5, 6.0, 3.8, 1.7, 2.8]])
    params = encode_box_params(torch.tensor([0.0, 0.0, 4.0, 2.0, 0.0]).expand(h, w, 5), centres)
    heatmap = torch.full((1, 1, h, w), -5.0)
    for i, box in enumerate(gt):
        col, row = int((box[0] + R) // (2 * R / w)), int((box[1] + R) // (2 * R / h))
        heatmap[0, 0, row, col] = 3.0 - i
        params[row, col] = encode_box_params(box, centres[row, col])
    out = select_proposals(heatmap, params.permute(2, 0, 1)[None], R, num_queries=10, nms_iou=0.1,
                           pre_nms_topk=50)
    torch.testing.assert_close(out["boxes"][0, :3], gt, atol=1e-5, rtol=1e-5)
    assert out["valid"].all() and out["from_nms"][0, :3].all()


def test_grid_init():
    out = grid_proposals(2, 400, 40.0)
    assert out["valid"].all() and not out["from_nms"].any()
    xy = out["boxes"][0, :, :2]
    xs, ys = torch.unique(xy[:, 0]), torch.unique(xy[:, 1])
    assert len(xs) == len(ys) == 20                                          # paper: a 20 x 20 grid
    np.testing.assert_allclose(xs.numpy(), -40 + (np.arange(20) + 0.5) * 4.0, atol=1e-5)
    np.testing.assert_allclose(ys.numpy(), -40 + (np.arange(20) + 0.5) * 4.0, atol=1e-5)
    assert torch.allclose(out["boxes"][..., 2:4], torch.tensor(GRID_BOX_SIZE))
    assert (out["boxes"][..., 4] == 0).all() and (out["logits"] == 0).all()
    small = grid_proposals(1, 32, 25.6)                                      # 5 x 5 = 25 of 32 queries exist
    assert small["valid"].sum() == 25 and small["valid"][0, :25].all()
    assert (small["boxes"][0, 25:] == 0).all()


def test_header_shapes_init_and_no_gradient_into_proposals():
    cfg = tiny().model
    header = InitialPoseHeader(cfg)
    c = cfg.lidar.channels
    maps = [torch.randn(2, c, 12, 10), torch.randn(2, c, 6, 5), torch.randn(2, c, 3, 3)]
    out = header(maps)
    assert out["heatmap"].shape == (2, 1, 12, 10) and out["box_params"].shape == (2, 6, 12, 10)
    header.eval()
    zero = header([torch.zeros(1, c, 4, 4), torch.zeros(1, c, 2, 2), torch.zeros(1, c, 1, 1)])
    # the initial biases: prior probability 0.01 and a 4.5 m x 2 m box heading along +x
    prior = torch.sigmoid(header.score_out.bias)
    torch.testing.assert_close(prior, torch.tensor([0.01]))
    box = decode_boxes(header.box_out.bias.detach().view(1, 6, 1, 1), 1.0)[0, 0, 0]
    torch.testing.assert_close(box, torch.tensor([0.0, 0.0, 4.5, 2.0, 0.0]))
    assert zero["heatmap"].shape == (1, 1, 4, 4)
    props = select_proposals(out["heatmap"], out["box_params"], 25.6, 8, 0.1, 50)
    assert not props["boxes"].requires_grad and not props["logits"].requires_grad
    out["heatmap"].sum().backward()                                          # the header itself still learns
    assert header.score_out.weight.grad is not None


def test_bad_input():
    header = InitialPoseHeader(tiny().model)
    with pytest.raises(ValueError, match="3 LiDAR maps"):
        header([torch.zeros(1, 64, 4, 4)])


def test_direction_branch_turns_the_boxes_that_point_against_it():
    """face_direction negates (sin, cos) exactly where d . (cos, sin) < 0, so the decoded heading gains pi there and
    nothing else changes; the header with the branch returns d and boxes that agree with it."""
    gen = torch.Generator().manual_seed(0)
    params = torch.randn(2, 6, 5, 4, generator=gen, dtype=torch.float64)
    direction = torch.randn(2, 2, 5, 4, generator=gen, dtype=torch.float64)
    turned = face_direction(params, direction)
    before, after = decode_boxes(params, 10.0), decode_boxes(turned, 10.0)      # (2, 5, 4, 5)
    torch.testing.assert_close(after[..., :4], before[..., :4])
    against = (direction[:, 0] * params[:, 5] + direction[:, 1] * params[:, 4]) < 0   # by hand, per pixel
    assert 0 < against.sum() < against.numel()
    step = torch.remainder(after[..., 4] - before[..., 4], 2 * math.pi)
    torch.testing.assert_close(step[against], torch.full_like(step[against], math.pi))
    torch.testing.assert_close(after[..., 4][~against], before[..., 4][~against])
    # every turned box now faces d: d . (cos theta, sin theta) >= 0 at every pixel
    theta = after[..., 4]
    assert ((direction[:, 0] * torch.cos(theta) + direction[:, 1] * torch.sin(theta)) >= -1e-12).all()
    # the model: tiny has the branch (results/direction_head/README.md), the paper's header has none
    assert tiny().model.direction_head and not paper().model.direction_head
    cfg = tiny().model
    header = InitialPoseHeader(cfg)
    c = cfg.lidar.channels
    out = header([torch.randn(2, c, 12, 10), torch.randn(2, c, 6, 5), torch.randn(2, c, 3, 3)])
    assert out["direction"].shape == (2, 2, 12, 10)
    d, bp = out["direction"], out["box_params"]
    assert ((d[:, 0] * bp[:, 5] + d[:, 1] * bp[:, 4]) >= 0).all()
    (bp.sum() + d.sum()).backward()                                              # both branches learn
    assert header.box_out.weight.grad is not None and header.direction_out.weight.grad is not None
    without = dataclasses.replace(cfg, direction_head=False)
    assert "direction" not in InitialPoseHeader(without)([torch.randn(1, c, 8, 8), torch.randn(1, c, 4, 4),
                                                          torch.randn(1, c, 2, 2)])
