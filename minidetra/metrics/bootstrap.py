"""95 % bootstrap intervals over scenes for every metric of the evaluation (an extension of SPEC §8's JSON).

The scene bootstrap: draw the split's S scenes S times with replacement, R times; recompute every metric on each
resample; the 2.5 % and 97.5 % percentiles of the R values are the 95 % interval. Scenes, not objects, are the
unit, because everything in a scene is shared (one LiDAR sweep, one map, the objects' mutual occlusions) and every
metric matches detections to ground truth inside a scene; a scene drawn twice brings its ground truths and its
detections twice, as new objects.

Nothing is matched or rasterised again: a resample is a weighting w (how often each scene is drawn, summing to
S) of the per-scene statistics of `minidetra.metrics.statistics`, whose `metric_samples` evaluates all R
weightings at once. The same seed gives the same draws, and every row of one evaluation (each block, the
baselines) uses the same draws, so intervals of different rows are paired.

Differences from a textbook bootstrap: none in the resampling. An interval is None (JSON null) when the point
estimate or any resample is undefined (for example a resample whose recall never reaches 80 %), because a
percentile of a partly undefined distribution is not a 95 % interval of the metric.
"""
from __future__ import annotations

import numpy as np

LEVEL = 0.95            # coverage of the percentile intervals


def weights_from_indices(indices: np.ndarray, num_scenes: int) -> np.ndarray:
    """Scene multiplicities of resamples given as scene indices: (R, S') int -> (R, S) float, row r's counts."""
    indices = np.atleast_2d(np.asarray(indices, np.int64))
    rows = np.repeat(np.arange(len(indices)), indices.shape[1])
    flat = np.bincount(rows * num_scenes + indices.ravel(), minlength=len(indices) * num_scenes)
    return flat.reshape(len(indices), num_scenes).astype(np.float64)


def resample_weights(num_scenes: int, resamples: int, seed: int = 0) -> np.ndarray:
    """(R, S) multiplicities of R resamples of S scenes drawn with replacement (numpy's PCG64 seeded by `seed`)."""
    rng = np.random.default_rng(seed)
    return weights_from_indices(rng.integers(0, num_scenes, size=(resamples, num_scenes)), num_scenes)


def percentile_intervals(samples: dict[str, np.ndarray], point: dict[str, float | None]
                         ) -> dict[str, list[float] | None]:
    """{key: [lo, hi]} at the (1 -/+ LEVEL) / 2 percentiles of each key's (R,) samples (NaN = undefined).

    None where the point estimate `point[key]` is None or any sample is NaN.
    """
    tails = 100 * np.array([(1 - LEVEL) / 2, (1 + LEVEL) / 2])                   # 2.5, 97.5
    out: dict[str, list[float] | None] = {}
    for key, values in samples.items():
        defined = point.get(key) is not None and len(values) > 0 and not np.isnan(values).any()
        out[key] = [float(v) for v in np.percentile(values, tails)] if defined else None
    return out


def bootstrap_record(resamples: int, seed: int, num_scenes: int) -> dict[str, int]:
    """The JSON entry that says how the intervals were drawn."""
    return {"resamples": int(resamples), "seed": int(seed), "scenes": int(num_scenes)}
