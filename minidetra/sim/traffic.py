"""Traffic of the toy world: vehicles, how they follow lanes and each other, signals and route choice (SPEC §5).

The paper's data (Argoverse 2, Waymo) are logs of real traffic; its labels are vehicles that park, wait, cruise,
brake and turn, and whose futures branch where roads branch. This module produces such traffic on a
`roads.RoadNetwork`, in the world frame.

The model of traffic
--------------------
* A moving vehicle lives on a lane: its state is (lane, s, v) -- the lane, the arc length of its centre along
  the lane's centreline (m) and its speed (m/s). Its pose is the centreline point at s and the centreline's
  heading there, so vehicles follow lanes exactly (no lateral dynamics, no lane changes).
* **Car following**: the Intelligent Driver Model (IDM, Treiber et al. 2000) sets the acceleration from the
  desired speed v0, the bumper-to-bumper gap g to the obstacle ahead and the closing speed dv:
      a = a_max [1 - (v / v0)^4 - (g* / g)^2],   g* = g0 + v T + v dv / (2 sqrt(a_max b)).
  The obstacle ahead is the nearest of: a vehicle further along the same lane or on a lane reachable within
  two successor hops (all successors, because the vehicle has not chosen yet -- see below), any vehicle
  whose box reaches into a short corridor in front of its bumper (a geometric check that covers merging and
  diverging lanes; parallel neighbour lanes and oncoming traffic are left out), and a red stop line.
* **Desired speed**: the lane's speed limit times a per-driver factor; before a lane's end the vehicle
  already slows so that it reaches the slowest possible successor at that successor's limit (tight turns
  have low limits).
* **Signals** (`SignalPlan`): at a junction one signal group (one arm) is green at a time, followed by an
  all-red clearance, so crossing paths never meet; a pedestrian crossing on a straight road turns both
  directions red together. A vehicle facing a non-green light stops at the line unless stopping would need
  more than `B_COMMIT` m/s^2 (it is then too close and drives on); that choice sticks until the light changes.
* **Route choice**: a vehicle picks its next lane uniformly among the successors only when it reaches the
  end of its lane. Its motion before that moment does not depend on the choice, which is what makes one past
  compatible with several futures. Choices after t = 0 are drawn from their own generator, so a scene can be
  re-simulated with other choices and an identical past (`route_seed` in `scene.generate_scene`).
* Vehicles that drive off the end of the world's roads are removed (their state becomes invalid).
* **Parked** cars stand in the parking strip beside the curb, off the lanes, and never move.

Differences from real traffic: no lane changes, no pedestrians, no yielding without signals; every vehicle
follows its centreline exactly.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from minidetra import libm
from minidetra.angles import wrap_angle_np_complex
from minidetra.sim.roads import RoadNetwork, arc_length, boxes_overlap, vertex_headings

# IDM parameters shared by all drivers (per-driver: desired-speed factor, time headway, max acceleration).
COMFORT_DECEL = 2.0          # b (m/s^2)
MIN_GAP = 2.0                # g0 (m), bumper-to-bumper distance when standing
MAX_DECEL = 9.0              # physical braking limit (m/s^2)
B_COMMIT = 3.5               # a vehicle that would need more than this to stop at a red line drives on
# The corridor in front of a vehicle's bumper in which any other vehicle counts as an obstacle (`obstacle_ahead`).
CORRIDOR_AHEAD = 4.0         # m: how far the corridor reaches beyond the front bumper
CORRIDOR_SIDE = 0.3          # m of side clearance beyond the two vehicles' half-widths
ONCOMING_COS = -0.5          # vehicles whose heading differs by more than 120 degrees drive the other way
# What a vehicle has decided about the red light at the end of its lane (`red_light_decisions`).
NO_RED_LIGHT, STOP, DRIVE_ON = 0, 1, 2
# Vehicle types: (probability, length range, width range, height range, max acceleration), metres.
VEHICLE_TYPES = {
    "car": (0.75, (4.2, 5.0), (1.8, 2.0), (1.4, 1.7), 1.6),
    "van": (0.15, (5.2, 6.2), (2.0, 2.2), (2.0, 2.6), 1.3),
    "truck": (0.10, (6.5, 8.0), (2.3, 2.5), (2.8, 3.4), 1.0),
}
# Spawning (`spawn_traffic`): drivers, placement and the parking strip.
PARKED_SHARE = 0.2           # expected share of the other vehicles that are parked
DESIRE_RANGE = (0.9, 1.1)    # desired speed / lane speed limit, per driver
START_SPEED_RANGE = (0.6, 1.0)  # initial speed / desired speed, per moving vehicle
HEADWAY_RANGE = (1.0, 1.6)   # IDM time headway T (s), per moving vehicle
BUMPER_CLEARANCE = 1.5       # m kept free in front of and behind every spawned box
SIDE_CLEARANCE = 0.1         # m kept free beside every spawned box
STOP_LINE_CLEARANCE = 3.0    # m: no moving vehicle spawns closer than this to its lane's end
PLACEMENT_TRIES = 30         # random candidate points tried per moving vehicle before it is left out
PARKING_TRIES = 20           # random curb spots tried per parked car before it is left out
CURB_GAP = 0.3               # m between the outer lane's edge and a parked car's side
# A parked car stays inside the parking strip: CURB_GAP plus the widest car (parked vehicles are cars) must not
# exceed PARKING_STRIP (2.4 m); with the values above it is 0.3 + 2.0 = 2.3 m (tests/test_sim.py checks it).


# ------------------------------------------------------------------------------------------------------------
# Signals
# ------------------------------------------------------------------------------------------------------------
@dataclass
class SignalPlan:
    """A fixed-time signal: phases of `green` s for one group each (junction) or all groups (crossing),
    each followed by `clearance` s of all-red. `offset` shifts the cycle so that t = 0 can be any phase."""
    kind: str                    # "none" | "junction" | "crossing"
    num_groups: int
    green: float
    clearance: float
    offset: float

    @staticmethod
    def sample(rng: np.random.Generator, net: RoadNetwork) -> "SignalPlan":
        if net.signal_kind == "junction":
            green, clearance = rng.uniform(8.0, 14.0), 5.0
        else:                                       # crossing (or no signal at all)
            green, clearance = rng.uniform(8.0, 14.0), rng.uniform(5.0, 9.0)
        if net.signal_kind == "junction":
            # The phase of a random group started 0-4 s before t = 0, so that the horizon sees traffic
            # flowing through the junction (and route choices being made) in most scenes.
            group, started = int(rng.integers(net.num_signal_groups)), rng.uniform(0.0, 3.0)
            offset = (group * (green + clearance) + started) % (net.num_signal_groups * (green + clearance))
        else:
            offset = rng.uniform(0.0, green + clearance)
        return SignalPlan(net.signal_kind, net.num_signal_groups, float(green), float(clearance), float(offset))

    def is_green(self, t: float) -> np.ndarray:
        """(num_groups,) bool: which signal groups show green at time t (s)."""
        period = self.green + self.clearance
        phases = self.num_groups if self.kind == "junction" else 1
        phase_time = (t + self.offset) % (phases * period)
        phase, within = int(phase_time // period), phase_time % period
        green = np.zeros(self.num_groups, dtype=bool)
        if within < self.green:
            if self.kind == "junction":
                green[phase] = True
            else:
                green[:] = True
        return green


# ------------------------------------------------------------------------------------------------------------
# Lanes as lookup tables
# ------------------------------------------------------------------------------------------------------------
class LaneTable:
    """All lane centrelines concatenated, for vectorised pose lookup, plus the lane graph as arrays.

    Pose lookup uses a global key: lane k's arc length s maps to key_offset[k] + s, where the offsets leave a
    gap between lanes, so a single `np.interp` over the concatenated centrelines serves all vehicles at once.
    """

    def __init__(self, net: RoadNetwork):
        lanes = net.lanes
        s_list = [arc_length(lane.points) for lane in lanes]
        self.length = np.array([s[-1] for s in s_list])                                # (Ln,)
        self.key_offset = np.concatenate([[0.0], np.cumsum(self.length + 100.0)[:-1]])  # (Ln,)
        self.key = np.concatenate([o + s for o, s in zip(self.key_offset, s_list)])      # (S,)
        self.xy = np.concatenate([lane.points for lane in lanes])                        # (S, 2)
        self.heading = np.concatenate([vertex_headings(lane.points) for lane in lanes])  # (S,) unwrapped per lane
        self.speed_limit = np.array([lane.speed_limit for lane in lanes])
        self.signal_group = np.array([lane.signal_group for lane in lanes])
        self.successors = [list(lane.successors) for lane in lanes]
        self.num_successors = np.array([len(s) for s in self.successors])
        # neighbours[a, b]: lanes a and b are left/right neighbours (parallel, same direction).
        self.neighbours = np.zeros((len(lanes), len(lanes)), dtype=bool)
        for a, lane in enumerate(lanes):
            for b in (lane.left, lane.right):
                if b >= 0:
                    self.neighbours[a, b] = self.neighbours[b, a] = True
        inf = np.inf
        # Slowest speed limit among the successors (what a vehicle must be ready for at the lane's end).
        self.next_limit = np.array([min((lanes[j].speed_limit for j in succ), default=inf)
                                    for succ in self.successors])
        # reach[a, b]: distance from the start of lane a to the start of lane b within two successor hops.
        n = len(lanes)
        self.reach = np.full((n, n), inf)
        for a in range(n):
            self.reach[a, a] = 0.0
            for b in self.successors[a]:
                self.reach[a, b] = min(self.reach[a, b], self.length[a])
                for c in self.successors[b]:
                    self.reach[a, c] = min(self.reach[a, c], self.length[a] + self.length[b])
        # Shortest route from each lane's start to the edge of the world (lanes form a DAG).
        self.min_route = np.full(n, np.nan)
        for a in range(n):
            self._route(a)

    def _route(self, a: int) -> float:
        if np.isnan(self.min_route[a]):
            rest = min((self._route(b) for b in self.successors[a]), default=0.0)
            self.min_route[a] = self.length[a] + rest
        return float(self.min_route[a])

    def advance(self, lane: np.ndarray, s: np.ndarray, dist: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Move (lane, s) (n,) forward by `dist` (n,) metres, taking each lane's first successor at its end
        (a rough look ahead, used only to place vehicles); a lane without successors is not left."""
        lane, s = lane.copy(), s + dist
        first = np.array([succ[0] if succ else -1 for succ in self.successors])
        for _ in range(4):
            over = (s > self.length[lane]) & (first[lane] >= 0)
            s = np.where(over, s - self.length[lane], s)
            lane = np.where(over, first[lane], lane)
        return lane, np.minimum(s, self.length[lane])

    def pose(self, lane: np.ndarray, s: np.ndarray) -> np.ndarray:
        """(n, 3) world poses (x, y, heading) of points at arc length s (n,) on lanes `lane` (n,)."""
        key = self.key_offset[lane] + np.clip(s, 0.0, self.length[lane])
        x = np.interp(key, self.key, self.xy[:, 0])
        y = np.interp(key, self.key, self.xy[:, 1])
        h = np.interp(key, self.key, self.heading)
        return np.stack([x, y, wrap_angle_np_complex(h)], axis=1)


