"""NL-means prefilter of the geometric features (world, normal, texture 1/2, visibility).

Per feature group g with C channels, for a pixel i and each offset o in the
11x11 search window (j = i + o inside the image):

- pixel distance  d(p, o) = (1/C) sum_q (f_pq - f_(p+o)q)^2 / (1e-10 + v_pq + v_(p+o)q)
- patch distance  D(p, o) = mean of d(p', o) over the 7x7 patch p' around p
  (only pairs with p' and p'+o both inside the image are averaged)
- weight          w(p, o) = exp(-max(0, D(p, o)))
- final weight    W(i, o) = mean of w(p, o) over the 5x5 window p around i (same validity rule)

then f~_i = sum_o W f_(i+o) / sum_o W and v~_i = sum_o W v_(i+o) / sum_o W.

The variance is filtered with the *same* (not squared) weights: it stays an
estimate of the per-pixel variance of the unfiltered mean, only less noisy.
Squared weights would give the variance of the filtered value, which shrinks
with the number of similar neighbours and would make the filter's feature
normalisation (and std_block1) depend on local structure rather than on noise.
"""
from __future__ import annotations

import numba as nb
import numpy as np

from lbf._parallel import run
from lbf.features._kernels import _OPTS, to_hwc, to_planar

NLM_SEARCH_RADIUS = 5   # 11x11 search window
NLM_PATCH_RADIUS = 3    # 7x7 patches
NLM_WEIGHT_RADIUS = 2   # weights box-averaged over 5x5
#: Pixels of context one prefiltered value depends on.
PREFILTER_REACH = NLM_SEARCH_RADIUS + NLM_PATCH_RADIUS + NLM_WEIGHT_RADIUS
_STRIP = 32   # output rows per parallel work item
_BLOCK = 320  # output columns per parallel work item (keeps a tile's rows in cache)


_F0 = np.float32(0.0)
_F1 = np.float32(1.0)
_EPS = np.float32(1e-10)
_EXP_CLAMP = np.float32(32.0)
_INV32 = np.float32(1.0 / 32.0)
# 1/k for k = 2..7 as separate constants (indexing a tuple of constants costs type inference work)
_T2, _T3, _T4, _T5, _T6, _T7 = (np.float32(1.0 / k) for k in range(2, 8))


@nb.njit(inline="always", **_OPTS)
def _overlap(i: int, r: int, lo: int, hi: int) -> int:
    """Number of integers in [i-r, i+r] ∩ [lo, hi)."""
    return max(0, min(i + r + 1, hi) - max(i - r, lo))


@nb.njit(inline="always", **_OPTS)
def _exp_neg(d: np.float32) -> np.float32:
    """exp(-d) for d >= 0 with mul/add only (vectorises; numba has no SIMD exp without SVML).

    exp(-d) = (exp(-d/32))^32 with a degree-7 Taylor polynomial on [0, 1];
    relative error < 1e-5 for d <= 10; d is clamped at 32 (weight ~1e-14).
    """
    t = min(d, _EXP_CLAMP) * _INV32
    p = _F1 - t * _T7
    p = _F1 - t * _T6 * p
    p = _F1 - t * _T5 * p
    p = _F1 - t * _T4 * p
    p = _F1 - t * _T3 * p
    p = _F1 - t * _T2 * p
    p = _F1 - t * p
    p = p * p
    p = p * p
    p = p * p
    p = p * p
    return p * p


@nb.njit(**_OPTS)
def _hbox(src: np.ndarray, k: int, out: np.ndarray) -> None:
    """out[x] = src[x] + src[x + 1] + ... + src[x + k] (in that order) for x < len(out)."""
    n = out.shape[0]
    for x in range(n):
        out[x] = src[x]
    for j in range(1, k + 1):
        for x in range(n):
            out[x] += src[x + j]


