"""The colour guard of the bilateral_color variant (FilterConfig.color_guard_radius, lbf.filter.color_guard):
the mask by hand, θ_colour raised only where guarded, a highlight kept apart, the training filter equal to the
inference filter with the gradient stopped where θ_colour was raised, mismatches refused, the tiling halo."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from lbf.filter import color_guard as cg
from lbf.filter import fast
from lbf.filter.config import FilterConfig
from lbf.filter_inputs import FilterInputs

GUARDED = FilterConfig(radius=4, variant="bilateral_color", color_guard_radius=2, color_guard_threshold=0.4,
                       color_distance="compressed")


def _highlight(h: int = 15, w: int = 17, level: float = 0.01, bright: float = 3.0,
               at: tuple[int, int] = (7, 8)) -> FilterInputs:
    """A dark flat surface (colour ``level``) with one bright pixel at ``at``; flat features."""
    f32 = np.float32
    color = np.full((h, w, 3), level, f32)
    color[at] = bright
    features = np.zeros((h, w, 13), f32)
    features[..., 3:6] = (0.0, 0.0, 1.0)
    var = np.full((h, w, 3), 1e-4, f32)
    var[at] = 4.0  # a 4-spp highlight: its mean is very uncertain
    return FilterInputs(color, var, features, np.full((h, w, 13), 1e-3, f32), np.zeros((h, w, 36), f32), 4)


def test_window_max_by_hand():
    a = np.zeros((4, 5), np.float32)
    a[0, 0], a[3, 4] = 2.0, 1.0
    want = np.array([[2, 2, 0, 0, 0],
                     [2, 2, 0, 0, 0],
                     [0, 0, 0, 1, 1],
                     [0, 0, 0, 1, 1]], np.float32)
    np.testing.assert_array_equal(cg.window_max(a, 1), want)
    np.testing.assert_array_equal(cg.window_max(a, 0), a)
    assert (cg.window_max(a, 10) == 2.0).all()  # the window truncated at the border, larger than the image


def test_mask_by_hand():
    """ū = mean_c c/(1+c): the bright pixel 3/4, the surface 0.01/1.01. Guarded: the pixels within Chebyshev
    distance 2 of the bright one (contrast 0.74 > 0.4), not the bright pixel itself (its window max is its own)."""
    inp = _highlight()
    mask = cg.guard_mask(inp.color, 2, 0.4)
    yy, xx = np.mgrid[:15, :17]
    want = (np.maximum(abs(yy - 7), abs(xx - 8)) <= 2) & ~((yy == 7) & (xx == 8))
    np.testing.assert_array_equal(mask, want)
    assert not cg.guard_mask(inp.color, 2, 0.8).any()  # a contrast of 0.74 does not pass 0.8
    np.testing.assert_allclose(cg.compressed_level(inp.color)[7, 8], 0.75, rtol=1e-6)
    neg = inp.color.copy()
    neg[0, 0] = -5.0  # negative colour counts as 0
    assert cg.compressed_level(neg)[0, 0] == 0.0


def test_theta_raised_only_where_guarded(rng):
    inp = _highlight()
    theta = (0.02 * rng.random((15, 17, 7))).astype(np.float32)
    theta[6, 8, 6] = 3.0  # above 1 already: kept
    out = cg.guarded_theta(theta, inp.color, GUARDED)
    mask = cg.guard_mask(inp.color, 2, 0.4)
    np.testing.assert_array_equal(out[..., :6], theta[..., :6])
    np.testing.assert_array_equal(out[..., 6][~mask], theta[..., 6][~mask])
    assert (out[..., 6][mask] >= 1.0).all() and out[6, 8, 6] == 3.0
    off = replace(GUARDED, color_guard_radius=0)
    assert cg.guarded_theta(theta, inp.color, off) is theta
    assert not cg.guards(FilterConfig()) and cg.guards(GUARDED)


def test_highlight_kept_apart_and_apply_filter_is_the_guarded_theta(rng):
    """With the colour weight turned down (θ_colour 0.01), the bright pixel's uncertain mean looks close to its
    dark neighbours and spreads into them; the guard restores λ around it: there the output is the constant-λ
    filter's (an output depends on its own pixel's θ only), several times closer to the surface's level.
    apply_filter with the guard equals apply_filter of the guarded θ without it."""
    inp = _highlight()
    theta = np.zeros((15, 17, 7), np.float32)
    theta[..., 0] = 0.01   # wide spatial term, flat features: only the colour term can keep the pixel apart
    theta[..., 6] = 0.01
    plain = replace(GUARDED, color_guard_radius=0)
    halo = fast.apply_filter(inp, theta, plain)
    kept = fast.apply_filter(inp, theta, GUARDED)
    np.testing.assert_array_equal(kept, fast.apply_filter(inp, cg.guarded_theta(theta, inp.color, GUARDED), plain))
    ring = cg.guard_mask(inp.color, 2, 0.4)
    # relative error of the dark ring against the surface's true level 0.01
    rel = lambda img: float((((img[ring] - 0.01) / 0.01) ** 2).mean())  # noqa: E731
    assert rel(halo) > 5 * rel(kept) and rel(halo) > 1.0
    constant = theta.copy()
    constant[..., 6] = 1.0
    np.testing.assert_array_equal(kept[ring], fast.apply_filter(inp, constant, plain)[ring])
    np.testing.assert_array_equal(kept[~ring], halo[~ring])


torch = pytest.importorskip("torch")


def test_training_filter_equals_inference_filter_and_gradient_stops_where_raised(rng):
    from lbf.filter import torch_filter as tf

    inp = _highlight()
    inp = replace(inp, color=(inp.color + 0.002 * rng.random(inp.color.shape)).astype(np.float32))
    cfg = replace(GUARDED, albedo_demodulation=True)
    theta = (0.05 * rng.random((15, 17, 7))).astype(np.float32)
    want = fast.apply_filter(inp, theta, cfg)
    for backend in ("numba", "torch"):
        np.testing.assert_allclose(tf.filter_image(inp, theta, cfg, torch.float64, backend=backend), want,
                                   rtol=1e-4, atol=1e-7)
    img = tf.image_tensors(inp, torch.float64, cfg)
    ys, xs = torch.tensor([7, 0]), torch.tensor([9, 0])  # a guarded pixel beside the highlight, a far one
    t = torch.from_numpy(theta[ys, xs].astype(np.float64)).requires_grad_()
    tf.filter_pixels(img, ys, xs, t, cfg).sum().backward()
    assert t.grad[0, 6] == 0.0  # θ_colour was raised to 1 there: no gradient reaches the network's value
    assert t.grad[1, 6] != 0.0 and t.grad[0, :6].abs().max() > 0


def test_mismatches_and_bad_configs_refused():
    from lbf.filter import torch_filter as tf

    inp = _highlight(6, 7, at=(2, 3))
    ys, xs, theta = torch.tensor([1]), torch.tensor([2]), torch.full((1, 7), 0.01)
    plain = replace(GUARDED, color_guard_radius=0)
    with pytest.raises(ValueError, match="without the guard"):
        tf.filter_pixels(tf.image_tensors(inp, torch.float32, plain), ys, xs, theta, GUARDED)
    with pytest.raises(ValueError, match="has no colour guard"):
        tf.filter_pixels(tf.image_tensors(inp, torch.float32, GUARDED), ys, xs, theta, plain)
    with pytest.raises(ValueError, match="bilateral_color"):
        FilterConfig(color_guard_radius=3)
    with pytest.raises(ValueError, match="color_guard_threshold"):
        FilterConfig(variant="bilateral_color", color_guard_radius=3, color_guard_threshold=1.0)


def test_pipeline_halo_grows_by_the_guard_radius():
    from lbf.inference.method import pipeline_halo

    assert pipeline_halo(GUARDED) == pipeline_halo(replace(GUARDED, color_guard_radius=0)) + 2


def test_dual_buffer_estimate_guards_both_halves_with_the_full_colour():
    """The LBF error estimate filters each half buffer with one θ: the network's, raised by the guard mask of
    the full buffers' colour (a mask per 2-spp half would differ between the halves and count as variance)."""
    from lbf.features import prepare_inputs
    from lbf.inference.method import LBFDenoiser, spikes_removed
    from lbf.sampling import relative_error
    from lbf.synthetic import synthetic_buffers
    from lbf import channels as ch

    bufs, _ = synthetic_buffers(32, 32, 8, seed=1)
    c = bufs[ch.COLOR]
    for arr, value in ((c.mean, 6.0), (c.half0, 9.0), (c.half1, 3.0)):  # a small, noisy highlight
        arr[10:14, 18:22] = value
    c.var[10:14, 18:22] = 2.25
    d = LBFDenoiser(estimate_scale=1)
    if not cg.guards(d.config):
        pytest.skip("the shipped model has no colour guard")
    inputs = prepare_inputs(bufs, d.feature_config)
    mask = cg.guard_mask(inputs.color, d.config.color_guard_radius, d.config.color_guard_threshold)
    assert mask.any() and not mask.all()  # the guard acts on part of this image
    theta = cg.guarded_theta(d.theta_for(inputs), inputs.color, d.config)
    once = replace(d.config, color_guard_radius=0)
    halves = []
    for half in (bufs[ch.COLOR].half0, bufs[ch.COLOR].half1):
        hin = replace(inputs, color=np.ascontiguousarray(half, np.float32),
                      color_var=np.ascontiguousarray(2.0 * inputs.color_var, np.float32))
        halves.append(np.asarray(spikes_removed(fast.apply_filter(hin, theta, once), once, hin.features), np.float64))
    want = relative_error((halves[0] - halves[1]) ** 2 / 4.0, (halves[0] + halves[1]) / 2.0)
    np.testing.assert_array_equal(d.error_estimate(bufs), want)


