"""Losses against hand-written formulas, torch.distributions, shapely and behavioural checks."""
import math

import numpy as np
import pytest
import torch
from shapely.geometry import Polygon

from minidetra.config import Config, LidarEncoderConfig, ModelConfig, get_config
from minidetra.geometry import box_corners, encode_box_params, pixel_centres
from minidetra.losses import (HungarianMatcher, detection_loss, focal_cost, forecasting_loss, heatmap_targets,
                              init_loss, laplace_nll, sigmoid_focal_loss, total_loss, winner_modes)
from minidetra.model.header import decode_boxes, face_direction

R = 8.0  # RoI half-size of the hand-made grids (m)


def config(**loss):
    cfg = Config(model=ModelConfig(lidar=LidarEncoderConfig(roi_half=R)))
    return cfg if not loss else Config(model=cfg.model, loss=type(cfg.loss)(**loss))


# ---------------------------------------------------------------------------------------------- focal
def test_focal_loss_matches_the_formula():
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(50, generator=gen, dtype=torch.float64) * 3
    y = (torch.rand(50, generator=gen) > 0.5).double()
    for alpha, gamma in ((0.25, 2.0), (0.5, 0.0), (None, 1.5)):
        p = 1 / (1 + np.exp(-x.numpy()))
        a = 1.0 if alpha is None else alpha
        b = 1.0 if alpha is None else 1 - alpha
        ref = -a * y.numpy() * (1 - p) ** gamma * np.log(p) - b * (1 - y.numpy()) * p ** gamma * np.log(1 - p)
        np.testing.assert_allclose(sigmoid_focal_loss(x, y, alpha, gamma).numpy(), ref, rtol=1e-10)
        assert math.isclose(float(sigmoid_focal_loss(x, y, alpha, gamma, "sum")), ref.sum(), rel_tol=1e-10)
        assert math.isclose(float(sigmoid_focal_loss(x, y, alpha, gamma, "mean")), ref.mean(), rel_tol=1e-10)
    # gamma = 0 and no alpha: plain binary cross-entropy
    bce = torch.nn.functional.binary_cross_entropy_with_logits(x, y, reduction="none")
    torch.testing.assert_close(sigmoid_focal_loss(x, y, None, 0.0), bce)
    # stable for large logits
    assert torch.isfinite(sigmoid_focal_loss(torch.tensor([200.0, -200.0]), torch.tensor([0.0, 1.0]))).all()
    torch.testing.assert_close(focal_cost(x), sigmoid_focal_loss(x, torch.ones_like(x))
                               - sigmoid_focal_loss(x, torch.zeros_like(x)))
    with pytest.raises(ValueError, match="same shape"):
        sigmoid_focal_loss(x, y[:3])


# ---------------------------------------------------------------------------------------------- Laplace
def test_laplace_nll_matches_torch_distributions():
    gen = torch.Generator().manual_seed(1)
    mu = torch.randn(4, 6, 2, generator=gen, dtype=torch.float64)
    target = torch.randn(4, 6, 2, generator=gen, dtype=torch.float64)
    scale = torch.rand(4, 6, 2, generator=gen, dtype=torch.float64) + 0.1
    valid = torch.rand(4, 6, generator=gen) > 0.3
    ref = -torch.distributions.Laplace(mu, scale).log_prob(target).sum(-1)   # (4, 6)
    torch.testing.assert_close(laplace_nll(mu, scale, target, valid, reduction="none"), ref * valid)
    torch.testing.assert_close(laplace_nll(mu, scale, target, valid, reduction="sum"), ref[valid].sum())
    torch.testing.assert_close(laplace_nll(mu, scale, target, valid), ref[valid].mean())
    # padded targets may hold anything, even NaN
    target_nan = target.clone()
    target_nan[~valid] = float("nan")
    torch.testing.assert_close(laplace_nll(mu, scale, target_nan, valid), ref[valid].mean())
    # tiny scales are clamped, so the loss stays finite
    assert torch.isfinite(laplace_nll(mu, torch.zeros_like(scale), target, valid))


# ---------------------------------------------------------------------------------------------- L_init
def square_header(h=8, w=8, logit=-4.0):
    """Header outputs of one scene: a constant heatmap, and at every pixel a 1 x 1 m square at its centre."""
    params = torch.zeros(1, 6, h, w, dtype=torch.float64)                  # dx = dy = log l = log w = 0
    params[:, 5] = 1.0                                                     # sin = 0, cos = 1: theta = 0
    heatmap = torch.full((1, 1, h, w), logit, dtype=torch.float64)
    return heatmap, params, pixel_centres(h, w, R, dtype=torch.float64)


