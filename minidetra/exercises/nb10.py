"""Checks of the exercises of notebook 10, training DeTra and watching it refine (paper §3.3, Table 3).

Each `check_exercise_<n>` compares the learner's function with an independent computation: hand-made block tables
whose answers are known, and the shipped evaluation JSON read directly (exercise 1); `numpy.polyfit` and exact
tracks (exercise 2). Exercise 3 (train for two hours) is a discussion question without a check. A check that fails
raises AssertionError with what was expected, what came, and a hint; it never prints the answer.
"""
from __future__ import annotations

from typing import Callable

import numpy as np

from minidetra.exercises.nb00 import attempt


def _tradeoff(values: list, times_ms: list, block: int) -> tuple[float | None, float]:
    """(share of the block-0 -> final change reached at `block`, share of the final forward time saved)."""
    first, last, here = values[0], values[-1], values[block]
    kept = None if None in (first, last, here) or first == last else (first - here) / (first - last)
    return kept, 1 - times_ms[block] / times_ms[-1]


def check_exercise_1(anytime_tradeoff: Callable, table: dict, times_ms: list) -> None:
    """Exercise 1: what stopping after an early block keeps, and what it saves.

    anytime_tradeoff(rows, times_ms, block, key) -> (kept, saved): rows = table["blocks"] (one dict per block
    i = 0 ... B), times_ms the forward time until each block's output; kept = the share of the change of
    rows[.][key] from block 0 to the final block that block `block` already reaches (None when a value is
    missing or nothing changes), saved = the share of the final block's forward time not spent. Checked on
    hand-made tables and on `table` (e.g. the shipped 256-scene JSON) for every block and three metrics.
    """
    made = [{"ade@6": 8.0, "mr@6": 0.5, "ap@0.7": 0.40}, {"ade@6": 4.0, "mr@6": 0.3, "ap@0.7": 0.46},
            {"ade@6": 3.0, "mr@6": 0.2, "ap@0.7": 0.45}, {"ade@6": 2.0, "mr@6": 0.2, "ap@0.7": 0.50}]
    cases = [(made, [10.0, 20.0, 30.0, 40.0], "hand-made table"),
             (table["blocks"], list(times_ms), "the table given")]
    for rows, times, name in cases:
        for key in ("ade@6", "mr@6", "ap@0.7"):
            for block in range(len(rows)):
                got = attempt(1, anytime_tradeoff, rows, times, block, key)
                assert isinstance(got, tuple) and len(got) == 2, \
                    f"exercise 1: expected a pair (kept, saved), got {got!r}"
                kept, saved = _tradeoff([r[key] for r in rows], times, block)
                where = f"{name}, {key}, stopping after block {block}"
                assert abs(float(got[1]) - saved) < 1e-9, \
                    f"exercise 1 ({where}): saved should be a share of the final block's forward time, got " \
                    f"{float(got[1]):.3f}. Hint: 1 - (time until this block) / (time until the last one)"
                if kept is None:
                    assert got[0] is None, \
                        f"exercise 1 ({where}): nothing changes from block 0 to the last block here (or a value " \
                        f"is n/a), so there is no share to keep: expected None, got {got[0]!r}"
                    continue
                assert got[0] is not None and abs(float(got[0]) - kept) < 1e-9, \
                    f"exercise 1 ({where}): kept = {got[0]!r} is not the share of the block-0 -> final change " \
                    f"reached at this block. Hint: (value at block 0 - value here) / (value at block 0 - final " \
                    f"value), which works for metrics that fall (minADE) and rise (AP) alike; block 0 keeps 0"
    print("exercise 1 passes: the trade-off of stopping early, for every block and three metrics")


def check_exercise_2(lsq_velocity: Callable) -> None:
    """Exercise 2: a 2-D velocity by least squares on per-sweep centroids.

    lsq_velocity(times (H,), centroids (H, 2)) -> (2,) m/s, the slopes of x(t) and y(t) fitted by least squares;
    (0, 0) with fewer than two distinct sweep times. Checked: exact on straight tracks, equal to
    `numpy.polyfit` on noisy ones, unchanged by moving the whole track, and (0, 0) for one sweep.
    """
    t = -0.1 * np.arange(4, -1, -1)                                         # the 5 sweeps, -0.4 s ... 0 s
    rng = np.random.default_rng(6)
    for v in (np.array([7.3, -2.0]), np.array([0.0, 0.0]), np.array([-11.0, 4.5])):
        track = np.array([3.0, -1.0]) + t[:, None] * v
        got = np.asarray(attempt(2, lsq_velocity, t, track), dtype=np.float64)
        assert got.shape == (2,), f"exercise 2: expected a velocity (2,) in m/s, got shape {got.shape}"
        assert np.allclose(got, v, atol=1e-9), \
            f"exercise 2: on an exact straight track at {v.tolist()} m/s you get {np.round(got, 3).tolist()}. " \
            f"Hint: the least-squares slope of x(t) and of y(t), in metres per second"
    noisy = np.array([3.0, -1.0]) + t[:, None] * [6.0, 1.5] + rng.normal(0, 0.2, (5, 2))
    got = np.asarray(attempt(2, lsq_velocity, t, noisy), dtype=np.float64)
    ref = np.array([np.polyfit(t, noisy[:, a], 1)[0] for a in range(2)])
    if np.allclose(got, (noisy[-1] - noisy[0]) / (t[-1] - t[0]), atol=1e-9):
        raise AssertionError("exercise 2: on a noisy track you return the velocity of the first and last centroids "
                             "only. Hint: a least-squares fit uses every sweep")
    assert np.allclose(got, ref, atol=1e-6), \
        f"exercise 2: on a noisy track you get {np.round(got, 3).tolist()} m/s, least squares gives " \
        f"{np.round(ref, 3).tolist()}. Hint: minimise sum_h |c_h - (a + v t_h)|^2 over a and v"
    moved = np.asarray(attempt(2, lsq_velocity, t, noisy + [50.0, -20.0]), dtype=np.float64)
    assert np.allclose(moved, got, atol=1e-6), \
        "exercise 2: moving the whole track changes your velocity; fit an intercept as well as the slope"
    one = np.asarray(attempt(2, lsq_velocity, t[-1:], noisy[-1:]), dtype=np.float64)
    assert one.shape == (2,) and np.allclose(one, 0.0), \
        f"exercise 2: with a single sweep the speed is unseen: expected (0, 0), got {one.tolist()}"
    print("exercise 2 passes: a least-squares velocity from the sweeps' centroids")
