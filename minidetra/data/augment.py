"""Scene augmentation: rotate a whole scene about the ego, and mirror it left <-> right.

Why: the toy world's traffic mostly runs along the ego's road, so a model trained on raw scenes only learns
cars aligned with the ego's x axis. Rotating the *whole* scene (LiDAR, labels, ego motion, map) about the ego
keeps it physically consistent -- the same world seen by a sensor facing another way.

Frames and units: every array is in the t = 0 ego frame (`minidetra.data.schema`); the rotation is about its
origin (the ego's centre at t = 0), `angle` in radians counter-clockwise; positions in metres.

The subtlety: labels are complete only inside the ORIGINAL square RoI
---------------------------------------------------------------------
Targets are the vehicles whose t = 0 centre lies in |x|, |y| <= roi_half and that got >= 1 LiDAR point;
vehicles outside that square have points but no labels. The rotated RoI square (where the model looks) also
covers ground from outside the original square, where unlabelled cars could sit. `rotate_scene` therefore
1. keeps only the LiDAR points whose ORIGINAL xy lie inside the original square (the `tiny` preset's BEV grid
   covers exactly that square, so at angle 0 the model sees the same input; the `paper` preset's 40 m grid
   would lose the points beyond roi_half);
2. when the rotated square differs from the original one (angle not a multiple of pi/2), also drops the points
   of unlabelled vehicles that stick into the original square from outside (their centre is outside it and could
   rotate into the new RoI as an unlabelled car). Such a point is one that lies on no target (its box at the
   pose of the point's sweep, grown by POINT_MARGIN), on no structure, and above the ground (z > GROUND_Z);
3. rotates every position (points, boxes, history, futures, ego_past, ego_future, lane_points, structures) by
   `angle` and adds `angle` to every heading (wrapped to (-pi, pi], float32-safe);
4. keeps the targets whose rotated centre lies in the RoI square and that still have >= 1 point, filtering every
   per-object array (boxes, heights, history, futures, future_valid, dynamic, behaviour, num_points, branching,
   object_id) with the same mask.

`num_points` (our choice between recounting and keeping the count): the stored count minus the points the target
lost in step 1 (the points of its box at each sweep's pose outside the original square). The simulator knows
which ray hit which vehicle; a box test cannot reproduce that exactly (ground hits next to the tyres, range
noise), so recounting every target would change the counts even at angle 0. Subtracting changes only the
targets that straddle the original RoI border, and there the estimate is off by a few ground points at most.

Lanes and structures are rotated but not cropped: `minidetra.map.lane_graph` crops a disc around the ego, which a
rotation about the ego leaves unchanged. `future_valid` is kept as is (it says the vehicle left the mapped
square of the original frame). Invalid future waypoints stay zeros.

`reflect_scene` mirrors y -> -y (headings -> -theta). The mirror image of a lane's left neighbour is its right
neighbour, so `lane_left` / `lane_right` and the two columns of `lane_boundary` swap; the centreline point order
(driving direction) stays. Mirroring turns right-hand traffic into left-hand traffic. The RoI square is
symmetric about the x axis, so nothing is cropped.

`SceneAugment` draws a rotation angle ~ U[-pi, pi) and a reflection with p = 0.5 from a numpy Generator seeded
with the caller's seed (e.g. (train seed, step, position in batch)): same scene + same seed -> same output. With
`quarter_share` q > 0, a share q of the scenes is turned by a quarter-turn multiple (0, pi/2, pi or -pi/2, each as
likely) instead: those turns map the square RoI and the BEV grid onto themselves, so nothing is cropped, and the
model also sees what an unturned scene looks like on its grid -- roads and cars aligned with the grid's axes, and the
unlabelled cars beyond the RoI's border that a crop would remove. (With uniform angles alone the tiny checkpoint
placed boxes best on diagonal cars and worst on the evaluation split as it is: `evaluate --rotate 45` against
`--rotate 0`.)
Augment BEFORE building the lane graph (`augmented(scene, seed, augment, LaneGraphTransform(cfg))`).

Differences from the paper: DeTra's method (§3) does not describe this augmentation; it is added for the toy
world, whose traffic is far more axis-aligned than AV2 / Waymo logs.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable, Sequence

import numpy as np

from minidetra import libm
from minidetra.angles import wrap_angle
from minidetra.config import TrainConfig, WorldConfig
from minidetra.data.schema import SCENE_ARRAYS, float32_angles

POINT_MARGIN = 0.15   # m; a point this close to a box counts as on it (LiDAR range noise std is 0.02 m)
GROUND_Z = 0.05       # m; points at or below this height count as ground hits

# array -> (x column, y column, heading column or None): every position that moves with the frame
FRAME_ARRAYS: dict[str, tuple[int, int, int | None]] = {
    "points": (0, 1, None), "ego_past": (0, 1, 2), "ego_future": (0, 1, 2), "boxes": (0, 1, 4),
    "history": (0, 1, 2), "futures": (0, 1, 2), "lane_points": (0, 1, None), "structures": (0, 1, 4),
}
# the per-object arrays (leading axis N), read off the schema so that a new label array cannot be forgotten
OBJECT_ARRAYS = tuple(k for k, (_, shape, _) in SCENE_ARRAYS.items() if shape[:1] == ("N",))


def _headings32(theta: np.ndarray) -> np.ndarray:
    """float64 headings -> float32 in (-pi, pi] (the float32 cast could round a wrapped pi up past pi)."""
    return float32_angles(wrap_angle(theta))


def _in_square(xy: np.ndarray, half: float) -> np.ndarray:
    """(..., 2) positions -> (...) bool, True inside |x|, |y| <= half."""
    return np.all(np.abs(xy) <= half, axis=-1)


def _check_input(scene: dict) -> None:
    if "lane_graph" in scene:
        raise ValueError("augment the scene before building its lane graph (the graph's node poses would go "
                         "stale); apply LaneGraphTransform after the augmentation")


def _map_frame(scene: dict, matrix: np.ndarray, heading: Callable[[np.ndarray], np.ndarray]) -> dict:
    """A copy of `scene` with xy -> matrix @ xy and theta -> heading(theta) in every FRAME_ARRAYS entry.

    matrix: (2, 2) rotation or reflection; heading: float64 angles -> float64 angles (wrapped afterwards).
    Computed in float64, stored back in the arrays' own dtype. Invalid future waypoints stay zeros.
    """
    out = dict(scene)
    for key, (cx, cy, ch) in FRAME_ARRAYS.items():
        arr = np.asarray(scene[key])
        new = arr.copy()
        xy = arr[..., [cx, cy]].astype(np.float64) @ matrix.T                 # (..., 2)
        new[..., cx], new[..., cy] = xy[..., 0], xy[..., 1]
        if ch is not None:
            new[..., ch] = _headings32(heading(arr[..., ch].astype(np.float64)))
        out[key] = new
    out["futures"] = np.where(scene["future_valid"][..., None], out["futures"], 0).astype(scene["futures"].dtype)
    return out


def _points_on_targets(scene: dict, sweep_dt: float, margin: float = POINT_MARGIN) -> np.ndarray:
    """(N, P) bool: point p lies in target n's box (grown by `margin` m) at the pose of p's sweep.

    A point of sweep time t (s, <= 0) belongs to history index H - 1 + round(t / sweep_dt); the box size is the
    t = 0 box's (l, w). Heights are ignored.
    """
    pts, hist, boxes = scene["points"].astype(np.float64), scene["history"], scene["boxes"]
    H = hist.shape[1]
    sweep = np.clip(H - 1 + np.rint(pts[:, 3] / sweep_dt).astype(np.int64), 0, H - 1)   # (P,)
    pose = hist[:, sweep].astype(np.float64)                                   # (N, P, 3)
    dx, dy = pts[None, :, 0] - pose[..., 0], pts[None, :, 1] - pose[..., 1]    # (N, P)
    heading = hist[..., 2].astype(np.float64)                                  # (N, H): one angle per sweep
    c, s = libm.cos(heading)[:, sweep], libm.sin(heading)[:, sweep]             # (N, P)
    along, across = c * dx + s * dy, -s * dx + c * dy                          # box frame (N, P)
    return ((np.abs(along) <= 0.5 * boxes[:, 2:3] + margin)
            & (np.abs(across) <= 0.5 * boxes[:, 3:4] + margin))


def _points_on_structures(scene: dict, margin: float = POINT_MARGIN) -> np.ndarray:
    """(P,) bool: the point lies in the footprint of a static structure (grown by `margin` m)."""
    xy, g = scene["points"][:, :2].astype(np.float64), scene["structures"].astype(np.float64)
    dx, dy = xy[None, :, 0] - g[:, 0:1], xy[None, :, 1] - g[:, 1:2]           # (G, P)
    c, s = libm.cos(g[:, 4:5]), libm.sin(g[:, 4:5])
    inside = ((np.abs(c * dx + s * dy) <= 0.5 * g[:, 2:3] + margin)
              & (np.abs(-s * dx + c * dy) <= 0.5 * g[:, 3:4] + margin))               # (G, P)
    return inside.any(axis=0)


def _kept_points(scene: dict, angle: float, roi_half: float, sweep_dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Steps 1-2 of the module docstring: (P,) bool points to keep, and (N,) int points each target loses."""
    inside = _in_square(scene["points"][:, :2], roi_half)                     # (P,) original frame
    on_target = _points_on_targets(scene, sweep_dt)                            # (N, P)
    lost = (on_target & ~inside).sum(axis=1)                                  # (N,)
    quarter = math.remainder(angle, 0.5 * math.pi)
    if abs(quarter) > 1e-9:                           # the rotated RoI reaches outside the original one
        unlabelled = ((scene["points"][:, 2] > GROUND_Z) & ~on_target.any(axis=0)
                      & ~_points_on_structures(scene))
        inside &= ~unlabelled
    return inside, lost


