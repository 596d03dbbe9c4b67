"""Argoverse 2 Sensor logs -> minidetra scenes (SPEC §8 `convert-av2`; paper §4 "Datasets", "Task settings").

The paper trains and evaluates on Argoverse 2 Sensor (AV2): two stacked 32-beam LiDARs at 10 Hz, 3-D cuboids of
30 categories at every sweep, the ego's 6-DOF pose in the city, and a vector map per log. This module turns an
AV2 log into scenes of `minidetra.data.schema`, one per chosen LiDAR sweep t0, so that `check-data`, `render`,
`evaluate`, `train` and the notebooks run on real data. It reads the files with pyarrow alone (no `av2`
package). What a log holds (AV2's own layout):

    LOG_DIR/annotations.feather           timestamp_ns, track_uuid, category, length_m, width_m, height_m,
                                          qw qx qy qz, tx_m ty_m tz_m (the ego frame of that timestamp),
                                          num_interior_pts
    LOG_DIR/city_SE3_egovehicle.feather   timestamp_ns, qw qx qy qz, tx_m ty_m tz_m: the ego pose in the city
    LOG_DIR/sensors/lidar/<ns>.feather    x, y, z (the ego frame of <ns>; AV2 compensated the ego motion within
                                          the sweep), intensity, laser_number, offset_ns
    LOG_DIR/map/log_map_archive_*.json    the vector map (`minidetra.data.av2_map`)

One scene, for the sweep at t0 (`convert_scene`; paper §4: detect the vehicles in an 80 m x 80 m RoI with >= 1
LiDAR point from 0.5 s of LiDAR, forecast them at 2 Hz for 5 s):
1. Sweep slots: the H annotated timestamps ending at t0 (10 Hz, so t0 - 0.4 s ... t0). H = 5, the paper's, is
   fixed by the scene format (`schema.FIXED_SIZES`, which `save_scene` enforces). Without the slots (t0 is the
   log's first sweep, a gap, no ego pose) the scene is skipped, and the skip is listed with its reason.
2. Points of every slot whose LiDAR file exists, moved into the ego frame at t0 through the city poses
   (p_t0 = T_t0^-1 T_s p_s), with t = the slot's offset from t0 in seconds (<= 0), oldest first, cut to
   |x|, |y| <= keep_half. AV2's sample logs hold only 1-2 sweeps: the missing slots add no points, and
   `av2_sources.json` says, per scene, which slots have points.
3. Ego motion: the pose at each slot (`ego_past`) and at t0 + 0.5 s ... 5 s (`ego_future`; where the pose log
   ends early the pose is extrapolated at constant velocity, and the scene's record lists those times).
4. Targets: annotations at t0 of `VEHICLE_CATEGORIES` whose centre lies in |x|, |y| <= roi_half and whose cuboids
   hold >= 1 point over the slots' sweeps (`num_points`, counted like AV2's `num_interior_pts`: the 3-D cuboid,
   bounds included, in each sweep's own frame). Boxes (x, y, l, w, theta) from translation and yaw. History and
   futures are the same track's annotations at the slot times and at the annotated sweep nearest each 2 Hz
   waypoint (within half a sweep period), moved into the t0 frame; `future_valid` is False where the track is not
   annotated. `dynamic` is the toy world's rule (moves more than dynamic_threshold m from its t0 position at a
   valid waypoint; with none, at a past slot).
5. Lanes from the log map, cut to |x|, |y| <= map_half (`minidetra.data.av2_map.lanes_in_frame`).

Bad input is one line naming the file (`DataError`): a missing file or column, an unreadable file, a log without
a map, a category AV2 does not have. A sweep that cannot make a scene is skipped with a reason (never dropped
silently): the reasons go into `av2_sources.json` and onto the command's output.

Differences from the toy world (and what the scene format cannot hold)
  * Frame: AV2's egovehicle frame, kept as it is. Its origin is not on the ground (the road lies some decimetres
    below it; notebook 13 measures it), unlike the toy world's.
  * `history` has no validity mask: a slot where the track is not annotated repeats the nearest annotated pose
    (the scene's record counts such objects). `ego_future` has none either (see 3).
  * `behaviour`: what the simulator made a car do is unknown; it is read off the annotated motion with the toy
    world's order of rules where they apply: turning (heading changes by more than TURN_ANGLE over the valid
    future), stopped (not dynamic), slowing (speed drops by more than SLOWING_DROP), cruising. "parked" is never
    assigned (AV2 does not say which cars are parked).
  * `branching`: approximated from the map: the car is on a lane with >= 2 successors at some time and later on
    another lane that is not a neighbour of it.
  * `structures` is empty (AV2 has no buildings); `seed` is the manifest's derived seed, which means nothing for
    converted data (the manifest format requires it).
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from minidetra.angles import wrap_angle_np
from minidetra.config import WorldConfig
from minidetra.data.av2_map import LaneMap, lanes_in_frame, read_log_map
from minidetra.data.io import DataError
from minidetra.data.schema import BEHAVIOURS, FORMAT_VERSION, float32_angles
from minidetra.errors import MinidetraError
from minidetra.sim.scene import SLOWING_DROP

# AV2's 30 annotation categories (av2.datasets.sensor.constants.AnnotationCategories), split into the targets --
# the av2 api's own group of vehicle categories -- and the rest.
VEHICLE_CATEGORIES = ("ARTICULATED_BUS", "BOX_TRUCK", "BUS", "LARGE_VEHICLE", "MESSAGE_BOARD_TRAILER",
                      "RAILED_VEHICLE", "REGULAR_VEHICLE", "SCHOOL_BUS", "TRAFFIC_LIGHT_TRAILER", "TRUCK",
                      "TRUCK_CAB", "VEHICULAR_TRAILER")
OTHER_CATEGORIES = ("ANIMAL", "BICYCLE", "BICYCLIST", "BOLLARD", "CONSTRUCTION_BARREL", "CONSTRUCTION_CONE", "DOG",
                    "MOBILE_PEDESTRIAN_CROSSING_SIGN", "MOTORCYCLE", "MOTORCYCLIST", "OFFICIAL_SIGNALER",
                    "PEDESTRIAN", "SIGN", "STOP_SIGN", "STROLLER", "WHEELCHAIR", "WHEELED_DEVICE", "WHEELED_RIDER")
# The settings of converted data, written into the manifest as its `WorldConfig`. Only these fields describe AV2
# data; the other fields are the simulator's defaults, which the manifest format requires and which mean nothing
# here (av2_sources.json says so).
AV2_WORLD = WorldConfig(roi_half=40.0, map_half=60.0, keep_half=50.0)
WORLD_FIELDS_THAT_APPLY = ("roi_half", "map_half", "num_sweeps", "sweep_dt", "future_steps", "future_dt",
                           "keep_half", "dynamic_threshold")
SLOT_TOLERANCE_NS = 50_000_000        # half a 10 Hz sweep period: how far an annotated sweep may be from its slot
TURN_ANGLE = math.radians(30.0)       # a heading change above this over the future is "turning"
_NS = 1e-9                            # seconds per nanosecond
ANNOTATION_COLUMNS = ("timestamp_ns", "track_uuid", "category", "length_m", "width_m", "height_m",
                      "qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m", "num_interior_pts")
POSE_COLUMNS = ("timestamp_ns", "qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m")
LIDAR_COLUMNS = ("x", "y", "z")


# ------------------------------------------------------------------------------------------------------------
# Rigid transforms (SE(3) as a rotation R (..., 3, 3) and a translation t (..., 3): p -> R p + t)
# ------------------------------------------------------------------------------------------------------------
def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Unit quaternions (..., 4) in AV2's order (w, x, y, z) -> rotation matrices (..., 3, 3)."""
    q = np.asarray(q, dtype=np.float64)
    w, x, y, z = np.moveaxis(q / np.linalg.norm(q, axis=-1, keepdims=True), -1, 0)
    return np.stack([np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
                     np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
                     np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)], -2)


