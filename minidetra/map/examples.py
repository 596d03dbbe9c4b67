"""A small hand-made lane map (scene-like dict) for tests, notebook 02 and the map benchmark.

The map holds, in the ego frame (ego at the origin, heading +x):
  * a straight two-lane road towards the ego (lane 0 on the right, lane 1 on its left, same direction),
  * an intersection at x = 0: lane 0 continues straight (2), turns right (3) or left (8); lane 1 continues
    straight (5) or turns left (4) -- so lane 0 has three successors and lane 1 two,
  * a 2.5 m stub (6) after the straight lane, then a long lane (7) that leaves a 40 m disc around the ego,
  * an oncoming lane (9) on the other side of the road (no neighbours: opposite direction).
Arrays follow `minidetra.data.schema` (only the lane arrays and a few scalars).
"""
from __future__ import annotations

import numpy as np

from minidetra.data.schema import BOUNDARY_CURB, BOUNDARY_DASHED, BOUNDARY_NONE, BOUNDARY_SOLID


def _line(p0: tuple[float, float], p1: tuple[float, float], step: float = 0.5) -> np.ndarray:
    n = int(np.ceil(np.hypot(p1[0] - p0[0], p1[1] - p0[1]) / step)) + 1
    return np.linspace(p0, p1, n)                                             # (n, 2)


def _arc(centre: tuple[float, float], radius: float, a0: float, a1: float, step: float = 0.5) -> np.ndarray:
    n = int(np.ceil(abs(a1 - a0) * radius / step)) + 1
    a = np.linspace(a0, a1, n)
    return np.stack([centre[0] + radius * np.cos(a), centre[1] + radius * np.sin(a)], axis=1)   # (n, 2)


def make_toy_lanes() -> dict[str, np.ndarray]:
    """The hand-made map described in the module docstring, as a dict of schema lane arrays."""
    h = np.pi / 2
    lanes = [  # (polyline, width, (left, right) boundary, speed limit m/s, intersection)
        (_line((-31, 0), (0, 0)), 3.5, (BOUNDARY_DASHED, BOUNDARY_CURB), 13.9, False),        # 0
        (_line((-29.0, 3.5), (0, 3.5)), 3.5, (BOUNDARY_SOLID, BOUNDARY_DASHED), 13.9, False),  # 1
        (_line((0, 0), (20, 0)), 3.5, (BOUNDARY_NONE, BOUNDARY_NONE), 11.1, True),              # 2 straight
        (_arc((0, -8), 8.0, h, 0.0), 3.5, (BOUNDARY_NONE, BOUNDARY_NONE), 8.3, True),          # 3 right turn
        (_arc((0, 15.5), 12.0, -h, 0.0), 3.5, (BOUNDARY_NONE, BOUNDARY_NONE), 8.3, True),      # 4 left turn
        (_line((0, 3.5), (20, 3.5)), 3.5, (BOUNDARY_NONE, BOUNDARY_NONE), 11.1, True),          # 5 straight
        (_line((20, 0), (22.5, 0)), 3.2, (BOUNDARY_SOLID, BOUNDARY_CURB), 13.9, False),        # 6 short stub
        (_line((22.5, 0), (45, 0)), 3.2, (BOUNDARY_SOLID, BOUNDARY_CURB), 13.9, False),        # 7 leaves 40 m
        (_arc((0, 10), 10.0, -h, 0.0), 3.5, (BOUNDARY_NONE, BOUNDARY_NONE), 8.3, True),        # 8 left turn
        (_line((0, -3.5), (-31, -3.5)), 3.5, (BOUNDARY_SOLID, BOUNDARY_CURB), 13.9, False),    # 9 oncoming
    ]
    pts = [p for p, *_ in lanes]
    left = np.full(len(lanes), -1, np.int32)
    right = np.full(len(lanes), -1, np.int32)
    left[0], right[1] = 1, 0
    return {
        "lane_points": np.concatenate(pts).astype(np.float32),
        "lane_offsets": np.concatenate([[0], np.cumsum([len(p) for p in pts])]).astype(np.int32),
        "lane_width": np.array([w for _, w, *_ in lanes], np.float32),
        "lane_boundary": np.array([b for _, _, b, *_ in lanes], np.int8),
        "lane_speed_limit": np.array([s for *_, s, _ in lanes], np.float32),
        "lane_intersection": np.array([i for *_, i in lanes], bool),
        "lane_successors": np.array([[0, 2], [0, 3], [0, 8], [1, 4], [1, 5], [2, 6], [6, 7]], np.int32),
        "lane_left": left,
        "lane_right": right,
    }


def rigid_transform_lanes(scene: dict, angle: float, translation: tuple[float, float]) -> dict:
    """A copy of `scene` whose lane points are rotated by `angle` (rad, CCW) about the origin, then shifted by
    `translation` (m). Every other array is unchanged (they do not depend on the frame)."""
    c, s = np.cos(angle), np.sin(angle)
    rot = np.array([[c, -s], [s, c]])
    pts = np.asarray(scene["lane_points"], dtype=np.float64) @ rot.T + np.asarray(translation)
    return {**scene, "lane_points": pts.astype(np.float32)}
