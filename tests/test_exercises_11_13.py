"""The exercise checks of notebooks 11 and 13 (`minidetra/exercises/nb11.py`, `nb13.py`): each fails on the
notebook's own scaffold (read from the notebook and run) and on plausible wrong answers, with the message that
points at the mistake, and passes on a correct answer. The correct answers live here, not in the notebooks.
"""
from __future__ import annotations

import json
import re
from collections import deque

import numpy as np
import pytest

from minidetra.config import get_config
from minidetra.data import SceneDataset
from minidetra.data.av2_convert import convert_logs
from minidetra.exercises import nb11, nb13
from minidetra.map.lane_graph import LaneGraphTransform
from test_exercises_early import DATA, REPO, fails, scaffold


@pytest.fixture(scope="module")
def av2_scenes(tmp_path_factory) -> list[dict]:
    out = tmp_path_factory.mktemp("av2") / "av2"
    convert_logs(sorted((DATA / "av2" / "raw" / "sensor" / "val").iterdir()), out)
    return list(SceneDataset(out, "val"))


# --- notebook 11, exercise 1 -----------------------------------------------------------------------------------

def _apart(a, b):
    return min(a) > max(b) or min(b) > max(a)


def verdict(ours, full, paper_value, paper_full):
    if any(v is None for v in (*ours, *full)):
        return "n/a"
    if len(ours) < 2:
        return "pending"
    if len(full) < 2 or not _apart(ours, full):
        return "within noise"
    if paper_value is None or paper_full is None:
        return "no paper number"
    if paper_value == paper_full:
        return "no paper change"
    return "reproduced" if (np.mean(ours) > np.mean(full)) == (paper_value > paper_full) else "contradicted"


def verdict_by_means(ours, full, paper_value, paper_full):   # the old rule: |mean diff| > spread
    if any(v is None for v in (*ours, *full)):
        return "n/a"
    if len(ours) < 2:
        return "pending"
    if abs(np.mean(ours) - np.mean(full)) <= max(full) - min(full):
        return "within noise"
    return verdict(ours, full, paper_value, paper_full)


def verdict_touching_apart(ours, full, paper_value, paper_full):
    if not any(v is None for v in (*ours, *full)) and len(ours) >= 2 and len(full) >= 2 and \
            (min(ours) >= max(full) or min(full) >= max(ours)):
        return verdict([v + 1e9 * (1 if min(ours) >= max(full) else -1) for v in ours], full, paper_value,
                       paper_full)
    return verdict(ours, full, paper_value, paper_full)


def verdict_against_the_paper(ours, full, paper_value, paper_full):          # the directions compared backwards
    result = verdict(ours, full, paper_value, paper_full)
    return {"reproduced": "contradicted", "contradicted": "reproduced"}.get(result, result)


def verdict_without_pending(ours, full, paper_value, paper_full):      # one seed taken as a range of width 0
    return verdict(ours * 2 if len(ours) == 1 else ours, full, paper_value, paper_full)


@pytest.fixture(scope="module")
def paper_table():
    """The paper's rows as notebook 11 quotes them (its PAPER dict, read from the notebook's source)."""
    cells = json.loads((REPO / "notebooks" / "11_ablations.ipynb").read_text())["cells"]
    source = next("".join(c["source"]) for c in cells if "PAPER = {" in "".join(c["source"]))
    block = source[source.index("PAPER = {"):source.index("}", source.index("PAPER = {")) + 1]
    namespace: dict = {}
    exec(re.sub(r"#.*", "", block), namespace)
    return namespace["PAPER"]


@pytest.mark.parametrize("table_file", ["ablate1500_v2/results.json", "ablations_1500.json"])
def test_nb11_exercise_1_verdict(paper_table, table_file):
    """On the table notebook 11 reads (the grid of today's preset) and on the grid of the preset before."""
    table = json.loads((REPO / "results" / table_file).read_text())
    check = nb11.check_exercise_1
    fails(check, scaffold("11", "exercise-11-scaffold-1")["verdict"], table, paper_table, match="not written")
    fails(check, verdict_by_means, table, paper_table, match="ranges over seeds do not overlap|compare directions")
    fails(check, verdict_touching_apart, table, paper_table, match="touching ranges overlap|ranges that touch")
    fails(check, verdict_against_the_paper, table, paper_table, match="compare directions")
    fails(check, verdict_without_pending, table, paper_table, match="says nothing about its own noise")
    check(verdict, table, paper_table)


# --- notebook 13, exercise 1 -------------------------------------------------------------------------------------------------

def thin_per_sweep(points, keep, seed):
    rng = np.random.default_rng(seed)
    index = [np.sort(rng.choice(np.flatnonzero(points[:, 3] == t), int(keep * (points[:, 3] == t).sum()),
                                replace=False)) for t in np.unique(points[:, 3])]
    return points[np.sort(np.concatenate(index).astype(np.int64))]


