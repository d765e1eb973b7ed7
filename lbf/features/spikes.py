"""Spike (firefly) removal: before filtering on the noisy colour, after filtering on the output.

Both detectors compare a pixel to the mean and *population* standard deviation
(1/n, not 1/(n-1); ``ddof=1``: the sample std, as the LBF authors' code) of its
neighbours with the pixel itself excluded, per channel; a pixel that deviates in any channel has every channel replaced by
its truncated 3x3 median (centre included; even counts at borders average the
two middle values). Medians read the input image, never already-replaced
pixels, so the result does not depend on the scan order.
"""
from __future__ import annotations

import numba as nb
import numpy as np

from lbf._compile_helper import wait_for
from lbf._parallel import run
from lbf.features._kernels import _OPTS, median3x3_at, prefer_512_bit, row_window_sum, to_hwc, to_planar

#: Half width of the pre-filter colour-spike window (55x55, centre excluded).
COLOR_SPIKE_RADIUS = 27
#: A colour channel this many sigmas away from its window mean marks a spike.
COLOR_SPIKE_SIGMAS = 10.0
#: Half width of the variance-spike window (53x53): one less than the colour test's, so that the
#: preprocessing halo (this + the robust variance's box radius 10 = 36) plus the filter window (27) and
#: the output spike test (1) stays within one 64-px tile-alignment block (lbf.inference.method.TILE_ALIGN).
VARIANCE_SPIKE_RADIUS = COLOR_SPIKE_RADIUS - 1
#: Post-filter threshold (sigmas of the 8 neighbours).
OUTPUT_SPIKE_SIGMAS = 2.0
# Deviations below this fraction of |mean| are float rounding, not spikes
# (a constant window has sigma 0 and would otherwise flag 1-ulp differences).
_REL_TOL = 1e-5
# Corner pixels have only 3 neighbours: their sigma is too unreliable for a
# 2-sigma test (the corner of any linear ramp would be flagged), so the
# post-filter test needs at least the 5 neighbours of an edge pixel.
_MIN_NEIGHBOURS = 5


_planar = to_planar
_hwc = to_hwc


@nb.njit(**_OPTS)
def _box_row64(a: np.ndarray, c: int, y: int, r: int, square: bool, row: np.ndarray, dst: np.ndarray) -> None:
    """_kernels.box_row of float64(a[c]) (or of its square) for float32 a: the same additions in the same order
    as box_row on the float64 array, without making it."""
    prefer_512_bit()
    h, w = a.shape[1], a.shape[2]
    for x in range(w + 2 * r):
        row[x] = 0.0
    seg = row[r:r + w]
    t0 = max(0, y - r)
    t1 = min(h, y + r + 1)
    t = t0
    while t + 4 <= t1:
        s0, s1, s2, s3 = a[c, t], a[c, t + 1], a[c, t + 2], a[c, t + 3]
        if square:
            for x in range(w):
                v0, v1, v2, v3 = np.float64(s0[x]), np.float64(s1[x]), np.float64(s2[x]), np.float64(s3[x])
                seg[x] = seg[x] + v0 * v0 + v1 * v1 + v2 * v2 + v3 * v3
        else:
            for x in range(w):
                seg[x] = seg[x] + np.float64(s0[x]) + np.float64(s1[x]) + np.float64(s2[x]) + np.float64(s3[x])
        t += 4
    for t in range(t, t1):
        src = a[c, t]
        if square:
            for x in range(w):
                v = np.float64(src[x])
                seg[x] += v * v
        else:
            for x in range(w):
                seg[x] += np.float64(src[x])
    row_window_sum(row, r, w, dst)


@nb.njit(**_OPTS)
def _spike_rows(start: int, stop: int, c: np.ndarray, r: int, k: float, ddof: int, flag: np.ndarray) -> None:
    """Rows [start, stop) of flag (H, W) bool, zeroed: the window test of _flag_window_rows with the float64
    (2r+1)^2 window sums of c (float32 (C, H, W)) and c^2 computed per row (no full-size sums); the variance
    with 1/(n - ddof) (ddof 0 or 1; with 1 a pixel needs two neighbours to be tested)."""
    prefer_512_bit()
    nc, h, w = c.shape
    row = np.empty(w + 2 * r, np.float64)
    s = np.empty((nc, w), np.float64)
    q = np.empty((nc, w), np.float64)
    for y in range(start, stop):
        for ch in range(nc):
            _box_row64(c, ch, y, r, False, row, s[ch])
            _box_row64(c, ch, y, r, True, row, q[ch])
        ny = np.float64(min(h, y + r + 1) - max(0, y - r))
        for x in range(w):
            n = ny * np.float64(min(x + r, w - 1) - max(x - r, 0) + 1) - 1.0
            if n < 1.0 + ddof:
                continue
            for ch in range(nc):
                v = np.float64(c[ch, y, x])
                mu = (s[ch, x] - v) / n
                var = (q[ch, x] - v * v) / n - mu * mu
                if ddof:
                    var = var * (n / (n - 1.0))
                sigma = np.sqrt(var) if var > 0.0 else 0.0
                dev = abs(v - mu)
                if dev > k * sigma + _REL_TOL * abs(mu):
                    flag[y, x] = True
                    break


