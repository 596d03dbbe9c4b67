"""Attention layers of the refinement transformer: factorized self-attention == masked joint attention (checked
against torch's nn.MultiheadAttention), kNN selection == brute force, and the cross-attentions only touch the
time steps they should."""
import math

import pytest
import torch
from torch import nn

from minidetra.model.attention import (ModeSelfAttention, MultiHeadAttention, ObjectSelfAttention,
                                       TimeSelfAttention, _attention, relative_pose_features)
from minidetra.model.lidar_attention import LidarDeformableAttention, LidarGlobalAttention
from minidetra.model.map_attention import MapCrossAttention, knn_indices, map_time_steps
from refinement_inputs import random_inputs, small_cfg


def torch_mha_like(mine: MultiHeadAttention, d: int, heads: int) -> nn.MultiheadAttention:
    """torch's own attention with the weights of ours."""
    ref = nn.MultiheadAttention(d, heads, batch_first=True)
    with torch.no_grad():
        ref.in_proj_weight.copy_(torch.cat([mine.q_proj.weight, mine.k_proj.weight, mine.v_proj.weight]))
        ref.in_proj_bias.copy_(torch.cat([mine.q_proj.bias, mine.k_proj.bias, mine.v_proj.bias]))
        ref.out_proj.weight.copy_(mine.out_proj.weight)
        ref.out_proj.bias.copy_(mine.out_proj.bias)
    return ref


def block_mask(kind: str, N: int, F: int, T: int, query_valid: torch.Tensor) -> torch.Tensor:
    """(B, L, L) allowed pairs of a joint attention over the L = N*F*T tokens (order n, f, t)."""
    n, f, t = torch.meshgrid(torch.arange(N), torch.arange(F), torch.arange(T), indexing="ij")
    n, f, t = n.flatten(), f.flatten(), t.flatten()                               # (L,)
    same = lambda a: a[:, None] == a[None, :]                                     # noqa: E731
    if kind == "time":
        mask = same(n) & same(f)
    elif kind == "mode":
        mask = same(n) & same(t)
    else:
        key_real = query_valid[:, n]                                               # (B, L)
        mask = same(f) & same(t) & (key_real[:, None, :] | torch.eye(len(n), dtype=torch.bool))
    return mask.expand(query_valid.shape[0], -1, -1)


def naive_attention(q, k, v, valid):
    """softmax(q k^T / sqrt(dh)) v with invalid pairs at -inf, one batch element and head at a time."""
    batch = torch.broadcast_shapes(q.shape[:-3], k.shape[:-3], v.shape[:-3])
    out = torch.empty(*batch, *q.shape[-3:])
    for index in torch.cartesian_prod(*[torch.arange(n) for n in batch]).reshape(-1, len(batch)).tolist():
        pick = lambda x: x.expand(*batch, *x.shape[-3:])[tuple(index)]             # noqa: E731
        qi, ki, vi = pick(q), pick(k), pick(v)                                     # (h, L, dh)
        mi = valid.expand(*batch, q.shape[-3], q.shape[-2], k.shape[-2])[tuple(index)]
        for h in range(q.shape[-3]):
            scores = qi[h] @ ki[h].T / math.sqrt(q.shape[-1])
            out[tuple(index) + (h,)] = torch.softmax(scores.masked_fill(~mi[h], -math.inf), -1) @ vi[h]
    return out


def test_folded_batch_axes_give_the_attention_of_a_naive_loop():
    """`_attention` folds any number of batch axes into one (for PyTorch's fused CPU kernel): the result equals a
    loop over batch elements and heads, with keys shared over a batch axis and a mask broadcast over heads."""
    g = torch.Generator().manual_seed(0)
    q = torch.randn(2, 3, 4, 2, 5, 8, generator=g)                                # (B, N, F, h, L, dh)
    k = torch.randn(2, 1, 4, 2, 6, 8, generator=g)                                # shared over the N axis
    v = torch.randn(2, 1, 4, 2, 6, 8, generator=g)
    valid = torch.rand(2, 3, 1, 1, 5, 6, generator=g) > 0.3                       # broadcast over F and heads
    valid[..., 0] = True                                                          # no all-masked row
    torch.testing.assert_close(_attention(q, k, v, valid, 0.0), naive_attention(q, k, v, valid))
    torch.testing.assert_close(_attention(q, k, v, None, 0.0),
                               naive_attention(q, k, v, torch.ones(1, 1, 1, 1, 1, 1, dtype=torch.bool)))


@pytest.mark.assignment("factorized_attention")
@pytest.mark.parametrize("cls,kind", [(TimeSelfAttention, "time"), (ModeSelfAttention, "mode"),
                                      (ObjectSelfAttention, "object")])