# ------------------------------------------------------------------------------------------------------------
# Vehicles
# ------------------------------------------------------------------------------------------------------------
@dataclass
class Traffic:
    """The vehicles of a scene. Index 0 is the ego vehicle. Arrays are (n,) unless noted."""
    length: np.ndarray
    width: np.ndarray
    height: np.ndarray
    parked: np.ndarray               # bool
    lane: np.ndarray                 # int, -1 for parked cars
    s: np.ndarray                    # arc length along `lane` (m)
    speed: np.ndarray                # m/s
    desire: np.ndarray               # desired speed = desire * speed limit
    headway: np.ndarray              # IDM time headway T (s)
    accel: np.ndarray                # IDM a_max (m/s^2)
    parked_pose: np.ndarray          # (n, 3) world pose of parked cars (zeros for the others)

    @property
    def n(self) -> int:
        return len(self.length)


def _sample_sizes(rng: np.random.Generator, n: int, cars_only: bool = False) -> tuple[np.ndarray, ...]:
    names = list(VEHICLE_TYPES)
    probs = np.array([VEHICLE_TYPES[k][0] for k in names])
    kinds = np.zeros(n, dtype=int) if cars_only else rng.choice(len(names), size=n, p=probs)
    u = rng.random((n, 3))
    out = np.zeros((n, 4))
    for k, name in enumerate(names):
        _, lr, wr, hr, acc = VEHICLE_TYPES[name]
        lo, hi = np.array([lr[0], wr[0], hr[0]]), np.array([lr[1], wr[1], hr[1]])
        out[kinds == k, :3] = lo + u[kinds == k] * (hi - lo)
        out[kinds == k, 3] = acc
    return out[:, 0], out[:, 1], out[:, 2], out[:, 3]