def _select_objects(scene: dict, keep: np.ndarray) -> dict:
    """A copy of `scene` with every per-object array (OBJECT_ARRAYS) cut to the objects where keep (N,) is True."""
    return {**scene, **{k: scene[k][keep] for k in OBJECT_ARRAYS}}


def rotate_scene(scene: dict, angle: float, roi_half: float, sweep_dt: float = WorldConfig.sweep_dt) -> dict:
    """Rotate a whole scene by `angle` (rad, CCW) about the ego (origin of the t = 0 frame); see the module docs.

    scene: a scene dict (`minidetra.data.schema`, may carry extra keys such as `scene_name`, not `lane_graph`);
    roi_half: half-size (m) of the square label RoI (`WorldConfig.roi_half` of the data); sweep_dt: seconds
    between LiDAR sweeps. Returns a new dict (the input is not modified) with the same keys and dtypes: points
    cropped to the original RoI (and freed of unlabelled vehicles unless angle is a multiple of pi/2), everything
    rotated, targets cut to those with their centre inside the RoI and >= 1 point left.
    """
    _check_input(scene)
    keep_points, lost = _kept_points(scene, angle, roi_half, sweep_dt)
    num_points = np.maximum(scene["num_points"] - lost, 0).astype(scene["num_points"].dtype)     # (N,)
    cropped = {**scene, "points": scene["points"][keep_points], "num_points": num_points}
    c, s = math.cos(angle), math.sin(angle)
    out = _map_frame(cropped, np.array([[c, -s], [s, c]]), lambda theta: theta + angle)
    keep = _in_square(out["boxes"][:, :2], roi_half) & (out["num_points"] >= 1)                  # (N,)
    return _select_objects(out, keep)


