"""SURE-based selection among cross-bilateral filters (Li, Wu, Chuang 2012)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numba as nb
import numpy as np

from lbf._parallel import run
from lbf import channels as ch
from lbf.baselines._common import as_output, normalized_world, pbrt_gaussian_taps, resolve_params, separable_filter
from lbf.buffers import PixelBuffers


@dataclass(frozen=True)
class SUREParams:
    """Published defaults of Li, Wu, Chuang 2012 (values: docs/baselines.md)."""

    spatial_sigmas: tuple[float, ...] = (1.0, 2.0, 4.0, 8.0)  # candidate bank, in pixels
    radius_factor: float = 2.0      # window radius = round(radius_factor * sigma_s)
    sigma_normal: float = 0.8
    sigma_texture: float = 0.25
    sigma_depth: float = 0.6
    variance_floor: float = 1e-2    # max(v_i + v_j, floor) in the feature term
    smoothing_sigma: float = 4.0    # cross-bilateral that smooths the SURE maps
    prefilter_width: int = 2        # pbrt Gaussian (width, alpha) giving SURE's reference
    prefilter_alpha: float = 0.5

    def __post_init__(self) -> None:
        if not self.spatial_sigmas or min(self.spatial_sigmas) <= 0:
            raise ValueError("SURE spatial_sigmas must be a non-empty tuple of positive values")
        if min(self.sigma_normal, self.sigma_texture, self.sigma_depth, self.variance_floor,
               self.radius_factor, self.prefilter_alpha) <= 0:
            raise ValueError("SURE feature sigmas, variance_floor, radius_factor and prefilter_alpha must be > 0")
        if self.smoothing_sigma < 0 or self.prefilter_width < 1:
            raise ValueError("SURE smoothing_sigma must be >= 0 and prefilter_width >= 1")

    def radius(self, sigma: float) -> int:
        return max(1, int(round(self.radius_factor * sigma)))


@dataclass(frozen=True)
class SUREDetails:
    """What SURE computed. S = number of candidate filters.

    image (H,W,3) float32 output; selection (H,W) int64 index into ``sigmas``;
    sure (S,H,W) float32 smoothed SURE maps; candidates (S,H,W,3) float32 filtered images.
    """

    image: np.ndarray
    selection: np.ndarray
    sure: np.ndarray
    candidates: np.ndarray
    sigmas: tuple[float, ...]


def _bilateral_bank(values: np.ndarray, feats: np.ndarray, fvar: np.ndarray, gstart: np.ndarray,
                    inv_two_sigma2: np.ndarray, var_floor: float, spatial: np.ndarray,
                    radii: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cross-bilateral filters sharing one feature factor, one per spatial kernel.

    values (H,W,C); feats (H,W,D) with group g in columns gstart[g]:gstart[g+1];
    fvar (H,W,G) per-group variance (sum over components); spatial (S,2R+1,2R+1)
    spatial weights, R = max(radii). The feature factor of pair (i, j) is
    exp(-sum_g inv_two_sigma2[g] * |f_ig - f_jg|^2 / max(v_ig + v_jg, var_floor)).
    Returns (filtered (S,H,W,C) float32, w_ii / sum_j w_ij (S,H,W) float32). Rows shared by threads.
    """
    h, w, c = values.shape
    ns = spatial.shape[0]
    out = np.empty((ns, h, w, c), np.float32)
    ratio = np.empty((ns, h, w), np.float32)
    run(_bilateral_rows, h, values, feats, fvar, gstart, inv_two_sigma2, float(var_floor), spatial, radii, out, ratio)
    return out, ratio


