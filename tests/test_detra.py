"""The assembled DeTra model: presets build, the output dict of docs/design.md, gradients, every ablation switch."""
import dataclasses as dc
from pathlib import Path

import pytest
import torch

from minidetra.config import get_config, tiny
from minidetra.data.dataset import SceneDataset, collate_scenes
from minidetra.losses import total_loss
from minidetra.map.lane_graph import LaneGraphTransform
from minidetra.model.detra import DeTra
from minidetra.model.header import grid_proposals, select_proposals

DATA = Path(__file__).resolve().parents[1] / "data_tiny"


def small_config():
    """tiny with narrower layers, so that each test runs in a fraction of a second on one core."""
    cfg = tiny()
    m = cfg.model
    lidar = dc.replace(m.lidar, channels=16, pointnet_hidden=16, deform_heads=2)
    model = dc.replace(m, lidar=lidar, map=dc.replace(m.map, width=16, num_layers=1), d=32, heads=2, num_queries=16,
                       num_modes=3, num_blocks=2, header_channels=16, header_tower_layers=1, pre_nms_topk=64)
    return dc.replace(cfg, model=model)


@pytest.fixture(scope="module")
def scenes():
    ds = SceneDataset(DATA, "train", transform=LaneGraphTransform(tiny().model.map))
    return [ds[i] for i in range(4)]


def test_both_presets_build():
    for name, (n, f, t, d, b) in {"tiny": (16, 6, 11, 64, 3), "paper": (400, 6, 11, 128, 3)}.items():
        model = DeTra(get_config(name).model)
        assert model.query_volume.mode_params.shape == (1, f, 1, d)
        assert model.query_volume.time_params.shape == (1, 1, t, d)
        assert len(model.blocks) == b and model.cfg.num_queries == n
    # the paper's forward pass on one scene is timed in minidetra.benchmarks.model (it takes ~10 s on CPU)


def test_tiny_forward_backward_on_data_tiny(scenes):
    cfg = tiny()
    torch.manual_seed(0)
    model = DeTra(cfg.model)
    batch = collate_scenes(scenes)
    out = model(batch)
    B, N, F, Tf = 4, cfg.model.num_queries, cfg.model.num_modes, cfg.model.future_steps
    h = cfg.model.lidar.grid_size // 4
    assert out["header"]["heatmap"].shape == (B, 1, h, h) and out["header"]["box_params"].shape == (B, 6, h, h)
    assert out["query_valid"].shape == (B, N) and out["query_valid"].dtype == torch.bool
    assert len(out["blocks"]) == cfg.model.num_blocks + 1
    for i, blk in enumerate(out["blocks"]):
        assert blk["boxes"].shape == (B, N, 5) and blk["logits"].shape == (B, N)
        assert blk["traj"].shape == (B, N, F, Tf, 3) and blk["mode_logits"].shape == (B, N, F)
        assert (blk["scale"] is None) == (i == 0)
        if i:
            assert blk["scale"].shape == (B, N, F, Tf, 2) and (blk["scale"] > 0).all()
        assert all(torch.isfinite(v).all() for v in blk.values() if v is not None)
    # entry 0: the proposals, static over the future for every mode
    blk0, props = out["blocks"][0], out["proposals"]
    torch.testing.assert_close(blk0["boxes"], props["boxes"])
    static = props["boxes"][..., [0, 1, 4]][:, :, None, None].expand(B, N, F, Tf, 3)
    torch.testing.assert_close(blk0["traj"], static)
    assert not props["boxes"].requires_grad
    loss, terms = total_loss(out, batch, cfg)
    assert torch.isfinite(loss)
    loss.backward()
    assert model.header.score_out.weight.grad is not None and model.lidar_encoder is not None


def test_every_parameter_is_wired(scenes):
    """A loss touching every output reaches every parameter (no dead branch in the assembly)."""
    cfg = small_config()
    model = DeTra(cfg.model)
    out = model(collate_scenes(scenes[:2]))
    loss = sum(v.sum() for v in out["header"].values())          # heatmap, box_params and (tiny) direction
    for blk in out["blocks"][1:]:
        loss = loss + sum(v.sum() for v in blk.values())
    loss.backward()
    dead = [n for n, p in model.named_parameters() if p.grad is None]
    assert dead == []


def test_no_gradient_into_initial_poses(scenes):
    """The blocks' losses do not reach the header: P^(0) is a constant for the refinement."""
    cfg = small_config()
    model = DeTra(cfg.model)
    out = model(collate_scenes(scenes[:2]))
    sum(blk["boxes"].sum() + blk["logits"].sum() for blk in out["blocks"][1:]).backward()
    assert all(p.grad is None for p in model.header.parameters())
    assert model.blocks[0].pose_update.det_mlp[0].weight.grad is not None


