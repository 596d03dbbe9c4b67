"""Tests of the LiDAR encoder (issue 3): voxelization, dynamic convolution, deformable attention, the encoder.

Every check compares against something independent: a Python loop over points, `F.conv2d`, bilinear
interpolation written out by hand, per-sample evaluation, or hand-computed cases.
"""
from __future__ import annotations

import dataclasses
import math

import pytest
import torch
import torch.nn.functional as F

from minidetra.config import LidarEncoderConfig, get_config
from minidetra.lidar import LidarEncoder, MSDeformAttn, bev_centroids, flatten_levels, ms_deform_sample
from minidetra.lidar.backbone import DOWNSAMPLE_LAYERS, LidarBackbone
from minidetra.lidar.dynamic_conv import DynamicConv2d
from minidetra.lidar.voxelize import HEIGHT_SCALE, TIME_SCALE, PointNetVoxelizer, bev_cell_index

SMALL = LidarEncoderConfig(roi_half=3.2, voxel_size=0.4, channels=8, pointnet_hidden=6)   # 16 x 16 grid


def random_points(B: int, P: int, half: float, gen: torch.Generator) -> torch.Tensor:
    """(B, P, 4) points with x, y uniform in [-half, half], z in [-0.5, 2.5] m, t in [-0.4, 0] s."""
    u = torch.rand(B, P, 4, generator=gen, dtype=torch.float64)
    return torch.stack([(2 * u[..., 0] - 1) * half, (2 * u[..., 1] - 1) * half,
                        3 * u[..., 2] - 0.5, -0.4 * u[..., 3]], dim=-1)


def small_voxelizer(seed: int = 0) -> PointNetVoxelizer:
    torch.manual_seed(seed)
    return PointNetVoxelizer(SMALL).double()


