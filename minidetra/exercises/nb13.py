"""Checks of the exercises of notebook 13, real data (Argoverse 2).

Each `check_exercise_<n>` compares the learner's function with an independent computation: hand-made point
clouds whose answer is known by construction, and the converted AV2 scenes (exercises 1 and 2); scipy's
connected components and breadth-first shortest paths on hand-made graphs and the notebook's lane graphs
(exercise 3). What the functions are then used for (the AP sweep, the gain of the lift, the whole map) stays an
experiment for the learner, with no check. A failing check raises AssertionError with what was expected, what
came, and a hint; it never prints the answer.
"""
from __future__ import annotations

from typing import Callable, Sequence

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components, shortest_path

from minidetra.exercises.nb00 import attempt, require

GROUND_RING = (12.0, 20.0)        # metres from the ego: where the notebook reads the ground height
GROUND_PERCENTILE = 5.0


# --- exercise 1: thinning out each sweep ------------------------------------------------------------------------

def _sweeps(seed: int, sizes: Sequence[int]) -> np.ndarray:
    """A point cloud (sum(sizes), 4) of distinct rows, one sweep time per entry of `sizes`, oldest first."""
    rng = np.random.default_rng(seed)
    times = -0.1 * np.arange(len(sizes) - 1, -1, -1)
    rows = [np.c_[rng.uniform(-40, 40, (n, 2)), rng.uniform(-2, 3, (n, 1)), np.full((n, 1), t)]
            for n, t in zip(sizes, times)]
    return np.concatenate(rows).astype(np.float32)


def check_exercise_1(thin_per_sweep: Callable, scenes: Sequence[dict] = ()) -> None:
    """Exercise 1: keep a share of the points of every sweep.

    thin_per_sweep(points (P, 4), keep, seed) -> (P', 4): for every sweep (the distinct values of column 3), a draw
    without replacement of int(keep * n) of its n points, the same draw for the same seed; the rows kept in their
    original order; the input unchanged. Checked on hand-made sweeps of very different sizes (where thinning the
    whole cloud at once keeps the wrong number per sweep) and on the points of `scenes`.
    """
    clouds = [(_sweeps(3, [20, 400, 3, 1500, 77]), "hand-made sweeps of 20, 400, 3, 1500 and 77 points")]
    clouds += [(np.asarray(s["points"]), f"scene {i}'s points") for i, s in enumerate(scenes)]
    for points, name in clouds:
        before = points.copy()
        index = {tuple(row): i for i, row in enumerate(points.tolist())}
        distinct = len(index) == len(points)
        for keep in (1.0, 0.37, 0.05, 0.0):
            got = np.asarray(attempt(1, thin_per_sweep, points, keep, 0))
            require(np.array_equal(points, before), 1, f"{name}: your function changed the points it was given",
                    "draw an index array and return points[index], a new array")
            require(got.ndim == 2 and got.shape[1] == 4, 1,
                    f"{name}, keep {keep}: expected an array (P', 4), got shape {got.shape}",
                    "keep whole rows (x, y, z, t)")
            for t in np.unique(points[:, 3]):
                n, kept = int((points[:, 3] == t).sum()), int((got[:, 3] == t).sum())
                require(kept == int(keep * n), 1,
                        f"{name}, keep {keep}: the sweep at t = {t:.1f} s has {n} points, you kept {kept} of "
                        f"them, expected int({keep} * {n}) = {int(keep * n)}",
                        "draw from each sweep separately: thinning the whole cloud at once keeps a random number "
                        "per sweep")
            if not distinct:
                continue
            rows = [index.get(tuple(row)) for row in got.tolist()]
            require(None not in rows, 1, f"{name}, keep {keep}: you returned points that are not in the input",
                    "return rows of the input, unchanged")
            require(len(set(rows)) == len(rows), 1, f"{name}, keep {keep}: a point comes back more than once",
                    "draw without replacement (rng.choice(n, k, replace=False))")
            require(rows == sorted(rows), 1, f"{name}, keep {keep}: the kept rows are not in their original order",
                    "sort the drawn indices before taking the rows")
        half = np.asarray(attempt(1, thin_per_sweep, points, 0.5, 0))
        require(np.array_equal(half, np.asarray(attempt(1, thin_per_sweep, points, 0.5, 0))), 1,
                f"{name}: the same seed gave two different draws",
                "make the generator from the seed: np.random.default_rng(seed)")
        if len(points) >= 100:
            other = np.asarray(attempt(1, thin_per_sweep, points, 0.5, 1))
            require(not np.array_equal(half, other), 1, f"{name}: seeds 0 and 1 gave the same draw",
                    "the seed must choose the draw")
    print(f"exercise 1 passes: every sweep thinned to its share, without replacement, in order, "
          f"on {len(clouds)} clouds")