def thin_whole_cloud(points, keep, seed):                      # the notebook's toy_like: one draw for all sweeps
    rng = np.random.default_rng(seed)
    return points[np.sort(rng.choice(len(points), int(keep * len(points)), replace=False))]


def thin_with_replacement(points, keep, seed):
    rng = np.random.default_rng(seed)
    index = [np.sort(rng.choice(np.flatnonzero(points[:, 3] == t), int(keep * (points[:, 3] == t).sum())))
             for t in np.unique(points[:, 3])]
    return points[np.sort(np.concatenate(index).astype(np.int64))]


def thin_unsorted(points, keep, seed):
    rng = np.random.default_rng(seed)
    index = [rng.choice(np.flatnonzero(points[:, 3] == t), int(keep * (points[:, 3] == t).sum()), replace=False)
             for t in np.unique(points[:, 3])]
    return points[np.concatenate(index).astype(np.int64)]


def thin_unseeded(points, keep, seed):
    return thin_per_sweep(points, keep, np.random.randint(1 << 30))


def test_nb13_exercise_1_thin_per_sweep(av2_scenes):
    fails(nb13.check_exercise_1, scaffold("13", "exercise-13-scaffold-1")["thin_per_sweep"], match="not written")
    fails(nb13.check_exercise_1, thin_whole_cloud, match="draw from each sweep separately")
    fails(nb13.check_exercise_1, thin_with_replacement, match="more than once")
    fails(nb13.check_exercise_1, thin_unsorted, match="original order")
    fails(nb13.check_exercise_1, thin_unseeded, match="same seed gave two different draws")
    nb13.check_exercise_1(thin_per_sweep, av2_scenes)


# --- notebook 13, exercise 2 -------------------------------------------------------------------------------------------------

def lift_to_ground(scene):
    points = np.array(scene["points"], copy=True)
    points[:, 2] -= nb13.ground_height(scene["points"])
    return {**scene, "points": points}


def lift_by_median(scene):
    points = np.array(scene["points"], copy=True)
    points[:, 2] -= np.median(points[:, 2])
    return {**scene, "points": points}


def lift_the_wrong_way(scene):
    points = np.array(scene["points"], copy=True)
    points[:, 2] += nb13.ground_height(scene["points"])
    return {**scene, "points": points}


def lift_in_place(scene):
    scene["points"][:, 2] -= nb13.ground_height(scene["points"])
    return scene


def test_nb13_exercise_2_lift_to_ground(av2_scenes):
    fails(nb13.check_exercise_2, scaffold("13", "exercise-13-scaffold-2")["lift_to_ground"], match="not written")
    fails(nb13.check_exercise_2, lift_by_median, match="median or a mean")
    fails(nb13.check_exercise_2, lift_the_wrong_way, match="expected 0")
    fails(nb13.check_exercise_2, lift_in_place, match="changed")
    nb13.check_exercise_2(lift_to_ground, av2_scenes)
    assert all(s["points"][:, 2].min() < -0.2 for s in av2_scenes)          # the scenes given were not lifted


# --- notebook 13, exercise 3 -------------------------------------------------------------------------------------------------

def _bfs_hops(graph, both_ways=True, count_nodes=False):
    m = len(graph["node_pose"])
    neighbours = [[] for _ in range(m)]
    for s, r in np.asarray(graph["edge_index"]).reshape(-1, 2).tolist():
        neighbours[s].append(r)
        if both_ways:
            neighbours[r].append(s)
    hops, seen = 0, [-1] * m
    components = 0
    for start in range(m):
        dist = {start: 0}
        queue = deque([start])
        while queue:
            u = queue.popleft()
            for v in neighbours[u]:
                if v not in dist:
                    dist[v] = dist[u] + 1
                    queue.append(v)
        hops = max(hops, max(dist.values()) + (1 if count_nodes else 0))
        if seen[start] < 0:
            components += 1
            for v in dist:
                seen[v] = components
    return hops, components


def hops_to_cross(graph):
    return _bfs_hops(graph)


def hops_along_the_edges(graph):                            # directed: successor edges that meet are not crossed
    return _bfs_hops(graph, both_ways=False)


def nodes_not_hops(graph):
    return _bfs_hops(graph, count_nodes=True)


@pytest.fixture(scope="module")
def lane_graphs(av2_scenes):
    transform = LaneGraphTransform(get_config("av2").model.map)
    toy = SceneDataset(DATA, "val")[0]
    return [transform(s)["lane_graph"] for s in (*av2_scenes, toy)]


def test_nb13_exercise_3_hops_to_cross(lane_graphs):
    fails(nb13.check_exercise_3, scaffold("13", "exercise-13-scaffold-3")["hops_to_cross"], match="not written")
    fails(nb13.check_exercise_3, hops_along_the_edges, match="connected components|hops to cross")
    fails(nb13.check_exercise_3, nodes_not_hops, match="counted in edges")
    nb13.check_exercise_3(hops_to_cross, lane_graphs)
    assert all(len(g["node_pose"]) > 50 for g in lane_graphs)
