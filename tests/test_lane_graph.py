"""Lane graph construction (minidetra.map.lane_graph) against independent references: shapely arc lengths,
analytic circles, brute-force nearest neighbours and the map's own topology."""
import math

import numpy as np
import pytest
import torch
from shapely.geometry import LineString, Point

from minidetra.config import MapEncoderConfig
from minidetra.data.schema import BOUNDARY_CURB, BOUNDARY_DASHED, BOUNDARY_SOLID
from minidetra.map.examples import make_toy_lanes, rigid_transform_lanes
from minidetra.map.lane_graph import (FEATURE_NAMES, LEFT, PREDECESSOR, RIGHT, SUCCESSOR, LaneGraphTransform,
                                      build_lane_graph, collate_lane_graphs)

CFG = MapEncoderConfig(node_radius=1000.0)       # keep every node unless a test crops on purpose
COL = {n: i for i, n in enumerate(FEATURE_NAMES)}


def lane_lines(scene):
    off = scene["lane_offsets"]
    return [LineString(scene["lane_points"][off[i]:off[i + 1]]) for i in range(len(off) - 1)]


def edge_set(g, t):
    return {tuple(e) for e in g["edge_index"][g["edge_type"] == t].tolist()}


@pytest.fixture(scope="module")
def scene():
    return make_toy_lanes()


@pytest.fixture(scope="module")
def graph(scene):
    return build_lane_graph(scene, CFG)


def test_nodes_per_lane_is_ceil_of_length_over_spacing(scene, graph):
    for i, line in enumerate(lane_lines(scene)):
        assert (graph["node_lane"] == i).sum() == math.ceil(line.length / 3.0), f"lane {i}"
    assert (graph["node_lane"] == 6).sum() == 1           # the 2.5 m stub is one node


def test_nodes_sit_every_3m_along_each_lane(scene, graph):
    for i, line in enumerate(lane_lines(scene)):
        pose = graph["node_pose"][graph["node_lane"] == i]
        s = np.array([line.project(Point(x, y)) for x, y in pose[:, :2]])    # shapely arc length of each node
        n = len(s)
        expected = 1.5 + 3.0 * np.arange(n)
        expected[-1] = 0.5 * (3.0 * (n - 1) + line.length)                    # the last segment may be shorter
        np.testing.assert_allclose(s, expected, atol=0.02, err_msg=f"lane {i}")
        assert max(line.distance(Point(x, y)) for x, y in pose[:, :2]) < 1e-3   # nodes lie on the centreline
    straight = graph["node_pose"][graph["node_lane"] == 0][:, :2]
    gaps = np.linalg.norm(np.diff(straight, axis=0), axis=1)
    np.testing.assert_allclose(gaps[:-1], 3.0, atol=1e-4)
    np.testing.assert_allclose(graph["node_features"][graph["node_lane"] == 0, COL["length"]].sum(), 31.0, atol=1e-3)


@pytest.mark.parametrize("lane, centre, radius, sign", [(3, (0, -8), 8.0, -1), (4, (0, 15.5), 12.0, 1),
                                                          (8, (0, 10), 10.0, 1)])
def test_curvature_and_heading_on_circular_lanes(graph, lane, centre, radius, sign):
    sel = graph["node_lane"] == lane
    pose, kappa = graph["node_pose"][sel], graph["node_features"][sel, COL["curvature"]]
    np.testing.assert_allclose(kappa, sign / radius, rtol=0.005)              # analytic 1/R, last node too
    radial = np.arctan2(pose[:, 1] - centre[1], pose[:, 0] - centre[0])
    tangent = radial + sign * np.pi / 2                                      # analytic tangent of the circle
    err = np.angle(np.exp(1j * (pose[:, 2] - tangent)))
    assert np.abs(err).max() < 0.01
    assert np.abs(graph["node_features"][graph["node_lane"] == 0, COL["curvature"]]).max() < 1e-6


