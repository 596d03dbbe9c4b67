"""The exercise checks of notebooks 00-05 (minidetra/exercises/nb00.py ... nb05.py): each check fails on the
notebook's own scaffold (read from the notebook and run) and on plausible wrong answers, and passes on a correct
answer. The correct answers live here, not in the notebooks.
"""
from __future__ import annotations

import dataclasses
import json
import math
from collections import defaultdict, deque
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from minidetra.config import WorldConfig, tiny
from minidetra.data import SceneDataset, collate_scenes, read_manifest
from minidetra.exercises import nb00, nb01, nb02, nb03, nb04, nb05
from minidetra.geometry import pairwise_rotated_iou
from minidetra.lidar import LidarEncoder
from minidetra.map import MapEncoder, build_lane_graph
from minidetra.map.lane_graph import LaneGraphTransform
from minidetra.model import QueryVolume, RefinementBlock, boxes_to_det, initial_pose_volume
from minidetra.model.attention import ObjectSelfAttention, TimeSelfAttention
from minidetra.model.header import grid_proposals, select_proposals
from minidetra.sim import generate_scene

REPO = Path(__file__).resolve().parents[1]
DATA = REPO / "data_tiny"


def scaffold(notebook: str, cell_id: str, **context) -> dict:
    """Run the scaffold cell `cell_id` of notebooks/<notebook>_*.ipynb in a namespace holding `context`."""
    nb = json.loads(next((REPO / "notebooks").glob(f"{notebook}_*.ipynb")).read_text())
    source = "".join(next(c for c in nb["cells"] if c["id"] == cell_id)["source"])
    namespace = {"np": np, "torch": torch, **context}
    exec(compile(source, f"{notebook}:{cell_id}", "exec"), namespace)
    return namespace


def fails(check, *args, match: str) -> None:
    with pytest.raises(AssertionError, match=match):
        check(*args)


@pytest.fixture(scope="module")
def world() -> WorldConfig:
    return WorldConfig(**read_manifest(DATA)["generator"]["world"])


@pytest.fixture(scope="module")
def train_scenes() -> list[dict]:
    return list(SceneDataset(DATA, "train"))


# --- notebook 00 ---------------------------------------------------------------------------------------------

def _box_centroid(s: dict, time: float, pose: np.ndarray, i: int, margin: float = 0.3, ground: bool = False):
    points = s["points"][np.isclose(s["points"][:, 3], time) & ((s["points"][:, 2] > 0.3) | ground)]
    c, sn = np.cos(pose[2]), np.sin(pose[2])
    d = points[:, :2] - pose[:2]
    inside = (np.abs(d[:, 0] * c + d[:, 1] * sn) <= s["boxes"][i, 2] / 2 + margin) & \
             (np.abs(-d[:, 0] * sn + d[:, 1] * c) <= s["boxes"][i, 3] / 2 + margin)
    return points[inside, :2].mean(0) if inside.any() else None


def lidar_speed(s: dict, i: int, duration: float = 0.4, ground: bool = False) -> float:
    first = _box_centroid(s, -0.4, s["history"][i, 0], i, ground=ground)
    last = _box_centroid(s, 0.0, s["history"][i, -1], i, ground=ground)
    return math.nan if first is None or last is None else float(np.linalg.norm(last - first) / duration)


def test_nb00_exercise_1(train_scenes):
    scenes = train_scenes[:8]
    fails(nb00.check_exercise_1, scaffold("00", "exercise-00-scaffold-1")["lidar_speed"], scenes,
          match="not written yet")
    fails(nb00.check_exercise_1, lambda s, i: lidar_speed(s, i, duration=0.5), scenes, match="0.4 s apart")
    fails(nb00.check_exercise_1, lambda s, i: float(np.linalg.norm(s["history"][i, -1, :2] - s["history"][i, 0, :2])
                                                    / 0.4), scenes, match="speed from `history`")
    fails(nb00.check_exercise_1, lambda s, i: lidar_speed(s, i, ground=True), scenes, match="expected")
    nb00.check_exercise_1(lidar_speed, scenes)