def test_heatmap_targets_use_the_grid_convention():
    boxes = torch.tensor([[[-7.5, -7.5, 4, 2, 0], [3.1, -5.0, 4, 2, 0], [9.0, 0.0, 4, 2, 0], [0, 0, 4, 2, 0]]])
    valid = torch.tensor([[True, True, True, False]])
    target, row, col, used = heatmap_targets(boxes, valid, 8, 8, R)         # cell size 2 m
    assert used.tolist() == [[True, True, False, False]]                   # outside the grid; padding
    assert (row[0, :2].tolist(), col[0, :2].tolist()) == ([0, 1], [0, 5])  # row from y, col from x
    assert target.sum() == 2 and target[0, 0, 0, 0] == 1 and target[0, 0, 1, 5] == 1


def test_init_loss_by_hand():
    boxes = torch.tensor([[[-7.0, -7.0, 4.0, 2.0, 0.3], [3.1, -5.0, 3.0, 1.5, -1.0], [20.0, 0.0, 4, 2, 0]]],
                         dtype=torch.float64)
    batch = {"boxes": boxes, "boxes_valid": torch.ones(1, 3, dtype=torch.bool)}
    heatmap, params, centres = square_header()
    heatmap[0, 0, 0, 0] = 2.0                                              # the first object's pixel
    cfg = config()
    out = init_loss({"heatmap": heatmap, "box_params": params}, batch, cfg)
    # focal loss by hand: 2 positives, (0, 0) and (1, 5); every other pixel a negative; divided by 2
    p = torch.sigmoid(heatmap)[0, 0]
    tgt = torch.zeros(8, 8, dtype=torch.float64)
    tgt[0, 0] = tgt[1, 5] = 1
    fl = -(0.25 * tgt * (1 - p) ** 2 * torch.log(p) + 0.75 * (1 - tgt) * p ** 2 * torch.log(1 - p))
    torch.testing.assert_close(out["cls"], fl.sum() / 2)
    # IoU loss: decoded boxes are 1 x 1 m squares at the pixel centres (+0 offset); IoU by shapely
    ious = []
    for box, (r, c) in zip(boxes[0, :2], [(0, 0), (1, 5)]):
        sq = torch.tensor([*centres[r, c].tolist(), 1.0, 1.0, 0.0], dtype=torch.float64)
        pa, pb = Polygon(box_corners(sq).numpy()), Polygon(box_corners(box).numpy())
        ious.append(pa.intersection(pb).area / pa.union(pb).area)
    torch.testing.assert_close(out["iou"], torch.tensor(1 - np.mean(ious), dtype=torch.float64))
    torch.testing.assert_close(out["loss"], out["cls"] + out["iou"])
    # perfect box parameters at the positive pixels: IoU loss 0
    params[0, :, 0, 0] = encode_box_params(boxes[0, 0], centres[0, 0])
    params[0, :, 1, 5] = encode_box_params(boxes[0, 1], centres[1, 5])
    perfect = init_loss({"heatmap": heatmap, "box_params": params}, batch, cfg)
    assert perfect["iou"].item() < 1e-9


def test_init_loss_l1_term_tells_the_parametrisations_of_one_rectangle_apart():
    """(l, w, theta), (w, l, theta + pi/2) and (l, w, theta + pi) are one rectangle: the IoU loss is 0 for all
    three, while the L1 term (weight init_l1) is 0 only for the ground truth's own parametrisation, and equals the
    L1 distance of (x, y, l, w, sin, cos) computed by hand for the others. The paper's L_init has no such term."""
    gt = torch.tensor([[[-7.0, -7.0, 4.0, 2.0, 0.3]]], dtype=torch.float64)
    batch = {"boxes": gt, "boxes_valid": torch.ones(1, 1, dtype=torch.bool)}
    heatmap, params, centres = square_header()
    swapped = torch.tensor([-7.0, -7.0, 2.0, 4.0, 0.3 + math.pi / 2], dtype=torch.float64)
    flipped = torch.tensor([-7.0, -7.0, 4.0, 2.0, 0.3 - math.pi], dtype=torch.float64)
    cfg = config(init_l1=0.5)
    for box, by_hand in ((gt[0, 0], 0.0),
                         (swapped, 2 + 2 + abs(math.sin(0.3) - math.cos(0.3)) + abs(math.cos(0.3) + math.sin(0.3))),
                         (flipped, 2 * abs(math.sin(0.3)) + 2 * abs(math.cos(0.3)))):
        params[0, :, 0, 0] = encode_box_params(box, centres[0, 0])
        out = init_loss({"heatmap": heatmap, "box_params": params}, batch, cfg)
        assert out["iou"].item() < 1e-9                                   # the same rectangle
        torch.testing.assert_close(out["l1"], torch.tensor(by_hand, dtype=torch.float64))
        torch.testing.assert_close(out["loss"], out["cls"] + out["iou"] + 0.5 * out["l1"])
    assert config().loss.init_l1 == 0.0 and get_config("paper").loss.init_l1 == 0.0   # the paper's L_init
    assert get_config("tiny").loss.init_l1 > 0