@nb.njit(cache=True, nogil=True, error_model="numpy")
def _bilateral_rows(row0: int, row1: int, values: np.ndarray, feats: np.ndarray, fvar: np.ndarray,
                    gstart: np.ndarray, inv_two_sigma2: np.ndarray, var_floor: float, spatial: np.ndarray,
                    radii: np.ndarray, out: np.ndarray, ratio: np.ndarray) -> None:
    """Rows [row0, row1) of _bilateral_bank into out, ratio."""
    h, w, c = values.shape
    ns = spatial.shape[0]
    ng = gstart.shape[0] - 1
    rmax = (spatial.shape[1] - 1) // 2
    for y in range(row0, row1):
        acc = np.zeros((ns, c))
        wsum = np.zeros(ns)
        for x in range(w):
            acc[:] = 0.0
            wsum[:] = 0.0
            for yy in range(max(0, y - rmax), min(h, y + rmax + 1)):
                oy = yy - y
                for xx in range(max(0, x - rmax), min(w, x + rmax + 1)):
                    ox = xx - x
                    e = 0.0
                    for g in range(ng):
                        d2 = 0.0
                        for q in range(gstart[g], gstart[g + 1]):
                            diff = feats[y, x, q] - feats[yy, xx, q]
                            d2 += diff * diff
                        e += inv_two_sigma2[g] * d2 / max(fvar[y, x, g] + fvar[yy, xx, g], var_floor)
                    if e > 80.0:  # factor < 2e-35: no visible contribution (centre has e = 0)
                        continue
                    ff = np.exp(-e)
                    dist = max(abs(oy), abs(ox))
                    for s in range(ns):
                        if dist > radii[s]:
                            continue
                        wt = ff * spatial[s, oy + rmax, ox + rmax]
                        wsum[s] += wt
                        for cc in range(c):
                            acc[s, cc] += wt * values[yy, xx, cc]
            for s in range(ns):
                # the centre term alone gives wsum >= 1
                for cc in range(c):
                    out[s, y, x, cc] = acc[s, cc] / wsum[s]
                ratio[s, y, x] = 1.0 / wsum[s]


def _spatial_table(sigmas: tuple[float, ...], radii: list[int]) -> np.ndarray:
    rmax = max(radii)
    d = np.arange(-rmax, rmax + 1, dtype=np.float64)
    d2 = d[:, None] ** 2 + d[None, :] ** 2
    tables = [np.exp(-d2 / (2.0 * s * s)) for s in sigmas]
    return np.ascontiguousarray(np.stack(tables))


