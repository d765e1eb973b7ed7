"""Reference for A/B runs (bench/bench_filter.py --parts train --ab): the training filter's numba kernels
(lbf.filter._kernels) and their autograd wrapper (lbf.filter.torch_filter._NumbaFilterFunction) as they were
at commit 2dad96d, before issue 13's fused kernel.

Not used by lbf. Self-contained apart from the bit-cast intrinsic: the degree-7 exponential the kernels
used then is copied here, so later changes to lbf.filter.fast do not move this reference. What they did:
parallel=True/prange over the N pixels; per pixel and window row, per-row buffers of the θ-multiplied
distances from the planar (C, H, W) inputs (13 feature rows, 3 colour and 3 variance rows per window
row); the forward sums w·c; the backward recomputes every distance and weight, then dots
w·(g·(c̄_j − ĉ_i)) with each distance row.
"""
from __future__ import annotations

import math

import numpy as np
import torch
from numba import njit, prange, types
from numba.extending import overload

from lbf.filter.config import COLOR_VAR_EPS, EXPONENT_CUTOFF
from lbf.filter.fast import _bits_to_float32
from lbf.filter.torch_filter import window_offsets
from lbf.filter_inputs import FEATURE_CHANNELS, group_slices

_LOG2E = np.float32(1.4426950408889634)
_LN2 = np.float32(0.6931471805599453)
_ONE = np.float32(1.0)
_C2, _C3, _C4 = np.float32(1 / 2), np.float32(1 / 6), np.float32(1 / 24)
_C5, _C6, _C7 = np.float32(1 / 120), np.float32(1 / 720), np.float32(1 / 5040)


@njit(inline="always", fastmath=True, error_model="numpy")
def _exp_neg(e):
    """exp(−e) for float32 e: 2^n · exp(x), |x| <= ln2/2, degree-7 Taylor polynomial (lbf.filter.fast then)."""
    t = -e * _LOG2E
    n = np.floor(t + np.float32(0.5))
    x = (t - n) * _LN2
    p = _ONE + x * (_ONE + x * (_C2 + x * (_C3 + x * (_C4 + x * (_C5 + x * (_C6 + x * _C7))))))
    return p * _bits_to_float32((np.int32(n) + np.int32(127)) << np.int32(23))


def exp_neg(e):
    """exp(−e): the polynomial for float32, libm for float64."""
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


def _numba_args(img, ys, xs, theta, config, nlm) -> tuple:
    pl = img.planar
    dt = pl["color"].dtype.type
    groups = np.zeros(FEATURE_CHANNELS, np.int64)
    for k, sl in enumerate(group_slices().values()):
        groups[sl] = k
    dy, dx = window_offsets(config.radius)
    s2tab = (dy * dy + dx * dx).numpy().astype(pl["color"].dtype)
    ndist = (np.ascontiguousarray(nlm.numpy()) if nlm is not None
             else np.zeros((1, config.window ** 2), pl["color"].dtype))
    return (pl["color"], pl["color_var"], pl["features"], pl["feature_var"], groups, ys.numpy(), xs.numpy(),
            theta, config.radius, dt(config.color_coefficient), dt(config.feature_var_floor), dt(COLOR_VAR_EPS),
            dt(EXPONENT_CUTOFF), nlm is not None, config.variant == "bilateral_color", ndist, s2tab)


class OldNumbaFilterFunction(torch.autograd.Function):
    """torch_filter._NumbaFilterFunction at commit 2dad96d, on the kernels above."""

    @staticmethod
    def forward(ctx, theta, img, ys, xs, config, nlm):  # type: ignore[override]
        th = np.ascontiguousarray(theta.detach().numpy())
        args = _numba_args(img, ys, xs, th, config, nlm)
        n = ys.shape[0]
        out = np.empty((n, 3), th.dtype)
        den = np.empty(n, th.dtype)
        pixels_forward(*args, out, den)
        out_t, den_t = torch.from_numpy(out), torch.from_numpy(den)
        ctx.save_for_backward(theta, out_t, den_t, ys, xs, *(() if nlm is None else (nlm,)))
        ctx.img, ctx.config = img, config
        return out_t.clone()

    @staticmethod
    def backward(ctx, grad_out):  # type: ignore[override]
        theta, out, den, ys, xs, *rest = ctx.saved_tensors
        nlm = rest[0] if rest else None
        th = np.ascontiguousarray(theta.detach().numpy())
        args = _numba_args(ctx.img, ys, xs, th, ctx.config, nlm)
        grad = np.empty_like(th)
        pixels_backward(*args, out.numpy(), den.numpy(),
                        np.ascontiguousarray(grad_out.detach().numpy(), dtype=th.dtype), grad)
        return torch.from_numpy(grad), None, None, None, None, None


def filter_pixels(img, ys, xs, theta, config, *, color_dist=None, backend="numba"):
    """lbf.filter.torch_filter.filter_pixels's numba path as it was (same signature; ``backend`` ignored)."""
    from lbf.filter.torch_filter import nlm_color_distance

    ys, xs = ys.long().reshape(-1).contiguous(), xs.long().reshape(-1).contiguous()
    nlm = None
    if config.variant == "nlm":
        nlm = color_dist if color_dist is not None else nlm_color_distance(img, ys, xs, config)
        nlm = nlm.to(img.dtype).contiguous()
    return OldNumbaFilterFunction.apply(theta, img, ys, xs, config, nlm)
