"""NL-means prefilter of the geometric features (world, normal, texture 1/2, visibility).

Per feature group g with C channels, for a pixel i and each offset o in the
11x11 search window (j = i + o inside the image):

- pixel distance  d(p, o) = (1/C) sum_q (f_pq - f_(p+o)q)^2 / (1e-10 + v_pq + v_(p+o)q)
- patch distance  D(p, o) = mean of d(p', o) over the 7x7 patch p' around p
  (only pairs with p' and p'+o both inside the image are averaged)
- weight          w(p, o) = exp(-max(0, D(p, o)))
- final weight    W(i, o) = mean of w(p, o) over the 5x5 window p around i (same validity rule)

then f~_i = sum_o W f_(i+o) / sum_o W and v~_i = sum_o W v_(i+o) / sum_o W.

``count_outside`` (FeatureConfig.prefilter_count_outside, the LBF authors' code): the patch and weight means
divide by the full 49 and 25 instead, the pairs with a pixel outside the image counted with 0.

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
from lbf.features._kernels import _OPTS, prefer_512_bit, to_hwc, to_planar


NLM_SEARCH_RADIUS = 5   # 11x11 search window
NLM_PATCH_RADIUS = 3    # 7x7 patches
NLM_WEIGHT_RADIUS = 2   # weights box-averaged over 5x5
#: Pixels of context one prefiltered value depends on.
PREFILTER_REACH = NLM_SEARCH_RADIUS + NLM_PATCH_RADIUS + NLM_WEIGHT_RADIUS
#: Output rows and columns of a parallel work item. Wide, tall tiles: a tile recomputes the distances and
#: patch weights of its R + B + P margin, which at 32 x 320 was ~1.5x the pixels it outputs; 64 x 1280 made
#: the prefilter 1.3-1.5x faster at 720p (docs/benchmarks.md, "prefilter tiles"), same bits (the result does
#: not depend on the tiling). Scratch per thread: ~11 MB.
_STRIP = 64
_BLOCK = 1280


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
def _accumulate_row(wfin: np.ndarray, s0: int, s1: int, wsum: np.ndarray, acc_m: np.ndarray, acc_v: np.ndarray,
                    m: np.ndarray, v: np.ndarray, g: int, c0: int, c1: int, ty: int, tx0: int, sy: int,
                    sx0: int) -> None:
    """Add weights wfin[s0:s1] to wsum[g, ty, tx0:] and, for channels [c0, c1), the weighted
    m/v[c, sy, sx0:] to acc_m/acc_v[c, ty, tx0:] (one pixel of each pair, one row)."""
    prefer_512_bit()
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
def _distance_row(m: np.ndarray, v: np.ndarray, c0: int, nch: int, y: int, oy: int, x0: int, ox: int,
                  inv_c: np.float32, out: np.ndarray) -> None:
    """out[x] = inv_c · Σ_c (m[c,y,x0+x] − m[c,y+oy,x0+x+ox])² / (ε + v[c,y,x0+x] + v[c,y+oy,x0+x+ox]), x < len(out),
    channels c0 .. c0 + nch - 1 summed in order (one pass for nch 1 or 3)."""
    prefer_512_bit()
    nx = out.shape[0]
    if nch == 3:
        ma0 = m[c0, y, x0:x0 + nx]
        mb0 = m[c0, y + oy, x0 + ox:x0 + nx + ox]
        va0 = v[c0, y, x0:x0 + nx]
        vb0 = v[c0, y + oy, x0 + ox:x0 + nx + ox]
        ma1 = m[c0 + 1, y, x0:x0 + nx]
        mb1 = m[c0 + 1, y + oy, x0 + ox:x0 + nx + ox]
        va1 = v[c0 + 1, y, x0:x0 + nx]
        vb1 = v[c0 + 1, y + oy, x0 + ox:x0 + nx + ox]
        ma2 = m[c0 + 2, y, x0:x0 + nx]
        mb2 = m[c0 + 2, y + oy, x0 + ox:x0 + nx + ox]
        va2 = v[c0 + 2, y, x0:x0 + nx]
        vb2 = v[c0 + 2, y + oy, x0 + ox:x0 + nx + ox]
        for x in range(nx):
            d0 = ma0[x] - mb0[x]
            d1 = ma1[x] - mb1[x]
            d2 = ma2[x] - mb2[x]
            q = d0 * d0 / (_EPS + va0[x] + vb0[x])
            q = q + d1 * d1 / (_EPS + va1[x] + vb1[x])
            q = q + d2 * d2 / (_EPS + va2[x] + vb2[x])
            out[x] = q * inv_c
    elif nch == 1:
        ma0 = m[c0, y, x0:x0 + nx]
        mb0 = m[c0, y + oy, x0 + ox:x0 + nx + ox]
        va0 = v[c0, y, x0:x0 + nx]
        vb0 = v[c0, y + oy, x0 + ox:x0 + nx + ox]
        for x in range(nx):
            d0 = ma0[x] - mb0[x]
            out[x] = d0 * d0 / (_EPS + va0[x] + vb0[x]) * inv_c
    else:
        for x in range(nx):
            out[x] = _F0
        for c in range(c0, c0 + nch):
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
def _sum7_rows(a: np.ndarray, r: int, c: int, out: np.ndarray) -> None:
    """out[x] = a[r, c + x] + a[r + 1, c + x] + ... + a[r + 6, c + x] (in that order), x < len(out)."""
    prefer_512_bit()
    n = out.shape[0]
    r0, r1, r2, r3 = a[r, c:c + n], a[r + 1, c:c + n], a[r + 2, c:c + n], a[r + 3, c:c + n]
    r4, r5, r6 = a[r + 4, c:c + n], a[r + 5, c:c + n], a[r + 6, c:c + n]
    for x in range(n):
        out[x] = r0[x] + r1[x] + r2[x] + r3[x] + r4[x] + r5[x] + r6[x]


@nb.njit(**_OPTS)
def _sum5_rows(a: np.ndarray, r: int, out: np.ndarray) -> None:
    """out[x] = a[r, x] + ... + a[r + 4, x] (in that order), x < len(out)."""
    prefer_512_bit()
    n = out.shape[0]
    r0, r1, r2, r3, r4 = a[r, :n], a[r + 1, :n], a[r + 2, :n], a[r + 3, :n], a[r + 4, :n]
    for x in range(n):
        out[x] = r0[x] + r1[x] + r2[x] + r3[x] + r4[x]


@nb.njit(**_OPTS)
def _patch_weight(s: np.ndarray, inv_ny: np.float32, inv_px: np.ndarray, out: np.ndarray) -> None:
    """out[x] = exp(−max(0, (s[x] + ... + s[x + 6]) · inv_ny · inv_px[x])), x < len(out)."""
    prefer_512_bit()
    for x in range(out.shape[0]):
        t = s[x] + s[x + 1] + s[x + 2] + s[x + 3] + s[x + 4] + s[x + 5] + s[x + 6]
        out[x] = _exp_neg(max(t * inv_ny * inv_px[x], _F0))


@nb.njit(**_OPTS)
def _box_weight(s: np.ndarray, inv_ny: np.float32, inv_bx: np.ndarray, out: np.ndarray) -> None:
    """out[x] = (s[x] + ... + s[x + 4]) · inv_ny · inv_bx[x], x < len(out)."""
    prefer_512_bit()
    for x in range(out.shape[0]):
        out[x] = (s[x] + s[x + 1] + s[x + 2] + s[x + 3] + s[x + 4]) * inv_ny * inv_bx[x]


@nb.njit(**_OPTS)
def _nlm(start: int, stop: int, m: np.ndarray, v: np.ndarray, gstart: np.ndarray, R: int,
         strip: int, block: int, count_outside: bool, om: np.ndarray, ov: np.ndarray) -> None:
    """Planar (C, H, W) NL-means of work items [start, stop) into om, ov; see the module docstring.

    The final weight is symmetric, W(i, o) = W(i + o, -o) (pixel pairs, patch
    and weight windows are all symmetric), so only half of the offsets are
    evaluated and each W is used for both pixels of the pair. Work items are
    tiles of strip x block output pixels (cache-sized), each computed on a
    local window with R + B + P columns of context, one group at a time with
    all offsets inside the group's loop (a group's rows and accumulators stay
    in L2 across the offsets; each channel still adds its offsets in the same
    order, so the bits are those of an offset-outer loop).
    Every window sum is one expression over zero-margined row buffers (P rows
    and columns of zeros around the distances, B around the weights), adding
    its terms in an order fixed per pixel: tiled results equal untiled ones.
    """
    prefer_512_bit()
    P = NLM_PATCH_RADIUS
    B = NLM_WEIGHT_RADIUS
    nc, h, w = m.shape
    ng = gstart.shape[0] - 1
    nsx = (w + block - 1) // block
    rows_max = strip + R + 2 * (B + P)
    M = R + B + P
    # scratch for every item of this call, sized for the largest tile (allocated once: fresh memory per
    # item cost page faults); each item sets what it uses to what a fresh allocation held
    lw_max = min(w, block + 2 * M)
    d = np.empty((rows_max + 2 * P, lw_max + 2 * P), np.float32)
    wimg = np.empty((rows_max + 2 * B, lw_max + 2 * B), np.float32)
    vsum = np.empty(lw_max + 2 * P, np.float32)
    wrow = np.empty(lw_max + 2 * B, np.float32)
    wfin = np.empty(lw_max, np.float32)
    inv_px = np.empty(lw_max, np.float32)
    inv_bx = np.empty(lw_max, np.float32)
    acc_m = np.empty((nc, strip, block), np.float32)
    acc_v = np.empty((nc, strip, block), np.float32)
    wsum = np.empty((ng, strip, block), np.float32)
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
        # distances d(p, o) with P zero rows/columns around, patch weights w(p, o) with B around
        d.fill(_F0)
        wimg.fill(_F0)
        vsum.fill(_F0)
        wrow.fill(_F0)
        wfin.fill(_F0)
        wsum.fill(_F1)  # the centre offset: weight exactly 1
        for c in range(nc):
            for yy in range(sh):
                for x in range(bw):
                    acc_m[c, yy, x] = m[c, y0 + yy, x0 + x]
                    acc_v[c, yy, x] = v[c, y0 + yy, x0 + x]
        for g in range(ng):
            c0 = gstart[g]
            nch = gstart[g + 1] - c0
            inv_c = _F1 / np.float32(nch)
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
                    if count_outside:
                        for x in range(lw):
                            inv_px[x] = _F1 / np.float32(2 * P + 1)
                            inv_bx[x] = _F1 / np.float32(2 * B + 1)
                    else:
                        for x in range(lw):
                            inv_px[x] = _F1 / np.float32(max(1, _overlap(cx0 + x, P, gvc0, gvc1)))
                            inv_bx[x] = _F1 / np.float32(max(1, _overlap(cx0 + x, B, gvc0, gvc1)))
                    a0 = max(lvc0, bx0)  # p in the tile
                    a1 = min(lvc1, bx1)
                    b0 = max(lvc0, bx0 - ox)  # p + o in the tile
                    b1 = min(lvc1, bx1 - ox)
                    # 1. pixel distances on rows [dr0, dr1) (buffer row y - dr0 + P), zero where p + o is outside
                    for y in range(dr0, dr1):
                        drow = d[y - dr0 + P]
                        if y >= vr1:
                            for x in range(lw + 2 * P):
                                drow[x] = _F0
                            continue
                        for x in range(P, P + lvc0):
                            drow[x] = _F0
                        for x in range(P + lvc1, P + lw):
                            drow[x] = _F0
                        _distance_row(m, v, c0, nch, y, oy, cx0 + lvc0, ox, inv_c, drow[P + lvc0:P + lvc1])
                    for y in range(dr1 - dr0 + P, dr1 - dr0 + 2 * P):  # the zero rows below
                        for x in range(lw + 2 * P):
                            d[y, x] = _F0
                    # 2./3. patch sums (7 rows, then 7 columns) -> w(p, o) on rows [wr0, wr1); zero for invalid p
                    for y in range(wr0, wr1):
                        out = wimg[y - wr0 + B]
                        if y >= vr1:
                            for x in range(lw + 2 * B):
                                out[x] = _F0
                            continue
                        for x in range(B, B + lvc0):
                            out[x] = _F0
                        for x in range(B + lvc1, B + lw):
                            out[x] = _F0
                        _sum7_rows(d, y - dr0, P, vsum[P:P + lw])
                        inv_ny = _F1 / np.float32(2 * P + 1 if count_outside else _overlap(y, P, 0, vr1))
                        _patch_weight(vsum[lvc0:lvc1 + 2 * P], inv_ny, inv_px[lvc0:lvc1], out[B + lvc0:B + lvc1])
                    for y in range(wr1 - wr0 + B, wr1 - wr0 + 2 * B):
                        for x in range(lw + 2 * B):
                            wimg[y, x] = _F0
                    # 4./5. 5x5 box of w -> W(p, o) for p rows [pr0, pr1); accumulate both pixels of each pair
                    for y in range(pr0, pr1):
                        in_tile = y >= y0 and a1 > a0
                        pair_in_tile = y + oy < y1 and b1 > b0
                        if not (in_tile or pair_in_tile):
                            continue
                        inv_ny = _F1 / np.float32(2 * B + 1 if count_outside else _overlap(y, B, 0, vr1))
                        _sum5_rows(wimg, y - wr0, wrow[:lw + 2 * B])
                        _box_weight(wrow[:lw + 2 * B], inv_ny, inv_bx[:lw], wfin[:lw])
                        if in_tile:  # p gets w · f(p + o)
                            _accumulate_row(wfin, a0, a1, wsum, acc_m, acc_v, m, v, g, c0, c0 + nch,
                                            y - y0, a0 - bx0, y + oy, cx0 + a0 + ox)
                        if pair_in_tile:  # p + o gets w · f(p)
                            _accumulate_row(wfin, b0, b1, wsum, acc_m, acc_v, m, v, g, c0, c0 + nch,
                                            y + oy - y0, b0 + ox - bx0, y, cx0 + b0)
        for g in range(ng):
            for c in range(gstart[g], gstart[g + 1]):
                for yy in range(sh):
                    for x in range(bw):
                        om[c, y0 + yy, x0 + x] = acc_m[c, yy, x] / wsum[g, yy, x]
                        ov[c, y0 + yy, x0 + x] = acc_v[c, yy, x] / wsum[g, yy, x]


def nlm_prefilter(mean: np.ndarray, var: np.ndarray, group_sizes: tuple[int, ...], *,
                  count_outside: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """NL-means prefilter of stacked feature groups.

    mean, var: (H, W, C) float32, C = sum(group_sizes); channels of group g are
    consecutive and share g's patch distance. Returns (mean, var) (H, W, C)
    float32. The centre offset always has weight > 0, so no division by zero.
    """
    if mean.shape != var.shape or mean.ndim != 3 or mean.shape[-1] != sum(group_sizes):
        raise ValueError(f"mean {mean.shape} / var {var.shape} do not match groups {group_sizes}")
    gstart = np.concatenate([[0], np.cumsum(group_sizes)]).astype(np.int64)
    om, ov = nlm_prefilter_planar(to_planar(mean), to_planar(var), gstart, count_outside=count_outside)
    return to_hwc(om), to_hwc(ov)


def nlm_prefilter_planar(m: np.ndarray, v: np.ndarray, gstart: np.ndarray, *, strip: int = _STRIP,
                         block: int = _BLOCK, out: tuple[np.ndarray, np.ndarray] | None = None,
                         count_outside: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Planar (C, H, W) float32 version; gstart (G+1,) int64 first channel of each group.
    ``count_outside``: see the module docstring (FeatureConfig.prefilter_count_outside).

    Work items are tiles of ``strip`` x ``block`` output pixels (the result does not depend on them).
    ``out``: (mean, var) C-contiguous (C, H, W) float32 arrays to write into (not overlapping m, v)."""
    m = np.ascontiguousarray(m, dtype=np.float32)
    v = np.ascontiguousarray(v, dtype=np.float32)
    gstart = np.ascontiguousarray(gstart, dtype=np.int64)
    if out is None:
        om, ov = np.empty_like(m), np.empty_like(v)
    else:
        om, ov = out
        if om.shape != m.shape or ov.shape != v.shape or not (om.flags.c_contiguous and ov.flags.c_contiguous):
            raise ValueError(f"out arrays {om.shape}/{ov.shape} do not fit {m.shape}")
    h, w = m.shape[1:]
    items = -(-h // strip) * -(-w // block)
    run(_nlm, items, m, v, gstart, NLM_SEARCH_RADIUS, strip, block, bool(count_outside), om, ov)
    return om, ov
