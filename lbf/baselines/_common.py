"""Shared helpers of the classical baselines (NLM, SURE; read-only for LWR/RPF).

Stable API (other baselines import it):

- ``resolve_params(cls, params, overrides) -> params``: a frozen params dataclass
  from an optional instance plus keyword overrides (unknown names: TypeError).
- ``box_filter(image, radius) -> image``: mean over the (2r+1)^2 box, counting only
  in-image pixels (no padding bias at borders).
- ``separable_filter(image, taps) -> image``: the same with a symmetric 1-D kernel
  applied along x then y, renormalised over in-image taps.
- ``pbrt_gaussian_taps(width, alpha) -> taps``: exp(-a d^2) - exp(-a w^2) at integer d.
- ``normalized_world(buffers) -> (mean, var)``: world position scaled by 1/scene extent.
- ``as_output(image) -> image``: float32 contiguous (H, W, 3), NaN/Inf replaced by 0.

Images are float32 HWC numpy arrays; hot loops are numba (rows shared by threads, lbf._parallel).
"""
from __future__ import annotations

import dataclasses
from typing import Any, TypeVar

import numba as nb
import numpy as np

from lbf._parallel import run
from lbf import channels as ch
from lbf.buffers import PixelBuffers

P = TypeVar("P")


def resolve_params(cls: type[P], params: P | None, overrides: dict[str, Any]) -> P:
    """``params`` (or ``cls()``) with ``overrides`` replaced; unknown field names raise TypeError."""
    base = cls() if params is None else params
    if not isinstance(base, cls):
        raise TypeError(f"params must be a {cls.__name__}, got {type(base).__name__}")
    names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(overrides) - names)
    if unknown:
        raise TypeError(f"unknown {cls.__name__} options: {', '.join(unknown)}; known: {', '.join(sorted(names))}")
    return dataclasses.replace(base, **overrides) if overrides else base  # type: ignore[type-var]


@nb.njit(cache=True, nogil=True, error_model="numpy")
def _filter_rows_items(row0: int, row1: int, img: np.ndarray, taps: np.ndarray, out: np.ndarray) -> None:
    """Rows [row0, row1) of _filter_rows into out."""
    h, w, c = img.shape
    r = (taps.shape[0] - 1) // 2
    for y in range(row0, row1):
        for x in range(w):
            k0 = max(0, r - x)
            k1 = min(taps.shape[0], w - x + r)
            norm = 0.0
            for k in range(k0, k1):
                norm += taps[k]
            for cc in range(c):
                acc = 0.0
                for k in range(k0, k1):
                    acc += taps[k] * img[y, x + k - r, cc]
                out[y, x, cc] = acc / norm


def _filter_rows(img: np.ndarray, taps: np.ndarray) -> np.ndarray:
    """Along axis 1 of (H, W, C) float64: sum_k taps[k] img[y, x+k-r] / sum of in-image taps."""
    out = np.empty_like(img)
    run(_filter_rows_items, img.shape[0], img, taps, out)
    return out


@nb.njit(cache=True, nogil=True, error_model="numpy")
def _box_rows_items(row0: int, row1: int, img: np.ndarray, r: int, out: np.ndarray) -> None:
    """Rows [row0, row1) of _box_rows into out."""
    h, w, c = img.shape
    for y in range(row0, row1):
        for cc in range(c):
            acc = 0.0
            for x in range(min(r, w - 1) + 1):
                acc += img[y, x, cc]
            for x in range(w):
                lo = max(0, x - r)
                hi = min(w - 1, x + r)
                out[y, x, cc] = acc / (hi - lo + 1)
                if x + r + 1 < w:
                    acc += img[y, x + r + 1, cc]
                if x - r >= 0:
                    acc -= img[y, x - r, cc]


def _box_rows(img: np.ndarray, r: int) -> np.ndarray:
    """Running-sum box mean along axis 1 of (H, W, C) float64, in-image pixels only."""
    out = np.empty_like(img)
    run(_box_rows_items, img.shape[0], img, int(r), out)
    return out


def box_filter(image: np.ndarray, radius: int) -> np.ndarray:
    """(H, W, C) or (H, W) box mean of side 2*radius+1; returns float32 of the same shape.

    Accumulates in float64 (running sums); at borders only in-image pixels count.
    """
    arr = np.asarray(image)
    squeeze = arr.ndim == 2
    x = np.ascontiguousarray(arr[..., None] if squeeze else arr, dtype=np.float64)
    if radius > 0:
        x = _box_rows(x, int(radius))
        x = np.ascontiguousarray(_box_rows(np.ascontiguousarray(x.transpose(1, 0, 2)), int(radius)).transpose(1, 0, 2))
    out = x.astype(np.float32)
    return out[..., 0] if squeeze else out


def separable_filter(image: np.ndarray, taps: np.ndarray) -> np.ndarray:
    """(H, W, C) or (H, W) filtered by the odd-length symmetric ``taps`` along x then y (float32 out).

    Each output is renormalised by the sum of the taps that fall inside the image.
    """
    arr = np.asarray(image)
    t = np.ascontiguousarray(taps, dtype=np.float64)
    if t.ndim != 1 or t.shape[0] % 2 != 1 or (t < 0).any() or t.sum() <= 0:
        raise ValueError("taps must be a 1-D odd-length non-negative kernel with positive sum")
    squeeze = arr.ndim == 2
    x = np.ascontiguousarray(arr[..., None] if squeeze else arr, dtype=np.float64)
    x = _filter_rows(x, t)
    x = np.ascontiguousarray(_filter_rows(np.ascontiguousarray(x.transpose(1, 0, 2)), t).transpose(1, 0, 2))
    out = x.astype(np.float32)
    return out[..., 0] if squeeze else out


def pbrt_gaussian_taps(width: int = 2, alpha: float = 0.5) -> np.ndarray:
    """Truncated Gaussian ``max(0, exp(-alpha d^2) - exp(-alpha width^2))`` at d = -width..width (float64).

    pbrt's Gaussian reconstruction filter; with width 2 the outer taps are 0 (a 3-tap kernel).
    """
    d = np.arange(-width, width + 1, dtype=np.float64)
    return np.maximum(np.exp(-alpha * d * d) - np.exp(-alpha * width * width), 0.0)


def normalized_world(buffers: PixelBuffers) -> tuple[np.ndarray, np.ndarray]:
    """World position divided by the scene extent, and its variance: ((H,W,3), (H,W,3)) float32.

    The extent is the diagonal of the bounding box of all pixels' world positions
    (floored at 1e-6), so distances are in [0, 1] like the normalised camera depth the
    published methods use (our buffers carry no camera depth).
    """
    world = buffers[ch.WORLD]
    mean = world.mean.astype(np.float64)
    lo = mean.reshape(-1, 3).min(axis=0) if mean.size else np.zeros(3)
    hi = mean.reshape(-1, 3).max(axis=0) if mean.size else np.zeros(3)
    extent = max(float(np.linalg.norm(hi - lo)), 1e-6)
    return ((mean - lo) / extent).astype(np.float32), (world.var / (extent * extent)).astype(np.float32)


def as_output(image: np.ndarray) -> np.ndarray:
    """Contiguous float32 (H, W, 3) with non-finite values set to 0 (a filter must never emit NaN)."""
    out = np.ascontiguousarray(image, dtype=np.float32)
    if not np.isfinite(out).all():
        out = np.where(np.isfinite(out), out, np.float32(0.0)).astype(np.float32)
    return out
