"""The 36 secondary features (network inputs), in channels.SECONDARY_FEATURE_NAMES order.

Every feature is computed per channel and then averaged over the channels of
its group (world, normal, texture 1, texture 2, visibility); see docs/features.md.
"""
from __future__ import annotations

import numba as nb
import numpy as np

from lbf.features._kernels import _OPTS, _median, box_mean, box_sum, window_counts

MAD_BLOCK = 8           # MAD block side (16 Haar cells of 2x2)
BLOCK7_RADIUS = 3       # 7x7 statistics
#: Pixels of context the secondary features need around a pixel of their inputs.
MAD_REACH = MAD_BLOCK // 2 + 1   # block rows y-4..y+3, 2x2 average reaches y+4, 3x3 dilation one more
SECONDARY_REACH = BLOCK7_RADIUS      # on the prefiltered features
_MAD_SCALE = 0.6745


@nb.njit(parallel=True, **_OPTS)
def _mad_raw(a: np.ndarray) -> np.ndarray:
    """(C, H, W) -> (C, H, W) float32 median(|HH|)/0.6745 over the 8x8 block of each pixel.

    The block spans rows y-4..y+3 (cols likewise), shifted inside the image at
    borders; its 2x2 cells start at the block origin. HH = (a00 - a01 - a10 + a11) / 2.
    """
    nc, h, w = a.shape
    out = np.zeros((nc, h, w), np.float32)
    bh = min(MAD_BLOCK, h) // 2 * 2
    bw = min(MAD_BLOCK, w) // 2 * 2
    ncell = (bh // 2) * (bw // 2)
    if ncell == 0:
        return out
    for y in nb.prange(h):
        vals = np.empty(ncell, np.float32)
        by = min(max(y - MAD_BLOCK // 2, 0), h - bh)
        for x in range(w):
            bx = min(max(x - MAD_BLOCK // 2, 0), w - bw)
            for c in range(nc):
                n = 0
                for cy in range(by, by + bh, 2):
                    for cx in range(bx, bx + bw, 2):
                        hh = 0.5 * (a[c, cy, cx] - a[c, cy, cx + 1] - a[c, cy + 1, cx] + a[c, cy + 1, cx + 1])
                        vals[n] = abs(hh)
                        n += 1
                out[c, y, x] = _median(vals, n) / _MAD_SCALE
    return out


@nb.njit(parallel=True, **_OPTS)
def _avg2_dilate3(a: np.ndarray) -> np.ndarray:
    """(G, H, W): mean over the truncated 2x2 block [y, y+1] x [x, x+1], then truncated 3x3 max."""
    ng, h, w = a.shape
    avg = np.empty_like(a)
    out = np.empty_like(a)
    for y in nb.prange(h):
        for g in range(ng):
            for x in range(w):
                s = np.float32(0.0)
                n = 0
                for yy in range(y, min(y + 2, h)):
                    for xx in range(x, min(x + 2, w)):
                        s += a[g, yy, xx]
                        n += 1
                avg[g, y, x] = s / n
    for y in nb.prange(h):
        for g in range(ng):
            for x in range(w):
                mx = avg[g, y, x]
                for yy in range(max(0, y - 1), min(h, y + 2)):
                    for xx in range(max(0, x - 1), min(w, x + 2)):
                        mx = max(mx, avg[g, yy, xx])
                out[g, y, x] = mx
    return out


@nb.njit(parallel=True, **_OPTS)
def _local3(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(C, H, W) -> (mean absolute deviation over the truncated 3x3 window, gradient energy), float32.

    MAD3 = mean |a_j - mean_3x3| over the window; gradient: Prewitt-style
    gx = sum_dy (a[y+dy, x+1] - a[y+dy, x-1]) / 9 (coordinates clamped to the
    image), gy likewise, energy (gx^2 + gy^2) / 2.
    """
    nc, h, w = a.shape
    mad = np.empty((nc, h, w), np.float32)
    grad = np.empty((nc, h, w), np.float32)
    for y in nb.prange(h):
        for c in range(nc):
            for x in range(w):
                s = np.float32(0.0)
                n = 0
                for yy in range(max(0, y - 1), min(h, y + 2)):
                    for xx in range(max(0, x - 1), min(w, x + 2)):
                        s += a[c, yy, xx]
                        n += 1
                mu = s / n
                t = np.float32(0.0)
                for yy in range(max(0, y - 1), min(h, y + 2)):
                    for xx in range(max(0, x - 1), min(w, x + 2)):
                        t += abs(a[c, yy, xx] - mu)
                mad[c, y, x] = t / n
                gx = np.float32(0.0)
                gy = np.float32(0.0)
                xm = max(x - 1, 0)
                xp = min(x + 1, w - 1)
                ym = max(y - 1, 0)
                yp = min(y + 1, h - 1)
                for dd in range(-1, 2):
                    yy = min(max(y + dd, 0), h - 1)
                    xx = min(max(x + dd, 0), w - 1)
                    gx += a[c, yy, xp] - a[c, yy, xm]
                    gy += a[c, yp, xx] - a[c, ym, xx]
                gx /= 9.0
                gy /= 9.0
                grad[c, y, x] = 0.5 * (gx * gx + gy * gy)
    return mad, grad


def _group_mean(a: np.ndarray, gstart: np.ndarray) -> np.ndarray:
    """(C, H, W) -> (G, H, W) mean over each group's channels."""
    return np.stack([a[gstart[g]:gstart[g + 1]].mean(axis=0) for g in range(len(gstart) - 1)]).astype(np.float32)


def secondary_features(raw_mean: np.ndarray, mean: np.ndarray, var: np.ndarray, spp: int,
                       group_sizes: tuple[int, ...]) -> np.ndarray:
    """(H, W, 36) float32 secondary features.

    raw_mean: (H, W, C) unfiltered feature means (MAD noise estimate only);
    mean, var: (H, W, C) prefiltered means and variances; C = sum(group_sizes)
    with five groups in channels.SECONDARY_GROUPS order.
    """
    if len(group_sizes) != 5:
        raise ValueError(f"expected 5 feature groups, got {len(group_sizes)}")
    gstart = np.concatenate([[0], np.cumsum(group_sizes)]).astype(np.int64)
    raw = np.ascontiguousarray(np.moveaxis(raw_mean, -1, 0), dtype=np.float32)
    m = np.ascontiguousarray(np.moveaxis(mean, -1, 0), dtype=np.float32)
    v = np.ascontiguousarray(np.moveaxis(var, -1, 0), dtype=np.float32)
    h, w = m.shape[1:]

    mad = _avg2_dilate3(_group_mean(_mad_raw(raw), gstart))
    mean1 = _group_mean(m, gstart)
    std1 = _group_mean(np.sqrt(np.maximum(v, 0)), gstart)
    mean7 = _group_mean(box_mean(m, BLOCK7_RADIUS), gstart)
    # unbiased 7x7 std from float64 sums (world positions can be large, their spread small)
    m64 = m.astype(np.float64)
    s = box_sum(m64, BLOCK7_RADIUS)
    q = box_sum(m64 * m64, BLOCK7_RADIUS)
    n = (window_counts(h, BLOCK7_RADIUS)[:, None] * window_counts(w, BLOCK7_RADIUS)[None, :])
    var7 = np.maximum(q - s * s / n, 0) / np.maximum(n - 1, 1)
    std7 = _group_mean(np.sqrt(var7).astype(np.float32), gstart)
    mad3, grad = _local3(m)
    rate = np.full((1, h, w), 1.0 / spp, np.float32)
    out = np.concatenate([mad, mean1, std1, mean7, std7, _group_mean(mad3, gstart), rate,
                          _group_mean(grad, gstart)])
    return np.ascontiguousarray(np.moveaxis(out, 0, -1), dtype=np.float32)