def _noisy_surface(rng, h: int = 24, w: int = 26) -> FilterInputs:
    """A dark surface with noise whose bright samples make single pixels look like highlights (4 spp: a
    quarter of the pixels hold one bright sample), and one real two-by-two highlight at (12, 12)."""
    f32 = np.float32
    color = np.full((h, w, 3), 0.02, f32)
    spikes = rng.random((h, w)) < 0.15
    color[spikes] = 2.0
    color[12:14, 12:14] = 3.0
    var = np.where(spikes[..., None], f32(1.0), f32(1e-4)).repeat(3, -1).astype(f32)
    var[12:14, 12:14] = 1e-3
    features = np.zeros((h, w, 13), f32)
    return FilterInputs(color, var, features, np.full((h, w, 13), 1e-3, f32), np.zeros((h, w, 36), f32), 4)


def test_guard_color_is_the_colour_or_its_prefilter(rng):
    from lbf.features.prefilter import nlm_prefilter_planar

    inp = _noisy_surface(rng)
    assert cg.guard_color(inp, GUARDED) is inp.color
    assert cg.guard_color(inp, replace(GUARDED, color_guard_radius=0, color_guard_source="prefiltered")) is inp.color
    pre = replace(GUARDED, color_guard_source="prefiltered")
    got = cg.guard_color(inp, pre)
    want, _ = nlm_prefilter_planar(np.ascontiguousarray(np.moveaxis(inp.color, -1, 0)),
                                   np.ascontiguousarray(np.moveaxis(inp.color_var, -1, 0)), np.array([0, 3]))
    assert got.shape == inp.color.shape and got.dtype == np.float32
    np.testing.assert_array_equal(got, np.moveaxis(want, 0, -1))
    # the prefilter takes the noise spikes down: far fewer pixels are guarded (here 29 against 508), and the
    # dark pixels beside the real highlight stay guarded
    raw_mask = cg.guard_mask(inp.color, 2, 0.4)
    pre_mask = cg.guard_mask(got, 2, 0.4)
    assert pre_mask.sum() * 5 < raw_mask.sum()
    assert pre_mask[12, 11] and pre_mask[13, 11] and pre_mask[14, 12]


