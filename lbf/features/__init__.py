"""LBF preprocessing: robust variances, colour spike removal, feature prefilter and the 36 secondary features.

numpy + numba only (``lbf denoise`` runs it without torch). Public API:

- ``prepare_inputs(buffers, config=FeatureConfig()) -> FilterInputs`` (lbf.features.config: the switches
  between ours and the LBF authors' choices)
- ``PREPROCESS_HALO``: context (pixels) a tile needs so that its interior
  matches the full-image result exactly; ``preprocess_halo(config)`` the same for a FeatureConfig
  (the colour features reach further)
- ``spikes.remove_output_spikes(image)``: post-filter spike removal

Steps and every interpretation are documented in docs/features.md.
"""
from __future__ import annotations

import numpy as np

from lbf import channels as ch
from lbf.buffers import PixelBuffers
from lbf.features._kernels import stack_planar, to_hwc
from lbf.features.color import COLOR_FEATURE_REACH, color_features
from lbf.features.context import with_context
from lbf.features.prefilter import PREFILTER_REACH, nlm_prefilter_planar
from lbf.features.config import FeatureConfig
from lbf.features.secondary import MAD_PER_CHANNEL_REACH, MAD_REACH, SECONDARY_REACH, secondary_planar
from lbf.features.spikes import (COLOR_SPIKE_RADIUS, COLOR_SPIKE_SIGMAS, VARIANCE_SPIKE_RADIUS, hwc_with_medians,
                                 remove_color_spikes_planar, remove_output_spikes, remove_variance_spikes_planar,
                                 spike_mask_planar)
from lbf.features._workspace import Workspace, borrowed, release_workspace
from lbf.features.variance import VARIANCE_BOX_RADIUS, robust_variance, robust_variance_planar
from lbf.filter_inputs import FilterInputs

__all__ = ["PREPROCESS_HALO", "FeatureConfig", "preprocess_halo", "prepare_inputs", "release_workspace",
           "remove_output_spikes", "robust_variance", "screen_offset"]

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
    MAD_PER_CHANNEL_REACH,
)


def preprocess_halo(config: FeatureConfig | None = None) -> int:
    """PREPROCESS_HALO for ``config``: the colour features (FeatureConfig.color_features) read a 21x21 window
    of the prepared colour and variance, whose own context is at most PREPROCESS_HALO; the context features
    (FeatureConfig.context_radius) read r more pixels of all of those."""
    if config is None:
        return PREPROCESS_HALO
    return PREPROCESS_HALO + (COLOR_FEATURE_REACH if config.color_features else 0) + config.context_radius

_GROUP_SIZES = tuple(len(ch.PRIMARY_FEATURES[g]) for g in ch.SECONDARY_GROUPS)
_GSTART = np.concatenate([[0], np.cumsum(_GROUP_SIZES)]).astype(np.int64)
_NC = 3 + int(_GSTART[-1])  # colour + the five groups' channels (16)
_NG = len(_GROUP_SIZES)


def _stack_planar(buffers: PixelBuffers, stat: str, out: np.ndarray | None = None) -> np.ndarray:
    """(16, H, W) float32: colour then the five groups' channels of one statistic (into ``out`` if given).

    The statistics may be views (tiles of lbf denoise): they are read in place, not copied first."""
    feats = (ch.COLOR,) + ch.SECONDARY_GROUPS
    return stack_planar(tuple(np.asarray(buffers[f].stat(stat), dtype=np.float32) for f in feats), out=out)


def variance_spike_mask(raw_var: np.ndarray, out: np.ndarray | None = None) -> np.ndarray | None:
    """(H, W) bool pixels whose colour variance is a spike (spikes.remove_variance_spikes_planar's test) of
    planar (3, H, W) float32 robust colour variance; None: no variance-spike step (benches switch it off)."""
    return spike_mask_planar(raw_var, VARIANCE_SPIKE_RADIUS, COLOR_SPIKE_SIGMAS, out=out)


def screen_offset(buffers: PixelBuffers) -> np.ndarray | None:
    """(H, W, 2) float32 mean raster position of each pixel's samples (the screen feature's mean, x then y)
    minus the pixel centre, or None when the buffers hold no screen mean.

    The pixel is the one the mean lies in (floor of the mean; screen positions are absolute, so a tile gives
    its pixels the same offsets as the whole image); clipped to [-0.5, 0.5]."""
    stats = buffers.features.get(ch.SCREEN)
    if stats is None or stats.mean is None:
        return None
    pos = np.asarray(stats.mean, dtype=np.float64)
    return np.clip(pos - np.floor(pos) - 0.5, -0.5, 0.5).astype(np.float32)


