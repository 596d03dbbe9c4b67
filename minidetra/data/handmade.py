"""A small scene built by hand (not by the simulator), matching the on-disk schema (SPEC §5).

Unit tests of the loader, the collate and the pictures use it so that they do not depend on the simulator, and
later pieces can test themselves on a scene whose every number is known. The world is simple on purpose:

* a straight road along x with two lanes driving +x (y = 0, the ego's lane, and y = -3.5) and one lane
  driving -x (y = +3.5); the right +x lane ends at x = 10 and continues either straight or into a right-turning
  intersection lane (a branch), so the lane graph has successors and left/right neighbours;
* `num_objects` vehicles 4.5 m x 1.9 m driving +x at constant speed along the lanes (object 0 parked), with
  exact histories and futures; each gets `points_per_object` LiDAR points per sweep on its box at that time;
* a few ground points per sweep, and one building.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from minidetra.data.schema import BOUNDARY_CURB, BOUNDARY_DASHED, BOUNDARY_NONE, BOUNDARY_SOLID, FORMAT_VERSION


def _polyline(start: tuple[float, float], end: tuple[float, float], step: float = 1.0) -> np.ndarray:
    n = int(np.ceil(np.hypot(end[0] - start[0], end[1] - start[1]) / step)) + 1
    return np.linspace(start, end, n)                                  # (n, 2)


def handmade_scene(num_objects: int = 3, points_per_object: int = 6, seed: int = 7,
                   num_sweeps: int = 5, future_steps: int = 10) -> dict[str, np.ndarray]:
    """Return a schema-valid scene dict with `num_objects` (0 ... 8) vehicles; deterministic in `seed`."""
    if not 0 <= num_objects <= 8:
        raise ValueError(f"num_objects must be in [0, 8], got {num_objects}")
    rng = np.random.default_rng(seed)
    sweep_t = -0.1 * np.arange(num_sweeps - 1, -1, -1)                 # (H,) oldest first, last = 0
    future_t = 0.5 * np.arange(1, future_steps + 1)                    # (Tf,)

    # Lanes: 0 = +x right lane (ends at x = 10), 1 = +x left lane, 2 = -x lane, 3 = continuation of 0,
    # 4 = right turn from the end of lane 0 (intersection).
    arc = np.linspace(0.0, np.pi / 2, 12)
    turn = np.stack([10.0 + 8.0 * np.sin(arc), -3.5 - 8.0 * (1 - np.cos(arc))], axis=1)
    lanes = [_polyline((-40.0, -3.5), (10.0, -3.5)), _polyline((-40.0, 0.0), (40.0, 0.0)),
             _polyline((40.0, 3.5), (-40.0, 3.5)), _polyline((10.0, -3.5), (40.0, -3.5)), turn]
    offsets = np.cumsum([0] + [len(lane) for lane in lanes]).astype(np.int32)

    # Vehicles on lane 0 / 1, spaced 9 m apart, speeds 0 (parked) ... 8 m/s.
    n = num_objects
    x0 = -20.0 + 9.0 * np.arange(n)
    y0 = np.where(np.arange(n) % 2 == 0, -3.5, 0.0)
    speed = np.where(np.arange(n) == 0, 0.0, 2.0 + np.arange(n))
    boxes = np.stack([x0, y0, np.full(n, 4.5), np.full(n, 1.9), np.zeros(n)], axis=1)
    times = np.concatenate([sweep_t, future_t])                        # (H + Tf,)
    xs = x0[:, None] + speed[:, None] * times[None, :]                 # (N, H + Tf)
    poses = np.stack([xs, np.broadcast_to(y0[:, None], xs.shape), np.zeros_like(xs)], axis=-1)
    history, futures = poses[:, :num_sweeps], poses[:, num_sweeps:]
    future_valid = np.ones((n, future_steps), bool)
    if n > 1:
        future_valid[1, 7:] = False                                     # object 1 leaves the log early

    # Points: per sweep, a few on each vehicle's box at that time, plus ground points.
    chunks = []
    for h, t in enumerate(sweep_t):
        ground = np.column_stack([rng.uniform(-30, 30, (20, 2)), rng.normal(0, 0.02, 20), np.full(20, t)])
        chunks.append(ground)
        for i in range(n):
            local = rng.uniform(-0.5, 0.5, (points_per_object, 2)) * boxes[i, 2:4]
            chunks.append(np.column_stack([history[i, h, :2] + local, rng.uniform(0.2, 1.5, points_per_object),
                                           np.full(points_per_object, t)]))
    points = np.concatenate(chunks)                                     # (P, 4), sorted by t by construction

    ego_x = 5.0 * np.concatenate([sweep_t, future_t])
    ego = np.stack([ego_x, np.zeros_like(ego_x), np.zeros_like(ego_x)], axis=1)    # on lane 1, at 5 m/s
    f32 = np.float32
    return {
        "format_version": np.array(FORMAT_VERSION, np.int32),
        "seed": np.array(seed, np.int64),
        "points": points.astype(f32),
        "ego_past": ego[:num_sweeps].astype(f32),
        "ego_future": ego[num_sweeps:].astype(f32),
        "boxes": boxes.astype(f32).reshape(n, 5),
        "heights": np.full(n, 1.6, f32),
        "history": history.astype(f32).reshape(n, num_sweeps, 3),
        "futures": futures.astype(f32).reshape(n, future_steps, 3),
        "future_valid": future_valid,
        "dynamic": speed * 5.0 > 1.0,
        "behaviour": np.where(speed > 0, 2, 0).astype(np.int8),        # cruising / parked
        "num_points": np.full(n, points_per_object * num_sweeps, np.int32),
        "branching": (y0 == -3.5) & (speed > 0),
        "object_id": (100 + np.arange(n)).astype(np.int32),
        "lane_points": np.concatenate(lanes).astype(f32),
        "lane_offsets": offsets,
        "lane_width": np.full(5, 3.5, f32),
        "lane_boundary": np.array([[BOUNDARY_DASHED, BOUNDARY_CURB], [BOUNDARY_SOLID, BOUNDARY_DASHED],
                                   [BOUNDARY_SOLID, BOUNDARY_CURB], [BOUNDARY_DASHED, BOUNDARY_CURB],
                                   [BOUNDARY_NONE, BOUNDARY_NONE]], np.int8),
        "lane_speed_limit": np.full(5, 13.9, f32),
        "lane_intersection": np.array([False, False, False, False, True]),
        "lane_successors": np.array([[0, 3], [0, 4]], np.int32),
        "lane_left": np.array([1, -1, -1, -1, -1], np.int32),
        "lane_right": np.array([-1, 0, -1, -1, -1], np.int32),
        "structures": np.array([[0.0, 15.0, 12.0, 6.0, 0.0, 8.0]], f32),
    }


def write_handmade_data(root: str | Path, scenes_per_split: dict[str, int], base_seed: int = 0) -> Path:
    """A complete data folder (manifest + scene files) of hand-made scenes, for tests without the simulator.

    Scene i of each split holds i % 6 objects (so scene 0 is empty) and carries the seed the manifest derives.
    """
    from minidetra.config import WorldConfig
    from minidetra.data.io import new_manifest, save_scene, scene_file_name, scene_seed, write_manifest

    root = Path(root)
    manifest = new_manifest(WorldConfig())
    for split, count in scenes_per_split.items():
        (root / split).mkdir(parents=True, exist_ok=True)
        files = []
        for i in range(count):
            seed = scene_seed(base_seed, split, i)
            sha = save_scene(root / split / scene_file_name(i), handmade_scene(i % 6, seed=seed))
            files.append({"name": scene_file_name(i), "seed": seed, "sha256": sha})
        manifest["splits"][split] = {"base_seed": base_seed, "num_scenes": count, "files": files}
    write_manifest(root, manifest)
    return root
