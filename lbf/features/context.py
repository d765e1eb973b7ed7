"""Context features (FeatureConfig.context_radius): the network's inputs averaged over a box around each pixel.

LBF's network sees one pixel's 36 features. The θ an oracle fits per pixel is smooth where the scene is and
changes at edges, so a view of the neighbourhood may predict it better (docs/features.md, "Context
features"). With radius r the box mean over the (2r+1)² window of every input is appended; the image edge is
replicated. Each output is the same float32 sum in the same order (rows −r..r, then columns −r..r)
wherever the image is cut, so tiles with a halo of r more pixels reproduce the whole image bit for bit.
"""
from __future__ import annotations

import numba as nb
import numpy as np

from lbf._parallel import run
from lbf.features._kernels import _OPTS, prefer_512_bit


@nb.njit(**_OPTS)
def _box_rows(start: int, stop: int, x: np.ndarray, r: int, out: np.ndarray) -> None:
    """Rows [start, stop) of out (H, W, C) <- box mean of x (H, W, C) float32, edges replicated: per column
    the 2r+1 rows added in order −r..r, then per pixel the 2r+1 columns of that in order −r..r."""
    prefer_512_bit()
    h, w, c = x.shape
    scale = np.float32(1.0 / ((2 * r + 1) * (2 * r + 1)))
    col = np.empty((w + 2 * r) * c, np.float32)
    for y in range(start, stop):
        first = x[min(max(y - r, 0), h - 1)].reshape(w * c)
        for i in range(w * c):
            col[r * c + i] = first[i]
        for dy in range(-r + 1, r + 1):
            row = x[min(max(y + dy, 0), h - 1)].reshape(w * c)
            for i in range(w * c):
                col[r * c + i] += row[i]
        for k in range(r):  # the replicated edge columns of the summed row
            for ch in range(c):
                col[k * c + ch] = col[r * c + ch]
                col[(w + r + k) * c + ch] = col[(w + r - 1) * c + ch]
        o = out[y].reshape(w * c)
        for i in range(w * c):
            o[i] = col[i]
        for dx in range(1, 2 * r + 1):
            for i in range(w * c):
                o[i] += col[dx * c + i]
        for i in range(w * c):
            o[i] *= scale


def replicated_box_mean(x: np.ndarray, radius: int) -> np.ndarray:
    """(H, W, C) float32 -> (H, W, C) float32: the mean over the (2r+1)x(2r+1) window, edges replicated.

    Separable: the 2r+1 vertically shifted rows summed in order -r..r, then the horizontal shifts; multiplied
    by 1/(2r+1)² in float32. radius 0 returns a copy. (Not lbf.features._kernels.box_mean, the preprocessing's
    planar mean over the window cut at the image edge: the two sums differ at the borders by design.)"""
    x = np.ascontiguousarray(x, np.float32)
    if x.ndim != 3:
        raise ValueError(f"replicated_box_mean needs (H, W, C), got shape {x.shape}")
    r = int(radius)
    if r < 0:
        raise ValueError(f"box radius must be >= 0, got {radius}")
    out = np.empty_like(x)
    run(_box_rows, x.shape[0], x, r, out)
    return out


def with_context(secondary: np.ndarray, radius: int) -> np.ndarray:
    """(H, W, F) -> (H, W, 2F) float32: the inputs, then their box means (radius 0: the inputs unchanged)."""
    if not radius:
        return secondary
    return np.concatenate([secondary, replicated_box_mean(secondary, radius)], axis=2)
