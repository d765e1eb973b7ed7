"""lbf.sampling: allocation meets the budget exactly, even counts, caps; strategies; bad input."""
from __future__ import annotations

import numpy as np
import pytest

from lbf import sampling
from lbf.errors import UsageError


@pytest.mark.parametrize("budget,initial,iters", [(8, 4, 1), (16, 4, 3), (32, 8, 2), (6, 2, 5)])
def test_budget_is_met_exactly_with_even_counts_under_the_cap(rng, budget, initial, iters):
    h, w = 17, 23
    counts = np.full((h, w), initial, np.int64)
    max_spp = 4 * budget
    for new in sampling.schedule(budget, initial, iters, h * w):
        weights = rng.lognormal(0.0, 2.0, (h, w))
        weights[rng.random((h, w)) < 0.3] = 0.0
        add = sampling.allocate(weights, counts, new, max_spp=max_spp)
        assert add.sum() == new and (add % 2 == 0).all() and (add >= 0).all()
        counts += add
    assert counts.sum() == budget * h * w
    assert counts.max() <= max_spp and (counts % 2 == 0).all()


def test_allocation_is_proportional_and_fills_caps_first():
    w = np.array([[1.0, 3.0, 0.0, 100.0]])
    counts = np.full((1, 4), 2, np.int64)
    add = sampling.allocate(w, counts, 16, max_spp=10)
    # pixel 3 saturates (8 more -> 10); the remaining 8 split 1:3 between pixels 0 and 1
    assert add.tolist() == [[2, 6, 0, 8]]


def test_zero_weights_spread_evenly_and_impossible_budget_raises():
    add = sampling.allocate(np.zeros((2, 3)), np.full((2, 3), 4), 12, max_spp=8)
    assert (add == 2).all()
    with pytest.raises(ValueError, match="capacity"):
        sampling.allocate(np.ones((2, 2)), np.full((2, 2), 4), 40, max_spp=8)
    with pytest.raises(ValueError, match="even"):
        sampling.allocate(np.ones((2, 2)), np.full((2, 2), 4), 3, max_spp=8)


def test_smoothing_spreads_a_single_spike():
    e = np.zeros((9, 9))
    e[4, 4] = 25.0
    s = sampling.smooth_error(e, 2)
    assert s[4, 4] == pytest.approx(1.0) and s[2, 2] == pytest.approx(1.0) and s[1, 1] == 0.0


def test_threshold_strategy_marks_dilated_unconverged_pixels(tiny_buffers):
    from dataclasses import replace

    from lbf import channels as ch
    from lbf.buffers import FeatureStats

    bufs, _ = tiny_buffers
    c = bufs[ch.COLOR]
    # make every pixel converged (half1 == mean) except one
    half1 = c.mean.copy()
    half1[10, 10] += 1.0
    colour = FeatureStats(c.mean, c.var, c.half0, half1)
    b2 = replace(bufs, features={**bufs.features, ch.COLOR: colour})
    wts = sampling.ThresholdSampler(0.01).weights(b2)
    assert (wts[9:12, 9:12] == 1.0).all() and wts[8, 8] < 1e-3 and (wts > 0).all()
    assert sampling.ThresholdSampler().error_estimate(bufs).shape == (32, 32)


def test_strategy_names_and_bad_input():
    names = sampling.strategy_names()
    assert {"uniform", "threshold", "lbf", "sure"} <= set(names)
    assert "noisy" not in names
    with pytest.raises(UsageError, match="unknown --adaptive strategy 'magic'"):
        sampling.check_strategy("magic")
    with pytest.raises(UsageError, match="no error estimate"):
        sampling.check_strategy("nlm")
    for args, msg in [((7, 2, 1), "even"), ((2, 2, 1), ">= 4"), ((8, 8, 1), "below the budget"),
                      ((8, 3, 1), "even count"), ((8, 4, 0), "iterations"), ((8, 4, 1, 6), "max-spp")]:
        with pytest.raises(UsageError, match=msg):
            sampling.check_adaptive_budget(*args)


def test_method_error_estimates_are_finite_relative_maps(tiny_buffers):
    from lbf.methods import create_method

    bufs, ref = tiny_buffers
    for name in ("lbf", "sure"):
        e = create_method(name).error_estimate(bufs)
        assert e.shape == (32, 32) and e.dtype == np.float32
        assert np.isfinite(e).all() and (e >= 0).all() and e.max() > 0


