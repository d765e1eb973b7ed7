"""Image quality metrics. Inputs are (H, W, 3) float32 linear HDR images.

relMSE uses epsilon 0.01 (the LBF paper's); PSNR and SSIM are computed on
tonemapped images: clip(x, 0, inf) -> x/(1+x) (Reinhard) -> sRGB-like gamma 1/2.2,
in [0, 1]. Every report states these choices.
"""
from __future__ import annotations

import numpy as np
from scipy.ndimage import gaussian_filter

RELMSE_EPSILON = 0.01
TONEMAP_NAME = "reinhard x/(1+x), gamma 2.2, clipped to [0,1]"


def crop_border(image: np.ndarray, border: int) -> np.ndarray:
    """Drop ``border`` pixels on every side (the same crop for every method)."""
    return image[border:image.shape[0] - border, border:image.shape[1] - border] if border > 0 else image


def relmse(estimate: np.ndarray, reference: np.ndarray, eps: float = RELMSE_EPSILON) -> float:
    """Mean over pixels and channels of (x - r)^2 / (r^2 + eps)."""
    x = estimate.astype(np.float64)
    r = reference.astype(np.float64)
    return float(np.mean((x - r) ** 2 / (r * r + eps)))


def relmse_map(estimate: np.ndarray, reference: np.ndarray, eps: float = RELMSE_EPSILON) -> np.ndarray:
    """(H, W) per-pixel relMSE averaged over channels."""
    x = estimate.astype(np.float64)
    r = reference.astype(np.float64)
    return ((x - r) ** 2 / (r * r + eps)).mean(axis=-1).astype(np.float32)


def mse(estimate: np.ndarray, reference: np.ndarray) -> float:
    return float(np.mean((estimate.astype(np.float64) - reference.astype(np.float64)) ** 2))


def tonemap(image: np.ndarray) -> np.ndarray:
    """Linear HDR -> display [0, 1] float32 (Reinhard, gamma 2.2)."""
    x = np.maximum(image.astype(np.float32), 0.0)
    return np.clip((x / (1.0 + x)) ** (1.0 / 2.2), 0.0, 1.0).astype(np.float32)


def psnr(estimate: np.ndarray, reference: np.ndarray) -> float:
    """PSNR in dB of the tonemapped images (peak 1)."""
    err = mse(tonemap(estimate), tonemap(reference))
    return float("inf") if err == 0 else float(10.0 * np.log10(1.0 / err))


def ssim(estimate: np.ndarray, reference: np.ndarray) -> float:
    """Mean SSIM (Wang et al. 2004, Gaussian window sigma 1.5, K1=0.01, K2=0.03) of tonemapped images, averaged over channels."""
    a = tonemap(estimate).astype(np.float64)
    b = tonemap(reference).astype(np.float64)
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    vals = []
    for c in range(a.shape[2]):
        x, y = a[..., c], b[..., c]
        g = lambda z: gaussian_filter(z, 1.5, truncate=3.5, mode="reflect")  # noqa: E731
        mx, my = g(x), g(y)
        sxx = g(x * x) - mx * mx
        syy = g(y * y) - my * my
        sxy = g(x * y) - mx * my
        s = ((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx * mx + my * my + c1) * (sxx + syy + c2))
        vals.append(s.mean())
    return float(np.mean(vals))