# --- exercise 2: the ground at z = 0 ------------------------------------------------------------------------------

def ground_height(points: np.ndarray) -> float:
    """The notebook's ground estimate: the 5th percentile of z over the points 12-20 m from the ego."""
    r = np.hypot(points[:, 0], points[:, 1])
    z = points[(r > GROUND_RING[0]) & (r < GROUND_RING[1]), 2]
    return float(np.percentile(z, GROUND_PERCENTILE))


def _flat_ground(seed: int, height: float) -> dict:
    """A hand-made scene: a flat road at z = height (400 points) under 800 points of cars and walls, so that the
    median height lies above the road."""
    rng = np.random.default_rng(seed)
    r, a = rng.uniform(5, 30, 1200), rng.uniform(-np.pi, np.pi, 1200)
    z = np.r_[np.full(400, height), height + rng.uniform(0.3, 2.5, 800)]
    points = np.c_[r * np.cos(a), r * np.sin(a), z, -0.1 * rng.integers(0, 5, 1200)].astype(np.float32)
    return {"points": points, "boxes": np.zeros((0, 5), np.float32), "name": f"flat road at z = {height} m"}


def check_exercise_2(lift_to_ground: Callable, scenes: Sequence[dict] = ()) -> None:
    """Exercise 2: move a scene's points so that its own ground lies at z = 0.

    lift_to_ground(scene) -> a new scene dict: the same keys and values, except "points", whose z is raised by
    minus the scene's ground height (`ground_height`: the 5th percentile of z 12-20 m from the ego); x, y and t
    unchanged; the scene given left unchanged. Checked on hand-made flat roads at known heights and on `scenes`.
    """
    cases = [_flat_ground(4, -0.8), _flat_ground(5, 0.35)] + list(scenes)
    for i, scene in enumerate(cases):
        name = scene["name"] if i < 2 else f"scene {i - 2}"
        points = np.asarray(scene["points"])
        before = points.copy()
        got = attempt(2, lift_to_ground, scene)
        require(isinstance(got, dict), 2, f"expected a scene dict, got {type(got).__name__}",
                "return {**scene, 'points': lifted}")
        require(np.array_equal(np.asarray(scene["points"]), before), 2,
                f"{name}: the scene you were given changed", "build a new points array; do not write into it")
        require(set(got) == set(scene) and all(got[k] is scene[k] for k in scene if k != "points"), 2,
                f"{name}: the scene's other entries must come back unchanged",
                "copy the dict and replace only 'points'")
        lifted = np.asarray(got["points"])
        require(lifted.shape == points.shape, 2, f"{name}: points {points.shape} came back as {lifted.shape}",
                "move every point; drop none")
        require(np.array_equal(lifted[:, [0, 1, 3]], points[:, [0, 1, 3]]), 2,
                f"{name}: x, y or t changed", "only z moves")
        shift = lifted[:, 2].astype(np.float64) - points[:, 2]
        require(np.ptp(shift) < 1e-5, 2, f"{name}: the points did not all move by the same height",
                "add one number to the whole z column")
        ground, new_ground = ground_height(points), ground_height(lifted)
        require(abs(new_ground) < 1e-4, 2,
                f"{name}: the ground was at {ground:+.3f} m and is now at {new_ground:+.3f} m, expected 0",
                "lift by minus this scene's own ground height (5th percentile of z, 12-20 m from the ego); a "
                "median or a mean over all points lands on the cars, not the road")
    print(f"exercise 2 passes: {len(cases)} scenes with their ground at z = 0, nothing else moved")