def _with_counts(bufs, counts):
    """The same buffers with a per-pixel spp map ``counts`` (values untouched)."""
    from dataclasses import replace

    from lbf.buffers import mean_spp

    return replace(bufs, spp_map=np.asarray(counts, np.float32), spp=mean_spp(np.asarray(counts, np.float32)))


def test_downsample_merges_blocks_exactly_by_count(tiny_buffers):
    from lbf import channels as ch

    bufs, _ = tiny_buffers
    counts = np.full((32, 32), 2.0)
    counts[0, 1], counts[1, 0], counts[1, 1] = 4.0, 6.0, 8.0  # one 2x2 block with counts 2, 4, 6, 8
    b = _with_counts(bufs, counts)
    c = sampling.downsample_buffers(b, 2)
    assert (c.height, c.width) == (16, 16) and c.spp_map[0, 0] == 20 and c.spp_map[0, 1] == 8
    n = np.array([2.0, 4.0, 6.0, 8.0])
    col = b[ch.COLOR]
    blk = lambda a: np.array([a[0, 0], a[0, 1], a[1, 0], a[1, 1]], np.float64)  # noqa: E731
    np.testing.assert_allclose(c[ch.COLOR].mean[0, 0], (n[:, None] * blk(col.mean)).sum(0) / 20, rtol=1e-6)
    np.testing.assert_allclose(c[ch.COLOR].half1[0, 0], (n[:, None] * blk(col.half1)).sum(0) / 20, rtol=1e-6)
    np.testing.assert_allclose(c[ch.COLOR].var[0, 0], (n[:, None] ** 2 * blk(col.var)).sum(0) / 400, rtol=1e-5)
    # equal counts: the plain block mean, variance of the mean divided by 4
    np.testing.assert_allclose(c[ch.NORMAL].mean[0, 1], b[ch.NORMAL].mean[0:2, 2:4].mean((0, 1)), rtol=1e-6)
    np.testing.assert_allclose(c[ch.NORMAL].var[0, 1], b[ch.NORMAL].var[0:2, 2:4].mean((0, 1)) / 4, rtol=1e-5)


def test_downsample_of_selected_statistics_equals_the_full_merge(tiny_buffers):
    from lbf import channels as ch

    bufs, _ = tiny_buffers
    counts = np.full((32, 32), 4.0)
    counts[5:9, 3:11] = 10.0
    b = _with_counts(bufs, counts).crop(0, 30, 0, 29)  # odd-sized blocks at two edges
    keys = [ch.stat_key(ch.COLOR, s) for s in ch.STATS] + [ch.stat_key(ch.NORMAL, ch.VAR)]
    part = sampling.downsample_buffers(b, 4, keys)
    full = sampling.downsample_buffers(b, 4)
    assert part.loaded == frozenset(keys) and ch.WORLD not in part.features
    for key in keys:
        feat, _, stat = key.partition(".")
        np.testing.assert_array_equal(getattr(part[feat], stat), getattr(full[feat], stat))
    assert part[ch.NORMAL].mean is None
    np.testing.assert_array_equal(part.spp_map, full.spp_map)
    with pytest.raises(ValueError, match="not loaded"):
        sampling.downsample_buffers(part, 2, [ch.stat_key(ch.WORLD, ch.MEAN)])


def test_block_sums_add_each_block():
    a = np.arange(4 * 6 * 2, dtype=np.float32).reshape(4, 6, 2)
    s = sampling._block_sums(a, 2)
    assert s.shape == (2, 3, 2) and s.dtype == np.float64
    # block (1, 2), channel 1: a[2:4, 4:6, 1] = 2*12+4*2+1 ... by hand: rows 2,3 cols 4,5
    assert s[1, 2, 1] == (2 * 12 + 4 * 2 + 1) + (2 * 12 + 5 * 2 + 1) + (3 * 12 + 4 * 2 + 1) + (3 * 12 + 5 * 2 + 1)
    np.testing.assert_array_equal(s, a.reshape(2, 2, 3, 2, 2).sum(axis=(1, 3), dtype=np.float64))


