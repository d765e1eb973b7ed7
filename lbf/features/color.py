"""Colour-noise features: what the LBF paper's 36 features leave out (FeatureConfig.color_features).

The paper's network sees only the five scene-feature groups and the sampling rate, never the colour, so
it cannot tell a pixel whose colour is still noisy from one that has converged, nor local variation that
is noise from variation that is detail. These six features say that, each scale-free (relative to the
colour's level or to its own expected noise) and logarithmic (their range spans decades):

0. ``color.rel_noise``: log(V / (L^2 + eps) + floor), the relative variance of the pixel's mean colour;
1. ``color.rel_noise_block7``: the same from the 7x7 means of V and L;
2. ``color.rel_contrast_block7``: log(var7(L) / (mean7(L)^2 + eps) + floor), relative local variation;
3. ``color.snr_block7``: log((var7(L) + tiny) / (mean7(V) + tiny)), local variation over expected noise
   (about 0 where the variation is noise alone, large where the window holds an edge or texture);
4. ``color.snr_block21``: the same over 21x21;
5. ``color.gradient_snr``: log(g / (V + tiny) + floor), g the 3x3 Prewitt gradient energy of L
   ((gx^2 + gy^2) / 2, each difference over 9, as the paper's feature gradient).

L is the mean over RGB of the (spike-removed) colour mean, V the mean over RGB of its robust variance of
the mean; eps = 0.01 (the loss's), floor = 1e-6, tiny = 1e-10. Windows are truncated at the image border
(means over the in-image pixels); the box sums add a fixed sequence per pixel, so a tile with enough
context reproduces the whole image's values bit for bit.
"""
from __future__ import annotations

import numpy as np

from lbf.features._kernels import box_mean

#: Pixels of context the colour features read around a pixel of the prepared colour (the 21x21 window).
COLOR_FEATURE_REACH = 10
_EPS = 0.01
_FLOOR = 1e-6
_TINY = 1e-10


def _gradient_energy(lum: np.ndarray) -> np.ndarray:
    """(H, W) float64 (gx^2 + gy^2) / 2 of the 3x3 Prewitt differences / 9, border pixels replicated."""
    p = np.pad(lum, 1, mode="edge")
    gx = (p[:-2, 2:] + p[1:-1, 2:] + p[2:, 2:] - p[:-2, :-2] - p[1:-1, :-2] - p[2:, :-2]) / 9.0
    gy = (p[2:, :-2] + p[2:, 1:-1] + p[2:, 2:] - p[:-2, :-2] - p[:-2, 1:-1] - p[:-2, 2:]) / 9.0
    return (gx * gx + gy * gy) / 2.0


def color_features(color: np.ndarray, color_var: np.ndarray) -> np.ndarray:
    """(H, W, 6) float32 colour-noise features (channels.COLOR_FEATURE_NAMES order, module docstring).

    ``color``: (H, W, 3) float32 colour mean after spike removal; ``color_var``: (H, W, 3) float32 its
    (robust) variance of the mean, >= 0. Both finite. Values are finite logs, roughly in [-30, 30].
    """
    if color.ndim != 3 or color.shape[2] != 3 or color_var.shape != color.shape:
        raise ValueError(f"colour features need (H, W, 3) colour and variance, got {color.shape} and "
                         f"{color_var.shape}")
    lum = np.asarray(color, np.float64).mean(axis=2)
    var = np.maximum(np.asarray(color_var, np.float64).mean(axis=2), 0.0)
    planes = np.stack([lum, lum * lum, var])
    m7 = box_mean(planes, 3)
    m21 = box_mean(planes, COLOR_FEATURE_REACH)
    var7 = np.maximum(m7[1] - m7[0] ** 2, 0.0)
    var21 = np.maximum(m21[1] - m21[0] ** 2, 0.0)
    out = np.empty(lum.shape + (6,), np.float32)
    out[..., 0] = np.log(var / (lum * lum + _EPS) + _FLOOR)
    out[..., 1] = np.log(m7[2] / (m7[0] ** 2 + _EPS) + _FLOOR)
    out[..., 2] = np.log(var7 / (m7[0] ** 2 + _EPS) + _FLOOR)
    out[..., 3] = np.log((var7 + _TINY) / (m7[2] + _TINY))
    out[..., 4] = np.log((var21 + _TINY) / (m21[2] + _TINY))
    out[..., 5] = np.log(_gradient_energy(lum) / (var + _TINY) + _FLOOR)
    return out