def spike_mask_planar(c: np.ndarray, radius: int, sigmas: float, out: np.ndarray | None = None,
                      ddof: int = 0) -> np.ndarray:
    """(H, W) bool: pixels of planar float32 c (C, H, W) more than ``sigmas`` population std (``ddof=1``: sample
    std) of the (2r+1)^2 window without the centre away from the window mean, in any channel (float64 window
    sums). ``out``: an (H, W) bool array to write into."""
    c = np.ascontiguousarray(c, dtype=np.float32)
    if out is None:
        out = np.zeros(c.shape[1:], np.bool_)
    else:
        out[...] = False
    run(_spike_rows, c.shape[1], c, int(radius), float(sigmas), int(ddof), out)
    return out


@nb.njit(**_OPTS)
def _hwc_median_rows(start: int, stop: int, a: np.ndarray, flag: np.ndarray, out: np.ndarray) -> None:
    """Rows [start, stop) of out (H, W, C) = planar a (C, H, W), every channel of flagged pixels replaced by
    its truncated 3x3 median of a."""
    nc, h, w = a.shape
    vals = np.empty(9, a.dtype)
    for y in range(start, stop):
        fl = flag[y]
        for x in range(w):
            if fl[x]:
                for ch in range(nc):
                    out[y, x, ch] = median3x3_at(a, ch, y, x, vals)
            else:
                for ch in range(nc):
                    out[y, x, ch] = a[ch, y, x]


def hwc_with_medians(a: np.ndarray, flag: np.ndarray) -> np.ndarray:
    """New (H, W, C) float32 of planar float32 a (C, H, W), flagged pixels (flag (H, W) bool) replaced in
    every channel by their truncated 3x3 median of a: to_hwc(_replace_flagged(a, flag)) in one pass."""
    a = np.ascontiguousarray(a, dtype=np.float32)
    out = np.empty((a.shape[1], a.shape[2], a.shape[0]), np.float32)
    run(_hwc_median_rows, a.shape[1], a, np.ascontiguousarray(flag), out)
    return out


@nb.njit(**_OPTS)
def _replace_flagged_rows(start: int, stop: int, a: np.ndarray, flag: np.ndarray, out: np.ndarray) -> None:
    """Rows [start, stop) of out, a copy of planar a: every channel of flagged pixels replaced by its
    truncated 3x3 median of a."""
    nc, h, w = a.shape
    for y in range(start, stop):
        vals = np.empty(9, a.dtype)
        for x in range(w):
            if flag[y, x]:
                for ch in range(nc):
                    out[ch, y, x] = median3x3_at(a, ch, y, x, vals)


def _replace_flagged(a: np.ndarray, flag: np.ndarray) -> np.ndarray:
    """Copy of planar a with every channel of flagged pixels replaced by its truncated 3x3 median of a."""
    a = np.ascontiguousarray(a, dtype=np.float32)
    out = a.copy()
    run(_replace_flagged_rows, a.shape[1], a, np.ascontiguousarray(flag), out)
    return out


@nb.njit(**_OPTS)
def _flag_neighbours_rows(start: int, stop: int, c: np.ndarray, k: float, ddof: int, min_nb: int,
                          flag: np.ndarray) -> None:
    """Rows [start, stop) of flag (H, W) bool, zeroed: any channel deviates from the mean of its (up to 8)
    in-image neighbours by > k sigma (variance with 1/(n - ddof)); pixels with fewer than min_nb neighbours
    are not tested."""
    nc, h, w = c.shape
    for y in range(start, stop):
        for x in range(w):
            for ch in range(nc):
                s = 0.0
                q = 0.0
                n = 0
                for yy in range(max(0, y - 1), min(h, y + 2)):
                    for xx in range(max(0, x - 1), min(w, x + 2)):
                        if yy == y and xx == x:
                            continue
                        v = np.float64(c[ch, yy, xx])
                        s += v
                        q += v * v
                        n += 1
                if n < min_nb:
                    continue
                mu = s / n
                var = q / n - mu * mu
                if ddof:
                    var = var * (n / (n - 1.0))
                sigma = np.sqrt(var) if var > 0.0 else 0.0
                if abs(c[ch, y, x] - mu) > k * sigma + _REL_TOL * abs(mu):
                    flag[y, x] = True
                    break


def _flag_neighbours(c: np.ndarray, k: float, ddof: int = 0, min_neighbours: int = _MIN_NEIGHBOURS) -> np.ndarray:
    """(H, W) bool: any channel deviates from the mean of its (up to 8) in-image neighbours by > k sigma."""
    flag = np.zeros(c.shape[1:], np.bool_)
    run(_flag_neighbours_rows, c.shape[1], c, float(k), int(ddof), int(min_neighbours), flag)
    return flag