@nb.njit(**_OPTS)
def _accumulate_row(wfin: np.ndarray, s0: int, s1: int, wsum: np.ndarray, acc_m: np.ndarray, acc_v: np.ndarray,
                    m: np.ndarray, v: np.ndarray, g: int, c0: int, c1: int, ty: int, tx0: int, sy: int,
                    sx0: int) -> None:
    """Add weights wfin[s0:s1] to wsum[g, ty, tx0:] and, for channels [c0, c1), the weighted
    m/v[c, sy, sx0:] to acc_m/acc_v[c, ty, tx0:] (one pixel of each pair, one row)."""
    n = s1 - s0
    wseg = wfin[s0:s1]
    ws = wsum[g, ty, tx0:tx0 + n]
    for x in range(n):
        ws[x] += wseg[x]
    for c in range(c0, c1):
        am = acc_m[c, ty, tx0:tx0 + n]
        av = acc_v[c, ty, tx0:tx0 + n]
        mb = m[c, sy, sx0:sx0 + n]
        vb = v[c, sy, sx0:sx0 + n]
        for x in range(n):
            am[x] += wseg[x] * mb[x]
            av[x] += wseg[x] * vb[x]


@nb.njit(**_OPTS)
def _pixel_distance_row(m: np.ndarray, v: np.ndarray, c0: int, c1: int, y: int, oy: int, x0: int, ox: int,
                        inv_c: np.float32, out: np.ndarray) -> None:
    """out[x] = inv_c · Σ_c (m[c,y,x0+x] − m[c,y+oy,x0+x+ox])² / (ε + v[c,y,x0+x] + v[c,y+oy,x0+x+ox]), x < len(out)."""
    nx = out.shape[0]
    for c in range(c0, c1):
        ma = m[c, y, x0:x0 + nx]
        mb = m[c, y + oy, x0 + ox:x0 + nx + ox]
        va = v[c, y, x0:x0 + nx]
        vb = v[c, y + oy, x0 + ox:x0 + nx + ox]
        for x in range(nx):
            diff = ma[x] - mb[x]
            out[x] += diff * diff / (_EPS + va[x] + vb[x])
    for x in range(nx):
        out[x] *= inv_c