def test_init_loss_direction_term_by_hand():
    """With the direction branch the box terms do not see the front (a box turned by pi costs nothing more than the
    ground truth), and the direction term is the L1 distance of d from (cos theta, sin theta), by hand."""
    gt = torch.tensor([[[-7.0, -7.0, 4.0, 2.0, 0.3]]], dtype=torch.float64)
    batch = {"boxes": gt, "boxes_valid": torch.ones(1, 1, dtype=torch.bool)}
    heatmap, params, centres = square_header()
    direction = torch.zeros(1, 2, 8, 8, dtype=torch.float64)
    direction[0, :, 0, 0] = torch.tensor([0.5, -0.25], dtype=torch.float64)
    cfg = config(init_l1=0.5, init_direction=2.0)
    by_hand_dir = abs(0.5 - math.cos(0.3)) + abs(-0.25 - math.sin(0.3))
    swapped = torch.tensor([-7.0, -7.0, 2.0, 4.0, 0.3 + math.pi / 2], dtype=torch.float64)
    for box, by_hand_l1 in ((gt[0, 0], 0.0), (gt[0, 0] - torch.tensor([0, 0, 0, 0, math.pi], dtype=torch.float64), 0.0),
                            (swapped, 2 + 2 + abs(math.sin(0.3) - math.cos(0.3)) + abs(math.cos(0.3) + math.sin(0.3)))):
        params[0, :, 0, 0] = encode_box_params(box, centres[0, 0])
        out = init_loss({"heatmap": heatmap, "box_params": params, "direction": direction}, batch, cfg)
        torch.testing.assert_close(out["l1"], torch.tensor(by_hand_l1, dtype=torch.float64))
        torch.testing.assert_close(out["dir"], torch.tensor(by_hand_dir, dtype=torch.float64))
        torch.testing.assert_close(out["loss"], out["cls"] + out["iou"] + 0.5 * out["l1"] + 2.0 * out["dir"])
    without = init_loss({"heatmap": heatmap, "box_params": params}, batch, cfg)
    assert without["dir"].item() == 0.0
    with pytest.raises(ValueError, match="direction must be"):
        init_loss({"heatmap": heatmap, "box_params": params, "direction": direction[:, :1]}, batch, cfg)


def test_no_box_term_turns_a_backward_box_but_the_direction_branch_does():
    """One pixel, one car, Adam from a box pointing backwards (theta_gt + pi, a little off). With the IoU and L1
    terms alone the box never turns round: turning means passing theta_gt + pi/2, where the IoU loss is worst. With
    the direction branch (d learns the heading; the header turns the box where d points against it) it does."""
    gt = torch.tensor([[[1.0, -2.0, 4.5, 1.9, 0.3]]], dtype=torch.float64)
    batch = {"boxes": gt, "boxes_valid": torch.ones(1, 1, dtype=torch.bool)}
    heatmap, params, centres = square_header(h=1, w=1)
    params[0, :, 0, 0] = encode_box_params(gt[0, 0] + torch.tensor([0.3, 0.2, 0.5, 0.3, math.pi + 0.2],
                                                                   dtype=torch.float64), centres[0, 0])
    cfg = config(init_l1=0.2, init_direction=1.0)
    errors = {}
    for branch in (False, True):
        p = params.clone().requires_grad_(True)
        d = torch.tensor([[[[-0.9]], [[-0.2]]]], dtype=torch.float64, requires_grad=True)   # points backwards too
        opt = torch.optim.Adam([p, d] if branch else [p], lr=0.01)
        for _ in range(400):
            header = {"heatmap": heatmap, "box_params": face_direction(p, d) if branch else p}
            if branch:
                header["direction"] = d
            loss = init_loss(header, batch, cfg)["loss"]
            opt.zero_grad()
            loss.backward()
            opt.step()
        with torch.no_grad():
            theta = decode_boxes(face_direction(p, d) if branch else p, R)[0, 0, 0, 4]
        errors[branch] = abs(math.remainder(float(theta) - 0.3, 2 * math.pi))
    assert errors[False] > math.radians(150)          # stuck pointing backwards
    assert errors[True] < math.radians(5)             # turned round


