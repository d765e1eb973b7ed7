"""Numba kernels shared by the preprocessing steps (planar (C, H, W) or (H, W) arrays).

Every window sum adds the window's elements in a fixed order relative to the
window, so its floating-point value depends only on the window's contents,
never on where the image (or a tile of it) starts: a tile cropped with
``PREPROCESS_HALO`` reproduces the full-image result bit for bit.
Windows are truncated at the image border (missing pixels contribute nothing
and are not counted).
"""
from __future__ import annotations

import numba as nb
import numpy as np
from numba.core import types
from numba.extending import intrinsic

from lbf._parallel import run

# fastmath without contraction, reassociation or approximate reciprocals: the
# loops are elementwise and vectorise anyway, and a pixel's value must not
# depend on whether it lands in a SIMD body or a scalar remainder (tiling).
_OPTS = dict(fastmath={"nnan", "ninf", "nsz"}, cache=True, nogil=True, error_model="numpy")


@intrinsic
def prefer_512_bit(typingctx):
    """Mark the calling njit function's LLVM function "prefer-vector-width"="512" (call it first in the body).

    numba's LLVM target prefers 256-bit vectors on AVX-512 CPUs of this family; the process-wide switch
    (NUMBA_CPU_FEATURES) would change every package's kernels. The attribute changes only the vector width of
    the function's own loops (not of the functions it calls) and no-ops on CPUs without AVX-512. Elementwise
    IEEE operations give the same bits at any width (no reassociation or contraction is allowed), so results
    and exact tiling are unchanged. If llvmlite's attribute set refuses the string, the function stays 256-bit.
    """
    def codegen(context, builder, signature, args):
        try:
            set.add(builder.function.attributes, '"prefer-vector-width"="512"')
        except Exception:  # pragma: no cover - depends on the llvmlite version
            pass
        return context.get_dummy_value()

    return types.none(), codegen


@nb.njit(inline="always", **_OPTS)
def row_window_sum(row: np.ndarray, r: int, w: int, dst: np.ndarray) -> None:
    """dst[x] = row[x] + row[x + 1] + ... + row[x + 2r] for x < w, added in that order (four columns per pass).

    Inlined into its callers, so their vector-width attribute (prefer_512_bit) covers these loops too.
    """
    for x in range(w):
        dst[x] = row[x]
    k = 1
    while k + 4 <= 2 * r + 1:  # four columns per pass, added in order
        for x in range(w):
            dst[x] = dst[x] + row[x + k] + row[x + k + 1] + row[x + k + 2] + row[x + k + 3]
        k += 4
    for k in range(k, 2 * r + 1):
        for x in range(w):
            dst[x] += row[x + k]


@nb.njit(**_OPTS)
def box_row(a: np.ndarray, c: int, y: int, r: int, row: np.ndarray, dst: np.ndarray) -> None:
    """dst (W,) = truncated (2r+1)^2 window sums of channel c of planar a around row y.

    row: (W + 2r,) scratch of a's dtype. Vertical sum of the 2r+1 rows in order, then horizontal sum
    over the zero-margined row buffer in order (four terms per pass): a fixed, position-independent
    sequence of additions per pixel (adding the margin's exact zeros changes nothing).
    """
    prefer_512_bit()
    h, w = a.shape[1], a.shape[2]
    for x in range(w + 2 * r):
        row[x] = 0
    seg = row[r:r + w]
    t0 = max(0, y - r)
    t1 = min(h, y + r + 1)
    t = t0
    while t + 4 <= t1:  # four rows per pass, added in order
        s0, s1, s2, s3 = a[c, t], a[c, t + 1], a[c, t + 2], a[c, t + 3]
        for x in range(w):
            seg[x] = seg[x] + s0[x] + s1[x] + s2[x] + s3[x]
        t += 4
    for t in range(t, t1):
        src = a[c, t]
        for x in range(w):
            seg[x] += src[x]
    row_window_sum(row, r, w, dst)


