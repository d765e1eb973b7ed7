"""Training's filter: numba forward pass that also returns the Jacobian ∂ĉ_i/∂θ_i, wrapped for autograd.

Because each output ĉ_i depends only on its own θ_i (K values), the whole
backward pass is a (3 × K) Jacobian per pixel, which one pass over the window
computes beside the output (lbf.md):

    ∂ĉ_i/∂θ_k = −Σ_j (w_ij/W_i)·D_k(i,j)·(c̄_j − ĉ_i),  W_i = Σ_j w_ij.

This is the same filter as lbf.filter.torch_filter.filter_pixels (same
formula, cutoff and variance rules; tests check agreement and gradients), but
one fused loop instead of chunks of tensor ops: about two orders of magnitude
faster at r = 27, which is what makes CPU training with the full 55×55 window
practical.
"""
from __future__ import annotations

import numba
import numpy as np
import torch

from lbf.filter.config import COLOR_VAR_EPS, EXPONENT_CUTOFF, FilterConfig
from lbf.filter.torch_filter import ImageTensors, nlm_color_distance
from lbf.filter_inputs import group_slices

_GROUP_OF_CHANNEL = np.concatenate([np.full(sl.stop - sl.start, k, np.int64)
                                    for k, sl in enumerate(group_slices().values())])


@numba.njit(parallel=True, fastmath=False, cache=True)
def _forward_jacobian(color, color_var, feats, feat_var, height, width, ys, xs, theta, radius, lam,
                      var_floor, nlm, use_nlm, group_of, cutoff, eps):  # pragma: no cover - numba
    n = ys.shape[0]
    k_count = theta.shape[1]
    n_groups = 5
    n_feat = feats.shape[1]
    out = np.zeros((n, 3), np.float64)
    jac = np.zeros((n, 3, k_count), np.float64)
    for p in numba.prange(n):
        yi, xi = ys[p], xs[p]
        i = yi * width + xi
        inv = np.empty(n_feat)
        for q in range(n_feat):
            inv[q] = 1.0 / max(var_floor, feat_var[i, q])
        d = np.zeros(k_count)
        wsum = 0.0
        s = np.zeros(3)
        t = np.zeros(k_count)
        u = np.zeros((k_count, 3))
        m = -1
        for dy in range(-radius, radius + 1):
            jy = yi + dy
            for dx in range(-radius, radius + 1):
                m += 1
                jx = xi + dx
                if jy < 0 or jy >= height or jx < 0 or jx >= width:
                    continue
                j = jy * width + jx
                d[0] = dy * dy + dx * dx
                for g in range(n_groups):
                    d[1 + g] = 0.0
                for q in range(n_feat):
                    diff = feats[i, q] - feats[j, q]
                    d[1 + group_of[q]] += diff * diff * inv[q]
                const = 0.0
                if use_nlm:
                    d[6] = nlm[p, m]
                else:
                    for c in range(3):
                        diff = color[i, c] - color[j, c]
                        const += diff * diff / (eps + color_var[i, c] + color_var[j, c])
                    const *= lam
                e = const
                for k in range(k_count):
                    e += theta[p, k] * d[k]
                if e >= cutoff:
                    continue
                w = np.exp(-e)
                wsum += w
                for c in range(3):
                    s[c] += w * color[j, c]
                for k in range(k_count):
                    wd = w * d[k]
                    t[k] += wd
                    for c in range(3):
                        u[k, c] += wd * color[j, c]
        for c in range(3):
            out[p, c] = s[c] / wsum
        for k in range(k_count):
            for c in range(3):
                jac[p, c, k] = -(u[k, c] - out[p, c] * t[k]) / wsum
    return out, jac


class _NumbaFilter(torch.autograd.Function):
    @staticmethod
    def forward(ctx, theta, arrays, ys, xs, config, nlm):  # type: ignore[override]
        color, color_var, feats, feat_var, h, w = arrays
        out, jac = _forward_jacobian(color, color_var, feats, feat_var, h, w, ys, xs,
                                     theta.detach().double().numpy(), config.radius, config.color_coefficient,
                                     config.feature_var_floor, nlm, config.variant == "nlm", _GROUP_OF_CHANNEL,
                                     EXPONENT_CUTOFF, COLOR_VAR_EPS)
        ctx.save_for_backward(torch.from_numpy(jac).to(theta.dtype))
        return torch.from_numpy(out).to(theta.dtype)

    @staticmethod
    def backward(ctx, grad_out):  # type: ignore[override]
        (jac,) = ctx.saved_tensors
        return torch.einsum("nc,nck->nk", grad_out, jac), None, None, None, None, None


class PixelFilter:
    """One image prepared for fast_filter_pixels: float64 flat arrays (H·W, C) shared across calls."""

    def __init__(self, img: ImageTensors):
        self.img = img
        f64 = lambda t: np.ascontiguousarray(t.detach().double().numpy())  # noqa: E731
        self.arrays = (f64(img.color), f64(img.color_var), f64(img.features), f64(img.feature_var),
                       img.height, img.width)

    def __call__(self, ys: torch.Tensor, xs: torch.Tensor, theta: torch.Tensor, config: FilterConfig) -> torch.Tensor:
        """Filtered colour (N, 3) at (ys, xs) with theta (N, K); differentiable in theta."""
        ys = ys.long().reshape(-1)
        xs = xs.long().reshape(-1)
        if theta.shape != (ys.shape[0], config.num_theta):
            raise ValueError(f"theta has shape {tuple(theta.shape)}, expected ({ys.shape[0]}, {config.num_theta})")
        if config.variant == "nlm":
            nlm = nlm_color_distance(self.img, ys, xs, config).double().numpy()
        else:
            nlm = np.zeros((1, 1))
        return _NumbaFilter.apply(theta, self.arrays, ys.numpy(), xs.numpy(), config, nlm)
