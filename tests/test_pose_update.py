"""Pose update: headings from finite differences against analytical tangents, no spinning when stationary,
the residual frames of detection and waypoints, rigid-motion equivariance, and the query-volume ablations."""
import math

import pytest
import torch

from minidetra.angles import wrap_angle
from minidetra.geometry import rotate
from minidetra.model import PoseUpdate, boxes_to_det, det_to_boxes, headings_from_waypoints
from minidetra.model.pose_update import HEADING_MIN_DISP, MIN_SCALE
from refinement_inputs import random_inputs, small_cfg


def angle_error(a, b):
    return wrap_angle(a - b).abs()


@pytest.mark.assignment("pose_update")
def test_headings_on_a_straight_path():
    alpha = 2.5
    s = torch.arange(1, 11, dtype=torch.float64)
    xy0 = torch.tensor([3.0, -1.0], dtype=torch.float64)
    waypoints = xy0 + (1.7 * s)[:, None] * torch.tensor([math.cos(alpha), math.sin(alpha)], dtype=torch.float64)
    heading = headings_from_waypoints(xy0, torch.tensor(0.0, dtype=torch.float64), waypoints)
    assert angle_error(heading, torch.full_like(heading, alpha)).max() < 1e-9


@pytest.mark.assignment("pose_update")
@pytest.mark.parametrize("direction", [1.0, -1.0])   # left and right turns
def test_headings_on_a_circle_match_the_analytical_tangent(direction):
    radius, step, phi0 = 15.0, 0.2, 0.3          # 3 m per step on a 15 m circle
    phi = phi0 + direction * step * torch.arange(0, 11, dtype=torch.float64)      # (11,) path angles
    path = torch.stack([radius * phi.cos(), radius * phi.sin()], -1)              # p_0 .. p_10
    tangent = phi + direction * math.pi / 2                                        # heading of d p / d phi
    heading = headings_from_waypoints(path[0], tangent[0], path[1:])
    # central differences are exact on a circle driven at constant speed
    assert angle_error(heading[:-1], tangent[1:-1]).max() < 1e-9
    # the last step uses a backward difference: the tangent half a step earlier
    assert angle_error(heading[-1], tangent[-1] - direction * step / 2) < 1e-9


@pytest.mark.assignment("pose_update")
def test_stationary_objects_keep_their_heading():
    g = torch.Generator().manual_seed(0)
    theta0 = torch.tensor([1.2, -3.0, 0.0])
    xy0 = torch.randn(3, 2, generator=g)
    jitter = (torch.rand(3, 10, 2, generator=g) - 0.5) * 0.3 * HEADING_MIN_DISP     # far below the threshold
    waypoints = (xy0[:, None] + jitter).requires_grad_(True)
    heading = headings_from_waypoints(xy0, theta0, waypoints)
    torch.testing.assert_close(heading, theta0[:, None].expand(3, 10))
    heading.sum().backward()
    assert torch.isfinite(waypoints.grad).all()


@pytest.mark.assignment("pose_update")
def test_stop_and_go_keeps_the_last_moving_heading():
    # drive 2 m per step along +y for 3 steps, stop for 4 steps, then drive along -x
    xy = [(0.0, 2.0 * s) for s in range(1, 4)] + [(0.0, 6.0)] * 4 + [(-2.0 * s, 6.0) for s in range(1, 4)]
    heading = headings_from_waypoints(torch.zeros(2), torch.tensor(0.0), torch.tensor(xy))
    up, left = math.pi / 2, math.pi
    # step 3: (p4 - p2) / 2 = 1 m along +y; steps 4-6: no displacement, keep "up"; step 7: (p8 - p6) / 2 along -x
    expected = torch.tensor([up, up, up, up, up, up, left, left, left, left])
    assert angle_error(heading, expected).max() < 1e-6


def test_det_round_trip():
    boxes = torch.tensor([[[1.0, -2.0, 4.5, 1.9, 0.4], [0.0, 3.0, 5.0, 2.1, -3.0]]])
    logits = torch.tensor([[0.3, -1.0]])
    back, back_logits = det_to_boxes(boxes_to_det(boxes, logits))
    torch.testing.assert_close(back, boxes)
    torch.testing.assert_close(back_logits, logits)


def zero_last_layers(update: PoseUpdate) -> None:
    with torch.no_grad():
        for mlp in (update.det_mlp, update.traj_mlp):
            mlp[-1].weight.zero_()
            mlp[-1].bias.zero_()


