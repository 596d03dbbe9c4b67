"""Tests of the toy-world simulator (SPEC §5): the promises a scene makes, checked from its arrays alone.

Geometry is checked against independent code: shapely polygons for box overlaps, a brute-force point-to-segment
distance for "on a lane", and a point-in-box count for the LiDAR points per object. The time it takes to
generate a scene is a benchmark, not a test: `python -m minidetra bench data`.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
from shapely.geometry import Polygon

from minidetra.angles import wrap_angle, wrap_angle_np, wrap_angle_np_complex
from minidetra.config import WorldConfig
from minidetra.data.schema import (BEHAVIOURS, BOUNDARY_CURB, BOUNDARY_DASHED, BOUNDARY_NONE, BOUNDARY_SOLID,
                                   FIXED_SIZES, SCENE_ARRAYS)
from minidetra.sim import generate_scene, simulate_world
from minidetra.sim.roads import PARKING_STRIP
from minidetra.sim.traffic import (B_COMMIT, CURB_GAP, DRIVE_ON, NO_RED_LIGHT, STOP, VEHICLE_TYPES, _poses,
                                   obstacle_ahead, red_light_decisions)

CFG = WorldConfig()
SEEDS = (0, 2, 3, 4, 5, 12, 13, 16, 17, 23)   # all layouts and behaviours; 2, 4, 13, 16, 17, 23 branch
PARKED = BEHAVIOURS.index("parked")


@pytest.fixture(scope="module")
def scenes() -> dict[int, dict[str, np.ndarray]]:
    return {seed: generate_scene(seed) for seed in SEEDS}


# ------------------------------------------------------------------------------------------------------------
# Independent geometry helpers
# ------------------------------------------------------------------------------------------------------------
def polygon(box: np.ndarray) -> Polygon:
    x, y, l, w, th = (float(v) for v in box[:5])
    c, s = np.cos(th), np.sin(th)
    return Polygon([(x + c * dx - s * dy, y + s * dx + c * dy)
                    for dx, dy in ((l / 2, w / 2), (-l / 2, w / 2), (-l / 2, -w / 2), (l / 2, -w / 2))])


def lanes_of(scene: dict) -> list[np.ndarray]:
    off = scene["lane_offsets"]
    return [scene["lane_points"][off[i]:off[i + 1]].astype(np.float64) for i in range(len(off) - 1)]


def distance_to_lanes(xy: np.ndarray, lanes: list[np.ndarray]) -> np.ndarray:
    """(Q, Ln) distance of points xy (Q, 2) to each lane polyline (exact point-to-segment distance)."""
    out = np.empty((len(xy), len(lanes)))
    for k, pts in enumerate(lanes):
        a, b = pts[:-1], pts[1:]                                           # (S-1, 2)
        ab = b - a
        t = np.clip(((xy[:, None] - a) * ab).sum(-1) / np.maximum((ab ** 2).sum(-1), 1e-12), 0.0, 1.0)
        closest = a + t[..., None] * ab                                     # (Q, S-1, 2)
        out[:, k] = np.linalg.norm(xy[:, None] - closest, axis=-1).min(axis=1)
    return out


def lane_heading_near(xy: np.ndarray, pts: np.ndarray) -> float:
    i = int(np.argmin(np.linalg.norm(pts - xy, axis=1)))
    d = pts[min(i + 1, len(pts) - 1)] - pts[max(i - 1, 0)]
    return float(np.arctan2(d[1], d[0]))


def angle_diff(a: float, b: float) -> float:
    return abs(float(np.angle(np.exp(1j * (a - b)))))


# ------------------------------------------------------------------------------------------------------------
# Format and determinism
# ------------------------------------------------------------------------------------------------------------
def test_arrays_match_schema(scenes):
    for seed, scene in scenes.items():
        assert set(scene) == set(SCENE_ARRAYS), seed
        sizes: dict[str, int] = {}
        for key, (dtype, shape, _) in SCENE_ARRAYS.items():
            arr = scene[key]
            assert isinstance(arr, np.ndarray) and arr.dtype == dtype, (seed, key, arr.dtype)
            assert arr.ndim == len(shape), (seed, key, arr.shape)
            for dim, size in zip(shape, arr.shape):
                if isinstance(dim, int):
                    assert size == dim, (seed, key)
                    continue
                symbol, plus = (dim.split("+") + ["0"])[:2]
                size -= int(plus)
                if symbol in FIXED_SIZES:
                    assert size == FIXED_SIZES[symbol], (seed, key)
                assert sizes.setdefault(symbol, size) == size, (seed, key, symbol)
        assert int(scene["seed"]) == seed
        assert all(np.isfinite(scene[k]).all() for k, (dt, _, _) in SCENE_ARRAYS.items() if dt.kind == "f")


def test_same_seed_same_bytes_different_seed_different_scene(scenes):
    again = generate_scene(SEEDS[0])
    for key, arr in scenes[SEEDS[0]].items():
        assert arr.dtype == again[key].dtype and arr.tobytes() == again[key].tobytes(), key
    other = scenes[SEEDS[1]]
    assert not np.array_equal(scenes[SEEDS[0]]["lane_points"], other["lane_points"])
    assert not np.array_equal(scenes[SEEDS[0]]["points"], other["points"])


def _one_ulp_off(fn):
    """`fn` with every float result moved one unit in the last place up: how another CPU's numpy may round."""
    def shifted(*args, **kwargs):
        out = np.asarray(fn(*args, **kwargs))
        if out.dtype.kind == "c":
            return np.nextafter(out.real, np.inf) + 1j * np.nextafter(out.imag, np.inf)
        return np.nextafter(out, np.inf)
    return shifted


