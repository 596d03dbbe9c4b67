"""One refinement block: object-permutation equivariance, padding, locality of the cross-attentions inside a
block, stopped pose gradients between blocks, gradients to every parameter, and the ablation switches."""
import pytest
import torch

from minidetra.model import RefinementBlock
from minidetra.model.map_attention import map_time_steps
from refinement_inputs import random_inputs, small_cfg


def run(block, inp, **changes):
    x = dict(inp, **changes)
    return block(x["Q"], x["poses"], x["det"], x["query_valid"], x["lidar"], x["map_tokens"])


def flatten_outputs(result):
    Q, poses, det, out = result
    return [Q, poses, det] + [out[k] for k in sorted(out)]


@pytest.mark.parametrize("lidar,map_", [("deformable", "knn"), ("global", "global")])
def test_block_is_equivariant_to_permuting_objects(lidar, map_):
    torch.manual_seed(0)
    cfg = small_cfg(lidar_attention=lidar, map_attention=map_)
    inp = random_inputs(cfg, N=6)
    block = RefinementBlock(cfg).eval()
    perm = torch.tensor([3, 0, 5, 1, 4, 2])
    permuted = {k: (v[:, perm] if k in ("Q", "poses", "det", "query_valid") else v) for k, v in inp.items()}
    for a, b in zip(flatten_outputs(run(block, inp)), flatten_outputs(run(block, permuted))):
        torch.testing.assert_close(a[:, perm], b, atol=1e-5, rtol=1e-5)


def test_padded_queries_and_padded_map_tokens_change_nothing_for_real_queries():
    torch.manual_seed(1)
    cfg = small_cfg()
    inp = random_inputs(cfg, M=12)
    block = RefinementBlock(cfg).eval()
    real = inp["query_valid"][0]
    assert not real.all() and not inp["map_tokens"]["valid"].all()
    Q, poses, det = inp["Q"].clone(), inp["poses"].clone(), inp["det"].clone()
    Q[:, ~real] = 50.0
    poses[:, ~real] = -3.0
    det[:, ~real] = 2.0
    tokens = inp["map_tokens"]["tokens"].clone()
    tokens[~inp["map_tokens"]["valid"]] = -40.0
    other = run(block, inp, Q=Q, poses=poses, det=det, map_tokens=dict(inp["map_tokens"], tokens=tokens))
    for a, b in zip(flatten_outputs(run(block, inp)), flatten_outputs(other)):
        torch.testing.assert_close(a[:, real], b[:, real])


def test_cross_attentions_inside_a_block_touch_only_their_time_steps():
    """With the self-attentions left out, LiDAR can only reach t = 0 and the map only its three steps."""
    torch.manual_seed(2)
    cfg = small_cfg(attention_order="LM")
    inp = random_inputs(cfg)
    block = RefinementBlock(cfg).eval()
    Q = run(block, inp)[0]
    noisy_lidar = dict(inp["lidar"], maps=[m.flip(-1) for m in inp["lidar"]["maps"]])
    Q_lidar = run(block, inp, lidar=noisy_lidar)[0]
    changed = (Q_lidar - Q).abs().amax(dim=(0, 1, 2, 4)) > 1e-5                    # per time step
    assert changed.tolist() == [True] + [False] * (cfg.T - 1)
    tokens = inp["map_tokens"]["tokens"] + torch.randn_like(inp["map_tokens"]["tokens"])
    Q_map = run(block, inp, map_tokens=dict(inp["map_tokens"], tokens=tokens))[0]
    changed = (Q_map - Q).abs().amax(dim=(0, 1, 2, 4)) > 1e-5
    assert changed.tolist() == [t in map_time_steps(cfg.T) for t in range(cfg.T)]


def test_pose_gradients_stop_between_blocks_but_queries_carry_them():
    torch.manual_seed(3)
    cfg = small_cfg()
    inp = random_inputs(cfg)
    block1, block2 = RefinementBlock(cfg), RefinementBlock(cfg)
    Q1, poses1, det1, out1 = run(block1, inp)
    poses1.retain_grad()
    det1.retain_grad()
    _, _, _, out2 = block2(Q1, poses1, det1, inp["query_valid"], inp["lidar"], inp["map_tokens"])
    loss = out2["traj"].sum() + out2["boxes"].sum() + out2["logits"].sum() + out2["scale"].sum()
    loss.backward()
    assert poses1.grad is None and det1.grad is None                               # block 2 saw detached poses
    assert all(p.grad is None for p in block1.pose_update.parameters())             # only reached via poses
    attention_grads = [p.grad for p in block1.layers.parameters()]
    assert all(g is not None for g in attention_grads) and sum(g.abs().sum() for g in attention_grads) > 0


