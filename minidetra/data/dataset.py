"""A torch `Dataset` over a data folder, and the collate that pads scenes into a batch (docs/design.md, "Data").

A model sees a batch of B scenes at once, but scenes differ in size: P points, N target objects, Ln lanes
with a varying number of centreline points, Es successor pairs. `collate_scenes` pads each to the largest in
the batch and adds boolean `valid` masks (True = real entry), the convention used across minidetra. Padded
entries are zeros (indices: -1), so a consumer that honours the masks never sees them.

Lanes are stored concatenated on disk (`lane_points` + `lane_offsets`); the batch holds them per lane as padded
polylines `(B, Ln, S, 2)` with S the longest lane in the batch, which is what the map encoder resamples.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch
from torch.utils.data import Dataset

from minidetra.config import WorldConfig
from minidetra.data.io import (DataError, MANIFEST_NAME, file_sha256, load_scene, manifest_world, read_manifest,
                               scene_file_name, scene_seed, validate_scene, world_sizes)


class SceneDataset(Dataset):
    """The scenes of one split of a data folder, in manifest order.

    Item `i` is the scene dict of `minidetra.data.schema.SCENE_ARRAYS` (numpy arrays, t = 0 ego frame) plus
    `scene_name` ("<split>/scene_XXXXX"), after the optional `transform(scene) -> scene`. Every scene is
    validated when loaded; with `verify_checksums=True` its sha256 is also compared with the manifest.
    Raises `DataError` (one line naming the file) for a missing manifest, an unknown split, a listed file that
    is missing, or any bad scene.
    """

    def __init__(self, root: str | Path, split: str, transform: Callable[[dict], dict] | None = None,
                 verify_checksums: bool = False):
        self.root = Path(root)
        self.split = split
        self.transform = transform
        self.verify_checksums = verify_checksums
        manifest = read_manifest(self.root)
        if split not in manifest["splits"]:
            raise DataError(self.root / MANIFEST_NAME,
                            f"no split {split!r} (available: {sorted(manifest['splits'])})")
        self.world = manifest_world(manifest)
        self.sizes = world_sizes(self.world)
        self.files = manifest["splits"][split]["files"]        # [{"name", "seed", "sha256"}, ...]
        for item in self.files:                                  # fail now, not in the middle of an epoch
            if not (self.root / split / item["name"]).is_file():
                raise DataError(self.root / split / item["name"], f"listed in {MANIFEST_NAME} but missing")

    def __len__(self) -> int:
        return len(self.files)

    def path(self, index: int) -> Path:
        return self.root / self.split / self.files[index]["name"]

    def __getitem__(self, index: int) -> dict[str, Any]:
        if not -len(self) <= index < len(self):
            raise IndexError(f"scene index {index} out of range for {len(self)} scenes")
        item = self.files[index]
        path = self.path(index)
        if self.verify_checksums and file_sha256(path) != item["sha256"]:
            raise DataError(path, "checksum mismatch with the manifest")
        scene: dict[str, Any] = load_scene(path, self.sizes)
        if int(scene["seed"]) != item["seed"]:
            raise DataError(path, f"scene seed {int(scene['seed'])}, manifest says {item['seed']}")
        scene["scene_name"] = f"{self.split}/{Path(item['name']).stem}"
        if self.transform is not None:
            scene = self.transform(scene)
        return scene


class GeneratedScenes(Dataset):
    """Training scenes simulated from their seeds when asked for, instead of read from a data folder
    (`train --generate N`): scene i is the scene `generate-data --split train --scenes N --seed S` writes as
    train/scene_i -- the same arrays, validated the same way -- so a run on it equals a run on that folder, and a
    large run needs no folder at all. Nothing is stored: with `--workers`, the DataLoader's worker processes
    simulate each step's scenes (about 0.07 s of one core per scene, measured on this repository's 2-core machine)."""

    split = "train"

    def __init__(self, num_scenes: int, base_seed: int = 0, world: WorldConfig | None = None) -> None:
        if num_scenes < 1 or base_seed < 0:
            raise ValueError(f"num_scenes must be >= 1 and base_seed >= 0, got {num_scenes} and {base_seed}")
        self.world = world or WorldConfig()
        self.sizes = world_sizes(self.world)
        self.root = f"generated (base seed {base_seed})"
        self.files = [{"name": scene_file_name(i), "seed": scene_seed(base_seed, "train", i), "sha256": None}
                      for i in range(num_scenes)]

    def __len__(self) -> int:
        return len(self.files)

    def __getitem__(self, index: int) -> dict[str, Any]:
        from minidetra.sim import generate_scene

        item = self.files[index]
        scene: dict[str, Any] = generate_scene(item["seed"], self.world)
        validate_scene(scene, item["name"], self.sizes)
        scene["scene_name"] = f"{self.split}/{Path(item['name']).stem}"
        return scene


def _pad(arrays: Sequence[np.ndarray], length: int, fill: float | int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Stack arrays (n_b, *rest) into (B, length, *rest) padded with `fill`, and a (B, length) valid mask."""
    rest = arrays[0].shape[1:]
    out = np.full((len(arrays), length, *rest), fill, dtype=arrays[0].dtype)
    valid = np.zeros((len(arrays), length), dtype=bool)
    for b, arr in enumerate(arrays):
        out[b, :len(arr)] = arr
        valid[b, :len(arr)] = True
    return out, valid


def split_lanes(lane_points: np.ndarray, lane_offsets: np.ndarray) -> list[np.ndarray]:
    """Concatenated centrelines (S, 2) + offsets (Ln + 1,) -> list of Ln polylines (S_i, 2)."""
    return [lane_points[lane_offsets[i]:lane_offsets[i + 1]] for i in range(len(lane_offsets) - 1)]


