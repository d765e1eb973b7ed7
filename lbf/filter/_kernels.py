"""numba kernels behind lbf.filter.torch_filter's default backend: the filter at N chosen pixels.

The training filter (:func:`pixels_forward`) reads one packed copy of an image (:func:`pack_image`): per image
row, the 20 channels a neighbour contributes (13 features, colour, colour variance, an inside-the-image mask)
as contiguous rows of a padded width, so a window row of a centre pixel is LANES-aligned contiguous runs,
no bounds checks, and the lane loop is branch-free (the cutoff is a select, neighbours outside the image or
the window get weight 0 from the masks). One pass per pixel computes the output and, when a gradient is
wanted, the moments the backward needs,

    S_t = Σ_j w_ij·D_t(i,j),   M_tc = Σ_j w_ij·D_t(i,j)·(c̄_jc − c̄_ic)      (t over θ, c over colour),

so the backward is a small product per pixel (torch_filter): ∂L/∂θ_t = −(1/W) Σ_c g_c (M_tc − S_t (ĉ_c − c̄_ic)),
no second pass over the window and no exp recomputed. Per-lane partial sums stay in a per-pixel scratch
and are reduced in float64 at the end of the pixel. float32: the degree-5 polynomial exp of the inference
filter (lbf.filter.fast) and 512-bit vectors (its per-function attribute); float64 (the gradient tests):
libm's exp. The pixels are cut into chunks run on lbf._parallel's threads (serial nogil kernels, no parfor:
compile time). The planar (C, H, W) arrays of the image are still used by :func:`nlm_distance`.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit, prange, types
from numba.extending import overload

from lbf.filter.fast import _exp_neg5, _prefer_512_bit
from lbf.filter_inputs import FEATURE_CHANNELS, group_slices

#: A window row is processed in chunks of CHUNK lanes (one chunk for r <= 31; 55 real lanes at r = 27), and the
#: packed image is stored as overlapping blocks of BLOCK = 2·CHUNK columns starting every CHUNK columns, so a
#: chunk starting at any column lies inside one block. Both are compile-time constants: the block's channel
#: rows and the per-lane sums are then addressed as one pointer + constant + 4·k in the vector loop (one
#: pointer group each, so LLVM needs no more than a couple of run-time alias checks to vectorise).
CHUNK = 64
BLOCK = 2 * CHUNK
#: Channels of the packed image: features, colour (the value averaged), the colour term's variance, mask (1
#: inside the image, 0 in padding), the colour the colour term compares (= colour for "linear",
#: lbf.filter.config.distance_color).
P_F, P_C, P_V, P_M, P_D = 0, FEATURE_CHANNELS, FEATURE_CHANNELS + 3, FEATURE_CHANNELS + 6, FEATURE_CHANNELS + 7
P_NCH = FEATURE_CHANNELS + 10
# the kernels hard-code the SECONDARY_GROUPS layout of the 13 feature channels: 3, 3, 3, 3, 1
assert [(sl.start, sl.stop) for sl in group_slices().values()] == [(0, 3), (3, 6), (6, 9), (9, 12), (12, 13)]


def exp_neg(e):
    """exp(−e): the vectorisable degree-5 polynomial for float32 (lbf.filter.fast), libm for float64."""
    return math.exp(-e)


@overload(exp_neg, inline="always")
def _exp_neg_overload(e):
    if e == types.float32:
        return lambda e: _exp_neg5(e)
    return lambda e: math.exp(-e)


def row_chunks(radius: int) -> int:
    """CHUNK-lane chunks of one window row (2r+1 lanes)."""
    return -(-(2 * radius + 1) // CHUNK)


def pack_image(col: np.ndarray, cvar: np.ndarray, feat: np.ndarray, radius: int,
               dcol: np.ndarray | None = None) -> np.ndarray:
    """(H, NB, P_NCH, BLOCK) packed copy of planar col/cvar (3, H, W), feat (13, H, W), their dtype; ``cvar`` is
    the colour term's variance and ``dcol`` (3, H, W) the colour it compares (None: ``col``).

    Padded column u = image column + r (the padding: features and colour 0, variance 1, mask 0); block b holds
    padded columns [b·CHUNK, b·CHUNK + BLOCK), enough blocks that the window row of every centre, row_chunks(r)
    chunks from padded column x (= x + r − r), lies inside them."""
    h, w = col.shape[1], col.shape[2]
    nb = (w - 1 + CHUNK * (row_chunks(radius) - 1)) // CHUNK + 1
    wp = nb * CHUNK + CHUNK
    flat = np.zeros((h, P_NCH, wp), col.dtype)
    xs = slice(radius, min(wp, radius + w))
    flat[:, P_F:P_F + FEATURE_CHANNELS, xs] = np.moveaxis(feat, 1, 0)[..., :xs.stop - radius]
    flat[:, P_C:P_C + 3, xs] = np.moveaxis(col, 1, 0)[..., :xs.stop - radius]
    flat[:, P_V:P_V + 3, :] = 1
    flat[:, P_V:P_V + 3, xs] = np.moveaxis(cvar, 1, 0)[..., :xs.stop - radius]
    flat[:, P_M, xs] = 1
    flat[:, P_D:P_D + 3, xs] = np.moveaxis(col if dcol is None else dcol, 1, 0)[..., :xs.stop - radius]
    pk = np.empty((h, nb, P_NCH, BLOCK), col.dtype)
    for b in range(nb):
        pk[:, b] = flat[:, :, b * CHUNK:b * CHUNK + BLOCK]
    return pk


def pack_positions(offset: np.ndarray, radius: int) -> np.ndarray:
    """(H, NB, 2, BLOCK) copy of planar screen offsets (2, H, W) in pack_image's block layout (0 in the padding),
    for the "mean_position" spatial term."""
    h, w = offset.shape[1], offset.shape[2]
    nb = (w - 1 + CHUNK * (row_chunks(radius) - 1)) // CHUNK + 1
    wp = nb * CHUNK + CHUNK
    flat = np.zeros((h, 2, wp), offset.dtype)
    xs = slice(radius, min(wp, radius + w))
    flat[:, :, xs] = np.moveaxis(offset, 1, 0)[..., :xs.stop - radius]
    pp = np.empty((h, nb, 2, BLOCK), offset.dtype)
    for b in range(nb):
        pp[:, b] = flat[:, :, b * CHUNK:b * CHUNK + BLOCK]
    return pp


#: Variants of the colour term (an int so the kernels specialise on it): bilateral λ·C (no θ),
#: bilateral_color θ6·λ·C, nlm θ6·d²_nlm.
V_BILATERAL, V_COLOR, V_NLM = 0, 1, 2


@njit(inline="always", fastmath=True, error_model="numpy")
def _window_chunk(seg, nd, acc, cen, th, lanef, lam, cutoff, dy2, kbase, nreal, variant, grad, pseg, dyf, meanpos):
    """Add CHUNK neighbours of one window row to the per-lane sums ``acc`` (flat, rows of CHUNK: W, Σw·c̄ (3),
    then per θ t: S_t, M_t0..M_t2).

    seg: flat view of a packed block from the chunk's first column (channel q of lane k at q·BLOCK + k);
    nd: the chunk's nlm distances (nlm only); cen: the centre's 13 features, 13 coefficients 1/max(floor, σ²),
    colour (3), colour-term variance + eps (3), compared colour (3); th: θ of the pixel (K); lanef[k] = k in
    the dtype; dy2 = dy², lane k is horizontal offset k + kbase, real for k < nreal. Branch-free: variant and
    grad are constants after inlining.
    meanpos (a constant too): the spatial distance is of the mean sample positions, p_j − p_i = offset + the
    neighbour's screen offset (pseg: the packed positions from the chunk's first column; x of lane k at k, y at
    BLOCK + k) − the centre's (cen[35], cen[36]); dyf the vertical offset."""
    zero = cutoff - cutoff
    f0, f1, f2, f3, f4, f5, f6, f7, f8, f9, f10, f11, f12 = (cen[0], cen[1], cen[2], cen[3], cen[4], cen[5],
                                                             cen[6], cen[7], cen[8], cen[9], cen[10], cen[11],
                                                             cen[12])
    a0, a1, a2, a3, a4, a5, a6, a7, a8, a9, a10, a11, a12 = (cen[13], cen[14], cen[15], cen[16], cen[17],
                                                             cen[18], cen[19], cen[20], cen[21], cen[22],
                                                             cen[23], cen[24], cen[25])
    ci0, ci1, ci2, vi0, vi1, vi2 = cen[26], cen[27], cen[28], cen[29], cen[30], cen[31]
    ui0, ui1, ui2 = cen[32], cen[33], cen[34]
    t0, t1, t2, t3, t4, t5 = th[0], th[1], th[2], th[3], th[4], th[5]
    t6 = th[6] if variant != V_BILATERAL else zero
    for k in range(CHUNK):
        # squared feature distances per group, scaled by the centre's coefficients
        d = f0 - seg[(P_F + 0) * BLOCK + k]
        g1 = a0 * d * d
        d = f1 - seg[(P_F + 1) * BLOCK + k]
        g1 += a1 * d * d
        d = f2 - seg[(P_F + 2) * BLOCK + k]
        g1 += a2 * d * d
        d = f3 - seg[(P_F + 3) * BLOCK + k]
        g2 = a3 * d * d
        d = f4 - seg[(P_F + 4) * BLOCK + k]
        g2 += a4 * d * d
        d = f5 - seg[(P_F + 5) * BLOCK + k]
        g2 += a5 * d * d
        d = f6 - seg[(P_F + 6) * BLOCK + k]
        g3 = a6 * d * d
        d = f7 - seg[(P_F + 7) * BLOCK + k]
        g3 += a7 * d * d
        d = f8 - seg[(P_F + 8) * BLOCK + k]
        g3 += a8 * d * d
        d = f9 - seg[(P_F + 9) * BLOCK + k]
        g4 = a9 * d * d
        d = f10 - seg[(P_F + 10) * BLOCK + k]
        g4 += a10 * d * d
        d = f11 - seg[(P_F + 11) * BLOCK + k]
        g4 += a11 * d * d
        d = f12 - seg[(P_F + 12) * BLOCK + k]
        g5 = a12 * d * d
        dx = lanef[k] + kbase  # (an int + a float32 would be a float64)
        if meanpos:
            ddx = dx + (pseg[k] - cen[35])  # p_j − p_i
            ddy = dyf + (pseg[BLOCK + k] - cen[36])
            s2 = ddx * ddx + ddy * ddy
        else:
            s2 = dy2 + dx * dx
        cj0 = seg[(P_C + 0) * BLOCK + k]
        cj1 = seg[(P_C + 1) * BLOCK + k]
        cj2 = seg[(P_C + 2) * BLOCK + k]
        e = t0 * s2 + t1 * g1 + t2 * g2 + t3 * g3 + t4 * g4 + t5 * g5
        if variant == V_NLM:
            g6 = nd[k]
            e += t6 * g6
        else:
            d = ui0 - seg[(P_D + 0) * BLOCK + k]
            cd = d * d / (vi0 + seg[(P_V + 0) * BLOCK + k])
            d = ui1 - seg[(P_D + 1) * BLOCK + k]
            cd += d * d / (vi1 + seg[(P_V + 1) * BLOCK + k])
            d = ui2 - seg[(P_D + 2) * BLOCK + k]
            cd += d * d / (vi2 + seg[(P_V + 2) * BLOCK + k])
            g6 = lam * cd
            e += (t6 * g6) if variant == V_COLOR else g6
        wk = exp_neg(e) if e < cutoff else zero
        # the mask in the kernel's dtype (a float32 times an int literal's 1 would make w, and every sum of it,
        # float64: converted per accumulator and lane, twice the cost of a pair with the gradient)
        wk = wk * (seg[P_M * BLOCK + k] if k < nreal else zero)
        acc[k] += wk
        acc[CHUNK + k] += wk * cj0
        acc[2 * CHUNK + k] += wk * cj1
        acc[3 * CHUNK + k] += wk * cj2
        if grad:
            dc0 = cj0 - ci0
            dc1 = cj1 - ci1
            dc2 = cj2 - ci2
            _moment(acc, 4 * CHUNK + k, wk * s2, dc0, dc1, dc2)
            _moment(acc, 8 * CHUNK + k, wk * g1, dc0, dc1, dc2)
            _moment(acc, 12 * CHUNK + k, wk * g2, dc0, dc1, dc2)
            _moment(acc, 16 * CHUNK + k, wk * g3, dc0, dc1, dc2)
            _moment(acc, 20 * CHUNK + k, wk * g4, dc0, dc1, dc2)
            _moment(acc, 24 * CHUNK + k, wk * g5, dc0, dc1, dc2)
            if variant != V_BILATERAL:
                _moment(acc, 28 * CHUNK + k, wk * g6, dc0, dc1, dc2)


