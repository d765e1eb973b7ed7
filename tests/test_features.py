"""LBF preprocessing: robust variance, NL-means prefilter, secondary features, tiling (docs/features.md)."""
from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from lbf import channels as ch
from lbf.buffers import FeatureStats
from lbf.features import PREPROCESS_HALO, prepare_inputs
from lbf.features._kernels import box_mean, box_sum, window_counts
from lbf.features.prefilter import nlm_prefilter
from lbf.features.secondary import secondary_features
from lbf.features.variance import robust_variance
from lbf.synthetic import synthetic_buffers

GROUPS = tuple(len(ch.PRIMARY_FEATURES[g]) for g in ch.SECONDARY_GROUPS)  # (3, 3, 3, 3, 1)
NAMES = ch.SECONDARY_FEATURE_NAMES


def _idx(name: str) -> int:
    return NAMES.index(name)


# ---------------------------------------------------------------- box sums

def test_box_sum_truncated_window_matches_loops(rng):
    a = rng.standard_normal((2, 9, 13)).astype(np.float32)
    got = box_sum(a, 2)
    want = np.zeros_like(a)
    for c in range(2):
        for y in range(9):
            for x in range(13):
                want[c, y, x] = a[c, max(0, y - 2):y + 3, max(0, x - 2):x + 3].sum()
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(window_counts(5, 2), [3, 4, 5, 4, 3])
    np.testing.assert_allclose(box_mean(a, 2)[0, 0, 0], a[0, :3, :3].mean(), rtol=1e-5)


def test_box_sum_of_a_crop_is_bitwise_equal_inside(rng):
    a = rng.standard_normal((1, 40, 50)).astype(np.float32) * 100
    full = box_sum(a, 10)
    crop = box_sum(np.ascontiguousarray(a[:, 7:37, 9:45]), 10)
    np.testing.assert_array_equal(crop[:, 10:-10, 10:-10], full[:, 17:27, 19:35])


# ---------------------------------------------------------------- robust variance

def _stats(mean, var, half0, half1) -> FeatureStats:
    f = lambda a: np.ascontiguousarray(a, dtype=np.float32)  # noqa: E731
    return FeatureStats(f(mean), f(var), f(half0), f(half1))


def test_robust_variance_constant_inputs():
    # var 2 everywhere, halves differ by 2 -> bufVar = 4/4 = 1 -> 2 * 1 / 2 = 1
    shape = (9, 9, 3)
    st = _stats(np.zeros(shape), np.full(shape, 2.0), np.zeros(shape), np.full(shape, 2.0))
    np.testing.assert_allclose(robust_variance(st), 1.0, rtol=1e-6)


def test_robust_variance_keeps_shape_and_takes_scale_from_half_buffers():
    # 9x9 < 21x21: every window is the whole image, so box(var) = mean(var) everywhere
    var = np.arange(81, dtype=np.float32).reshape(9, 9, 1) / 10 + 0.5
    h0 = np.zeros((9, 9, 1))
    h1 = np.full((9, 9, 1), 4.0)  # bufVar = 16/4 = 4
    got = robust_variance(_stats(h0, var, h0, h1))
    np.testing.assert_allclose(got, var * 4.0 / var.mean(), rtol=1e-5)


def test_robust_variance_window_is_21_wide():
    # bufVar 1 only in column 0; var 1 everywhere; pixel x sees bufVar mean = 1/(number of columns in window)
    h, w = 3, 40
    h0 = np.zeros((h, w, 1))
    h1 = np.zeros((h, w, 1))
    h1[:, 0] = 2.0
    got = robust_variance(_stats(h0, np.ones((h, w, 1)), h0, h1))[1, :, 0]
    ncols = np.minimum(np.arange(w) + 10, w - 1) - np.maximum(np.arange(w) - 10, 0) + 1
    want = np.where(np.arange(w) <= 10, 1.0 / ncols, 0.0)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-9)


# ---------------------------------------------------------------- NL-means prefilter

