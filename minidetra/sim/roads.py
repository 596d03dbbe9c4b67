"""The roads of the toy world: lanes, how they connect, and the buildings beside them (SPEC §5).

The paper's HD maps (§3.1 "Map encoder", supplementary §A "Map Encoder") are lane graphs: lane centrelines
with a width, a speed limit and boundary types, linked by successor / predecessor / left / right relations.
This module makes such a map for one toy scene, in a *world frame* (metres, right-hand traffic); `scene.py`
later moves it into the ego frame and cuts it to the mapped square around the ego.

The model of the world
----------------------
* A scene is one of four **layouts**: a 4-way intersection, a T-junction, a straight road, or a curved road
  (straight - circular arc - straight). Each layout is built from **roads**: a dense centre polyline with
  1-3 lanes on each side (lane width 3.2-3.8 m, one speed limit per road).
* A road's lanes are offsets of its centre polyline, resampled so that consecutive centreline points are at
  most 1 m apart, in driving direction. Vehicles drive on the right: the lanes of the road's forward
  direction lie to the right of its centre line.
* **Boundaries**: dashed between two lanes of the same direction (they are each other's left/right
  neighbours), solid on the centre line (toward oncoming traffic), curb at the road edge. Lanes inside an
  intersection have no painted boundary ("none") and no neighbours.
* **Intersections**: every arm is a straight road from the junction to the edge of the world. Its inbound
  lanes end at a stop line and are joined to the outbound lanes of the other arms by *connector* lanes
  (cubic Bezier curves, tangent to both ends): straight on from every lane, left turns from the leftmost lane,
  right turns from the rightmost lane. An inbound lane therefore has several successors -- this is where
  futures branch. Every arm is one signal group (`traffic.SignalPlan` gives one group green at a time).
* The straight and the curved road are split in the middle into two lanes per lane; with probability 1/2 a
  pedestrian-crossing signal sits at the split (one signal group for both directions). Most of these roads
  also get a one-way side street there, reached by a right turn from the rightmost lane of one direction
  (on the outside of the curve), so that lane has two successors.
* Beside every road: a parking strip (where parked cars stand), a sidewalk, then **structures** (buildings,
  walls) as boxes with a height. They are placed by rejection sampling: a candidate is dropped if it comes
  closer than half a lane + parking strip + sidewalk to any lane centreline, or overlaps another structure.

Differences from real HD maps: flat ground, no lane changes, no crosswalk polygons or stop-line objects (a
lane that ends at a stop line simply carries a signal group), and the road edge is marked "curb" at the outer
lane's edge even though the parking strip lies beyond it.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from minidetra import libm
from minidetra.angles import wrap_angle_np_complex
from minidetra.data.schema import BOUNDARY_CURB, BOUNDARY_DASHED, BOUNDARY_NONE, BOUNDARY_SOLID

LAYOUTS = ("four_way", "t_junction", "straight", "curved")
LAYOUT_PROBS = (0.4, 0.3, 0.15, 0.15)
SPEED_LIMITS = (8.33, 11.11, 13.89)     # 30, 40, 50 km/h in m/s
PARKING_STRIP = 2.4                     # m between the outer lane's edge and the curb line of parked cars
SIDEWALK = 2.5                          # m
LANE_SPACING = 1.0                      # max distance between consecutive centreline points (m)
TURN_LATERAL_ACC = 2.5                  # m/s^2, sets the speed limit of turning connectors


# ------------------------------------------------------------------------------------------------------------
# Polyline helpers
# ------------------------------------------------------------------------------------------------------------
def arc_length(points: np.ndarray) -> np.ndarray:
    """Cumulative arc length (S,) of a polyline (S, 2), starting at 0."""
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])


def resample(points: np.ndarray, spacing: float = LANE_SPACING) -> np.ndarray:
    """Resample a polyline (S, 2) at equal arc-length steps of at most `spacing` metres (ends kept)."""
    s = arc_length(points)
    n = int(np.ceil(s[-1] / spacing)) + 1
    t = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(t, s, points[:, 0]), np.interp(t, s, points[:, 1])], axis=1)   # (n, 2)


def vertex_headings(points: np.ndarray) -> np.ndarray:
    """Unwrapped heading (S,) of a polyline at each vertex (central differences), radians."""
    d = np.gradient(points, axis=0)                                                 # (S, 2)
    return np.unwrap(libm.arctan2(d[:, 1], d[:, 0]))


def left_normals(points: np.ndarray) -> np.ndarray:
    """Unit normals (S, 2) pointing to the left of the driving direction of a polyline."""
    h = vertex_headings(points)
    return np.stack([-libm.sin(h), libm.cos(h)], axis=1)


def bezier(p0: np.ndarray, h0: float, p3: np.ndarray, h3: float, samples: int = 64) -> np.ndarray:
    """Cubic Bezier (samples, 2) leaving p0 with heading h0 and arriving at p3 with heading h3.

    The control points sit on the two tangents at distance k = 4/3 tan(delta/4) r, the classic choice that
    makes the curve a near-perfect circular arc for a symmetric turn by delta with radius r; for delta -> 0
    this tends to chord / 3 (a straight line travelled at uniform speed).
    """
    chord = float(np.linalg.norm(p3 - p0))
    delta = abs(float(wrap_angle_np_complex(h3 - h0)))
    k = chord / 3.0 if delta < 1e-3 else 4.0 / 3.0 * libm.tan(delta / 4) * chord / (2 * libm.sin(delta / 2))
    p1 = p0 + k * np.array([libm.cos(h0), libm.sin(h0)])
    p2 = p3 - k * np.array([libm.cos(h3), libm.sin(h3)])
    u = np.linspace(0.0, 1.0, samples)[:, None]
    return libm.power(1 - u, 3) * p0 + 3 * (1 - u) ** 2 * u * p1 + 3 * (1 - u) * u ** 2 * p2 + libm.power(u, 3) * p3


def max_curvature(points: np.ndarray) -> float:
    """Largest |d heading / d s| along a polyline (1/m)."""
    h, s = vertex_headings(points), arc_length(points)
    return float(np.max(np.abs(np.diff(h) / np.maximum(np.diff(s), 1e-6)), initial=0.0))


def boxes_overlap(a: np.ndarray, b: np.ndarray, margin: float = 0.0) -> bool:
    """Do two BEV boxes (x, y, l, w, theta) overlap (separating-axis test), after growing both by `margin`?"""
    if np.hypot(a[0] - b[0], a[1] - b[1]) > (np.hypot(a[2], a[3]) + np.hypot(b[2], b[3])) / 2 + 2 * margin:
        return False                                    # bounding circles apart: a quick answer
    def corners(box: np.ndarray) -> np.ndarray:
        x, y, l, w, th = box[:5]
        l, w = l + 2 * margin, w + 2 * margin
        c, s = libm.cos(th), libm.sin(th)
        local = np.array([[l, w], [l, -w], [-l, -w], [-l, w]]) / 2
        return np.array([x, y]) + local @ np.array([[c, s], [-s, c]])            # (4, 2)
    ca, cb = corners(a), corners(b)
    for th in (a[4], a[4] + np.pi / 2, b[4], b[4] + np.pi / 2):
        axis = np.array([libm.cos(th), libm.sin(th)])
        pa, pb = ca @ axis, cb @ axis
        if pa.max() < pb.min() or pb.max() < pa.min():
            return False
    return True


# ------------------------------------------------------------------------------------------------------------
# The map data structures
# ------------------------------------------------------------------------------------------------------------
@dataclass
class Lane:
    """One lane: a centreline (S, 2) in driving direction (world frame, m) and its attributes."""
    points: np.ndarray
    width: float
    speed_limit: float                    # m/s
    boundary: tuple[int, int]             # (left, right) BOUNDARY_* types
    intersection: bool = False
    turn: str = "none"                    # connectors: "straight" | "left" | "right"
    left: int = -1                        # neighbour lanes (same direction), -1 = none
    right: int = -1
    successors: list[int] = field(default_factory=list)
    signal_group: int = -1                # >= 0: the lane ends at a stop line of this signal group

    @property
    def length(self) -> float:
        return float(arc_length(self.points)[-1])


@dataclass
class Road:
    """A stretch of two-way road outside intersections: centre polyline (S, 2) in its forward direction."""
    centre: np.ndarray
    lanes_per_side: int
    lane_width: float
    speed_limit: float
    park_range: tuple[float, float]       # arc-length interval along `centre` where cars may park

    @property
    def half_width(self) -> float:
        return self.lanes_per_side * self.lane_width


@dataclass
class RoadNetwork:
    """Everything static in a scene (world frame)."""
    layout: str
    lanes: list[Lane]
    roads: list[Road]
    structures: np.ndarray                # (G, 6) boxes (x, y, l, w, theta, height)
    num_signal_groups: int                # 0: no signals
    signal_kind: str                      # "none" | "junction" (one group green at a time) | "crossing"

    def successor_pairs(self) -> np.ndarray:
        """(Es, 2) int pairs (i, j): lane j continues lane i."""
        pairs = [(i, j) for i, lane in enumerate(self.lanes) for j in lane.successors]
        return np.array(pairs, dtype=np.int64).reshape(-1, 2)


# ------------------------------------------------------------------------------------------------------------
# Building lanes from roads
# ------------------------------------------------------------------------------------------------------------
def _offset_lines(centre: np.ndarray, n: int, w: float, forward: bool) -> list[np.ndarray]:
    """Raw centrelines (not resampled) of one direction's n lanes of width w, leftmost first."""
    normal = left_normals(centre)
    lines = []
    for j in range(n):
        offset = (j + 0.5) * w
        lines.append(centre - offset * normal if forward else (centre + offset * normal)[::-1])
    return lines