def test_node_features_copy_lane_attributes(scene, graph):
    lane, f = graph["node_lane"], graph["node_features"]
    np.testing.assert_allclose(f[:, COL["width"]], scene["lane_width"][lane])
    np.testing.assert_allclose(f[:, COL["left_boundary_dist"]], 0.5 * scene["lane_width"][lane])
    np.testing.assert_allclose(f[:, COL["speed_limit"]], scene["lane_speed_limit"][lane], rtol=1e-6)
    np.testing.assert_array_equal(f[:, COL["intersection"]], scene["lane_intersection"][lane])
    np.testing.assert_array_equal(f[:, COL["has_left_lane"]], scene["lane_left"][lane] >= 0)
    node0 = f[lane == 0][0]
    assert node0[COL["left_boundary_dashed"]] == 1 and node0[COL["right_boundary_curb"]] == 1
    onehots = f[:, COL["left_boundary_none"]:COL["right_boundary_curb"] + 1]
    np.testing.assert_array_equal(onehots.sum(1), 2.0)
    assert (BOUNDARY_DASHED, BOUNDARY_CURB) == tuple(scene["lane_boundary"][0]) and BOUNDARY_SOLID == 2


def test_successor_and_predecessor_edges_are_transposes(graph):
    succ, pred = edge_set(graph, SUCCESSOR), edge_set(graph, PREDECESSOR)
    assert succ and succ == {(r, s) for s, r in pred}


def test_left_and_right_edges_are_mutual(graph):
    left, right = edge_set(graph, LEFT), edge_set(graph, RIGHT)
    assert left and left == {(r, s) for s, r in right}


def test_successor_edges_follow_map_topology(scene, graph):
    lane = graph["node_lane"]
    first = {i: np.flatnonzero(lane == i).min() for i in np.unique(lane)}
    last = {i: np.flatnonzero(lane == i).max() for i in np.unique(lane)}
    pairs = {tuple(p) for p in scene["lane_successors"].tolist()}
    cross = set()
    for s, r in edge_set(graph, SUCCESSOR):
        if lane[s] == lane[r]:
            assert r == s + 1
        else:
            assert (lane[s], lane[r]) in pairs and s == last[lane[s]] and r == first[lane[r]]
            cross.add((int(lane[s]), int(lane[r])))
    assert cross == pairs                                                   # every topological link is an edge
    within = sum(len(v) - 1 for v in [np.flatnonzero(lane == i) for i in first])
    assert len(edge_set(graph, SUCCESSOR)) == within + len(pairs)
    assert {tuple(p) for p in scene["lane_successors"][scene["lane_successors"][:, 0] == 0]} == {(0, 2), (0, 3), (0, 8)}


def test_lateral_edges_link_nearest_nodes_of_neighbour_lanes(scene, graph):
    lane, pos = graph["node_lane"], graph["node_pose"][:, :2].astype(np.float64)

    def nearest(u, other):                                                   # brute force
        cand = np.flatnonzero(lane == other)
        return cand[np.argmin([np.hypot(*(pos[c] - pos[u])) for c in cand])]

    left = edge_set(graph, LEFT)
    for u, v in left:
        assert scene["lane_left"][lane[u]] == lane[v] or scene["lane_right"][lane[v]] == lane[u]
        assert v == nearest(u, lane[v]) or u == nearest(v, lane[u])
    for u in np.flatnonzero(scene["lane_left"][lane] >= 0):                  # every node with a left lane
        assert (u, nearest(u, scene["lane_left"][lane[u]])) in left
    for v in np.flatnonzero(scene["lane_right"][lane] >= 0):                 # every node with a right lane
        assert (nearest(v, scene["lane_right"][lane[v]]), v) in left
    np.testing.assert_allclose([np.hypot(*(pos[u] - pos[v])) for u, v in left], 3.5, atol=1.6)


