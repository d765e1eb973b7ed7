"""numba kernels of lbf-select's blend: the candidates' SURE estimates and the selector's per-pixel maps.

lbf.filter.selection.sure_error and lbf.filter.selector.selector_features define what these compute; the
numpy formulations made a dozen (K, H, W) temporaries per call (~0.5 s at 720p for five candidates), these
make one pass over the pixels per stage. Items of lbf._parallel.run are image rows. The SURE kernel follows
sure_error's float64 arithmetic operation for operation (no fast-math), so its float32 result is that of
sure_error rounded; the maps are float32 as selector_features always was (no contraction to FMA either).
"""
from __future__ import annotations

import numpy as np

from lbf._numba import njit

_EXACT = dict(cache=True, nogil=True, error_model="numpy")
_OPTS = dict(_EXACT, fastmath={"nnan", "ninf", "nsz"})


@njit(**_EXACT)
def sure_rows(start, stop, outputs, color, color_var, inverse_weights, eps, out):
    """Rows [start, stop) of out (K, H, W) float32: every candidate's relative SURE (selection.sure_error),
    relative to candidate 0's output. outputs (K, H, W, 3), color / color_var (H, W, 3), inverse_weights
    (K, H, W), any float dtypes; computed in float64."""
    k_n, w = outputs.shape[0], outputs.shape[2]
    den = np.empty(3, np.float64)
    for y in range(start, stop):
        for x in range(w):
            for c in range(3):
                f0 = np.float64(outputs[0, y, x, c])
                den[c] = f0 * f0 + eps
            for k in range(k_n):
                inv = np.float64(inverse_weights[k, y, x])
                s = 0.0
                for c in range(3):
                    d = np.float64(outputs[k, y, x, c]) - np.float64(color[y, x, c])
                    s += (d * d + np.float64(color_var[y, x, c]) * (1.0 + 2.0 * inv)) / den[c]
                out[k, y, x] = s / 3.0


@njit(**_OPTS)
def detail_rows(start, stop, outputs, color_var, inverse_weights, eps, out):
    """Rows [start, stop) of out (K + 1, H, W) float32, the maps selector_features box-averages: candidate 0's
    1/Σw, then each other candidate's mean-over-RGB (f_j − f_0)² / (f_0² + ε), then σ² / (f_0² + ε)."""
    k_n, w = outputs.shape[0], outputs.shape[2]
    for y in range(start, stop):
        for x in range(w):
            d0 = outputs[0, y, x, 0] * outputs[0, y, x, 0] + eps
            d1 = outputs[0, y, x, 1] * outputs[0, y, x, 1] + eps
            d2 = outputs[0, y, x, 2] * outputs[0, y, x, 2] + eps
            out[0, y, x] = inverse_weights[0, y, x]
            for k in range(1, k_n):
                a = outputs[k, y, x, 0] - outputs[0, y, x, 0]
                b = outputs[k, y, x, 1] - outputs[0, y, x, 1]
                c = outputs[k, y, x, 2] - outputs[0, y, x, 2]
                out[k, y, x] = (a * a / d0 + b * b / d1 + c * c / d2) / np.float32(3.0)
            out[k_n, y, x] = (color_var[y, x, 0] / d0 + color_var[y, x, 1] / d1 + color_var[y, x, 2] / d2) \
                / np.float32(3.0)


@njit(**_OPTS)
def descriptor_rows(start, stop, boxed, soft, detail, spp_feature, tau, clip, feats, base):
    """Rows [start, stop) of the selector's features feats (H, W, F) and soft-minimum logits base (K, H, W),
    float32, in lbf.filter.selector.feature_names' order, except that the "log_" features hold their logs'
    arguments (the caller takes numpy's vectorised log10 of those columns: libm's, per pixel, cost more than
    everything else here).

    boxed (R, K, H, W): the SURE estimates box-averaged at each feature radius, ``soft`` the index of the soft
    minimum's radius among them; detail (K + 1, H, W): detail_rows' maps box-averaged; spp_feature (H, W) the
    last feature as it is."""
    n_r, k_n, w = boxed.shape[0], boxed.shape[1], boxed.shape[3]
    f32 = np.float32
    for y in range(start, stop):
        for x in range(w):
            q = 0
            for r in range(n_r):
                total = f32(0.0)
                for k in range(k_n):
                    total += abs(boxed[r, k, y, x])
                level = max(total / f32(k_n), f32(1e-12))
                e0 = boxed[r, 0, y, x]
                for k in range(1, k_n):
                    feats[y, x, q] = min(max((boxed[r, k, y, x] - e0) / level, -clip), clip)
                    q += 1
                if r == soft:
                    low = boxed[r, 0, y, x]
                    for k in range(1, k_n):
                        low = min(low, boxed[r, k, y, x])
                    for k in range(k_n):
                        base[k, y, x] = (low - boxed[r, k, y, x]) / (tau * level)
                    feats[y, x, q] = level + f32(1e-6)
                    q += 1
            feats[y, x, q] = detail[0, y, x] + f32(1e-6)
            q += 1
            for k in range(1, k_n + 1):
                feats[y, x, q] = detail[k, y, x] + f32(1e-8)
                q += 1
            feats[y, x, q] = spp_feature[y, x]


__all__ = ["sure_rows", "detail_rows", "descriptor_rows"]