def test_init_loss_without_objects_has_a_gradient():
    heatmap = torch.zeros(2, 1, 4, 4, requires_grad=True)
    params = torch.zeros(2, 6, 4, 4, requires_grad=True)
    batch = {"boxes": torch.zeros(2, 0, 5), "boxes_valid": torch.zeros(2, 0, dtype=torch.bool)}
    out = init_loss({"heatmap": heatmap, "box_params": params}, batch, config())
    out["loss"].backward()
    assert out["iou"].item() == 0 and out["num_pos"].item() == 0
    assert heatmap.grad.abs().sum() > 0 and torch.isfinite(params.grad).all()


# ---------------------------------------------------------------------------------------------- L_det
def test_detection_loss_by_hand():
    gt = torch.tensor([[[0.0, 0.0, 4.0, 2.0, 0.0], [5.0, 5.0, 3.0, 1.5, 1.0]]], dtype=torch.float64)
    boxes = torch.tensor([[[5.2, 4.9, 3.1, 1.4, 1.1], [9.0, 9.0, 1, 1, 0], [0.3, 0.1, 4.2, 2.0, 0.1],
                           [1, 1, 1, 1, 0]]], dtype=torch.float64)
    logits = torch.tensor([[1.0, -1.0, 0.5, 3.0]], dtype=torch.float64)
    valid = torch.tensor([[True, True, True, False]])                      # query 3 is padding
    matches = [(torch.tensor([0, 2]), torch.tensor([1, 0]))]
    cfg = config()
    out = detection_loss({"boxes": boxes, "logits": logits}, {"boxes": gt}, matches, cfg, valid)
    p = torch.sigmoid(logits[0, :3])
    tgt = torch.tensor([1.0, 0.0, 1.0], dtype=torch.float64)
    fl = -(0.25 * tgt * (1 - p) ** 2 * torch.log(p) + 0.75 * (1 - tgt) * p ** 2 * torch.log(1 - p))
    torch.testing.assert_close(out["cls"], fl.sum() / 2)
    l1, giou = 0.0, 0.0
    for n, m in ((0, 1), (2, 0)):
        a, b = boxes[0, n].tolist(), gt[0, m].tolist()
        va, vb = a[:4] + [math.sin(a[4]), math.cos(a[4])], b[:4] + [math.sin(b[4]), math.cos(b[4])]
        l1 += sum(abs(x - y) for x, y in zip(va, vb))
        pa, pb = Polygon(box_corners(boxes[0, n]).numpy()), Polygon(box_corners(gt[0, m]).numpy())
        union, hull = pa.union(pb).area, pa.union(pb).convex_hull.area
        giou += 1 - (pa.intersection(pb).area / union - (hull - union) / hull)
    assert math.isclose(out["l1"].item(), l1 / 2, rel_tol=1e-9)
    assert math.isclose(out["giou"].item(), giou / 2, rel_tol=1e-9)
    torch.testing.assert_close(out["loss"], out["cls"] + 0.01 * out["l1"] + 0.1 * out["giou"])


# ---------------------------------------------------------------------------------------------- L_for
def forecasting_case(F=3, Tf=4):
    """One object, one matched prediction (a true positive), modes at lateral offsets 0, 1.5 and -3 m."""
    gt_box = torch.tensor([[[0.0, 0.0, 4.0, 2.0, 0.0]]], dtype=torch.float64)
    steps = torch.arange(1, Tf + 1, dtype=torch.float64)
    future = torch.stack([steps * 2.0, torch.zeros(Tf, dtype=torch.float64), torch.zeros(Tf, dtype=torch.float64)], -1)
    offsets = torch.tensor([1.5, 0.2, -3.0], dtype=torch.float64)[:F]
    traj = future[None, None, None].repeat(1, 1, F, 1, 1)                  # (1, 1, F, Tf, 3)
    traj[..., 1] += offsets[None, None, :, None]
    block = {"boxes": gt_box.clone() + torch.tensor([0.1, 0.0, 0.0, 0.0, 0.0], dtype=torch.float64),
             "traj": traj.requires_grad_(True),
             "scale": torch.full((1, 1, F, Tf, 2), 0.7, dtype=torch.float64).requires_grad_(True),
             "mode_logits": torch.tensor([[[0.3, -0.2, 1.0]]], dtype=torch.float64).requires_grad_(True)}
    batch = {"boxes": gt_box, "futures": future[None, None].clone(),
             "future_valid": torch.ones(1, 1, Tf, dtype=torch.bool)}
    return block, batch, [(torch.tensor([0]), torch.tensor([0]))]