def prepare_inputs(buffers: PixelBuffers, config: FeatureConfig | None = None) -> FilterInputs:
    """Everything the LBF filter and network need from a noisy render.

    1. robust variance of every used feature's mean (colour and the five groups);
    2. colour spike removal (55x55 window, 10 sigma) on colour mean and its variance, then the same test
       on the colour variance alone (a surviving firefly's variance is replaced by its 3x3 median);
    3. NL-means prefilter of the five feature groups (means and variances);
    4. the 36 secondary features (MAD from raw means, the rest from prefiltered ones), and with
       ``config.color_features`` the 6 colour-noise features after them (lbf.features.color), and with
       ``config.context_radius`` r > 0 the box means of all of them (lbf.features.context);
    plus the screen offsets (screen_offset) when the buffers have the screen feature.
    ``config``: FeatureConfig (None: the defaults, ours); its "paper" preset (lbf.presets) switches steps 2-4
    to the LBF authors' choices (docs/features.md, "Presets").
    Returns FilterInputs with float32 (H, W, C) arrays (new arrays). Work is planar (C, H, W) inside, in
    the process-wide scratch of lbf.features._workspace (reused by the next call: no fresh pages).
    """
    cfg = FeatureConfig() if config is None else config
    with borrowed() as ws:
        return _prepare(buffers, ws, cfg)


def _prepare(buffers: PixelBuffers, ws: Workspace, cfg: FeatureConfig) -> FilterInputs:
    """prepare_inputs with scratch from ``ws``.

    Slots and what they hold in turn (a slot is reused once its contents are dead):
    A: means (16); B: sample variances (16), then prefiltered means (13); C: half-buffer 0, then the
    half-buffer variance (16), then prefiltered variances (13); D: half-buffer 1 (16), then robust
    variances (16), then the MAD scratch (18); S: the 36 secondary features.
    """
    h, w = buffers.height, buffers.width
    nf = _NC - 3
    mean = _stack_planar(buffers, ch.MEAN, ws.planar("A", _NC, h, w))
    var = _stack_planar(buffers, ch.VAR, ws.planar("B", _NC, h, w))
    half0 = _stack_planar(buffers, ch.HALF0, ws.planar("C", _NC, h, w))
    d_slot = ws.planar("D", nf + _NG, h, w)  # its largest use first: the later views share these pages
    half1 = _stack_planar(buffers, ch.HALF1, d_slot[:_NC])
    rvar = robust_variance_planar(var, half0, half1, out=d_slot[:_NC], half_var=half0)
    if cfg.color_spike_test == "variance":
        # the LBF authors' rule: only the colour variance is tested (its own window) and replaced
        vspikes = spike_mask_planar(rvar[:3], VARIANCE_SPIKE_RADIUS, COLOR_SPIKE_SIGMAS, ddof=cfg.spike_ddof)
        color = to_hwc(mean[:3])
        color_var = hwc_with_medians(rvar[:3], vspikes)
    elif cfg.spike_ddof == 0:
        # colour: spikes of the mean (window test) -> median of mean and variance; variance spikes -> median variance
        spikes = spike_mask_planar(mean[:3], COLOR_SPIKE_RADIUS, COLOR_SPIKE_SIGMAS)
        vspikes = variance_spike_mask(rvar[:3])
        color = hwc_with_medians(mean[:3], spikes)
        color_var = hwc_with_medians(rvar[:3], spikes if vspikes is None else spikes | vspikes)
    else:
        spikes = spike_mask_planar(mean[:3], COLOR_SPIKE_RADIUS, COLOR_SPIKE_SIGMAS, ddof=cfg.spike_ddof)
        vspikes = spike_mask_planar(rvar[:3], VARIANCE_SPIKE_RADIUS, COLOR_SPIKE_SIGMAS, ddof=cfg.spike_ddof)
        color = hwc_with_medians(mean[:3], spikes)
        color_var = hwc_with_medians(rvar[:3], spikes | vspikes)
    raw = mean[3:]
    feats = ws.planar("B", nf, h, w)
    feat_var = ws.planar("C", nf, h, w)
    nlm_prefilter_planar(raw, rvar[3:], _GSTART, out=(feats, feat_var), count_outside=cfg.prefilter_count_outside)
    # the sampling-rate feature is per pixel (1/n of each pixel's own count; constant when uniform)
    secondary = secondary_planar(raw, feats, feat_var, buffers.pixel_spp, _GSTART,
                                 out=ws.planar("S", 36, h, w), scratch=d_slot, mad=cfg.mad)
    secondary = to_hwc(secondary)
    if cfg.color_features:
        secondary = np.concatenate([secondary, color_features(color, color_var)], axis=2)
    secondary = with_context(secondary, cfg.context_radius)
    return FilterInputs(color=color, color_var=color_var, features=to_hwc(feats), feature_var=to_hwc(feat_var),
                        secondary=secondary, spp=buffers.spp, screen_offset=screen_offset(buffers))