def distinct_ends(s: dict, world: WorldConfig, draws: int = 8, fixed_seed: bool = False) -> np.ndarray:
    targets = np.flatnonzero(s["branching"])
    ends = [set() for _ in targets]
    for r in range(draws):
        alt = generate_scene(int(s["seed"]), world, route_seed=0 if fixed_seed else r)
        for k, i in enumerate(targets):
            j = np.flatnonzero(alt["object_id"] == s["object_id"][i])[0]
            valid = alt["future_valid"][j]
            if valid.any():
                ends[k].add(tuple(np.round(alt["futures"][j][valid][-1, :2], 1)))
    return np.array([len(e) for e in ends])


def test_nb00_exercise_2(train_scenes, world):
    fails(nb00.check_exercise_2, scaffold("00", "exercise-00-scaffold-2")["distinct_ends"], train_scenes, world,
          match="not written yet")
    fails(nb00.check_exercise_2, lambda s, w, d: distinct_ends(s, w, d, fixed_seed=True), train_scenes, world,
          match="route_seed")
    fails(nb00.check_exercise_2, lambda s, w, d: np.full(int(s["branching"].sum()), d), train_scenes, world,
          match="distinct")
    nb00.check_exercise_2(distinct_ends, train_scenes, world)


def well_seen_by_distance(num_points, distance, edges, min_points=5, side="right"):
    k = np.searchsorted(edges, distance, side=side) - 1
    inside = (k >= 0) & (k < len(edges) - 1)
    total = np.bincount(k[inside], minlength=len(edges) - 1)
    seen = np.bincount(k[inside], weights=num_points[inside] >= min_points, minlength=len(edges) - 1)
    return total, seen.astype(int)


def test_nb00_exercise_3(train_scenes):
    num_points = np.concatenate([s["num_points"] for s in train_scenes])
    distance = np.concatenate([np.linalg.norm(s["boxes"][:, :2], axis=1) for s in train_scenes])
    fails(nb00.check_exercise_3, scaffold("00", "exercise-00-scaffold-3")["well_seen_by_distance"], num_points,
          distance, match="not written yet")
    fails(nb00.check_exercise_3, lambda n, r, e, m: well_seen_by_distance(n, r, e, m, side="left"), num_points,
          distance, match="on an edge")
    fails(nb00.check_exercise_3, lambda n, r, e, m: well_seen_by_distance(n, r, e, m + 1), num_points, distance,
          match="exactly min_points")
    nb00.check_exercise_3(well_seen_by_distance, num_points, distance)


# --- notebook 01 ---------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def cells_and_features() -> dict:
    g = torch.Generator().manual_seed(0)
    L, C = 8, 5
    cell = torch.cat([torch.randint(0, 40, (150,), generator=g), torch.tensor([50, 51, 52])])  # 3 single cells
    feats = torch.randn(len(cell), C, generator=g)                                            # negatives too
    count = torch.zeros(L * L).index_add_(0, cell, torch.ones(len(cell))).view(L, L)
    return {"L": L, "cfg": SimpleNamespace(channels=C), "cell": cell, "feats": feats, "count": count}


def max_aggregate(feats, cell, num_cells, include_self=False):
    index = cell[:, None].expand_as(feats)
    return torch.zeros(num_cells, feats.shape[1]).scatter_reduce_(0, index, feats, reduce="amax",
                                                                  include_self=include_self)


