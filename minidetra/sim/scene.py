"""One toy-world scene: simulate, look with the LiDAR, pick the targets, write the labels (SPEC §5).

This is the data of the paper's task (§4 "Task settings"): from 0.5 s of LiDAR (H = 5 sweeps at 10 Hz) and an
HD map, detect the vehicles inside a square RoI around the ego that have at least one LiDAR point, and
forecast their poses at 2 Hz for 5 s. `generate_scene(seed)` returns exactly the arrays of
`minidetra.data.schema.SCENE_ARRAYS`.

How a scene is made
-------------------
1. Sample the roads (`roads.py`), the signal timing and the traffic (`traffic.py`) from one
   `np.random.default_rng(seed)`. The seed fixes everything: same seed -> byte-identical arrays.
2. Simulate at `sim_dt` from `warmup` seconds before the first sweep (so that queues and gaps look
   natural) until the last future waypoint at +5 s. Time t = 0 is the last sweep.
3. Cast one LiDAR sweep at each sweep time t = -0.4, ..., 0.0 s from the ego's pose at that time, with every
   other vehicle where it is at that time. All points go into the ego frame of t = 0 and carry their sweep
   time, so a moving vehicle leaves a trail of five copies behind it.
4. Targets: vehicles (not the ego) whose t = 0 centre lies in |x|, |y| <= roi_half and that got >= 1 point.
5. Labels in the t = 0 ego frame: boxes, history, futures with validity, behaviour, dynamic, branching.
   A future waypoint is valid while the vehicle is still in the world and inside the mapped square
   |x|, |y| <= map_half; once it has left, all later waypoints are invalid (zeros in `futures`).
6. The map: lanes and structures moved into the t = 0 ego frame and cut to the mapped square.

Definitions of the labels (over the horizon 0 < t <= 5 s, as far as the future is valid):
* `dynamic`: the vehicle moves more than `cfg.dynamic_threshold` m away from its t = 0 position at some valid
  future waypoint (if it has none: at some past sweep).
* `behaviour` (first that applies): parked (placed as parked); turning (its route enters a left/right-turn
  lane, or it is on one at t = 0); stopped (not dynamic); slowing (its speed drops by more than
  `SLOWING_DROP` m/s); cruising (everything else, including pulling away from a stop).
* `branching`: the vehicle reached the end of a lane with >= 2 successors (a route choice) within the horizon.

Differences from the paper's data: a toy world (see roads.py and traffic.py), perfect labels, and the map is a
square around the ego instead of a whole city.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from minidetra import libm
from minidetra.angles import wrap_angle_np
from minidetra.config import WorldConfig
from minidetra.data.schema import BEHAVIOURS, FORMAT_VERSION, float32_angles
from minidetra.sim.lidar import lidar_sweep
from minidetra.sim.roads import RoadNetwork, sample_road_network
from minidetra.sim.traffic import LaneTable, Run, SignalPlan, Traffic, simulate, spawn_traffic

SLOWING_DROP = 3.0                 # m/s: a speed drop larger than this within the horizon is "slowing"


@dataclass
class World:
    """A simulated world before it is turned into arrays (world frame; see traffic.Run for the recording)."""
    seed: int
    net: RoadNetwork
    table: LaneTable
    signal: SignalPlan
    traffic: Traffic
    run: Run
    lidar_seed: int


def _step(cfg: WorldConfig, t_start: float, t: float) -> int:
    return int(round((t - t_start) / cfg.sim_dt))


def simulate_world(seed: int, cfg: WorldConfig = WorldConfig(), route_seed: int | None = None) -> World:
    """Steps 1-2: sample and simulate the world of `seed`.

    route_seed: None for the scene's own route choices; an int redraws every route choice made after t = 0
    from `np.random.default_rng(route_seed)` -- the past (t <= 0) stays identical, the futures may branch.
    """
    for name in ("sweep_dt", "future_dt", "warmup"):
        ratio = getattr(cfg, name) / cfg.sim_dt
        if abs(ratio - round(ratio)) > 1e-6:
            raise ValueError(f"WorldConfig.{name} = {getattr(cfg, name)} is not a multiple of "
                             f"sim_dt = {cfg.sim_dt}")
    rng = np.random.default_rng(seed)
    # 1) Roads, signals, traffic; seeds of the generators for route choices and the LiDAR.
    net = sample_road_network(rng, cfg.world_half)
    table = LaneTable(net)
    signal = SignalPlan.sample(rng, net)
    past_seed, future_seed, lidar_seed = (int(x) for x in rng.integers(0, 2 ** 63 - 1, size=3))
    t_start = cfg.sweep_times[0] - cfg.warmup
    t_end = cfg.future_steps * cfg.future_dt
    times = t_start + np.arange(_step(cfg, t_start, t_end) + 1) * cfg.sim_dt                  # (K,)
    v_max = 1.1 * max(lane.speed_limit for lane in net.lanes)
    traffic = spawn_traffic(rng, net, table, signal, int(rng.integers(cfg.min_vehicles, cfg.max_vehicles + 1)),
                            t_start, ego_route=v_max * (t_end - t_start + 1.0) + 5.0)
    # 2) Simulate.
    rng_future = np.random.default_rng(future_seed if route_seed is None else route_seed)
    run = simulate(table, traffic, signal, times, np.random.default_rng(past_seed), rng_future)
    if not run.valid[-1, 0]:
        raise RuntimeError(f"seed {seed}: the ego left the world before t = {t_end} s")
    return World(seed, net, table, signal, traffic, run, lidar_seed)


# ------------------------------------------------------------------------------------------------------------
# Frames
# ------------------------------------------------------------------------------------------------------------
def to_frame(pose: np.ndarray, frame: np.ndarray) -> np.ndarray:
    """Poses (..., 3) or points (..., 2) given in the world, expressed in the frame with world pose `frame`."""
    c, s = libm.cos(frame[2]), libm.sin(frame[2])
    dx, dy = pose[..., 0] - frame[0], pose[..., 1] - frame[1]
    xy = np.stack([c * dx + s * dy, -s * dx + c * dy], axis=-1)
    if pose.shape[-1] == 2:
        return xy
    return np.concatenate([xy, wrap_angle_np(pose[..., 2:3] - frame[2]), pose[..., 3:]], axis=-1)


def _angles32(a: np.ndarray) -> np.ndarray:
    """float32 angles that still satisfy -pi < a <= pi after the cast."""
    return float32_angles(wrap_angle_np(a))


def _pose32(pose: np.ndarray) -> np.ndarray:
    out = pose.astype(np.float32)
    out[..., 2] = _angles32(pose[..., 2])
    return out


# ------------------------------------------------------------------------------------------------------------
# The map cut to the mapped square
# ------------------------------------------------------------------------------------------------------------
def clip_polyline(points: np.ndarray, half: float) -> tuple[np.ndarray, bool, bool] | None:
    """The longest run of a polyline (S, 2) inside |x|, |y| <= half, ended exactly on the square's border.

    Returns (points, cut_at_start, cut_at_end), or None if fewer than 2 points remain.
    """
    inside = np.all(np.abs(points) <= half, axis=1)
    if not inside.any():
        return None
    # 1) Runs of consecutive inside vertices; keep the longest.
    edges = np.diff(np.concatenate([[0], inside.astype(int), [0]]))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1) - 1
    r = int(np.argmax(ends - starts))
    a, b = int(starts[r]), int(ends[r])

    # 2) Extend each cut end to where its segment crosses the border.
    def border(p_in: np.ndarray, p_out: np.ndarray) -> np.ndarray:
        d = p_out - p_in
        with np.errstate(divide="ignore", invalid="ignore"):
            tau = np.where(d > 0, (half - p_in) / d, np.where(d < 0, (-half - p_in) / d, np.inf))
        return p_in + min(float(tau.min()), 1.0) * d

    pts = [points[a:b + 1]]
    if a > 0:
        pts.insert(0, border(points[a], points[a - 1])[None])
    if b < len(points) - 1:
        pts.append(border(points[b], points[b + 1])[None])
    out = np.concatenate(pts)
    keep = np.concatenate([[True], np.linalg.norm(np.diff(out, axis=0), axis=1) > 1e-3])   # no zero segments
    out = out[keep]
    return (out, a > 0, b < len(points) - 1) if len(out) >= 2 else None


def _map_arrays(net: RoadNetwork, ego: np.ndarray, cfg: WorldConfig) -> dict[str, np.ndarray]:
    """Step 6: lanes and structures in the t = 0 ego frame, cut to |x|, |y| <= map_half."""
    kept, new_id = [], {}
    for i, lane in enumerate(net.lanes):
        clipped = clip_polyline(to_frame(lane.points, ego), cfg.map_half)
        if clipped is not None:
            new_id[i] = len(kept)
            kept.append((lane, *clipped))
    cut_start = {i: c[2] for i, c in zip(new_id, kept)}
    cut_end = {i: c[3] for i, c in zip(new_id, kept)}
    # A successor pair survives only if the joint between the two lanes is inside the map.
    pairs = [(new_id[i], new_id[j]) for i, j in net.successor_pairs()
             if i in new_id and j in new_id and not cut_end[i] and not cut_start[j]]
    points = [k[1] for k in kept]
    offsets = np.concatenate([[0], np.cumsum([len(p) for p in points])])
    structures = net.structures.copy()
    if len(structures):
        structures[:, :3] = np.concatenate([to_frame(structures[:, :2], ego), structures[:, 2:3]], axis=1)
        structures[:, 4] = wrap_angle_np(structures[:, 4] - ego[2])
        structures = structures[np.all(np.abs(structures[:, :2]) <= cfg.map_half, axis=1)]
    structures = structures.astype(np.float32)
    structures[:, 4] = _angles32(structures[:, 4])
    return {
        "lane_points": np.concatenate(points).astype(np.float32).reshape(-1, 2),
        "lane_offsets": offsets.astype(np.int32),
        "lane_width": np.array([k[0].width for k in kept], dtype=np.float32),
        "lane_boundary": np.array([k[0].boundary for k in kept], dtype=np.int8).reshape(-1, 2),
        "lane_speed_limit": np.array([k[0].speed_limit for k in kept], dtype=np.float32),
        "lane_intersection": np.array([k[0].intersection for k in kept], dtype=bool),
        "lane_successors": np.array(pairs, dtype=np.int32).reshape(-1, 2),
        "lane_left": np.array([new_id.get(k[0].left, -1) for k in kept], dtype=np.int32),
        "lane_right": np.array([new_id.get(k[0].right, -1) for k in kept], dtype=np.int32),
        "structures": structures.reshape(-1, 6),
    }


# ------------------------------------------------------------------------------------------------------------
# The scene
# ------------------------------------------------------------------------------------------------------------
def _lidar(world: World, cfg: WorldConfig, steps: list[int], ego: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Step 3: points (P, 4) (x, y, z, t) in the t = 0 ego frame and the vehicle each point hit (P,) (-1: none)."""
    rng = np.random.default_rng(world.lidar_seed)
    tr, run = world.traffic, world.run
    sweeps, owners = [], []
    for t_sweep, k in zip(cfg.sweep_times, steps):
        others = np.flatnonzero(run.valid[k] & (np.arange(tr.n) > 0))                 # every vehicle but the ego
        vehicle_boxes = np.concatenate([run.pose[k, others, :2], tr.length[others, None], tr.width[others, None],
                                        run.pose[k, others, 2:3], tr.height[others, None]], axis=1)   # (n', 6)
        boxes = np.concatenate([vehicle_boxes, world.net.structures])                  # (n' + G, 6)
        pts, hit = lidar_sweep(rng, cfg, run.pose[k, 0], boxes)
        xy = to_frame(pts[:, :2], ego)
        keep = np.all(np.abs(xy) <= cfg.keep_half, axis=1)
        owner = np.full(len(hit), -1)                                                  # -1: ground / structure
        on_vehicle = (hit >= 0) & (hit < len(others))
        owner[on_vehicle] = others[hit[on_vehicle]]
        sweeps.append(np.concatenate([xy, pts[:, 2:3], np.full((len(pts), 1), t_sweep)], axis=1)[keep])
        owners.append(owner[keep])
    return np.concatenate(sweeps), np.concatenate(owners)