def _fits(box: np.ndarray, boxes: list[np.ndarray]) -> bool:
    """Box (x, y, l, w, theta) keeps BUMPER_CLEARANCE and SIDE_CLEARANCE (m) to every box in `boxes`."""
    grown = box + np.array([0.0, 0.0, 2 * BUMPER_CLEARANCE, 2 * SIDE_CLEARANCE, 0.0])
    return not any(boxes_overlap(grown, b) for b in boxes)


@dataclass
class _Drawn:
    """The vehicles of a scene before placement: moving ones (ego first), (n_moving,), and parked cars, (n_parked,)."""
    length: np.ndarray
    width: np.ndarray
    height: np.ndarray
    accel: np.ndarray                # IDM a_max (m/s^2)
    desire: np.ndarray               # desired speed / speed limit
    start_frac: np.ndarray           # initial speed / desired speed
    parked_size: tuple[np.ndarray, ...]   # (length, width, height, accel), each (n_parked,)

    def keep(self, idx: np.ndarray) -> "_Drawn":
        """The moving vehicles `idx` (those that found room), all parked cars."""
        return _Drawn(self.length[idx], self.width[idx], self.height[idx], self.accel[idx], self.desire[idx],
                      self.start_frac[idx], self.parked_size)


@dataclass(frozen=True)
class _SpawnPoints:
    """Candidate spawn points of moving vehicles: centreline vertices of lanes outside intersections, (C,) each."""
    lane: np.ndarray                 # lane index
    s: np.ndarray                    # arc length along the lane (m)
    radius: np.ndarray               # distance from the world origin (m)
    route: np.ndarray                # shortest route from the point to the edge of the world (m)


