"""Checks of the exercises of notebook 00, the task and the data (paper §4, "Task settings").

Each `check_exercise_<n>` runs the learner's function on scenes of `data_tiny` and compares it with a computation
of its own: the two sweeps' box contents (exercise 1), a re-simulation of every route draw (exercise 2), a loop
over distance bins (exercise 3). A check that fails raises AssertionError with what was expected, what came and a
hint; it never prints the answer.

`attempt`, `require` and `describe` are shared by the checkers of notebooks 00-05 (they import them from here).
"""
from __future__ import annotations

import math
from typing import Callable, Sequence

import numpy as np

from minidetra.config import WorldConfig
from minidetra.sim import generate_scene


def attempt(exercise: int, fn: Callable, *args, **kwargs):
    """fn(*args, **kwargs), with a scaffold's NotImplementedError turned into a failed check."""
    try:
        return fn(*args, **kwargs)
    except NotImplementedError as err:
        raise AssertionError(f"exercise {exercise} is not written yet ({err})") from None


def require(ok: bool, exercise: int, problem: str, hint: str) -> None:
    """Fail the check of `exercise` with `problem` (what was expected, what came) and a hint, unless `ok`."""
    if not ok:
        raise AssertionError(f"exercise {exercise}: {problem}\n  Hint: {hint}")


def describe(x) -> str:
    """A short description of an answer for a message: the shape and dtype of an array, else its type."""
    if hasattr(x, "shape") and hasattr(x, "dtype"):
        return f"{type(x).__name__} of shape {tuple(x.shape)} and dtype {x.dtype}"
    return type(x).__name__


# --- exercise 1: the speed of a vehicle from the oldest and the newest sweep -----------------------------------

GROUND_Z = 0.3     # m: points at or below are ground (left out), as in the notebook's trail pictures
BOX_MARGIN = 0.3   # m: a box grown by this on every side collects its vehicle's points


def _points_in_box(points: np.ndarray, pose: np.ndarray, length: float, width: float) -> np.ndarray:
    """The (x, y) of the points (P, 4) above the ground inside a box (length, width + margins) at pose (3,)."""
    above = points[points[:, 2] > GROUND_Z, :2]
    heading = np.array([math.cos(pose[2]), math.sin(pose[2])])
    along = (above - pose[:2]) @ heading                                  # (P',) along the box's heading
    across = (above - pose[:2]) @ np.array([-heading[1], heading[0]])     # (P',) to its left
    inside = (np.abs(along) <= length / 2 + BOX_MARGIN) & (np.abs(across) <= width / 2 + BOX_MARGIN)
    return above[inside]


def _lidar_speed(s: dict, i: int) -> float:
    """The reference: centroid of the newest sweep's hits minus the oldest's, over the time between them (m/s)."""
    t = s["points"][:, 3]
    oldest, newest = float(t.min()), float(t.max())
    length, width = float(s["boxes"][i, 2]), float(s["boxes"][i, 3])
    first = _points_in_box(s["points"][np.isclose(t, oldest)], s["history"][i, 0], length, width)
    last = _points_in_box(s["points"][np.isclose(t, newest)], s["history"][i, -1], length, width)
    if len(first) == 0 or len(last) == 0:
        return math.nan
    return float(np.linalg.norm(last.mean(0) - first.mean(0)) / (newest - oldest))


