"""Albedo demodulation of the filtered colour (FilterConfig.albedo_demodulation; docs/filter.md).

With it on, the filter averages c / m instead of c and multiplies its output by m again, per pixel, where
m = (max(t, ALBEDO_FLOOR) + ALBEDO_EPS) / TYPICAL_ALBEDO and t is the pixel's prefiltered first-hit texture
(the texture1 feature, per channel). Texture detail then no longer has to survive the averaging: the filter
smooths what multiplies the albedo (mostly irradiance), and the output takes the pixel's own albedo back.
The weights still come from the same features and the colour term compares the demodulated colour.

- Dividing by TYPICAL_ALBEDO keeps the demodulated colour on the scale of c (m ≈ 1 for a mid-grey surface),
  so the colour term's compressed distance and its ε behave as for the plain colour. Without it, a
  scene of albedo ~0.5 had its colour doubled and fireflies leaked (held-out indirect scene, 4 spp: 1.8× the
  relMSE); a constant instead of the image's mean albedo keeps tiles equal to the whole image.
- ALBEDO_FLOOR bounds the division, and pixels whose texture is below NO_SURFACE in every channel (sky,
  emitters, black) get m = 1: dividing a bright window pixel by a near-zero albedo made it leak into the
  wall beside it (window_room, 4 spp: 2.5×).
- The prefiltered texture, not the raw per-pixel mean: at 4–8 spp the raw mean of a high-frequency
  texture is noisy, and demodulating by it was 1.1–4× worse than the plain filter.
"""
from __future__ import annotations

from dataclasses import replace
from typing import Any, Final

import numpy as np

from lbf import channels as ch
from lbf.filter_inputs import FilterInputs, group_slices

ALBEDO_FLOOR: Final[float] = 0.1
ALBEDO_EPS: Final[float] = 0.02
NO_SURFACE: Final[float] = 0.02
TYPICAL_ALBEDO: Final[float] = 0.5


def remodulation_factor(features: np.ndarray) -> np.ndarray:
    """m (H, W, 3) float32 > 0 from the prefiltered features (H, W, 13) (FilterInputs.features): the filter
    averages colour / m and multiplies its output by m (module docstring)."""
    t = np.maximum(features[..., group_slices()[ch.TEXTURE1]], 0).astype(np.float32)
    m = (np.maximum(t, np.float32(ALBEDO_FLOOR)) + np.float32(ALBEDO_EPS)) / np.float32(TYPICAL_ALBEDO)
    surface = t.max(axis=-1, keepdims=True) >= np.float32(NO_SURFACE)
    return np.ascontiguousarray(np.where(surface, m, np.float32(1.0)), np.float32)


def demodulated(inputs: FilterInputs, config: Any) -> tuple[FilterInputs, np.ndarray | None]:
    """(inputs with colour / m and colour variance / m², m (H, W, 3) float32) when ``config`` (a FilterConfig)
    demodulates, else (inputs, None). Multiply the filter's output by m."""
    if not getattr(config, "albedo_demodulation", False):
        return inputs, None
    m = remodulation_factor(inputs.features)
    return replace(inputs, color=np.ascontiguousarray(inputs.color / m, np.float32),
                   color_var=np.ascontiguousarray(inputs.color_var / (m * m), np.float32)), m