def _make_lanes(lines: list[np.ndarray], road: Road, stop_group: int = -1) -> list[Lane]:
    """Lanes (leftmost first) along raw centrelines, with boundary types and `road`'s width and limit."""
    n = len(lines)
    lanes = []
    for j, pts in enumerate(lines):
        left_type = BOUNDARY_SOLID if j == 0 else BOUNDARY_DASHED
        right_type = BOUNDARY_CURB if j == n - 1 else BOUNDARY_DASHED
        lanes.append(Lane(resample(pts), road.lane_width, road.speed_limit, (left_type, right_type),
                          signal_group=stop_group))
    return lanes


def _side_lanes(road: Road, forward: bool, stop_group: int = -1) -> list[Lane]:
    """The lanes of one driving direction of `road`, leftmost (next to the centre line) first."""
    return _make_lanes(_offset_lines(road.centre, road.lanes_per_side, road.lane_width, forward), road, stop_group)


def _add_lanes(network_lanes: list[Lane], lanes: list[Lane]) -> list[int]:
    """Append same-direction lanes (leftmost first), link them as neighbours, return their indices."""
    first = len(network_lanes)
    ids = list(range(first, first + len(lanes)))
    for k, lane in enumerate(lanes):
        lane.left = ids[k - 1] if k > 0 else -1
        lane.right = ids[k + 1] if k + 1 < len(lanes) else -1
    network_lanes.extend(lanes)
    return ids