def test_factorized_attention_equals_masked_joint_attention(cls, kind):
    torch.manual_seed(0)
    B, N, F, T, d, heads = 2, 4, 3, 5, 16, 2
    layer = cls(d, heads, ffn_mult=2).eval()
    Q = torch.randn(B, N, F, T, d)
    poses = torch.randn(B, N, F, T, 3) * 3
    query_valid = torch.tensor([[True, True, False, True], [True, False, False, False]])
    out = layer(Q, poses, query_valid)

    # reference: one attention over all N*F*T tokens of a scene, restricted by the block mask
    x = (Q + layer.pos(layer.pose_features(poses))).reshape(B, N * F * T, d)
    allowed = block_mask(kind, N, F, T, query_valid)                               # (B, L, L)
    ref_attn = torch_mha_like(layer.attn, d, heads)
    joint, _ = ref_attn(x, x, Q.reshape(B, -1, d), attn_mask=~allowed.repeat_interleave(heads, 0),
                        need_weights=False)
    expected = layer.residual(Q, joint.view(B, N, F, T, d))
    torch.testing.assert_close(out, expected, atol=1e-5, rtol=1e-5)
    # and the mask matters: unrestricted joint attention gives something else
    full, _ = ref_attn(x, x, Q.reshape(B, -1, d), need_weights=False)
    assert not torch.allclose(out, layer.residual(Q, full.view(B, N, F, T, d)), atol=1e-3)


@pytest.mark.assignment("factorized_attention")
def test_object_attention_ignores_padded_objects():
    torch.manual_seed(1)
    layer = ObjectSelfAttention(16, 2, ffn_mult=2).eval()
    Q, poses = torch.randn(1, 5, 2, 3, 16), torch.randn(1, 5, 2, 3, 3)
    valid = torch.tensor([[True, True, False, True, False]])
    out = layer(Q, poses, valid)
    Q2, poses2 = Q.clone(), poses.clone()
    Q2[:, ~valid[0]] = torch.randn_like(Q2[:, ~valid[0]]) * 10
    poses2[:, ~valid[0]] += 7.0
    out2 = layer(Q2, poses2, valid)
    torch.testing.assert_close(out[:, valid[0]], out2[:, valid[0]])
    assert torch.isfinite(layer(Q, poses, torch.zeros(1, 5, dtype=torch.bool))).all()  # empty scene: no NaN


def test_relative_pose_features_by_hand():
    frame = torch.tensor([1.0, 2.0, math.pi / 2])                                  # at (1, 2) facing +y
    feats = relative_pose_features(frame, torch.tensor([1.0, 5.0]), torch.tensor(math.pi), length_scale=1.0)
    torch.testing.assert_close(feats, torch.tensor([3.0, 0.0, 0.0, 1.0]), atol=1e-6, rtol=0)  # 3 m ahead, +90 deg


def brute_force_knn(query_xy, token_xy, token_valid, k):
    B, Q = query_xy.shape[:2]
    out = []
    for b in range(B):
        rows = []
        for q in range(Q):
            cands = [(float(((query_xy[b, q] - token_xy[b, m]) ** 2).sum()), m)
                     for m in range(token_xy.shape[1]) if token_valid[b, m]]
            rows.append([m for _, m in sorted(cands)[:k]])
        out.append(rows)
    return out


@pytest.mark.assignment("knn_map_attention")
@pytest.mark.parametrize("M,k,valid_fraction", [(12, 4, 0.7), (3, 5, 1.0), (10, 4, 0.15), (6, 4, 0.0)])
def test_knn_matches_brute_force(M, k, valid_fraction):
    g = torch.Generator().manual_seed(M * 10 + k)
    query_xy, token_xy = torch.randn(2, 7, 2, generator=g) * 5, torch.randn(2, M, 2, generator=g) * 5
    token_valid = torch.rand(2, M, generator=g) < valid_fraction
    index, valid = knn_indices(query_xy, token_xy, token_valid, k)
    assert index.shape == valid.shape == (2, 7, k)
    expected = brute_force_knn(query_xy, token_xy, token_valid, k)
    for b in range(2):
        for q in range(7):
            assert index[b, q][valid[b, q]].tolist() == expected[b][q]
            assert not valid[b, q, len(expected[b][q]):].any()


def test_map_time_steps():
    assert map_time_steps(11) == [0, 5, 10]
    assert map_time_steps(5) == [0, 2, 4]
    assert map_time_steps(1) == [0]