@pytest.mark.assignment("pose_update")
def test_zero_residual_keeps_poses_and_a_detection_shift_carries_the_trajectory():
    cfg = small_cfg()
    inp = random_inputs(cfg, seed=1)
    update = PoseUpdate(cfg)
    zero_last_layers(update)
    poses, det, out = update(inp["Q"], inp["poses"], inp["det"])
    torch.testing.assert_close(poses[..., :2], inp["poses"][..., :2])
    torch.testing.assert_close(det, inp["det"])
    # 1 m forward in the object's frame: the box moves along its heading and the trajectory moves with it
    with torch.no_grad():
        update.det_mlp[-1].bias[0] = 1.0
    poses2, det2, _ = update(inp["Q"], inp["poses"], inp["det"])
    theta = inp["det"][..., 4]
    forward = torch.stack([theta.cos(), theta.sin()], -1)                          # (B, N, 2)
    torch.testing.assert_close(det2[..., :2], inp["det"][..., :2] + forward)
    torch.testing.assert_close(poses2[..., :2], inp["poses"][..., :2] + forward[:, :, None, None])
    assert (out["scale"] >= MIN_SCALE).all()


def test_forecasting_gradients_do_not_move_the_detection():
    """The waypoints follow the new detection pose in value, but a loss on them alone leaves the detection MLP
    without gradient (each loss trains its own output), while a loss on the box reaches it."""
    cfg = small_cfg()
    inp = random_inputs(cfg, seed=4)
    update = PoseUpdate(cfg)
    _, _, out = update(inp["Q"], inp["poses"], inp["det"])
    weight = update.det_mlp[-1].weight
    g_traj, = torch.autograd.grad(out["traj"][..., :2].square().sum(), weight, retain_graph=True)
    assert torch.count_nonzero(g_traj) == 0
    g_box, = torch.autograd.grad(out["boxes"][..., :2].square().sum(), weight)
    assert torch.count_nonzero(g_box[:2]) > 0


@pytest.mark.assignment("pose_update")
def test_pose_update_is_equivariant_to_rigid_motions():
    cfg = small_cfg()
    inp = random_inputs(cfg, seed=2)
    update = PoseUpdate(cfg)
    angle, shift = 0.8, torch.tensor([5.0, -3.0])

    def move(xy):
        return rotate(xy, torch.tensor(angle)) + shift

    poses_m = torch.cat([move(inp["poses"][..., :2]), wrap_angle(inp["poses"][..., 2:] + angle)], -1)
    det_m = inp["det"].clone()
    det_m[..., :2], det_m[..., 4] = move(inp["det"][..., :2]), wrap_angle(inp["det"][..., 4] + angle)
    poses, det, out = update(inp["Q"], inp["poses"], inp["det"])
    poses2, det2, out2 = update(inp["Q"], poses_m, det_m)
    torch.testing.assert_close(poses2[..., :2], move(poses[..., :2]), atol=1e-4, rtol=1e-5)
    assert angle_error(poses2[..., 2], poses[..., 2] + angle).max() < 1e-4
    torch.testing.assert_close(det2[..., 2:4], det[..., 2:4])
    torch.testing.assert_close(out2["mode_logits"], out["mode_logits"])


@pytest.mark.assignment("pose_update")
def test_t0_pose_of_every_mode_is_the_detection():
    cfg = small_cfg()
    inp = random_inputs(cfg, seed=3)
    poses, det, out = PoseUpdate(cfg)(inp["Q"], inp["poses"], inp["det"])
    t0 = torch.cat([det[..., :2], wrap_angle(det[..., 4:5])], -1)                   # (B, N, 3)
    torch.testing.assert_close(poses[:, :, :, 0], t0[:, :, None].expand_as(poses[:, :, :, 0]))
    torch.testing.assert_close(out["traj"], poses[:, :, :, 1:])
    torch.testing.assert_close(out["boxes"][..., [0, 1, 4]], poses[:, :, 0, 0])


@pytest.mark.assignment("pose_update")
@pytest.mark.parametrize("query_modes,query_time", [(1, None), (None, 1), (1, 1)])
def test_smaller_query_volumes_still_give_F_modes_and_all_steps(query_modes, query_time):
    cfg = small_cfg(query_modes=query_modes, query_time=query_time)
    inp = random_inputs(cfg, seed=4)
    poses, det, out = PoseUpdate(cfg)(inp["Q"], inp["poses"], inp["det"])
    B, N = inp["det"].shape[:2]
    assert out["traj"].shape == (B, N, cfg.num_modes, cfg.future_steps, 3)
    assert out["scale"].shape == (B, N, cfg.num_modes, cfg.future_steps, 2)
    assert out["mode_logits"].shape == (B, N, cfg.num_modes)
    # the modes are different predictions, not copies of one
    assert (out["traj"][:, :, 0] - out["traj"][:, :, 1]).abs().max() > 1e-4
    assert (out["mode_logits"][..., 0] - out["mode_logits"][..., 1]).abs().max() > 1e-6


def test_bad_query_volume_config():
    with pytest.raises(ValueError, match="query_modes"):
        PoseUpdate(small_cfg(query_modes=2))
