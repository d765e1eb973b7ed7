"""Context features (FeatureConfig.context_radius): the network's inputs averaged over a box around each pixel.

LBF's network sees one pixel's 36 features. The θ an oracle fits per pixel is smooth where the scene is and
changes at edges, so a view of the neighbourhood may predict it better (docs/features.md, "Context
features"). With radius r the box mean over the (2r+1)² window of every input is appended; the image edge is
replicated. Each output is the same sum in the same order (rows −r..r, then columns −r..r) wherever the
image is cut, so tiles with a halo of r more pixels reproduce the whole image bit for bit.
"""
from __future__ import annotations

import numpy as np


def box_mean(x: np.ndarray, radius: int) -> np.ndarray:
    """(H, W, C) float32 -> (H, W, C) float32: the mean over the (2r+1)x(2r+1) window, edges replicated.

    Separable: the 2r+1 vertically shifted copies summed in order -r..r, then the horizontal ones; divided
    by (2r+1)². radius 0 returns a copy."""
    x = np.asarray(x, np.float32)
    if x.ndim != 3:
        raise ValueError(f"box_mean needs (H, W, C), got shape {x.shape}")
    r = int(radius)
    if r < 0:
        raise ValueError(f"box radius must be >= 0, got {radius}")
    h, w = x.shape[:2]
    p = np.pad(x, ((r, r), (0, 0), (0, 0)), mode="edge")
    rows = p[0:h].copy()
    for dy in range(1, 2 * r + 1):
        rows += p[dy:dy + h]
    p = np.pad(rows, ((0, 0), (r, r), (0, 0)), mode="edge")
    out = p[:, 0:w].copy()
    for dx in range(1, 2 * r + 1):
        out += p[:, dx:dx + w]
    out *= np.float32(1.0 / (2 * r + 1) ** 2)
    return out


def with_context(secondary: np.ndarray, radius: int) -> np.ndarray:
    """(H, W, F) -> (H, W, 2F) float32: the inputs, then their box means (radius 0: the inputs unchanged)."""
    if not radius:
        return secondary
    return np.concatenate([secondary, box_mean(secondary, radius)], axis=2)