@pytest.mark.parametrize("overrides", [{}, {"lidar_attention": "global", "map_attention": "global"},
                                       {"query_modes": 1, "query_time": 1}])
def test_gradients_reach_every_parameter_of_a_block(overrides):
    torch.manual_seed(4)
    cfg = small_cfg(**overrides)
    inp = random_inputs(cfg)
    block = RefinementBlock(cfg)
    Q, poses, det, out = run(block, inp)
    g = torch.Generator().manual_seed(0)
    mode_weights = torch.randn(out["mode_logits"].shape, generator=g)
    loss = (Q * torch.randn(Q.shape, generator=g)).sum() + out["traj"][..., :2].sum() + out["boxes"].sum() \
        + out["logits"].sum() + out["scale"].sum() + (out["mode_logits"] * mode_weights).sum()
    loss.backward()
    for name, p in block.named_parameters():
        if cfg.query_time == 1 and name.startswith("pose_update.gru.weight_hh"):
            continue   # a GRU over a single step never multiplies its (zero) initial state by W_hh
        assert p.grad is not None and p.grad.abs().sum() > 0, name


def test_ablation_switches_build_the_right_layers():
    assert RefinementBlock(small_cfg()).order == "LMTFO"
    assert RefinementBlock(small_cfg(lidar_attention="none", map_attention="none")).order == "TFO"
    assert RefinementBlock(small_cfg(attention_order="TFOLM")).order == "TFOLM"
    assert RefinementBlock(small_cfg(attention_order="LMO")).order == "LMO"
    with pytest.raises(ValueError, match="unknown letters"):
        RefinementBlock(small_cfg(attention_order="LMX"))
    with pytest.raises(ValueError, match="map_attention"):
        RefinementBlock(small_cfg(map_attention="nearest"))


@pytest.mark.parametrize("overrides", [{"lidar_attention": "none", "map_attention": "none"},
                                       {"query_modes": 1}, {"query_time": 1}, {"attention_order": "OFTML"}])
def test_ablations_run_and_keep_output_shapes(overrides):
    cfg = small_cfg(**overrides)
    inp = random_inputs(cfg)
    Q, poses, det, out = run(RefinementBlock(cfg), inp)
    assert Q.shape == inp["Q"].shape and poses.shape == inp["poses"].shape and det.shape == inp["det"].shape
    assert out["traj"].shape == (2, 5, cfg.num_modes, cfg.future_steps, 3)
    assert all(torch.isfinite(v).all() for v in out.values())


def test_block_rejects_wrong_shapes():
    cfg = small_cfg()
    inp = random_inputs(cfg)
    with pytest.raises(ValueError, match="RefinementBlock"):
        run(RefinementBlock(cfg), inp, poses=inp["poses"][:, :, :2])
    with pytest.raises(ValueError, match="bool"):
        run(RefinementBlock(cfg), inp, query_valid=inp["query_valid"].float())


def test_paper_sized_block_builds_with_the_paper_layers():
    from minidetra.config import paper
    block = RefinementBlock(paper().model)
    names = [type(layer).__name__ for layer in block.layers]
    assert names == ["LidarDeformableAttention", "MapCrossAttention", "TimeSelfAttention", "ModeSelfAttention",
                     "ObjectSelfAttention"]
    assert block.layers[0].sampling_offsets.out_features == 8 * 3 * 4 * 2       # heads x levels x l x (x, y)
    assert block.layers[1].k == 4


def test_empty_scenes_give_finite_outputs():
    cfg = small_cfg()
    inp = random_inputs(cfg, N=3)
    inp["query_valid"][:] = False                                                   # every query padded
    inp["map_tokens"]["valid"][:] = False                                           # and no map at all
    assert all(torch.isfinite(x).all() for x in flatten_outputs(run(RefinementBlock(cfg), inp)))
    inp = random_inputs(cfg, N=0)                                                   # no queries
    Q, poses, det, out = run(RefinementBlock(cfg), inp)
    assert Q.shape[1] == 0 and out["traj"].shape == (2, 0, cfg.num_modes, cfg.future_steps, 3)
