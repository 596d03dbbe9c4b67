"""Bird's-eye-view (BEV) pictures of scenes and of predictions (the figures of the paper, Fig. 1 and §4).

One look everywhere: x to the right, y up, equal aspect, metres in the t = 0 ego frame. `plot_scene` draws a
whole scene; the helpers `draw_boxes`, `draw_trajectories`, `draw_lanes`, `draw_points` draw one layer each, so
later notebooks can add a model's detections and forecasts with the same style:

    ax = plot_scene(scene, predictions={"boxes": b, "scores": s, "traj": tr, "mode_probs": p})

Accepts numpy arrays or torch tensors (moved to numpy). Nothing here changes global matplotlib state.
"""
from __future__ import annotations

from typing import Any, Mapping, Sequence

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.axes import Axes
from matplotlib.collections import LineCollection, PolyCollection
from matplotlib.colors import is_color_like, to_rgba, to_rgba_array
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Rectangle

from minidetra.config import WorldConfig
from minidetra.data.schema import BOUNDARY_CURB, BOUNDARY_DASHED, BOUNDARY_SOLID

# The palette (colour-blind friendly): ground truth static / dynamic, predictions, map.
GT_STATIC = "#1b9e77"
GT_DYNAMIC = "#d95f02"
PRED = "#1f5fbf"
LANE = "#8c8c8c"
SWEEP_CMAP = "viridis"          # sweep time: dark = oldest, yellow = the last sweep (t = 0)
EGO_SIZE = (4.5, 1.9)           # drawn ego footprint (m); the ego is not a target
_BOUNDARY_STYLE = {BOUNDARY_CURB: dict(color="#404040", lw=1.2, ls="-"),
                   BOUNDARY_SOLID: dict(color="#b8860b", lw=0.9, ls="-"),
                   BOUNDARY_DASHED: dict(color="#a0a0a0", lw=0.7, ls=(0, (4, 4)))}


def _np(x: Any) -> np.ndarray:
    """numpy view of an array or a (possibly grad-carrying, GPU) torch tensor."""
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x)


def _rgba(color: Any, n: int) -> np.ndarray:
    """One colour (any matplotlib spec) or a sequence of n colours -> (n, 4) RGBA array."""
    if is_color_like(color):
        return np.tile(to_rgba(color), (n, 1))
    colors = to_rgba_array(list(color))
    if len(colors) != n:
        raise ValueError(f"expected 1 or {n} colours, got {len(colors)}")
    return colors


def box_corners_np(boxes: np.ndarray) -> np.ndarray:
    """(N, 5) boxes (x, y, l, w, theta) -> (N, 4, 2) corners, counter-clockwise from front-left."""
    boxes = _np(boxes).reshape(-1, 5)
    x, y, l, w, th = boxes.T
    local = np.stack([np.stack([l, -l, -l, l], 1) / 2, np.stack([w, w, -w, -w], 1) / 2], -1)   # (N, 4, 2)
    c, s = np.cos(th)[:, None], np.sin(th)[:, None]
    return np.stack([x[:, None] + c * local[..., 0] - s * local[..., 1],
                     y[:, None] + s * local[..., 0] + c * local[..., 1]], -1)                     # (N, 4, 2)


# ------------------------------------------------------------------------------------------------------------
# Layers
# ------------------------------------------------------------------------------------------------------------
def draw_points(ax: Axes, points: Any, *, size: float = 1.0, cmap: str = SWEEP_CMAP,
                oldest: float = WorldConfig().sweep_times[0]) -> None:
    """LiDAR points (P, 4) (x, y, z, t): colour = sweep time, older sweeps fainter.

    The colour scale is fixed from `oldest` (s, default -0.4) to 0, so the t = 0 sweep looks the same whether
    or not older sweeps are drawn.
    """
    points = _np(points)
    if len(points) == 0:
        return
    age = np.clip(1.0 - points[:, 3] / oldest, 0.0, 1.0) if oldest < 0 else np.ones(len(points))  # 0 old, 1 now
    rgba = plt.get_cmap(cmap)(0.15 + 0.85 * age)
    rgba[:, 3] = 0.2 + 0.8 * age
    ax.scatter(points[:, 0], points[:, 1], s=size, c=rgba, linewidths=0, zorder=1)


