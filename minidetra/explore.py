"""Looking at a trained DeTra block by block: BEV pictures of each refinement block's output (paper §4, Fig. 5
"Visualizing DeTra's self improvement over refinement blocks") and the explorer of notebook 10.

The predictions are those of `minidetra.evaluate.predict_split`: predictions[i][s] is block i's prediction dict
of scene s (boxes (N, 5), scores (N,), traj (N, F, Tf, 3), mode_probs (N, F); ego frame at t = 0, metres).
Only detections with a score of at least `min_score` are drawn (the model keeps N = 16 queries per scene, most
of them near-duplicates with low scores).
"""
from __future__ import annotations

from typing import Any, Mapping, Sequence

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from minidetra.viz import plot_scene

ALL_MODES = -1      # `mode` value that draws every mode (line width = probability, as `draw_trajectories` does)


def select_prediction(pred: Mapping[str, Any], mode: int = ALL_MODES, min_score: float = 0.3) -> dict[str, np.ndarray]:
    """One scene's prediction reduced to what a picture shows.

    Args:
        pred: a prediction dict (see the module docstring).
        mode: ALL_MODES, or a mode index in [0, F): keep only that mode (with probability 1 for drawing).
        min_score: drop detections scoring below it.
    Returns:
        {"boxes" (n, 5), "scores" (n,), "traj" (n, F' , Tf, 3), "mode_probs" (n, F')} with F' = F or 1.
    """
    boxes, scores = np.asarray(pred["boxes"]), np.asarray(pred["scores"])
    traj, probs = np.asarray(pred["traj"]), np.asarray(pred["mode_probs"])
    f = probs.shape[1]
    if mode != ALL_MODES and not 0 <= mode < f:
        raise ValueError(f"mode must be {ALL_MODES} (all) or in [0, {f}), got {mode}")
    keep = scores >= min_score
    out = {"boxes": boxes[keep], "scores": scores[keep], "traj": traj[keep], "mode_probs": probs[keep]}
    if mode != ALL_MODES:
        out["traj"] = out["traj"][:, mode:mode + 1]                           # (n, 1, Tf, 3)
        out["mode_probs"] = np.ones((int(keep.sum()), 1))                     # (n, 1)
    return out


def plot_block(scene: Mapping[str, Any], pred: Mapping[str, Any], ax: Axes | None = None, *, mode: int = ALL_MODES,
               min_score: float = 0.3, title: str | None = None, roi_half: float = 25.6,
               view_half: float | None = None, center: tuple[float, float] = (0.0, 0.0)) -> Axes:
    """One scene with one block's predictions (blue) over the ground truth (green static, orange dynamic)."""
    shown = select_prediction(pred, mode, min_score)
    return plot_scene(scene, ax, roi_half=roi_half, predictions=shown, title=title, view_half=view_half,
                      center=center)


def plot_blocks(scene: Mapping[str, Any], per_block: Sequence[Mapping[str, Any]], *, mode: int = ALL_MODES,
                min_score: float = 0.3, size: float = 3.6, **kwargs: Any) -> Figure:
    """A row of pictures, one per block i = 0 ... B, of the same scene (paper Fig. 5)."""
    fig, axes = plt.subplots(1, len(per_block), figsize=(size * len(per_block), size), squeeze=False)
    for i, (ax, pred) in enumerate(zip(axes[0], per_block)):
        n = int((np.asarray(pred["scores"]) >= min_score).sum())
        plot_block(scene, pred, ax, mode=mode, min_score=min_score, title=f"i = {i}: {n} detections", **kwargs)
        if i:
            ax.set_ylabel("")
    fig.tight_layout()
    return fig


def explore(scenes: Sequence[Mapping[str, Any]], predictions: Sequence[Sequence[Mapping[str, Any]]],
            scene: int = 0, block: int = -1, mode: int = ALL_MODES, min_score: float = 0.3) -> Figure:
    """The explorer of notebook 10: scene index x block (0 ... B; -1 = the last) x mode (-1 = all modes).

    Returns the figure (not shown). Raises IndexError for a scene or block out of range.
    """
    if not 0 <= scene < len(scenes):
        raise IndexError(f"scene index {scene} out of range for {len(scenes)} scenes")
    blocks = len(predictions)
    if not -blocks <= block < blocks:
        raise IndexError(f"block {block} out of range for {blocks} blocks (0 ... {blocks - 1})")
    block = block % blocks
    fig, ax = plt.subplots(figsize=(5.5, 5.5))
    what = "all modes" if mode == ALL_MODES else f"mode {mode}"
    plot_block(scenes[scene], predictions[block][scene], ax, mode=mode, min_score=min_score,
               title=f"scene {scene}, block i = {block}, {what}")
    return fig