def test_scene_bytes_do_not_depend_on_how_numpy_rounds_its_transcendental_functions(scenes, monkeypatch):
    """numpy computes np.sin, np.cos, np.tan, np.arctan2 (and np.angle through it) with Intel's SVML on AVX-512
    CPUs and with the C library elsewhere, which round differently in the last bit. The simulator and the
    augmentation use `minidetra.libm` instead, so a numpy that rounds every such result otherwise leaves the
    scene bytes as they are."""
    from minidetra.data.augment import rotate_scene
    before = rotate_scene(scenes[SEEDS[0]], 0.7, WorldConfig().roi_half)
    for name in ("sin", "cos", "tan", "arctan2", "angle", "exp"):
        monkeypatch.setattr(np, name, _one_ulp_off(getattr(np, name)))
    assert np.sin(0.5) != math.sin(0.5)                                    # the patch is in place
    for seed in SEEDS[:2]:
        again = generate_scene(seed)
        for key, arr in scenes[seed].items():
            assert arr.tobytes() == again[key].tobytes(), (seed, key)
    after = rotate_scene(scenes[SEEDS[0]], 0.7, WorldConfig().roi_half)
    for key, arr in before.items():
        assert np.asarray(arr).tobytes() == np.asarray(after[key]).tobytes(), key


# Train scene 214 of the shipped checkpoint's training data (seed 0, checkpoints/tiny/train_manifest.json): its
# junction lanes are cubic Bezier curves whose `(1 - u) ** 3` numpy's AVX-512 pow rounded otherwise.
SVML_POWER_SEED = 2526281955258255879


def _scene_digests(seeds) -> dict:
    import hashlib
    return {(seed, key): hashlib.sha256(np.ascontiguousarray(arr).tobytes()).hexdigest()
            for seed in seeds for key, arr in generate_scene(seed).items()}