def spawn_traffic(rng: np.random.Generator, net: RoadNetwork, table: LaneTable, signal: SignalPlan,
                  num_vehicles: int, t_start: float, ego_route: float, spawn_radius: float = 32.0,
                  ego_radius: float = 40.0) -> Traffic:
    """Place the ego (index 0), `num_vehicles` other vehicles (about PARKED_SHARE parked) and initial speeds.

    The ego starts on a lane within `ego_radius` m of the world origin from which every route is at least
    `ego_route` m long (so it is still on the map 5 s after t = 0). The others start on lanes outside
    intersections (parked ones in parking strips) near the ego (see `_place_moving`), without touching each
    other. A vehicle that finds no room is left out, so the scene may hold fewer than `num_vehicles` others.
    The random draws happen in the order of the phases below (the shipped data depend on it).
    """
    drawn = _draw_vehicles(rng, num_vehicles)
    points = _spawn_points(net, table)
    kept, lanes, s, boxes, ego_t0 = _place_moving(rng, table, points, drawn, t_start, ego_route, spawn_radius,
                                                  ego_radius)
    drawn = drawn.keep(kept)
    parked_kept, parked_pose = _place_parked(rng, net, drawn.parked_size, boxes, ego_t0, spawn_radius)
    traffic = _assemble(rng, drawn, lanes, s, parked_kept, parked_pose)
    traffic.speed = _free_start_speeds(table, traffic, drawn.start_frac)
    traffic.speed = np.minimum(traffic.speed, _stoppable_speeds(table, traffic, signal, t_start))
    return traffic


def _draw_vehicles(rng: np.random.Generator, num_vehicles: int) -> _Drawn:
    """How many of the `num_vehicles` others are parked, everyone's size and the moving drivers' speed factors."""
    n_parked = int(rng.binomial(num_vehicles, PARKED_SHARE))
    n_moving = 1 + num_vehicles - n_parked                       # the ego is a moving vehicle
    length, width, height, accel = _sample_sizes(rng, n_moving)
    parked_size = _sample_sizes(rng, n_parked, cars_only=True)
    desire = rng.uniform(*DESIRE_RANGE, n_moving)
    start_frac = rng.uniform(*START_SPEED_RANGE, n_moving)
    return _Drawn(length, width, height, accel, desire, start_frac, parked_size)


def _spawn_points(net: RoadNetwork, table: LaneTable) -> _SpawnPoints:
    """Every centreline vertex of the lanes outside intersections, with its distance to the world's edge."""
    outside = [k for k, lane in enumerate(net.lanes) if not lane.intersection]
    lane = np.concatenate([np.full(len(net.lanes[k].points), k) for k in outside])               # (C,)
    s = np.concatenate([arc_length(net.lanes[k].points) for k in outside])                      # (C,)
    radius = np.linalg.norm(np.concatenate([net.lanes[k].points for k in outside]), axis=1)     # (C,)
    return _SpawnPoints(lane, s, radius, table.min_route[lane] - s)