# --- exercise 3: how many hops cross the lane graph --------------------------------------------------------------

def _reference_hops(graph: dict) -> tuple[int, int]:
    """(the largest number of hops between two connected nodes, the number of connected components), edges
    taken both ways whatever their type."""
    m = len(graph["node_pose"])
    if m == 0:
        return 0, 0
    e = np.asarray(graph["edge_index"]).reshape(-1, 2)
    adj = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(m, m)).tocsr()
    components = connected_components(adj, directed=False)[0]
    hops = shortest_path(adj, directed=False, unweighted=True)
    return int(hops[np.isfinite(hops)].max()), int(components)


def _graph(m: int, edges: list[tuple[int, int, int]]) -> dict:
    """A hand-made lane graph: m nodes on a line, edges (sender, receiver, type)."""
    e = np.array([(s, r) for s, r, _ in edges], np.int64).reshape(-1, 2)
    return {"node_pose": np.c_[np.arange(m) * 3.0, np.zeros((m, 2))].astype(np.float32), "edge_index": e,
            "edge_type": np.array([t for _, _, t in edges], np.int64)}


def check_exercise_3(hops_to_cross: Callable, graphs: Sequence[dict] = ()) -> None:
    """Exercise 3: how many rounds of messages it takes to cross a lane graph.

    hops_to_cross(graph) -> (hops, components): the largest number of edges on the shortest path between two
    nodes that are connected at all, edges of every type taken in both directions (a message can go either way
    after two layers, one per direction), and the number of connected components. (0, 0) for a graph without
    nodes. Reference: scipy's connected components and unweighted shortest paths, on hand-made graphs and on
    `graphs` (e.g. the notebook's AV2 and toy lane graphs).
    """
    # a lane of 5 nodes (successors and predecessors), a left neighbour of 2 nodes beside its middle, a lone node
    lane = [(i, i + 1, 0) for i in range(4)] + [(i + 1, i, 1) for i in range(4)]
    made = [(_graph(8, lane + [(5, 6, 0), (6, 5, 1), (2, 5, 2), (5, 2, 3)]), "two lanes side by side, one node alone"),
            (_graph(4, [(0, 1, 0), (2, 1, 0), (3, 2, 0)]), "successor edges that meet head on"),
            (_graph(1, []), "one node"),
            ({"node_pose": np.zeros((0, 3), np.float32), "edge_index": np.zeros((0, 2), np.int64),
              "edge_type": np.zeros(0, np.int64)}, "no nodes")]
    cases = made + [(g, f"graph {i} given") for i, g in enumerate(graphs)]
    for graph, name in cases:
        got = attempt(3, hops_to_cross, graph)
        require(isinstance(got, tuple) and len(got) == 2, 3, f"{name}: expected a pair (hops, components), got "
                f"{got!r}", "return (hops, components)")
        hops, components = _reference_hops(graph)
        require(int(got[1]) == components, 3, f"{name}: you count {got[1]} connected components, expected "
                f"{components}", "nodes joined by an edge of any type, in either direction, share a component; "
                "a node without edges is a component of its own")
        require(np.isfinite(float(got[0])) and int(got[0]) == hops, 3,
                f"{name}: you give {got[0]} hops to cross it, expected {hops}",
                "the longest of the shortest paths between connected nodes, counted in edges (not nodes), over "
                "edges taken both ways; pairs in different components do not count")
    print(f"exercise 3 passes: hops and components of {len(cases)} lane graphs")
