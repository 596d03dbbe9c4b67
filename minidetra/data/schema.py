"""The on-disk scene format: which arrays a scene holds, their dtypes, shapes, units and frames.

One scene is one compressed `.npz` archive (no pickles) holding exactly the arrays below. A data folder holds
`manifest.json` and one sub-folder per split (`train/`, `val/`, ...) of `scene_XXXXX.npz` files. This table is
the single source of truth: the simulator writes it, `minidetra.data.io` validates it when loading, and the
data card (`data_tiny/README.md`) explains it.

Frame: the ego frame of the last LiDAR sweep (t = 0): x forward, y left, z up, origin on the ground under the
ego's centre. Units: metres, radians (counter-clockwise from +x, wrapped to (-pi, pi]), seconds.

Shape symbols: P points, N target objects, H sweeps (5), Tf future waypoints (10), S lane polyline points
(all lanes concatenated), Ln lanes, Es successor pairs, G static structures.
"""
from __future__ import annotations

import numpy as np

FORMAT_VERSION = 1

# Boundary types of a lane side (lane_boundary[:, 0] = left side, [:, 1] = right side).
BOUNDARY_NONE = 0      # virtual boundary, e.g. inside an intersection
BOUNDARY_DASHED = 1    # lane change allowed
BOUNDARY_SOLID = 2     # lane change not allowed (e.g. centre line between opposite directions)
BOUNDARY_CURB = 3      # edge of the road
BOUNDARY_NAMES = ("none", "dashed", "solid", "curb")

# name: (dtype, shape with symbols, description). A symbol is shared across arrays of one scene.
SCENE_ARRAYS: dict[str, tuple[np.dtype, tuple, str]] = {
    "format_version": (np.dtype(np.int32), (), "scene format version (FORMAT_VERSION)"),
    "seed": (np.dtype(np.int64), (), "the seed the simulator generated this scene from"),
    # --- LiDAR ---------------------------------------------------------------------------------------------
    "points": (np.dtype(np.float32), ("P", 4),
               "LiDAR points (x, y, z, t) of all H sweeps in the t = 0 ego frame; t = sweep time offset in "
               "seconds (-0.4 ... 0.0); sorted by t (oldest sweep first)"),
    "ego_past": (np.dtype(np.float32), ("H", 3), "ego pose (x, y, theta) at each sweep time, t = 0 frame"),
    "ego_future": (np.dtype(np.float32), ("Tf", 3), "ego pose at the future waypoint times, t = 0 frame"),
    # --- labels (targets: vehicles inside the RoI with >= 1 LiDAR point) -----------------------------------
    "boxes": (np.dtype(np.float32), ("N", 5), "t = 0 boxes (x, y, l, w, theta); l along the heading"),
    "heights": (np.dtype(np.float32), ("N",), "box heights (m), for pictures"),
    "history": (np.dtype(np.float32), ("N", "H", 3), "object pose (x, y, theta) at each sweep time"),
    "futures": (np.dtype(np.float32), ("N", "Tf", 3), "future poses (x, y, theta) at 0.5 s ... 5.0 s"),
    "future_valid": (np.dtype(np.bool_), ("N", "Tf"), "True where the future pose is known"),
    "dynamic": (np.dtype(np.bool_), ("N",), "True when the object moves more than dynamic_threshold m"),
    "behaviour": (np.dtype(np.int8), ("N",), "index into BEHAVIOURS: what the simulator made the vehicle do"),
    "num_points": (np.dtype(np.int32), ("N",), "LiDAR points (all sweeps) that hit this object"),
    "branching": (np.dtype(np.bool_), ("N",), "True when the vehicle's route had >= 2 successor choices "
                                                "within its 5 s horizon (its past allows several futures)"),
    "object_id": (np.dtype(np.int32), ("N",), "simulator id, unique within a scene"),
    # --- HD map: lanes ---------------------------------------------------------------------------------------
    "lane_points": (np.dtype(np.float32), ("S", 2), "centreline points of all lanes, concatenated, in driving "
                                                     "direction, spaced <= 1 m"),
    "lane_offsets": (np.dtype(np.int32), ("Ln+1",), "lane i owns lane_points[lane_offsets[i]:lane_offsets[i+1]]"),
    "lane_width": (np.dtype(np.float32), ("Ln",), "lane width (m)"),
    "lane_boundary": (np.dtype(np.int8), ("Ln", 2), "boundary type of the left and right side (BOUNDARY_*)"),
    "lane_speed_limit": (np.dtype(np.float32), ("Ln",), "speed limit (m/s)"),
    "lane_intersection": (np.dtype(np.bool_), ("Ln",), "True for lanes inside an intersection"),
    "lane_successors": (np.dtype(np.int32), ("Es", 2), "pairs (i, j): lane j continues lane i; predecessors "
                                                        "are the transpose"),
    "lane_left": (np.dtype(np.int32), ("Ln",), "left neighbour lane (same direction) or -1"),
    "lane_right": (np.dtype(np.int32), ("Ln",), "right neighbour lane (same direction) or -1"),
    # --- static structures (buildings, walls): boxes the LiDAR hits ------------------------------------------
    "structures": (np.dtype(np.float32), ("G", 6), "static structures (x, y, l, w, theta, height)"),
}

BEHAVIOURS = ("parked", "stopped", "cruising", "slowing", "turning")

PI_FLOAT32 = np.nextafter(np.float32(np.pi), np.float32(0.0))   # the largest float32 <= pi


def float32_angles(angles: np.ndarray) -> np.ndarray:
    """Angles already wrapped to (-pi, pi] (float64) -> float32 that still lie in (-pi, pi]: the cast alone can
    round an angle just below pi up to float32(pi) > pi. Every heading stored in a scene goes through this."""
    return np.clip(np.asarray(angles).astype(np.float32), -PI_FLOAT32, PI_FLOAT32)

FIXED_SIZES = {"H": 5, "Tf": 10}

# What a scene file may declare, checked before anything is read: a damaged or hostile file cannot make the
# loader allocate gigabytes (a 1 MB archive can declare 60 M points), nor carry values that overflow float32
# arithmetic later (3e38 squared is inf: training would stop with "NaN" blaming the model, not the data).
MAX_SCENE_BYTES = 64 * 2 ** 20        # all arrays together; a toy scene holds about 0.25 MB
MAX_ABS_VALUE = 1.0e4                 # every float (metres, seconds, radians, m/s); the toy world is 300 m wide

