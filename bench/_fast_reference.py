"""Reference for A/B runs (bench/bench_filter.py --ab): lbf.filter.fast as it was at commit f6247da.

Not used by lbf. Only the old bilateral kernel is kept here (the nlm kernel, the exponential and the row
helpers are unchanged and imported from lbf.filter.fast): per tile of 8×512 pixels and per offset, one pass over
an exponent array per feature channel, 256-bit vectors, scalar λ. Its docstring from then:

The LBF filter for whole-image CPU inference: numba, parallel over tiles, no torch.

Same filter as lbf.filter.torch_filter (see its docstring), evaluated at every pixel:

- planar float32 copies of the inputs, and per centre pixel the products θ_k / max(floor, σ²_iq)
  (13 of them), so the inner loop is a handful of multiply-adds per neighbour;
- the image is cut into TILE_H × TILE_W tiles (tiles shared by threads, lbf._parallel); for one tile the loop runs
  over the (2r+1)² offsets and, inside, over the tile's rows and columns, the column loop innermost
  and branch-free so LLVM vectorises it (AVX2/AVX-512) — the tile's data stays in L2 across offsets;
- exp(−e) is a polynomial + exponent-bit construction (relative error < 2e-6 on [0, 30], float32 argument rounding) because
  numba has no vectorised libm exp here; neighbours with e >= EXPONENT_CUTOFF get weight 0 (as in
  the torch version), and a whole offset is skipped when θ0·‖Δp‖² alone reaches the cutoff for every
  pixel of the tile;
- "nlm" variant (its own kernel, _filter_nlm, so the bilateral methods never compile it): for each tile and offset the per-pixel colour term is computed on the tile plus a
  patch-radius margin, then box-summed over the patch with running sums (patch pixels outside the
  image take the nearest border value, as in torch).
Memory: the planar copies (~40 floats per pixel) plus per-tile accumulators; nothing scales with r.
"""
from __future__ import annotations

import numpy as np
from numba import njit

from lbf._compile_helper import wait_for
from lbf._parallel import run
from lbf.filter.config import COLOR_VAR_EPS, EXPONENT_CUTOFF, FilterConfig
# unchanged since then: the exponential, the row helpers and the whole nlm kernel are the shipped ones
from lbf.filter.fast import _KERNEL_OPTS, _accumulate, _filter_nlm, _normalise, _spatial_feature_term, exp_neg_array
from lbf.filter_inputs import FEATURE_CHANNELS, FilterInputs, group_slices

#: Tile shape (rows, columns): wide rows amortise per-row set-up, few rows keep a tile's data in L2.
TILE_H = 8
TILE_W = 512


