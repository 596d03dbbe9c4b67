"""Map encoder (minidetra.map.encoder): viewpoint invariance, padding, batching, gradients, and a naive
per-edge Python loop as the reference for the message passing."""
import math

import numpy as np
import pytest
import torch

from minidetra.config import MapEncoderConfig, paper, tiny
from minidetra.map.encoder import MapEncoder, relative_pose_encoding
from minidetra.map.examples import make_toy_lanes, rigid_transform_lanes
from minidetra.map.lane_graph import NUM_NODE_FEATURES, build_lane_graph, collate_lane_graphs

CFG = MapEncoderConfig(width=32, num_layers=2, node_radius=1000.0)


def make_encoder(cfg=CFG, seed=0):
    torch.manual_seed(seed)
    return MapEncoder(cfg).eval()


@pytest.fixture(scope="module")
def scene():
    return make_toy_lanes()


@pytest.fixture(scope="module")
def graph(scene):
    return build_lane_graph(scene, CFG)


def test_relative_pose_encoding_hand_computed():
    # receiver at (1, 2) facing +y; sender at (1, 5) facing -x: 3 m straight ahead, turned left by 90 deg
    pe = relative_pose_encoding(torch.tensor([1.0, 5.0, math.pi]), torch.tensor([1.0, 2.0, math.pi / 2]), 3.0)
    torch.testing.assert_close(pe, torch.tensor([1.0, 0.0, 1.0, 0.0, 1.0]), atol=1e-6, rtol=0)
    # sender to the receiver's right: receiver (0, 0) facing +x, sender (0, -2) facing +x
    pe = relative_pose_encoding(torch.tensor([0.0, -2.0, 0.0]), torch.zeros(3))
    torch.testing.assert_close(pe, torch.tensor([0.0, -2.0, 2.0, 1.0, 0.0]), atol=1e-6, rtol=0)


def test_output_shapes_and_padded_tokens_are_zero(graph):
    batch = collate_lane_graphs([graph, build_lane_graph(make_toy_lanes(), MapEncoderConfig(node_radius=10.0))])
    out = make_encoder()(batch)
    M = len(graph["node_pose"])
    assert out["tokens"].shape == (2, M, 32) and out["pose"].shape == (2, M, 3) and out["valid"].shape == (2, M)
    assert out["tokens"][~out["valid"]].abs().max() == 0 and out["tokens"][out["valid"]].abs().sum() > 0
    torch.testing.assert_close(out["pose"], batch["node_pose"])


def test_embeddings_are_viewpoint_invariant_exactly_in_float64(graph):
    enc = make_encoder().double()
    batch = {k: (v.double() if v.is_floating_point() else v) for k, v in collate_lane_graphs([graph]).items()}
    ref = enc(batch)["tokens"]
    for angle, shift in [(0.9, (7.0, -3.0)), (-2.8, (150.0, 80.0))]:
        moved = dict(batch)
        pose = batch["node_pose"].clone()
        c, s = math.cos(angle), math.sin(angle)
        x, y = pose[..., 0].clone(), pose[..., 1].clone()
        pose[..., 0], pose[..., 1] = c * x - s * y + shift[0], s * x + c * y + shift[1]
        pose[..., 2] = torch.remainder(pose[..., 2] + angle + math.pi, 2 * math.pi) - math.pi
        moved["node_pose"] = pose
        torch.testing.assert_close(enc(moved)["tokens"], ref, atol=1e-10, rtol=1e-10)


@pytest.mark.parametrize("angle, shift", [(0.7, (12.0, -5.0)), (-2.5, (-30.0, 44.0)), (math.pi / 2, (0.0, 0.0))])
def test_rotating_and_translating_the_scene_leaves_embeddings_unchanged(scene, graph, angle, shift):
    enc = make_encoder()
    with torch.no_grad():
        ref = enc(collate_lane_graphs([graph]))["tokens"]
        moved = enc(collate_lane_graphs([build_lane_graph(rigid_transform_lanes(scene, angle, shift), CFG)]))
    torch.testing.assert_close(moved["tokens"], ref, atol=1e-3, rtol=1e-4)   # float32 lane points
    assert (ref[0, :-1] - ref[0, 1:]).abs().max() > 0.1                       # and tokens are not all alike


def test_padding_never_changes_real_tokens(graph):
    enc = make_encoder()
    with torch.no_grad():
        alone = enc(collate_lane_graphs([graph]))["tokens"][0]
        padded = collate_lane_graphs([graph, {k: np.concatenate([v, v]) for k, v in graph.items()}])
        M, E = len(graph["node_pose"]), len(graph["edge_type"])
        # scribble over every padded slot of scene 0: garbage features, poses and edges must be ignored
        padded["node_features"][0, M:] = torch.randn_like(padded["node_features"][0, M:]) * 50
        padded["node_pose"][0, M:] = torch.randn_like(padded["node_pose"][0, M:]) * 50
        padded["edge_index"][0, E:] = torch.randint(0, M, padded["edge_index"][0, E:].shape)
        padded["edge_type"][0, E:] = torch.randint(0, 4, padded["edge_type"][0, E:].shape)
        out = enc(padded)["tokens"][0]
    torch.testing.assert_close(out[:M], alone, atol=1e-5, rtol=1e-5)


