"""Numba kernels shared by the preprocessing steps (planar (C, H, W) or (H, W) arrays).

Every window sum is built from pairwise partial sums anchored at the window's
first element, so its floating-point value depends only on the window's
contents, never on where the image (or a tile of it) starts: a tile cropped
with ``PREPROCESS_HALO`` reproduces the full-image result bit for bit.
Windows are truncated at the image border (missing pixels contribute nothing
and are not counted).
"""
from __future__ import annotations

import numba as nb
import numpy as np

# fastmath without contraction, reassociation or approximate reciprocals: the
# loops are elementwise and vectorise anyway, and a pixel's value must not
# depend on whether it lands in a SIMD body or a scalar remainder (tiling).
_OPTS = dict(fastmath={"nnan", "ninf", "nsz"}, cache=True, nogil=True)


@nb.njit(parallel=True, **_OPTS)
def vsum(a: np.ndarray, r: int) -> np.ndarray:
    """(H, W) window sums along axis 0: out[y] = sum(a[y-r : y+r+1]) (truncated), same dtype."""
    h, w = a.shape
    n = 2 * r + 1
    length = h + 2 * r
    cur = np.zeros((length, w), a.dtype)
    cur[r:r + h] = a
    nxt = np.empty_like(cur)
    acc = np.zeros((h, w), a.dtype)
    width = 1
    off = 0
    k = n
    while k:
        if k & 1:
            for y in nb.prange(h):
                for x in range(w):
                    acc[y, x] += cur[y + off, x]
            off += width
        k >>= 1
        if k:
            length -= width
            for y in nb.prange(length):
                for x in range(w):
                    nxt[y, x] = cur[y, x] + cur[y + width, x]
            cur, nxt = nxt, cur
            width *= 2
    return acc


@nb.njit(parallel=True, **_OPTS)
def hsum(a: np.ndarray, r: int) -> np.ndarray:
    """(H, W) window sums along axis 1: out[:, x] = sum(a[:, x-r : x+r+1]) (truncated)."""
    h, w = a.shape
    n = 2 * r + 1
    out = np.empty((h, w), a.dtype)
    for y in nb.prange(h):
        length = w + 2 * r
        cur = np.zeros(length, a.dtype)
        cur[r:r + w] = a[y]
        nxt = np.empty_like(cur)
        acc = np.zeros(w, a.dtype)
        width = 1
        off = 0
        k = n
        while k:
            if k & 1:
                for x in range(w):
                    acc[x] += cur[x + off]
                off += width
            k >>= 1
            if k:
                length -= width
                for x in range(length):
                    nxt[x] = cur[x] + cur[x + width]
                cur, nxt = nxt, cur
                width *= 2
        out[y] = acc
    return out


def window_counts(n: int, r: int) -> np.ndarray:
    """(n,) number of in-image positions in the truncated window [i-r, i+r] of each index i."""
    i = np.arange(n)
    return (np.minimum(i + r, n - 1) - np.maximum(i - r, 0) + 1).astype(np.float64)


def box_sum(a: np.ndarray, r: int) -> np.ndarray:
    """Truncated (2r+1)^2 box sums of a (C, H, W) or (H, W) array, same dtype."""
    if a.ndim == 2:
        return vsum(hsum(np.ascontiguousarray(a), r), r)
    return np.stack([box_sum(p, r) for p in a])


def box_mean(a: np.ndarray, r: int) -> np.ndarray:
    """Truncated (2r+1)^2 box means (window average over in-image pixels), same shape and dtype."""
    s = box_sum(a, r)
    cnt = window_counts(a.shape[-2], r)[:, None] * window_counts(a.shape[-1], r)[None, :]
    return (s / cnt.astype(a.dtype)).astype(a.dtype)


@nb.njit(**_OPTS)
def _median(vals: np.ndarray, n: int) -> float:
    """Median of vals[:n] (sorted in place); even n -> mean of the two middle values."""
    for i in range(1, n):
        v = vals[i]
        j = i - 1
        while j >= 0 and vals[j] > v:
            vals[j + 1] = vals[j]
            j -= 1
        vals[j + 1] = v
    if n % 2:
        return vals[n // 2]
    return 0.5 * (vals[n // 2 - 1] + vals[n // 2])


@nb.njit(**_OPTS)
def median3x3_at(a: np.ndarray, c: int, y: int, x: int, vals: np.ndarray) -> float:
    """Median of channel c of planar a over the truncated 3x3 window around (y, x)."""
    h, w = a.shape[1], a.shape[2]
    n = 0
    for yy in range(max(0, y - 1), min(h, y + 2)):
        for xx in range(max(0, x - 1), min(w, x + 2)):
            vals[n] = a[c, yy, xx]
            n += 1
    return _median(vals, n)
