"""Robust variance of the pixel mean (Rousselle et al. 2012): the per-sample variance, rescaled by the two-buffer estimate."""
from __future__ import annotations

import numba as nb
import numpy as np

from lbf._parallel import run
from lbf.buffers import FeatureStats
from lbf.features._kernels import _OPTS, box_row, prefer_512_bit, to_hwc, to_planar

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
def _robust_rows(start: int, stop: int, var: np.ndarray, hv: np.ndarray, r: int, out: np.ndarray) -> None:
    """Items (channel, row) [start, stop) of out = var * box(hv) / (box(var) + eps), >= 0 (box = window mean)."""
    prefer_512_bit()
    prefer_512_bit()
    nc, h, w = var.shape
    row = np.empty(w + 2 * r, np.float32)
    sb = np.empty(w, np.float32)
    sv = np.empty(w, np.float32)
    ic = np.empty(w, np.float32)
    for item in range(start, stop):
        c = item // h
        y = item % h
        box_row(hv, c, y, r, row, sb)
        box_row(var, c, y, r, row, sv)
        ny = np.float64(min(h, y + r + 1) - max(0, y - r))
        for x in range(w):  # 1 / window count, in float64 then rounded once
            ic[x] = np.float32(1.0 / (ny * np.float64(min(x + r, w - 1) - max(x - r, 0) + 1)))
        v, o = var[c, y], out[c, y]
        for x in range(w):
            # box means: sums times 1/count (the same count for both, only the epsilon sees it)
            q = v[x] * (sb[x] * ic[x]) / (sv[x] * ic[x] + _EPS)
            o[x] = max(q, np.float32(0.0))


def robust_variance_planar(var: np.ndarray, half0: np.ndarray, half1: np.ndarray,
                           radius: int = VARIANCE_BOX_RADIUS, out: np.ndarray | None = None,
                           half_var: np.ndarray | None = None) -> np.ndarray:
    """Planar (C, H, W) float32 version of robust_variance, into ``out`` if given.

    ``half_var``: (C, H, W) float32 scratch for (half1 - half0)^2 / 4; it may be ``half0`` itself
    (overwritten). Without it a new array is used."""
    var, half0, half1 = (np.ascontiguousarray(a, dtype=np.float32) for a in (var, half0, half1))
    nc, h, w = var.shape
    hv = np.empty_like(half0) if half_var is None else half_var
    run(_half_var, nc * h, half0, half1, hv)
    if out is None:
        out = np.empty_like(var)
    run(_robust_rows, nc * h, var, hv, int(radius), out)
    return out


def robust_variance(stats: FeatureStats, radius: int = VARIANCE_BOX_RADIUS) -> np.ndarray:
    """(H, W, C) float32 >= 0: var * box(bufVar) / (box(var) + 1e-10), bufVar = (half1 - half0)^2 / 4.

    box = mean over the truncated (2r+1)^2 window. The sample variance carries
    the per-pixel shape, the half-buffer estimate (unbiased but noisy) fixes
    its scale locally.
    """
    return to_hwc(robust_variance_planar(to_planar(stats.var), to_planar(stats.half0), to_planar(stats.half1), radius))
