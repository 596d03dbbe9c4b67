"""Angle wrapping: every heading in minidetra is in radians, counter-clockwise from +x, wrapped to (-pi, pi]
(docs/design.md, "Conventions").

`wrap_angle` is the one to use: it works on torch tensors (with gradients), numpy arrays and floats alike, so the
model, the augmentation and the baselines all call it.

The simulator keeps two recipes of its own, `wrap_angle_np` and `wrap_angle_np_complex`. They compute the same
rule but round differently in the last bit, and the simulator must reproduce its scenes byte for byte: the data
manifest checks every scene file against a sha256, and the evaluation split is regenerated from its seeds (see
`minidetra.data.io`). Replacing either by `wrap_angle` would change the shipped data, so they stay, here, under
names that say how they compute.

This module needs no torch (only the operators `%` and `-`), so the simulator and `check-data` start without it.
"""
from __future__ import annotations

import math

import numpy as np

from minidetra import libm


def wrap_angle(angle):
    """Angles (radians; torch tensor, numpy array or float) wrapped to (-pi, pi]: pi - ((pi - angle) mod 2 pi)."""
    return math.pi - (math.pi - angle) % (2.0 * math.pi)


def wrap_angle_np(theta: np.ndarray) -> np.ndarray:
    """The simulator's frames (`minidetra.sim.scene`): ((theta + pi) mod 2 pi) - pi, with -pi moved to pi,
    so the result lies in (-pi, pi]."""
    wrapped = np.mod(theta + np.pi, 2 * np.pi) - np.pi                 # [-pi, pi)
    return np.where(wrapped <= -np.pi, wrapped + 2 * np.pi, wrapped)


def wrap_angle_np_complex(theta):
    """The simulator's roads and traffic (`minidetra.sim.roads`, `minidetra.sim.traffic`): the argument of the
    unit complex number exp(i theta), in [-pi, pi] (numpy array or scalar). It is computed as
    atan2(sin theta, cos theta) with `minidetra.libm`, which is what np.angle(np.exp(1j * theta)) gives bit for bit
    with the C library's functions, on every CPU (numpy's own np.angle may call SVML's atan2; see `minidetra.libm`)."""
    return libm.arctan2(libm.sin(theta), libm.cos(theta))