def yaw_of(rotation: np.ndarray) -> np.ndarray:
    """Heading (radians, CCW from +x) of the x axis of rotations (..., 3, 3), projected on the ground plane."""
    return np.arctan2(rotation[..., 1, 0], rotation[..., 0, 0])


def transform_points(rotation: np.ndarray, translation: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Points (P, 3) -> R p + t for each row p."""
    return points @ rotation.T + translation


def relative_pose(rot_a: np.ndarray, trans_a: np.ndarray, rot_b: np.ndarray, trans_b: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Frame b expressed in frame a, both given in the city: T_a^-1 T_b = (R_a^T R_b, R_a^T (t_b - t_a))."""
    return rot_a.T @ rot_b, rot_a.T @ (trans_b - trans_a)


# ------------------------------------------------------------------------------------------------------------
# Reading a log
# ------------------------------------------------------------------------------------------------------------
def read_feather(path: Path, columns: tuple[str, ...]) -> dict[str, np.ndarray]:
    """The named columns of a feather file as numpy arrays; `DataError` naming the file when it is missing,
    unreadable or lacks a column."""
    try:                                        # lazy: only convert-av2 needs pyarrow
        import pyarrow as pa
        import pyarrow.feather as feather
    except ImportError:
        raise MinidetraError("reading AV2 logs needs pyarrow: pip install -r requirements.txt") from None
    if not path.is_file():
        raise DataError(path, "file not found")
    try:
        table = feather.read_table(path)
    except (pa.ArrowInvalid, OSError) as err:
        raise DataError(path, f"not a readable feather file ({err})") from None
    missing = [c for c in columns if c not in table.column_names]
    if missing:
        raise DataError(path, f"lacks columns {missing} (has {table.column_names})")
    out = {c: table[c].to_numpy(zero_copy_only=False) for c in columns}
    for c, values in out.items():
        if values.dtype.kind == "f" and not np.all(np.isfinite(values)):
            raise DataError(path, f"column {c!r} holds NaN or infinite values")
    return out


@dataclass
class Log:
    """One AV2 log, read once: annotations, ego poses, the LiDAR sweeps on disk and the map (city frame)."""
    log_id: str
    root: Path
    ann: dict[str, np.ndarray]         # ANNOTATION_COLUMNS, one row per cuboid; "track" (int) added
    track_uuids: np.ndarray            # (tracks,) sorted; ann["track"] indexes it
    annotated_ns: np.ndarray           # (K,) sorted annotated sweep timestamps
    pose_ns: np.ndarray                # (J,) sorted
    pose_rot: np.ndarray               # (J, 3, 3) ego -> city rotation
    pose_trans: np.ndarray             # (J, 3)
    lidar_ns: np.ndarray               # (L,) sorted timestamps of sensors/lidar/<ns>.feather
    map_path: Path
    lanes: LaneMap

    def sweep_path(self, ts: int) -> Path:
        return self.root / "sensors" / "lidar" / f"{ts}.feather"

    def pose(self, ts: int) -> tuple[np.ndarray, np.ndarray] | None:
        """(R, t) of the ego at timestamp ts (ns), None when the pose log has no entry at exactly ts."""
        k = int(np.searchsorted(self.pose_ns, ts))
        if k < len(self.pose_ns) and self.pose_ns[k] == ts:
            return self.pose_rot[k], self.pose_trans[k]
        return None

    def rows_at(self, ts: int) -> np.ndarray:
        """Row indices of the annotations at timestamp ts (ns)."""
        order, stamps = self._by_time
        lo, hi = np.searchsorted(stamps, [ts, ts + 1])
        return order[lo:hi]

    @functools.cached_property
    def _by_time(self) -> tuple[np.ndarray, np.ndarray]:
        order = np.argsort(self.ann["timestamp_ns"], kind="stable")
        return order, self.ann["timestamp_ns"][order]


def _lidar_timestamps(root: Path) -> np.ndarray:
    folder = root / "sensors" / "lidar"
    files = sorted(folder.glob("*.feather")) if folder.is_dir() else []
    if not files:
        raise DataError(folder, "no LiDAR sweeps (<timestamp_ns>.feather files) found")
    for f in files:
        if not f.stem.isdigit():
            raise DataError(f, "a LiDAR sweep must be named <timestamp_ns>.feather")
    return np.array(sorted(int(f.stem) for f in files), dtype=np.int64)


def _map_path(root: Path) -> Path:
    maps = sorted((root / "map").glob("log_map_archive_*.json")) if (root / "map").is_dir() else []
    if len(maps) != 1:
        raise DataError(root / "map", "no log_map_archive_*.json: a log without a map cannot be converted"
                        if not maps else f"{len(maps)} log_map_archive_*.json files; expected one")
    return maps[0]


def open_log(root: str | Path) -> Log:
    """Read an AV2 log folder; raises `DataError` (one line naming the file) for anything missing or malformed."""
    root = Path(root)
    if not root.is_dir():
        raise DataError(root, "log folder not found")
    ann_path = root / "annotations.feather"
    ann = read_feather(ann_path, ANNOTATION_COLUMNS)
    categories = np.unique(ann["category"].astype(str))
    unknown = sorted(set(categories) - set(VEHICLE_CATEGORIES) - set(OTHER_CATEGORIES))
    if unknown:
        raise DataError(ann_path, f"unknown category {str(unknown[0])!r}: not one of AV2's 30 annotation categories "
                                  f"(minidetra.data.av2.VEHICLE_CATEGORIES + OTHER_CATEGORIES)")
    ann["category"] = ann["category"].astype(str)
    ann["timestamp_ns"] = ann["timestamp_ns"].astype(np.int64)
    track_uuids, ann["track"] = np.unique(ann["track_uuid"].astype(str), return_inverse=True)
    pose_path = root / "city_SE3_egovehicle.feather"
    pose = read_feather(pose_path, POSE_COLUMNS)
    pose_ns = pose["timestamp_ns"].astype(np.int64)
    if np.any(np.diff(pose_ns) <= 0):
        raise DataError(pose_path, "timestamps are not strictly increasing")
    map_path = _map_path(root)
    return Log(log_id=root.name, root=root, ann=ann, track_uuids=track_uuids,
               annotated_ns=np.unique(ann["timestamp_ns"]), pose_ns=pose_ns,
               pose_rot=quat_to_matrix(np.stack([pose[k] for k in ("qw", "qx", "qy", "qz")], axis=1)),
               pose_trans=np.stack([pose[k] for k in ("tx_m", "ty_m", "tz_m")], axis=1).astype(np.float64),
               lidar_ns=_lidar_timestamps(root), map_path=map_path, lanes=read_log_map(map_path))


# ------------------------------------------------------------------------------------------------------------
# Which sweeps can make a scene
# ------------------------------------------------------------------------------------------------------------
def sweep_slots(log: Log, t0: int, num_sweeps: int) -> np.ndarray | str:
    """The H annotated timestamps ending at t0 (oldest first), or the reason why there are none."""
    k = int(np.searchsorted(log.annotated_ns, t0))
    if k == len(log.annotated_ns) or log.annotated_ns[k] != t0:
        return "no annotations at t0 in annotations.feather"
    if k < num_sweeps - 1:
        have = "t0 is the first annotated sweep of the log" if k == 0 else f"only {k} annotated sweeps before t0"
        return f"{have}: H = {num_sweeps} sweeps of history need {num_sweeps - 1} before it"
    slots = log.annotated_ns[k - num_sweeps + 1:k + 1]
    gaps = np.diff(slots) * _NS
    if gaps.size and np.abs(gaps - AV2_WORLD.sweep_dt).max() > SLOT_TOLERANCE_NS * _NS:
        return f"the annotated sweeps before t0 are not 10 Hz (a gap of {gaps.max():.3f} s)"
    for ts in slots:
        if log.pose(int(ts)) is None:
            return f"no ego pose at {int(ts)} in city_SE3_egovehicle.feather"
    return slots


def waypoint_offsets_ns(world: WorldConfig) -> np.ndarray:
    """(Tf,) int64 offsets of the future waypoints from t0 in nanoseconds: future_dt, 2 future_dt, ..."""
    return np.round(np.arange(1, world.future_steps + 1) * world.future_dt / _NS).astype(np.int64)


def future_slots(log: Log, t0: int, world: WorldConfig) -> np.ndarray:
    """(Tf,) the annotated timestamp nearest t0 + k * future_dt (k = 1 .. Tf), -1 where none is within
    SLOT_TOLERANCE_NS (the log ends, or a sweep is missing)."""
    targets = t0 + waypoint_offsets_ns(world)
    k = np.clip(np.searchsorted(log.annotated_ns, targets), 1, len(log.annotated_ns) - 1)
    before, after = log.annotated_ns[k - 1], log.annotated_ns[k]
    nearest = np.where(np.abs(after - targets) < np.abs(targets - before), after, before)
    return np.where(np.abs(nearest - targets) <= SLOT_TOLERANCE_NS, nearest, -1)


def plan_log(log: Log, every: int, num_sweeps: int) -> list[tuple[int, np.ndarray | str]]:
    """Every `every`-th LiDAR sweep of the log as (t0, its slots or the reason it is skipped)."""
    return [(int(t0), sweep_slots(log, int(t0), num_sweeps)) for t0 in log.lidar_ns[::every]]


# ------------------------------------------------------------------------------------------------------------
# One scene, in phases
# ------------------------------------------------------------------------------------------------------------
def _frames(log: Log, slots: np.ndarray, t0: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """Each slot's ego frame expressed in the t0 ego frame (R, t); exactly the identity at t0 itself."""
    rot0, trans0 = log.pose(t0)
    return [(np.eye(3), np.zeros(3)) if ts == t0 else relative_pose(rot0, trans0, *log.pose(int(ts)))
            for ts in slots]


def _points(log: Log, slots: np.ndarray, frames: list, t0: int, world: WorldConfig
            ) -> tuple[np.ndarray, dict[int, np.ndarray]]:
    """Phase 2: points (P, 4) (x, y, z, t) in the t0 frame, oldest slot first, cut to |x|, |y| <= keep_half; and
    each present sweep's raw points (P_s, 3) in its own frame, keyed by timestamp (for counting)."""
    parts, raw = [], {}
    for ts, (rot, trans) in zip(slots, frames):
        path = log.sweep_path(int(ts))
        if not path.is_file():
            continue
        cols = read_feather(path, LIDAR_COLUMNS)
        xyz = np.stack([cols[c] for c in LIDAR_COLUMNS], axis=1).astype(np.float64)        # (P_s, 3)
        raw[int(ts)] = xyz
        moved = xyz if ts == t0 else transform_points(rot, trans, xyz)
        keep = np.all(np.abs(moved[:, :2]) <= world.keep_half, axis=1)
        parts.append(np.concatenate([moved[keep], np.full((int(keep.sum()), 1), (int(ts) - t0) * _NS)], axis=1))
    points = np.concatenate(parts) if parts else np.zeros((0, 4))
    return points.astype(np.float32).reshape(-1, 4), raw


def _pose_2d(rot: np.ndarray, trans: np.ndarray) -> np.ndarray:
    return np.array([trans[0], trans[1], float(yaw_of(rot))])


def _ego_motion(log: Log, slots: np.ndarray, frames: list, fut: np.ndarray, t0: int, world: WorldConfig
                ) -> tuple[np.ndarray, np.ndarray, list[float]]:
    """Phase 3: ego_past (H, 3), ego_future (Tf, 3) as (x, y, theta) in the t0 frame, and the waypoint times (s)
    that lie beyond the pose log and were extrapolated at constant velocity."""
    past = np.stack([_pose_2d(*f) for f in frames])                                           # (H, 3)
    rot0, trans0 = log.pose(t0)
    xy = ((log.pose_trans - trans0) @ rot0)[:, :2]                     # (J, 2): R0^T (t_j - t0), every pose j
    yaw = np.unwrap(yaw_of(rot0.T @ log.pose_rot))                     # (J,): heading of R0^T R_j
    times = np.where(fut >= 0, fut, t0 + waypoint_offsets_ns(world))                          # (Tf,) int64 ns
    inside = times <= log.pose_ns[-1]
    at, known = (times - t0) * _NS, (log.pose_ns - t0) * _NS                                 # seconds from t0
    rows = np.stack([np.interp(at, known, xy[:, 0]), np.interp(at, known, xy[:, 1]),
                     np.interp(at, known, yaw)], axis=1)                                      # (Tf, 3)
    if not inside.all():                          # constant velocity over the last 0.5 s of the pose log
        j = int(np.searchsorted(known, known[-1] - 0.5))
        last = np.array([xy[-1, 0], xy[-1, 1], yaw[-1]])
        rate = (last - np.array([xy[j, 0], xy[j, 1], yaw[j]])) / max(known[-1] - known[j], 1e-9)
        rows[~inside] = last + (at[~inside] - known[-1])[:, None] * rate
    extrapolated = [round((int(t) - t0) * _NS, 3) for t in times[~inside]]
    return past, rows, extrapolated


def _in_cuboid(points: np.ndarray, log: Log, row: int) -> np.ndarray:
    """(P,) points (P, 3) inside the cuboid of annotation `row`, bounds included (AV2's num_interior_pts)."""
    a = log.ann
    rot = quat_to_matrix(np.array([a["qw"][row], a["qx"][row], a["qy"][row], a["qz"][row]]))
    local = (points - np.array([a["tx_m"][row], a["ty_m"][row], a["tz_m"][row]])) @ rot       # (P, 3)
    half = 0.5 * np.array([a["length_m"][row], a["width_m"][row], a["height_m"][row]])
    return np.all(np.abs(local) <= half, axis=1)


def _track_poses(log: Log, tracks: np.ndarray, stamps: np.ndarray, frames: list) -> tuple[np.ndarray, np.ndarray]:
    """Poses (N, K, 3) in the t0 frame of each track at each timestamp (frames[k] maps that timestamp's ego frame
    to the t0 frame), and (N, K) where the track is annotated (elsewhere zeros)."""
    poses = np.zeros((len(tracks), len(stamps), 3))
    found = np.zeros((len(tracks), len(stamps)), bool)
    a = log.ann
    for k, (ts, (rot, trans)) in enumerate(zip(stamps, frames)):
        if ts < 0:
            continue
        rows = log.rows_at(int(ts))
        where = {int(tr): int(r) for tr, r in zip(a["track"][rows], rows)}
        for n, track in enumerate(tracks):
            r = where.get(int(track))
            if r is None:
                continue
            centre = rot @ np.array([a["tx_m"][r], a["ty_m"][r], a["tz_m"][r]]) + trans
            obj = quat_to_matrix(np.array([a["qw"][r], a["qx"][r], a["qy"][r], a["qz"][r]]))
            poses[n, k] = [centre[0], centre[1], float(yaw_of(rot @ obj))]
            found[n, k] = True
    return poses, found


def _fill_history(history: np.ndarray, found: np.ndarray) -> tuple[np.ndarray, int]:
    """Slots where a track is not annotated repeat its nearest annotated slot (the t0 slot always is)."""
    filled = history.copy()
    for n in range(len(history)):
        have = np.flatnonzero(found[n])
        for k in np.flatnonzero(~found[n]):
            filled[n, k] = history[n, have[np.argmin(np.abs(have - k))]]
    return filled, int((~found).any(axis=1).sum())


def _behaviour(box: np.ndarray, futures: np.ndarray, valid: np.ndarray, dynamic: bool, future_dt: float) -> int:
    """Index into BEHAVIOURS read off the annotated motion (module docstring: turning, stopped, slowing,
    cruising; never parked)."""
    track = np.concatenate([box[None, [0, 1, 4]], futures[valid]])                           # (1 + V, 3)
    if dynamic and len(track) > 1 and abs(float(wrap_angle_np(track[-1, 2] - track[0, 2]))) > TURN_ANGLE:
        return BEHAVIOURS.index("turning")
    if not dynamic:
        return BEHAVIOURS.index("stopped")
    steps = np.concatenate([[0], np.flatnonzero(valid) + 1])                                 # waypoint index
    speed = np.linalg.norm(np.diff(track[:, :2], axis=0), axis=1) / (np.diff(steps) * future_dt)
    if len(speed) and speed[0] - speed.min() > SLOWING_DROP:
        return BEHAVIOURS.index("slowing")
    return BEHAVIOURS.index("cruising")


def _lane_of(xy: np.ndarray, heading: np.ndarray, lanes: dict[str, np.ndarray]) -> np.ndarray:
    """(K,) the lane each position (K, 2) with heading (K,) drives in: the nearest centreline within half its
    width + 0.5 m whose direction is within 45 degrees of the heading; -1 if none."""
    pts, off = lanes["lane_points"].astype(np.float64), lanes["lane_offsets"]
    seg_lane = np.repeat(np.arange(len(off) - 1), np.diff(off) - 1)                          # (G,) lane per segment
    start = np.delete(pts, off[1:] - 1, axis=0)                                               # (G, 2)
    end = np.delete(pts, off[:-1], axis=0)
    d = end - start
    tau = np.clip(((xy[:, None] - start) * d).sum(-1) / np.maximum((d * d).sum(-1), 1e-12), 0, 1)  # (K, G)
    dist = np.linalg.norm(xy[:, None] - (start + tau[..., None] * d), axis=-1)               # (K, G)
    aligned = np.cos(np.arctan2(d[:, 1], d[:, 0])[None] - heading[:, None]) > math.cos(math.radians(45))
    ok = aligned & (dist <= 0.5 * lanes["lane_width"][seg_lane][None] + 0.5)
    dist = np.where(ok, dist, np.inf)                                   # every lane has >= 1 segment: G >= 1
    return np.where(np.isfinite(dist.min(axis=1)), seg_lane[np.argmin(dist, axis=1)], -1)


def _branching(box: np.ndarray, futures: np.ndarray, valid: np.ndarray, lanes: dict[str, np.ndarray]) -> bool:
    """Module docstring: on a lane with >= 2 successors, later on a lane that is neither it nor its neighbour."""
    if len(lanes["lane_width"]) == 0:
        return False
    track = np.concatenate([box[None, [0, 1, 4]], futures[valid]])                           # (1 + V, 3)
    on = _lane_of(track[:, :2], track[:, 2], lanes)
    fan_out = np.bincount(lanes["lane_successors"][:, 0], minlength=len(lanes["lane_width"]))
    for k, lane in enumerate(on[:-1]):
        if lane < 0 or fan_out[lane] < 2:
            continue
        others = {int(lane), int(lanes["lane_left"][lane]), int(lanes["lane_right"][lane]), -1}
        if any(int(later) not in others for later in on[k + 1:]):
            return True
    return False


def _count_points(log: Log, rows: np.ndarray, raw: dict[int, np.ndarray]) -> np.ndarray:
    """(N,) points of every present sweep inside the cuboid of the track of each annotation row (at t0), taken at
    that sweep's time in its own frame -- AV2's num_interior_pts summed over the sweeps."""
    a = log.ann
    counts = np.zeros(len(rows), np.int64)
    for ts, xyz in raw.items():
        at_ts = log.rows_at(ts)
        row_of_track = {int(tr): int(r) for tr, r in zip(a["track"][at_ts], at_ts)}
        for n, row in enumerate(rows):
            r = row_of_track.get(int(a["track"][row]))
            if r is not None:
                counts[n] += int(_in_cuboid(xyz, log, r).sum())
    return counts


def _futures(log: Log, tracks: np.ndarray, fut: np.ndarray, t0: int) -> tuple[np.ndarray, np.ndarray]:
    """(N, Tf, 3) future poses in the t0 frame at the waypoints' annotated sweeps, and (N, Tf) validity: the
    track is annotated there (and the sweep has an ego pose)."""
    rot0, trans0 = log.pose(t0)
    usable = np.array([ts >= 0 and log.pose(int(ts)) is not None for ts in fut])
    frames = [relative_pose(rot0, trans0, *log.pose(int(ts))) if ok else (np.eye(3), np.zeros(3))
              for ts, ok in zip(fut, usable)]
    return _track_poses(log, tracks, np.where(usable, fut, -1), frames)


def _targets(log: Log, t0: int, slots: np.ndarray, frames: list, fut: np.ndarray, raw: dict[int, np.ndarray],
             world: WorldConfig) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Phase 4: the per-object arrays of the targets (float64, t0 frame), and the scene record's part about them:
    the targets' AV2 track uuids, how many have a padded history, and the annotations at t0 that are not targets
    (other categories anywhere in the sweep, vehicles outside the RoI, vehicles in it without points)."""
    a = log.ann
    rows = log.rows_at(t0)
    vehicle = np.isin(a["category"][rows], VEHICLE_CATEGORIES)
    in_roi = np.all(np.abs(np.stack([a["tx_m"][rows], a["ty_m"][rows]], 1)) <= world.roi_half, axis=1)
    candidates = rows[vehicle & in_roi]
    num_points = _count_points(log, candidates, raw)
    chosen, tracks = candidates[num_points >= 1], a["track"][candidates[num_points >= 1]]
    history, padded = _fill_history(*_track_poses(log, tracks, slots, frames))               # (N, H, 3)
    futures, valid = _futures(log, tracks, fut, t0)                                          # (N, Tf, 3)
    pose0 = history[:, -1]                                                                    # (N, 3) at t0
    # dynamic: the toy world's rule (minidetra.sim.scene)
    moved_future = np.where(valid, np.linalg.norm(futures[..., :2] - pose0[:, None, :2], axis=-1), 0.0)
    moved_past = np.linalg.norm(history[..., :2] - pose0[:, None, :2], axis=-1)
    moved = np.where(valid.any(axis=1), moved_future.max(axis=1, initial=0.0), moved_past.max(axis=1, initial=0.0))
    boxes = np.concatenate([pose0[:, :2], a["length_m"][chosen, None], a["width_m"][chosen, None],
                            pose0[:, 2:3]], axis=1).reshape(-1, 5)
    objects = {"boxes": boxes, "heights": a["height_m"][chosen], "history": history, "futures": futures,
               "future_valid": valid, "dynamic": moved > world.dynamic_threshold,
               "num_points": num_points[num_points >= 1], "object_id": tracks}
    record = {"objects": len(chosen), "objects_history_padded": padded,
              "track_uuids": [str(u) for u in log.track_uuids[tracks]],
              "not_targets": {"other_categories": int((~vehicle).sum()),
                              "vehicles_outside_roi": int((vehicle & ~in_roi).sum()),
                              "vehicles_without_points": int((num_points == 0).sum())}}
    return objects, record


def _pose32(pose: np.ndarray) -> np.ndarray:
    out = pose.astype(np.float32)
    out[..., 2] = float32_angles(wrap_angle_np(pose[..., 2]))
    return out


def convert_scene(log: Log, t0: int, slots: np.ndarray, seed: int, world: WorldConfig = AV2_WORLD
                  ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """The scene (arrays of `minidetra.data.schema.SCENE_ARRAYS`) of the sweep at t0, and its record for
    av2_sources.json. `slots` from `sweep_slots`; `seed` is stored as the scene's seed (see the module docstring).
    """
    frames = _frames(log, slots, t0)                                           # 1) the slots' frames at t0
    points, raw = _points(log, slots, frames, t0, world)                       # 2) LiDAR
    fut = future_slots(log, t0, world)
    ego_past, ego_future, extrapolated = _ego_motion(log, slots, frames, fut, t0, world)   # 3) ego motion
    objects, record = _targets(log, t0, slots, frames, fut, raw, world)        # 4) targets and labels
    lanes, lane_ids = lanes_in_frame(log.lanes, *log.pose(t0), world.map_half)  # 5) the map
    n, dt = len(objects["boxes"]), world.future_dt
    behaviour = [_behaviour(objects["boxes"][i], objects["futures"][i], objects["future_valid"][i],
                            bool(objects["dynamic"][i]), dt) for i in range(n)]
    branching = [_branching(objects["boxes"][i], objects["futures"][i], objects["future_valid"][i], lanes)
                 for i in range(n)]
    boxes = objects["boxes"].astype(np.float32)
    boxes[:, 4] = float32_angles(wrap_angle_np(objects["boxes"][:, 4]))
    scene = {
        "format_version": np.array(FORMAT_VERSION, dtype=np.int32),
        "seed": np.array(seed, dtype=np.int64),
        "points": points,
        "ego_past": _pose32(ego_past), "ego_future": _pose32(ego_future),
        "boxes": boxes.reshape(-1, 5),
        "heights": objects["heights"].astype(np.float32),
        "history": _pose32(objects["history"]).reshape(-1, len(slots), 3),
        "futures": _pose32(np.where(objects["future_valid"][..., None], objects["futures"], 0.0)).reshape(
            -1, world.future_steps, 3),
        "future_valid": objects["future_valid"].reshape(-1, world.future_steps),
        "dynamic": objects["dynamic"].astype(bool),
        "behaviour": np.array(behaviour, dtype=np.int8),
        "num_points": objects["num_points"].astype(np.int32),
        "branching": np.array(branching, dtype=bool),
        "object_id": objects["object_id"].astype(np.int32),
        **lanes,
        "structures": np.zeros((0, 6), np.float32),
    }
    return scene, {
        "log_id": log.log_id, "t0_ns": int(t0), "sweep_ns": [int(s) for s in slots],
        "sweeps_with_points": [round((ts - t0) * _NS, 6) for ts in sorted(raw)],
        "ego_future_extrapolated_s": extrapolated, "points": len(points), **record, "lanes": len(lane_ids),
        "lane_ids": lane_ids}
