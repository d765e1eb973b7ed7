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
from lbf.features.prefilter import PREFILTER_REACH, nlm_prefilter
from lbf.features.secondary import MAD_REACH, SECONDARY_REACH, secondary_features
from lbf.features.spikes import COLOR_SPIKE_RADIUS, remove_color_spikes, remove_output_spikes
from lbf.features.variance import VARIANCE_BOX_RADIUS, robust_variance
from lbf.filter_inputs import FilterInputs

__all__ = ["PREPROCESS_HALO", "prepare_inputs", "remove_output_spikes", "robust_variance"]

#: Pixels of context preprocessing reads around a pixel: the colour-spike
#: window (27) dominates the feature chain (robust variance 10 + prefilter 10
#: + 7x7 statistics 3 = 23) and the MAD estimate (5).
PREPROCESS_HALO: int = max(
    COLOR_SPIKE_RADIUS,
    VARIANCE_BOX_RADIUS + 1,  # colour variance, median-replaced at spikes
    VARIANCE_BOX_RADIUS + PREFILTER_REACH + SECONDARY_REACH,
    MAD_REACH,
)

_GROUP_SIZES = tuple(len(ch.PRIMARY_FEATURES[g]) for g in ch.SECONDARY_GROUPS)


def prepare_inputs(buffers: PixelBuffers) -> FilterInputs:
    """Everything the LBF filter and network need from a noisy render.

    1. robust variance of every used feature's mean (colour and the five groups);
    2. colour spike removal (55x55 window, 10 sigma) on colour mean and its variance;
    3. NL-means prefilter of the five feature groups (means and variances);
    4. the 36 secondary features (MAD from raw means, the rest from prefiltered ones).
    Returns FilterInputs with float32 (H, W, C) arrays.
    """
    color_var = robust_variance(buffers[ch.COLOR])
    color, color_var, _ = remove_color_spikes(buffers.color, color_var)
    raw = np.concatenate([buffers[g].mean for g in ch.SECONDARY_GROUPS], axis=-1)
    raw_var = np.concatenate([robust_variance(buffers[g]) for g in ch.SECONDARY_GROUPS], axis=-1)
    feats, feat_var = nlm_prefilter(raw, raw_var, _GROUP_SIZES)
    secondary = secondary_features(raw, feats, feat_var, buffers.spp, _GROUP_SIZES)
    return FilterInputs(color=color, color_var=color_var, features=feats, feature_var=feat_var,
                        secondary=secondary, spp=int(buffers.spp))