def draw_boxes(ax: Axes, boxes: Any, *, color: Any = PRED, lw: float = 1.2, alpha: float | Sequence[float] = 1.0,
               fill: bool = False, heading: bool = True, label: str | None = None, zorder: int = 4) -> None:
    """BEV boxes (N, 5) (x, y, l, w, theta) with a heading mark from the centre to the front edge.

    `color` and `alpha` may be one value or one per box (e.g. alpha = detection scores).
    """
    boxes = _np(boxes).reshape(-1, 5)
    if len(boxes) == 0:
        return
    edge = _rgba(color, len(boxes))                                                            # (N, 4)
    edge[:, 3] *= np.broadcast_to(np.asarray(alpha, float), (len(boxes),))
    face = edge.copy()
    face[:, 3] *= 0.25 if fill else 0.0
    corners = box_corners_np(boxes)                                                             # (N, 4, 2)
    ax.add_collection(PolyCollection(corners, facecolors=face, edgecolors=edge, linewidths=lw, zorder=zorder,
                                     label=label))
    if heading:
        front = corners[:, [0, 3]].mean(1)                                                      # (N, 2)
        ax.add_collection(LineCollection(np.stack([boxes[:, :2], front], 1), colors=edge, linewidths=lw,
                                         zorder=zorder))


def draw_trajectories(ax: Axes, traj: Any, probs: Any | None = None, *, valid: Any | None = None,
                      starts: Any | None = None, color: Any = PRED, lw: float = 1.2, dots: bool = True,
                      label: str | None = None, zorder: int = 3) -> None:
    """Future trajectories: (N, F, Tf, >=2) with mode probabilities `probs` (N, F), or (N, Tf, >=2).

    A line per (object, mode) with a dot at every waypoint (2 Hz). `valid` (N, [F,] Tf) hides unknown
    waypoints; `starts` (N, 2) joins each line to the object's current position. With `probs`, opacity and width
    follow the mode probability, so the likely futures stand out.
    """
    traj = _np(traj)
    if traj.ndim == 3:
        traj = traj[:, None]                                                                    # (N, 1, Tf, C)
    if traj.ndim != 4 or traj.shape[-1] < 2:
        raise ValueError(f"traj must be (N, F, Tf, >=2) or (N, Tf, >=2), got {traj.shape}")
    n, f, tf, _ = traj.shape
    if n == 0:
        return
    xy = traj[..., :2].astype(float)
    if valid is not None:
        v = _np(valid).astype(bool)
        v = np.broadcast_to(v[:, None] if v.ndim == 2 else v, (n, f, tf))
        xy = np.where(v[..., None], xy, np.nan)
    if starts is not None:
        start = np.broadcast_to(_np(starts)[:, None, None, :2], (n, f, 1, 2))
        xy = np.concatenate([start, xy], axis=2)                                                # (N, F, 1 + Tf, 2)
    strength = np.ones((n, f))                                             # (N, F) opacity factor
    if probs is not None:                                                  # relative to each object's best mode
        p = _np(probs).reshape(n, f).astype(float)
        strength = 0.25 + 0.75 * np.clip(p / np.maximum(p.max(1, keepdims=True), 1e-9), 0.0, 1.0)
    colors = np.repeat(_rgba(color, n), f, axis=0)                                            # (N * F, 4)
    colors[:, 3] *= strength.reshape(-1)
    ax.add_collection(LineCollection(list(xy.reshape(n * f, -1, 2)), colors=colors,
                                     linewidths=lw * (0.5 + 0.5 * strength.reshape(-1)), zorder=zorder, label=label))
    if dots:
        pts = xy[:, :, -tf:].reshape(n * f, tf, 2)
        ax.scatter(pts[..., 0].ravel(), pts[..., 1].ravel(), s=4, c=np.repeat(colors, tf, axis=0), linewidths=0,
                   zorder=zorder)


