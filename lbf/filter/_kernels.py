"""numba kernels behind lbf.filter.torch_filter's default backend: the filter at N chosen pixels.

Work on planar (C, H, W) arrays of one dtype (float32 or float64; scalars are passed in that dtype
so no silent promotion happens). Parallel over the N pixels; for one pixel the loop runs over window
rows and, innermost, over the contiguous neighbours of the row, so LLVM vectorises it.
Per-pair temporaries live in per-pixel buffers of 2r+1 values: memory does not grow with N·(2r+1)².
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit, prange, types
from numba.extending import overload

from lbf.filter.fast import _exp_neg


def exp_neg(e):
    """exp(−e): the vectorisable polynomial version for float32 (see lbf.filter.fast), libm for float64."""
    return math.exp(-e)


@overload(exp_neg, inline="always")
def _exp_neg_overload(e):
    if e == types.float32:
        return lambda e: _exp_neg(e)
    return lambda e: math.exp(-e)


@njit(cache=True, fastmath=True, inline="always", error_model="numpy")
def _row_terms(n, y, x, yj, xa, xb, col, cvar, feat, coef, groups, ngroups, s2row, ndrow, nlm, ctheta, lam, eps,
               dbuf, cbuf):
    """Fill dbuf[k, 0:m] with the θ_k-multiplied distances of pixel (y, x) to row yj, columns xa..xb-1,
    cbuf[0:m] with the θ-free colour term (bilateral; with ``ctheta`` it goes to the last dbuf row instead)."""
    m = xb - xa
    for k in range(m):
        dbuf[0, k] = s2row[k]
    for g in range(ngroups):
        for k in range(m):
            dbuf[1 + g, k] = 0.0
    for q in range(feat.shape[0]):
        fi = feat[q, y, x]
        aq = coef[q]
        fj = feat[q, yj, xa:xb]
        drow = dbuf[1 + groups[q]]
        for k in range(m):
            d = fi - fj[k]
            drow[k] += aq * d * d
    if nlm:
        drow = dbuf[1 + ngroups]
        for k in range(m):
            drow[k] = ndrow[k]
        for k in range(m):
            cbuf[k] = 0.0
    else:
        for k in range(m):
            cbuf[k] = 0.0
        for c in range(3):
            ci = col[c, y, x]
            vi = cvar[c, y, x]
            cj = col[c, yj, xa:xb]
            vj = cvar[c, yj, xa:xb]
            for k in range(m):
                d = ci - cj[k]
                cbuf[k] += lam * d * d / (eps + vi + vj[k])
        if ctheta:
            # "bilateral_color": the colour term is multiplied by the last θ, so it is a D row
            drow = dbuf[1 + ngroups]
            for k in range(m):
                drow[k] = cbuf[k]
                cbuf[k] = 0.0


@njit(cache=True, fastmath=True, inline="always", error_model="numpy")
def _centre_coefficients(feat, fvar, y, x, floor, dtype):
    """1 / max(floor, σ²) of every feature channel at the centre pixel (y, x)."""
    coef = np.empty(feat.shape[0], dtype)
    for q in range(feat.shape[0]):
        coef[q] = 1.0 / max(floor, fvar[q, y, x])
    return coef


@njit(cache=True, fastmath=True, inline="always", error_model="numpy")
def _row_exponents(theta, n, m, dbuf, cbuf, ebuf):
    """ebuf[0:m] ← cbuf + Σ_t θ[n, t]·dbuf[t]: the weight exponents of one window row."""
    for k in range(m):
        ebuf[k] = cbuf[k]
    for t in range(theta.shape[1]):
        tk = theta[n, t]
        drow = dbuf[t]
        for k in range(m):
            ebuf[k] += tk * drow[k]


@njit(parallel=True, fastmath=True, cache=True, error_model="numpy")
def pixels_forward(col, cvar, feat, fvar, groups, ys, xs, theta, radius, lam, floor, eps, cutoff,
                   nlm, ctheta, ndist, s2tab, out, den):
    """out (N, 3), den (N,) ← filter at pixels (ys, xs) with theta (N, K).

    groups (13,) int: feature channel → group index; ndist (N, (2r+1)²) nlm distances (nlm; else
    any (1, (2r+1)²) array); ctheta: the bilateral colour term is multiplied by theta[:, -1] ("bilateral_color");
    s2tab ((2r+1)²,) squared offset lengths, row-major."""
    h, w = col.shape[1], col.shape[2]
    nth = theta.shape[1]
    ngroups = nth - 1 - (1 if (nlm or ctheta) else 0)
    win = 2 * radius + 1
    for n in prange(ys.shape[0]):
        y, x = ys[n], xs[n]
        nrow = np.int64(n) if nlm else np.int64(0)
        coef = _centre_coefficients(feat, fvar, y, x, floor, theta.dtype)
        dbuf = np.empty((nth, win), theta.dtype)
        cbuf = np.empty(win, theta.dtype)
        ebuf = np.empty(win, theta.dtype)
        a0 = a1 = a2 = wsum = 0.0
        zero = cutoff - cutoff
        xa = max(0, x - radius)
        xb = min(w, x + radius + 1)
        m = xb - xa
        for dy in range(-radius, radius + 1):
            yj = y + dy
            if yj < 0 or yj >= h:
                continue
            base = (dy + radius) * win + (xa - x + radius)
            _row_terms(n, y, x, yj, xa, xb, col, cvar, feat, coef, groups, ngroups, s2tab[base:base + m],
                       ndist[nrow, base:base + m], nlm, ctheta, lam, eps, dbuf, cbuf)
            _row_exponents(theta, n, m, dbuf, cbuf, ebuf)
            c0 = col[0, yj, xa:xb]
            c1 = col[1, yj, xa:xb]
            c2 = col[2, yj, xa:xb]
            for k in range(m):
                e = ebuf[k]
                wk = exp_neg(e) if e < cutoff else zero
                wsum += wk
                a0 += wk * c0[k]
                a1 += wk * c1[k]
                a2 += wk * c2[k]
        out[n, 0] = a0 / wsum
        out[n, 1] = a1 / wsum
        out[n, 2] = a2 / wsum
        den[n] = wsum


@njit(parallel=True, fastmath=True, cache=True, error_model="numpy")
def pixels_backward(col, cvar, feat, fvar, groups, ys, xs, theta, radius, lam, floor, eps, cutoff,
                    nlm, ctheta, ndist, s2tab, out, den, grad_out, grad):
    """grad (N, K) ← ∂L/∂θ = −(1/W) Σ_j w_ij D_k(i,j) Σ_c g_c (c̄_jc − ĉ_ic), recomputing the weights."""
    h, w = col.shape[1], col.shape[2]
    nth = theta.shape[1]
    ngroups = nth - 1 - (1 if (nlm or ctheta) else 0)
    win = 2 * radius + 1
    for n in prange(ys.shape[0]):
        y, x = ys[n], xs[n]
        nrow = np.int64(n) if nlm else np.int64(0)
        coef = _centre_coefficients(feat, fvar, y, x, floor, theta.dtype)
        dbuf = np.empty((nth, win), theta.dtype)
        cbuf = np.empty(win, theta.dtype)
        ebuf = np.empty(win, theta.dtype)
        acc = np.zeros(nth, np.float64)
        zero = cutoff - cutoff
        g0, g1, g2 = grad_out[n, 0], grad_out[n, 1], grad_out[n, 2]
        o0, o1, o2 = out[n, 0], out[n, 1], out[n, 2]
        xa = max(0, x - radius)
        xb = min(w, x + radius + 1)
        m = xb - xa
        for dy in range(-radius, radius + 1):
            yj = y + dy
            if yj < 0 or yj >= h:
                continue
            base = (dy + radius) * win + (xa - x + radius)
            _row_terms(n, y, x, yj, xa, xb, col, cvar, feat, coef, groups, ngroups, s2tab[base:base + m],
                       ndist[nrow, base:base + m], nlm, ctheta, lam, eps, dbuf, cbuf)
            _row_exponents(theta, n, m, dbuf, cbuf, ebuf)
            c0 = col[0, yj, xa:xb]
            c1 = col[1, yj, xa:xb]
            c2 = col[2, yj, xa:xb]
            for k in range(m):
                e = ebuf[k]
                # weight × (g · (c̄_j − ĉ_i)); reuse ebuf for it
                wk = exp_neg(e) if e < cutoff else zero
                ebuf[k] = wk * (g0 * (c0[k] - o0) + g1 * (c1[k] - o1) + g2 * (c2[k] - o2))
            for t in range(nth):
                drow = dbuf[t]
                s = 0.0
                for k in range(m):
                    s += ebuf[k] * drow[k]
                acc[t] += s
        for t in range(nth):
            grad[n, t] = -acc[t] / den[n]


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