@pytest.mark.parametrize("angle, shift", [(0.7, (12.0, -5.0)), (-2.5, (-30.0, 44.0)), (np.pi, (0.0, 0.0))])
def test_rigid_motion_keeps_features_and_moves_poses(scene, graph, angle, shift):
    moved = build_lane_graph(rigid_transform_lanes(scene, angle, shift), CFG)
    np.testing.assert_allclose(moved["node_features"], graph["node_features"], atol=1e-4)
    for k in ("node_lane", "edge_index", "edge_type"):
        np.testing.assert_array_equal(moved[k], graph[k])
    c, s = np.cos(angle), np.sin(angle)
    xy = graph["node_pose"][:, :2] @ np.array([[c, -s], [s, c]]).T + shift
    np.testing.assert_allclose(moved["node_pose"][:, :2], xy, atol=1e-3)
    dth = np.angle(np.exp(1j * (moved["node_pose"][:, 2] - graph["node_pose"][:, 2] - angle)))
    assert np.abs(dth).max() < 1e-4 and np.abs(moved["node_pose"][:, 2]).max() <= np.pi


def test_crop_keeps_exactly_the_nodes_near_the_ego(scene, graph):
    small = build_lane_graph(scene, MapEncoderConfig(node_radius=15.0))
    keep = np.hypot(graph["node_pose"][:, 0], graph["node_pose"][:, 1]) <= 15.0
    assert 0 < keep.sum() < len(keep)
    np.testing.assert_array_equal(small["node_pose"], graph["node_pose"][keep])
    old = np.flatnonzero(keep)                                               # cropped index -> full index
    full_edges = {(int(s), int(r), int(t)) for (s, r), t in zip(graph["edge_index"], graph["edge_type"])}
    cropped = {(int(old[s]), int(old[r]), int(t)) for (s, r), t in zip(small["edge_index"], small["edge_type"])}
    assert cropped == {e for e in full_edges if keep[e[0]] and keep[e[1]]}


def test_collate_pads_and_keeps_indices_per_scene(scene, graph):
    small = build_lane_graph(scene, MapEncoderConfig(node_radius=15.0))
    batch = collate_lane_graphs([small, graph])
    M, E = len(graph["node_pose"]), len(graph["edge_type"])
    assert batch["node_features"].shape == (2, M, len(FEATURE_NAMES)) and batch["edge_index"].shape == (2, E, 2)
    assert batch["node_valid"].sum(1).tolist() == [len(small["node_pose"]), M]
    assert batch["edge_valid"].sum(1).tolist() == [len(small["edge_type"]), E]
    m, e = len(small["node_pose"]), len(small["edge_type"])
    torch.testing.assert_close(batch["edge_index"][0, :e], torch.from_numpy(small["edge_index"]))
    torch.testing.assert_close(batch["node_pose"][0, :m], torch.from_numpy(small["node_pose"]))
    assert batch["node_lane"][0, m:].eq(-1).all() and batch["edge_index"].dtype == torch.int64


def test_empty_map_and_transform(scene):
    far = rigid_transform_lanes(scene, 0.0, (500.0, 0.0))
    g = build_lane_graph(far, MapEncoderConfig(node_radius=40.0))
    assert g["node_features"].shape == (0, len(FEATURE_NAMES)) and g["edge_index"].shape == (0, 2)
    batch = collate_lane_graphs([g])
    assert batch["node_valid"].shape == (1, 1) and not batch["node_valid"].any()
    out = LaneGraphTransform(MapEncoderConfig())(scene)
    assert "lane_graph" in out and "lane_graph" not in scene
    assert out["lane_graph"]["node_pose"].shape[1] == 3


def test_bad_input_raises_clear_errors(scene):
    with pytest.raises(ValueError, match="lane_offsets"):
        build_lane_graph({**scene, "lane_offsets": scene["lane_offsets"][:-1]}, CFG)
    with pytest.raises(ValueError, match="lacks"):
        build_lane_graph({k: v for k, v in scene.items() if k != "lane_left"}, CFG)
    with pytest.raises(ValueError, match="lane_left"):
        build_lane_graph({**scene, "lane_left": np.full_like(scene["lane_left"], 50)}, CFG)
    with pytest.raises(ValueError, match="lane_boundary"):
        build_lane_graph({**scene, "lane_boundary": scene["lane_boundary"] + 4}, CFG)
    with pytest.raises(ValueError, match="lane_successors"):
        build_lane_graph({**scene, "lane_successors": np.array([[0, 99]])}, CFG)


