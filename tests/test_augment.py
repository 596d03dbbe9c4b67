"""Scene augmentation (minidetra.data.augment) against independent references: shapely point-in-polygon counts,
shapely distances to the lane centrelines, the lane-graph builder, identities of rotations and mirrors, and the
schema validator of minidetra.data.io."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import shapely
from scipy.spatial import cKDTree
from shapely import affinity
from shapely.geometry import MultiLineString, Polygon

from minidetra.config import tiny
from minidetra.data import SceneDataset, handmade_scene, split_lanes, validate_scene
from minidetra.data.augment import (FRAME_ARRAYS, GROUND_Z, OBJECT_ARRAYS, POINT_MARGIN, SceneAugment, augmented,
                                    reflect_scene, rotate_scene)
from minidetra.data.schema import SCENE_ARRAYS
from minidetra.map.lane_graph import (FEATURE_NAMES, LEFT, PREDECESSOR, RIGHT, SUCCESSOR, LaneGraphTransform,
                                      build_lane_graph)

DATA = Path(__file__).resolve().parents[1] / "data_tiny"
ANGLES = (0.7, -2.3, 3.0)
MAP_CFG = tiny().model.map


@pytest.fixture(scope="module")
def dataset() -> SceneDataset:
    return SceneDataset(DATA, "train")


@pytest.fixture(scope="module")
def scenes(dataset) -> list[dict]:
    return [dataset[i] for i in range(4)]


@pytest.fixture(scope="module")
def roi(dataset) -> float:
    return dataset.world.roi_half


def wrapped_diff(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    d = np.asarray(a, np.float64) - np.asarray(b, np.float64)
    return np.abs((d + np.pi) % (2 * np.pi) - np.pi)


def assert_scenes_close(a: dict, b: dict, atol: float = 1e-4) -> None:
    """Same keys, dtypes and shapes; floats equal to atol (headings modulo 2 pi), the rest exactly."""
    assert set(a) == set(b)
    for key in SCENE_ARRAYS:
        x, y = a[key], b[key]
        assert x.dtype == y.dtype and x.shape == y.shape, key
        if x.dtype.kind != "f":
            assert np.array_equal(x, y), key
            continue
        heading = FRAME_ARRAYS.get(key, (None, None, None))[2]
        cols = [c for c in range(x.shape[-1]) if c != heading] if x.ndim >= 1 and heading is not None else None
        if cols is None:
            np.testing.assert_allclose(x, y, atol=atol, err_msg=key)
        else:
            np.testing.assert_allclose(x[..., cols], y[..., cols], atol=atol, err_msg=key)
            assert np.all(wrapped_diff(x[..., heading], y[..., heading]) < atol), key


def box_polygon(box: np.ndarray) -> Polygon:
    """Independent corners of an (x, y, l, w, theta) box, as a shapely polygon."""
    x, y, l, w, theta = (float(v) for v in box)
    rect = Polygon([(-l / 2, -w / 2), (l / 2, -w / 2), (l / 2, w / 2), (-l / 2, w / 2)])
    return affinity.translate(affinity.rotate(rect, theta, origin=(0, 0), use_radians=True), x, y)


def edges(graph: dict, edge_type: int) -> np.ndarray:
    return graph["edge_index"][graph["edge_type"] == edge_type]


def by_id(scene: dict) -> dict[int, int]:
    return {int(i): n for n, i in enumerate(scene["object_id"])}


def schema_part(scene: dict) -> dict:
    return {k: scene[k] for k in SCENE_ARRAYS}


# ------------------------------------------------------------------------------------------------------------
# Rotation
# ------------------------------------------------------------------------------------------------------------
def test_box_points_are_the_same_points_after_rotation(scenes, roi) -> None:
    """The points in each t = 0 box that lies fully inside the RoI are still there, rotated, and no others join.

    LiDAR hits lie on the box surface, so some are within float32 rounding of the box edge; the counts are
    therefore bracketed with the box shrunk and grown by EDGE = 0.1 mm instead of compared at the edge itself.
    """
    EDGE = 1e-4
    checked = 0
    for scene in scenes:
        pts = scene["points"]
        for angle in ANGLES:
            out, ids = rotate_scene(scene, angle, roi), by_id(scene)
            c, s = math.cos(angle), math.sin(angle)
            tree = cKDTree(out["points"])
            for n_out, oid in enumerate(out["object_id"]):
                poly = box_polygon(scene["boxes"][ids[int(oid)]])
                if not all(abs(v) <= roi for xy in poly.exterior.coords for v in xy):
                    continue                                    # only boxes fully inside the original RoI
                turned = affinity.rotate(poly, angle, origin=(0, 0), use_radians=True)
                assert turned.symmetric_difference(box_polygon(out["boxes"][n_out])).area < 1e-3
                inner, outer = poly.buffer(-EDGE, join_style="mitre"), poly.buffer(EDGE, join_style="mitre")
                surely = shapely.contains_xy(inner, pts[:, 0], pts[:, 1])                      # (P,)
                maybe = shapely.contains_xy(outer, pts[:, 0], pts[:, 1])
                expected = pts[surely].astype(np.float64)
                expected[:, :2] = expected[:, :2] @ np.array([[c, -s], [s, c]]).T
                assert len(expected) > 0 and tree.query(expected)[0].max() < 1e-4     # same (x, y, z, t), rotated
                turned_in = affinity.rotate(inner, angle, origin=(0, 0), use_radians=True)
                turned_out = affinity.rotate(outer, angle, origin=(0, 0), use_radians=True)
                assert shapely.contains_xy(turned_in, out["points"][:, 0], out["points"][:, 1]).sum() <= maybe.sum()
                assert shapely.contains_xy(turned_out, out["points"][:, 0], out["points"][:, 1]).sum() >= surely.sum()
                checked += 1
    assert checked > 20


def test_futures_keep_their_distance_to_the_lanes(scenes, roi) -> None:
    for scene in scenes:
        lanes = MultiLineString([p.tolist() for p in split_lanes(scene["lane_points"], scene["lane_offsets"])])
        for angle in ANGLES:
            out, ids = rotate_scene(scene, angle, roi), by_id(scene)
            lanes_out = MultiLineString([p.tolist() for p in split_lanes(out["lane_points"], out["lane_offsets"])])
            for n_out, oid in enumerate(out["object_id"]):
                n = ids[int(oid)]
                valid = scene["future_valid"][n]
                assert np.array_equal(out["future_valid"][n_out], valid)
                d0 = shapely.distance(lanes, shapely.points(scene["futures"][n, valid, :2]))
                d1 = shapely.distance(lanes_out, shapely.points(out["futures"][n_out, valid, :2]))
                np.testing.assert_allclose(d1, d0, atol=1e-3)


def test_lane_graph_is_invariant_and_node_poses_rotate(scenes, roi) -> None:
    for scene in scenes[:2]:
        g0 = build_lane_graph(scene, MAP_CFG)
        for angle in ANGLES:
            g1 = build_lane_graph(rotate_scene(scene, angle, roi), MAP_CFG)
            for t in (SUCCESSOR, PREDECESSOR, LEFT, RIGHT):
                assert np.array_equal(edges(g0, t), edges(g1, t))
            np.testing.assert_allclose(g1["node_features"], g0["node_features"], atol=1e-4)
            c, s = math.cos(angle), math.sin(angle)
            turned = g0["node_pose"][:, :2] @ np.array([[c, s], [-s, c]])          # row vectors: xy @ R^T
            np.testing.assert_allclose(g1["node_pose"][:, :2], turned, atol=1e-3)
            assert np.all(wrapped_diff(g1["node_pose"][:, 2], g0["node_pose"][:, 2] + angle) < 1e-4)


def test_rotation_by_zero_keeps_every_target_and_every_point_in_the_roi(scenes, roi) -> None:
    for scene in scenes:
        out = rotate_scene(scene, 0.0, roi)
        inside = np.all(np.abs(scene["points"][:, :2]) <= roi, axis=1)
        assert np.array_equal(out["points"], scene["points"][inside])
        for key in SCENE_ARRAYS:
            if key not in ("points", "num_points"):
                assert np.array_equal(out[key], scene[key]), key
        assert np.all(out["num_points"] <= scene["num_points"]) and np.all(out["num_points"] >= 1)


def test_rotation_by_two_pi_is_the_identity(scenes, roi) -> None:
    for scene in scenes:
        assert_scenes_close(rotate_scene(scene, 2 * math.pi, roi), rotate_scene(scene, 0.0, roi))


def test_rotating_by_a_then_b_equals_rotating_by_a_plus_b(scenes, roi) -> None:
    a, b = 0.7, -2.3
    compared = 0
    for scene in scenes:
        twice, once = rotate_scene(rotate_scene(scene, a, roi), b, roi), rotate_scene(scene, a + b, roi)
        dist, index = cKDTree(once["points"][:, :3]).query(twice["points"][:, :3])
        assert len(twice["points"]) > 0.5 * len(once["points"]) and dist.max() < 1e-3
        np.testing.assert_array_equal(twice["points"][:, 3], once["points"][index, 3])
        ids = by_id(once)
        assert set(ids) >= set(by_id(twice))
        rows = [ids[int(i)] for i in twice["object_id"]]
        compared += len(rows)
        for key in ("boxes", "history", "futures"):
            x, y = twice[key], once[key][rows]
            np.testing.assert_allclose(x[..., :2], y[..., :2], atol=1e-3)
            assert np.all(wrapped_diff(x[..., -1], y[..., -1]) < 1e-4)
    assert compared > 0


def labelled_or_static(scene: dict, xy: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(P,) bool: the point (original frame, sweep time t) lies on a target of `scene` at that sweep's pose or on
    a structure, both as shapely polygons grown by POINT_MARGIN."""
    sweep = np.rint(t / 0.1).astype(int) + scene["history"].shape[1] - 1
    hit = np.zeros(len(xy), bool)
    for n, box in enumerate(scene["boxes"]):
        for h, pose in enumerate(scene["history"][n]):
            poly = box_polygon([pose[0], pose[1], box[2], box[3], pose[2]]).buffer(POINT_MARGIN, join_style="mitre")
            hit |= (sweep == h) & shapely.contains_xy(poly, xy[:, 0], xy[:, 1])
    for g in scene["structures"]:
        hit |= shapely.contains_xy(box_polygon(g[:5]).buffer(POINT_MARGIN, join_style="mitre"), xy[:, 0], xy[:, 1])
    return hit