def collate_scenes(scenes: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Pad a list of scene dicts into one batch of torch tensors (table in docs/design.md).

    Output keys and shapes (B scenes; P, N, Ln, S, Es = maxima over the batch):
      points (B, P, 4) f32 + points_valid (B, P) bool; boxes (B, N, 5) + boxes_valid (B, N); heights (B, N);
      history (B, N, H, 3); futures (B, N, Tf, 3) + future_valid (B, N, Tf) (False on padded objects);
      dynamic, branching (B, N) bool; num_points, behaviour, object_id (B, N) int64;
      ego_past (B, H, 3), ego_future (B, Tf, 3);
      lane_points (B, Ln, S, 2) + lane_points_valid (B, Ln, S) + lane_valid (B, Ln);
      lane_width, lane_speed_limit (B, Ln) f32; lane_intersection (B, Ln) bool; lane_boundary (B, Ln, 2) int64;
      lane_left, lane_right (B, Ln) int64 (-1 = none, also on padding);
      lane_successors (B, Es, 2) int64 (-1 on padding) + lane_successors_valid (B, Es);
      scene_name list[str] (when the scenes carry it); lane_graph (when they carry one, see below).
    Scenes with 0 objects (or 0 successors) collate; if every scene is empty the N axis has size 0.
    """
    if len(scenes) == 0:
        raise ValueError("collate_scenes needs at least one scene")
    batch: dict[str, Any] = {}
    t = torch.from_numpy

    def pad(key: str, fill: float | int = 0, dtype: type = np.float32) -> tuple[np.ndarray, np.ndarray]:
        arrays = [np.asarray(s[key]).astype(dtype, copy=False) for s in scenes]
        return _pad(arrays, max(len(a) for a in arrays), fill)

    # 1) LiDAR points
    points, points_valid = pad("points")                                # (B, P, 4), (B, P)
    batch["points"], batch["points_valid"] = t(points), t(points_valid)

    # 2) target objects: every per-object array shares the same N padding
    boxes, boxes_valid = pad("boxes")                                   # (B, N, 5), (B, N)
    batch["boxes"], batch["boxes_valid"] = t(boxes), t(boxes_valid)
    for key, dtype in (("heights", np.float32), ("history", np.float32), ("futures", np.float32),
                       ("future_valid", np.bool_), ("dynamic", np.bool_), ("branching", np.bool_),
                       ("num_points", np.int64), ("behaviour", np.int64), ("object_id", np.int64)):
        batch[key] = t(pad(key, dtype=dtype)[0])                        # (B, N, ...)

    # 3) ego motion (fixed sizes H, Tf)
    batch["ego_past"] = t(np.stack([s["ego_past"] for s in scenes]).astype(np.float32))       # (B, H, 3)
    batch["ego_future"] = t(np.stack([s["ego_future"] for s in scenes]).astype(np.float32))   # (B, Tf, 3)

    # 4) lanes as per-lane padded polylines
    per_scene = [split_lanes(s["lane_points"], s["lane_offsets"]) for s in scenes]
    num_lanes = max(len(lanes) for lanes in per_scene)
    longest = max([len(p) for lanes in per_scene for p in lanes], default=0)
    lane_points = np.zeros((len(scenes), num_lanes, longest, 2), np.float32)           # (B, Ln, S, 2)
    lane_points_valid = np.zeros((len(scenes), num_lanes, longest), bool)              # (B, Ln, S)
    for b, lanes in enumerate(per_scene):
        for i, polyline in enumerate(lanes):
            lane_points[b, i, :len(polyline)] = polyline
            lane_points_valid[b, i, :len(polyline)] = True
    batch["lane_points"], batch["lane_points_valid"] = t(lane_points), t(lane_points_valid)
    width, lane_valid = pad("lane_width")                                # (B, Ln), (B, Ln)
    batch["lane_valid"], batch["lane_width"] = t(lane_valid), t(width)
    batch["lane_speed_limit"] = t(pad("lane_speed_limit")[0])
    batch["lane_intersection"] = t(pad("lane_intersection", dtype=np.bool_)[0])
    batch["lane_boundary"] = t(pad("lane_boundary", dtype=np.int64)[0])                # (B, Ln, 2)
    batch["lane_left"] = t(pad("lane_left", fill=-1, dtype=np.int64)[0])
    batch["lane_right"] = t(pad("lane_right", fill=-1, dtype=np.int64)[0])
    successors, successors_valid = pad("lane_successors", fill=-1, dtype=np.int64)    # (B, Es, 2), (B, Es)
    batch["lane_successors"], batch["lane_successors_valid"] = t(successors), t(successors_valid)

    # 5) names, and the lane graph hook
    if all("scene_name" in s for s in scenes):
        batch["scene_name"] = [s["scene_name"] for s in scenes]
    # Hook: the map encoder (issue 3) adds a per-scene `lane_graph` dict in a dataset transform
    # (minidetra.map.lane_graph.build_lane_graph); it knows how to pad its own nodes and edges. Imported lazily
    # so that loading data does not depend on the map module.
    has_graph = ["lane_graph" in s for s in scenes]
    if any(has_graph):
        if not all(has_graph):
            raise ValueError("collate_scenes: some scenes carry a 'lane_graph' and others do not")
        from minidetra.map.lane_graph import collate_lane_graphs
        batch["lane_graph"] = collate_lane_graphs([s["lane_graph"] for s in scenes])
    return batch