def _place_moving(rng: np.random.Generator, table: LaneTable, points: _SpawnPoints, drawn: _Drawn,
                  t_start: float, ego_route: float, spawn_radius: float, ego_radius: float
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[np.ndarray], np.ndarray]:
    """The ego, then the other moving vehicles, each at a random free candidate point.

    To have traffic around the ego at t = 0, a vehicle is placed where free driving (at its start speed, from
    t_start) would bring it within `spawn_radius` of the ego's own free-driving position at t = 0 (queues and
    red lights make it less). Returns the indices of the vehicles placed (k,), their lanes (k,) and arc lengths
    (k,), the boxes (x, y, l, w, theta) placed so far, and the ego's free-driving position (2,) at t = 0.
    Raises RuntimeError when the ego itself finds no room.
    """
    free_speed = table.speed_limit[points.lane]                                                  # (C,)
    lanes, s_pos, boxes, kept = [], [], [], []
    ego_t0 = np.zeros(2)
    for i in range(len(drawn.length)):
        lane_t0, s_t0 = table.advance(points.lane, points.s,
                                      drawn.start_frac[i] * drawn.desire[i] * free_speed * -t_start)
        xy_t0 = table.pose(lane_t0, s_t0)[:, :2]                                                 # (C, 2)
        if i == 0:
            ok = (points.radius < ego_radius) & (points.route >= ego_route)
        else:
            ok = np.linalg.norm(xy_t0 - ego_t0, axis=1) < spawn_radius
        ok &= table.length[points.lane] - points.s > STOP_LINE_CLEARANCE
        found = _first_fit(rng, table, points, ok, drawn.length[i], drawn.width[i], boxes)
        if found is None:
            if i == 0:
                raise RuntimeError("no room to place the ego vehicle")
            continue
        c, box = found
        lanes.append(points.lane[c])
        s_pos.append(points.s[c])
        boxes.append(box)
        kept.append(i)
        ego_t0 = xy_t0[c] if i == 0 else ego_t0
    return np.array(kept, dtype=int), np.array(lanes, dtype=int), np.array(s_pos, dtype=float), boxes, ego_t0


def _first_fit(rng: np.random.Generator, table: LaneTable, points: _SpawnPoints, ok: np.ndarray, length: float,
               width: float, boxes: list[np.ndarray]) -> tuple[int, np.ndarray] | None:
    """Up to PLACEMENT_TRIES random points where `ok` (C,): the first whose box fits, as (point index, box)."""
    for c in rng.permutation(np.flatnonzero(ok))[:PLACEMENT_TRIES]:
        pose = table.pose(points.lane[c:c + 1], points.s[c:c + 1])[0]
        box = np.array([pose[0], pose[1], length, width, pose[2]])
        if _fits(box, boxes):
            return c, box
    return None


