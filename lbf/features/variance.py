"""Robust variance of the pixel mean (Rousselle et al. 2012): the per-sample variance, rescaled by the two-buffer estimate."""
from __future__ import annotations

import numba as nb
import numpy as np

from lbf._parallel import run
from lbf.buffers import FeatureStats
from lbf.features._kernels import _OPTS, box_sum, to_hwc, to_planar, window_counts

#: Radius of the box filter applied to both variance estimates (21x21 window).
VARIANCE_BOX_RADIUS = 10
_EPS = np.float32(1e-10)


@nb.njit(**_OPTS)
def _half_var(start: int, stop: int, h0: np.ndarray, h1: np.ndarray, out: np.ndarray) -> None:
    for item in range(start, stop):
        c = item // h0.shape[1]
        y = item % h0.shape[1]
        a, b, o = h0[c, y], h1[c, y], out[c, y]
        for x in range(a.shape[0]):
            d = b[x] - a[x]
            o[x] = d * d * np.float32(0.25)


@nb.njit(**_OPTS)
def _rescale(start: int, stop: int, var: np.ndarray, sbuf: np.ndarray, svar: np.ndarray, inv_cnt: np.ndarray,
             out: np.ndarray) -> None:
    for item in range(start, stop):
        c = item // var.shape[1]
        y = item % var.shape[1]
        v, sb, sv, ic, o = var[c, y], sbuf[c, y], svar[c, y], inv_cnt[y], out[c, y]
        for x in range(v.shape[0]):
            # box means: sums times 1/count (the same count for both, only the epsilon sees it)
            r = v[x] * (sb[x] * ic[x]) / (sv[x] * ic[x] + _EPS)
            o[x] = max(r, np.float32(0.0))


def robust_variance_planar(var: np.ndarray, half0: np.ndarray, half1: np.ndarray,
                           radius: int = VARIANCE_BOX_RADIUS) -> np.ndarray:
    """Planar (C, H, W) float32 version of robust_variance."""
    var, half0, half1 = (np.ascontiguousarray(a, dtype=np.float32) for a in (var, half0, half1))
    nc, h, w = var.shape
    inv_cnt = (1.0 / (window_counts(h, radius)[:, None] * window_counts(w, radius)[None, :])).astype(np.float32)
    hv = np.empty_like(half0)
    run(_half_var, nc * h, half0, half1, hv)
    sbuf = box_sum(hv, radius)
    svar = box_sum(var, radius)
    out = np.empty_like(var)
    run(_rescale, nc * h, var, sbuf, svar, inv_cnt, out)
    return out


def robust_variance(stats: FeatureStats, radius: int = VARIANCE_BOX_RADIUS) -> np.ndarray:
    """(H, W, C) float32 >= 0: var * box(bufVar) / (box(var) + 1e-10), bufVar = (half1 - half0)^2 / 4.

    box = mean over the truncated (2r+1)^2 window. The sample variance carries
    the per-pixel shape, the half-buffer estimate (unbiased but noisy) fixes
    its scale locally.
    """
    return to_hwc(robust_variance_planar(to_planar(stats.var), to_planar(stats.half0), to_planar(stats.half1), radius))