def check_exercise_1(lidar_speed: Callable, scenes: Sequence[dict]) -> None:
    """Exercise 1: the speed of every dynamic target from its points in the oldest and the newest sweep.

    lidar_speed(s, i) -> float m/s: the distance between the (x, y) centroids of the above-ground points
    (z > 0.3 m) of the oldest sweep inside object i's box at history[i, 0] and of the newest sweep inside its box
    at history[i, -1] (boxes grown by 0.3 m on every side), divided by the time between the two sweeps; nan when
    either box holds no point. Reference: the same measurement, written independently here.
    """
    checked = 0
    for s in scenes:
        for i in np.flatnonzero(s["dynamic"]):
            got = attempt(1, lidar_speed, s, int(i))
            expected = _lidar_speed(s, int(i))
            require(np.isscalar(got) or (hasattr(got, "shape") and np.ndim(got) == 0), 1,
                    f"lidar_speed should return one number (m/s), got {describe(got)}",
                    "return float(...) of the distance between the two centroids over 0.4 s")
            got = float(got)
            where = f"{s['scene_name']}, object {i}"
            if math.isnan(expected) or math.isnan(got):
                require(math.isnan(expected) and math.isnan(got), 1,
                        f"{where}: expected {'nan' if math.isnan(expected) else f'{expected:.2f} m/s'}, "
                        f"got {got:.2f}",
                        "return nan exactly when the oldest or the newest sweep has no point above the ground "
                        "in the box of that sweep")
                continue
            history_speed = float(np.linalg.norm(s["history"][i, -1, :2] - s["history"][i, 0, :2]) / 0.4)
            if not math.isclose(got, expected, rel_tol=1e-4, abs_tol=1e-4):
                if math.isclose(got, history_speed, rel_tol=1e-4, abs_tol=1e-4):
                    hint = "this is the speed from `history`; the exercise measures it from the LiDAR points"
                elif math.isclose(got * 0.5, expected * 0.4, rel_tol=1e-3):
                    hint = "the oldest and the newest sweep are 0.4 s apart, not 0.5 s"
                else:
                    hint = ("take the oldest sweep's points (t = -0.4 s) inside the box at history[i, 0] and the "
                            "newest sweep's (t = 0) inside the box at history[i, -1], leave out the ground "
                            "(z <= 0.3 m), and divide the distance between their centroids by 0.4 s")
                require(False, 1, f"{where}: expected {expected:.3f} m/s, got {got:.3f} m/s", hint)
            checked += 1
    require(checked > 0, 1, "the scenes given to the check hold no dynamic target with points",
            "pass a few training scenes, e.g. train_scenes[:8]")
    print(f"exercise 1 passes: your LiDAR speed equals the check's on {checked} dynamic targets")


# --- exercise 2: how many distinct futures a branching target has ----------------------------------------------

def _distinct_ends(s: dict, world: WorldConfig, draws: int) -> np.ndarray:
    """The reference: per branching target, the distinct rounded end points over `draws` re-simulations."""
    targets = np.flatnonzero(s["branching"])
    ends: list[set] = [set() for _ in targets]
    for route_seed in range(draws):
        alt = generate_scene(int(s["seed"]), world, route_seed=route_seed)
        for k, i in enumerate(targets):
            j = np.flatnonzero(alt["object_id"] == s["object_id"][i])
            if len(j) and alt["future_valid"][j[0]].any():
                end = alt["futures"][j[0]][alt["future_valid"][j[0]]][-1, :2]
                ends[k].add(tuple(float(v) for v in np.round(end, 1)))
    return np.array([len(e) for e in ends], dtype=np.int64)


def check_exercise_2(distinct_ends: Callable, scenes: Sequence[dict], world: WorldConfig) -> None:
    """Exercise 2: distinct end points of the branching targets over route draws.

    distinct_ends(s, world, draws) -> (n_branching,) ints, in the order of np.flatnonzero(s["branching"]): for each
    branching target, the number of distinct end points (its last valid future (x, y), rounded to 0.1 m) over
    the re-simulations `generate_scene(s["seed"], world, route_seed=r)`, r = 0 ... draws - 1; targets are matched
    by `object_id`. Reference: the same re-simulation here, on the first two given scenes with branching targets
    (8 draws, then 3).
    """
    chosen = [s for s in scenes if s["branching"].any()][:2]
    require(len(chosen) > 0, 2, "none of the scenes given to the check has a branching target",
            "pass the training scenes, train_scenes")
    for s, draws in zip(chosen, (8, 3)):
        got = attempt(2, distinct_ends, s, world, draws)
        expected = _distinct_ends(s, world, draws)
        require(hasattr(got, "__len__") and len(got) == len(expected), 2,
                f"{s['scene_name']} has {len(expected)} branching targets; expected one count per branching "
                f"target, got {describe(got)}{f' of length {len(got)}' if hasattr(got, '__len__') else ''}",
                "loop over np.flatnonzero(s['branching']), in that order")
        got = np.asarray(got)
        if not np.array_equal(got, expected):
            if np.all(got == 1):
                hint = "every re-simulation needs its own route_seed: generate_scene(seed, world, route_seed=r)"
            elif np.all(got == draws):
                hint = ("count *distinct* end points: round the last valid future position to 0.1 m and put the "
                        "(x, y) pairs of all draws in a set")
            else:
                hint = ("the end point of a draw is the target's last *valid* future position (future_valid), "
                        "rounded to 0.1 m; find the target in the re-simulated scene by its object_id")
            require(False, 2, f"{s['scene_name']} with {draws} draws: expected {expected.tolist()}, got "
                              f"{got.tolist()}", hint)
    print(f"exercise 2 passes: your counts of distinct futures equal a re-simulation of {len(chosen)} scenes")