def test_scene_bytes_are_the_same_with_numpys_avx512_loops_switched_off():
    """numpy picks its SIMD loops when it is imported, by what the CPU offers; `NPY_DISABLE_CPU_FEATURES` switches
    the AVX-512 ones off, which is what a CPU without AVX-512 runs. A scene generated in a process without them has
    the bytes of one generated here. Only an AVX-512 CPU can tell the two apart (elsewhere both are the same
    loops): there it failed for the seed below before the simulator's powers went through `minidetra.libm`."""
    import json
    import os
    import subprocess
    import sys
    try:
        from numpy._core._multiarray_umath import __cpu_dispatch__, __cpu_features__
    except ImportError:                                                    # numpy < 2: another private layout
        pytest.skip("this numpy does not list its CPU dispatch targets")
    avx512 = [f for f in __cpu_dispatch__ if f.startswith("AVX512") or f == "X86_V4"]
    if not any(__cpu_features__.get(f) for f in avx512):
        pytest.skip("this CPU has no AVX-512: numpy runs the same loops with and without them")
    seeds = (SVML_POWER_SEED, SEEDS[0])
    code = ("import json, sys; sys.path.insert(0, 'tests'); from test_sim import _scene_digests; "
            f"print(json.dumps([[s, k, v] for (s, k), v in _scene_digests({seeds!r}).items()]))")
    env = {**os.environ, "NPY_DISABLE_CPU_FEATURES": " ".join(avx512), "OMP_NUM_THREADS": "1"}
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    run = subprocess.run([sys.executable, "-c", code], env=env, cwd=root, capture_output=True, text=True,
                         check=True)
    without = {(s, k): v for s, k, v in json.loads(run.stdout.strip().splitlines()[-1])}
    here = _scene_digests(seeds)
    assert without.keys() == here.keys()
    assert [key for key in here if here[key] != without[key]] == []


def test_angles_are_wrapped(scenes):
    for scene in scenes.values():
        for angles in (scene["boxes"][:, 4], scene["history"][..., 2], scene["futures"][..., 2],
                       scene["ego_past"][:, 2], scene["ego_future"][:, 2], scene["structures"][:, 4]):
            assert np.all(angles > -np.pi) and np.all(angles <= np.pi)


def test_the_simulators_wrap_recipes_follow_the_rule_of_wrap_angle():
    """The simulator keeps its own two recipes (for byte-identical scenes); both wrap as `wrap_angle` does, up to
    rounding, and `wrap_angle_np` stays inside (-pi, pi]."""
    theta = np.concatenate([np.linspace(-20.0, 20.0, 4001), np.pi * np.arange(-5.0, 6.0)])
    ref = wrap_angle(theta)
    assert np.all(ref > -np.pi) and np.all(ref <= np.pi)
    for recipe in (wrap_angle_np, wrap_angle_np_complex):
        assert np.abs(wrap_angle(recipe(theta) - ref)).max() < 1e-12, recipe.__name__
    assert np.all(wrap_angle_np(theta) > -np.pi) and np.all(wrap_angle_np(theta) <= np.pi)


# ------------------------------------------------------------------------------------------------------------
# LiDAR
# ------------------------------------------------------------------------------------------------------------
def test_points_are_sorted_sweeps_inside_keep_region(scenes):
    for scene in scenes.values():
        pts = scene["points"]
        assert np.all(np.diff(pts[:, 3]) >= 0)
        np.testing.assert_allclose(np.unique(pts[:, 3]), CFG.sweep_times, atol=1e-6)
        assert np.all(np.abs(pts[:, :2]) <= CFG.keep_half + 1e-4)
        assert pts[:, 2].min() > -0.2 and pts[:, 2].max() < 20.0          # ground (noise) ... building tops
        counts = np.array([(pts[:, 3] == t).sum() for t in np.unique(pts[:, 3])])
        assert counts.min() > 0.5 * counts.max()                           # every sweep is a full revolution