def _sample_road_params(rng: np.random.Generator) -> tuple[int, float, float]:
    lanes_per_side = int(rng.choice([1, 2, 3], p=[0.4, 0.4, 0.2]))
    return lanes_per_side, float(rng.uniform(3.2, 3.8)), float(rng.choice(SPEED_LIMITS))


def _junction(rng: np.random.Generator, world_half: float, n_arms: int) -> RoadNetwork:
    """A 4-way intersection (n_arms = 4) or a T-junction (n_arms = 3) centred on the world origin."""
    # 1) Arm directions (outward from the centre), jittered by a few degrees; opposite arms share a road type.
    base = [0.0, np.pi / 2, np.pi, 3 * np.pi / 2][:n_arms] if n_arms == 4 else [0.0, np.pi, np.pi / 2]
    angles = np.array(base) + np.deg2rad(rng.uniform(-8.0, 8.0, size=n_arms))
    road_of_arm = [0, 1, 0, 1] if n_arms == 4 else [0, 0, 1]
    params = [_sample_road_params(rng) for _ in range(2)]
    if n_arms == 3:                     # the stem has no straight exit: 1 lane (left or right) or 2 (one each)
        params[1] = (min(params[1][0], 2), *params[1][1:])
    # Stop lines sit r0 from the centre: far enough that the tightest (right) turn has a radius of ~12 m, so a
    # long vehicle's corners do not swing into the next lane (a box centred on a curve of radius R sticks
    # out by about l^2 / (8 R) at its ends).
    r0 = max(p[0] * p[1] for p in params) + 10.0

    # 2) One straight road per arm, from the stop line to the edge of the world; inbound and outbound lanes.
    lanes: list[Lane] = []
    roads, inbound, outbound = [], [], []
    for a, phi in enumerate(angles):
        n, w, v = params[road_of_arm[a]]
        u = np.array([libm.cos(phi), libm.sin(phi)])
        length = world_half - r0
        centre = r0 * u + np.linspace(0.0, length, int(length / 0.5) + 1)[:, None] * u
        road = Road(centre, n, w, v, park_range=(8.0, length - 5.0))
        roads.append(road)
        outbound.append(_add_lanes(lanes, _side_lanes(road, forward=True)))
        inbound.append(_add_lanes(lanes, _side_lanes(road, forward=False, stop_group=a)))

    # 3) Connectors inside the intersection: straight from every lane, left from the leftmost, right from
    #    the rightmost. The kind of movement follows from the angle between arriving and leaving directions.
    for a in range(n_arms):
        for b in range(n_arms):
            if a == b:
                continue
            rel = float(wrap_angle_np_complex(angles[b] - (angles[a] + np.pi)))
            kind = "straight" if abs(rel) < np.deg2rad(30) else ("left" if rel > 0 else "right")
            ins, outs = inbound[a], outbound[b]
            if kind == "straight":
                pairs = list(zip(ins, outs))
            elif kind == "left":
                pairs = [(ins[0], outs[0])]
            else:
                pairs = [(ins[-1], outs[-1])]
            for i, j in pairs:
                src, dst = lanes[i], lanes[j]
                h0, h3 = vertex_headings(src.points)[-1], vertex_headings(dst.points)[0]
                pts = resample(bezier(src.points[-1], h0, dst.points[0], h3))
                limit = min(src.speed_limit, dst.speed_limit)
                limit = min(limit, float(np.sqrt(TURN_LATERAL_ACC / max(max_curvature(pts), 1e-6))))
                lanes.append(Lane(pts, min(src.width, dst.width), limit, (BOUNDARY_NONE, BOUNDARY_NONE),
                                  intersection=True, turn=kind, successors=[j]))
                src.successors.append(len(lanes) - 1)
    assert all(lanes[i].successors for arm in inbound for i in arm), "an inbound lane leads nowhere"
    layout = "four_way" if n_arms == 4 else "t_junction"
    return RoadNetwork(layout, lanes, roads, np.zeros((0, 6)), n_arms, "junction")