def test_equidistant_neighbours_are_broken_the_same_way_after_a_rigid_motion(scene):
    tied = {**scene, "lane_points": scene["lane_points"].copy()}
    off = scene["lane_offsets"]
    tied["lane_points"][off[1]:off[2], 0] -= 0.5       # lane 1 nodes now sit exactly between lane 0 nodes
    g = build_lane_graph(tied, CFG)
    for angle, shift in [(0.3, (5.0, 7.0)), (2.0, (-20.0, 3.0)), (-1.1, (40.0, -40.0))]:
        moved = build_lane_graph(rigid_transform_lanes(tied, angle, shift), CFG)
        np.testing.assert_array_equal(moved["edge_index"], g["edge_index"])


def test_schema_scene_through_transform_and_collate_scenes():
    from minidetra.data.dataset import collate_scenes
    from minidetra.data.handmade import handmade_scene

    scene = handmade_scene()
    transform = LaneGraphTransform(MapEncoderConfig(node_radius=40.0))
    batch = collate_scenes([transform(scene), transform(rigid_transform_lanes(scene, 0.0, (5.0, 0.0)))])
    lg = batch["lane_graph"]
    g = build_lane_graph(scene, MapEncoderConfig(node_radius=40.0))
    m = len(g["node_pose"])
    assert m > 10 and lg["node_valid"][0].sum() == m
    torch.testing.assert_close(lg["node_features"][0, :m], torch.from_numpy(g["node_features"]))
    pairs = {tuple(p) for p in scene["lane_successors"].tolist()}
    lane = g["node_lane"]
    for s, r in edge_set(g, SUCCESSOR):
        assert lane[s] == lane[r] or (lane[s], lane[r]) in pairs


def data_tiny_scenes(count: int = 3) -> list:
    """The first `count` data_tiny training scenes with an intersection (skip when data_tiny is absent)."""
    from pathlib import Path

    from minidetra.data.dataset import SceneDataset
    root = Path(__file__).resolve().parents[1] / "data_tiny"
    if not (root / "manifest.json").is_file():
        pytest.skip("data_tiny not generated")
    ds = SceneDataset(root, "train")
    scenes = [s for s in (ds[i] for i in range(min(len(ds), 40))) if s["lane_intersection"].any()]
    return scenes[:count]


def test_data_tiny_lane_graphs_follow_the_map():
    for scene in data_tiny_scenes():
        g = build_lane_graph(scene, CFG)
        lane = g["node_lane"]
        for i, line in enumerate(lane_lines(scene)):
            assert (lane == i).sum() == math.ceil(line.length / 3.0 - 1e-6), scene["scene_name"]
        succ, pred = edge_set(g, SUCCESSOR), edge_set(g, PREDECESSOR)
        assert succ == {(r, s) for s, r in pred}
        assert edge_set(g, LEFT) == {(r, s) for s, r in edge_set(g, RIGHT)}
        pairs = {tuple(p) for p in scene["lane_successors"].tolist()}
        cross = {(int(lane[s]), int(lane[r])) for s, r in succ if lane[s] != lane[r]}
        assert cross == pairs and all(r == s + 1 for s, r in succ if lane[s] == lane[r])
        for u, v in edge_set(g, LEFT):
            assert scene["lane_left"][lane[u]] == lane[v] or scene["lane_right"][lane[v]] == lane[u]
        moved = build_lane_graph(rigid_transform_lanes(scene, 1.3, (-20.0, 35.0)), CFG)
        np.testing.assert_array_equal(moved["edge_index"], g["edge_index"])
        np.testing.assert_allclose(moved["node_features"], g["node_features"], atol=1e-4)
