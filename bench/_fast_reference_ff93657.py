"""Reference for A/B runs (bench/bench_filter.py --ab --ref ff93657): the nlm kernel of lbf.filter.fast as it
was at commit ff93657 (tiles of 8 x 512, per tile and offset the colour term on the tile plus the patch margin,
box sums, then one pass per feature channel and an accumulation pass; 256-bit, base-e degree-7 exponential).

Not used by lbf. The bilateral variants are run by the current lbf.filter.fast (apply_filter below delegates
them), so `--variants bilateral nlm --ref ff93657` times the current bilateral kernel against itself and the
old nlm kernel against the new one.
"""
from __future__ import annotations

import numpy as np
from numba import njit

from lbf.filter import fast as _fast
from lbf.filter.config import COLOR_VAR_EPS, EXPONENT_CUTOFF, FilterConfig
from lbf.filter.fast import _bits_to_float32, planar_inputs
from lbf.filter_inputs import FilterInputs
from lbf._parallel import run

NLM_TILE_H = 8
NLM_TILE_W = 512
_KERNEL_OPTS = dict(fastmath=True, cache=True, nogil=True, error_model="numpy")
_LOG2E = np.float32(1.4426950408889634)
_LN2 = np.float32(0.6931471805599453)
_ONE = np.float32(1.0)
_C2, _C3, _C4 = np.float32(1 / 2), np.float32(1 / 6), np.float32(1 / 24)
_C5, _C6, _C7 = np.float32(1 / 120), np.float32(1 / 720), np.float32(1 / 5040)


@njit(inline="always", fastmath=True, error_model="numpy")
def _exp_neg(e):
    """exp(−e) for float32 e in [−87, 87]: 2^n · exp(x), |x| <= ln2/2, degree-7 Taylor polynomial."""
    t = -e * _LOG2E
    n = np.floor(t + np.float32(0.5))
    x = (t - n) * _LN2
    p = _ONE + x * (_ONE + x * (_C2 + x * (_C3 + x * (_C4 + x * (_C5 + x * (_C6 + x * _C7))))))
    return p * _bits_to_float32((np.int32(n) + np.int32(127)) << np.int32(23))