def test_no_unlabelled_vehicle_rotates_into_the_roi(scenes, roi) -> None:
    """Above the ground, every point left after a rotation lies on a vehicle that the original scene labels (kept
    or not) or on a structure -- although the original RoI does hold points of unlabelled vehicles."""
    unlabelled_before = 0
    for scene in scenes:
        pts = scene["points"]
        high = (np.abs(pts[:, :2]) <= roi).all(axis=1) & (pts[:, 2] > GROUND_Z)
        unlabelled_before += (~labelled_or_static(scene, pts[high, :2], pts[high, 3])).sum()
        for angle in ANGLES:
            out = rotate_scene(scene, angle, roi)
            q = out["points"][out["points"][:, 2] > GROUND_Z]
            c, s = math.cos(angle), math.sin(angle)
            back = q[:, :2].astype(np.float64) @ np.array([[c, s], [-s, c]]).T            # rotate by -angle
            assert labelled_or_static(scene, back, q[:, 3]).all()
    assert unlabelled_before > 0


def test_rotation_leaves_the_input_untouched_and_handles_empty_scenes(scenes, roi) -> None:
    scene = scenes[0]
    before = {k: scene[k].copy() for k in SCENE_ARRAYS}
    rotate_scene(scene, 1.0, roi), reflect_scene(scene)
    assert all(np.array_equal(before[k], scene[k]) for k in SCENE_ARRAYS)
    empty = rotate_scene(handmade_scene(num_objects=0), 1.0, roi)
    assert all(empty[k].shape[0] == 0 for k in OBJECT_ARRAYS)
    validate_scene(empty)