@njit(**_KERNEL_OPTS)
def _filter_bilateral(start, stop, col, cvar, feat, coef, theta0, radius, lam, cutoff, tile_h, tile_w, out):
    """"bilateral" variant, tiles [start, stop) (row-major over the image's tile grid) into out.

    col/cvar (3,H,W), feat/coef (13,H,W), theta0 (H,W), out (H,W,3). All float32. Its own kernel (not a
    flag of the nlm one) so that the lbf and cbf methods compile none of the nlm code."""
    h, w = col.shape[1], col.shape[2]
    ntx = (w + tile_w - 1) // tile_w
    eps = np.float32(COLOR_VAR_EPS)
    for tile in range(start, stop):
        y0 = (tile // ntx) * tile_h
        x0 = (tile % ntx) * tile_w
        y1 = min(h, y0 + tile_h)
        x1 = min(w, x0 + tile_w)
        th, tw = y1 - y0, x1 - x0
        acc = np.zeros((3, th, tw), np.float32)
        den = np.zeros((th, tw), np.float32)
        e = np.empty(tw, np.float32)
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
                n = xb - xa
                ja, jb = xa + dx, xb + dx
                for y in range(ya, yb):
                    yj = y + dy
                    _spatial_feature_term(e, theta0, feat, coef, s2, y, yj, xa, xb, ja, jb)
                    for c in range(3):
                        ci = col[c, y, xa:xb]
                        cj = col[c, yj, ja:jb]
                        vi = cvar[c, y, xa:xb]
                        vj = cvar[c, yj, ja:jb]
                        for k in range(n):
                            d = ci[k] - cj[k]
                            e[k] += lam * d * d / (eps + vi[k] + vj[k])
                    _accumulate(e, col, acc, den, cutoff, y - y0, yj, xa, xb, ja, jb, x0)
        _normalise(acc, den, y0, x0, out)




def _planar(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(np.moveaxis(a, -1, 0), dtype=np.float32)


def apply_filter(inputs: FilterInputs, theta: np.ndarray, config: FilterConfig,
                 *, tile: tuple[int, int] = (TILE_H, TILE_W)) -> np.ndarray:
    """Filter the whole image: (H, W, 3) float32 from ``inputs`` and per-pixel ``theta`` (H, W, K) float32.

    K = config.num_theta, order channels.THETA_NAMES (+ THETA_NLM_COLOR for the "nlm" variant), all >= 0.
    Raises ValueError on a shape mismatch, non-finite or negative theta.
    """
    h, w = inputs.height, inputs.width
    k = config.num_theta
    wait_for("filter")  # a cold cache's compile helper may be compiling these kernels
    theta = np.asarray(theta)
    if theta.shape != (h, w, k):
        raise ValueError(f"theta has shape {theta.shape}, expected ({h}, {w}, {k}) for the {config.variant!r} variant")
    if not np.isfinite(theta).all():
        raise ValueError("theta holds NaN/Inf")
    if (theta < 0).any():
        # every exponent is then >= 0, which the fast exp and the cutoff rely on (LBFNet outputs are > 0)
        raise ValueError("theta has negative values; the filter parameters must be >= 0")
    theta = theta.astype(np.float32, copy=False)
    col, cvar, feat = _planar(inputs.color), _planar(inputs.color_var), _planar(inputs.features)
    if feat.shape[0] != FEATURE_CHANNELS:
        raise ValueError(f"features have {feat.shape[0]} channels, expected {FEATURE_CHANNELS}")
    # θ_group / max(floor, σ²_iq) per centre pixel and feature channel
    coef = 1.0 / np.maximum(_planar(inputs.feature_var), np.float32(config.feature_var_floor))
    for g, sl in enumerate(group_slices().values()):
        coef[sl] *= theta[None, :, :, 1 + g]
    coef = coef.astype(np.float32, copy=False)
    theta0 = np.ascontiguousarray(theta[..., 0])
    out = np.empty((h, w, 3), np.float32)
    tile_h, tile_w = int(tile[0]), int(tile[1])
    tiles = -(-h // tile_h) * -(-w // tile_w)
    cutoff = np.float32(EXPONENT_CUTOFF)
    if config.variant == "nlm":
        pad = config.radius + config.nlm_patch_radius
        col_pad = np.pad(col, ((0, 0), (pad, pad), (pad, pad)), mode="edge")
        var_pad = np.pad(cvar, ((0, 0), (pad, pad), (pad, pad)), mode="edge")
        theta_nlm = np.ascontiguousarray(theta[..., 6])
        run(_filter_nlm, tiles, col, feat, coef, theta0, theta_nlm, col_pad, var_pad, pad, config.radius,
            config.nlm_patch_radius, cutoff, tile_h, tile_w, out)
    else:
        run(_filter_bilateral, tiles, col, cvar, feat, coef, theta0, config.radius,
            np.float32(config.color_coefficient), cutoff, tile_h, tile_w, out)
    return out


def pairs(height: int, width: int, radius: int) -> int:
    """Number of (centre, neighbour) pairs the filter evaluates (neighbours inside the image)."""
    def one_axis(n: int) -> int:
        return sum(min(n - 1, i + radius) - max(0, i - radius) + 1 for i in range(n))
    return one_axis(height) * one_axis(width)


__all__ = ["apply_filter", "pairs", "exp_neg_array", "TILE_H", "TILE_W"]