def _block_inputs(model, batch):
    """Poses each refinement block receives (forward pre-hooks)."""
    seen = []
    hooks = [b.register_forward_pre_hook(lambda mod, args: seen.append(args[1].clone())) for b in model.blocks]
    out = model(batch)
    for hk in hooks:
        hk.remove()
    return out, seen


def test_refine_switch(scenes):
    batch = collate_scenes(scenes[:2])
    cfg = small_config()
    torch.manual_seed(0)
    model = DeTra(cfg.model).eval()
    with torch.no_grad():
        out, seen = _block_inputs(model, batch)
        static = out["blocks"][0]["boxes"][..., [0, 1, 4]]
        torch.testing.assert_close(seen[0][:, :, :, 0], static[:, :, None].expand_as(seen[0][:, :, :, 0]))
        # refine=True: block 2 starts from block 1's poses
        torch.testing.assert_close(seen[1][:, :, :, 1:], out["blocks"][1]["traj"])
        torch.manual_seed(0)
        frozen = DeTra(dc.replace(cfg.model, refine=False)).eval()
        out_f, seen_f = _block_inputs(frozen, batch)
    torch.testing.assert_close(seen_f[1], seen_f[0])                   # every block is fed P^(0)
    torch.testing.assert_close(out_f["blocks"][1]["boxes"], out["blocks"][1]["boxes"])   # same first block
    assert not torch.allclose(out_f["blocks"][2]["boxes"], out["blocks"][2]["boxes"])


def test_grid_init_and_header_proposals(scenes):
    batch = collate_scenes(scenes[:2])
    cfg = small_config()
    model = DeTra(cfg.model).eval()
    with torch.no_grad():
        out = model(batch)
        ref = select_proposals(out["header"]["heatmap"], out["header"]["box_params"], cfg.model.lidar.roi_half,
                               cfg.model.num_queries, cfg.model.nms_iou, cfg.model.pre_nms_topk)
        torch.testing.assert_close(out["proposals"]["boxes"], ref["boxes"])
        grid_model = DeTra(dc.replace(cfg.model, pose_init="grid")).eval()
        grid_model.load_state_dict(model.state_dict())
        out_g = grid_model(batch)
    grid = grid_proposals(2, cfg.model.num_queries, cfg.model.lidar.roi_half)
    torch.testing.assert_close(out_g["proposals"]["boxes"], grid["boxes"])
    assert out_g["query_valid"].sum(1).tolist() == [16, 16]             # 4 x 4 grid = N = 16


ABLATIONS = [dict(lidar_attention="global"), dict(lidar_attention="none"), dict(map_attention="global"),
             dict(map_attention="none"), dict(attention_order="LM"), dict(attention_order="OFTML"),
             dict(num_blocks=1), dict(query_modes=1), dict(query_time=1), dict(refine=False),
             dict(pose_init="grid")]


@pytest.mark.parametrize("change", ABLATIONS, ids=lambda c: ",".join(f"{k}={v}" for k, v in c.items()))
def test_every_ablation_switch_runs(scenes, change):
    cfg = small_config()
    mc = dc.replace(cfg.model, **change)
    model = DeTra(mc)
    batch = collate_scenes(scenes[:2])
    out = model(batch)
    assert len(out["blocks"]) == mc.num_blocks + 1
    last = out["blocks"][-1]
    assert last["traj"].shape == (2, mc.num_queries, mc.num_modes, mc.future_steps, 3)
    loss, _ = total_loss(out, batch, dc.replace(cfg, model=mc))
    assert torch.isfinite(loss)
    loss.backward()
    if change.get("map_attention") == "none":
        assert model.map_encoder is None


def test_batched_equals_per_scene(scenes):
    """Padding (points, lanes, queries) changes nothing: a batch of two equals each scene alone (eval mode)."""
    cfg = small_config()
    torch.manual_seed(1)
    model = DeTra(cfg.model).eval()
    with torch.no_grad():
        both = model(collate_scenes(scenes[:2]))
        for s in range(2):
            alone = model(collate_scenes([scenes[s]]))
            for key in ("boxes", "logits", "traj", "mode_logits"):
                torch.testing.assert_close(both["blocks"][-1][key][s], alone["blocks"][-1][key][0],
                                           atol=2e-4, rtol=1e-4)


def test_bad_inputs(scenes):
    model = DeTra(small_config().model)
    batch = collate_scenes(scenes[:1])
    with pytest.raises(ValueError, match="lane_graph"):
        model({k: v for k, v in batch.items() if k != "lane_graph"})
    with pytest.raises(ValueError, match="points must be"):
        model({**batch, "points": batch["points"][..., :3]})
    with pytest.raises(ValueError, match="pose_init"):
        DeTra(dc.replace(small_config().model, pose_init="learned"))
