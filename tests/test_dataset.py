"""SceneDataset and collate_scenes: contents, padding and masks against a per-scene loop, empty scenes, hooks."""
from __future__ import annotations

import sys
import types
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from minidetra.data import DataError, SceneDataset, collate_scenes, handmade_scene, split_lanes
from minidetra.data.handmade import write_handmade_data

# docs/design.md, the batch table: key -> (dtype, rank)
BATCH_TABLE = {
    "points": (torch.float32, 3), "points_valid": (torch.bool, 2),
    "boxes": (torch.float32, 3), "boxes_valid": (torch.bool, 2), "heights": (torch.float32, 2),
    "history": (torch.float32, 4), "futures": (torch.float32, 4), "future_valid": (torch.bool, 3),
    "dynamic": (torch.bool, 2), "branching": (torch.bool, 2),
    "num_points": (torch.int64, 2), "behaviour": (torch.int64, 2), "object_id": (torch.int64, 2),
    "ego_past": (torch.float32, 3), "ego_future": (torch.float32, 3),
    "lane_points": (torch.float32, 4), "lane_points_valid": (torch.bool, 3), "lane_valid": (torch.bool, 2),
    "lane_width": (torch.float32, 2), "lane_speed_limit": (torch.float32, 2), "lane_intersection": (torch.bool, 2),
    "lane_boundary": (torch.int64, 3), "lane_left": (torch.int64, 2), "lane_right": (torch.int64, 2),
    "lane_successors": (torch.int64, 3), "lane_successors_valid": (torch.bool, 2),
}
PER_OBJECT = ["boxes", "heights", "history", "futures", "future_valid", "dynamic", "branching", "num_points",
              "behaviour", "object_id"]


