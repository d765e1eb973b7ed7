"""Per-pixel sample statistics: mean, variance of the mean and half-buffer means.

One accumulator serves the renderer (pass by pass) and the synthetic data: per-pixel
count, mean and centred sum of squares in float64, merged with Chan et al.'s
pairwise update, so many passes (high-spp references) stay exact.
"""
from __future__ import annotations

import numpy as np

from lbf import channels as ch


class PixelMoments:
    """Per-pixel sample count, mean and centred sum of squares M2 (float64) of P pixels × C channels."""

    def __init__(self, npix: int, nch: int):
        self.counts = np.zeros(npix, np.int64)
        self.mean = np.zeros((npix, nch), np.float64)
        self.m2 = np.zeros((npix, nch), np.float64)

    def add(self, p0: int, p1: int, n_b: int, mean_b: np.ndarray, m2_b: np.ndarray) -> None:
        """Merge a pass of n_b samples per pixel of pixels [p0, p1): its (P, C) means and centred M2."""
        mean_b = np.asarray(mean_b, np.float64)
        m2_b = np.asarray(m2_b, np.float64)
        n_a = self.counts[p0:p1, None].astype(np.float64)
        n = n_a + n_b
        delta = mean_b - self.mean[p0:p1]
        self.mean[p0:p1] += delta * (n_b / n)
        self.m2[p0:p1] += m2_b + delta * delta * (n_a * n_b / n)
        self.counts[p0:p1] += n_b

    def add_at(self, pixels: np.ndarray, n_b: np.ndarray, mean_b: np.ndarray, m2_b: np.ndarray) -> None:
        """Merge a pass with per-pixel counts: n_b[i] >= 1 samples of pixel pixels[i] (distinct indices)."""
        pixels = np.asarray(pixels, np.int64)
        n_b = np.asarray(n_b, np.float64)[:, None]
        mean_b = np.asarray(mean_b, np.float64)
        n_a = self.counts[pixels, None].astype(np.float64)
        n = n_a + n_b
        delta = mean_b - self.mean[pixels]
        self.mean[pixels] += delta * (n_b / n)
        self.m2[pixels] += np.asarray(m2_b, np.float64) + delta * delta * (n_a * n_b / n)
        self.counts[pixels] += n_b[:, 0].astype(np.int64)

    def add_samples(self, samples: np.ndarray) -> None:
        """Merge raw samples of shape (P, n, C) (any float dtype) into every pixel."""
        x = np.asarray(samples, np.float64)
        mean_b = x.mean(axis=1)
        self.add(0, x.shape[0], x.shape[1], mean_b, ((x - mean_b[:, None]) ** 2).sum(axis=1))


def variance_of_mean(counts: np.ndarray, m2: np.ndarray) -> np.ndarray:
    """M2/(n(n−1)) per pixel; ``counts`` (P,) or (P, 1), ``m2`` (P, C)."""
    n = np.asarray(counts, np.float64).reshape(m2.shape[0], -1)
    return m2 / (n * np.maximum(n - 1, 1))


def half_buffer_stats(half0: PixelMoments, half1: PixelMoments) -> dict[str, np.ndarray]:
    """``{'mean','var','half0','half1'}`` -> (P, C) float64 from the two half-buffer accumulators."""
    if (half0.counts < 1).any() or (half1.counts < 1).any():
        raise ValueError("half buffers need at least one sample per pixel each")
    na, nb = half0.counts[:, None].astype(np.float64), half1.counts[:, None].astype(np.float64)
    n = na + nb
    delta = half1.mean - half0.mean
    mean = half0.mean + delta * (nb / n)
    m2 = half0.m2 + half1.m2 + delta * delta * (na * nb / n)
    return {ch.MEAN: mean, ch.VAR: variance_of_mean(n, m2), ch.HALF0: half0.mean, ch.HALF1: half1.mean}


def stats_from_samples(samples: np.ndarray) -> dict[str, np.ndarray]:
    """Statistics of (H, W, S, C) samples, S even: the first S/2 form half 0. Returns (H, W, C) float32."""
    h, w, s, c = samples.shape
    if s < 2 or s % 2:
        raise ValueError(f"need an even sample count >= 2, got {s}")
    flat = samples.reshape(h * w, s, c)
    halves = [PixelMoments(h * w, c), PixelMoments(h * w, c)]
    halves[0].add_samples(flat[:, : s // 2])
    halves[1].add_samples(flat[:, s // 2:])
    return {k: v.reshape(h, w, c).astype(np.float32) for k, v in half_buffer_stats(*halves).items()}


#: Default epsilon of :func:`relative_std_error`: the relMSE epsilon (lbf.metrics, the training loss).
REL_ERROR_EPSILON = 0.01


def relative_std_error(mean: np.ndarray, var_of_mean: np.ndarray, eps: float = REL_ERROR_EPSILON) -> np.ndarray:
    """Per-pixel relative standard error of an estimated image, (H, W) float32 >= 0.

    ``mean`` and ``var_of_mean`` are (H, W, 3): a pixel mean and the variance of that
    mean (a reference's ``color.mean`` / ``color.var``). The error is
    sqrt(mean_c var_c / (mean_c^2 + eps)), the square root of the relMSE (same eps)
    that the estimate's own noise adds, in expectation, to a comparison against it;
    for bright pixels it is the standard error over the value.
    """
    m = np.asarray(mean, np.float64)
    v = np.maximum(np.asarray(var_of_mean, np.float64), 0.0)
    if m.shape != v.shape or m.ndim != 3:
        raise ValueError(f"mean {m.shape} and variance {v.shape} must both be (H, W, C)")
    return np.sqrt((v / (m * m + float(eps))).mean(axis=-1)).astype(np.float32)


def error_summary(err: np.ndarray) -> dict[str, float]:
    """``{'mean', 'p95', 'max'}`` of a per-pixel error map (plain floats, for manifests and reports)."""
    e = np.asarray(err, np.float64).ravel()
    return {"mean": float(e.mean()), "p95": float(np.quantile(e, 0.95)), "max": float(e.max())}