# ------------------------------------------------------------------------------------------------------------
# Reflection
# ------------------------------------------------------------------------------------------------------------
def test_reflecting_twice_is_the_identity(scenes) -> None:
    for scene in scenes:
        assert_scenes_close(reflect_scene(reflect_scene(scene)), scene, atol=1e-6)


def test_reflected_lane_graph_swaps_left_and_right(scenes) -> None:
    names = {n: i for i, n in enumerate(FEATURE_NAMES)}
    lateral = 0
    for scene in scenes[:2]:
        g0, g1 = build_lane_graph(scene, MAP_CFG), build_lane_graph(reflect_scene(scene), MAP_CFG)
        lateral += len(edges(g0, LEFT))
        assert np.array_equal(edges(g1, LEFT), edges(g0, RIGHT))
        assert np.array_equal(edges(g1, RIGHT), edges(g0, LEFT))
        assert np.array_equal(edges(g1, SUCCESSOR), edges(g0, SUCCESSOR))
        np.testing.assert_allclose(g1["node_pose"][:, :2], g0["node_pose"][:, :2] * np.array([1, -1]), atol=1e-5)
        assert np.all(wrapped_diff(g1["node_pose"][:, 2], -g0["node_pose"][:, 2]) < 1e-5)
        f0, f1 = g0["node_features"], g1["node_features"]
        np.testing.assert_allclose(f1[:, names["curvature"]], -f0[:, names["curvature"]], atol=1e-5)
        for side in ("has_{}_lane", *(f"{{}}_boundary_{t}" for t in ("none", "dashed", "solid", "curb"))):
            assert np.array_equal(f1[:, names[side.format("left")]], f0[:, names[side.format("right")]])
    assert lateral > 0


