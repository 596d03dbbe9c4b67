"""Sine, cosine, tangent, arc tangent and power whose last bit does not depend on the CPU.

Why this exists: numpy chooses, when it is imported, a SIMD implementation of `np.sin`, `np.cos`, `np.tan` and
`np.arctan2` for float64 by what the CPU offers. On a CPU with AVX-512 (x86-64-v4) it calls Intel's SVML; on
one without (an AVX2-only AMD EPYC, say) it calls the C library's functions. Both are accurate to within one unit
in the last place, but they do not round alike. The simulator must make the same bytes from the same seed on
every machine: the data manifest checks each scene file against its sha256, and the evaluation split and the
shipped checkpoint's training scenes are regenerated from their seeds (`minidetra.data.io`). Before this module,
regenerating on an AVX2-only machine the scenes made on an AVX-512 one gave other bytes for 10 of data_tiny's
80 scenes, 244 of the 2048 training scenes and 30 of the 256 evaluation scenes (float32 values near zero off by
up to 4.4e-16).

The same holds for `x ** p` on a float64 array for p other than 2 (numpy's `np.power`; `x ** 2` is computed as
`x * x`, exactly): regenerating the shipped checkpoint's 2048 training scenes on an AMD EPYC with AVX-512 gave
other bytes for 11 of them, the cubic Bezier curves of the junction lanes (`minidetra.sim.roads.bezier`,
`(1 - u) ** 3`) one ulp off, until the simulator's powers went through `power` below.

The functions here call Python's `math` module element by element: the C library's `sin`, `cos`, `tan`,
`atan2` and `pow`, on every CPU the same code. That is what numpy computes on a CPU without AVX-512, so the scenes made
there are unchanged (the 256 evaluation scenes, made on such a machine before and after: the same bytes).
Element by element is slower than numpy's SIMD loops, but the simulator's arrays are small and single angles skip
the array: 128 scenes on one core took 43.4 s and 40.6 s, against 43.2 s and 39.9 s before (alternating runs,
same machine). `np.hypot` is not among the functions numpy sends to SVML and is used as it is; `math.hypot` is
not a substitute, since Python computes it with an algorithm of its own that rounds differently.

What stays machine-dependent: another C library (macOS's, musl) may round a value differently. The sha256 check
then fails, and `check-data` names the scene.

Use these in the simulator and wherever a scene's arrays depend on the result: `minidetra.sim`,
`minidetra.angles.wrap_angle_np_complex`, the augmentation's rotations and point masks (`minidetra.data.augment`)
and the lane graph's headings (`minidetra.map.lane_graph`). Model code uses torch, whose kernels also differ
between CPUs; the tests compare its results with tolerances.
"""
from __future__ import annotations

import math

import numpy as np

_SIN, _COS, _TAN = (np.frompyfunc(fn, 1, 1) for fn in (math.sin, math.cos, math.tan))
_ATAN2 = np.frompyfunc(math.atan2, 2, 1)
_POW = np.frompyfunc(math.pow, 2, 1)
_SCALARS = (float, int, np.floating, np.integer)


def _array(ufunc: np.ufunc, *args) -> np.ndarray:
    """`ufunc` (a `math` function made a ufunc; its results are Python floats) on float64 copies of `args`, as a
    float64 array of their broadcast shape (a np.float64 for 0-d arrays, as numpy's ufuncs return)."""
    out = ufunc(*(np.asarray(a, dtype=np.float64) for a in args))
    return out.astype(np.float64) if isinstance(out, np.ndarray) else np.float64(out)


# Each returns a np.float64 for a scalar argument (as np.sin does; the simulator calls them on many single
# angles, so scalars skip the array detour) and a float64 array otherwise.

def sin(x):
    """sin(x), x in radians."""
    return np.float64(math.sin(x)) if isinstance(x, _SCALARS) else _array(_SIN, x)


def cos(x):
    """cos(x), x in radians."""
    return np.float64(math.cos(x)) if isinstance(x, _SCALARS) else _array(_COS, x)


def tan(x):
    """tan(x), x in radians."""
    return np.float64(math.tan(x)) if isinstance(x, _SCALARS) else _array(_TAN, x)


def arctan2(y, x):
    """The angle of the point (x, y) in [-pi, pi], as `np.arctan2(y, x)` (note the order: y first)."""
    if isinstance(y, _SCALARS) and isinstance(x, _SCALARS):
        return np.float64(math.atan2(y, x))
    return _array(_ATAN2, y, x)


def power(x, p):
    """x raised to the power p, as `x ** p` (for p other than 2: numpy computes `x * x` for `x ** 2`, exactly, but
    sends other powers of float64 arrays to SVML's pow on AVX-512 CPUs)."""
    if isinstance(x, _SCALARS) and isinstance(p, _SCALARS):
        return np.float64(math.pow(x, p))
    return _array(_POW, x, p)