def test_wta_supervises_only_the_closest_mode():
    block, batch, matches = forecasting_case()
    out = forecasting_loss(block, batch, matches, config())
    # mode 1 (0.2 m off) wins; the expected value from torch.distributions and cross-entropy by hand
    mu, target = block["traj"][0, 0, 1, :, :2], batch["futures"][0, 0, :, :2]
    nll = -torch.distributions.Laplace(mu, block["scale"][0, 0, 1]).log_prob(target).sum(-1).mean()
    ce = -torch.log_softmax(block["mode_logits"][0, 0], -1)[1]
    torch.testing.assert_close(out["nll"], nll)
    torch.testing.assert_close(out["cls"], ce)
    out["loss"].backward()
    grad_mu = block["traj"].grad[0, 0, ..., :2].abs().sum((-1, -2))        # (F,)
    grad_scale = block["scale"].grad[0, 0].abs().sum((-1, -2))             # (F,)
    assert grad_mu[1] > 0 and grad_mu[0] == 0 and grad_mu[2] == 0
    assert grad_scale[1] > 0 and grad_scale[0] == 0 and grad_scale[2] == 0
    assert (block["traj"].grad[..., 2] == 0).all()                         # headings are not supervised


@pytest.mark.assignment("wta_loss")
def test_winner_uses_only_valid_steps():
    mu = torch.zeros(1, 2, 3, 2)
    mu[0, 1, 2] = 100.0                                                    # mode 1 is far off at step 2 only
    mu[0, 0] += 1.0                                                        # mode 0 is 1.4 m off everywhere
    target = torch.zeros(1, 3, 2)
    assert winner_modes(mu, target, torch.ones(1, 3, dtype=torch.bool)).item() == 0
    assert winner_modes(mu, target, torch.tensor([[True, True, False]])).item() == 1


def test_invalid_steps_and_non_tp_detections_are_ignored():
    block, batch, matches = forecasting_case()
    cfg = config()
    batch["future_valid"][0, 0, 2:] = False
    reference = forecasting_loss(block, batch, matches, cfg)
    batch["futures"][0, 0, 2:] = float("nan")                              # unknown steps hold garbage
    out = forecasting_loss(block, batch, matches, cfg)
    torch.testing.assert_close(out["loss"], reference["loss"])
    mu, target = block["traj"][0, 0, 1, :2, :2], batch["futures"][0, 0, :2, :2]
    nll = -torch.distributions.Laplace(mu, block["scale"][0, 0, 1, :2]).log_prob(target).sum(-1).mean()
    torch.testing.assert_close(out["nll"], nll)
    # a detection with IoU <= tp_iou with its match is not a true positive: no forecasting loss
    far = dict(block, boxes=batch["boxes"] + torch.tensor([3.0, 0, 0, 0, 0], dtype=torch.float64))
    zero = forecasting_loss(far, batch, matches, cfg)
    assert zero["loss"].item() == 0 and float(zero["num_tp"]) == 0
    zero["loss"].backward()                                                # still differentiable
    # ... and the threshold is the config's
    loose = forecasting_loss(far, batch, matches, config(tp_iou=0.0))
    assert float(loose["num_tp"]) == 1