# ------------------------------------------------------------------------------------------------------------
# SceneAugment: seeds, validation, composition with the lane graph
# ------------------------------------------------------------------------------------------------------------
def test_same_seed_same_scene_other_seed_other_scene(dataset, scenes) -> None:
    aug = SceneAugment.for_world(dataset.world)
    a, b, c = aug(scenes[0], (0, 5, 1)), aug(scenes[0], (0, 5, 1)), aug(scenes[0], (0, 5, 2))
    assert all(np.array_equal(a[k], b[k]) for k in SCENE_ARRAYS)
    assert aug.draw((0, 5, 1)) != aug.draw((0, 5, 2))
    assert not np.array_equal(a["lane_points"], c["lane_points"])
    draws = [aug.draw(s) for s in range(400)]
    angles, mirrors = np.array([a for a, _ in draws]), np.array([m for _, m in draws])
    assert 0.4 < mirrors.mean() < 0.6 and angles.min() < -3.0 and angles.max() > 3.0 and np.all(angles < np.pi)
    off = SceneAugment(dataset.world.roi_half, rotate=False, reflect=False)
    assert off(scenes[0], 3) is scenes[0]


def test_quarter_turns_keep_the_whole_scene_and_leave_the_other_draws_alone(dataset, scenes) -> None:
    """quarter_share q: a share q of the draws is an exact multiple of pi/2 (all four turns occur), the rest the
    angle that q = 0 draws for the same seed, and the mirrors are q = 0's; a quarter turn keeps every target and
    every point of a scene (the square RoI maps onto itself), which a generic angle does not."""
    plain, half = SceneAugment.for_world(dataset.world), SceneAugment.for_world(dataset.world, quarter_share=0.5)
    draws = [(plain.draw(s), half.draw(s)) for s in range(400)]
    quarter = [h for p, h in draws if h != p]
    assert all(p[1] == h[1] for p, h in draws)                                    # the same mirrors
    assert 0.4 < len(quarter) / len(draws) < 0.6
    assert {round(a / (np.pi / 2)) for a, _ in quarter} == {-1, 0, 1, 2}
    assert all(a / (np.pi / 2) == round(a / (np.pi / 2)) for a, _ in quarter)     # exact multiples
    always = SceneAugment.for_world(dataset.world, quarter_share=1.0)
    assert all((always.draw(s)[0] / (np.pi / 2)).is_integer() for s in range(50))  # share 1: every draw a turn
    roi = dataset.world.roi_half
    for scene in scenes:
        in_roi = int((np.abs(scene["points"][:, :2]) <= roi).all(axis=1).sum())   # the grid's points
        for angle in (np.pi / 2, np.pi, -np.pi / 2):
            out = rotate_scene(scene, angle, roi)
            assert len(out["boxes"]) == len(scene["boxes"]) and len(out["points"]) == in_roi
    assert any(len(rotate_scene(scene, 0.6, roi)["points"])
               < int((np.abs(scene["points"][:, :2]) <= roi).all(axis=1).sum()) for scene in scenes)
    with pytest.raises(ValueError, match="quarter_share"):
        SceneAugment(dataset.world.roi_half, quarter_share=1.5)