@njit(inline="always", error_model="numpy")
def _tile_box(tile, ntx, tile_h, tile_w, h, w):
    """(y0, x0, y1, x1): rows [y0, y1) and columns [x0, x1) of work item ``tile`` in a row-major grid of
    tile_h × tile_w tiles, ntx per row, over an h × w image (edge tiles are cut at the image)."""
    y0 = (tile // ntx) * tile_h
    x0 = (tile % ntx) * tile_w
    return y0, x0, min(h, y0 + tile_h), min(w, x0 + tile_w)



# ---------------------------------------------------------------- nlm: per tile and offset

@njit(**_KERNEL_OPTS)
def _spatial_feature_term(e, theta0, feat, coef, s2, y, yj, xa, xb, ja, jb):
    """e[:xb-xa] = θ0·‖Δp‖² + Σ_q coef_q·(f_iq − f_jq)² for row y against row yj (shared by both variants)."""
    n = xb - xa
    # 1-D views indexed from 0 so LLVM sees non-negative, contiguous accesses and vectorises
    t0 = theta0[y, xa:xb]
    for k in range(n):
        e[k] = t0[k] * s2
    for q in range(feat.shape[0]):
        fi = feat[q, y, xa:xb]
        fj = feat[q, yj, ja:jb]
        cq = coef[q, y, xa:xb]
        for k in range(n):
            d = fi[k] - fj[k]
            e[k] += cq[k] * d * d


@njit(**_KERNEL_OPTS)
def _accumulate(e, col, acc, den, cutoff, ty, yj, xa, xb, ja, jb, x0):
    """den/acc of tile row ty += w, w·c_j with w = exp(−e) (0 from the cutoff on), for row yj of col."""
    n = xb - xa
    zero = np.float32(0.0)
    dn = den[ty, xa - x0:xb - x0]
    a0 = acc[0, ty, xa - x0:xb - x0]
    a1 = acc[1, ty, xa - x0:xb - x0]
    a2 = acc[2, ty, xa - x0:xb - x0]
    c0 = col[0, yj, ja:jb]
    c1 = col[1, yj, ja:jb]
    c2 = col[2, yj, ja:jb]
    for k in range(n):
        ex = e[k]
        wgt = _exp_neg(ex) if ex < cutoff else zero
        dn[k] += wgt
        a0[k] += wgt * c0[k]
        a1[k] += wgt * c1[k]
        a2[k] += wgt * c2[k]


@njit(**_KERNEL_OPTS)
def _normalise(acc, den, y0, x0, out):
    """out[y0 + ty, x0 + tx, c] = acc[c, ty, tx] / den[ty, tx] over the tile."""
    th, tw = den.shape
    for ty in range(th):
        for tx in range(tw):
            inv = np.float32(1.0) / den[ty, tx]
            for c in range(3):
                out[y0 + ty, x0 + tx, c] = acc[c, ty, tx] * inv


@njit(**_KERNEL_OPTS)
def _filter_nlm(start, stop, col, feat, coef, theta0, theta_nlm, col_pad, var_pad, pad,
                radius, patch_r, cutoff, tile_h, tile_w, out):
    """"nlm" variant, tiles [start, stop) (row-major over the image's tile grid) into out.

    col (3,H,W), feat/coef (13,H,W), theta0/theta_nlm (H,W), col_pad/var_pad (3,H+2pad,W+2pad)
    replicate-padded copies, out (H,W,3). All float32."""
    h, w = col.shape[1], col.shape[2]
    ntx = (w + tile_w - 1) // tile_w
    eps = np.float32(COLOR_VAR_EPS)
    zero = np.float32(0.0)
    npatch = np.float32((2 * patch_r + 1) * (2 * patch_r + 1) * 3)
    for tile in range(start, stop):
        y0, x0, y1, x1 = _tile_box(tile, ntx, tile_h, tile_w, h, w)
        th, tw = y1 - y0, x1 - x0
        acc = np.zeros((3, th, tw), np.float32)
        den = np.zeros((th, tw), np.float32)
        e = np.empty(tw, np.float32)
        gh, gw = th + 2 * patch_r, tw + 2 * patch_r
        g = np.empty((gh, gw), np.float32)
        rows = np.empty((th, gw), np.float32)
        pdist = np.empty((th, tw), np.float32)
        t0min = np.float32(np.inf)
        for y in range(y0, y1):
            for x in range(x0, x1):
                t0min = min(t0min, theta0[y, x])
        for dy in range(-radius, radius + 1):
            ya = max(y0, -dy)
            yb = min(y1, h - dy)
            if ya >= yb:
                continue
            for dx in range(-radius, radius + 1):
                xa = max(x0, -dx)
                xb = min(x1, w - dx)
                if xa >= xb:
                    continue
                s2 = np.float32(dy * dy + dx * dx)
                if t0min * s2 >= cutoff:
                    continue
                # colour term g(a, a+o) per position a of the tile + patch margin (padded coords)
                ax0 = x0 - patch_r + pad
                for gy in range(gh):
                    ay = y0 - patch_r + gy + pad
                    grow = g[gy]
                    for k in range(gw):
                        grow[k] = zero
                    for c in range(3):
                        ua = col_pad[c, ay, ax0:ax0 + gw]
                        ub = col_pad[c, ay + dy, ax0 + dx:ax0 + dx + gw]
                        va = var_pad[c, ay, ax0:ax0 + gw]
                        vb = var_pad[c, ay + dy, ax0 + dx:ax0 + dx + gw]
                        for k in range(gw):
                            d = ua[k] - ub[k]
                            grow[k] += (d * d - (va[k] + min(va[k], vb[k]))) / (eps + va[k] + vb[k])
                # patch sums: running sums down the columns, then 2·patch_r+1 shifted adds along rows
                for k in range(gw):
                    rows[0, k] = zero
                for gy in range(2 * patch_r + 1):
                    for k in range(gw):
                        rows[0, k] += g[gy, k]
                for ty in range(1, th):
                    r_prev = rows[ty - 1]
                    r_cur = rows[ty]
                    g_in = g[ty + 2 * patch_r]
                    g_out = g[ty - 1]
                    for k in range(gw):
                        r_cur[k] = r_prev[k] + g_in[k] - g_out[k]
                for ty in range(th):
                    prow = pdist[ty]
                    for k in range(tw):
                        prow[k] = zero
                    for sx in range(2 * patch_r + 1):
                        rsh = rows[ty, sx:sx + tw]
                        for k in range(tw):
                            prow[k] += rsh[k]
                n = xb - xa
                ja, jb = xa + dx, xb + dx
                for y in range(ya, yb):
                    yj = y + dy
                    ty = y - y0
                    _spatial_feature_term(e, theta0, feat, coef, s2, y, yj, xa, xb, ja, jb)
                    tn = theta_nlm[y, xa:xb]
                    pr = pdist[ty, xa - x0:xb - x0]
                    for k in range(n):
                        e[k] += tn[k] * max(zero, pr[k] / npatch)
                    _accumulate(e, col, acc, den, cutoff, ty, yj, xa, xb, ja, jb, x0)
        _normalise(acc, den, y0, x0, out)


def apply_filter(inputs: FilterInputs, theta: np.ndarray, config: FilterConfig,
                 *, tile: tuple[int, int] | None = None) -> np.ndarray:
    """lbf.filter.fast.apply_filter with the nlm kernel of commit ff93657 (other variants: the current kernels)."""
    if config.variant != "nlm":
        return _fast.apply_filter(inputs, theta, config, tile=tile)
    h, w = inputs.height, inputs.width
    theta = np.asarray(theta, np.float32)
    if theta.shape != (h, w, config.num_theta):
        raise ValueError(f"theta has shape {theta.shape}, expected ({h}, {w}, {config.num_theta})")
    col, cvar, feat, coef, theta0 = planar_inputs(inputs, theta, config)
    tile_h, tile_w = (NLM_TILE_H, NLM_TILE_W) if tile is None else (int(tile[0]), int(tile[1]))
    pad = config.radius + config.nlm_patch_radius
    col_pad = np.pad(col, ((0, 0), (pad, pad), (pad, pad)), mode="edge")
    var_pad = np.pad(cvar, ((0, 0), (pad, pad), (pad, pad)), mode="edge")
    theta_nlm = np.ascontiguousarray(theta[..., 6])
    out = np.empty((h, w, 3), np.float32)
    run(_filter_nlm, -(-h // tile_h) * -(-w // tile_w), col, feat, coef, theta0, theta_nlm, col_pad, var_pad,
        pad, config.radius, config.nlm_patch_radius, np.float32(EXPONENT_CUTOFF), tile_h, tile_w, out)
    return out


__all__ = ["apply_filter"]