def reflect_scene(scene: dict) -> dict:
    """Mirror a scene about the ego's x axis: y -> -y, headings -> -theta (right-hand -> left-hand traffic).

    Swaps `lane_left` / `lane_right` and the left/right columns of `lane_boundary`; keeps the centreline point
    order, every label and every point (the RoI square is symmetric). Returns a new dict, same keys and dtypes.
    """
    _check_input(scene)
    out = _map_frame(scene, np.diag([1.0, -1.0]), lambda theta: -theta)
    out["lane_left"], out["lane_right"] = scene["lane_right"].copy(), scene["lane_left"].copy()
    out["lane_boundary"] = np.ascontiguousarray(scene["lane_boundary"][:, ::-1])
    return out


@dataclass(frozen=True)
class SceneAugment:
    """Random rotation about the ego (+ optional mirror) of a scene, reproducible from a seed.

    `augment(scene, seed)` with seed an int or a sequence of ints, e.g. (train_seed, step, position_in_batch):
    same scene + same seed -> identical arrays. Reflection (if drawn) is applied first, then the rotation.
    """
    roi_half: float                   # half-size of the square label RoI (m); WorldConfig.roi_half of the data
    rotate: bool = True               # draw angle ~ U[-pi, pi)
    reflect: bool = True              # mirror y -> -y with probability 0.5
    sweep_dt: float = WorldConfig.sweep_dt   # seconds between LiDAR sweeps (matches points to history poses)
    quarter_share: float = 0.0        # share of the rotated scenes turned by 0, pi/2, pi or -pi/2 instead

    def __post_init__(self) -> None:
        if not 0.0 <= self.quarter_share <= 1.0:
            raise ValueError(f"SceneAugment: quarter_share must lie in [0, 1], got {self.quarter_share}")

    @classmethod
    def for_world(cls, world: WorldConfig, rotate: bool = True, reflect: bool = True,
                  quarter_share: float = 0.0) -> "SceneAugment":
        """The augmentation for data generated with `world` (e.g. `SceneDataset.world`)."""
        return cls(roi_half=world.roi_half, rotate=rotate, reflect=reflect, sweep_dt=world.sweep_dt,
                   quarter_share=quarter_share)

    @classmethod
    def for_training(cls, world: WorldConfig, train: TrainConfig) -> "SceneAugment":
        """The augmentation a `TrainConfig` asks for (augment_rotate, augment_reflect, augment_quarter)."""
        return cls.for_world(world, rotate=train.augment_rotate, reflect=train.augment_reflect,
                             quarter_share=train.augment_quarter)

    def draw(self, seed: int | Sequence[int]) -> tuple[float, bool]:
        """(angle in rad, mirror?) for `seed`. Both are always drawn, so the angle does not depend on `reflect`;
        the quarter-turn choice is drawn after them, so quarter_share = 0 leaves both as they were."""
        rng = np.random.default_rng(seed)
        angle, mirror = float(rng.uniform(-math.pi, math.pi)), bool(rng.random() < 0.5)
        if self.quarter_share > 0 and rng.random() < self.quarter_share:
            angle = 0.5 * math.pi * int(rng.integers(-1, 3))                  # -pi/2, 0, pi/2, pi: exact multiples
        return (angle if self.rotate else 0.0), (mirror and self.reflect)

    def __call__(self, scene: dict, seed: int | Sequence[int]) -> dict:
        angle, mirror = self.draw(seed)
        if mirror:
            scene = reflect_scene(scene)
        if self.rotate:
            scene = rotate_scene(scene, angle, self.roi_half, self.sweep_dt)
        return scene


def augmented(scene: dict, seed: int | Sequence[int], augment: SceneAugment,
              lane_graph_transform: Callable[[dict], dict] | None = None) -> dict:
    """Augment `scene` with `seed`, then (optionally) build its lane graph, e.g. with `LaneGraphTransform(cfg)`."""
    out = augment(scene, seed)
    return out if lane_graph_transform is None else lane_graph_transform(out)