def test_num_points_matches_points_inside_boxes(scenes):
    """Points that hit a vehicle lie on its box at that sweep's pose (within range noise)."""
    for scene in scenes.values():
        pts = scene["points"]
        for n in range(len(scene["boxes"])):
            l, w = scene["boxes"][n, 2:4]
            inside_any, inside_high = 0, 0
            for h, t in enumerate(CFG.sweep_times):
                p = pts[np.isclose(pts[:, 3], t)]
                x, y, th = scene["history"][n, h]
                c, s = np.cos(th), np.sin(th)
                u = (p[:, 0] - x) * c + (p[:, 1] - y) * s
                v = -(p[:, 0] - x) * s + (p[:, 1] - y) * c
                box = ((np.abs(u) <= l / 2 + 0.12) & (np.abs(v) <= w / 2 + 0.12)
                       & (p[:, 2] <= scene["heights"][n] + 0.12))
                inside_any += int(box.sum())
                inside_high += int((box & (p[:, 2] > 0.15)).sum())
            assert inside_high <= scene["num_points"][n] <= inside_any


def test_moving_vehicles_leave_trails_behind_them(scenes):
    """Oldest-sweep points on a moving vehicle all lie behind its t = 0 front by about the distance it drove
    in 0.4 s, and on average the oldest sweep's points sit that distance behind the newest sweep's."""
    shifts = []
    for scene in scenes.values():
        pts = scene["points"]
        for n in range(len(scene["boxes"])):
            x, y, l, w, th = scene["boxes"][n]
            disp = float(np.linalg.norm(scene["history"][n, -1, :2] - scene["history"][n, 0, :2]))
            if disp / (CFG.sweep_times[-1] - CFG.sweep_times[0]) < 3.0:
                continue
            c, s = np.cos(th), np.sin(th)
            u = (pts[:, 0] - x) * c + (pts[:, 1] - y) * s                  # along the t = 0 heading
            v = -(pts[:, 0] - x) * s + (pts[:, 1] - y) * c
            near = (np.abs(v) < w / 2 + 0.3) & (u > -l / 2 - disp - 0.5) & (u < l / 2 + 0.5) & (pts[:, 2] > 0.3)
            old, new = near & (pts[:, 3] == pts[:, 3].min()), near & (pts[:, 3] == 0.0)
            if old.sum() < 3 or new.sum() < 3:
                continue
            assert u[old].max() < l / 2 - disp + 0.25                      # nothing ahead of the old front
            shifts.append((u[new].mean() - u[old].mean()) / disp)
    assert len(shifts) >= 5 and np.mean(shifts) > 0.7


# ------------------------------------------------------------------------------------------------------------
# Targets and labels
# ------------------------------------------------------------------------------------------------------------
def test_targets_lie_in_roi_and_have_points(scenes):
    total = 0
    for scene in scenes.values():
        assert np.all(np.abs(scene["boxes"][:, :2]) <= CFG.roi_half + 1e-4)
        assert np.all(scene["num_points"] >= 1)
        np.testing.assert_array_equal(scene["history"][:, -1], scene["boxes"][:, [0, 1, 4]])
        assert np.all((scene["boxes"][:, 2] > 4.0) & (scene["boxes"][:, 2] < 8.1))       # realistic sizes
        assert np.all((scene["boxes"][:, 3] > 1.7) & (scene["boxes"][:, 3] < 2.6))
        total += len(scene["boxes"])
    assert total >= 3 * len(scenes)                                        # several targets per scene


def test_boxes_of_different_vehicles_never_overlap(scenes):
    """At t = 0 (the boxes) and at every future waypoint where both vehicles are valid."""
    for seed, scene in scenes.items():
        boxes, fut, valid = scene["boxes"], scene["futures"], scene["future_valid"]
        for i in range(len(boxes)):
            for j in range(i + 1, len(boxes)):
                assert polygon(boxes[i]).intersection(polygon(boxes[j])).area < 1e-6, (seed, i, j)
                for f in np.flatnonzero(valid[i] & valid[j]):
                    a = np.r_[fut[i, f, :2], boxes[i, 2:4], fut[i, f, 2]]
                    b = np.r_[fut[j, f, :2], boxes[j, 2:4], fut[j, f, 2]]
                    assert polygon(a).intersection(polygon(b)).area < 1e-6, (seed, i, j, f)