def test_outputs_pass_the_schema_validation_with_the_same_dtypes(dataset, scenes, roi) -> None:
    aug = SceneAugment.for_world(dataset.world)
    for i, scene in enumerate(scenes):
        for out in (rotate_scene(scene, 2.0, roi), reflect_scene(scene), aug(scene, (1, 2, i))):
            validate_scene(schema_part(out), "augmented", dataset.sizes)
            assert all(out[k].dtype == scene[k].dtype for k in SCENE_ARRAYS)
            for key, (_, _, heading) in FRAME_ARRAYS.items():
                if heading is not None and out[key].size:
                    assert np.all(np.abs(out[key][..., heading]) <= np.pi), key
            assert out["scene_name"] == scene["scene_name"]


def test_augment_then_lane_graph(dataset, scenes) -> None:
    aug, graph = SceneAugment.for_world(dataset.world), LaneGraphTransform(MAP_CFG)
    out = augmented(scenes[1], (0, 1, 0), aug, graph)
    angle, mirror = aug.draw((0, 1, 0))
    scene = reflect_scene(scenes[1]) if mirror else scenes[1]
    ref = build_lane_graph(rotate_scene(scene, angle, dataset.world.roi_half), MAP_CFG)
    assert all(np.array_equal(out["lane_graph"][k], ref[k]) for k in ref)
    with pytest.raises(ValueError, match="before building its lane graph"):
        aug(out, 0)


def test_evaluation_transform_rotates_whole_scenes(dataset) -> None:
    from minidetra.config import get_config
    from minidetra.evaluate import scene_transform

    cfg = get_config("tiny")
    raw = dataset[0]
    plain = scene_transform(cfg, dataset.world)(raw)
    np.testing.assert_array_equal(plain["boxes"], raw["boxes"])
    turned = scene_transform(cfg, dataset.world, 90.0)(raw)              # a quarter turn keeps the RoI square
    expect = rotate_scene(raw, np.pi / 2, dataset.world.roi_half)
    np.testing.assert_array_equal(turned["boxes"], expect["boxes"])
    np.testing.assert_allclose(turned["lane_graph"]["node_pose"][:, :2],
                               plain["lane_graph"]["node_pose"][:, :2] @ np.array([[0.0, 1.0], [-1.0, 0.0]]),
                               atol=1e-4)