def draw_lanes(ax: Axes, lane_points: Any, lane_offsets: Any, *, intersection: Any | None = None,
               width: Any | None = None, boundary: Any | None = None, arrow_every: float = 12.0) -> None:
    """Lane centrelines (grey, dashed inside intersections) with driving-direction arrows, and boundaries.

    lane_points (S, 2) concatenated, lane_offsets (Ln + 1,); with `width` (Ln,) and `boundary` (Ln, 2) the
    left/right lane edges are drawn by type: curb dark, solid ochre, dashed light grey dashed, none not at all.
    """
    pts, off = _np(lane_points), _np(lane_offsets)
    lanes = [pts[off[i]:off[i + 1]] for i in range(len(off) - 1)]
    if not lanes:
        return
    inter = np.zeros(len(lanes), bool) if intersection is None else _np(intersection)
    for dashed in (False, True):
        segs = [lane for lane, d in zip(lanes, inter) if d == dashed]
        if segs:
            ax.add_collection(LineCollection(segs, colors=LANE, linewidths=0.8, alpha=0.8, zorder=0,
                                             linestyles=(0, (2, 2)) if dashed else "solid"))
    # arrows: one every `arrow_every` metres along each lane (at least one, at the middle)
    base, direction = [], []
    for lane in lanes:
        seg = np.diff(lane, axis=0)
        dist = np.concatenate([[0.0], np.cumsum(np.hypot(seg[:, 0], seg[:, 1]))])
        marks = np.arange(arrow_every / 2, dist[-1], arrow_every) if dist[-1] > arrow_every else [dist[-1] / 2]
        for m in marks:
            k = min(int(np.searchsorted(dist, m, side="right")) - 1, len(seg) - 1)
            d = seg[k] / max(np.hypot(*seg[k]), 1e-9)
            base.append(lane[k] + d * (m - dist[k]))
            direction.append(d)
    base, direction = np.array(base), np.array(direction) * 1.5
    ax.quiver(base[:, 0], base[:, 1], direction[:, 0], direction[:, 1], angles="xy", scale_units="xy", scale=1,
              color=LANE, width=0.004, headwidth=4, headlength=4, alpha=0.9, zorder=0)
    if width is None or boundary is None:
        return
    width, boundary = _np(width), _np(boundary)
    edges: dict[int, list[np.ndarray]] = {}
    for lane, w, types in zip(lanes, width, boundary):
        tangent = np.gradient(lane, axis=0)
        tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-9)
        normal = np.stack([-tangent[:, 1], tangent[:, 0]], 1)                 # points to the left of travel
        for side, sign in ((0, 1.0), (1, -1.0)):
            edges.setdefault(int(types[side]), []).append(lane + sign * w / 2 * normal)
    for kind, style in _BOUNDARY_STYLE.items():
        if edges.get(kind):
            ax.add_collection(LineCollection(edges[kind], colors=style["color"], linewidths=style["lw"],
                                             linestyles=style["ls"], zorder=0))


def draw_structures(ax: Axes, structures: Any) -> None:
    """Static structures (G, 6) (x, y, l, w, theta, height) as filled grey footprints."""
    structures = _np(structures).reshape(-1, 6)
    if len(structures):
        ax.add_collection(PolyCollection(box_corners_np(structures[:, :5]), facecolors="#d9d9d9",
                                         edgecolors="#a6a6a6", linewidths=0.6, zorder=0))