def test_downsample_pads_odd_sizes_and_upsample_crops(tiny_buffers):
    bufs, _ = tiny_buffers
    b = bufs.crop(0, 7, 0, 10)
    c = sampling.downsample_buffers(b, 4)
    assert (c.height, c.width) == (2, 3)
    # the last block row holds rows 4..6 and row 6 again (edge padding): 4 pixels of 8 spp each
    assert c.spp_map[1, 2] == 16 * 8
    np.testing.assert_allclose(c.color[1, 0], (b.color[4:7, 0:4].sum((0, 1)) + b.color[6, 0:4].sum(0)) / 16,
                               rtol=1e-5)
    up = sampling.upsample_map(np.arange(6.0).reshape(2, 3), 4, (7, 10))
    # (6, 9) sits at coarse (1.125, 1.875): past the last row centre (edge row kept), 7/8 of the way to column 2
    assert up.shape == (7, 10) and up[0, 0] == 0 and up[6, 9] == pytest.approx(4.875)


def test_upsample_is_bilinear_between_block_centres():
    up = sampling.upsample_map(np.array([[0.0, 1.0], [2.0, 3.0]]), 2, (4, 4))
    # pixel (1, 1) sits at coarse (0.25, 0.25): 0.75*0.25*1 + 0.25*0.75*2 + 0.25*0.25*3 = 0.75
    assert up[1, 1] == pytest.approx(0.75) and up[0, 0] == 0 and up[3, 3] == 3
    assert up[0, 1] == pytest.approx(0.25) and up[1, 0] == pytest.approx(0.5)  # rows: edge value kept


def test_auto_estimate_scale_keeps_64_pixels():
    assert [sampling.auto_estimate_scale(n, n) for n in (32, 127, 128, 255, 256, 1024)] == [1, 1, 2, 2, 4, 4]
    assert sampling.auto_estimate_scale(128, 512) == 2


def test_lbf_coarse_estimate_is_the_upsampled_estimate_of_the_merged_buffers(tiny_buffers):
    from dataclasses import replace

    from lbf.methods import create_method

    bufs, _ = tiny_buffers
    m = create_method("lbf")
    assert m.estimate_scale is None  # by image size: 32 px -> full resolution
    m.estimate_scale = 2
    e = m.error_estimate(bufs)
    assert e.shape == (32, 32) and np.isfinite(e).all() and e.max() > 0
    coarse = m._dual_buffer_estimate(sampling.downsample_buffers(bufs, 2), replace(m.config, radius=14))
    assert coarse.shape == (16, 16)
    np.testing.assert_array_equal(e, sampling.upsample_map(coarse, 2, (32, 32)))


def test_clip_error_caps_at_the_quantile_by_hand():
    e = np.arange(10.0).reshape(2, 5)  # 0..9: the 0.8 quantile (linear) is at position 0.8 * 9 = 7.2
    c = sampling.clip_error(e, 0.8)
    assert c.tolist() == [[0, 1, 2, 3, 4], [5, 6, 7, 7.2, 7.2]]
    assert sampling.clip_error(e, 0.5).max() == pytest.approx(4.5) and sampling.clip_error(e, 0.5).min() == 0
    for q in (None, 1.0):
        np.testing.assert_array_equal(sampling.clip_error(e, q), e)
    dirty = np.array([[np.nan, -1.0, np.inf, 2.0]])
    assert sampling.clip_error(dirty, None).tolist() == [[0, 0, 0, 2]]
    # three of four values count as 0, so the 0.5 quantile is 0: clipped at that of the positive ones
    assert sampling.clip_error(dirty, 0.5).tolist() == [[0, 0, 0, 2]]
    sparse = np.zeros((4, 5))
    sparse[0, :4] = [1.0, 2.0, 3.0, 5.0]  # 80 % zeros: the 0.5 quantile of 1, 2, 3, 5 is 2.5
    c = sampling.clip_error(sparse, 0.5)
    assert c[0].tolist() == [1, 2, 2.5, 2.5, 0] and (c[1:] == 0).all()
    assert (sampling.clip_error(np.zeros((3, 3)), 0.9) == 0).all()
    for q in (0.0, -0.5):
        with pytest.raises(ValueError, match="clip quantile"):
            sampling.clip_error(e, q)


class _FixedEstimate:
    """A stand-in method whose error estimate is a given map."""

    def __init__(self, error):
        self.error = np.asarray(error, np.float32)

    def error_estimate(self, buffers):
        return self.error