def _nlm_reference(f: np.ndarray, v: np.ndarray, R: int = 5, P: int = 3, B: int = 2):
    """Direct float64 implementation of the prefilter definition for one group (H, W, C)."""
    h, w, c = f.shape
    num = np.zeros((h, w, c))
    numv = np.zeros((h, w, c))
    den = np.zeros((h, w))
    yy, xx = np.mgrid[0:h, 0:w]

    def window_mean(img, valid, r):
        s = np.zeros((h, w))
        n = np.zeros((h, w))
        for dy in range(-r, r + 1):
            for dx in range(-r, r + 1):
                ys, xs = yy + dy, xx + dx
                ok = (ys >= 0) & (ys < h) & (xs >= 0) & (xs < w)
                ysc, xsc = np.clip(ys, 0, h - 1), np.clip(xs, 0, w - 1)
                take = ok & valid[ysc, xsc]
                s += np.where(take, img[ysc, xsc], 0)
                n += take
        return s / np.maximum(n, 1)

    for oy in range(-R, R + 1):
        for ox in range(-R, R + 1):
            qy, qx = yy + oy, xx + ox
            valid = (qy >= 0) & (qy < h) & (qx >= 0) & (qx < w)
            qyc, qxc = np.clip(qy, 0, h - 1), np.clip(qx, 0, w - 1)
            fq, vq = f[qyc, qxc], v[qyc, qxc]
            d = ((f - fq) ** 2 / (1e-10 + v + vq)).mean(-1)
            wgt = np.exp(-np.maximum(0, window_mean(d, valid, P)))
            wt = np.where(valid, window_mean(wgt, valid, B), 0)
            num += wt[..., None] * fq
            numv += wt[..., None] * vq
            den += wt
    return num / den[..., None], numv / den[..., None]


def test_prefilter_matches_direct_definition(rng):
    h, w = 12, 14
    f = rng.random((h, w, 4)).astype(np.float32)
    f[:, 7:, :3] += 0.5  # an edge in the 3-channel group
    v = (0.02 + 0.05 * rng.random((h, w, 4))).astype(np.float32)
    got_m, got_v = nlm_prefilter(f, v, (3, 1))
    for sl in (slice(0, 3), slice(3, 4)):
        want_m, want_v = _nlm_reference(f[..., sl].astype(np.float64), v[..., sl].astype(np.float64))
        np.testing.assert_allclose(got_m[..., sl], want_m, rtol=2e-4, atol=1e-6)
        np.testing.assert_allclose(got_v[..., sl], want_v, rtol=2e-4, atol=1e-7)


def test_prefilter_work_split_does_not_change_results(rng):
    from lbf.features.prefilter import nlm_prefilter_planar

    m = rng.random((4, 37, 45)).astype(np.float32)
    v = (0.01 + 0.1 * rng.random((4, 37, 45))).astype(np.float32)
    gstart = np.array([0, 3, 4], np.int64)
    whole = nlm_prefilter_planar(m, v, gstart, strip=64, block=64)
    split = nlm_prefilter_planar(m, v, gstart, strip=7, block=11)  # many small tiles, edges everywhere
    np.testing.assert_array_equal(split[0], whole[0])
    np.testing.assert_array_equal(split[1], whole[1])


def test_polynomial_exp_is_accurate():
    import numba as nb

    from lbf.features.prefilter import _exp_neg

    @nb.njit
    def ev(d):
        out = np.empty_like(d)
        for i in range(d.size):
            out[i] = _exp_neg(d[i])
        return out

    d = np.linspace(0, 10, 20001).astype(np.float32)
    ref = np.exp(-d.astype(np.float64))
    assert (np.abs(ev(d) - ref) / ref).max() < 1e-5
    assert ev(np.array([0.0], np.float32))[0] == 1.0


def test_prefilter_leaves_constant_image_unchanged():
    f = np.full((16, 16, 13), 0.37, np.float32)
    v = np.full((16, 16, 13), 0.01, np.float32)
    got_m, got_v = nlm_prefilter(f, v, GROUPS)
    np.testing.assert_allclose(got_m, 0.37, rtol=1e-6)
    np.testing.assert_allclose(got_v, 0.01, rtol=1e-6)


def test_prefilter_does_not_blur_across_a_strong_edge(rng):
    f = np.zeros((16, 20, 1), np.float32)
    f[:, 10:] = 1.0
    f += (0.01 * rng.standard_normal(f.shape)).astype(np.float32)
    v = np.full(f.shape, 1e-4, np.float32)  # edge height 1 = 70 sigma
    got, _ = nlm_prefilter(f, v, (1,))
    assert np.abs(got[:, :10]).max() < 0.02
    assert np.abs(got[:, 10:] - 1).max() < 0.02
    # and it does denoise within each side
    assert got[:, 2:8].std() < 0.5 * f[:, 2:8].std()