# ---------------------------------------------------------------------------------------------------------
# Voxelization + PointNet
# ---------------------------------------------------------------------------------------------------------
def naive_voxelize(vox: PointNetVoxelizer, points: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """A Python loop over points: find the cell with math.floor, run the MLP on one point, add it in."""
    R, v, L = SMALL.roi_half, SMALL.voxel_size, SMALL.grid_size
    B, P, _ = points.shape
    grid = torch.zeros(B, SMALL.channels, L, L, dtype=points.dtype)
    for b in range(B):
        for p in range(P):
            x, y, z, t = points[b, p].tolist()
            j, i = math.floor((x + R) / v), math.floor((y + R) / v)
            if not valid[b, p] or not (0 <= i < L and 0 <= j < L):
                continue
            xc, yc = -R + (j + 0.5) * v, -R + (i + 0.5) * v
            inp = torch.tensor([x / R, y / R, z / HEIGHT_SCALE, t / TIME_SCALE, (x - xc) / v, (y - yc) / v],
                               dtype=points.dtype)
            grid[b, :, i, j] += vox.mlp(inp)
    return grid


def test_voxelize_matches_python_loop():
    gen = torch.Generator().manual_seed(1)
    points = random_points(2, 150, 4.0, gen)          # some points lie outside the 3.2 m RoI
    valid = torch.rand(2, 150, generator=gen) > 0.2
    vox = small_voxelizer()
    with torch.no_grad():
        torch.testing.assert_close(vox(points, valid), naive_voxelize(vox, points, valid))


def test_sum_aggregation_is_invariant_to_point_order():
    gen = torch.Generator().manual_seed(2)
    points = random_points(2, 400, 3.0, gen)
    valid = torch.ones(2, 400, dtype=torch.bool)
    perm = torch.randperm(400, generator=gen)
    vox = small_voxelizer()
    with torch.no_grad():
        torch.testing.assert_close(vox(points[:, perm], valid), vox(points, valid))


def test_padded_and_out_of_roi_points_change_nothing():
    gen = torch.Generator().manual_seed(3)
    R = SMALL.roi_half
    points = random_points(1, 100, 3.0, gen)
    valid = torch.ones(1, 100, dtype=torch.bool)
    eps = 1e-6
    # just outside each edge: none may be clamped or wrapped into an edge cell; x = R itself is outside [-R, R)
    outside = torch.tensor([[R + eps, 0.0, 0.5, 0.0], [-R - eps, 1.0, 0.5, 0.0], [0.5, R + eps, 0.5, 0.0],
                            [0.5, -R - eps, 0.5, 0.0], [R, R, 0.5, 0.0], [-R - eps, -R - eps, 0.5, 0.0],
                            [3 * R, 0.1, 0.5, 0.0]], dtype=torch.float64)[None]
    padded = random_points(1, 20, 3.0, gen)             # inside the RoI, but marked invalid
    more_points = torch.cat([points, outside, padded], dim=1)
    more_valid = torch.cat([valid, torch.ones(1, 7, dtype=torch.bool), torch.zeros(1, 20, dtype=torch.bool)], 1)
    vox = small_voxelizer()
    with torch.no_grad():
        torch.testing.assert_close(vox(more_points, more_valid), vox(points, valid), rtol=0, atol=0)
    _, _, inside = bev_cell_index(outside[0, :, :2], R, SMALL.voxel_size)
    assert not inside.any()


def test_edge_points_land_in_edge_cells():
    R, v, L = SMALL.roi_half, SMALL.voxel_size, SMALL.grid_size
    xy = torch.tensor([[-R, -R], [R - 1e-4, R - 1e-4], [-R + 1.5 * v, R - 0.5 * v]], dtype=torch.float64)
    row, col, inside = bev_cell_index(xy, R, v)
    assert inside.all()
    assert row.tolist() == [0, L - 1, L - 1] and col.tolist() == [0, L - 1, 1]


def test_voxelizer_rejects_bad_input():
    vox = small_voxelizer()
    with pytest.raises(ValueError, match="points must be"):
        vox(torch.zeros(2, 10, 3, dtype=torch.float64), torch.ones(2, 10, dtype=torch.bool))
    with pytest.raises(ValueError, match="points_valid"):
        vox(torch.zeros(2, 10, 4, dtype=torch.float64), torch.ones(2, 10))


# ---------------------------------------------------------------------------------------------------------
# Dynamic convolution
# ---------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("stride", [1, 2])
def test_dynamic_conv_with_one_kernel_is_an_ordinary_conv(stride):
    torch.manual_seed(0)
    conv = DynamicConv2d(5, 7, 3, stride, num_kernels=1, bias=True).double()
    with torch.no_grad():
        conv.bias.normal_()
    x = torch.randn(3, 5, 9, 10, dtype=torch.float64)
    expected = F.conv2d(x, conv.weight[0], conv.bias[0], stride=stride, padding=1)
    torch.testing.assert_close(conv(x), expected)


def test_dynamic_conv_batched_equals_per_sample_mixture():
    torch.manual_seed(0)
    conv = DynamicConv2d(4, 6, 3, 2, num_kernels=3, temperature=0.5, bias=True).double()
    with torch.no_grad():
        conv.bias.normal_()
    x = torch.randn(4, 4, 8, 8, dtype=torch.float64)
    out = conv(x)
    pi = conv.mixing_weights(x)                                      # (B, K)
    torch.testing.assert_close(pi.sum(-1), torch.ones(4, dtype=torch.float64))
    assert pi.std(dim=0).max() > 1e-4                                # the mixture really differs per sample
    for b in range(4):
        weight = sum(pi[b, k] * conv.weight[k] for k in range(3))    # mix by hand, then an ordinary conv
        bias = sum(pi[b, k] * conv.bias[k] for k in range(3))
        torch.testing.assert_close(out[b:b + 1], F.conv2d(x[b:b + 1], weight, bias, stride=2, padding=1))
        torch.testing.assert_close(out[b:b + 1], conv(x[b:b + 1]))


# ---------------------------------------------------------------------------------------------------------
# Multi-scale deformable attention
# ---------------------------------------------------------------------------------------------------------
def bilinear_by_hand(image: torch.Tensor, u: float, v: float) -> torch.Tensor:
    """image (dh, H, W); (u, v) in [-1, 1] grid coordinates, align_corners=False, zeros outside."""
    _, H, W = image.shape
    px, py = (u + 1) / 2 * W - 0.5, (v + 1) / 2 * H - 0.5     # continuous pixel coordinates (cell centres)
    x0, y0 = math.floor(px), math.floor(py)
    out = torch.zeros(image.shape[0], dtype=image.dtype)
    for yi in (y0, y0 + 1):
        for xi in (x0, x0 + 1):
            w = (1 - abs(px - xi)) * (1 - abs(py - yi))
            if 0 <= xi < W and 0 <= yi < H:
                out += w * image[:, yi, xi]
    return out


@pytest.mark.assignment("deformable_sampling")
def test_ms_deform_sample_matches_naive_loop():
    gen = torch.Generator().manual_seed(0)
    B, Q, heads, dh, points = 2, 3, 2, 3, 2
    shapes = [(4, 5), (2, 3)]
    S = sum(h * w for h, w in shapes)
    values = torch.randn(B, S, heads, dh, generator=gen, dtype=torch.float64)
    loc = torch.rand(B, Q, heads, len(shapes), points, 2, generator=gen, dtype=torch.float64) * 2.6 - 1.3
    weights = torch.rand(B, Q, heads, len(shapes), points, generator=gen, dtype=torch.float64)
    out = ms_deform_sample(values, shapes, loc, weights)
    assert out.shape == (B, Q, heads * dh)
    for b in range(B):
        for q in range(Q):
            for h in range(heads):
                acc = torch.zeros(dh, dtype=torch.float64)
                start = 0
                for l, (H, W) in enumerate(shapes):
                    image = values[b, start:start + H * W, h].T.reshape(dh, H, W)   # row-major cells
                    for k in range(points):
                        u, v = loc[b, q, h, l, k].tolist()
                        acc += weights[b, q, h, l, k] * bilinear_by_hand(image, u, v)
                    start += H * W
                torch.testing.assert_close(out[b, q, h * dh:(h + 1) * dh], acc)


def test_ms_deform_sample_rejects_bad_shapes():
    values = torch.zeros(1, 10, 2, 3)
    with pytest.raises(ValueError, match="cover"):
        ms_deform_sample(values, [(3, 3)], torch.zeros(1, 1, 2, 1, 1, 2), torch.zeros(1, 1, 2, 1, 1))


def test_attention_weights_sum_to_one_per_head():
    torch.manual_seed(0)
    attn = MSDeformAttn(16, heads=4, levels=3, points=2)
    with torch.no_grad():                                     # leave the uniform initialisation
        attn.attention_weights.weight.normal_()
    query = torch.randn(2, 7, 16)
    loc, weights = attn.sampling(query, torch.rand(2, 7, 2) * 2 - 1, [(8, 8), (4, 4), (2, 2)])
    assert loc.shape == (2, 7, 4, 3, 2, 2) and weights.shape == (2, 7, 4, 3, 2)
    torch.testing.assert_close(weights.sum(dim=(-2, -1)), torch.ones(2, 7, 4))
    assert weights.std() > 1e-3


@pytest.mark.assignment("deformable_sampling")
def test_msdeformattn_offset_of_one_cell_reads_the_neighbouring_cell():
    """Hand-made case: one head, one level, one point, offset (+1, 0) cells from a cell centre, identity
    projections -> the output is the value of the cell one column to the right (zero past the edge)."""
    d, H, W = 3, 4, 5
    attn = MSDeformAttn(d, heads=1, levels=1, points=1).double()
    with torch.no_grad():
        attn.sampling_offsets.weight.zero_()
        attn.sampling_offsets.bias.copy_(torch.tensor([1.0, 0.0]))
        for lin in (attn.value_proj, attn.output_proj):
            lin.weight.copy_(torch.eye(d))
            lin.bias.zero_()
    values = torch.randn(1, H * W, d, dtype=torch.float64)
    rows, cols = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64),
                                indexing="ij")
    ref = torch.stack([(2 * cols + 1) / W - 1, (2 * rows + 1) / H - 1], -1).reshape(1, H * W, 2)   # centres
    out = attn(torch.randn(1, H * W, d, dtype=torch.float64), ref, values, [(H, W)])
    grid = values[0].reshape(H, W, d)
    expected = torch.cat([grid[:, 1:], torch.zeros(H, 1, d, dtype=torch.float64)], dim=1).reshape(H * W, d)
    torch.testing.assert_close(out[0], expected)