def color_spike_mask(color: np.ndarray, radius: int = COLOR_SPIKE_RADIUS,
                     sigmas: float = COLOR_SPIKE_SIGMAS) -> np.ndarray:
    """(H, W) bool spikes of a (H, W, 3) float32 colour: > sigmas * std of the (2r+1)^2 window minus the centre.

    Window mean and std come from float64 window sums of c and c^2.
    """
    return _color_spike_mask_planar(_planar(color), radius, sigmas)


def _color_spike_mask_planar(color: np.ndarray, radius: int, sigmas: float) -> np.ndarray:
    return spike_mask_planar(color, radius, sigmas)


def remove_color_spikes(color: np.ndarray, color_var: np.ndarray, radius: int = COLOR_SPIKE_RADIUS,
                        sigmas: float = COLOR_SPIKE_SIGMAS) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pre-filter spike removal on the noisy colour mean.

    color, color_var: (H, W, 3) float32. Returns (color, color_var, mask): at
    every spike pixel (mask (H, W) bool, see color_spike_mask) each channel of
    the colour *and* of its variance is replaced by its 3x3 median, so a
    removed firefly does not keep the huge variance that would let the filter
    spread it.
    """
    c, v, mask = remove_color_spikes_planar(_planar(color), _planar(color_var), radius, sigmas)
    return _hwc(c), _hwc(v), mask


def remove_color_spikes_planar(color: np.ndarray, color_var: np.ndarray, radius: int = COLOR_SPIKE_RADIUS,
                               sigmas: float = COLOR_SPIKE_SIGMAS) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Planar (3, H, W) version of remove_color_spikes."""
    mask = _color_spike_mask_planar(color, radius, sigmas)
    if not mask.any():
        return color.copy(), color_var.copy(), mask
    return _replace_flagged(color, mask), _replace_flagged(color_var, mask), mask


def remove_variance_spikes_planar(raw_var: np.ndarray, color_var: np.ndarray, radius: int = VARIANCE_SPIKE_RADIUS,
                                  sigmas: float = COLOR_SPIKE_SIGMAS) -> tuple[np.ndarray, np.ndarray]:
    """Pre-filter spike removal on the colour *variance* (the LBF authors' rule), planar (3, H, W) float32.

    A firefly whose mean survives the colour-mean test (e.g. beside a bright highlight that inflates
    the window's sigma) keeps a variance orders of magnitude above its neighbours'; the bilateral
    colour term divides by the neighbour's variance, so such a pixel looks close to every centre and
    is spread over the window. Pixels whose ``raw_var`` (the robust variance before the colour-mean
    test) is a spike by the colour test's rule (``sigmas`` x the population std of the (2r+1)^2 window
    without the centre; r = VARIANCE_SPIKE_RADIUS = 26) get every channel of ``color_var`` replaced by the 3x3 median of ``raw_var``
    (what remove_color_spikes_planar puts at a colour spike). Returns (color_var copy, mask (H, W) bool).
    Testing ``color_var`` instead (after the colour-mean test) catches more fireflies and helps more on
    glass caustics, but was worse at 4 spp on the held-out glass and indirect scenes and needs a
    54-px halo (docs/benchmarks.md, issue 12 section).
    """
    mask = _color_spike_mask_planar(raw_var, radius, sigmas)
    out = color_var.copy()
    if mask.any():
        out[:, mask] = _replace_flagged(raw_var, mask)[:, mask]
    return out, mask


def remove_output_spikes(image: np.ndarray, sigmas: float = OUTPUT_SPIKE_SIGMAS, *, ddof: int = 0,
                         min_neighbours: int = _MIN_NEIGHBOURS) -> np.ndarray:
    """Post-filter spike removal of a (H, W, 3) float32 image -> (H, W, 3) float32.

    A pixel is a spike when, in any channel, it is more than ``sigmas`` times
    the population std (``ddof=1``: the sample std) of its 8 neighbours (5 at
    edges, 3 at corners; centre excluded) away from their mean; it then gets
    its 3x3 median in every channel. Pixels with fewer than ``min_neighbours``
    neighbours are not tested (default 5: corner pixels are never flagged;
    3: every pixel, as the LBF authors' code; FilterConfig.output_spike_*).
    """
    img = np.asarray(image, dtype=np.float32)
    if img.ndim != 3:
        raise ValueError(f"expected an (H, W, C) image, got shape {img.shape}")
    wait_for("output_spikes")  # a cold cache's compile helper may be compiling these kernels
    p = _planar(img)
    if ddof not in (0, 1) or not 2 <= min_neighbours <= 8:
        raise ValueError(f"ddof must be 0 or 1 and min_neighbours in [2, 8], got {ddof}, {min_neighbours}")
    mask = _flag_neighbours(p, float(sigmas), int(ddof), int(min_neighbours))
    return _hwc(_replace_flagged(p, mask))