def test_nb01_exercise_1(cells_and_features):
    c = cells_and_features
    n, args = c["L"] ** 2, (c["feats"], c["cell"], c["L"] ** 2)
    stub = scaffold("01", "696adbad", **c)
    right = (c["count"] <= 1).flatten()
    fails(nb01.check_exercise_1, stub["aggregate"], stub["agrees_with_sum"], *args, match="still the sum")
    fails(nb01.check_exercise_1, lambda f, i: max_aggregate(f, i, n, include_self=True), right, *args,
          match="include_self=False")
    fails(nb01.check_exercise_1, lambda f, i: max_aggregate(f, i, n), stub["agrees_with_sum"], *args,
          match="still `...`")
    fails(nb01.check_exercise_1, lambda f, i: max_aggregate(f, i, n), (c["count"] == 1).flatten(), *args,
          match="agrees_with_sum is wrong")
    nb01.check_exercise_1(lambda f, i: max_aggregate(f, i, n), right, *args)
    nb01.check_exercise_1(lambda f, i: max_aggregate(f, i, n), c["count"] <= 1, *args)     # (L, L) is fine too


def test_nb01_exercise_2():
    cfg = tiny().model.lidar
    fails(nb01.check_exercise_2, scaffold("01", "exercise-01-scaffold-2")["num_tokens"], cfg, match="not written")
    fails(nb01.check_exercise_2, lambda c: c.grid_size ** 2, cfg, match="voxel grid")
    fails(nb01.check_exercise_2, lambda c: (c.grid_size // 4) ** 2, cfg, match="finest output map")
    nb01.check_exercise_2(lambda c: sum((c.grid_size // s) ** 2 for s in (4, 8, 16)), cfg)


def sample_by_hand(values, shapes, loc, weights, b, q, h, align_corners=False, clamp=False):
    out, start = torch.zeros(values.shape[-1], dtype=values.dtype), 0
    for l, (H, W) in enumerate(shapes):
        cells = values[b, start:start + H * W, h].reshape(H, W, -1)                           # (H, W, dh)
        for k in range(loc.shape[4]):
            u, v = loc[b, q, h, l, k].tolist()
            if align_corners:
                x, y = (u + 1) * (W - 1) / 2, (v + 1) * (H - 1) / 2
            else:
                x, y = (u + 1) * W / 2 - 0.5, (v + 1) * H / 2 - 0.5
            x0, y0 = math.floor(x), math.floor(y)
            for yy, xx, wgt in [(y0, x0, (1 - (x - x0)) * (1 - (y - y0))), (y0, x0 + 1, (x - x0) * (1 - (y - y0))),
                                (y0 + 1, x0, (1 - (x - x0)) * (y - y0)), (y0 + 1, x0 + 1, (x - x0) * (y - y0))]:
                if clamp:
                    yy, xx = min(max(yy, 0), H - 1), min(max(xx, 0), W - 1)
                if 0 <= yy < H and 0 <= xx < W:
                    out = out + weights[b, q, h, l, k] * wgt * cells[yy, xx]
        start += H * W
    return out


def test_nb01_exercise_3():
    fails(nb01.check_exercise_3, scaffold("01", "exercise-01-scaffold-3")["sample_by_hand"], match="not written")

    def with_grid_sample(values, shapes, loc, weights, b, q, h):
        return F.grid_sample(values[None, None, None, None, None], loc)                # any call is refused
    fails(nb01.check_exercise_3, with_grid_sample, match="grid_sample is switched off")
    fails(nb01.check_exercise_3, lambda *a: sample_by_hand(*a, align_corners=True), match="left \\*edge\\*")
    fails(nb01.check_exercise_3, lambda *a: sample_by_hand(*a, clamp=True), match="outside the map reads 0")
    nb01.check_exercise_3(sample_by_hand)


# --- notebook 02 ---------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def map_setup(train_scenes) -> dict:
    cfg = tiny().model.map
    torch.manual_seed(0)
    scene = train_scenes[9]
    return {"scene": scene, "cfg": cfg, "encoder": MapEncoder(cfg).eval(),
            "graph": build_lane_graph(scene, dataclasses.replace(cfg, node_radius=1e3))}


def rel_pose_plain(ps, pr, scale):
    d = ps[:, :2] - pr[:, :2]
    return torch.stack([d[:, 0] / scale, d[:, 1] / scale, torch.hypot(d[:, 0], d[:, 1]) / scale,
                        torch.cos(ps[:, 2] - pr[:, 2]), torch.sin(ps[:, 2] - pr[:, 2])], 1)


def rel_pose_rotated(ps, pr, scale):                    # the notebook's GoRela encoding: not the exercise's
    d = ps[:, :2] - pr[:, :2]
    c, s = torch.cos(pr[:, 2]), torch.sin(pr[:, 2])
    dx, dy = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
    return torch.stack([dx / scale, dy / scale, torch.hypot(dx, dy) / scale,
                        torch.cos(ps[:, 2] - pr[:, 2]), torch.sin(ps[:, 2] - pr[:, 2])], 1)


def test_nb02_exercise_1(map_setup):
    args = (map_setup["scene"], map_setup["cfg"], map_setup["encoder"])
    fails(nb02.check_exercise_1, scaffold("02", "exercise-02-scaffold-1")["rel_pose_plain"], *args,
          match="not written")
    fails(nb02.check_exercise_1, rel_pose_rotated, *args, match="not rotated")
    fails(nb02.check_exercise_1, lambda ps, pr, scale: rel_pose_plain(ps, pr, 1.0), *args, match="differ")
    nb02.check_exercise_1(rel_pose_plain, *args)


def dilated(edges, hops):
    successors = defaultdict(set)
    for s, r in np.asarray(edges).tolist():
        successors[s].add(r)
    pairs = set()
    for s in list(successors):
        frontier = {s}
        for _ in range(hops):
            frontier = set().union(*(successors[x] for x in frontier))
        pairs |= {(s, r) for r in frontier}
    return np.array(sorted(pairs), dtype=np.int64).reshape(-1, 2)


def layers_needed(edge_sets, num_nodes, sender, first_set_only=False):
    successors = defaultdict(list)
    for edges in edge_sets[:1] if first_set_only else edge_sets:
        for s, r in np.asarray(edges).tolist():
            successors[s].append(r)
    layers = np.full(num_nodes, -1)
    layers[sender] = 0
    queue = deque([sender])
    while queue:
        s = queue.popleft()
        for r in successors[s]:
            if layers[r] < 0:
                layers[r] = layers[s] + 1
                queue.append(r)
    return layers


def test_nb02_exercise_2(map_setup):
    graph = map_setup["graph"]
    stub = scaffold("02", "exercise-02-scaffold-2")
    fails(nb02.check_exercise_2, stub["dilated"], stub["layers_needed"], graph, match="not written")
    fails(nb02.check_exercise_2, lambda e, k: dilated(e, k - 1), layers_needed, graph, match="hops: expected")
    fails(nb02.check_exercise_2, lambda e, k: np.concatenate([dilated(e, k)] * 2), layers_needed, graph,
          match="come twice")
    fails(nb02.check_exercise_2, dilated, lambda *a: layers_needed(*a, first_set_only=True), graph,
          match="hears from it")
    nb02.check_exercise_2(dilated, layers_needed, graph)


# --- notebook 03 ---------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def header_setup() -> dict:
    g = torch.Generator().manual_seed(0)
    R, N, h = 25.6, 32, 32
    heatmap = torch.randn(1, 1, h, h, generator=g)
    params = torch.cat([torch.randn(1, 2, h, h, generator=g) * 0.3, torch.full((1, 2, h, h), math.log(4.5)),
                        torch.randn(1, 2, h, h, generator=g)], 1)
    params[:, 3] = math.log(2.0)
    few = select_proposals(heatmap, params, R, N, 0.1, pre_nms_topk=N)
    gt = torch.tensor([[-10.0, 3.0, 4.5, 2.0, 0.3], [5.0, -7.0, 4.0, 1.9, -1.2], [12.0, 12.0, 4.6, 2.1, 2.0]])
    boxes = torch.cat([gt + torch.randn(3, 5, generator=g) * torch.tensor([0.5, 0.5, 0.2, 0.1, 0.1]),
                       few["boxes"][0]])                                                   # near and far boxes
    scores = torch.rand(len(boxes), generator=g)
    return {"few": few, "grid": grid_proposals(1, N, R), "boxes": boxes, "scores": scores, "gt": gt,
            "iou": pairwise_rotated_iou(boxes, boxes), "R": R, "h": h}


def fill_with_grid(props, grid, min_distance=5.0, keep_props=True, threshold_from_grid=False):
    out = {key: value.clone() for key, value in props.items()} if keep_props else props
    for b in range(len(props["boxes"])):
        survivors = props["boxes"][b][props["from_nms"][b]][:, :2]
        fillers = torch.nonzero(~props["from_nms"][b] & props["valid"][b]).flatten()
        cells = grid["boxes"][b][grid["valid"][b]]
        if len(survivors):
            far = torch.cdist(cells[:, :2], survivors).min(1).values > min_distance
            cells = cells[~far] if threshold_from_grid else cells[far]
        m = min(len(fillers), len(cells))
        out["boxes"][b, fillers[:m]] = cells[:m]
    return out


def test_nb03_exercise_1(header_setup):
    few, grid = header_setup["few"], header_setup["grid"]
    fails(nb03.check_exercise_1, scaffold("03", "exercise-03-scaffold-1")["fill_with_grid"], few, grid,
          match="not written")
    fails(nb03.check_exercise_1, lambda p, g: fill_with_grid(p, g, keep_props=False), few, grid,
          match="changed the proposals")
    fails(nb03.check_exercise_1, lambda p, g: fill_with_grid(p, g, threshold_from_grid=True), few, grid,
          match="queries differ")
    nb03.check_exercise_1(fill_with_grid, few, grid)


def soft_nms(scores, iou, sigma=0.5, top=10, squared=True):
    current, picked = scores.clone().double(), []
    available = torch.ones(len(scores), dtype=torch.bool)
    for _ in range(top):
        i = int(torch.where(available, current, torch.tensor(-1.0, dtype=current.dtype)).argmax())
        picked.append(i)
        available[i] = False
        decay = torch.exp(-iou[i].double() ** (2 if squared else 1) / sigma)
        current = torch.where(available, current * decay, current)
    return torch.tensor(picked)


def vehicles_covered(boxes, gt, tau=0.5):
    if len(boxes) == 0:
        return 0
    return int((pairwise_rotated_iou(gt, boxes).max(1).values >= tau).sum())


def test_nb03_exercise_2(header_setup):
    s = header_setup
    args = (s["scores"], s["iou"], s["boxes"], s["gt"])
    stub = scaffold("03", "exercise-03-scaffold-2")
    fails(nb03.check_exercise_2, stub["soft_nms"], vehicles_covered, *args, match="not written")
    fails(nb03.check_exercise_2, lambda sc, m, sigma, top: sc.argsort(descending=True)[:top], vehicles_covered,
          *args, match="just the best scores")
    fails(nb03.check_exercise_2, lambda *a: soft_nms(*a, squared=False), vehicles_covered, *args,
          match="IoU squared")
    fails(nb03.check_exercise_2, soft_nms, lambda b, g, tau: len(g), *args, match="vehicles covered")
    fails(nb03.check_exercise_2, soft_nms, stub["vehicles_covered"], *args, match="not written")
    nb03.check_exercise_2(soft_nms, vehicles_covered, *args)


def test_nb03_exercise_3(header_setup):
    h, R = header_setup["h"], header_setup["R"]
    stub = scaffold("03", "exercise-03-scaffold-3")
    cars = torch.tensor([[0.2, 0.2, 4.5, 2.0, 0.0], [0.9, 0.9, 4.0, 1.8, 0.5]])          # both in pixel (16, 16)
    fails(nb03.check_exercise_3, stub["two_cars"], stub["predicted_positives"], stub["predicted_box_terms"], h, h,
          R, match="still `...`")
    fails(nb03.check_exercise_3, cars + torch.tensor([[0.0] * 5, [1.0, 0, 0, 0, 0]]), 1, 2, h, h, R,
          match="not into one")
    fails(nb03.check_exercise_3, cars, 2, 2, h, h, R, match="positive pixels")
    fails(nb03.check_exercise_3, cars, 1, 1, h, h, R, match="IoU term")
    nb03.check_exercise_3(cars, 1, 2, h, h, R)


# --- notebook 04 ---------------------------------------------------------------------------------------------

def test_nb04_exercise_1():
    torch.manual_seed(0)
    mode_params, time_params = torch.randn(1, 6, 1, 8), torch.randn(1, 1, 11, 8)

    def product_volume(m, t, B, N, copy=False):
        table = (m * t).unsqueeze(0)                                                     # (1, 1, F, T, d)
        return table.repeat(B, N, 1, 1, 1) if copy else table.expand(B, N, -1, -1, -1)
    ranks = (int(torch.linalg.matrix_rank((mode_params + time_params)[0, :, :, 0])),
             int(torch.linalg.matrix_rank((mode_params * time_params)[0, :, :, 0])))
    stub = scaffold("04", "exercise-04-scaffold-1")
    args = (mode_params, time_params)
    fails(nb04.check_exercise_1, stub["product_volume"], *ranks, *args, match="not written")
    fails(nb04.check_exercise_1, lambda m, t, B, N: (m + t).unsqueeze(0).expand(B, N, -1, -1, -1), *ranks, *args,
          match="the sum of the paper")
    fails(nb04.check_exercise_1, lambda *a: product_volume(*a, copy=True), *ranks, *args, match="is a copy")
    fails(nb04.check_exercise_1, product_volume, stub["rank_sum"], stub["rank_product"], *args, match="still `...`")
    fails(nb04.check_exercise_1, product_volume, ranks[0], ranks[0], *args, match="rank_product")
    nb04.check_exercise_1(product_volume, *ranks, *args)


def mode_mean_pose(poses, circular=True):
    xy = poses[..., :2].mean(2, keepdim=True)
    theta = poses[..., 2:]
    mean = (torch.atan2(theta.sin().mean(2, keepdim=True), theta.cos().mean(2, keepdim=True)) if circular
            else theta.mean(2, keepdim=True))
    return torch.cat([xy, mean], -1)


def test_nb04_exercise_2():
    fails(nb04.check_exercise_2, scaffold("04", "exercise-04-scaffold-2")["mode_mean_pose"], match="not written")
    fails(nb04.check_exercise_2, lambda p: mode_mean_pose(p, circular=False), match="plain mean of the angles")
    fails(nb04.check_exercise_2, lambda p: mode_mean_pose(p)[:, :, :, :1], match="shape")
    nb04.check_exercise_2(mode_mean_pose)


@pytest.fixture(scope="module")
def block_setup() -> dict:
    cfg = tiny().model
    dataset = SceneDataset(DATA, "train", transform=LaneGraphTransform(cfg.map))
    batch = collate_scenes([dataset[0]])
    torch.manual_seed(0)
    lidar_encoder, map_encoder, block = LidarEncoder(cfg.lidar).eval(), MapEncoder(cfg.map).eval(), \
        RefinementBlock(cfg).eval()
    volume = QueryVolume(cfg)
    with torch.no_grad():
        lidar = lidar_encoder(batch["points"], batch["points_valid"])
        map_tokens = map_encoder(batch["lane_graph"])
    boxes_dup = torch.cat([batch["boxes"], batch["boxes"][:, :1]], dim=1)
    return {"boxes_dup": boxes_dup, "block": block, "volume": volume, "lidar": lidar, "map_tokens": map_tokens,
            "F": cfg.num_modes, "T": cfg.T}


def test_nb04_exercise_3(block_setup):
    s = block_setup

    def t0_features(boxes, step=0, modes="mean"):
        B, n = boxes.shape[:2]
        with torch.no_grad():
            Q1, *_ = s["block"](s["volume"](B, n), initial_pose_volume(boxes, s["F"], s["T"]),
                                boxes_to_det(boxes, torch.zeros(B, n)), torch.ones(B, n, dtype=torch.bool),
                                s["lidar"], s["map_tokens"])
        return Q1[0, :, :, step].mean(1) if modes == "mean" else Q1[0, :, 0, step]
    args = (s["boxes_dup"], s["block"], s["volume"], s["lidar"], s["map_tokens"], s["F"], s["T"])
    fails(nb04.check_exercise_3, scaffold("04", "exercise-04-scaffold-3")["t0_features"], *args, match="not written")
    fails(nb04.check_exercise_3, lambda b: t0_features(b, step=-1), *args, match="differ from the block's")
    fails(nb04.check_exercise_3, lambda b: t0_features(b, modes="first"), *args, match="differ from the block's")
    nb04.check_exercise_3(t0_features, *args)


# --- notebook 05 ---------------------------------------------------------------------------------------------

def causal_time_mask(N, F, T, transposed=False):
    n, f, t = [a.flatten() for a in torch.meshgrid(torch.arange(N), torch.arange(F), torch.arange(T), indexing="ij")]
    same = lambda a: a[:, None] == a[None, :]                                             # noqa: E731
    causal = t[None, :] >= t[:, None] if transposed else t[None, :] <= t[:, None]        # key t' vs query t
    return same(n) & same(f) & causal


def causal_time_layer(layer, Q, poses, causal=True):
    B, N, F, T, d = Q.shape
    x = (Q + layer.pos(layer.pose_features(poses))).reshape(B * N * F, T, d)
    valid = torch.ones(T, T, dtype=torch.bool).tril() if causal else None
    out = layer.attn(x, x, Q.reshape(B * N * F, T, d), valid)
    return layer.residual(Q, out.view(B, N, F, T, d))


def test_nb05_exercise_1():
    torch.manual_seed(0)
    layer = TimeSelfAttention(16, 2, ffn_mult=2).eval()
    stub = scaffold("05", "exercise-05-scaffold-1")
    fails(nb05.check_exercise_1, stub["causal_time_mask"], causal_time_layer, layer, match="not written")
    fails(nb05.check_exercise_1, lambda *a: causal_time_mask(*a, transposed=True), causal_time_layer, layer,
          match="rows are queries")
    fails(nb05.check_exercise_1, causal_time_mask, stub["causal_time_layer"], layer, match="not written")
    fails(nb05.check_exercise_1, causal_time_mask, lambda *a: causal_time_layer(*a, causal=False), layer,
          match="full time attention")
    nb05.check_exercise_1(causal_time_mask, causal_time_layer, layer)


def test_nb05_exercise_2():
    fails(nb05.check_exercise_2, scaffold("05", "exercise-05-scaffold-2")["pair_counts"], match="not written")
    fails(nb05.check_exercise_2, lambda N, F, T: {"time": N * F * T * F, "mode": N * F * T * T,
                                                  "object": N * F * T * N}, match="you count")
    fails(nb05.check_exercise_2, lambda N, F, T: {"time": N * F * T * T, "mode": N * F * T * F}, match="keys")
    nb05.check_exercise_2(lambda N, F, T: {"time": N * F * T * T, "mode": N * F * T * F, "object": N * F * T * N})


def test_nb05_exercise_3():
    torch.manual_seed(0)
    layer = ObjectSelfAttention(16, 2, ffn_mult=2).eval()
    fails(nb05.check_exercise_3, scaffold("05", "exercise-05-scaffold-3")["relative_encoding_bytes"], layer,
          match="not written")
    fails(nb05.check_exercise_3, lambda N, F, T, d, b=4: F * T * N * d * b, layer, match="absolute encoding")
    fails(nb05.check_exercise_3, lambda N, F, T, d, b=4: F * T * N * N * d * 4, layer, match="float64")
    nb05.check_exercise_3(lambda N, F, T, d, b=4: F * T * N * N * d * b, layer)