# ---------------------------------------------------------------------------------------------------------
# The encoder
# ---------------------------------------------------------------------------------------------------------
def tiny_cfg() -> LidarEncoderConfig:
    return get_config("tiny").model.lidar


def test_bev_centroids_follow_the_grid_convention():
    R, v = SMALL.roi_half, SMALL.voxel_size
    c = bev_centroids(R, SMALL.grid_size)                        # (L * W, 2)
    L = SMALL.grid_size
    for i, j in [(0, 0), (0, 5), (7, 2), (L - 1, L - 1)]:
        torch.testing.assert_close(c[i * L + j], torch.tensor([-R + (j + 0.5) * v, -R + (i + 0.5) * v]))
    row, col, inside = bev_cell_index(c.double(), R, v)          # each centre lies in its own cell
    assert inside.all()
    assert torch.equal(row * L + col, torch.arange(L * L))


def test_encoder_shapes_and_centroids():
    cfg = tiny_cfg()
    torch.manual_seed(0)
    enc = LidarEncoder(cfg).eval()
    gen = torch.Generator().manual_seed(0)
    points = random_points(2, 500, cfg.roi_half, gen).float()
    with torch.no_grad():
        out = enc(points, torch.ones(2, 500, dtype=torch.bool))
    L, R, v = cfg.grid_size, cfg.roi_half, cfg.voxel_size
    for f, c, s in zip(out["maps"], out["centroids"], (4, 8, 16)):
        assert f.shape == (2, cfg.channels, L // s, L // s)
        assert c.shape == ((L // s) ** 2, 2)
        assert torch.isfinite(f).all()
        i, j = L // s - 1, 1                                     # top row, second column
        torch.testing.assert_close(c[i * (L // s) + j], torch.tensor([-R + 1.5 * v * s, R - 0.5 * v * s]))


def test_flattened_tokens_are_in_centroid_order():
    maps = [torch.randn(2, 3, 4, 4), torch.randn(2, 3, 2, 2)]
    tokens, shapes = flatten_levels(maps)
    assert tokens.shape == (2, 20, 3) and shapes == [(4, 4), (2, 2)]
    torch.testing.assert_close(tokens[1, 2 * 4 + 3], maps[0][1, :, 2, 3])     # level 0, cell (i=2, j=3)
    torch.testing.assert_close(tokens[0, 16 + 1 * 2 + 0], maps[1][0, :, 1, 0])  # level 1, cell (i=1, j=0)


def test_encoder_ignores_padded_points():
    cfg = dataclasses.replace(SMALL, roi_half=6.4)              # 32 x 32 grid
    torch.manual_seed(0)
    enc = LidarEncoder(cfg).eval()
    gen = torch.Generator().manual_seed(6)
    points = random_points(2, 200, 6.0, gen).float()
    padded = torch.cat([points, random_points(2, 50, 6.0, gen).float()], dim=1)
    valid = torch.cat([torch.ones(2, 200, dtype=torch.bool), torch.zeros(2, 50, dtype=torch.bool)], dim=1)
    with torch.no_grad():
        a = enc(points, torch.ones(2, 200, dtype=torch.bool))["maps"]
        b = enc(padded, valid)["maps"]
    for x, y in zip(a, b):
        torch.testing.assert_close(x, y, rtol=0, atol=0)


def test_encoder_batched_equals_per_sample():
    """In eval mode, scenes must not influence each other (dynamic conv runs the batch as groups)."""
    cfg = dataclasses.replace(SMALL, roi_half=6.4)              # 32 x 32 grid
    torch.manual_seed(0)
    enc = LidarEncoder(cfg).eval()
    gen = torch.Generator().manual_seed(4)
    points = random_points(3, 300, 6.0, gen).float()
    valid = torch.rand(3, 300, generator=gen) > 0.3
    with torch.no_grad():
        batched = enc(points, valid)["maps"]
        single = [enc(points[b:b + 1], valid[b:b + 1])["maps"] for b in range(3)]
    for s in range(3):
        torch.testing.assert_close(batched[s], torch.cat([m[s] for m in single]), atol=1e-5, rtol=1e-4)


def test_gradients_reach_every_parameter():
    cfg = tiny_cfg()
    torch.manual_seed(0)
    enc = LidarEncoder(cfg).train()
    gen = torch.Generator().manual_seed(5)
    points = random_points(2, 3000, cfg.roi_half, gen).float()
    out = enc(points, torch.ones(2, 3000, dtype=torch.bool))
    target = [torch.randn(m.shape, generator=gen) for m in out["maps"]]
    sum((m * t).sum() for m, t in zip(out["maps"], target)).backward()
    for name, p in enc.named_parameters():
        assert p.grad is not None, f"{name} has no gradient"
        assert p.grad.abs().sum() > 0, f"{name} has an all-zero gradient"


def test_paper_preset_builds_with_the_expected_parameter_count():
    cfg = get_config("paper").model.lidar
    assert cfg.grid_size == 800
    enc = LidarEncoder(cfg)
    C, K, h = cfg.channels, cfg.dynamic_kernels, max(4, cfg.channels // cfg.dynamic_reduction)
    hs = max(4, C // cfg.se_reduction)
    # the backbone counted by hand: stem, then 10 residual layers (two dynamic convs, two BNs, SE, shortcut)
    dyn = K * C * C * 9 + (C * h + h) + (h * K + K)
    res = 2 * dyn + 2 * (2 * C) + (C * hs + hs) + (hs * C + C)
    expected = 3 * (C * C * 9 + 2 * C) + cfg.num_res_layers * res + len(DOWNSAMPLE_LAYERS) * (C * C + 2 * C)
    backbone = sum(p.numel() for p in enc.backbone.parameters())
    assert backbone == expected
    total = sum(p.numel() for p in enc.parameters())
    assert total > backbone and [c.shape[0] for c in enc.centroids] == [200 ** 2, 100 ** 2, 50 ** 2]


def test_encoder_rejects_a_grid_not_divisible_by_16():
    with pytest.raises(ValueError, match="divisible by 16"):
        LidarEncoder(dataclasses.replace(SMALL, roi_half=3.0))
    with pytest.raises(ValueError, match="residual layers"):
        LidarBackbone(8, num_layers=5)
