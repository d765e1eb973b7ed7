"""The 36 secondary features (network inputs), in channels.SECONDARY_FEATURE_NAMES order.

Every feature is computed per channel and then averaged over the channels of
its group (world, normal, texture 1, texture 2, visibility); see docs/features.md.
"""
from __future__ import annotations

import numba as nb
import numpy as np

from lbf._compile_helper import wait_for
from lbf._parallel import run
from lbf.features._kernels import _OPTS, _median, prefer_512_bit, to_hwc, to_planar

MAD_BLOCK = 8           # MAD block side (16 Haar cells of 2x2)
BLOCK7_RADIUS = 3       # 7x7 statistics
#: Pixels of context the secondary features need around a pixel of their inputs.
MAD_REACH = MAD_BLOCK // 2 + 1   # block rows y-4..y+3, 2x2 average reaches y+4, 3x3 dilation one more
SECONDARY_REACH = BLOCK7_RADIUS      # on the prefiltered features
#: The same for the "per_channel" MAD (FeatureConfig.mad): 3x3 max (1), even-aligned 2x2 mean (1 more), block (4)
MAD_PER_CHANNEL_REACH = 1 + 1 + MAD_BLOCK // 2
_MAD_SCALE = 0.6745


def _batcher_network(n: int) -> np.ndarray:
    """(K, 2) comparator pairs of Batcher's odd-even merge sort for n = 2^k inputs."""
    pairs = []
    p = 1
    while p < n:
        k = p
        while k >= 1:
            for j in range(k % p, n - k, 2 * k):
                for i in range(min(k, n - j - k)):
                    if (i + j) // (2 * p) == (i + j + k) // (2 * p):
                        pairs.append((i + j, i + j + k))
            k //= 2
        p *= 2
    return np.array(pairs, np.int64)


_NET16 = _batcher_network(16)


@nb.njit(**_OPTS)
def _mad16(start: int, stop: int, a: np.ndarray, net: np.ndarray, out: np.ndarray) -> None:
    """_mad_raw for blocks of 16 cells, items (channel, row) [start, stop) of out: cells gathered per row,
    sorted by a comparator network (elementwise min/max across the pixels of a row, so it vectorises)."""
    prefer_512_bit()
    nc, h, w = a.shape
    half = MAD_BLOCK // 2
    hh = np.zeros((4, w), np.float32)  # column w - 1 stays 0 (never written)
    buf = np.empty((16, w), np.float32)  # every element written per item
    for item in range(start, stop):
        c = item // h
        y = item % h
        by = min(max(y - half, 0), h - MAD_BLOCK)
        # |HH| of the 2x2 cells starting on the block's four cell rows, every column
        for i in range(4):
            r0 = a[c, by + 2 * i]
            r1 = a[c, by + 2 * i + 1]
            dst = hh[i]
            for x in range(w - 1):
                dst[x] = abs(np.float32(0.5) * (r0[x] - r0[x + 1] - r1[x] + r1[x + 1]))
        # interior columns: block origin x - 4, a shifted copy per cell (vectorises)
        xa = half
        xb = w - half + 1
        for i in range(4):
            src = hh[i]
            for j in range(4):
                dst = buf[4 * i + j]
                for x in range(xa, xb):
                    dst[x] = src[x - half + 2 * j]
        # border columns: the block is shifted inside the image
        for x in range(w):
            if xa <= x < xb:
                continue
            bx = min(max(x - half, 0), w - MAD_BLOCK)
            for i in range(4):
                for j in range(4):
                    buf[4 * i + j, x] = hh[i, bx + 2 * j]
        for k in range(net.shape[0]):
            lo = buf[net[k, 0]]
            hi = buf[net[k, 1]]
            for x in range(w):
                p = lo[x]
                q = hi[x]
                lo[x] = min(p, q)
                hi[x] = max(p, q)
        dst = out[c, y]
        lo = buf[7]
        hi = buf[8]
        for x in range(w):
            dst[x] = np.float32(0.5) * (lo[x] + hi[x]) / np.float32(_MAD_SCALE)