def _behaviour_and_branching(world: World, targets: np.ndarray, alive: np.ndarray, dynamic: np.ndarray,
                             k0: int) -> tuple[np.ndarray, np.ndarray]:
    """`behaviour` (N,) int8 and `branching` (N,) bool of the targets (definitions in the module docstring).

    alive: (Kh, N) steps k0 ... end at which each target is still labelled; dynamic: (N,) bool.
    """
    run, parked = world.run, world.traffic.parked
    turn_lane = np.array([lane.turn in ("left", "right") for lane in world.net.lanes])       # (Ln,)
    last_alive = k0 + alive.sum(axis=0) - 1                                                # (N,) last step
    # (step, vehicle) of every route choice between >= 2 successors
    choices = np.array([(k, i) for k, i, _, _, n_choices in run.transitions if n_choices >= 2]).reshape(-1, 2)
    behaviour = np.zeros(len(targets), dtype=np.int8)
    branching = np.zeros(len(targets), dtype=bool)
    for n, i in enumerate(targets):
        lanes = run.lane[k0:last_alive[n] + 1, i]
        mine = choices[:, 1] == i
        branching[n] = bool(np.any(mine & (choices[:, 0] > k0) & (choices[:, 0] <= last_alive[n])))
        v = run.speed[k0:, i][alive[:, n]]
        if parked[i]:
            name = "parked"
        elif turn_lane[lanes].any():
            name = "turning"
        elif not dynamic[n]:
            name = "stopped"
        elif v[0] - v.min() > SLOWING_DROP:
            name = "slowing"
        else:
            name = "cruising"
        behaviour[n] = BEHAVIOURS.index(name)
    return behaviour, branching