@pytest.mark.parametrize("cls", [LidarDeformableAttention, LidarGlobalAttention])
def test_only_t0_queries_read_lidar(cls):
    torch.manual_seed(2)
    cfg = small_cfg()
    inp = random_inputs(cfg)
    layer = cls(cfg).eval()
    out = layer(inp["Q"], inp["poses"], inp["lidar"])
    other = dict(inp["lidar"], maps=[m + torch.randn_like(m) for m in inp["lidar"]["maps"]])
    out2 = layer(inp["Q"], inp["poses"], other)
    assert torch.equal(out[:, :, :, 1:], inp["Q"][:, :, :, 1:])                     # passed through untouched
    assert torch.equal(out2[:, :, :, 1:], out[:, :, :, 1:])
    assert (out2[:, :, :, 0] - out[:, :, :, 0]).abs().amax(-1).gt(1e-4).all()       # every t = 0 query reads


def test_deformable_sampling_points_follow_the_object_frame():
    """Offsets are in the object's frame: rotating and moving the object moves its sampling points rigidly."""
    torch.manual_seed(3)
    cfg = small_cfg()
    layer = LidarDeformableAttention(cfg)
    q = torch.randn(1, 1, cfg.d)
    xy_a, _ = layer.sampling(q, torch.tensor([[[0.0, 0.0, 0.0]]]))
    xy_b, w_b = layer.sampling(q, torch.tensor([[[3.0, -2.0, math.pi / 2]]]))
    rotated = torch.stack([-xy_a[..., 1], xy_a[..., 0]], -1) + torch.tensor([3.0, -2.0])
    torch.testing.assert_close(xy_b, rotated, atol=1e-5, rtol=0)
    torch.testing.assert_close(w_b.sum((-1, -2)), torch.ones(1, 1, cfg.heads))


@pytest.mark.parametrize("mode", [pytest.param("knn", marks=pytest.mark.assignment("knn_map_attention")), "global"])
def test_only_three_time_steps_read_the_map(mode):
    torch.manual_seed(4)
    cfg = small_cfg()
    inp = random_inputs(cfg)
    layer = MapCrossAttention(cfg, mode).eval()
    out = layer(inp["Q"], inp["poses"], inp["map_tokens"])
    steps = map_time_steps(cfg.T)
    others = [t for t in range(cfg.T) if t not in steps]
    tokens = inp["map_tokens"]["tokens"]
    changed = dict(inp["map_tokens"], tokens=tokens + torch.randn_like(tokens))
    out2 = layer(inp["Q"], inp["poses"], changed)
    assert torch.equal(out[:, :, :, others], inp["Q"][:, :, :, others])
    assert torch.equal(out2[:, :, :, others], out[:, :, :, others])
    assert (out2[:, :, :, steps] - out[:, :, :, steps]).abs().amax(-1).gt(1e-4).all()


@pytest.mark.parametrize("mode", [pytest.param("knn", marks=pytest.mark.assignment("knn_map_attention")), "global"])
def test_padded_map_tokens_change_nothing(mode):
    torch.manual_seed(5)
    cfg = small_cfg()
    inp = random_inputs(cfg, M=12)
    layer = MapCrossAttention(cfg, mode).eval()
    out = layer(inp["Q"], inp["poses"], inp["map_tokens"])
    pad = ~inp["map_tokens"]["valid"]
    tokens, pose = inp["map_tokens"]["tokens"].clone(), inp["map_tokens"]["pose"].clone()
    tokens[pad] = 100.0
    pose[pad] = 0.0          # padded tokens moved onto the ego, near many queries: they must still not count
    out2 = layer(inp["Q"], inp["poses"], dict(inp["map_tokens"], tokens=tokens, pose=pose))
    torch.testing.assert_close(out, out2)


@pytest.mark.assignment("knn_map_attention")
def test_map_knn_with_k_at_least_m_equals_global():
    torch.manual_seed(6)
    cfg = small_cfg(map_neighbours=50)
    inp = random_inputs(cfg, M=9)
    knn, glob = MapCrossAttention(cfg, "knn").eval(), MapCrossAttention(cfg, "global").eval()
    glob.load_state_dict(knn.state_dict())
    torch.testing.assert_close(knn(inp["Q"], inp["poses"], inp["map_tokens"]),
                               glob(inp["Q"], inp["poses"], inp["map_tokens"]), atol=1e-5, rtol=1e-5)


def test_bad_inputs_give_clear_errors():
    cfg = small_cfg()
    inp = random_inputs(cfg)
    with pytest.raises(ValueError, match="Q \\(B, N, F, T, d\\)"):
        TimeSelfAttention(16, 2, 2)(inp["Q"][0], inp["poses"][0], inp["query_valid"])
    with pytest.raises(ValueError, match="LiDAR tokens"):
        LidarDeformableAttention(cfg)(inp["Q"], inp["poses"], {"maps": inp["lidar"]["maps"][:2]})
    with pytest.raises(ValueError, match="knn_indices"):
        knn_indices(torch.zeros(1, 3, 3), torch.zeros(1, 4, 2), torch.ones(1, 4, dtype=torch.bool), 2)