# ---------------------------------------------------------------------------------------------- total
def make_outputs(B=2, N=6, F=3, Tf=4, h=8, w=8, blocks=2, seed=0):
    gen = torch.Generator().manual_seed(seed)
    header = {"heatmap": torch.randn(B, 1, h, w, generator=gen), "box_params": torch.randn(B, 6, h, w, generator=gen)}
    out_blocks = [None]
    for _ in range(blocks + 1):
        boxes = torch.cat([torch.rand(B, N, 2, generator=gen) * 12 - 6, torch.rand(B, N, 2, generator=gen) * 2 + 1.5,
                           torch.rand(B, N, 1, generator=gen) * 6 - 3], -1)
        out_blocks.append({"boxes": boxes, "logits": torch.randn(B, N, generator=gen),
                           "traj": torch.randn(B, N, F, Tf, 3, generator=gen) * 3,
                           "scale": torch.rand(B, N, F, Tf, 2, generator=gen) + 0.5,
                           "mode_logits": torch.randn(B, N, F, generator=gen)})
    out_blocks = out_blocks[1:]
    out_blocks[0]["scale"] = None
    return {"header": header, "blocks": out_blocks, "query_valid": torch.ones(B, N, dtype=torch.bool)}


def make_batch(B=2, M=3, Tf=4, seed=1):
    gen = torch.Generator().manual_seed(seed)
    boxes = torch.cat([torch.rand(B, M, 2, generator=gen) * 12 - 6, torch.rand(B, M, 2, generator=gen) * 2 + 1.5,
                       torch.rand(B, M, 1, generator=gen) * 6 - 3], -1)
    futures = boxes[:, :, None, [0, 1, 4]] + torch.cumsum(torch.randn(B, M, Tf, 3, generator=gen), 2)
    valid = torch.ones(B, M, dtype=torch.bool)
    valid[1, 2] = False
    future_valid = valid[..., None].repeat(1, 1, Tf)
    future_valid[0, 0, -1] = False
    return {"boxes": boxes, "boxes_valid": valid, "futures": futures, "future_valid": future_valid}


def test_total_loss_terms_and_sum():
    outputs, batch = make_outputs(), make_batch()
    cfg = config()
    loss, terms = total_loss(outputs, batch, cfg)
    expected = terms["init"] + sum(terms[f"block{i}/det"] + 0.1 * terms[f"block{i}/for"] for i in (1, 2))
    torch.testing.assert_close(loss.detach(), expected)
    assert "block0/det" not in terms and "block3/det" not in terms
    # each block's terms equal the per-block losses with that block's own matching
    matches = HungarianMatcher.from_config(cfg.loss)(outputs["blocks"][2]["boxes"], outputs["blocks"][2]["logits"],
                                                     batch["boxes"], batch["boxes_valid"])
    det = detection_loss(outputs["blocks"][2], batch, matches, cfg, outputs["query_valid"])
    torch.testing.assert_close(terms["block2/det"], det["loss"])


def test_total_loss_on_empty_scenes():
    outputs = make_outputs()
    for leaf in [outputs["header"]["heatmap"], outputs["blocks"][1]["logits"], outputs["blocks"][1]["traj"]]:
        leaf.requires_grad_(True)
    batch = make_batch()
    batch["boxes_valid"][:] = False
    batch["future_valid"][:] = False
    loss, terms = total_loss(outputs, batch, config())
    loss.backward()
    assert torch.isfinite(loss) and all(torch.isfinite(v) for v in terms.values())
    assert float(terms["block1/for"]) == 0 and float(terms["init/iou"]) == 0
    assert outputs["blocks"][1]["logits"].grad.abs().sum() > 0             # negatives still pull scores down


def test_total_loss_decreases_when_predictions_move_toward_targets():
    torch.manual_seed(0)
    outputs, batch = make_outputs(blocks=1), make_batch()
    # three queries start near the objects (true positives), so all of L_init, L_det and L_for are active
    outputs["blocks"][1]["boxes"][:, :3] = batch["boxes"] + 0.2 * torch.randn(2, 3, 5)
    leaves = [outputs["header"]["heatmap"], outputs["header"]["box_params"]]
    leaves += [outputs["blocks"][1][k] for k in ("boxes", "logits", "traj", "scale", "mode_logits")]
    for leaf in leaves:
        leaf.requires_grad_(True)
    opt = torch.optim.Adam(leaves, lr=0.05)
    cfg = config()
    history = []
    for _ in range(40):
        loss, terms = total_loss(outputs, batch, cfg)
        opt.zero_grad()
        loss.backward()
        opt.step()
        with torch.no_grad():
            outputs["blocks"][1]["scale"].clamp_(min=0.05)
        history.append(terms)
    first, last = history[0], history[-1]
    assert float(first["block1/num_tp"]) >= 3 and float(last["block1/num_tp"]) >= 3
    for name in ("total", "init", "block1/det", "block1/for"):
        assert last[name] < 0.6 * first[name], name
