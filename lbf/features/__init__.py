"""LBF preprocessing: robust variances, colour spike removal, feature prefilter and the 36 secondary features.

numpy + numba only (``lbf denoise`` runs it without torch). Public API:

- ``prepare_inputs(buffers) -> FilterInputs``
- ``PREPROCESS_HALO``: context (pixels) a tile needs so that its interior
  matches the full-image result exactly
- ``spikes.remove_output_spikes(image)``: post-filter spike removal

Steps and every interpretation are documented in docs/features.md.
"""
from __future__ import annotations

import numpy as np

from lbf import channels as ch
from lbf.buffers import PixelBuffers
from lbf.features._kernels import stack_planar, to_hwc
from lbf.features.prefilter import PREFILTER_REACH, nlm_prefilter_planar
from lbf.features.secondary import MAD_REACH, SECONDARY_REACH, secondary_planar
from lbf.features.spikes import (COLOR_SPIKE_RADIUS, VARIANCE_SPIKE_RADIUS, remove_color_spikes_planar,
                                 remove_output_spikes, remove_variance_spikes_planar)
from lbf.features.variance import VARIANCE_BOX_RADIUS, robust_variance, robust_variance_planar
from lbf.filter_inputs import FilterInputs

__all__ = ["PREPROCESS_HALO", "prepare_inputs", "remove_output_spikes", "robust_variance"]

#: Pixels of context preprocessing reads around a pixel: the variance-spike
#: test (its 26-pixel window on the robust variance, itself a 10-pixel box)
#: dominates the colour-spike window (27), the feature chain (robust variance
#: 10 + prefilter 10 + 7x7 statistics 3 = 23) and the MAD estimate (5).
PREPROCESS_HALO: int = max(
    COLOR_SPIKE_RADIUS,
    VARIANCE_SPIKE_RADIUS + VARIANCE_BOX_RADIUS,  # variance spikes: window test on the robust variance
    VARIANCE_BOX_RADIUS + 1,  # colour variance, median-replaced at spikes
    VARIANCE_BOX_RADIUS + PREFILTER_REACH + SECONDARY_REACH,
    MAD_REACH,
)

_GROUP_SIZES = tuple(len(ch.PRIMARY_FEATURES[g]) for g in ch.SECONDARY_GROUPS)
_GSTART = np.concatenate([[0], np.cumsum(_GROUP_SIZES)]).astype(np.int64)


def _stack_planar(buffers: PixelBuffers, stat: str) -> np.ndarray:
    """(16, H, W) float32: colour then the five groups' channels of one statistic."""
    feats = (ch.COLOR,) + ch.SECONDARY_GROUPS
    return stack_planar(tuple(np.ascontiguousarray(buffers[f].stat(stat), dtype=np.float32) for f in feats))


def prepare_inputs(buffers: PixelBuffers) -> FilterInputs:
    """Everything the LBF filter and network need from a noisy render.

    1. robust variance of every used feature's mean (colour and the five groups);
    2. colour spike removal (55x55 window, 10 sigma) on colour mean and its variance, then the same test
       on the colour variance alone (a surviving firefly's variance is replaced by its 3x3 median);
    3. NL-means prefilter of the five feature groups (means and variances);
    4. the 36 secondary features (MAD from raw means, the rest from prefiltered ones).
    Returns FilterInputs with float32 (H, W, C) arrays. Work is planar (C, H, W) inside.
    """
    mean = _stack_planar(buffers, ch.MEAN)
    var = robust_variance_planar(_stack_planar(buffers, ch.VAR), _stack_planar(buffers, ch.HALF0),
                                 _stack_planar(buffers, ch.HALF1))
    color, color_var, _ = remove_color_spikes_planar(mean[:3], var[:3])
    color_var, _ = remove_variance_spikes_planar(var[:3], color_var)
    raw = np.ascontiguousarray(mean[3:])
    feats, feat_var = nlm_prefilter_planar(raw, np.ascontiguousarray(var[3:]), _GSTART)
    # the sampling-rate feature is per pixel (1/n of each pixel's own count; constant when uniform)
    secondary = secondary_planar(raw, feats, feat_var, buffers.pixel_spp, _GSTART)
    return FilterInputs(color=to_hwc(color), color_var=to_hwc(color_var), features=to_hwc(feats),
                        feature_var=to_hwc(feat_var), secondary=to_hwc(secondary), spp=buffers.spp)
