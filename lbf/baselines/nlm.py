"""NL-means with dual-buffer cross filtering (Rousselle, Knaus, Zwicker 2012), colour only."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numba as nb
import numpy as np

from lbf import channels as ch
from lbf.baselines._common import as_output, box_filter, resolve_params
from lbf.buffers import PixelBuffers


@dataclass(frozen=True)
class NLMParams:
    """Published defaults of Rousselle et al. 2012 (values from baselines.md)."""

    window_radius: int = 10          # search window 21x21
    patch_radius: int = 3            # patches 7x7
    k: float = 0.45                  # damping factor
    weight_threshold: float = 0.05   # weights below this are set to 0
    # Not given by the fact sheet: box radius used to smooth the dual-buffer
    # variance (A-B)^2/2 before capping it by the sample variance (our choice).
    variance_smoothing_radius: int = 3

    def __post_init__(self) -> None:
        if self.window_radius < 0 or self.patch_radius < 0 or self.variance_smoothing_radius < 0:
            raise ValueError("NLM radii must be >= 0")
        if self.k <= 0:
            raise ValueError(f"NLM k must be > 0, got {self.k}")
        if not 0.0 <= self.weight_threshold < 1.0:
            raise ValueError(f"NLM weight_threshold must be in [0, 1), got {self.weight_threshold}")


@nb.njit(parallel=True, cache=True)
def _pixel_distances(ua: np.ndarray, va: np.ndarray, ub: np.ndarray, vb: np.ndarray, dy: int, dx: int,
                     k2: float, pr: int, ha: np.ndarray, hb: np.ndarray, hv: np.ndarray) -> None:
    """Per-pixel distances to the pixel at offset (dy, dx) for both buffers, box-summed along x.

    ``ha``/``hb`` receive the row sums (radius ``pr``) of the channel-averaged pixel
    distances computed on buffer A / B; ``hv`` the row sums of the validity mask
    (1 where the offset pixel lies inside the image).
    """
    h, w, c = ua.shape
    for y in nb.prange(h):
        da = np.zeros(w)
        db = np.zeros(w)
        dv = np.zeros(w)
        qy = y + dy
        if 0 <= qy < h:
            for x in range(w):
                qx = x + dx
                if qx < 0 or qx >= w:
                    continue
                sa = 0.0
                sb = 0.0
                for cc in range(c):
                    vp = va[y, x, cc]
                    vq = va[qy, qx, cc]
                    diff = ua[y, x, cc] - ua[qy, qx, cc]
                    sa += (diff * diff - (vp + min(vp, vq))) / (1e-10 + k2 * (vp + vq))
                    vp = vb[y, x, cc]
                    vq = vb[qy, qx, cc]
                    diff = ub[y, x, cc] - ub[qy, qx, cc]
                    sb += (diff * diff - (vp + min(vp, vq))) / (1e-10 + k2 * (vp + vq))
                da[x] = sa / c
                db[x] = sb / c
                dv[x] = 1.0
        # running box sums along x (in-image positions only)
        acc_a = 0.0
        acc_b = 0.0
        acc_v = 0.0
        for x in range(min(pr, w - 1) + 1):
            acc_a += da[x]
            acc_b += db[x]
            acc_v += dv[x]
        for x in range(w):
            ha[y, x] = acc_a
            hb[y, x] = acc_b
            hv[y, x] = acc_v
            if x + pr + 1 < w:
                acc_a += da[x + pr + 1]
                acc_b += db[x + pr + 1]
                acc_v += dv[x + pr + 1]
            if x - pr >= 0:
                acc_a -= da[x - pr]
                acc_b -= db[x - pr]
                acc_v -= dv[x - pr]


@nb.njit(parallel=True, cache=True)
def _accumulate(a: np.ndarray, b: np.ndarray, dy: int, dx: int, pr: int, thresh: float,
                ha: np.ndarray, hb: np.ndarray, hv: np.ndarray,
                out_a: np.ndarray, out_b: np.ndarray, wsum_a: np.ndarray, wsum_b: np.ndarray) -> None:
    """Finish the patch sums along y, turn distances into weights and accumulate the cross filter.

    Buffer A is filtered with weights computed on B (``hb``) and B with weights from A.
    """
    h, w, c = a.shape
    centre = dy == 0 and dx == 0
    for y in nb.prange(h):
        qy = y + dy
        if qy < 0 or qy >= h:
            continue
        y0 = max(0, y - pr)
        y1 = min(h - 1, y + pr)
        for x in range(w):
            qx = x + dx
            if qx < 0 or qx >= w:
                continue
            if centre:
                wa = 1.0
                wb = 1.0
            else:
                sa = 0.0
                sb = 0.0
                sv = 0.0
                for yy in range(y0, y1 + 1):
                    sa += ha[yy, x]
                    sb += hb[yy, x]
                    sv += hv[yy, x]
                # sv >= 1 here: the centre of the patch is a valid pair
                wa = np.exp(-max(0.0, sa / sv))
                wb = np.exp(-max(0.0, sb / sv))
                if wa < thresh:
                    wa = 0.0
                if wb < thresh:
                    wb = 0.0
            if wb > 0.0:
                for cc in range(c):
                    out_a[y, x, cc] += wb * a[qy, qx, cc]
                wsum_b[y, x] += wb
            if wa > 0.0:
                for cc in range(c):
                    out_b[y, x, cc] += wa * b[qy, qx, cc]
                wsum_a[y, x] += wa


def dual_buffer_variance(a: np.ndarray, b: np.ndarray, half_var: np.ndarray, smoothing_radius: int) -> np.ndarray:
    """Variance of one half buffer: min(box((A-B)^2/2), half_var), (H, W, 3) float32.

    ``half_var`` is the sample variance of a half buffer's mean (about 2x the full
    mean's); it caps the smoothed dual-buffer estimate where the box bleeds across edges.
    """
    diff = a.astype(np.float64) - b.astype(np.float64)
    smooth = box_filter((0.5 * diff * diff).astype(np.float32), smoothing_radius)
    return np.minimum(smooth, half_var).astype(np.float32)


def nlm_cross_filter(a: np.ndarray, b: np.ndarray, var_a: np.ndarray, var_b: np.ndarray,
                     params: NLMParams) -> tuple[np.ndarray, np.ndarray]:
    """Cross-filter half buffers: (A filtered with B's weights, B filtered with A's weights).

    All inputs (H, W, C) float32, variances of each half buffer's pixel mean (>= 0).
    Memory is O(H W C): the window is visited one offset at a time.
    """
    if not (a.shape == b.shape == var_a.shape == var_b.shape) or a.ndim != 3:
        raise ValueError(f"NLM inputs must share one (H, W, C) shape, got {a.shape}, {b.shape}, {var_a.shape}, {var_b.shape}")
    a64, b64 = (np.ascontiguousarray(x, dtype=np.float64) for x in (a, b))
    va64, vb64 = (np.ascontiguousarray(np.maximum(x, 0.0), dtype=np.float64) for x in (var_a, var_b))
    h, w, c = a.shape
    ha, hb, hv = np.zeros((h, w)), np.zeros((h, w)), np.zeros((h, w))
    out_a, out_b = np.zeros((h, w, c)), np.zeros((h, w, c))
    wsum_a, wsum_b = np.zeros((h, w)), np.zeros((h, w))
    r, pr, k2 = params.window_radius, params.patch_radius, params.k * params.k
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            _pixel_distances(a64, va64, b64, vb64, dy, dx, k2, pr, ha, hb, hv)
            _accumulate(a64, b64, dy, dx, pr, params.weight_threshold, ha, hb, hv, out_a, out_b, wsum_a, wsum_b)
    # the centre weight is 1, so both sums are >= 1
    return ((out_a / wsum_b[..., None]).astype(np.float32), (out_b / wsum_a[..., None]).astype(np.float32))


class NLMDenoiser:
    """Non-local means on colour with dual-buffer cross filtering.

    Rousselle, Knaus, Zwicker, "Adaptive Rendering with Non-Local Means Filtering",
    ACM TOG 31(6), SIGGRAPH Asia 2012. Window 21x21, patches 7x7, k = 0.45, variance
    cancellation d^2 = [(u_p-u_q)^2 - (V_p + min(V_p, V_q))] / (k^2 (V_p + V_q)),
    weights < 0.05 set to 0, centre weight 1; half buffer A is filtered with B's
    weights and vice versa, the output is their mean.

    Differs from the paper: no adaptive sampling (one filtering pass at fixed spp);
    the half-buffer variance is 2x the stored variance of the full mean (the buffers
    hold no per-half variance); the smoothing box of the dual-buffer variance
    (radius ``variance_smoothing_radius``) is our choice; patches at the image border
    average only over in-image positions.
    """

    name = "nlm"
    needs_samples = False

    def __init__(self, *, params: NLMParams | None = None, **options: Any) -> None:
        self.params = resolve_params(NLMParams, params, options)

    def denoise(self, buffers: PixelBuffers) -> np.ndarray:
        """(H, W, 3) float32 filtered colour of ``buffers``."""
        color = buffers[ch.COLOR]
        a, b = color.half0, color.half1
        half_var = (2.0 * color.var).astype(np.float32)
        v = dual_buffer_variance(a, b, half_var, self.params.variance_smoothing_radius)
        fa, fb = nlm_cross_filter(a, b, v, v, self.params)
        return as_output(0.5 * (fa.astype(np.float64) + fb))
