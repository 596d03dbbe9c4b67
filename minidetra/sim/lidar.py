"""A ray-cast roof LiDAR for the toy world (SPEC §5; the paper's input of §3.1 "LiDAR encoder").

The paper feeds H = 5 LiDAR sweeps (0.5 s at 10 Hz) to the model. Here a sweep is made by casting rays from a
sensor on the ego's roof against everything in the world and keeping the nearest hit of each ray.

The sensor model
----------------
* `lidar_beams` elevation angles (evenly spaced between `lidar_elev_min_deg` and `lidar_elev_max_deg`) times
  `lidar_azimuth_steps` azimuths around the vertical axis; the azimuth grid starts at a random phase each sweep.
* Geometry: the flat ground plane z = 0 and upright cuboids (vehicles, buildings, walls) standing on it,
  each given as (x, y, l, w, theta, height). A ray hits a cuboid where it enters it (the "slab" method:
  intersect the ray with the three pairs of parallel faces in the box's own frame; it is inside the box for
  t_near <= t <= t_far). The nearest hit over the ground and all cuboids wins, so occlusion is real.
* Returns beyond `lidar_max_range` are lost, each ray returns nothing with probability `lidar_dropout`, and the
  measured range gets Gaussian noise of std `lidar_range_noise` (m) along the ray.

Differences from a real spinning LiDAR: a whole sweep is taken at one instant (no motion within a sweep, so
no rolling-shutter distortion), there is no intensity channel, no multiple returns, and surfaces are perfect
reflectors up to the range limit.
"""
from __future__ import annotations

import numpy as np

from minidetra import libm
from minidetra.config import WorldConfig


def ray_directions(cfg: WorldConfig, heading: float, azimuth_phase: float) -> np.ndarray:
    """Unit ray directions (R, 3) in the world frame for a sensor facing `heading`; R = beams x azimuths."""
    elev = np.deg2rad(np.linspace(cfg.lidar_elev_min_deg, cfg.lidar_elev_max_deg, cfg.lidar_beams))     # (E,)
    azim = heading + azimuth_phase + np.arange(cfg.lidar_azimuth_steps) * 2 * np.pi / cfg.lidar_azimuth_steps
    cos_e, sin_e = libm.cos(elev)[:, None], libm.sin(elev)[:, None]                                 # (E, 1)
    cos_a, sin_a = libm.cos(azim)[None, :], libm.sin(azim)[None, :]                                 # (1, A)
    up = np.broadcast_to(sin_e, (elev.size, azim.size))                                             # (E, A)
    dirs = np.stack([cos_e * cos_a, cos_e * sin_a, up], axis=-1)                                     # (E, A, 3)
    return dirs.reshape(-1, 3)


def cast_rays(origin: np.ndarray, dirs: np.ndarray, boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nearest hit of rays from `origin` (3,) along unit `dirs` (R, 3) with the ground z = 0 and `boxes`.

    boxes: (B, 6) upright cuboids (x, y, l, w, theta, height) standing on the ground, world frame.
    Returns (range (R,) in m, inf where nothing is hit; hit (R,) int: index into `boxes`, or -1 for the
    ground / nothing).
    """
    # 1) The ground plane: rays pointing down reach z = 0 after -z0 / dz.
    with np.errstate(divide="ignore"):
        t_ground = np.where(dirs[:, 2] < 0, -origin[2] / dirs[:, 2], np.inf)                      # (R,)
    if len(boxes) == 0:
        return t_ground, np.full(len(dirs), -1)
    # 2) Rays and origin in each box's frame (rotation about z by -theta, box centre at the origin).
    c, s = libm.cos(boxes[:, 4]), libm.sin(boxes[:, 4])                                              # (B,)
    ox, oy = origin[0] - boxes[:, 0], origin[1] - boxes[:, 1]
    o_local = np.stack([c * ox + s * oy, -s * ox + c * oy, np.full(len(boxes), origin[2])], 1)  # (B, 3)
    dx = dirs[:, None, 0] * c + dirs[:, None, 1] * s                                             # (R, B)
    dy = -dirs[:, None, 0] * s + dirs[:, None, 1] * c
    dz = np.broadcast_to(dirs[:, None, 2], dx.shape)
    lo = np.stack([-boxes[:, 2] / 2, -boxes[:, 3] / 2, np.zeros(len(boxes))], 1)                  # (B, 3)
    hi = np.stack([boxes[:, 2] / 2, boxes[:, 3] / 2, boxes[:, 5]], 1)
    # 3) Slab test per axis: the ray is between the two faces for t in [t1, t2] (any order).
    t_near = np.zeros(dx.shape)
    t_far = np.full(dx.shape, np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        for axis, d in enumerate((dx, dy, dz)):
            t1 = (lo[:, axis] - o_local[:, axis]) / d                                              # (R, B)
            t2 = (hi[:, axis] - o_local[:, axis]) / d
            t_near = np.fmax(t_near, np.fmin(t1, t2))
            t_far = np.fmin(t_far, np.fmax(t1, t2))
    t_box = np.where(t_near <= t_far, t_near, np.inf)                                            # (R, B)
    # 4) The nearest of ground and boxes.
    nearest = np.argmin(t_box, axis=1)                                                           # (R,)
    t_min = t_box[np.arange(len(dirs)), nearest]
    hit_box = t_min < t_ground
    return np.where(hit_box, t_min, t_ground), np.where(hit_box, nearest, -1)


def lidar_sweep(rng: np.random.Generator, cfg: WorldConfig, sensor_pose: np.ndarray,
                boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One sweep from a sensor at (x, y, heading) = `sensor_pose` (world frame), `cfg.lidar_height` up.

    boxes: (B, 6) cuboids (x, y, l, w, theta, height), world frame. Returns the points (P, 3) (x, y, z) in the
    world frame and, per point, the index (P,) of the box it hit (-1 for the ground).
    """
    origin = np.array([sensor_pose[0], sensor_pose[1], cfg.lidar_height])
    # 1) Only boxes that can be within range matter (a cheap bound with the box's half-diagonal).
    reach = np.hypot(boxes[:, 0] - origin[0], boxes[:, 1] - origin[1]) - np.hypot(boxes[:, 2], boxes[:, 3]) / 2
    near = np.flatnonzero(reach < cfg.lidar_max_range)
    # 2) Cast all rays of the sweep at once.
    dirs = ray_directions(cfg, float(sensor_pose[2]), rng.uniform(0, 2 * np.pi / cfg.lidar_azimuth_steps))
    rng_range, hit = cast_rays(origin, dirs, boxes[near])
    # 3) Range limit, dropout, range noise.
    keep = (rng_range <= cfg.lidar_max_range) & (rng.random(len(dirs)) >= cfg.lidar_dropout)
    measured = rng_range[keep] + rng.normal(0.0, cfg.lidar_range_noise, int(keep.sum()))
    points = origin + dirs[keep] * measured[:, None]                                             # (P, 3)
    hit = hit[keep]
    box_id = np.full(len(hit), -1)
    box_id[hit >= 0] = near[hit[hit >= 0]]                  # back to indices into `boxes`
    return points, box_id
