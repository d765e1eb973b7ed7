"""What preprocessing hands the filter and the network: the contract between lbf.features and lbf.filter."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lbf import channels as ch


@dataclass(frozen=True)
class FilterInputs:
    """Per-pixel inputs of the LBF filter, all float32 HWC.

    - ``color`` (H, W, 3): noisy colour mean after colour-variance spike removal (the c̄ the filter averages);
    - ``color_var`` (H, W, 3): robust variance of the colour mean;
    - ``features`` (H, W, 13): NL-means-prefiltered feature means of channels.SECONDARY_GROUPS
      concatenated in that order (world 3, normal 3, texture1 3, texture2 3, visibility 1);
    - ``feature_var`` (H, W, 13): their prefiltered variances (of the mean);
    - ``secondary`` (H, W, F): the network's inputs, not standardised: the 36 secondary features
      (channels.SECONDARY_FEATURE_NAMES order), F = 42 with the colour features after them
      (FeatureConfig.color_features, channels.COLOR_FEATURE_NAMES);
    - ``spp``: samples per pixel of the input (the mean for adaptively sampled input; the
      per-pixel rate is the ``sampling_rate`` secondary feature);
    - ``screen_offset`` (H, W, 2) or None: the mean raster position of the pixel's samples (the ``screen``
      feature's mean, x then y) minus the pixel centre, in pixels, within [-0.5, 0.5]; read by the filter's
      ``spatial='mean_position'`` term only (None when the buffers had no screen feature).
    """

    color: np.ndarray
    color_var: np.ndarray
    features: np.ndarray
    feature_var: np.ndarray
    secondary: np.ndarray
    spp: int | float
    screen_offset: np.ndarray | None = None

    @property
    def height(self) -> int:
        return self.color.shape[0]

    @property
    def width(self) -> int:
        return self.color.shape[1]

    def crop(self, y0: int, y1: int, x0: int, x1: int) -> "FilterInputs":
        c = lambda a: np.ascontiguousarray(a[y0:y1, x0:x1])  # noqa: E731
        return FilterInputs(c(self.color), c(self.color_var), c(self.features), c(self.feature_var),
                            c(self.secondary), self.spp,
                            None if self.screen_offset is None else c(self.screen_offset))


def group_slices() -> dict[str, slice]:
    """Channel slice of each feature group (channels.SECONDARY_GROUPS) in FilterInputs.features."""
    out, start = {}, 0
    for g in ch.SECONDARY_GROUPS:
        n = len(ch.PRIMARY_FEATURES[g])
        out[g] = slice(start, start + n)
        start += n
    return out


FEATURE_CHANNELS = sum(len(ch.PRIMARY_FEATURES[g]) for g in ch.SECONDARY_GROUPS)  # 13