# ---------------------------------------------------------------- secondary features

def _secondary(mean: np.ndarray, var: np.ndarray | None = None, raw: np.ndarray | None = None, spp: int = 8):
    """Secondary features with the same (H, W, 1) map in all 13 feature channels."""
    m = np.repeat(mean.astype(np.float32)[..., None], 13, -1)
    v = np.zeros_like(m) if var is None else np.repeat(var.astype(np.float32)[..., None], 13, -1)
    r = m if raw is None else np.repeat(raw.astype(np.float32)[..., None], 13, -1)
    out = secondary_features(r, m, v, spp, GROUPS)
    assert out.shape == mean.shape + (36,) and out.dtype == np.float32
    return out


def test_mad_of_a_one_pixel_checker():
    # cells [[0,1],[1,0]]: HH = (0 - 1 - 1 + 0)/2 -> |HH| = 1 in every cell, MAD = 1/0.6745 everywhere
    y, x = np.mgrid[0:12, 0:12]
    out = _secondary(np.zeros((12, 12)), raw=((x + y) % 2).astype(np.float32))
    for g in ch.SECONDARY_GROUPS:
        np.testing.assert_allclose(out[..., _idx(f"mad_noise.{g}")], 1 / 0.6745, rtol=1e-6)


def test_mad_of_a_two_pixel_checker_shows_block_alignment():
    # 2x2 checker squares: the 8x8 block of pixel (y, x) starts at (y-4, x-4), so its cells straddle
    # both square edges (|HH| = 1) only for odd y and odd x -> raw MAD 1/0.6745 there, 0 elsewhere;
    # every 2x2 average holds one such pixel -> 0.25/0.6745; the 3x3 dilation keeps it.
    y, x = np.mgrid[0:16, 0:16]
    raw = ((y // 2 + x // 2) % 2).astype(np.float32)
    out = _secondary(np.zeros((16, 16)), raw=raw)[..., _idx("mad_noise.visibility")]
    np.testing.assert_allclose(out[5:11, 5:11], 0.25 / 0.6745, rtol=1e-6)


def test_mad_sorting_network_matches_the_sorting_path(rng):
    from lbf._parallel import run
    from lbf.features.secondary import _NET16, _mad16, _mad_small

    a = rng.standard_normal((2, 13, 17)).astype(np.float32)
    net, small = np.zeros_like(a), np.zeros_like(a)
    run(_mad16, 2 * 13, a, _NET16, net)
    run(_mad_small, 13, a, small)
    np.testing.assert_allclose(net, small, rtol=1e-6, atol=1e-7)
    # by hand at (6, 6): block rows/cols 2..9, cells start at even offsets from 2
    cells = [abs(a[0, y, x] - a[0, y, x + 1] - a[0, y + 1, x] + a[0, y + 1, x + 1]) / 2
             for y in range(2, 10, 2) for x in range(2, 10, 2)]
    assert net[0, 6, 6] == pytest.approx(np.median(cells) / 0.6745, rel=1e-5)


def test_run_many_computes_every_item_of_every_task_once():
    """Tasks of very different sizes (and an empty one) on 1 and 2 threads: each item is written by its own
    task exactly once, as one kernel(0, n) call per task would write it."""
    from lbf._parallel import run_many, set_num_threads
    from lbf._numba import njit

    @njit(nogil=True, cache=False)
    def count(start, stop, tag, out):
        for i in range(start, stop):
            out[i] += tag

    sizes = (1, 0, 513, 37, 4096)
    try:
        for threads in (1, 2):
            set_num_threads(threads)
            outs = [np.zeros(n, np.int64) for n in sizes]
            run_many([(count, n, (k + 1, out)) for k, (n, out) in enumerate(zip(sizes, outs))])
            for k, out in enumerate(outs):
                np.testing.assert_array_equal(out, np.full(sizes[k], k + 1))
    finally:
        set_num_threads(None)
    run_many([])  # nothing to do


def test_mad_of_constant_is_zero():
    out = _secondary(np.zeros((10, 10)), raw=np.full((10, 10), 3.0))
    np.testing.assert_array_equal(out[..., 0:5], 0.0)


def test_block_statistics_of_a_ramp():
    x = np.tile(np.arange(12, dtype=np.float32), (12, 1))
    var = np.full((12, 12), 0.04, np.float32)
    out = _secondary(x, var)
    for g in ch.SECONDARY_GROUPS:
        np.testing.assert_allclose(out[..., _idx(f"mean_block1.{g}")], x, rtol=1e-6)
        np.testing.assert_allclose(out[..., _idx(f"std_block1.{g}")], 0.2, rtol=1e-6)
        # 7x7 mean: x inside; at x=0 the truncated window holds columns 0..3 -> 1.5
        np.testing.assert_allclose(out[3:9, 3:9, _idx(f"mean_block7.{g}")], x[3:9, 3:9], rtol=1e-6)
        np.testing.assert_allclose(out[:, 0, _idx(f"mean_block7.{g}")], 1.5, rtol=1e-6)
        # unbiased 7x7 std: 49 values x-3..x+3 seven times each: sum of squares 7*28, /48
        np.testing.assert_allclose(out[3:9, 3:9, _idx(f"std_block7.{g}")], np.sqrt(7 * 28 / 48), rtol=1e-5)
        # 3x3 mean absolute deviation: columns x-1, x, x+1 -> |dev| 1, 0, 1 -> 2/3
        np.testing.assert_allclose(out[1:11, 1:11, _idx(f"mean_abs_dev.{g}")], 2 / 3, rtol=1e-6)
    np.testing.assert_allclose(out[..., _idx("sampling_rate")], 1 / 8)


def test_gradient_of_a_ramp():
    a = 0.5
    x = a * np.tile(np.arange(10, dtype=np.float32), (8, 1))
    out = _secondary(x)
    for g in ch.SECONDARY_GROUPS:
        grad = out[..., _idx(f"gradient.{g}")]
        # gx = 3 * 2a / 9, gy = 0 -> (gx^2)/2 = 2a^2/9; at x=0 the clamped difference is a -> a^2/18
        np.testing.assert_allclose(grad[:, 1:-1], 2 * a * a / 9, rtol=1e-5)
        np.testing.assert_allclose(grad[:, 0], a * a / 18, rtol=1e-5)


def test_sampling_rate_and_group_averaging():
    m = np.zeros((6, 6, 13), np.float32)
    m[..., 0] = 3.0  # world X only: the world group averages it with Y, Z
    out = secondary_features(m, m, np.zeros_like(m), 16, GROUPS)
    np.testing.assert_allclose(out[..., _idx("mean_block1.world")], 1.0, rtol=1e-6)
    np.testing.assert_allclose(out[..., _idx("mean_block1.normal")], 0.0)
    np.testing.assert_allclose(out[..., _idx("sampling_rate")], 1 / 16)


# ---------------------------------------------------------------- prepare_inputs

def test_prepare_inputs_shapes_and_contract(tiny_buffers):
    bufs, _ = tiny_buffers
    fi = prepare_inputs(bufs)
    h, w = bufs.height, bufs.width
    for name, c in (("color", 3), ("color_var", 3), ("features", 13), ("feature_var", 13), ("secondary", 36)):
        a = getattr(fi, name)
        assert a.shape == (h, w, c) and a.dtype == np.float32, name
        assert np.isfinite(a).all(), name
    assert fi.spp == 8
    assert (fi.color_var >= 0).all() and (fi.feature_var >= 0).all()
    # prefiltering reduces the noise of texture2 (constant 0.5 in the clean scene)
    clean = bufs[ch.TEXTURE2].mean.mean()
    assert np.abs(fi.features[..., 9:12] - clean).mean() < 0.5 * np.abs(bufs[ch.TEXTURE2].mean - clean).mean()


def test_tiles_with_the_halo_match_the_full_image():
    bufs, _ = synthetic_buffers(100, 96, 4, seed=7)
    full = prepare_inputs(bufs)
    y0, y1, x0, x1 = 38, 62, 38, 58  # the halo (36) fits on every side
    hl = PREPROCESS_HALO
    tile = prepare_inputs(bufs.crop(y0 - hl, y1 + hl, x0 - hl, x1 + hl))
    inner = tile.crop(hl, hl + y1 - y0, hl, hl + x1 - x0)
    want = full.crop(y0, y1, x0, x1)
    for name in ("color", "color_var", "features", "feature_var", "secondary"):
        np.testing.assert_array_equal(getattr(inner, name), getattr(want, name), err_msg=name)
    # a tile with too little context differs (the halo is not oversized for nothing)
    small = prepare_inputs(bufs.crop(y0 - 12, y1 + 12, x0 - 12, x1 + 12)).crop(12, 12 + y1 - y0, 12, 12 + x1 - x0)
    assert not np.array_equal(small.feature_var, want.feature_var)


def test_results_do_not_depend_on_the_thread_count(tmp_path):
    bufs, _ = synthetic_buffers(40, 36, 4, seed=11)
    here = prepare_inputs(bufs).secondary
    out = tmp_path / "one_thread.npy"
    code = ("import numpy as np; from lbf.synthetic import synthetic_buffers; from lbf.features import prepare_inputs;"
            f"np.save({str(out)!r}, prepare_inputs(synthetic_buffers(40, 36, 4, seed=11)[0]).secondary)")
    subprocess.run([sys.executable, "-c", code], check=True, env={**os.environ, "NUMBA_NUM_THREADS": "1"})
    np.testing.assert_array_equal(np.load(out), here)


def test_features_do_not_import_torch():
    code = ("import sys; from lbf.synthetic import synthetic_buffers; from lbf.features import prepare_inputs;"
            "prepare_inputs(synthetic_buffers(16, 16, 2)[0]); assert 'torch' not in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True)


@pytest.mark.parametrize("spp", [2, 4])
def test_prepare_inputs_at_low_spp(spp):
    bufs, _ = synthetic_buffers(24, 20, spp, seed=spp)
    fi = prepare_inputs(bufs)
    np.testing.assert_allclose(fi.secondary[..., _idx("sampling_rate")], 1 / spp)
    assert np.isfinite(fi.secondary).all()



def test_row_kernels_ask_llvm_for_512_bit_vectors():
    """The row kernels carry the "prefer-vector-width"="512" function attribute (lbf.features._kernels.
    prefer_512_bit; results are bit-identical at any width, which the golden and tiling tests check); without
    it numba's LLVM target stays at 256-bit vectors on AVX-512 CPUs. Uncached copies are compiled here
    (a kernel loaded from numba's cache has no LLVM text to inspect)."""
    import numba as nb

    from lbf.features import prefilter

    def plain(s, inv_ny, inv_bx, out):  # the same loop without the attribute: the check can fail
        for x in range(out.shape[0]):
            out[x] = (s[x] + s[x + 1] + s[x + 2] + s[x + 3] + s[x + 4]) * inv_ny * inv_bx[x]

    s = np.ones(20, np.float32)
    for py, want in ((prefilter._box_weight.py_func, True), (plain, False)):
        fn = nb.njit(fastmath={"nnan", "ninf", "nsz"}, error_model="numpy")(py)
        out = np.empty(16, np.float32)
        fn(s, np.float32(0.5), np.ones(16, np.float32), out)
        np.testing.assert_array_equal(out, 2.5)
        ir = "".join(fn.inspect_llvm().values())
        assert ('"prefer-vector-width"="512"' in ir) == want, py.__name__


def test_workspace_is_kept_between_calls_unless_malloc_keeps_freed_memory(monkeypatch):
    """The scratch of prepare_inputs stays for the next call (no fresh pages), except when the process's malloc
    keeps freed memory itself (lbf._memory): then it is handed back at once, and the results are the same."""
    from lbf import _memory
    from lbf.features import _workspace

    buffers, _ = synthetic_buffers(32, 48, 4, seed=3)
    _workspace.release_workspace()
    kept = prepare_inputs(buffers)
    assert _workspace._shared.nbytes > 0
    monkeypatch.setattr(_memory, "_kept", True)
    handed_back = prepare_inputs(buffers)
    assert _workspace._shared.nbytes == 0
    np.testing.assert_array_equal(handed_back.secondary, kept.secondary)
    np.testing.assert_array_equal(handed_back.features, kept.features)
