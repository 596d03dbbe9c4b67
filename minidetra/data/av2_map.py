"""Argoverse 2 vector maps -> minidetra lanes: the HD map of a converted scene (paper §3.1 "Map encoder").

An AV2 log ships its map as `map/log_map_archive_<log>____<CITY>_city_<n>.json` (city frame, metres) with
`lane_segments` (and pedestrian crossings and drivable areas, which minidetra's scene format has no arrays for).
A lane segment has a left and a right boundary polyline, a painted mark type per side, successor and predecessor
ids, a left and a right neighbour id, `is_intersection` and `lane_type` (VEHICLE, BIKE, BUS). This module turns
them into the lane arrays of `minidetra.data.schema` in two steps:

1. `read_log_map` (once per log, city frame): every VEHICLE or BUS lane gets a centreline -- both boundaries
   resampled to the same number of points at equal arc-length fractions and averaged, <= 1 m apart -- and a
   width (the mean distance between the paired boundary points), its boundary types (`MARK_TO_BOUNDARY`), and
   its topology in minidetra's conventions (below).
2. `lanes_in_frame` (per scene): centrelines moved into the t = 0 ego frame and cut to the mapped square
   |x|, |y| <= map_half with the toy world's own `minidetra.sim.scene.clip_polyline` (a successor pair survives
   only if the joint of the two lanes lies inside the square, as in the toy world).

Topology, and what AV2's lists say. minidetra stores successor pairs only (predecessors are their transpose) and
same-direction neighbours that are mutual (`lane_left[i] = j` exactly when `lane_right[j] = i`). AV2 lists both
directions of a link, but not always consistently: in the sample log adcf7d18 107 successor links have no
matching predecessor entry. So a pair (i, j) is a successor link when j is among i's successors *or* i among j's
predecessors. AV2's neighbour ids also point across the centre line to the opposite direction (both lanes then
name each other as their *left* neighbour); those are not neighbours in minidetra's sense and are dropped.

Differences from the toy world (what the format cannot hold, or AV2 does not say)
  * Boundary types: AV2 marks paint, not curbs: an unpainted side (`NONE`, also the road edge) becomes
    BOUNDARY_NONE, never BOUNDARY_CURB. A mixed mark (DASH_SOLID_*, SOLID_DASH_*) counts as solid.
  * Speed limits: AV2 maps carry none; every lane gets `DEFAULT_SPEED_LIMIT`.
  * A merging or splitting lane has one width (its mean); BIKE lanes, crossings and drivable areas are dropped.
  * z is used for the frame change (the city is not flat) and then dropped: centrelines are 2-D, as in the toy.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from minidetra.data.io import DataError
from minidetra.data.schema import BOUNDARY_DASHED, BOUNDARY_NONE, BOUNDARY_SOLID
from minidetra.sim.scene import clip_polyline

LANE_TYPES_KEPT = ("VEHICLE", "BUS")        # lanes a vehicle drives in; BIKE lanes are dropped
DEFAULT_SPEED_LIMIT = 11.2                  # m/s (25 mph, the US urban default): AV2 maps carry no speed limits
MAX_SPACING = 1.0                           # m between centreline points (the scene format asks for <= 1 m)
MARK_TO_BOUNDARY = {                        # AV2 LaneMarkType -> minidetra boundary type
    "NONE": BOUNDARY_NONE, "UNKNOWN": BOUNDARY_NONE,
    "DASHED_WHITE": BOUNDARY_DASHED, "DASHED_YELLOW": BOUNDARY_DASHED,
    "DOUBLE_DASH_WHITE": BOUNDARY_DASHED, "DOUBLE_DASH_YELLOW": BOUNDARY_DASHED,
    "SOLID_WHITE": BOUNDARY_SOLID, "SOLID_YELLOW": BOUNDARY_SOLID, "SOLID_BLUE": BOUNDARY_SOLID,
    "DOUBLE_SOLID_WHITE": BOUNDARY_SOLID, "DOUBLE_SOLID_YELLOW": BOUNDARY_SOLID,
    "DASH_SOLID_WHITE": BOUNDARY_SOLID, "DASH_SOLID_YELLOW": BOUNDARY_SOLID,
    "SOLID_DASH_WHITE": BOUNDARY_SOLID, "SOLID_DASH_YELLOW": BOUNDARY_SOLID,
}
_SEGMENT_KEYS = ("id", "is_intersection", "lane_type", "left_lane_boundary", "right_lane_boundary",
                 "left_lane_mark_type", "right_lane_mark_type", "successors", "predecessors",
                 "left_neighbor_id", "right_neighbor_id")


@dataclass
class LaneMap:
    """The lanes of one AV2 log map in the city frame (indices 0 .. Ln-1 in increasing AV2 lane id).

    ids (Ln,) AV2 lane ids; centre: Ln centrelines (S_i, 3) in metres; width (Ln,) m; boundary (Ln, 2) types of
    the left and right side; intersection (Ln,) bool; successors (Es, 2) index pairs; left / right (Ln,) mutual
    same-direction neighbours or -1; `dropped`: how many lanes / links were left out, and why.
    """
    ids: np.ndarray
    centre: list[np.ndarray]
    width: np.ndarray
    boundary: np.ndarray
    intersection: np.ndarray
    successors: np.ndarray
    left: np.ndarray
    right: np.ndarray
    dropped: dict[str, int] = field(default_factory=dict)


# ------------------------------------------------------------------------------------------------------------
# Geometry of one lane segment
# ------------------------------------------------------------------------------------------------------------
def _arc_resample(line: np.ndarray, n: int) -> np.ndarray:
    """(S, 3) polyline -> (n, 3) points at n equally spaced fractions of its arc length (ends included)."""
    step = np.linalg.norm(np.diff(line[:, :2], axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(step)])
    if cum[-1] <= 1e-9:                                       # a degenerate boundary: all points at one place
        return np.repeat(line[:1], n, axis=0)
    s = np.linspace(0.0, cum[-1], n)
    return np.stack([np.interp(s, cum, line[:, k]) for k in range(3)], axis=1)


def centreline(left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, float]:
    """Centreline (n, 3) and mean width (m) of a lane from its left and right boundaries (S_l, 3), (S_r, 3).

    Both boundaries run in the driving direction. They are resampled to n points at equal arc-length fractions,
    n large enough that neighbouring centre points are <= MAX_SPACING apart, and averaged point by point (the
    midpoint line of the av2 api, computed the same way); the width is the mean distance of the paired points.
    """
    length = max(float(np.linalg.norm(np.diff(b[:, :2], axis=0), axis=1).sum()) for b in (left, right))
    n = max(2, math.ceil(length / MAX_SPACING) + 1)
    left_n, right_n = _arc_resample(left, n), _arc_resample(right, n)                  # (n, 3) each
    return 0.5 * (left_n + right_n), float(np.linalg.norm((left_n - right_n)[:, :2], axis=1).mean())


def _direction_at(line: np.ndarray, point: np.ndarray) -> np.ndarray:
    """Unit driving direction (2,) of a centreline (S, >=2) at its vertex nearest to `point` (2,)."""
    k = int(np.argmin(np.linalg.norm(line[:, :2] - point, axis=1)))
    a, b = line[max(k - 1, 0), :2], line[min(k + 1, len(line) - 1), :2]
    return (b - a) / max(float(np.linalg.norm(b - a)), 1e-9)


# ------------------------------------------------------------------------------------------------------------
# Reading a log map (city frame)
# ------------------------------------------------------------------------------------------------------------
def _load_segments(path: Path) -> list[dict]:
    """The lane segments of a map file, checked: every key present, known mark and lane types."""
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise DataError(path, "file not found") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise DataError(path, f"not valid JSON ({err})") from None
    if not isinstance(data, dict) or not isinstance(data.get("lane_segments"), dict):
        raise DataError(path, "not an AV2 log map (no 'lane_segments' object)")
    segments = list(data["lane_segments"].values())
    for seg in segments:
        missing = [k for k in _SEGMENT_KEYS if not isinstance(seg, dict) or k not in seg]
        if missing:
            raise DataError(path, f"lane segment {seg.get('id') if isinstance(seg, dict) else seg!r} lacks {missing}")
        for side in ("left", "right"):
            if seg[f"{side}_lane_mark_type"] not in MARK_TO_BOUNDARY:
                raise DataError(path, f"lane segment {seg['id']}: unknown {side} mark type "
                                      f"{seg[f'{side}_lane_mark_type']!r}")
            if len(seg[f"{side}_lane_boundary"]) < 2:
                raise DataError(path, f"lane segment {seg['id']}: {side} boundary has fewer than 2 points")
        if seg["lane_type"] not in (*LANE_TYPES_KEPT, "BIKE"):
            raise DataError(path, f"lane segment {seg['id']}: unknown lane type {seg['lane_type']!r}")
    return sorted(segments, key=lambda s: int(s["id"]))


def _polyline(points: list[dict]) -> np.ndarray:
    return np.array([[p["x"], p["y"], p["z"]] for p in points], dtype=np.float64)


def _mutual_neighbours(segs: list[dict], index: dict[int, int], centre: list[np.ndarray],
                       dropped: dict[str, int]) -> tuple[np.ndarray, np.ndarray]:
    """lane_left / lane_right (Ln,) from AV2's neighbour ids: same direction only, and mutual."""
    pairs: dict[int, int] = {}                     # lane -> its left neighbour
    candidates = [(index[int(s["id"])], s["left_neighbor_id"], "left") for s in segs] + \
                 [(index[int(s["id"])], s["right_neighbor_id"], "right") for s in segs]
    for i, other, side in candidates:
        if other is None or int(other) not in index:
            continue
        j = index[int(other)]
        middle = centre[i][len(centre[i]) // 2, :2]
        if float(_direction_at(centre[i], middle) @ _direction_at(centre[j], middle)) < 0.0:
            dropped["opposite_direction_neighbour_ids"] += 1
            continue
        lane, left_of_it = (i, j) if side == "left" else (j, i)
        if pairs.setdefault(lane, left_of_it) != left_of_it:
            dropped["conflicting_neighbour_ids"] += 1
    left = np.full(len(centre), -1, np.int64)
    right = np.full(len(centre), -1, np.int64)
    for lane, nb in sorted(pairs.items()):
        if right[nb] >= 0:                         # two lanes claim the same left neighbour: keep the first
            dropped["conflicting_neighbour_ids"] += 1
            continue
        left[lane], right[nb] = nb, lane
    return left, right


def read_log_map(path: str | Path) -> LaneMap:
    """Read an AV2 `log_map_archive_*.json` into a `LaneMap` (city frame); raises `DataError` naming the file."""
    path = Path(path)
    segments = _load_segments(path)
    segs = [s for s in segments if s["lane_type"] in LANE_TYPES_KEPT]
    dropped = {"bike_lanes": len(segments) - len(segs), "opposite_direction_neighbour_ids": 0,
               "conflicting_neighbour_ids": 0}
    index = {int(s["id"]): k for k, s in enumerate(segs)}
    centre, width = [], []
    for s in segs:
        c, w = centreline(_polyline(s["left_lane_boundary"]), _polyline(s["right_lane_boundary"]))
        centre.append(c)
        width.append(w)
    links = {(index[int(s["id"])], index[int(j)]) for s in segs for j in s["successors"] if int(j) in index}
    links |= {(index[int(j)], index[int(s["id"])]) for s in segs for j in s["predecessors"] if int(j) in index}
    left, right = _mutual_neighbours(segs, index, centre, dropped)
    return LaneMap(
        ids=np.array([int(s["id"]) for s in segs], dtype=np.int64), centre=centre,
        width=np.array(width, dtype=np.float64),
        boundary=np.array([[MARK_TO_BOUNDARY[s["left_lane_mark_type"]], MARK_TO_BOUNDARY[s["right_lane_mark_type"]]]
                           for s in segs], dtype=np.int64).reshape(-1, 2),
        intersection=np.array([bool(s["is_intersection"]) for s in segs], dtype=bool),
        successors=np.array(sorted(links), dtype=np.int64).reshape(-1, 2), left=left, right=right,
        dropped=dropped)


# ------------------------------------------------------------------------------------------------------------
# One scene's lanes (t = 0 ego frame)
# ------------------------------------------------------------------------------------------------------------
def lanes_in_frame(lane_map: LaneMap, rotation: np.ndarray, translation: np.ndarray, map_half: float
                   ) -> tuple[dict[str, np.ndarray], list[int]]:
    """The lane arrays of `minidetra.data.schema` for one scene, and the AV2 id of each kept lane.

    rotation (3, 3), translation (3,): the ego pose at t = 0 in the city (city_SE3_egovehicle), so a city point
    p lands at R^T (p - t) in the ego frame. Lanes are cut to |x|, |y| <= map_half (m); a successor pair survives
    when neither lane was cut at the joint, a neighbour pair when both lanes survive.
    """
    kept, new_id = [], {}
    for i, centre in enumerate(lane_map.centre):
        xy = ((centre - translation) @ rotation)[:, :2]                   # (S, 2): R^T (p - t) for each row p
        clipped = clip_polyline(xy, map_half)
        if clipped is not None:
            new_id[i] = len(kept)
            kept.append((i, *clipped))
    cut_start = {i: c[2] for i, c in zip(new_id, kept)}
    cut_end = {i: c[3] for i, c in zip(new_id, kept)}
    pairs = [(new_id[i], new_id[j]) for i, j in lane_map.successors
             if i in new_id and j in new_id and not cut_end[i] and not cut_start[j]]
    old = [k[0] for k in kept]
    points = [k[1] for k in kept]
    neighbour = {side: np.array([new_id.get(int(getattr(lane_map, side)[i]), -1) for i in old], dtype=np.int32)
                 for side in ("left", "right")}
    arrays = {
        "lane_points": (np.concatenate(points) if points else np.zeros((0, 2))).astype(np.float32).reshape(-1, 2),
        "lane_offsets": np.concatenate([[0], np.cumsum([len(p) for p in points])]).astype(np.int32),
        "lane_width": lane_map.width[old].astype(np.float32),
        "lane_boundary": lane_map.boundary[old].astype(np.int8).reshape(-1, 2),
        "lane_speed_limit": np.full(len(old), DEFAULT_SPEED_LIMIT, dtype=np.float32),
        "lane_intersection": lane_map.intersection[old].astype(bool),
        "lane_successors": np.array(pairs, dtype=np.int32).reshape(-1, 2),
        "lane_left": neighbour["left"],
        "lane_right": neighbour["right"],
    }
    return arrays, [int(lane_map.ids[i]) for i in old]