# ------------------------------------------------------------------------------------------------------------
# The whole scene
# ------------------------------------------------------------------------------------------------------------
def plot_scene(scene: Mapping[str, Any], ax: Axes | None = None, *, roi_half: float = 25.6, points: bool = True,
               lanes: bool = True, boxes: bool = True, futures: bool = True, history: bool = False,
               predictions: Mapping[str, Any] | None = None, title: str | None = None,
               center: tuple[float, float] = (0.0, 0.0), view_half: float | None = None,
               legend: bool = False) -> Axes:
    """BEV picture of one scene (a dict with the arrays of `SCENE_ARRAYS`, e.g. an item of `SceneDataset`).

    Layers: static structures, lanes (+ boundaries, arrows), LiDAR points coloured by sweep time, ground-truth
    boxes (green static, orange dynamic) with heading marks, their futures (dots at 2 Hz; only valid
    waypoints), optionally past poses (`history`), the ego vehicle and the RoI square (|x|, |y| <= roi_half).
    `predictions`: optional dict with `boxes` (N, 5) and optionally `scores` (N,), `traj` (N, F, Tf, >=2),
    `mode_probs` (N, F), drawn in blue (opacity = score). The view is `view_half` metres (default roi_half + 2)
    around `center`; `legend` adds a small key.
    """
    if ax is None:
        _, ax = plt.subplots(figsize=(6, 6))
    if "structures" in scene:
        draw_structures(ax, scene["structures"])
    if lanes:
        draw_lanes(ax, scene["lane_points"], scene["lane_offsets"], intersection=scene.get("lane_intersection"),
                   width=scene.get("lane_width"), boundary=scene.get("lane_boundary"))
    if points:
        draw_points(ax, scene["points"])
    ax.add_patch(Rectangle((-roi_half, -roi_half), 2 * roi_half, 2 * roi_half, fill=False, ls="--", lw=0.8,
                           ec="black", zorder=2))
    draw_boxes(ax, np.array([[0.0, 0.0, *EGO_SIZE, 0.0]]), color="black", fill=True, lw=0.8, zorder=5)
    gt = _np(scene["boxes"]).reshape(-1, 5)
    colors = [GT_DYNAMIC if d else GT_STATIC for d in _np(scene["dynamic"]).reshape(-1)]
    if futures and len(gt):
        draw_trajectories(ax, scene["futures"], valid=scene["future_valid"], starts=gt[:, :2], color=colors,
                          lw=1.0)
    if history and len(gt):
        past = _np(scene["history"]).reshape(len(gt), -1, 3)
        ax.scatter(past[..., 0].ravel(), past[..., 1].ravel(), s=8, marker="x", linewidths=0.8,
                   c=np.repeat(colors, past.shape[1]), zorder=4)
    if boxes:
        draw_boxes(ax, gt, color=colors, lw=1.2)
    if predictions is not None:
        scores = predictions.get("scores")
        alpha = 1.0 if scores is None else np.clip(_np(scores).reshape(-1), 0.05, 1.0)
        if "traj" in predictions:
            starts = _np(predictions["boxes"]).reshape(-1, 5)[:, :2]
            draw_trajectories(ax, predictions["traj"], predictions.get("mode_probs"), starts=starts, color=PRED,
                              lw=1.0, zorder=5)
        draw_boxes(ax, predictions["boxes"], color=PRED, alpha=alpha, lw=1.2, zorder=6)
    if legend:
        handles = [Line2D([], [], color=GT_STATIC, label="static vehicle"),
                   Line2D([], [], color=GT_DYNAMIC, marker=".", label="dynamic vehicle + future"),
                   Line2D([], [], color=LANE, lw=0.8, label="lane centreline")]
        if predictions is not None:
            handles.append(Line2D([], [], color=PRED, marker=".", label="prediction"))
        ax.legend(handles=handles, loc="upper right", fontsize=7, framealpha=0.85)
    half = roi_half + 2.0 if view_half is None else view_half
    ax.set_xlim(center[0] - half, center[0] + half)
    ax.set_ylim(center[1] - half, center[1] + half)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, forward)")
    ax.set_ylabel("y (m, left)")
    if title:
        ax.set_title(title)
    return ax


def browse_scene(scenes: Sequence[Mapping[str, Any]], index: int = 0, sweeps: int = 5, zoom: float = 1.0,
                 futures: bool = True, history: bool = False, roi_half: float = 25.6) -> Figure:
    """The notebook's scene browser: scene `index`, only the last `sweeps` LiDAR sweeps, zoomed `zoom` x.

    `scenes` is any sequence of scene dicts (a `SceneDataset`, a list). Returns the figure (not shown).
    """
    if not 0 <= index < len(scenes):
        raise IndexError(f"scene index {index} out of range for {len(scenes)} scenes")
    if sweeps < 1 or zoom <= 0:
        raise ValueError(f"need sweeps >= 1 and zoom > 0, got {sweeps} and {zoom}")
    scene = dict(scenes[index])
    pts = _np(scene["points"])
    sweep_times = np.unique(pts[:, 3])                                   # ascending: oldest ... t = 0
    keep = sweep_times[-sweeps:] if len(sweep_times) else sweep_times
    scene["points"] = pts[np.isin(pts[:, 3], keep)]
    fig, ax = plt.subplots(figsize=(6, 6))
    name = scene.get("scene_name", f"scene {index}")
    plot_scene(scene, ax, roi_half=roi_half, futures=futures, history=history, view_half=(roi_half + 2) / zoom,
               legend=True,
               title=f"{name}: {len(scene['boxes'])} vehicles, last {min(sweeps, len(sweep_times))} sweeps")
    return fig