def test_batched_equals_per_scene(scene):
    graphs = [build_lane_graph(rigid_transform_lanes(scene, a, t), MapEncoderConfig(node_radius=r))
              for a, t, r in [(0.0, (0, 0), 1000.0), (1.0, (3, 4), 20.0), (-0.4, (-5, 2), 12.0)]]
    enc = make_encoder()
    with torch.no_grad():
        batched = enc(collate_lane_graphs(graphs))["tokens"]
        for b, g in enumerate(graphs):
            single = enc(collate_lane_graphs([g]))["tokens"][0]
            m = len(g["node_pose"])
            torch.testing.assert_close(batched[b, :m], single[:m], atol=1e-5, rtol=1e-5)


def naive_encoder(enc: MapEncoder, g: dict) -> torch.Tensor:
    """The whole encoder on one scene, with the relative poses and the sum over incoming edges written as
    plain Python loops over receivers and edges."""
    feats = torch.as_tensor(g["node_features"]) / torch.as_tensor(enc.feature_scale)
    h = [enc.embed(f) for f in feats]
    pose = g["node_pose"].astype(np.float64)
    for layer in enc.layers:
        new = []
        for r in range(len(h)):
            a = layer.self_proj(h[r])
            for (s, rr), t in zip(g["edge_index"].tolist(), g["edge_type"].tolist()):
                if rr != r:
                    continue
                xs, ys, ths = pose[s]
                xr, yr, thr = pose[r]
                dx = math.cos(thr) * (xs - xr) + math.sin(thr) * (ys - yr)
                dy = -math.sin(thr) * (xs - xr) + math.cos(thr) * (ys - yr)
                l = enc.cfg.node_spacing
                e = torch.tensor([dx / l, dy / l, math.hypot(dx, dy) / l, math.cos(ths - thr), math.sin(ths - thr)],
                                 dtype=torch.float32)
                a = a + layer.message[t](torch.cat([h[s], e]))
            y = layer.norm2(layer.out(torch.relu(layer.norm1(a))))
            new.append(torch.relu(h[r] + y))
        h = new
    return torch.stack(h)


def test_message_passing_equals_naive_per_edge_loop(scene):
    g = build_lane_graph(scene, MapEncoderConfig(node_radius=9.0))              # a tiny graph around the ego
    assert 8 <= len(g["node_pose"]) <= 25 and set(g["edge_type"].tolist()) == {0, 1, 2, 3}
    enc = make_encoder(MapEncoderConfig(width=16, num_layers=2))
    with torch.no_grad():
        fast = enc(collate_lane_graphs([g]))["tokens"][0]
        slow = naive_encoder(enc, g)
    torch.testing.assert_close(fast, slow, atol=1e-5, rtol=1e-5)


def test_gradients_reach_every_parameter(graph):
    enc = MapEncoder(CFG).train()
    out = enc(collate_lane_graphs([graph, graph]))
    (out["tokens"] * torch.randn_like(out["tokens"])).sum().backward()
    for name, p in enc.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name


def test_empty_graph_and_presets_build(scene):
    far = build_lane_graph(rigid_transform_lanes(scene, 0.0, (500.0, 0.0)), MapEncoderConfig(node_radius=40.0))
    out = make_encoder()(collate_lane_graphs([far]))
    assert out["tokens"].shape == (1, 1, 32) and not out["valid"].any()
    for cfg in (tiny().model.map, paper().model.map):
        enc = MapEncoder(cfg)
        tokens = enc(collate_lane_graphs([build_lane_graph(scene, cfg)]))["tokens"]
        assert tokens.shape[-1] == cfg.width and torch.isfinite(tokens).all()


def test_bad_input_raises():
    enc = make_encoder()
    batch = collate_lane_graphs([build_lane_graph(make_toy_lanes(), CFG)])
    with pytest.raises(ValueError, match="node_features"):
        enc({**batch, "node_features": batch["node_features"][..., :5]})
    bad = {**batch, "node_valid": batch["node_valid"].clone()}
    bad["node_valid"][0, 0] = False
    with pytest.raises(ValueError, match="padded"):
        enc(bad)
    assert NUM_NODE_FEATURES == batch["node_features"].shape[-1]


def test_data_tiny_embeddings_are_viewpoint_invariant_and_batch_like_single():
    from test_lane_graph import data_tiny_scenes

    scenes = data_tiny_scenes(2)
    graphs = [build_lane_graph(s, CFG) for s in scenes]
    enc = make_encoder()
    with torch.no_grad():
        batched = enc(collate_lane_graphs(graphs))["tokens"]
        for b, (scene, g) in enumerate(zip(scenes, graphs)):
            moved = build_lane_graph(rigid_transform_lanes(scene, -0.8, (25.0, 10.0)), CFG)
            m = len(g["node_pose"])
            single = enc(collate_lane_graphs([moved]))["tokens"][0]
            torch.testing.assert_close(batched[b, :m], single, atol=1e-3, rtol=1e-4)
