"""NL-means with dual-buffer cross filtering (Rousselle, Knaus, Zwicker 2012), colour only."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numba as nb
import numpy as np

from lbf._parallel import run
from lbf import channels as ch
from lbf.baselines._common import as_output, box_filter, resolve_params
from lbf.buffers import PixelBuffers


#: Rows per parallel work item of the NL-means kernel (working set ~ band * width).
_BAND_ROWS = 16


@dataclass(frozen=True)
class NLMParams:
    """Published defaults of Rousselle et al. 2012 (values: docs/baselines.md)."""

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


def _nlm_cross_bands(a: np.ndarray, b: np.ndarray, va: np.ndarray, vb: np.ndarray, r: int, pr: int, k2: float,
                     thresh: float, cap: float, band: int) -> tuple[np.ndarray, np.ndarray]:
    """Cross NL-means over row bands (parallel); returns (A with B's weights, B with A's weights).

    Per band and window offset (dy, dx): channel-averaged pixel distances on the band
    plus a ``pr`` halo (clamped at ``cap``), box sums along x (running) then along y
    (direct), weights, accumulation. Working memory per band is O(band * W). Bands shared by
    threads (lbf._parallel).
    """
    h, w, c = a.shape
    out_a = np.empty((h, w, c))
    out_b = np.empty((h, w, c))
    run(_nlm_cross_band_items, (h + band - 1) // band, a, b, va, vb, r, pr, k2, thresh, cap, band, out_a, out_b)
    return out_a, out_b


@nb.njit(cache=True, nogil=True, error_model="numpy")
def _nlm_cross_band_items(b0: int, b1: int, a: np.ndarray, b: np.ndarray, va: np.ndarray, vb: np.ndarray, r: int,
                          pr: int, k2: float, thresh: float, cap: float, band: int, out_a: np.ndarray,
                          out_b: np.ndarray) -> None:
    """Bands [b0, b1) of _nlm_cross_bands into out_a, out_b."""
    h, w, c = a.shape
    for bi in range(b0, b1):
        y0 = bi * band
        y1 = min(h, y0 + band)
        e0 = max(0, y0 - pr)
        e1 = min(h, y1 + pr)
        n = e1 - e0
        ha = np.zeros((n, w))
        hb = np.zeros((n, w))
        hv = np.zeros((n, w))
        da = np.zeros(w)
        db = np.zeros(w)
        dv = np.zeros(w)
        acc_a = np.zeros((y1 - y0, w, c))
        acc_b = np.zeros((y1 - y0, w, c))
        ws_a = np.zeros((y1 - y0, w))
        ws_b = np.zeros((y1 - y0, w))
        for dy in range(-r, r + 1):
            for dx in range(-r, r + 1):
                centre = dy == 0 and dx == 0
                if not centre:
                    for yy in range(e0, e1):
                        da[:] = 0.0
                        db[:] = 0.0
                        dv[:] = 0.0
                        qy = yy + dy
                        if 0 <= qy < h:
                            for x in range(max(0, -dx), min(w, w - dx)):
                                qx = x + dx
                                sa = 0.0
                                sb = 0.0
                                for cc in range(c):
                                    vp = va[yy, x, cc]
                                    vq = va[qy, qx, cc]
                                    diff = a[yy, x, cc] - a[qy, qx, cc]
                                    sa += (diff * diff - (vp + min(vp, vq))) / (1e-10 + k2 * (vp + vq))
                                    vp = vb[yy, x, cc]
                                    vq = vb[qy, qx, cc]
                                    diff = b[yy, x, cc] - b[qy, qx, cc]
                                    sb += (diff * diff - (vp + min(vp, vq))) / (1e-10 + k2 * (vp + vq))
                                da[x] = min(sa / c, cap)
                                db[x] = min(sb / c, cap)
                                dv[x] = 1.0
                        # running box sums along x; the cap keeps them free of cancellation
                        sa = 0.0
                        sb = 0.0
                        sv = 0.0
                        for x in range(min(pr, w - 1) + 1):
                            sa += da[x]
                            sb += db[x]
                            sv += dv[x]
                        row = yy - e0
                        for x in range(w):
                            ha[row, x] = sa
                            hb[row, x] = sb
                            hv[row, x] = sv
                            if x + pr + 1 < w:
                                sa += da[x + pr + 1]
                                sb += db[x + pr + 1]
                                sv += dv[x + pr + 1]
                            if x - pr >= 0:
                                sa -= da[x - pr]
                                sb -= db[x - pr]
                                sv -= dv[x - pr]
                for y in range(y0, y1):
                    qy = y + dy
                    if qy < 0 or qy >= h:
                        continue
                    r0 = max(0, y - pr) - e0
                    r1 = min(h - 1, y + pr) - e0
                    for x in range(max(0, -dx), min(w, w - dx)):
                        qx = x + dx
                        if centre:
                            wa = 1.0
                            wb = 1.0
                        else:
                            sa = 0.0
                            sb = 0.0
                            sv = 0.0
                            for rr in range(r0, r1 + 1):
                                sa += ha[rr, x]
                                sb += hb[rr, x]
                                sv += hv[rr, x]
                            # sv >= 1: the patch centre itself is a valid pair
                            wa = np.exp(-max(0.0, sa / sv))
                            wb = np.exp(-max(0.0, sb / sv))
                            if wa < thresh:
                                wa = 0.0
                            if wb < thresh:
                                wb = 0.0
                        if wb > 0.0:
                            for cc in range(c):
                                acc_a[y - y0, x, cc] += wb * a[qy, qx, cc]
                            ws_b[y - y0, x] += wb
                        if wa > 0.0:
                            for cc in range(c):
                                acc_b[y - y0, x, cc] += wa * b[qy, qx, cc]
                            ws_a[y - y0, x] += wa
        for y in range(y0, y1):
            for x in range(w):
                # the centre weight is 1, so both sums are >= 1
                for cc in range(c):
                    out_a[y, x, cc] = acc_a[y - y0, x, cc] / ws_b[y - y0, x]
                    out_b[y, x, cc] = acc_b[y - y0, x, cc] / ws_a[y - y0, x]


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
    Memory is O(H W C): each row band visits the window one offset at a time.
    """
    if not (a.shape == b.shape == var_a.shape == var_b.shape) or a.ndim != 3:
        raise ValueError(f"NLM inputs must share one (H, W, C) shape, got {a.shape}, {b.shape}, {var_a.shape}, {var_b.shape}")
    a64, b64 = (np.ascontiguousarray(x, dtype=np.float64) for x in (a, b))
    va64, vb64 = (np.ascontiguousarray(np.maximum(x, 0.0), dtype=np.float64) for x in (var_a, var_b))
    pr = params.patch_radius
    # Capping a pixel distance at 60 * patch size leaves every weight unchanged: a patch
    # holding such a pixel has mean distance >= 55 (a pixel term is >= -1/k^2), i.e. weight
    # < e^-55, cut by the threshold. It keeps the running sums free of cancellation.
    cap = 60.0 * (2 * pr + 1) ** 2 * max(1.0, (0.45 / params.k) ** 2)
    fa, fb = _nlm_cross_bands(a64, b64, va64, vb64, params.window_radius, pr, params.k * params.k,
                              params.weight_threshold, cap, _BAND_ROWS)
    return fa.astype(np.float32), fb.astype(np.float32)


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