def test_futures_follow_lane_centrelines_and_parked_cars_stand_off_them(scenes):
    for seed, scene in scenes.items():
        lanes = lanes_of(scene)
        for n in range(len(scene["boxes"])):
            if scene["behaviour"][n] == PARKED:
                d = distance_to_lanes(scene["boxes"][n:n + 1, :2].astype(np.float64), lanes).min()
                assert d > 1.5, (seed, n, d)
                continue
            xy = scene["futures"][n][scene["future_valid"][n], :2].astype(np.float64)
            if len(xy):
                assert distance_to_lanes(xy, lanes).min(axis=1).max() < 0.6, (seed, n)


def test_parked_vehicles_never_move(scenes):
    parked = 0
    for scene in scenes.values():
        for n in np.flatnonzero(scene["behaviour"] == PARKED):
            pose = scene["boxes"][n, [0, 1, 4]]
            np.testing.assert_allclose(scene["history"][n], np.broadcast_to(pose, (CFG.num_sweeps, 3)),
                                       atol=1e-5)
            assert scene["future_valid"][n].all()
            np.testing.assert_allclose(scene["futures"][n], np.broadcast_to(pose, (CFG.future_steps, 3)), atol=1e-5)
            assert not scene["dynamic"][n] and not scene["branching"][n]
            parked += 1
    assert parked >= 3


def test_validity_dynamic_and_behaviour_labels(scenes):
    partly_invalid = 0
    for scene in scenes.values():
        valid = scene["future_valid"]
        assert np.all(np.diff(valid.astype(int), axis=1) <= 0)             # once gone, gone for good
        assert np.all(scene["futures"][~valid] == 0)
        assert np.all(np.abs(scene["futures"][valid][:, :2]) <= CFG.map_half + 1e-3)
        partly_invalid += int(((~valid.all(1)) & valid.any(1)).sum())
        shift = np.linalg.norm(scene["futures"][..., :2] - scene["boxes"][:, None, :2], axis=-1)
        moved = np.where(valid, shift, 0.0).max(axis=1)
        has_future = valid.any(axis=1)
        np.testing.assert_array_equal(scene["dynamic"][has_future],
                                      (moved > CFG.dynamic_threshold)[has_future])
        stopped = scene["behaviour"] == BEHAVIOURS.index("stopped")
        assert not np.any(scene["dynamic"][stopped])
        moving = np.isin(scene["behaviour"], [BEHAVIOURS.index(b) for b in ("cruising", "slowing")])
        assert np.all(scene["dynamic"][moving])
    assert partly_invalid >= 1
    behaviours = np.concatenate([s["behaviour"] for s in scenes.values()])
    assert set(np.unique(behaviours)) == set(range(len(BEHAVIOURS)))      # every behaviour occurs
    assert np.concatenate([s["dynamic"] for s in scenes.values()]).mean() > 0.3


def test_ego_poses(scenes):
    speeds = []
    for scene in scenes.values():
        np.testing.assert_allclose(scene["ego_past"][-1], 0.0, atol=1e-5)
        speeds.append(np.linalg.norm(scene["ego_future"][-1, :2]) / (CFG.future_steps * CFG.future_dt))
    assert max(speeds) > 3.0                                               # the ego drives in some scenes


