"""Per-pixel sample statistics: mean, variance of the mean and half-buffer means.

Accumulation is in float64 so that many passes (high-spp references) stay exact.
"""
from __future__ import annotations

import numpy as np

from lbf import channels as ch


class MomentAccumulator:
    """Accumulate per-pixel sums of x and x^2 of one feature, separately per half buffer.

    ``add(half, samples)`` takes samples of shape (H, W, n, C) (any float dtype);
    ``add_sums`` takes precomputed (H, W, C) sums. Half 0 holds the first spp/2
    samples of each pixel, half 1 the rest.
    """

    def __init__(self, height: int, width: int, components: int):
        shape = (2, height, width, components)
        self.sum = np.zeros(shape, np.float64)
        self.sum_sq = np.zeros(shape, np.float64)
        self.count = np.zeros(2, np.int64)

    def add(self, half: int, samples: np.ndarray) -> None:
        x = np.asarray(samples, np.float64)
        self.add_sums(half, x.sum(axis=2), (x * x).sum(axis=2), x.shape[2])

    def add_sums(self, half: int, s1: np.ndarray, s2: np.ndarray, n: int) -> None:
        self.sum[half] += s1
        self.sum_sq[half] += s2
        self.count[half] += n

    def result(self) -> dict[str, np.ndarray]:
        """``{'mean','var','half0','half1'}`` -> (H, W, C) float32; needs both halves, >= 1 sample each."""
        if (self.count < 1).any():
            raise ValueError(f"half buffers need samples, have counts {self.count.tolist()}")
        n = int(self.count.sum())
        total = self.sum.sum(axis=0)
        mean = total / n
        m2 = np.maximum(self.sum_sq.sum(axis=0) - n * mean * mean, 0.0)
        var = m2 / (n * max(n - 1, 1))
        return {
            ch.MEAN: mean.astype(np.float32),
            ch.VAR: var.astype(np.float32),
            ch.HALF0: (self.sum[0] / self.count[0]).astype(np.float32),
            ch.HALF1: (self.sum[1] / self.count[1]).astype(np.float32),
        }


def stats_from_samples(samples: np.ndarray) -> dict[str, np.ndarray]:
    """Statistics of (H, W, S, C) samples, S even: the first S/2 form half 0."""
    s = samples.shape[2]
    if s < 2 or s % 2:
        raise ValueError(f"need an even sample count >= 2, got {s}")
    acc = MomentAccumulator(samples.shape[0], samples.shape[1], samples.shape[3])
    acc.add(0, samples[:, :, : s // 2])
    acc.add(1, samples[:, :, s // 2:])
    return acc.result()