def generate_scene(seed: int, cfg: WorldConfig = WorldConfig(), route_seed: int | None = None
                   ) -> dict[str, np.ndarray]:
    """Simulate the scene of `seed` and return its arrays (`minidetra.data.schema.SCENE_ARRAYS`).

    All arrays are in the ego frame of t = 0 (x forward, y left, metres, radians in (-pi, pi]). `route_seed`
    re-draws the route choices after t = 0 (see `simulate_world`); the past and the LiDAR stay the same.
    """
    world = simulate_world(seed, cfg, route_seed)
    tr, run = world.traffic, world.run
    t_start = float(run.t[0])
    k0 = _step(cfg, t_start, 0.0)
    k_sweeps = [_step(cfg, t_start, t) for t in cfg.sweep_times]
    k_future = np.array([_step(cfg, t_start, (f + 1) * cfg.future_dt) for f in range(cfg.future_steps)])
    ego = run.pose[k0, 0]

    # 3) LiDAR.
    points, owner = _lidar(world, cfg, k_sweeps, ego)
    num_points = np.bincount(owner[owner >= 0], minlength=tr.n)                     # (n,)

    # 4) Targets.
    pose0 = to_frame(run.pose[k0], ego)                                              # (n, 3)
    in_roi = np.all(np.abs(pose0[:, :2]) <= cfg.roi_half, axis=1)
    targets = np.flatnonzero(in_roi & run.valid[k0] & (num_points >= 1) & (np.arange(tr.n) > 0))   # (N,)

    # 5) Labels. `alive` (Kh, N): still in the world and inside the mapped square, from t = 0 on.
    horizon = np.arange(k0, len(run.t))                                              # (Kh,) steps 0 ... 5 s
    pose_h = to_frame(run.pose[horizon][:, targets], ego)                            # (Kh, N, 3)
    inside = run.valid[horizon][:, targets] & np.all(np.abs(pose_h[..., :2]) <= cfg.map_half, axis=-1)
    alive = np.logical_and.accumulate(inside, axis=0)                                # (Kh, N)
    future_valid = alive[k_future - k0]                                               # (Tf, N)
    futures = np.where(future_valid[..., None], pose_h[k_future - k0], 0.0)          # (Tf, N, 3)
    history = to_frame(run.pose[k_sweeps][:, targets], ego)                          # (H, N, 3)

    shift_future = np.linalg.norm(futures[..., :2] - pose0[targets, :2], axis=-1)     # (Tf, N)
    shift_past = np.linalg.norm(history[..., :2] - pose0[targets, :2], axis=-1)      # (H, N)
    moved_future = np.where(future_valid, shift_future, 0.0).max(axis=0, initial=0.0)
    moved = np.where(future_valid.any(axis=0), moved_future, shift_past.max(axis=0, initial=0.0))
    dynamic = moved > cfg.dynamic_threshold                                          # (N,)

    behaviour, branching = _behaviour_and_branching(world, targets, alive, dynamic, k0)

    boxes = np.concatenate([pose0[targets, :2], tr.length[targets, None], tr.width[targets, None],
                            pose0[targets, 2:3]], axis=1)                            # (N, 5)
    boxes32 = boxes.astype(np.float32)
    boxes32[:, 4] = _angles32(boxes[:, 4])
    scene = {
        "format_version": np.array(FORMAT_VERSION, dtype=np.int32),
        "seed": np.array(seed, dtype=np.int64),
        "points": points.astype(np.float32).reshape(-1, 4),
        "ego_past": _pose32(to_frame(run.pose[k_sweeps, 0], ego)),
        "ego_future": _pose32(to_frame(run.pose[k_future, 0], ego)),
        "boxes": boxes32.reshape(-1, 5),
        "heights": tr.height[targets].astype(np.float32),
        "history": _pose32(history.swapaxes(0, 1)).reshape(-1, cfg.num_sweeps, 3),
        "futures": _pose32(futures.swapaxes(0, 1)).reshape(-1, cfg.future_steps, 3),
        "future_valid": future_valid.T.copy().reshape(-1, cfg.future_steps),
        "dynamic": dynamic,
        "behaviour": behaviour,
        "num_points": num_points[targets].astype(np.int32),
        "branching": branching,
        "object_id": targets.astype(np.int32),
    }
    scene.update(_map_arrays(world.net, ego, cfg))
    return scene