def _single_road(rng: np.random.Generator, world_half: float, curved: bool) -> RoadNetwork:
    """A straight road, or straight - arc - straight, through the origin, split in the middle."""
    n, w, v = _sample_road_params(rng)
    total, step = 2.0 * world_half, 0.25
    s = np.arange(0.0, total + step / 2, step)
    if curved:
        # 1) Heading grows linearly along the arc (constant curvature), constant on the straight parts.
        radius = rng.uniform(35.0, 90.0)
        turn = np.deg2rad(rng.uniform(50.0, 110.0)) * rng.choice([-1.0, 1.0])
        arc = radius * abs(turn)
        a = (total - arc) / 2
        heading = np.clip((s - a) / arc, 0.0, 1.0) * turn
    else:
        heading, turn = np.zeros_like(s), 0.0
    # 2) Integrate the heading into a polyline and put its middle (the arc's middle) at the origin.
    d = np.stack([libm.cos(heading), libm.sin(heading)], axis=1) * step
    centre = np.concatenate([[[0.0, 0.0]], np.cumsum(d[:-1], axis=0)])
    mid = len(centre) // 2
    centre = centre - centre[mid]
    # 3) Each direction's lanes in two halves, joined at the middle (a pedestrian crossing half the time).
    crossing = bool(rng.random() < 0.5)
    first, second = centre[: mid + 1], centre[mid:]
    halves = [Road(first, n, w, v, (5.0, total / 2 - 16.0)), Road(second, n, w, v, (16.0, total / 2 - 5.0))]
    stop = 0 if crossing else -1
    fwd, bwd = _offset_lines(centre, n, w, True), _offset_lines(centre, n, w, False)   # whole road, then split
    back_mid = len(centre) - 1 - mid                    # the middle vertex, counted in backward direction
    lanes: list[Lane] = []
    f1 = _add_lanes(lanes, _make_lanes([p[: mid + 1] for p in fwd], halves[0], stop))
    f2 = _add_lanes(lanes, _make_lanes([p[mid:] for p in fwd], halves[1]))
    b1 = _add_lanes(lanes, _make_lanes([p[: back_mid + 1] for p in bwd], halves[1], stop))
    b2 = _add_lanes(lanes, _make_lanes([p[back_mid:] for p in bwd], halves[0]))
    for i, j in list(zip(f1, f2)) + list(zip(b1, b2)):
        lanes[i].successors.append(j)
    # 4) Most roads get a one-way side street at the split, leaving to the right of one direction (on the
    #    outside of a curve), so the rightmost lane of that direction branches: straight on, or turn right.
    if rng.random() < 0.6:
        forward = (turn > 0) if curved else bool(rng.random() < 0.5)
        src = lanes[(f1 if forward else b1)[-1]]
        p0, h0 = src.points[-1], vertex_headings(src.points)[-1]
        radius = rng.uniform(12.0, 16.0)
        h3 = h0 - np.pi / 2 + np.deg2rad(rng.uniform(-15.0, 15.0))
        p3 = p0 + radius * np.array([libm.cos(h0), libm.sin(h0)]) + radius * np.array([libm.sin(h0), -libm.cos(h0)])
        stub = resample(p3 + np.linspace(0.0, 110.0, 111)[:, None] * np.array([libm.cos(h3), libm.sin(h3)]))
        lanes.append(Lane(stub, w, SPEED_LIMITS[0], (BOUNDARY_CURB, BOUNDARY_CURB)))
        turn_pts = resample(bezier(p0, h0, p3, h3))
        limit = min(v, float(np.sqrt(TURN_LATERAL_ACC / max(max_curvature(turn_pts), 1e-6))))
        lanes.append(Lane(turn_pts, w, limit, (BOUNDARY_NONE, BOUNDARY_NONE), intersection=True, turn="right",
                          successors=[len(lanes) - 1]))
        src.successors.append(len(lanes) - 1)
    return RoadNetwork("curved" if curved else "straight", lanes, halves, np.zeros((0, 6)),
                       1 if crossing else 0, "crossing" if crossing else "none")