@nb.njit(**_OPTS)
def _nlm(start: int, stop: int, m: np.ndarray, v: np.ndarray, gstart: np.ndarray, R: int, P: int, B: int,
         strip: int, block: int, om: np.ndarray, ov: np.ndarray) -> None:
    """Planar (C, H, W) NL-means of work items [start, stop) into om, ov; see the module docstring.

    The final weight is symmetric, W(i, o) = W(i + o, -o) (pixel pairs, patch
    and weight windows are all symmetric), so only half of the offsets are
    evaluated and each W is used for both pixels of the pair. Work items are
    tiles of strip x block output pixels (cache-sized), each computed on a
    local window with R + B + P columns of context; every sum runs in an order
    fixed per pixel, which keeps tiled results identical to untiled ones.
    """
    nc, h, w = m.shape
    ng = gstart.shape[0] - 1
    nsy = (h + strip - 1) // strip
    nsx = (w + block - 1) // block
    rows_max = strip + R + 2 * (B + P)
    M = R + B + P
    for item in range(start, stop):
        y0 = (item // nsx) * strip
        y1 = min(h, y0 + strip)
        sh = y1 - y0
        x0 = (item % nsx) * block
        x1 = min(w, x0 + block)
        bw = x1 - x0
        cx0 = max(0, x0 - M)
        lw = min(w, x1 + M) - cx0
        bx0 = x0 - cx0
        bx1 = x1 - cx0
        # dv / wimg / wrow carry zero margins of P / B columns so that horizontal
        # window sums have a fixed trip count (vectorised; margins add exact zeros)
        d = np.zeros((ng, rows_max, lw), np.float32)
        dv = np.zeros((ng, rows_max, lw + 2 * P), np.float32)
        wimg = np.zeros((ng, rows_max, lw + 2 * B), np.float32)
        wrow = np.zeros(lw + 2 * B, np.float32)
        hacc = np.zeros(lw, np.float32)
        wfin = np.zeros(lw, np.float32)
        inv_px = np.zeros(lw, np.float32)
        inv_bx = np.zeros(lw, np.float32)
        acc_m = np.empty((nc, sh, bw), np.float32)
        acc_v = np.empty((nc, sh, bw), np.float32)
        wsum = np.ones((ng, sh, bw), np.float32)  # the centre offset: weight exactly 1
        for c in range(nc):
            for yy in range(sh):
                for x in range(bw):
                    acc_m[c, yy, x] = m[c, y0 + yy, x0 + x]
                    acc_v[c, yy, x] = v[c, y0 + yy, x0 + x]
        inv_c = np.empty(ng, np.float32)
        for g in range(ng):
            inv_c[g] = _F1 / np.float32(gstart[g + 1] - gstart[g])
        for oy in range(0, R + 1):
            # p rows whose W(p, o) is needed: p in the tile, or p + o in the tile; p + o inside
            pr0 = max(0, y0 - oy)
            pr1 = min(y1, h - oy)
            if pr1 <= pr0:
                continue
            wr0 = max(0, pr0 - B)
            wr1 = min(h, pr1 + B)
            dr0 = max(0, wr0 - P)
            dr1 = min(h, wr1 + P)
            vr1 = h - oy  # valid p rows for this oy: [0, h - oy)
            for ox in range(-R, R + 1):
                if oy == 0 and ox <= 0:
                    continue
                gvc0 = max(0, -ox)  # valid p columns (image coordinates)
                gvc1 = min(w, w - ox)
                lvc0 = max(gvc0 - cx0, -ox, 0)  # ... in local coordinates, p + o inside the window
                lvc1 = min(gvc1 - cx0, lw - ox, lw)
                if lvc1 <= lvc0:
                    continue
                nx = lvc1 - lvc0
                for x in range(lw):
                    inv_px[x] = _F1 / np.float32(max(1, _overlap(cx0 + x, P, gvc0, gvc1)))
                    inv_bx[x] = _F1 / np.float32(max(1, _overlap(cx0 + x, B, gvc0, gvc1)))
                # 1. pixel distances d(p, o) on rows [dr0, dr1); zero where p + o leaves the image
                for y in range(dr0, dr1):
                    for g in range(ng):
                        drow = d[g, y - dr0]
                        for x in range(lw):
                            drow[x] = _F0
                        if y >= vr1:
                            continue
                        _pixel_distance_row(m, v, gstart[g], gstart[g + 1], y, oy, cx0 + lvc0, ox, inv_c[g],
                                            drow[lvc0:lvc1])
                # 2. vertical patch sums, rows [wr0, wr1)
                for y in range(wr0, wr1):
                    for g in range(ng):
                        out = dv[g, y - wr0, P:P + lw]
                        for x in range(lw):
                            out[x] = _F0
                        for t in range(max(y - P, dr0), min(y + P + 1, dr1)):
                            src = d[g, t - dr0]
                            for x in range(lw):
                                out[x] += src[x]
                # 3. horizontal patch sums -> patch mean -> w(p, o); zero for invalid p
                for y in range(wr0, wr1):
                    for g in range(ng):
                        out = wimg[g, y - wr0, B:B + lw]
                        for x in range(lw):
                            out[x] = _F0
                        if y >= vr1:
                            continue
                        inv_ny = _F1 / np.float32(_overlap(y, P, 0, vr1))
                        _hbox(dv[g, y - wr0], 2 * P, hacc)
                        oseg = out[lvc0:lvc1]
                        hseg = hacc[lvc0:lvc1]
                        iseg = inv_px[lvc0:lvc1]
                        for x in range(nx):
                            oseg[x] = _exp_neg(max(hseg[x] * inv_ny * iseg[x], _F0))
                # 4./5. 5x5 box of w -> W(p, o) for p rows [pr0, pr1); accumulate both pixels of each pair
                a0 = max(lvc0, bx0)  # p in the tile
                a1 = min(lvc1, bx1)
                b0 = max(lvc0, bx0 - ox)  # p + o in the tile
                b1 = min(lvc1, bx1 - ox)
                for y in range(pr0, pr1):
                    inv_ny = _F1 / np.float32(_overlap(y, B, 0, vr1))
                    in_tile = y >= y0 and a1 > a0
                    pair_in_tile = y + oy < y1 and b1 > b0
                    if not (in_tile or pair_in_tile):
                        continue
                    for g in range(ng):
                        for x in range(lw + 2 * B):
                            wrow[x] = _F0
                        for t in range(max(y - B, wr0), min(y + B + 1, wr1)):
                            src = wimg[g, t - wr0]
                            for x in range(lw + 2 * B):
                                wrow[x] += src[x]
                        _hbox(wrow, 2 * B, hacc)
                        for x in range(lw):
                            wfin[x] = hacc[x] * inv_ny * inv_bx[x]
                        if in_tile:  # p gets w · f(p + o)
                            _accumulate_row(wfin, a0, a1, wsum, acc_m, acc_v, m, v, g, gstart[g], gstart[g + 1],
                                            y - y0, a0 - bx0, y + oy, cx0 + a0 + ox)
                        if pair_in_tile:  # p + o gets w · f(p)
                            _accumulate_row(wfin, b0, b1, wsum, acc_m, acc_v, m, v, g, gstart[g], gstart[g + 1],
                                            y + oy - y0, b0 + ox - bx0, y, cx0 + b0)
        for g in range(ng):
            for c in range(gstart[g], gstart[g + 1]):
                for yy in range(sh):
                    for x in range(bw):
                        om[c, y0 + yy, x0 + x] = acc_m[c, yy, x] / wsum[g, yy, x]
                        ov[c, y0 + yy, x0 + x] = acc_v[c, yy, x] / wsum[g, yy, x]


def nlm_prefilter(mean: np.ndarray, var: np.ndarray, group_sizes: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
    """NL-means prefilter of stacked feature groups.

    mean, var: (H, W, C) float32, C = sum(group_sizes); channels of group g are
    consecutive and share g's patch distance. Returns (mean, var) (H, W, C)
    float32. The centre offset always has weight > 0, so no division by zero.
    """
    if mean.shape != var.shape or mean.ndim != 3 or mean.shape[-1] != sum(group_sizes):
        raise ValueError(f"mean {mean.shape} / var {var.shape} do not match groups {group_sizes}")
    gstart = np.concatenate([[0], np.cumsum(group_sizes)]).astype(np.int64)
    om, ov = nlm_prefilter_planar(to_planar(mean), to_planar(var), gstart)
    return to_hwc(om), to_hwc(ov)


def nlm_prefilter_planar(m: np.ndarray, v: np.ndarray, gstart: np.ndarray, *, strip: int = _STRIP,
                         block: int = _BLOCK) -> tuple[np.ndarray, np.ndarray]:
    """Planar (C, H, W) float32 version; gstart (G+1,) int64 first channel of each group.

    Work items are tiles of ``strip`` x ``block`` output pixels (the result does not depend on them)."""
    m = np.ascontiguousarray(m, dtype=np.float32)
    v = np.ascontiguousarray(v, dtype=np.float32)
    gstart = np.ascontiguousarray(gstart, dtype=np.int64)
    om = np.empty_like(m)
    ov = np.empty_like(v)
    h, w = m.shape[1:]
    items = -(-h // strip) * -(-w // block)
    run(_nlm, items, m, v, gstart, NLM_SEARCH_RADIUS, NLM_PATCH_RADIUS, NLM_WEIGHT_RADIUS, strip, block, om, ov)
    return om, ov