# ------------------------------------------------------------------------------------------------------------
# Map
# ------------------------------------------------------------------------------------------------------------
def test_lane_graph_is_consistent(scenes):
    with_successors = 0
    for seed, scene in scenes.items():
        lanes = lanes_of(scene)
        left, right, bnd = scene["lane_left"], scene["lane_right"], scene["lane_boundary"]
        for i, pts in enumerate(lanes):
            assert np.all(np.abs(pts) <= CFG.map_half + 1e-3)
            assert np.linalg.norm(np.diff(pts, axis=0), axis=1).max() <= 1.0 + 1e-3
            if scene["lane_intersection"][i]:
                assert tuple(bnd[i]) == (BOUNDARY_NONE, BOUNDARY_NONE) and left[i] == right[i] == -1
            for side, nb in ((0, left[i]), (1, right[i])):
                if nb < 0:
                    continue
                assert (right if side == 0 else left)[nb] == i, (seed, i)              # mutual
                assert bnd[i, side] == BOUNDARY_DASHED
                dist = distance_to_lanes(pts, [lanes[nb]])[:, 0]        # the neighbour may be cut shorter
                mid = pts[int(np.argmin(dist))]
                assert abs(dist.min() - scene["lane_width"][i]) < 0.5, (seed, i, dist.min())
                h = lane_heading_near(mid, pts)
                assert angle_diff(h, lane_heading_near(mid, lanes[nb])) < 0.2
                to_nb = lanes[nb][np.argmin(np.linalg.norm(lanes[nb] - mid, axis=1))] - mid
                lateral = -np.sin(h) * to_nb[0] + np.cos(h) * to_nb[1]                # > 0: to the left
                assert (lateral > 0) == (side == 0), (seed, i)
            if not scene["lane_intersection"][i]:
                assert bnd[i, 0] in (BOUNDARY_SOLID, BOUNDARY_DASHED, BOUNDARY_CURB)
                if bnd[i, 1] == BOUNDARY_CURB:                 # (a dashed side may lose its neighbour
                    assert right[i] < 0                         #  when that lane lies outside the map)
        for i, j in scene["lane_successors"]:
            assert np.linalg.norm(lanes[i][-1] - lanes[j][0]) < 0.05, (seed, i, j)
        with_successors += int(len(scene["lane_successors"]) > 0)
        st = scene["structures"]
        assert len(st) and np.all(st[:, 2:4] > 0) and np.all(st[:, 5] > 0)
        # no structure stands on a lane
        for g in st:
            corners = np.array(polygon(g).exterior.coords)
            assert distance_to_lanes(np.vstack([corners, g[:2]]).astype(np.float64), lanes).min() > 1.5
    assert with_successors >= len(scenes) - 1


def test_some_scenes_branch_at_lanes_with_several_successors(scenes):
    branching = 0
    for seed, scene in scenes.items():
        lanes = lanes_of(scene)
        n_succ = np.bincount(scene["lane_successors"][:, 0], minlength=len(lanes))
        for n in np.flatnonzero(scene["branching"]):
            xy, th = scene["boxes"][n, :2].astype(np.float64), float(scene["boxes"][n, 4])
            d = distance_to_lanes(xy[None], lanes)[0]
            own = [k for k in np.flatnonzero(d < 0.6) if angle_diff(lane_heading_near(xy, lanes[k]), th) < 0.5]
            assert any(n_succ[k] >= 2 for k in own), (seed, n)
            branching += 1
    assert branching >= 3


def test_other_route_choices_change_branching_futures_but_not_the_past(scenes):
    seed = 23
    base = scenes[seed]
    assert base["branching"].any()
    changed = False
    for route_seed in (1, 2, 3):
        alt = generate_scene(seed, route_seed=route_seed)
        for key in ("points", "boxes", "history", "object_id", "num_points", "ego_past", "lane_points"):
            np.testing.assert_array_equal(alt[key], base[key])
        br = base["branching"]
        diff = np.abs(alt["futures"][br] - base["futures"][br]).max()
        changed |= bool(diff > 1.0)
    assert changed


def test_world_is_collision_free_at_every_simulation_step():
    """All vehicles (not only targets), every 0.1 s step, with shapely."""
    world = simulate_world(12)
    run, tr = world.run, world.traffic
    for k in range(0, len(run.t), 2):
        ids = np.flatnonzero(run.valid[k])
        polys = [polygon(np.r_[run.pose[k, i, :2], tr.length[i], tr.width[i], run.pose[k, i, 2]]) for i in ids]
        for a in range(len(ids)):
            for b in range(a + 1, len(ids)):
                assert polys[a].intersection(polys[b]).area < 1e-6, (k, ids[a], ids[b])


