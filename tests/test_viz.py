"""BEV pictures: headless runs on empty and full scenes, geometry against shapely, the browser's slider extremes."""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402
from matplotlib.collections import LineCollection, PathCollection, PolyCollection  # noqa: E402
from matplotlib.quiver import Quiver  # noqa: E402
from shapely.affinity import rotate, translate  # noqa: E402
from shapely.geometry import Polygon, box  # noqa: E402

from minidetra.data import SceneDataset, handmade_scene  # noqa: E402
from minidetra.viz import (box_corners_np, browse_scene, draw_boxes, draw_points, draw_trajectories,  # noqa: E402
                           plot_scene)

DATA_TINY = Path(__file__).resolve().parents[1] / "data_tiny"


@pytest.fixture(autouse=True)
def _close_figures():
    yield
    plt.close("all")


def test_box_corners_agree_with_shapely() -> None:
    rng = np.random.default_rng(0)
    boxes = np.column_stack([rng.uniform(-20, 20, (6, 2)), rng.uniform(1, 6, (6, 2)), rng.uniform(-np.pi, np.pi, 6)])
    for b, corners in zip(boxes, box_corners_np(boxes)):
        x, y, l, w, th = b
        ref = translate(rotate(box(-l / 2, -w / 2, l / 2, w / 2), th, origin=(0, 0), use_radians=True), x, y)
        ours = Polygon(corners)
        assert ours.is_valid and abs(ours.area - l * w) < 1e-9
        assert ours.symmetric_difference(ref).area < 1e-9
        front = corners[[0, 3]].mean(0)                                # heading mark ends at the front edge
        np.testing.assert_allclose(front, [x + l / 2 * np.cos(th), y + l / 2 * np.sin(th)], atol=1e-9)


@pytest.mark.parametrize("num_objects", [0, 1, 8])
def test_plot_scene_headless(num_objects: int) -> None:
    scene = handmade_scene(num_objects)
    ax = plot_scene(scene, history=True, title="t")
    assert ax.get_aspect() == 1.0                                      # equal aspect
    assert ax.get_xlim() == (-27.6, 27.6) and ax.get_ylim() == (-27.6, 27.6)   # x right, y up
    ax.figure.canvas.draw()
    polys = [c for c in ax.collections if isinstance(c, PolyCollection) and not isinstance(c, Quiver)]
    # structures + ego + one collection of ground-truth boxes when there are any
    assert sum(len(c.get_paths()) for c in polys) == 1 + 1 + num_objects


def test_plot_scene_with_predictions_numpy_and_torch() -> None:
    scene = handmade_scene(3)
    rng = np.random.default_rng(1)
    traj = scene["futures"][:, None, :, :2] + rng.normal(0, 1, (3, 6, 10, 2))
    pred = {"boxes": scene["boxes"] + 0.5, "scores": np.array([0.9, 0.5, 0.1]), "traj": traj,
            "mode_probs": rng.dirichlet(np.ones(6), 3)}
    for p in (pred, {k: torch.tensor(v, requires_grad=v.dtype == np.float64) for k, v in pred.items()}):
        ax = plot_scene(scene, predictions=p, futures=False)
        lines = [c for c in ax.collections if isinstance(c, LineCollection) and len(c.get_segments()) == 18]
        assert len(lines) == 1                                         # 3 objects x 6 modes
        ax.figure.canvas.draw()
    plot_scene(scene, predictions={"boxes": scene["boxes"][:0]})       # no detections at all


def test_draw_trajectories_shapes_masks_and_probabilities() -> None:
    _, ax = plt.subplots()
    traj = np.cumsum(np.ones((2, 3, 10, 3)), axis=2)                  # (N, F, Tf, 3)
    probs = np.array([[0.7, 0.2, 0.1], [0.1, 0.1, 0.8]])
    draw_trajectories(ax, traj, probs, starts=np.zeros((2, 2)))
    lines = ax.collections[-2]
    assert len(lines.get_segments()) == 6 and len(lines.get_segments()[0]) == 11   # start + 10 waypoints
    alpha = lines.get_colors()[:, 3].reshape(2, 3)
    assert alpha[0, 0] == alpha[1, 2] == 1.0                           # the likeliest mode is opaque
    assert np.all(np.argsort(alpha, 1) == np.argsort(probs, 1))        # fainter for less likely modes
    valid = np.ones((2, 10), bool)
    valid[1, 4:] = False
    draw_trajectories(ax, traj[:, 0], valid=valid)                     # (N, Tf, 3) with a mask
    seg = ax.collections[-2].get_segments()
    assert np.isnan(seg[1][4:]).all() and not np.isnan(seg[0]).any()
    with pytest.raises(ValueError):
        draw_trajectories(ax, np.zeros((2, 3)))


def test_points_older_sweeps_are_fainter() -> None:
    _, ax = plt.subplots()
    points = handmade_scene(2)["points"]
    draw_points(ax, points)
    alpha = ax.collections[-1].get_facecolors()[:, 3]
    t = points[:, 3]
    assert np.all(np.diff(alpha[np.argsort(t, kind="stable")]) >= 0)
    assert alpha[t == t.min()].max() < alpha[t == 0].min()


def test_draw_boxes_per_box_colours_and_alpha() -> None:
    _, ax = plt.subplots()
    boxes = handmade_scene(3)["boxes"]
    draw_boxes(ax, boxes, color=["red", "green", "blue"], alpha=[1.0, 0.5, 0.2])
    edges = ax.collections[-2].get_edgecolors()
    np.testing.assert_allclose(edges[:, 3], [1.0, 0.5, 0.2])
    np.testing.assert_allclose(edges[2, :3], [0, 0, 1])
    with pytest.raises(ValueError):
        draw_boxes(ax, boxes, color=["red", "green"])


def _points_drawn(fig: plt.Figure) -> int:
    ax = fig.axes[0]
    return sum(len(c.get_offsets()) for c in ax.collections if isinstance(c, PathCollection)
               and len(c.get_offsets()) and c.get_zorder() == 1)


def test_browser_slider_extremes_on_handmade_scenes() -> None:
    scenes = [handmade_scene(0), handmade_scene(8)]
    for index in (0, 1):
        for sweeps in (1, 5):
            for zoom in (1.0, 4.0):
                fig = browse_scene(scenes, index, sweeps=sweeps, zoom=zoom, futures=True, history=True)
                t = scenes[index]["points"][:, 3]
                assert _points_drawn(fig) == int(np.sum(t >= np.unique(t)[-sweeps]))
                assert fig.axes[0].get_xlim()[1] == pytest.approx(27.6 / zoom)
                fig.canvas.draw()
                plt.close(fig)
    with pytest.raises(IndexError):
        browse_scene(scenes, 2)


def test_browser_slider_extremes_on_data_tiny() -> None:
    ds = SceneDataset(DATA_TINY, "val")
    for index, sweeps, zoom in ((0, 1, 1.0), (len(ds) - 1, 5, 4.0)):
        fig = browse_scene(ds, index, sweeps=sweeps, zoom=zoom, history=True)
        fig.canvas.draw()
        plt.close(fig)