@nb.njit(**_OPTS)
def _mad_small(start: int, stop: int, a: np.ndarray, out: np.ndarray) -> None:
    """_mad_raw for images narrower or shorter than a block (fewer than 16 cells), rows [start, stop);
    out starts zeroed."""
    nc, h, w = a.shape
    bh = min(MAD_BLOCK, h) // 2 * 2
    bw = min(MAD_BLOCK, w) // 2 * 2
    ncell = (bh // 2) * (bw // 2)
    if ncell == 0:
        return
    for y in range(start, stop):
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


@nb.njit(inline="always", **_OPTS)
def _mirror(i: int, n: int) -> int:
    """Index i reflected into [0, n) about the borders, the edge pixel repeated (-1 -> 0, n -> n - 1, period 2n)."""
    i = i % (2 * n)
    return i if i < n else 2 * n - 1 - i


@nb.njit(**_OPTS)
def _mad_mirrored(start: int, stop: int, a: np.ndarray, out: np.ndarray) -> None:
    """Items (channel, row) [start, stop) of out (C, H, W): median(|HH|)/0.6745 of the 16 2x2 cells of the 8x8
    block rows y-4..y+3, columns x-4..x+3, positions outside the image mirrored (_mirror)."""
    nc, h, w = a.shape
    vals = np.empty(16, np.float32)
    for item in range(start, stop):
        c = item // h
        y = item % h
        for x in range(w):
            n = 0
            for i in range(4):
                y0 = _mirror(y - MAD_BLOCK // 2 + 2 * i, h)
                y1 = _mirror(y - MAD_BLOCK // 2 + 2 * i + 1, h)
                for j in range(4):
                    x0 = _mirror(x - MAD_BLOCK // 2 + 2 * j, w)
                    x1 = _mirror(x - MAD_BLOCK // 2 + 2 * j + 1, w)
                    vals[n] = abs(np.float32(0.5) * (a[c, y0, x0] - a[c, y0, x1] - a[c, y1, x0] + a[c, y1, x1]))
                    n += 1
            out[c, y, x] = _median(vals, 16) / _MAD_SCALE


@nb.njit(**_OPTS)
def _avg2_even(start: int, stop: int, a: np.ndarray, out: np.ndarray) -> None:
    """(C, H, W) rows [start, stop): mean over the fixed 2x2 block of even-aligned pixels holding (y, x),
    rows 2⌊y/2⌋, 2⌊y/2⌋+1 and columns likewise (truncated at an odd image size)."""
    nc, h, w = a.shape
    for y in range(start, stop):
        y0 = y - y % 2
        for c in range(nc):
            for x in range(w):
                x0 = x - x % 2
                s = np.float32(0.0)
                n = 0
                for yy in range(y0, min(y0 + 2, h)):
                    for xx in range(x0, min(x0 + 2, w)):
                        s += a[c, yy, xx]
                        n += 1
                out[c, y, x] = s / n


def mad_per_channel(raw: np.ndarray, gstart: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """The "per_channel" MAD feature (FeatureConfig.mad; the LBF authors' code): (C, H, W) raw feature means ->
    (G, H, W) float32. Per channel: median(|HH|)/0.6745 of the mirrored 8x8 block (_mad_mirrored), the mean over
    the even-aligned 2x2 block, the truncated 3x3 max; then the mean over each group's channels.
    The 2x2 grid is anchored at pixel (0, 0): tiles must start at even coordinates (lbf denoise's do)."""
    a = np.ascontiguousarray(raw, dtype=np.float32)
    nc, h, w = a.shape
    mad = np.empty_like(a)
    run(_mad_mirrored, nc * h, a, mad)
    avg = np.empty_like(a)
    run(_avg2_even, h, mad, avg)
    run(_dilate3, h, avg, mad)
    return _group_mean_planar(mad, gstart, False, out=out)


def _mad_raw(a: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """(C, H, W) -> (C, H, W) float32 median(|HH|)/0.6745 over the 8x8 block of each pixel (into ``out``).

    The block spans rows y-4..y+3 (cols likewise), shifted inside the image at
    borders; its 2x2 cells start at the block origin. HH = (a00 - a01 - a10 + a11) / 2.
    The median of the 16 cells is the mean of the 8th and 9th smallest.
    """
    a = np.ascontiguousarray(a, dtype=np.float32)
    nc, h, w = a.shape
    if out is None:
        out = np.zeros((nc, h, w), np.float32)
    if h >= MAD_BLOCK and w >= MAD_BLOCK:
        run(_mad16, nc * h, a, _NET16, out)
    else:
        out[...] = 0.0
        run(_mad_small, h, a, out)
    return out


@nb.njit(**_OPTS)
def _avg2(start: int, stop: int, a: np.ndarray, avg: np.ndarray) -> None:
    """(G, H, W) rows [start, stop): mean over the truncated 2x2 block [y, y+1] x [x, x+1]."""
    ng, h, w = a.shape
    for y in range(start, stop):
        for g in range(ng):
            for x in range(w):
                s = np.float32(0.0)
                n = 0
                for yy in range(y, min(y + 2, h)):
                    for xx in range(x, min(x + 2, w)):
                        s += a[g, yy, xx]
                        n += 1
                avg[g, y, x] = s / n


@nb.njit(**_OPTS)
def _dilate3(start: int, stop: int, avg: np.ndarray, out: np.ndarray) -> None:
    """(G, H, W) rows [start, stop): truncated 3x3 max."""
    ng, h, w = avg.shape
    for y in range(start, stop):
        for g in range(ng):
            for x in range(w):
                mx = avg[g, y, x]
                for yy in range(max(0, y - 1), min(h, y + 2)):
                    for xx in range(max(0, x - 1), min(w, x + 2)):
                        mx = max(mx, avg[g, yy, xx])
                out[g, y, x] = mx


def _avg2_dilate3(a: np.ndarray, out: np.ndarray | None = None, scratch: np.ndarray | None = None) -> np.ndarray:
    """(G, H, W) float32: mean over the truncated 2x2 block [y, y+1] x [x, x+1], then truncated 3x3 max
    (into ``out``; ``scratch``: a (G, H, W) float32 array for the means, may be ``a`` itself)."""
    a = np.ascontiguousarray(a, dtype=np.float32)
    avg = np.empty_like(a) if scratch is None or scratch is a else scratch
    if out is None:
        out = np.empty_like(a)
    run(_avg2, a.shape[1], a, avg)
    run(_dilate3, a.shape[1], avg, out)
    return out


@nb.njit(**_OPTS)
def _block_stats(start: int, stop: int, a: np.ndarray, gstart: np.ndarray, base: np.ndarray, out: np.ndarray) -> None:
    """(C, H, W) prefiltered means -> group-averaged local statistics k = 0..3 added to channels
    base[k] + g of out (N, H, W) float32 (zeroed):

    [0] mean over the truncated 7x7 window; [1] its unbiased (n-1) std, two-pass
    (deviations from the window mean, accurate for large world coordinates);
    [2] mean |a_j - mean_3x3| over the truncated 3x3 window; [3] gradient
    energy (gx^2 + gy^2)/2 with Prewitt-style gx = sum_dy (a[y+dy, x+1] -
    a[y+dy, x-1]) / 9, gy likewise, coordinates clamped to the image.
    """
    prefer_512_bit()
    nc, h, w = a.shape
    ng = gstart.shape[0] - 1
    R7 = BLOCK7_RADIUS
    for y in range(start, stop):
        pad = np.zeros(w + 2 * R7, np.float32)
        mu = np.empty(w, np.float32)
        acc = np.empty(w, np.float32)
        cnt = np.empty(w, np.float32)
        dr = np.empty(w, np.float32)
        for g in range(ng):
            inv_c = np.float32(1.0) / np.float32(gstart[g + 1] - gstart[g])
            for c in range(gstart[g], gstart[g + 1]):
                for r, kmean, kdev in ((R7, 0, 1), (1, -1, 2)):
                    t0 = max(0, y - r)
                    t1 = min(h, y + r + 1)
                    # window mean (vertical then horizontal sums, fixed order)
                    for x in range(w + 2 * r):
                        pad[x] = 0.0
                    seg = pad[r:r + w]
                    for t in range(t0, t1):
                        src = a[c, t]
                        for x in range(w):
                            seg[x] += src[x]
                    for x in range(w):
                        acc[x] = pad[x]
                    for k in range(1, 2 * r + 1):
                        for x in range(w):
                            acc[x] += pad[x + k]
                    for x in range(w):
                        cnt[x] = np.float32((t1 - t0) * (min(x + r, w - 1) - max(x - r, 0) + 1))
                        mu[x] = acc[x] / cnt[x]
                        acc[x] = 0.0
                    # second pass: squared (7x7) or absolute (3x3) deviations from the window mean
                    for t in range(t0, t1):
                        src = a[c, t]
                        for dx in range(-r, r + 1):
                            x0 = max(0, -dx)
                            x1 = min(w, w - dx)
                            s_src = src[x0 + dx:x1 + dx]
                            s_mu = mu[x0:x1]
                            s_acc = acc[x0:x1]
                            if kdev == 1:
                                for x in range(x1 - x0):
                                    d = s_src[x] - s_mu[x]
                                    s_acc[x] += d * d
                            else:
                                for x in range(x1 - x0):
                                    s_acc[x] += abs(s_src[x] - s_mu[x])
                    dst = out[base[kdev] + g, y]
                    if kdev == 1:
                        dmean = out[base[0] + g, y]
                        for x in range(w):
                            dmean[x] += mu[x] * inv_c
                            dst[x] += np.sqrt(acc[x] / max(cnt[x] - np.float32(1.0), np.float32(1.0))) * inv_c
                    else:
                        for x in range(w):
                            dst[x] += acc[x] / cnt[x] * inv_c
                # gradient
                ym = max(y - 1, 0)
                yp = min(y + 1, h - 1)
                for x in range(w):
                    acc[x] = 0.0
                for dd in range(-1, 2):
                    src = a[c, min(max(y + dd, 0), h - 1)]
                    acc[0] += src[min(1, w - 1)] - src[0]
                    for x in range(1, w - 1):
                        acc[x] += src[x + 1] - src[x - 1]
                    if w > 1:
                        acc[w - 1] += src[w - 1] - src[w - 2]
                ra = a[c, yp]
                rb = a[c, ym]
                for x in range(w):
                    dr[x] = ra[x] - rb[x]
                dst = out[base[3] + g, y]
                for x in range(w):
                    gy = (dr[max(x - 1, 0)] + dr[x]) + dr[min(x + 1, w - 1)]
                    gx = acc[x] / np.float32(9.0)
                    gy = gy / np.float32(9.0)
                    dst[x] += np.float32(0.5) * (gx * gx + gy * gy) * inv_c


#: First channel of each _block_stats statistic in the 36 secondary features (mean, std, 3x3 deviation, gradient)
_BLOCK_BASE = np.array([15, 20, 25, 31], np.int64)


@nb.njit(**_OPTS)
def _group_mean(start: int, stop: int, a: np.ndarray, gstart: np.ndarray, take_sqrt: bool,
                out: np.ndarray) -> None:
    """Items (group, row) [start, stop) of out (G, H, W), zeroed: mean over each group's channels of
    a (C, H, W) (of sqrt(max(a, 0)) if take_sqrt)."""
    prefer_512_bit()
    nc, h, w = a.shape
    for item in range(start, stop):
        g = item // h
        y = item % h
        inv_c = np.float32(1.0) / np.float32(gstart[g + 1] - gstart[g])
        dst = out[g, y]
        for c in range(gstart[g], gstart[g + 1]):
            src = a[c, y]
            if take_sqrt:
                for x in range(w):
                    dst[x] += np.sqrt(max(src[x], np.float32(0.0))) * inv_c
            else:
                for x in range(w):
                    dst[x] += src[x] * inv_c


def _group_mean_planar(a: np.ndarray, gstart: np.ndarray, take_sqrt: bool, out: np.ndarray | None = None) -> np.ndarray:
    """(C, H, W) -> (G, H, W) float32: mean over each group's channels (of sqrt(max(a, 0)) if take_sqrt),
    into ``out`` (any contents) if given."""
    a = np.ascontiguousarray(a, dtype=np.float32)
    ng = gstart.shape[0] - 1
    if out is None:
        out = np.zeros((ng,) + a.shape[1:], np.float32)
    else:
        out[...] = 0.0
    run(_group_mean, ng * a.shape[1], a, np.ascontiguousarray(gstart, dtype=np.int64), bool(take_sqrt), out)
    return out


def sampling_rate(spp: float | np.ndarray) -> np.ndarray | np.float32:
    """The sampling-rate feature 1/spp, per pixel for an (H, W) count map (float32)."""
    return (1.0 / np.asarray(spp, np.float64)).astype(np.float32)


def secondary_planar(raw: np.ndarray, m: np.ndarray, v: np.ndarray, spp: float | np.ndarray,
                     gstart: np.ndarray, out: np.ndarray | None = None, scratch: np.ndarray | None = None,
                     mad: str = "group") -> np.ndarray:
    """Planar version of secondary_features: (C, H, W) float32 inputs -> (36, H, W) float32.

    ``mad``: FeatureConfig.mad, "group" (ours) or "per_channel" (mad_per_channel).

    ``spp``: samples per pixel, a number (uniform) or an (H, W) per-pixel count map.
    ``out``: a C-contiguous (36, H, W) float32 array to write into; ``scratch``: a C-contiguous
    (>= C + G, H, W) float32 array for the MAD estimate (any contents, overwritten).
    """
    nc, h, w = m.shape
    ng = gstart.shape[0] - 1
    if out is None:
        out = np.empty((36, h, w), np.float32)
    if scratch is None:
        scratch = np.empty((nc + ng, h, w), np.float32)
    gstart = np.ascontiguousarray(gstart, dtype=np.int64)
    wait_for("secondary")  # a cold cache's compile helper may be compiling these kernels
    if mad == "per_channel":
        mad_per_channel(raw, gstart, out=out[0:5])
    elif mad == "group":
        mad_c, gm = scratch[:nc], scratch[nc:nc + ng]
        _group_mean_planar(_mad_raw(raw, out=mad_c), gstart, False, out=gm)
        _avg2_dilate3(gm, out=out[0:5], scratch=scratch[:ng])  # the MAD channels are free again
    else:
        raise ValueError(f"mad must be 'group' or 'per_channel', got {mad!r}")
    _group_mean_planar(m, gstart, False, out=out[5:10])
    _group_mean_planar(v, gstart, True, out=out[10:15])
    out[15:30] = 0.0
    out[31:36] = 0.0
    run(_block_stats, h, np.ascontiguousarray(m, dtype=np.float32), gstart, _BLOCK_BASE, out)
    out[30] = sampling_rate(spp)
    return out


def secondary_features(raw_mean: np.ndarray, mean: np.ndarray, var: np.ndarray, spp: float | np.ndarray,
                       group_sizes: tuple[int, ...]) -> np.ndarray:
    """(H, W, 36) float32 secondary features, channels.SECONDARY_FEATURE_NAMES order.

    raw_mean: (H, W, C) unfiltered feature means (MAD noise estimate only);
    mean, var: (H, W, C) prefiltered means and variances; C = sum(group_sizes)
    with five groups in channels.SECONDARY_GROUPS order.
    """
    if len(group_sizes) != 5:
        raise ValueError(f"expected 5 feature groups, got {len(group_sizes)}")
    gstart = np.concatenate([[0], np.cumsum(group_sizes)]).astype(np.int64)
    out = secondary_planar(to_planar(raw_mean), to_planar(mean), to_planar(var), spp, gstart)
    return to_hwc(out)