def _add_structures(rng: np.random.Generator, net: RoadNetwork, count: int, world_half: float) -> None:
    """Place up to `count` buildings / walls beside the roads by rejection sampling (see module docstring)."""
    lane_pts = np.concatenate([lane.points for lane in net.lanes])                  # (S, 2)
    lane_half = np.concatenate([np.full(len(lane.points), lane.width / 2) for lane in net.lanes])
    clearance = lane_half + PARKING_STRIP + SIDEWALK                                 # (S,)
    s_roads = [arc_length(r.centre) for r in net.roads]
    h_roads = [vertex_headings(r.centre) for r in net.roads]
    lengths = np.array([s[-1] for s in s_roads])
    placed: list[np.ndarray] = []
    for _ in range(6 * count):
        if len(placed) == count:
            break
        # 1) A candidate: road, position along it, side, size. A quarter of them are long low walls.
        r = int(rng.choice(len(net.roads), p=lengths / lengths.sum()))
        road, s_road = net.roads[r], s_roads[r]
        s = rng.uniform(0.0, s_road[-1])
        side = rng.choice([-1.0, 1.0])
        if rng.random() < 0.25:
            length, depth, height = rng.uniform(8.0, 30.0), 0.3, rng.uniform(1.0, 2.5)
        else:
            length, depth, height = rng.uniform(6.0, 25.0), rng.uniform(5.0, 15.0), rng.uniform(3.0, 15.0)
        setback = road.half_width + PARKING_STRIP + SIDEWALK + rng.uniform(0.3, 2.5)
        i = min(int(np.searchsorted(s_road, s)), len(s_road) - 1)
        heading = h_roads[r][i]
        normal = np.array([-libm.sin(heading), libm.cos(heading)])
        centre = road.centre[i] + side * normal * (setback + depth / 2)
        box = np.array([centre[0], centre[1], length, depth, heading, height])
        # 2) Reject it if a lane centreline comes too close, or it overlaps a structure or leaves the world.
        c, sn = libm.cos(heading), libm.sin(heading)
        rel = lane_pts - centre
        u, v = rel @ np.array([c, sn]), rel @ np.array([-sn, c])
        if np.any((np.abs(u) < length / 2 + clearance) & (np.abs(v) < depth / 2 + clearance)):
            continue
        if np.any(np.abs(centre) > world_half) or any(boxes_overlap(box, p, margin=0.5) for p in placed):
            continue
        placed.append(box)
    net.structures = np.array(placed).reshape(-1, 6)


def sample_road_network(rng: np.random.Generator, world_half: float) -> RoadNetwork:
    """Sample a layout (LAYOUTS, with LAYOUT_PROBS), its lanes, signal groups and structures (world frame)."""
    layout = LAYOUTS[int(rng.choice(len(LAYOUTS), p=LAYOUT_PROBS))]
    if layout in ("four_way", "t_junction"):
        net = _junction(rng, world_half, 4 if layout == "four_way" else 3)
    else:
        net = _single_road(rng, world_half, curved=layout == "curved")
    _add_structures(rng, net, count=int(rng.integers(20, 40)), world_half=world_half)
    return net
