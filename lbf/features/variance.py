"""Robust variance of the pixel mean (Rousselle et al. 2012): the per-sample variance, rescaled by the two-buffer estimate."""
from __future__ import annotations

import numpy as np

from lbf.buffers import FeatureStats
from lbf.features._kernels import box_mean

#: Radius of the box filter applied to both variance estimates (21x21 window).
VARIANCE_BOX_RADIUS = 10
_EPS = 1e-10


def robust_variance(stats: FeatureStats, radius: int = VARIANCE_BOX_RADIUS) -> np.ndarray:
    """(H, W, C) float32 >= 0: var * box(bufVar) / (box(var) + 1e-10), bufVar = (half1 - half0)^2 / 4.

    The sample variance carries the per-pixel shape, the half-buffer estimate
    (unbiased but noisy) fixes its scale over a (2r+1)^2 truncated window.
    """
    var = np.ascontiguousarray(np.moveaxis(stats.var, -1, 0), dtype=np.float32)
    diff = np.moveaxis(stats.half1, -1, 0) - np.moveaxis(stats.half0, -1, 0)
    buf = np.ascontiguousarray(diff * diff * np.float32(0.25), dtype=np.float32)
    ratio = box_mean(buf, radius) / (box_mean(var, radius) + np.float32(_EPS))
    return np.ascontiguousarray(np.moveaxis(np.maximum(var * ratio, 0), 0, -1), dtype=np.float32)