def test_method_weights_are_the_clipped_then_smoothed_estimate(tiny_buffers):
    bufs, _ = tiny_buffers
    e = np.zeros((32, 32))
    e[5, 5] = 1000.0  # one extreme pixel
    e[20:, :] = 1.0   # and a large, moderately bad region (3/8 of the image)
    m = _FixedEstimate(e)
    w = sampling.strategy_weights("lbf", bufs, m, smooth_radius=0, clip_quantile=0.9)
    assert w[5, 5] == 1.0 and w[25, 25] == 1.0 and w[0, 0] == 0.0  # the 0.9 quantile is 1
    np.testing.assert_array_equal(sampling.strategy_weights("lbf", bufs, m, smooth_radius=0, clip_quantile=None), e)
    np.testing.assert_allclose(sampling.strategy_weights("lbf", bufs, m, smooth_radius=2, clip_quantile=0.9),
                               sampling.smooth_error(sampling.clip_error(e, 0.9), 2))
    # the default applies when nothing is passed
    np.testing.assert_array_equal(sampling.strategy_weights("lbf", bufs, m),
                                  sampling.smooth_error(sampling.clip_error(e, sampling.DEFAULT_CLIP_QUANTILE), 2))
    # by hand: unclipped, one extreme pixel takes every new sample; clipped at the 0.6 quantile
    # (sorted 0, 0, 1, 1, 100: position 2.4 -> 1) the three bad pixels share them equally
    spike = np.array([[100.0, 1.0, 1.0, 0.0, 0.0]])
    counts = np.full((1, 5), 2, np.int64)
    assert sampling.allocate(sampling.clip_error(spike, None), counts, 12, max_spp=100).tolist() == [[12, 0, 0, 0, 0]]
    assert sampling.allocate(sampling.clip_error(spike, 0.6), counts, 12, max_spp=100).tolist() == [[4, 4, 4, 0, 0]]


@pytest.mark.parametrize("quantile", [0.5, 0.8, 0.95, None])
def test_budget_is_met_exactly_with_clipped_weights(rng, quantile):
    h, w, budget, initial = 19, 13, 8, 4
    counts = np.full((h, w), initial, np.int64)
    for new in sampling.schedule(budget, initial, 2, h * w):
        raw = rng.lognormal(0.0, 3.0, (h, w))
        raw[rng.random((h, w)) < 0.2] = 0.0
        add = sampling.allocate(sampling.smooth_error(sampling.clip_error(raw, quantile), 1), counts, new,
                                max_spp=4 * budget)
        assert add.sum() == new and (add % 2 == 0).all() and (add >= 0).all()
        counts += add
    assert counts.sum() == budget * h * w and counts.max() <= 4 * budget


@pytest.mark.parametrize("budget,initial,iters", [(8, 4, 1), (16, 4, 3), (32, 8, 2)])
def test_sqrt_rule_meets_the_budget_exactly_with_even_counts_under_the_cap(rng, budget, initial, iters):
    h, w = 17, 23
    counts = np.full((h, w), initial, np.int64)
    for new in sampling.schedule(budget, initial, iters, h * w):
        weights = rng.lognormal(0.0, 2.0, (h, w))
        weights[rng.random((h, w)) < 0.3] = 0.0
        add = sampling.allocate(weights, counts, new, max_spp=4 * budget, rule=sampling.SQRT)
        assert add.sum() == new and (add % 2 == 0).all() and (add >= 0).all()
        counts += add
    assert counts.sum() == budget * h * w
    assert counts.max() <= 4 * budget and (counts % 2 == 0).all()


def test_sqrt_rule_targets_the_square_root_of_the_error_by_hand():
    # e n = 4 * (1, 4, 16, 64), sqrt 2, 4, 8, 16; 4 samples each and 24 to add: pixel 0's target 2c stays
    # below its 4, the others solve (4c - 4) + (8c - 4) + (16c - 4) = 24, c = 9/7 (targets 5.1, 10.3, 20.6)
    e = np.array([[1.0, 4.0, 16.0, 64.0]])
    counts = np.full((1, 4), 4, np.int64)
    n_final = sampling.optimal_targets(e, counts, 24.0, np.full((1, 4), 100.0))
    c = 36.0 / 28.0
    np.testing.assert_allclose(n_final, [[4.0, 4 * c, 8 * c, 16 * c]], rtol=1e-9)
    add = sampling.allocate(e, counts, 24, max_spp=100, rule=sampling.SQRT)
    assert add.sum() == 24 and add[0, 0] == 0 and add[0, 1] < add[0, 2] < add[0, 3]
    # the proportional rule gives the largest error far more: 24 * 64 / 85 = 18 of 24
    prop = sampling.allocate(e, counts, 24, max_spp=100)
    assert prop[0, 3] > add[0, 3]
    with pytest.raises(ValueError, match="allocation rule"):
        sampling.allocate(e, counts, 24, max_spp=100, rule="cubic")