@nb.njit(**_OPTS)
def _box_sum3(start: int, stop: int, a: np.ndarray, r: int, out: np.ndarray) -> None:
    """(C, H, W) truncated (2r+1)^2 window sums into out, items (channel, row) [start, stop); see box_row."""
    nc, h, w = a.shape
    row = np.zeros(w + 2 * r, a.dtype)
    for item in range(start, stop):
        box_row(a, item // h, item % h, r, row, out[item // h, item % h])


def window_counts(n: int, r: int) -> np.ndarray:
    """(n,) number of in-image positions in the truncated window [i-r, i+r] of each index i."""
    i = np.arange(n)
    return (np.minimum(i + r, n - 1) - np.maximum(i - r, 0) + 1).astype(np.float64)


def box_sum(a: np.ndarray, r: int) -> np.ndarray:
    """Truncated (2r+1)^2 box sums of a (C, H, W) or (H, W) array, same dtype."""
    if a.ndim == 2:
        return box_sum(a[None], r)[0]
    a = np.ascontiguousarray(a)
    out = np.empty_like(a)
    run(_box_sum3, a.shape[0] * a.shape[1], a, int(r), out)
    return out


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


def to_planar(img: np.ndarray, dtype=np.float32) -> np.ndarray:
    """(H, W, C) -> contiguous (C, H, W) of ``dtype``.

    Plain numpy copies, rows shared by threads (lbf._parallel; numpy releases the GIL while copying):
    as fast as a numba kernel and nothing to compile on a first call."""
    a = np.asarray(img)
    out = np.empty((a.shape[2], a.shape[0], a.shape[1]), dtype)

    def rows(start: int, stop: int) -> None:
        out[:, start:stop] = a[start:stop].transpose(2, 0, 1)

    run(rows, a.shape[0])
    return out


@nb.njit(**_OPTS)
def _to_hwc(start: int, stop: int, a: np.ndarray, out: np.ndarray) -> None:
    """Rows [start, stop) of out (H, W, C) from planar a (C, H, W)."""
    nc, h, w = a.shape
    for y in range(start, stop):
        # channel-outer: each input row is read contiguously once, and the output row (W·C floats, in
        # cache) takes the strided writes; pixel-outer reads C input streams at once (1.6x slower at C = 36)
        o = out[y]
        for c in range(nc):
            src = a[c, y]
            for x in range(w):
                o[x, c] = src[x]


def to_hwc(a: np.ndarray, dtype=np.float32) -> np.ndarray:
    """(C, H, W) -> a new contiguous (H, W, C) of ``dtype``.

    A numba kernel: numpy's copy into a few-channel innermost axis takes 2-3x the CPU time."""
    a = np.ascontiguousarray(a, dtype=dtype)
    out = np.empty((a.shape[1], a.shape[2], a.shape[0]), a.dtype)
    run(_to_hwc, a.shape[1], a, out)
    return out


def stack_planar(arrays: tuple[np.ndarray, ...], out: np.ndarray | None = None) -> np.ndarray:
    """Tuple of (H, W, C_i) arrays (any strides) -> (sum C_i, H, W) float32, channels concatenated in order.

    ``out``: a (sum C_i, H, W) float32 array to write into (returned), else a new one."""
    arrays = tuple(np.asarray(a) for a in arrays)
    h, w = arrays[0].shape[:2]
    starts = np.cumsum([0] + [a.shape[2] for a in arrays])
    if out is None:
        out = np.empty((int(starts[-1]), h, w), np.float32)
    elif out.shape != (int(starts[-1]), h, w) or out.dtype != np.float32:
        raise ValueError(f"out {out.shape} {out.dtype} does not fit {(int(starts[-1]), h, w)} float32")

    def rows(start: int, stop: int) -> None:
        for a, c0, c1 in zip(arrays, starts[:-1], starts[1:]):
            out[c0:c1, start:stop] = a[start:stop].transpose(2, 0, 1)

    run(rows, h)
    return out