# --- exercise 3: how well the sensor sees targets as a function of distance ------------------------------------

def _well_seen(num_points: np.ndarray, distance: np.ndarray, edges: np.ndarray,
               min_points: int) -> tuple[np.ndarray, np.ndarray]:
    """The reference: per bin [edges[k], edges[k + 1]), the targets and those with >= min_points points."""
    total, seen = np.zeros(len(edges) - 1, np.int64), np.zeros(len(edges) - 1, np.int64)
    for n, r in zip(num_points, distance):
        for k in range(len(edges) - 1):
            if edges[k] <= r < edges[k + 1]:
                total[k] += 1
                seen[k] += int(n >= min_points)
    return total, seen


def check_exercise_3(well_seen_by_distance: Callable, num_points: np.ndarray, distance: np.ndarray) -> None:
    """Exercise 3: targets per distance bin, and those the sensor sees with at least `min_points` points.

    well_seen_by_distance(num_points (M,), distance (M,) m, edges (K + 1,) m, min_points) -> (total (K,),
    seen (K,)) ints: bin k holds the targets with edges[k] <= distance < edges[k + 1] (targets outside every bin
    are left out); seen[k] counts those with num_points >= min_points. Reference: a loop over targets and bins,
    on the notebook's targets and on a hand-made case with targets on the bin edges and an empty bin.
    """
    cases = [("the training targets, 5 m bins", num_points, distance, np.arange(0.0, 41.0, 5.0), 5),
             ("the training targets, 50 points", num_points, distance, np.array([0.0, 10.0, 20.0, 40.0]), 50),
             ("a hand-made case", np.array([5, 4, 7, 100, 1, 5]), np.array([0.0, 5.0, 9.99, 10.0, 25.0, 31.0]),
              np.array([0.0, 10.0, 20.0, 22.0, 30.0]), 5)]
    for name, n, r, edges, min_points in cases:
        got = attempt(3, well_seen_by_distance, n, r, edges, min_points)
        require(isinstance(got, tuple) and len(got) == 2, 3,
                f"expected a pair (total, seen), got {describe(got)}", "return total, seen")
        total, seen = (np.asarray(g) for g in got)
        ref_total, ref_seen = _well_seen(n, r, edges, min_points)
        require(total.shape == ref_total.shape and seen.shape == ref_seen.shape, 3,
                f"{name}: {len(edges)} edges make {len(edges) - 1} bins; expected two arrays of shape "
                f"{ref_total.shape}, got {total.shape} and {seen.shape}", "one entry per bin, len(edges) - 1")
        require(np.array_equal(total, ref_total), 3,
                f"{name} (edges {edges.tolist()}): expected {ref_total.tolist()} targets per bin, got "
                f"{total.tolist()}",
                "bin k holds edges[k] <= distance < edges[k + 1]: a target on an edge belongs to the bin above "
                "it, and a target beyond the last edge to none")
        require(np.array_equal(seen, ref_seen), 3,
                f"{name} (edges {edges.tolist()}, min_points {min_points}): expected {ref_seen.tolist()} well "
                f"seen targets per bin, got {seen.tolist()}",
                "a target is well seen with num_points >= min_points (a target with exactly min_points counts)")
    print("exercise 3 passes: your counts per distance bin equal a loop over targets and bins")