def _place_parked(rng: np.random.Generator, net: RoadNetwork, size: tuple[np.ndarray, ...],
                  boxes: list[np.ndarray], ego_t0: np.ndarray, spawn_radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Parked cars: in the parking strip of a road, on either side, facing the traffic of that side.

    Each car tries up to PARKING_TRIES random spots within `spawn_radius` of `ego_t0` that keep clear of
    `boxes` (which it extends). Returns the indices of the cars placed (p,) and their world poses (p, 3).
    """
    length, width = size[0], size[1]
    road_len = np.array([max(r.park_range[1] - r.park_range[0], 0.0) for r in net.roads])
    s_roads = [arc_length(r.centre) for r in net.roads]
    h_roads = [vertex_headings(r.centre) for r in net.roads]
    parked_pose, parked_keep = [], []
    for i in range(len(length)):
        for _ in range(PARKING_TRIES):
            r = int(rng.choice(len(net.roads), p=road_len / road_len.sum()))
            road = net.roads[r]
            k = min(int(np.searchsorted(s_roads[r], rng.uniform(*road.park_range))), len(s_roads[r]) - 1)
            side = rng.choice([-1.0, 1.0])                      # -1: right of the forward direction
            h = h_roads[r][k]
            normal = np.array([-libm.sin(h), libm.cos(h)])
            xy = road.centre[k] + side * normal * (road.half_width + CURB_GAP + width[i] / 2)
            theta = h if side < 0 else h + np.pi
            box = np.array([xy[0], xy[1], length[i], width[i], theta])
            if np.linalg.norm(xy - ego_t0) < spawn_radius and _fits(box, boxes):
                boxes.append(box)
                parked_pose.append([xy[0], xy[1], wrap_angle_np_complex(theta)])
                parked_keep.append(i)
                break
    return np.array(parked_keep, dtype=int), np.array(parked_pose).reshape(-1, 3)


def _assemble(rng: np.random.Generator, drawn: _Drawn, lanes: np.ndarray, s: np.ndarray, parked_kept: np.ndarray,
              parked_pose: np.ndarray) -> Traffic:
    """The `Traffic` of the placed vehicles, moving ones first, standing still; draws the drivers' headways."""
    n_m, n_p = len(lanes), len(parked_kept)
    pl, pw, ph, pa = (a[parked_kept] for a in drawn.parked_size)
    return Traffic(
        length=np.concatenate([drawn.length, pl]), width=np.concatenate([drawn.width, pw]),
        height=np.concatenate([drawn.height, ph]), parked=np.arange(n_m + n_p) >= n_m,
        lane=np.concatenate([lanes, -np.ones(n_p, dtype=int)]),
        s=np.concatenate([s, np.zeros(n_p)]),
        speed=np.zeros(n_m + n_p),
        desire=np.concatenate([drawn.desire, np.zeros(n_p)]),
        headway=np.concatenate([rng.uniform(*HEADWAY_RANGE, n_m), np.ones(n_p)]),
        accel=np.concatenate([drawn.accel, pa]),
        parked_pose=np.concatenate([np.zeros((n_m, 3)), parked_pose]))


def _free_start_speeds(table: LaneTable, traffic: Traffic, start_frac: np.ndarray) -> np.ndarray:
    """(n,) m/s: the fraction `start_frac` (one per moving vehicle) of each moving vehicle's desired speed; 0 for
    parked cars."""
    moving = ~traffic.parked
    v_des = traffic.desire * np.where(moving, table.speed_limit[np.maximum(traffic.lane, 0)], 0.0)
    return v_des * np.concatenate([start_frac, np.zeros(int(traffic.parked.sum()))])


def _stoppable_speeds(table: LaneTable, traffic: Traffic, signal: SignalPlan, t_start: float) -> np.ndarray:
    """(n,) m/s: the highest speed from which each vehicle stops MIN_GAP behind whatever is ahead at `t_start`
    (a red line counts for everyone) braking at COMFORT_DECEL."""
    gap, _ = obstacle_ahead(table, traffic, _poses(table, traffic), np.ones(traffic.n, bool),
                            signal.is_green(t_start), stopping=np.ones(traffic.n, bool))
    return np.sqrt(2 * COMFORT_DECEL * np.maximum(gap - MIN_GAP, 0.0))


def _poses(table: LaneTable, traffic: Traffic) -> np.ndarray:
    """(n, 3) world poses of all vehicles (lane vehicles from their lane state, parked cars as placed)."""
    lane_pose = table.pose(np.maximum(traffic.lane, 0), traffic.s)
    return np.where(traffic.parked[:, None], traffic.parked_pose, lane_pose)


# ------------------------------------------------------------------------------------------------------------
# One step of the traffic model
# ------------------------------------------------------------------------------------------------------------
def obstacle_ahead(table: LaneTable, traffic: Traffic, pose: np.ndarray, valid: np.ndarray, green: np.ndarray,
                   stopping: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bumper-to-bumper gap (n,) (m, inf if free) and speed (n,) of the nearest obstacle ahead of each vehicle.

    The obstacles are other vehicles ahead along the lane graph or in the corridor in front of the bumper, and,
    for the vehicles marked `stopping` (n,) bool, a red stop line at the end of their lane (a standing obstacle).
    `pose` (n, 3) are the world poses, `valid` (n,) the vehicles still in the world, `green` (groups,) the lights.
    """
    n = traffic.n
    moving = valid & ~traffic.parked
    gap_lane, v_lane = _leaders_on_route(table, traffic, moving)
    gap_geo, v_geo = _leaders_in_corridor(table, traffic, pose, valid, moving)
    gaps = np.concatenate([gap_lane, gap_geo], axis=1)                                             # (n, 2n)
    speeds = np.concatenate([v_lane, v_geo], axis=1)
    j = np.argmin(gaps, axis=1)
    gap, v_lead = gaps[np.arange(n), j], speeds[np.arange(n), j]
    red, to_line = _red_lines(table, traffic, valid, green)
    stop = red & stopping & (to_line < gap)
    gap, v_lead = np.where(stop, to_line, gap), np.where(stop, 0.0, v_lead)
    return np.where(moving, gap, np.inf), v_lead


def _leaders_on_route(table: LaneTable, traffic: Traffic, moving: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(n, n) gap from vehicle i to vehicle j ahead of it along the lane graph (within two successor hops, any
    choice; inf where j is not ahead) and (n, n) j's speed."""
    n = traffic.n
    half = traffic.length / 2
    lane = np.maximum(traffic.lane, 0)
    dist = table.reach[lane[:, None], lane[None, :]] + traffic.s[None, :] - traffic.s[:, None]     # (n, n)
    ok = moving[:, None] & moving[None, :] & ~np.eye(n, dtype=bool) & (dist > 0)
    gap = np.where(ok, dist - half[:, None] - half[None, :], np.inf)                               # (n, n)
    return gap, np.broadcast_to(traffic.speed[None, :], (n, n))


def _leaders_in_corridor(table: LaneTable, traffic: Traffic, pose: np.ndarray, valid: np.ndarray,
                         moving: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(n, n) gap from vehicle i to any vehicle j whose box reaches into the corridor in front of i's bumper
    (covers diverging/merging lanes and parked cars; inf elsewhere) and (n, n) j's speed along i's heading."""
    n = traffic.n
    half = traffic.length / 2
    lane = np.maximum(traffic.lane, 0)
    rel = pose[None, :, :2] - pose[:, None, :2]                                                    # (n, n, 2)
    c, s = libm.cos(pose[:, 2]), libm.sin(pose[:, 2])
    lon = rel[..., 0] * c[:, None] + rel[..., 1] * s[:, None]
    lat = -rel[..., 0] * s[:, None] + rel[..., 1] * c[:, None]
    dh = pose[None, :, 2] - pose[:, None, 2]
    cos_dh = libm.cos(dh)
    c_dh, s_dh = np.abs(cos_dh), np.abs(libm.sin(dh))
    extent = c_dh * half[None, :] + s_dh * traffic.width[None, :] / 2        # j's half-size along i's heading
    extent_side = s_dh * half[None, :] + c_dh * traffic.width[None, :] / 2   # ... and across it
    # Vehicles on parallel neighbour lanes, or driving the other way, never meet here (lanes keep them apart).
    parallel = table.neighbours[lane[:, None], lane[None, :]] & moving[:, None] & moving[None, :]
    near = (moving[:, None] & valid[None, :] & ~np.eye(n, dtype=bool) & ~parallel & (cos_dh > ONCOMING_COS)
            & (lon > 0) & (lon < half[:, None] + extent + CORRIDOR_AHEAD)
            & (np.abs(lat) < traffic.width[:, None] / 2 + extent_side + CORRIDOR_SIDE))
    gap = np.where(near, lon - half[:, None] - extent, np.inf)
    return gap, np.maximum(traffic.speed[None, :] * cos_dh, 0.0)


def _red_lines(table: LaneTable, traffic: Traffic, valid: np.ndarray,
               green: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(n,) bool: moving vehicles whose lane ends at a red light, and (n,) m from their bumper to that line."""
    lane = np.maximum(traffic.lane, 0)
    group = table.signal_group[lane]
    signalled = valid & ~traffic.parked & (group >= 0)
    red = signalled & ~green[np.maximum(group, 0)] if green.size else np.zeros(traffic.n, dtype=bool)
    return red, table.length[lane] - traffic.s - traffic.length / 2


def red_light_decisions(table: LaneTable, traffic: Traffic, valid: np.ndarray, green: np.ndarray,
                        decision: np.ndarray) -> np.ndarray:
    """The vehicles' red-light decisions (n,) int after the last ones, `decision` (n,) (not modified).

    NO_RED_LIGHT where the light ahead is not red. A vehicle that newly faces red decides once: STOP, unless
    stopping at the line would need more than B_COMMIT m/s^2 (then DRIVE_ON); the choice sticks while red.
    """
    red, to_line = _red_lines(table, traffic, valid, green)
    too_close = traffic.speed ** 2 / (2 * np.maximum(to_line, 0.1)) > B_COMMIT
    fresh = np.where(too_close, DRIVE_ON, STOP)
    return np.where(~red, NO_RED_LIGHT, np.where(decision == NO_RED_LIGHT, fresh, decision))


def idm_acceleration(traffic: Traffic, table: LaneTable, gap: np.ndarray, v_lead: np.ndarray) -> np.ndarray:
    """IDM acceleration (n,) in m/s^2, with the desired speed lowered ahead of slower successor lanes."""
    lane = np.maximum(traffic.lane, 0)
    v = traffic.speed
    to_end = np.maximum(table.length[lane] - traffic.s, 0.0)
    v_allowed = np.sqrt(table.next_limit[lane] ** 2 + 2 * COMFORT_DECEL * to_end)     # inf if no successor
    v0 = np.maximum(traffic.desire * np.minimum(table.speed_limit[lane], v_allowed), 0.5)
    g_star = MIN_GAP + np.maximum(0.0, v * traffic.headway
                                  + v * (v - v_lead) / (2 * np.sqrt(traffic.accel * COMFORT_DECEL)))
    interaction = np.where(np.isfinite(gap), (g_star / np.maximum(gap, 0.1)) ** 2, 0.0)
    acc = traffic.accel * (1 - libm.power(v / v0, 4) - interaction)     # not ** 4: see minidetra.libm
    return np.clip(acc, -MAX_DECEL, traffic.accel)


@dataclass
class Run:
    """What the simulation recorded at every step k (time t[k]); vehicle axis as in `Traffic`."""
    t: np.ndarray                    # (K,) seconds; t = 0 is the last LiDAR sweep
    pose: np.ndarray                 # (K, n, 3) world poses (x, y, heading)
    speed: np.ndarray                # (K, n)
    lane: np.ndarray                 # (K, n) lane index (-1 for parked cars)
    valid: np.ndarray                # (K, n) False once a vehicle has left the world
    transitions: list[tuple[int, int, int, int, int]] = field(default_factory=list)
    # (step k at which the vehicle is on its new lane, vehicle, from lane, to lane, number of choices)


def simulate(table: LaneTable, traffic: Traffic, signal: SignalPlan, t: np.ndarray,
             rng_past: np.random.Generator, rng_future: np.random.Generator) -> Run:
    """Integrate the traffic over the times `t` (K,) (step dt = t[1] - t[0]); `traffic` is advanced in place.

    Route choices made while t <= 0 draw from `rng_past`, later ones from `rng_future`.
    """
    dt = float(t[1] - t[0])
    K, n = len(t), traffic.n
    run = Run(t, np.zeros((K, n, 3)), np.zeros((K, n)), np.zeros((K, n), dtype=int), np.zeros((K, n), bool))
    valid = np.ones(n, dtype=bool)
    decision = np.full(n, NO_RED_LIGHT)
    moving_ids = np.flatnonzero(~traffic.parked)
    for k in range(K):
        # 1) Record the state at t[k].
        pose = _poses(table, traffic)
        run.pose[k], run.speed[k], run.lane[k], run.valid[k] = pose, traffic.speed, traffic.lane, valid
        if k == K - 1:
            break
        # 2) Red-light decisions, then accelerations from the obstacles ahead (vehicles, red lines) and the
        #    desired speed.
        green = signal.is_green(float(t[k]))
        decision = red_light_decisions(table, traffic, valid, green, decision)
        gap, v_lead = obstacle_ahead(table, traffic, pose, valid, green, stopping=decision == STOP)
        acc = idm_acceleration(traffic, table, gap, v_lead)
        # 3) Integrate; a vehicle that would roll backwards stops within the step instead.
        v = traffic.speed
        v_new = v + acc * dt
        ds = np.where(v_new < 0, -v ** 2 / (2 * np.minimum(acc, -1e-9)), v * dt + 0.5 * acc * dt ** 2)
        moving = valid & ~traffic.parked
        traffic.s = np.where(moving, traffic.s + np.maximum(ds, 0.0), traffic.s)
        traffic.speed = np.where(moving, np.maximum(v_new, 0.0), 0.0)
        # 4) Lane ends: pick a successor (route choice) or leave the world.
        rng = rng_past if t[k + 1] <= 1e-9 else rng_future
        for i in moving_ids:
            if not valid[i] or traffic.s[i] <= table.length[traffic.lane[i]]:
                continue
            old = int(traffic.lane[i])
            succ = table.successors[old]
            if not succ:
                valid[i] = False
                traffic.speed[i] = 0.0
                continue
            new = succ[int(rng.integers(len(succ)))]
            traffic.s[i] -= table.length[old]
            traffic.lane[i] = new
            decision[i] = NO_RED_LIGHT
            run.transitions.append((k + 1, int(i), old, int(new), len(succ)))
    return run