def test_a_world_without_other_vehicles_gives_an_empty_but_valid_scene():
    scene = generate_scene(3, WorldConfig(min_vehicles=0, max_vehicles=0))
    assert scene["boxes"].shape == (0, 5) and scene["futures"].shape == (0, CFG.future_steps, 3)
    assert scene["history"].shape == (0, CFG.num_sweeps, 3) and len(scene["points"]) > 1000
    assert set(scene) == set(SCENE_ARRAYS)
    assert all(scene[k].dtype == dtype for k, (dtype, _, _) in SCENE_ARRAYS.items())


def test_bad_config_is_rejected():
    with pytest.raises(ValueError, match="sim_dt"):
        generate_scene(0, WorldConfig(sim_dt=0.3))


# ------------------------------------------------------------------------------------------------------------
# Traffic rules, checked piece by piece
# ------------------------------------------------------------------------------------------------------------
def test_parked_cars_fit_in_the_parking_strip():
    """Parked vehicles are cars; CURB_GAP plus the widest car must fit between the lane edge and the curb line."""
    widest_car = VEHICLE_TYPES["car"][2][1]
    assert CURB_GAP + widest_car <= PARKING_STRIP


def test_red_light_decisions_follow_the_rule_and_obstacle_ahead_only_reads():
    """Against a per-vehicle loop: facing red, a vehicle stops unless that needs more than B_COMMIT m/s^2; the
    decision sticks while the light stays red and is forgotten on green. `obstacle_ahead` changes none of its
    inputs, and for a stopping vehicle a red line nearer than the vehicle ahead becomes the (standing) obstacle."""
    seen, replaced = set(), 0
    for seed in (3, 17, 23):
        world = simulate_world(seed)
        table, tr, valid = world.table, world.traffic, world.run.valid[-1]
        all_red = np.zeros(world.signal.num_groups, dtype=bool)
        none = np.full(tr.n, NO_RED_LIGHT)
        decision = red_light_decisions(table, tr, valid, all_red, none)
        assert (none == NO_RED_LIGHT).all()                                     # a new array, the old one kept
        to_line = np.full(tr.n, np.inf)
        for i in range(tr.n):
            if not valid[i] or tr.parked[i] or table.signal_group[tr.lane[i]] < 0:
                assert decision[i] == NO_RED_LIGHT
                continue
            to_line[i] = table.length[tr.lane[i]] - tr.s[i] - tr.length[i] / 2
            needed = tr.speed[i] ** 2 / (2 * max(to_line[i], 0.1))                # m/s^2 to stop at the line
            assert decision[i] == (DRIVE_ON if needed > B_COMMIT else STOP)
        seen |= set(decision.tolist())
        swapped = np.select([decision == STOP, decision == DRIVE_ON], [DRIVE_ON, STOP], decision)
        np.testing.assert_array_equal(red_light_decisions(table, tr, valid, all_red, swapped), swapped)
        assert (red_light_decisions(table, tr, valid, ~all_red, swapped) == NO_RED_LIGHT).all()

        pose = _poses(table, tr)
        inputs = [pose, valid, all_red, tr.s, tr.speed, tr.lane]
        kept = [a.copy() for a in inputs]
        gap, v_lead = obstacle_ahead(table, tr, pose, valid, all_red, stopping=np.zeros(tr.n, dtype=bool))
        gap_s, v_lead_s = obstacle_ahead(table, tr, pose, valid, all_red, stopping=decision == STOP)
        assert all(np.array_equal(a, b) for a, b in zip(inputs, kept))
        line = (decision == STOP) & (to_line < gap)
        np.testing.assert_array_equal(gap_s, np.where(line, to_line, gap))
        np.testing.assert_array_equal(v_lead_s, np.where(line, 0.0, v_lead))
        replaced += int(line.sum())
    assert seen == {NO_RED_LIGHT, STOP, DRIVE_ON} and replaced > 0