def test_guard_floor_sets_the_raised_value_in_both_filters(rng):
    inp = _highlight()
    theta = (0.02 * rng.random((15, 17, 7))).astype(np.float32)
    mask = cg.guard_mask(inp.color, 2, 0.4)
    for floor in (1.0, 2.5):
        cfg = replace(GUARDED, color_guard_floor=floor)
        out = cg.guarded_theta(theta, inp.color, cfg)
        np.testing.assert_array_equal(out[..., 6][mask], np.float32(floor))
        np.testing.assert_array_equal(out[..., 6][~mask], theta[..., 6][~mask])
    from lbf.filter import torch_filter as tf

    cfg = replace(GUARDED, color_guard_floor=2.5)
    want = fast.apply_filter(inp, theta, cfg)
    np.testing.assert_allclose(tf.filter_image(inp, theta, cfg, torch.float64), want, rtol=1e-4, atol=1e-7)
    assert np.abs(want - fast.apply_filter(inp, theta, GUARDED)).max() > 0
    with pytest.raises(ValueError, match="color_guard_floor"):
        replace(GUARDED, color_guard_floor=0.0)
    with pytest.raises(ValueError, match="color_guard_source"):
        replace(GUARDED, color_guard_source="reference")


def test_pipeline_halo_grows_by_the_prefilter_reach_with_a_prefiltered_guard():
    from lbf.features.prefilter import PREFILTER_REACH
    from lbf.inference.method import pipeline_halo

    pre = replace(GUARDED, color_guard_source="prefiltered")
    assert pipeline_halo(pre) == pipeline_halo(GUARDED) + PREFILTER_REACH
