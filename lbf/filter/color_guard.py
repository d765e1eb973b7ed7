"""The colour guard of the "bilateral_color" variant (FilterConfig.color_guard_radius; docs/filter.md).

The learned colour weight θ_colour turns the colour term down where that smooths noise, and the network
cannot see where the colour term is all that keeps a small highlight apart (a light's reflection on a
black mirror sphere, a caustic on a flat floor: the features are flat there). The guard raises θ_colour
to at least 1 (the constant λ of the plain bilateral filter) at every pixel that has a much brighter
pixel near it:

    ū = mean over RGB of c / (1 + c),  c = max(colour, 0)       (the prepared colour, before demodulation)
    guarded  ⇔  max over the (2R+1)² window of ū  −  ū_i  >  threshold      (window truncated at the border)

ū lies in [0, 1), so the threshold is a contrast in compressed units, the same for any exposure where c ≫ 1.
FilterConfig.color_guard_floor sets the raised value (default 1), and FilterConfig.color_guard_source what
colour the mask compares: the pixels' own ("color", default) or its NL-means prefilter ("prefiltered",
guard_color), with which a noisy bright neighbour no longer counts as a much brighter pixel.
"""
from __future__ import annotations

from typing import Any

import numpy as np


def compressed_level(color: np.ndarray) -> np.ndarray:
    """ū (H, W) float32 in [0, 1): the mean over RGB of c / (1 + c), c = max(colour, 0); colour (H, W, 3)."""
    c = np.maximum(np.asarray(color, np.float32), np.float32(0.0))
    return np.ascontiguousarray((c / (np.float32(1.0) + c)).mean(axis=-1, dtype=np.float32))


def window_max(level: np.ndarray, radius: int) -> np.ndarray:
    """(H, W) float32: the maximum of ``level`` (H, W) over the (2·radius+1)² window, truncated at the border."""
    out = np.array(level, np.float32, copy=True)
    for axis in (0, 1):
        src = out.copy()
        n = src.shape[axis]
        for d in range(1, min(int(radius), n - 1) + 1):
            lo = [slice(None)] * 2
            hi = [slice(None)] * 2
            lo[axis], hi[axis] = slice(0, n - d), slice(d, n)
            np.maximum(out[tuple(lo)], src[tuple(hi)], out=out[tuple(lo)])  # the neighbour d after
            np.maximum(out[tuple(hi)], src[tuple(lo)], out=out[tuple(hi)])  # the neighbour d before
    return out


def guard_mask(color: np.ndarray, radius: int, threshold: float) -> np.ndarray:
    """(H, W) bool: pixels within ``radius`` of a pixel whose ū exceeds theirs by more than ``threshold``."""
    level = compressed_level(color)
    return (window_max(level, radius) - level) > np.float32(threshold)


def guards(config: Any) -> bool:
    """True when ``config`` (a FilterConfig) guards the colour weight."""
    return getattr(config, "variant", None) == "bilateral_color" and getattr(config, "color_guard_radius", 0) > 0


def guard_color(inputs: Any, config: Any) -> np.ndarray:
    """(H, W, 3) float32: the colour the guard's mask compares for FilterInputs ``inputs`` (before
    demodulation): ``inputs.color``, or for ``config.color_guard_source == "prefiltered"`` its NL-means
    prefilter with ``inputs.color_var`` (lbf.features.prefilter.nlm_prefilter_planar, the three channels as one
    group; it reaches PREFILTER_REACH pixels). ``inputs.color`` also when the config has no guard."""
    if not guards(config) or getattr(config, "color_guard_source", "color") == "color":
        return inputs.color
    from lbf.features._kernels import to_hwc, to_planar
    from lbf.features.prefilter import nlm_prefilter_planar

    mean, _ = nlm_prefilter_planar(to_planar(inputs.color), to_planar(inputs.color_var), np.array([0, 3], np.int64))
    return to_hwc(mean)


def guard_floor(config: Any) -> float:
    """The value θ_colour is raised to at the guarded pixels (FilterConfig.color_guard_floor, default 1)."""
    return float(getattr(config, "color_guard_floor", 1.0))


def guarded_theta(theta: np.ndarray, color: np.ndarray, config: Any) -> np.ndarray:
    """θ (H, W, 7) with θ_colour raised to >= color_guard_floor at the guarded pixels of ``color`` (H, W, 3: what
    guard_color returns); θ itself when the config has no guard (a copy otherwise; float32)."""
    if not guards(config):
        return theta
    mask = guard_mask(color, config.color_guard_radius, config.color_guard_threshold)
    out = np.array(theta, np.float32, copy=True)
    out[..., 6] = np.where(mask, np.maximum(out[..., 6], np.float32(guard_floor(config))), out[..., 6])
    return out


__all__ = ["compressed_level", "window_max", "guard_mask", "guards", "guard_color", "guard_floor", "guarded_theta"]
