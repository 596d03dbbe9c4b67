"""Checks of the exercises of notebook 07, the pose update and the refinement loop (paper §3.2, "Pose update").

Each `check_exercise_<n>` compares the learner's function with an independent computation: minidetra's own
`headings_from_waypoints` around the learner's threshold (exercise 1), the exact chord direction of a circle and a
plain loop (exercise 2), the poses that `DeTra.forward` returns (exercise 3). A check that fails raises
AssertionError with what was expected, what came, and a hint; it never prints the answer.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Callable

import numpy as np
import torch

from minidetra.angles import wrap_angle
from minidetra.config import ModelConfig
from minidetra.exercises.nb00 import attempt, describe
from minidetra.model.detra import DeTra
from minidetra.model.pose_update import HEADING_MIN_DISP, headings_from_waypoints

DT = 0.5              # seconds between waypoints (the notebook's paths)


def _parked(seed: int, jitter: float, theta0: float = 2.0, steps: int = 10) -> tuple[np.ndarray, float, np.ndarray]:
    """A parked car: xy0 = 0, heading theta0, waypoints jittering by `jitter` metres (the notebook's seed 0, 3 cm)."""
    return np.zeros(2), theta0, np.random.default_rng(seed).normal(0, jitter, (steps, 2))


def _keeps_heading(xy0: np.ndarray, theta0: float, waypoints: np.ndarray, min_disp: float) -> bool:
    """Whether minidetra's headings stay at theta0 at every step for this threshold."""
    out = headings_from_waypoints(torch.tensor(xy0), torch.tensor(theta0, dtype=torch.float64),
                                  torch.tensor(waypoints), min_disp=min_disp)
    return bool((wrap_angle(out - theta0).abs() < 1e-12).all())


def check_exercise_1(smallest_min_disp: Callable) -> None:
    """Exercise 1: the smallest `min_disp` that stops a parked car's heading from spinning.

    smallest_min_disp(xy0 (2,), theta0, waypoints (Tf, 2)) -> m* in metres, such that every min_disp above m*
    keeps theta0 at every step and one just below it does not. Checked with minidetra's `headings_from_waypoints`
    at m* (1 + 1e-5) and m* (1 - 1e-5), on the notebook's parked path and on three more.
    """
    for seed, jitter in ((0, 0.03), (1, 0.03), (2, 0.01), (3, 0.1)):
        xy0, theta0, waypoints = _parked(seed, jitter)
        got = attempt(1, smallest_min_disp, xy0, theta0, waypoints)
        assert np.ndim(got) == 0 and np.isfinite(float(got)) and float(got) > 0, \
            f"exercise 1: expected one positive number of metres, got {got!r}"
        got = float(got)
        case = f"parked path (seed {seed}, {100 * jitter:g} cm jitter)"
        assert _keeps_heading(xy0, theta0, waypoints, got * (1 + 1e-5)), \
            f"exercise 1, {case}: with min_disp = {got:.4f} m the heading still spins, so the smallest value is " \
            f"larger. Hint: a step keeps the heading when its displacement is shorter than min_disp; which " \
            f"displacement does headings_from_waypoints compare (central differences, backward at the last step)?"
        assert not _keeps_heading(xy0, theta0, waypoints, got * (1 - 1e-5)), \
            f"exercise 1, {case}: {got:.4f} m is more than needed: a slightly smaller min_disp also keeps the " \
            f"heading. Hint: the answer is set by the largest displacement the rule compares"
    print("exercise 1 passes: below your threshold the parked car's heading spins, above it it stays put")


def _backward_reference(xy0: np.ndarray, theta0: float, waypoints: np.ndarray, min_disp: float) -> np.ndarray:
    """Backward differences p_s - p_(s-1) at every step, the previous heading kept below min_disp (a plain loop)."""
    path = np.vstack([xy0, waypoints])
    out, current = [], math.atan2(math.sin(theta0), math.cos(theta0))
    for s in range(1, len(path)):
        d = path[s] - path[s - 1]
        if math.hypot(*d) >= min_disp:
            current = math.atan2(d[1], d[0])
        out.append(current)
    return np.array(out)


def check_exercise_2(headings_backward: Callable) -> None:
    """Exercise 2: headings from backward differences.

    headings_backward(xy0 (2,), theta0, waypoints (Tf, 2), min_disp) -> (Tf,) radians. Checked on the notebook's
    circle against the exact direction of each chord (the tangent half a step back: omega (s - 1/2) dt), on a
    straight path, a parked one and a stop-and-go one against a plain loop.
    """
    t = np.arange(1, 11) * DT
    omega, radius = 0.4, 15.0
    circle = (np.array([0.0, -radius]), 0.0, np.stack([radius * np.sin(omega * t), -radius * np.cos(omega * t)], 1))
    got = attempt(2, headings_backward, *circle, HEADING_MIN_DISP)
    got = np.asarray(got, dtype=np.float64)
    assert got.shape == (10,), f"exercise 2: expected 10 headings (Tf,), got shape {got.shape}"
    tangent = omega * t
    if np.allclose(got[:-1], tangent[:-1], atol=1e-6):
        raise AssertionError("exercise 2: on the circle your headings are the exact tangents (but maybe the last) "
                             "-- that is what the central difference gives. Hint: use p_s - p_(s-1) at every step")
    chord = omega * (t - DT / 2)                                            # the chord p_(s-1) -> p_s
    assert np.allclose(got, chord, atol=1e-6), \
        f"exercise 2: on the circle the headings differ from the direction of p_s - p_(s-1) by up to " \
        f"{np.abs(wrap_angle(torch.tensor(got - chord))).max():.3f} rad. Hint: atan2(dy, dx) of p_s - p_(s-1), " \
        f"with p_0 = xy0"
    rng = np.random.default_rng(4)
    stop_and_go = np.cumsum(np.r_[[[1.0, 0.5]] * 3, rng.normal(0, 0.02, (4, 2)), [[0.0, 1.2]] * 3], 0)
    for name, (xy0, theta0, wp) in {"straight": (np.zeros(2), 0.3, np.outer(t, [6.0, -2.0])),
                                    "parked": _parked(0, 0.03),
                                    "stop and go": (np.zeros(2), -1.0, stop_and_go)}.items():
        got = np.asarray(attempt(2, headings_backward, xy0, theta0, wp, HEADING_MIN_DISP), dtype=np.float64)
        ref = _backward_reference(xy0, theta0, wp, HEADING_MIN_DISP)
        assert got.shape == ref.shape and np.allclose(wrap_angle(torch.tensor(got - ref)).numpy(), 0, atol=1e-6), \
            f"exercise 2, {name} path: expected headings {np.round(ref, 3)} from the rule, got {np.round(got, 3)}. " \
            f"Hint: below min_disp keep the previous heading (theta0 before the first moving step)"
    print(f"exercise 2 passes: backward differences lag the circle's tangent by omega dt / 2 = "
          f"{omega * DT / 2:.2f} rad at every step")


def _pose_volume(entry: dict, num_modes: int) -> torch.Tensor:
    """The pose volume (B, N, F, T, 3) of one entry of outputs["blocks"]: its boxes' (x, y, theta) at t = 0, then
    its waypoints."""
    present = entry["boxes"][..., [0, 1, 4]][:, :, None, None].expand(-1, -1, num_modes, 1, 3)
    return torch.cat([present, entry["traj"]], dim=3)


def check_exercise_3(block_input_poses: Callable, cfg: ModelConfig, batch: dict) -> None:
    """Exercise 3: the poses that every block receives, with and without refinement.

    block_input_poses(model, batch) -> a list of B tensors (B_scenes, N, F, T, 3): the poses argument of each
    block's forward, recorded with forward pre-hooks (and the hooks removed again). Checked on untrained models
    (seed 0): with refine=False every block gets P^(0); with refine=True block i + 1 gets P^(i), the output of
    block i (both read from outputs["blocks"]).
    """
    for refine in (False, True):
        torch.manual_seed(0)
        model = DeTra(dataclasses.replace(cfg, refine=refine)).eval()
        with torch.no_grad():
            blocks = model(batch)["blocks"]
        with torch.no_grad():
            got = attempt(3, block_input_poses, model, batch)
        left = [i for i, blk in enumerate(model.blocks) if blk._forward_pre_hooks]
        assert not left, f"exercise 3: blocks {left} still carry a forward pre-hook after your function returns. " \
                         f"Hint: keep the handles of register_forward_pre_hook and call .remove() on each"
        assert isinstance(got, (list, tuple)) and len(got) == len(model.blocks), \
            f"exercise 3: expected a list of {len(model.blocks)} pose tensors (one per block), got " \
            f"{len(got) if isinstance(got, (list, tuple)) else type(got).__name__}"
        for i, poses in enumerate(got):
            source = 0 if not refine else i
            ref = _pose_volume(blocks[source], cfg.num_modes)
            name = f"refine={refine}, block {i + 1}"
            assert isinstance(poses, torch.Tensor) and poses.shape == ref.shape, \
                f"exercise 3 ({name}): expected poses of shape {tuple(ref.shape)} (B, N, F, T, 3), got " \
                f"{describe(poses)}"
            if not torch.allclose(poses, ref, atol=1e-5):
                hint = ("did you record the block's outputs? A pre-hook sees the arguments: (Q, poses, det, ...)"
                        if i + 1 < len(blocks) and torch.allclose(poses, _pose_volume(blocks[i + 1], cfg.num_modes),
                                                                   atol=1e-5)
                        else "the pre-hook's args are (Q, poses, det, query_valid, lidar, map_tokens)")
                raise AssertionError(f"exercise 3 ({name}): the recorded poses are not P^({source}), which this "
                                     f"block receives. Hint: {hint}")
    print(f"exercise 3 passes: with refine=False all {len(got)} blocks receive P^(0); with refine=True block i + 1 "
          f"receives P^(i)")
