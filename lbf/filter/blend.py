"""The noisy blend (FilterConfig.noisy_blend): the output mixes the filtered colour with the pixel's own noisy one.

    out_i = α_i·f_i + (1 − α_i)·c̄_i,   α_i = 1 − exp(−β_i),   β_i ≥ 0 the last learned parameter of pixel i.

Why: the cross-bilateral kernel gives the centre pixel the weight 1/Σ_j w_ij. Where the filter blurs detail its
features do not separate (textures finer than the first-hit texture feature resolves, thin geometry, and
regions that are already nearly converged at high sample counts), the network can only narrow the whole kernel;
the blend shrinks the filtered value towards the noisy one directly, by an amount the network picks per pixel.
α = 1 − exp(−β) keeps α in [0, 1) for every β ≥ 0 (LBFNet's outputs are softplus values) and is smooth at
α → 1, where an untrained network starts (channels.THETA_NOISY_BLEND's typical θ, 5: α ≈ 0.993).

It is applied to the filter's output in the colour's own units (after the albedo remodulation: f and c̄ then
carry the same factor, so demodulation does not change it) and before the post-filter spike removal, the same
in the numba (lbf.filter.fast) and the training (lbf.filter.torch_filter) implementation. Pointwise: no halo.
"""
from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np

from lbf.filter.config import FilterConfig


def without_blend(theta: Any, config: FilterConfig) -> tuple[Any, Any, FilterConfig]:
    """(the filter's own θ, β or None, the config the kernels see) from θ (..., config.num_theta), numpy or torch.

    With noisy_blend, β = theta[..., -1] and the kernels get theta[..., :-1] and the config without the blend;
    otherwise theta and config unchanged and β None."""
    if not config.noisy_blend:
        return theta, None, config
    return theta[..., :-1], theta[..., -1], replace(config, noisy_blend=False)


def blend_weight(beta: np.ndarray) -> np.ndarray:
    """α = 1 − exp(−β), same shape, float32 in [0, 1) for β >= 0."""
    return (-np.expm1(-np.asarray(beta, np.float32))).astype(np.float32, copy=False)


def blend(filtered: np.ndarray, noisy: np.ndarray, beta: np.ndarray) -> np.ndarray:
    """α·filtered + (1 − α)·noisy, (H, W, 3) float32 from two (H, W, 3) arrays and β (H, W) >= 0."""
    alpha = blend_weight(beta)[..., None]
    noisy = np.asarray(noisy, np.float32)
    return np.ascontiguousarray(noisy + alpha * (np.asarray(filtered, np.float32) - noisy), np.float32)


def blend_torch(filtered: Any, noisy: Any, beta: Any) -> Any:
    """The same on tensors: filtered, noisy (N, 3), β (N,); differentiable in filtered and β."""
    import torch

    alpha = -torch.expm1(-beta)
    return noisy + alpha[:, None] * (filtered - noisy)