@pytest.fixture(scope="module")
def folder(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_handmade_data(tmp_path_factory.mktemp("data"), {"train": 5, "val": 1})


def _scenes_with_different_sizes() -> list[dict]:
    a, b, c = handmade_scene(0, seed=1), handmade_scene(5, seed=2), handmade_scene(2, seed=3)
    c["lane_successors"] = np.zeros((0, 2), np.int32)                 # no successors at all
    extra = np.column_stack([np.arange(10.0, 20.0), np.full(10, 15.0)])   # a 10 m lane at y = 15
    b["lane_points"] = np.concatenate([b["lane_points"], extra]).astype(np.float32)
    b["lane_offsets"] = np.append(b["lane_offsets"], len(b["lane_points"])).astype(np.int32)  # a 6th lane
    for key, value in (("lane_width", 3.0), ("lane_speed_limit", 10.0), ("lane_intersection", False),
                       ("lane_left", -1), ("lane_right", -1)):
        b[key] = np.append(b[key], value).astype(b[key].dtype)
    b["lane_boundary"] = np.concatenate([b["lane_boundary"], [[1, 3]]]).astype(np.int8)
    return [a, b, c]


def test_dataset_items(folder: Path) -> None:
    ds = SceneDataset(folder, "train", transform=lambda s: {**s, "tag": len(s["boxes"])})
    assert len(ds) == 5
    item = ds[3]
    assert item["scene_name"] == "train/scene_00003" and item["tag"] == 3
    np.testing.assert_array_equal(item["boxes"], handmade_scene(3, seed=int(item["seed"]))["boxes"])
    assert ds[-1]["scene_name"] == "train/scene_00004"
    with pytest.raises(IndexError):
        ds[5]


def test_dataset_errors(folder: Path, tmp_path: Path) -> None:
    with pytest.raises(DataError, match="no split 'test'"):
        SceneDataset(folder, "test")
    with pytest.raises(DataError, match="manifest not found"):
        SceneDataset(tmp_path, "train")
    copy = write_handmade_data(tmp_path / "copy", {"train": 3})
    victim = copy / "train" / "scene_00001.npz"
    data = bytearray(victim.read_bytes())
    data[40] ^= 0x10                                                   # inside a member's local header
    victim.write_bytes(bytes(data))
    with pytest.raises(DataError, match="scene_00001.npz: checksum mismatch"):
        SceneDataset(copy, "train", verify_checksums=True)[1]
    victim.unlink()
    with pytest.raises(DataError, match="scene_00001.npz: listed in manifest.json but missing"):
        SceneDataset(copy, "train")


def test_collate_matches_a_per_scene_loop() -> None:
    scenes = _scenes_with_different_sizes()
    batch = collate_scenes(scenes)
    for key, (dtype, rank) in BATCH_TABLE.items():
        assert batch[key].dtype == dtype and batch[key].ndim == rank, key
    B = len(scenes)
    N = max(len(s["boxes"]) for s in scenes)
    P = max(len(s["points"]) for s in scenes)
    Ln = max(len(s["lane_width"]) for s in scenes)
    S = max(int(np.diff(s["lane_offsets"]).max()) for s in scenes)
    assert batch["boxes"].shape == (B, N, 5) and batch["history"].shape == (B, N, 5, 3)
    assert batch["points"].shape == (B, P, 4) and batch["lane_points"].shape == (B, Ln, S, 2)
    assert batch["futures"].shape == (B, N, 10, 3) and batch["ego_future"].shape == (B, 10, 3)
    assert batch["lane_successors"].shape == (B, 2, 2)
    for b, s in enumerate(scenes):
        n, p = len(s["boxes"]), len(s["points"])
        assert batch["boxes_valid"][b].tolist() == [i < n for i in range(N)]
        assert batch["points_valid"][b].tolist() == [i < p for i in range(P)]
        np.testing.assert_array_equal(batch["points"][b, :p].numpy(), s["points"])
        assert not batch["points"][b, p:].any()
        for key in PER_OBJECT:
            np.testing.assert_array_equal(batch[key][b, :n].numpy(), s[key], err_msg=key)
            assert not batch[key][b, n:].any(), key                   # zeros / False on padded objects
        lanes = split_lanes(s["lane_points"], s["lane_offsets"])
        for i in range(Ln):
            length = len(lanes[i]) if i < len(lanes) else 0
            assert batch["lane_valid"][b, i] == (i < len(lanes))
            assert batch["lane_points_valid"][b, i].tolist() == [k < length for k in range(S)]
            if length:
                np.testing.assert_array_equal(batch["lane_points"][b, i, :length].numpy(), lanes[i])
        for key in ("lane_width", "lane_speed_limit", "lane_intersection", "lane_boundary", "lane_left", "lane_right"):
            np.testing.assert_array_equal(batch[key][b, :len(lanes)].numpy(), s[key], err_msg=key)
        assert (batch["lane_left"][b, len(lanes):] == -1).all() and (batch["lane_right"][b, len(lanes):] == -1).all()
        es = len(s["lane_successors"])
        assert batch["lane_successors_valid"][b].tolist() == [k < es for k in range(2)]
        np.testing.assert_array_equal(batch["lane_successors"][b, :es].numpy(), s["lane_successors"])
        assert (batch["lane_successors"][b, es:] == -1).all()
        np.testing.assert_array_equal(batch["ego_past"][b].numpy(), s["ego_past"])


def test_collate_of_empty_scenes_and_of_one_scene() -> None:
    empty = collate_scenes([handmade_scene(0), handmade_scene(0, seed=3)])
    assert empty["boxes"].shape == (2, 0, 5) and empty["futures"].shape == (2, 0, 10, 3)
    assert empty["future_valid"].shape == (2, 0, 10) and empty["boxes_valid"].dtype == torch.bool
    one = handmade_scene(4)
    single = collate_scenes([one])
    assert single["boxes_valid"].all() and single["points_valid"].all()
    np.testing.assert_array_equal(single["futures"][0].numpy(), one["futures"])
    with pytest.raises(ValueError):
        collate_scenes([])


def test_dataloader_batches(folder: Path) -> None:
    loader = DataLoader(SceneDataset(folder, "train"), batch_size=2, collate_fn=collate_scenes)
    batches = list(loader)
    assert [len(b["scene_name"]) for b in batches] == [2, 2, 1]
    assert batches[0]["scene_name"] == ["train/scene_00000", "train/scene_00001"]
    assert batches[0]["boxes"].shape[:2] == (2, 1)                     # scenes hold 0 and 1 objects


def test_lane_graph_hook(monkeypatch: pytest.MonkeyPatch) -> None:
    """A per-scene 'lane_graph' is collated by minidetra.map.lane_graph.collate_lane_graphs."""
    seen = []
    fake = types.ModuleType("minidetra.map.lane_graph")
    fake.collate_lane_graphs = lambda graphs: seen.append(graphs) or {"node_valid": "collated"}
    parent = sys.modules.get("minidetra.map", types.ModuleType("minidetra.map"))
    monkeypatch.setitem(sys.modules, "minidetra.map", parent)
    monkeypatch.setitem(sys.modules, "minidetra.map.lane_graph", fake)
    scenes = [{**handmade_scene(1), "lane_graph": {"id": 0}}, {**handmade_scene(2), "lane_graph": {"id": 1}}]
    assert collate_scenes(scenes)["lane_graph"] == {"node_valid": "collated"}
    assert seen == [[{"id": 0}, {"id": 1}]]
    with pytest.raises(ValueError, match="lane_graph"):
        collate_scenes([scenes[0], handmade_scene(1)])


def test_lane_graph_transform_with_the_map_module() -> None:
    """End to end with the real map module: a transform adds the lane graph, the collate pads it per scene."""
    from minidetra.config import tiny
    from minidetra.map.lane_graph import build_lane_graph

    cfg = tiny().model.map
    scenes = [{**s, "lane_graph": build_lane_graph(s, cfg)} for s in _scenes_with_different_sizes()[:2]]
    sizes = [len(s["lane_graph"]["node_pose"]) for s in scenes]
    assert sizes[0] < sizes[1]                                          # the second scene has an extra lane
    graph = collate_scenes(scenes)["lane_graph"]
    for b, s in enumerate(scenes):
        m = len(s["lane_graph"]["node_pose"])
        assert graph["node_valid"][b].tolist() == [i < m for i in range(graph["node_valid"].shape[1])]
        np.testing.assert_array_equal(graph["node_pose"][b, :m].numpy(), s["lane_graph"]["node_pose"])