def sure_features(buffers: PixelBuffers, params: SUREParams) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Feature stack of the SURE filters: normal, texture1, normalised world ("depth").

    Returns feats (H,W,9) float32, per-group variance (H,W,3) float32 (sum over
    components), group starts (4,) int64 and 1/(2 sigma_g^2) (3,) float64.
    """
    wmean, wvar = normalized_world(buffers)
    groups = [(buffers[ch.NORMAL].mean, buffers[ch.NORMAL].var, params.sigma_normal),
              (buffers[ch.TEXTURE1].mean, buffers[ch.TEXTURE1].var, params.sigma_texture),
              (wmean, wvar, params.sigma_depth)]
    feats = np.ascontiguousarray(np.concatenate([g[0] for g in groups], axis=-1), dtype=np.float32)
    fvar = np.ascontiguousarray(np.stack([g[1].sum(axis=-1) for g in groups], axis=-1), dtype=np.float32)
    sizes = [g[0].shape[-1] for g in groups]
    gstart = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    inv = np.array([1.0 / (2.0 * g[2] ** 2) for g in groups], np.float64)
    return feats, fvar, gstart, inv


def sure_select(buffers: PixelBuffers, params: SUREParams) -> SUREDetails:
    """Run the candidate bank, compute and smooth SURE, and select per pixel (see SUREDenoiser)."""
    color = buffers[ch.COLOR]
    y = np.ascontiguousarray(color.mean, dtype=np.float64)
    var = np.maximum(color.var.astype(np.float64), 0.0)
    feats, fvar, gstart, inv = sure_features(buffers, params)
    sigmas = tuple(float(s) for s in params.spatial_sigmas)
    radii = [params.radius(s) for s in sigmas]
    cands, ratio = _bilateral_bank(y, feats, fvar, gstart, inv, params.variance_floor,
                                   _spatial_table(sigmas, radii), np.array(radii, np.int64))
    # SURE's reference: a lightly prefiltered colour and variance (never filtered further)
    taps = pbrt_gaussian_taps(params.prefilter_width, params.prefilter_alpha)
    r = separable_filter(y, taps).astype(np.float64)
    vr = separable_filter(var, taps).astype(np.float64)
    sure = np.empty((len(sigmas),) + y.shape[:2], np.float64)
    for s in range(len(sigmas)):
        err = (cands[s].astype(np.float64) - r) ** 2 + 2.0 * vr * ratio[s][..., None].astype(np.float64) - vr
        sure[s] = err.mean(axis=-1)
    if params.smoothing_sigma > 0:
        rs = params.radius(params.smoothing_sigma)
        maps = np.ascontiguousarray(sure.transpose(1, 2, 0))
        smoothed, _ = _bilateral_bank(maps, feats, fvar, gstart, inv, params.variance_floor,
                                      _spatial_table((params.smoothing_sigma,), [rs]), np.array([rs], np.int64))
        sure = smoothed[0].transpose(2, 0, 1).astype(np.float64)
    sel = np.argmin(sure, axis=0).astype(np.int64)
    image = np.take_along_axis(cands, sel[None, :, :, None], axis=0)[0]
    return SUREDetails(as_output(image), sel, sure.astype(np.float32), cands, sigmas)


class SUREDenoiser:
    """Per-pixel selection among cross-bilateral filters by Stein's unbiased risk estimate.

    Li, Wu, Chuang, "SURE-based Optimization for Adaptive Sampling and Reconstruction",
    ACM TOG 31(6), SIGGRAPH Asia 2012 (the 2012 cross-bilateral bank). Candidates: spatial
    sigma_s in {1, 2, 4, 8} px (window radius 2 sigma_s), feature factor
    prod_k exp(-|f_ik - f_jk|^2 / (2 sigma_k^2 max(v_ik + v_jk, 1e-2))) with sigma 0.8 normal,
    0.25 texture1, 0.6 depth, no colour range term. SURE per pixel and channel is
    (F_i - r_i)^2 + 2 Var_i w_ii / sum_j w_ij - Var_i, averaged over channels, with r and
    Var the colour and its variance after a pbrt Gaussian prefilter (width 2, alpha 0.5);
    each SURE map is smoothed by a sigma_s = 4 cross-bilateral with the same feature
    factor; the output takes the candidate of least smoothed SURE (hard selection).

    Differs from the paper: no adaptive sampling (one pass at fixed spp). Our buffers
    hold no camera depth, so the "depth" feature is the 3-D world position divided by
    the diagonal of the image's world-space bounding box (3 components, distances in
    [0, 1] like depth / max depth). Multi-component features use the squared
    Euclidean distance and the sum of component variances. Windows are clipped at the
    image border (out-of-image neighbours skipped).
    """

    name = "sure"
    needs_samples = False

    def __init__(self, *, params: SUREParams | None = None, **options: Any) -> None:
        if "spatial_sigmas" in options and options["spatial_sigmas"] is not None:
            options["spatial_sigmas"] = tuple(float(s) for s in options["spatial_sigmas"])
        self.params = resolve_params(SUREParams, params, options)

    def denoise(self, buffers: PixelBuffers) -> np.ndarray:
        """(H, W, 3) float32 filtered colour of ``buffers``."""
        return self.denoise_with_details(buffers).image

    def error_estimate(self, buffers: PixelBuffers) -> np.ndarray:
        """(H, W) float32 relative expected squared error from the SURE maps.

        SURE is an unbiased estimate of each candidate's absolute MSE averaged over RGB (bias and
        variance). The selected candidate's own SURE is the per-pixel minimum of noisy estimates,
        biased low where all are noisy: on a small Cornell box its rank correlation with the true
        error was about 0.1. The risk used is the mean of the bank's smoothed SURE maps (about 0.56
        there; see docs/adaptive.md), made relative by dividing by mean_c(out_c^2) + eps and
        clipped at 0 (SURE can be negative).
        """
        from lbf.metrics import RELMSE_EPSILON

        d = self.denoise_with_details(buffers)
        risk = d.sure.astype(np.float64).mean(axis=0)
        denom = (d.image.astype(np.float64) ** 2).mean(axis=-1) + RELMSE_EPSILON
        return np.nan_to_num(np.maximum(risk, 0.0) / denom, nan=0.0, posinf=0.0).astype(np.float32)

    def denoise_with_details(self, buffers: PixelBuffers) -> SUREDetails:
        """The output plus the selection map, SURE maps and candidate images."""
        return sure_select(buffers, self.params)