@njit(inline="always", fastmath=True, error_model="numpy")
def _moment(acc, i, wd, dc0, dc1, dc2):
    """acc[i] += w·D, acc[i + CHUNK·(1 + c)] += w·D·Δc̄_c."""
    acc[i] += wd
    acc[i + CHUNK] += wd * dc0
    acc[i + 2 * CHUNK] += wd * dc1
    acc[i + 3 * CHUNK] += wd * dc2


@njit(inline="always", fastmath=True, error_model="numpy")
def _pixels(start, stop, pk, ys, xs, theta, radius, lam, floor, eps, cutoff, fvar, ndist, out, den, mom,
            variant, grad, pp, meanpos):
    """Pixels [start, stop) of the variant kernels below (their shared body)."""
    h, nb = pk.shape[0], pk.shape[1]
    nth = theta.shape[1]
    nacc = 4 + 4 * nth if grad else 4
    nch = -(-(2 * radius + 1) // CHUNK)
    dt = theta.dtype
    acc = np.empty(nacc * CHUNK, dt)
    cen = np.empty(37, dt)
    lanef = np.arange(CHUNK).astype(dt)
    flat = pk.reshape(h * nb * P_NCH * BLOCK)
    pflat = pp.reshape(pp.size)
    ndf = ndist.reshape(ndist.size)
    nd_row = nch * CHUNK
    for n in range(start, stop):
        y, x = ys[n], xs[n]
        u = x + radius  # padded column of the centre: in block min(u // CHUNK, nb − 1) (the last block is 2 chunks)
        b = min(u // CHUNK, nb - 1)
        cb = b * P_NCH * BLOCK + u - b * CHUNK
        for q in range(FEATURE_CHANNELS):
            cen[q] = flat[(y * nb * P_NCH + P_F + q) * BLOCK + cb]
            cen[13 + q] = 1.0 / max(floor, fvar[q, y, x])
        for c in range(3):
            cen[26 + c] = flat[(y * nb * P_NCH + P_C + c) * BLOCK + cb]
            cen[29 + c] = flat[(y * nb * P_NCH + P_V + c) * BLOCK + cb] + eps
            cen[32 + c] = flat[(y * nb * P_NCH + P_D + c) * BLOCK + cb]
        if meanpos:
            pb = b * 2 * BLOCK + u - b * CHUNK
            cen[35] = pflat[y * nb * 2 * BLOCK + pb]
            cen[36] = pflat[y * nb * 2 * BLOCK + pb + BLOCK]
        else:
            cen[35] = 0.0
            cen[36] = 0.0
        th = theta[n]
        for i in range(nacc * CHUNK):
            acc[i] = 0.0
        for dy in range(max(-radius, -y), min(radius, h - 1 - y) + 1):
            dy2 = dt.type(dy * dy)
            dyf = dt.type(dy)
            r = dy + radius
            for c in range(nch):
                s = x + c * CHUNK  # padded column of the chunk's first lane
                base = ((y + dy) * nb + s // CHUNK) * P_NCH * BLOCK + s % CHUNK
                seg = flat[base:base + P_NCH * BLOCK]
                if meanpos:
                    pbase = ((y + dy) * nb + s // CHUNK) * 2 * BLOCK + s % CHUNK
                    pseg = pflat[pbase:pbase + 2 * BLOCK]
                else:
                    pseg = pflat[0:1]
                if variant == V_NLM:
                    o = (n * (2 * radius + 1) + r) * nd_row + c * CHUNK
                    nd = ndf[o:o + CHUNK]
                else:
                    nd = ndf[0:CHUNK]
                _window_chunk(seg, nd, acc, cen, th, lanef, lam, cutoff, dy2, dt.type(c * CHUNK - radius),
                              2 * radius + 1 - c * CHUNK, variant, grad, pseg, dyf, meanpos)
        for i in range(nacc):
            t = 0.0
            for k in range(CHUNK):
                t += acc[i * CHUNK + k]
            if i == 0:
                den[n] = t
            elif i < 4:
                out[n, i - 1] = t / den[n]
            else:
                mom[n, (i - 4) // 4, (i - 4) % 4] = t


@njit(inline="always", fastmath=True, error_model="numpy")
def _dispatch(start, stop, pk, ys, xs, theta, radius, lam, floor, eps, cutoff, fvar, ndist, out, den, mom, grad,
              pp, meanpos, variant):
    """_pixels with grad and meanpos as compile-time constants (four specialised copies per variant)."""
    if meanpos:
        if grad:
            _pixels(start, stop, pk, ys, xs, theta, radius, lam, floor, eps, cutoff, fvar, ndist, out, den, mom,
                    variant, True, pp, True)
        else:
            _pixels(start, stop, pk, ys, xs, theta, radius, lam, floor, eps, cutoff, fvar, ndist, out, den, mom,
                    variant, False, pp, True)
    elif grad:
        _pixels(start, stop, pk, ys, xs, theta, radius, lam, floor, eps, cutoff, fvar, ndist, out, den, mom,
                variant, True, pp, False)
    else:
        _pixels(start, stop, pk, ys, xs, theta, radius, lam, floor, eps, cutoff, fvar, ndist, out, den, mom,
                variant, False, pp, False)


@njit(cache=True, fastmath=True, nogil=True, error_model="numpy")
def pixels_bilateral(start, stop, pk, ys, xs, theta, radius, lam, floor, eps, cutoff, fvar, ndist, out, den, mom,
                     grad, pp, meanpos):
    """The "bilateral" training filter at pixels [start, stop) of (ys, xs) with theta (N, 6): out (N, 3) the
    filtered colour, den (N,) Σ_j w_ij and, if grad, mom (N, 6, 4) [S_t, M_t0, M_t1, M_t2].

    pk: pack_image(...) (H, NB, P_NCH, BLOCK); fvar (13, H, W) feature variances; ndist unused (any (CHUNK,)
    array); scalars in theta's dtype; pp: pack_positions(...) when meanpos (the "mean_position" spatial
    term), else any (1, 1, 1, 1) array of the dtype (the same type, so the same compiled signature)."""
    _prefer_512_bit()
    _dispatch(start, stop, pk, ys, xs, theta, radius, lam, floor, eps, cutoff, fvar, ndist, out, den, mom, grad,
              pp, meanpos, V_BILATERAL)


@njit(cache=True, fastmath=True, nogil=True, error_model="numpy")
def pixels_color(start, stop, pk, ys, xs, theta, radius, lam, floor, eps, cutoff, fvar, ndist, out, den, mom,
                 grad, pp, meanpos):
    """pixels_bilateral for the "bilateral_color" variant: theta (N, 7), mom (N, 7, 4)."""
    _prefer_512_bit()
    _dispatch(start, stop, pk, ys, xs, theta, radius, lam, floor, eps, cutoff, fvar, ndist, out, den, mom, grad,
              pp, meanpos, V_COLOR)


@njit(cache=True, fastmath=True, nogil=True, error_model="numpy")
def pixels_nlm(start, stop, pk, ys, xs, theta, radius, lam, floor, eps, cutoff, fvar, ndist, out, den, mom, grad,
               pp, meanpos):
    """pixels_bilateral for the "nlm" variant: theta (N, 7), mom (N, 7, 4), ndist (N, 2r+1, row_chunks(r)·CHUNK)
    the nlm distances of each window row, zero-padded (meanpos must be False: FilterConfig refuses it)."""
    _prefer_512_bit()
    _dispatch(start, stop, pk, ys, xs, theta, radius, lam, floor, eps, cutoff, fvar, ndist, out, den, mom, grad,
              pp, False, V_NLM)


KERNELS = {"bilateral": pixels_bilateral, "bilateral_color": pixels_color, "nlm": pixels_nlm}


@njit(parallel=True, fastmath=True, cache=True, error_model="numpy")
def nlm_distance(col_pad, var_pad, pad, ys, xs, radius, patch_r, eps, out):
    """out (N, (2r+1)²) ← NL-means colour distance of pixel (ys, xs) to each window offset.

    col_pad/var_pad (3, H+2pad, W+2pad) replicate-padded, pad >= radius + patch_r."""
    win = 2 * radius + 1
    npatch = (2 * patch_r + 1) * (2 * patch_r + 1) * 3
    for n in prange(ys.shape[0]):
        y, x = ys[n] + pad, xs[n] + pad
        acc = np.zeros((win, win), out.dtype)
        for sy in range(-patch_r, patch_r + 1):
            for sx in range(-patch_r, patch_r + 1):
                for c in range(3):
                    u = col_pad[c, y + sy, x + sx]
                    v = var_pad[c, y + sy, x + sx]
                    for dy in range(-radius, radius + 1):
                        ub = col_pad[c, y + sy + dy, x + sx - radius:x + sx + radius + 1]
                        vb = var_pad[c, y + sy + dy, x + sx - radius:x + sx + radius + 1]
                        arow = acc[dy + radius]
                        for k in range(win):
                            d = u - ub[k]
                            arow[k] += (d * d - (v + min(v, vb[k]))) / (eps + v + vb[k])
        for i in range(win):
            for k in range(win):
                out[n, i * win + k] = max(0.0, acc[i, k] / npatch)
