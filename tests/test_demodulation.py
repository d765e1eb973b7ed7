"""Albedo demodulation (FilterConfig.albedo_demodulation, lbf.filter.demodulation): the factor by hand, a
texture kept exactly, the training filter equal to the inference filter, mismatches refused."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from lbf import channels as ch
from lbf.filter import demodulation as dm
from lbf.filter import fast
from lbf.filter.config import FilterConfig
from lbf.filter_inputs import FilterInputs, group_slices

TEX = group_slices()[ch.TEXTURE1]


def _inputs(rng: np.random.Generator, h: int, w: int, albedo: np.ndarray, irradiance: float | np.ndarray,
            noise: float) -> FilterInputs:
    """Colour = albedo × irradiance (+ noise), the albedo as the prefiltered texture1 feature."""
    f32 = np.float32
    color = albedo * irradiance + noise * rng.standard_normal((h, w, 3))
    features = np.zeros((h, w, 13), f32)
    features[..., TEX] = albedo
    features[..., 3:6] = (0.0, 0.0, 1.0)  # one flat surface
    return FilterInputs(color.clip(0).astype(f32), np.full((h, w, 3), 0.01, f32), features,
                        np.full((h, w, 13), 1e-3, f32), np.zeros((h, w, 36), f32), 8)


def test_factor_by_hand():
    feat = np.zeros((1, 3, 13), np.float32)
    feat[0, 0, TEX] = 0.5                     # grey: (0.5 + 0.02) / 0.5
    feat[0, 1, TEX] = (0.05, 0.2, -0.01)      # dark red channel floored at 0.1, a negative one at 0 then 0.1
    feat[0, 2, TEX] = (0.01, 0.019, 0.0)      # no surface (sky, emitter, black): left alone
    m = dm.remodulation_factor(feat)
    assert m.shape == (1, 3, 3) and m.dtype == np.float32
    np.testing.assert_allclose(m[0, 0], 1.04, rtol=1e-6)
    np.testing.assert_allclose(m[0, 1], [0.24, 0.44, 0.24], rtol=1e-6)
    np.testing.assert_array_equal(m[0, 2], 1.0)


def test_off_by_default_and_inputs_untouched(rng):
    inp = _inputs(rng, 5, 6, np.full((5, 6, 3), 0.3, np.float32), 2.0, 0.1)
    assert FilterConfig().albedo_demodulation is False
    assert dm.demodulated(inp, FilterConfig()) == (inp, None)
    out, m = dm.demodulated(inp, FilterConfig(albedo_demodulation=True))
    np.testing.assert_allclose(out.color * m, inp.color, rtol=1e-6)
    np.testing.assert_allclose(out.color_var * m * m, inp.color_var, rtol=1e-6)
    assert out.features is inp.features
    with pytest.raises(ValueError, match="albedo_demodulation"):
        FilterConfig(albedo_demodulation=1)


def test_texture_under_constant_light_by_hand(rng):
    """Noise-free colour = texture × constant light, θ spatial only (0.02), no colour term: the output is
    m_i · Σ_j w_ij (c_j / m_j) / Σ_j w_ij with w_ij = exp(−0.02 ‖Δp‖²) over the window, computed here
    directly. As c/m is nearly constant (m is the albedo plus 0.02, over 0.5) the texture comes back to within
    a few per cent; the plain filter blurs it away."""
    h, w, r = 24, 26, 5
    albedo = (0.15 + 0.7 * rng.random((h, w, 3))).astype(np.float32)   # high-frequency, every channel > floor
    inp = _inputs(rng, h, w, albedo, 1.7, 0.0)
    theta = np.zeros((h, w, 6), np.float32)
    theta[..., 0] = 0.02
    plain = fast.apply_filter(inp, theta, FilterConfig(radius=r, color_coefficient=0.0))
    demod = fast.apply_filter(inp, theta, FilterConfig(radius=r, color_coefficient=0.0, albedo_demodulation=True))
    m = (albedo.astype(np.float64) + 0.02) / 0.5
    d = inp.color / m
    want = np.empty((h, w, 3))
    for y in range(h):
        for x in range(w):
            ya, yb, xa, xb = max(0, y - r), min(h, y + r + 1), max(0, x - r), min(w, x + r + 1)
            yy, xx = np.mgrid[ya:yb, xa:xb]
            wt = np.exp(-0.02 * ((yy - y) ** 2 + (xx - x) ** 2))[..., None]
            want[y, x] = m[y, x] * (wt * d[ya:yb, xa:xb]).sum((0, 1)) / wt.sum()
    np.testing.assert_allclose(demod, want, rtol=2e-5)
    assert np.abs(demod / inp.color - 1).max() < 0.1
    assert np.abs(plain / inp.color - 1).mean() > 0.3


def test_noisy_texture_error_falls(rng):
    """Noisy texture × smooth light: the demodulated filter's error is well below the plain one's."""
    h, w = 32, 32
    yy, xx = np.mgrid[0:h, 0:w]
    light = (1.0 + 0.5 * np.sin(yy / 9.0) * np.cos(xx / 7.0))[..., None].astype(np.float32)
    albedo = (0.15 + 0.7 * rng.random((h, w, 3))).astype(np.float32)
    inp = _inputs(rng, h, w, albedo, light, 0.15)
    theta = np.zeros((h, w, 6), np.float32)
    theta[..., 0] = 0.05
    ref = albedo * light
    err = {d: np.mean((fast.apply_filter(inp, theta, FilterConfig(radius=6, color_coefficient=0.0,
                                                                   albedo_demodulation=d)) - ref) ** 2)
           for d in (False, True)}
    assert err[True] < 0.3 * err[False]


torch = pytest.importorskip("torch")


@pytest.mark.parametrize("variant", ["bilateral", "nlm", "bilateral_color"])
def test_training_filter_equals_inference_filter_and_gradients_flow(rng, variant):
    from lbf.filter import torch_filter as tf

    h, w = 19, 21
    albedo = (0.05 + 0.8 * rng.random((h, w, 3))).astype(np.float32)
    albedo[:4, :5] = 0.0                                    # a patch of sky
    inp = _inputs(rng, h, w, albedo, 1.3, 0.2)
    cfg = FilterConfig(radius=4, variant=variant, nlm_patch_radius=2, albedo_demodulation=True,
                       color_coefficient=0.2)
    theta = (0.05 * rng.random((h, w, cfg.num_theta))).astype(np.float32)
    want = fast.apply_filter(inp, theta, cfg)
    for backend in ("numba", "torch"):
        np.testing.assert_allclose(tf.filter_image(inp, theta, cfg, torch.float64, backend=backend), want,
                                   rtol=1e-4, atol=1e-6)
    img = tf.image_tensors(inp, torch.float64, cfg)
    ys, xs = torch.tensor([0, 7, 18]), torch.tensor([0, 11, 20])
    t = torch.from_numpy(theta[ys, xs].astype(np.float64)).requires_grad_()
    tf.filter_pixels(img, ys, xs, t, cfg).sum().backward()
    assert torch.isfinite(t.grad).all() and t.grad.abs().max() > 0
    # the plain config on the same inputs differs: the demodulation is really applied
    assert np.abs(fast.apply_filter(inp, theta, replace(cfg, albedo_demodulation=False)) - want).max() > 1e-3


def test_image_tensors_built_for_another_config_are_refused(rng):
    from lbf.filter import torch_filter as tf

    inp = _inputs(rng, 6, 7, np.full((6, 7, 3), 0.4, np.float32), 1.0, 0.1)
    demod, plain = FilterConfig(radius=2, albedo_demodulation=True), FilterConfig(radius=2)
    ys, xs, theta = torch.tensor([1]), torch.tensor([2]), torch.full((1, 6), 0.01)
    with pytest.raises(ValueError, match="built without it"):
        tf.filter_pixels(tf.image_tensors(inp, torch.float32), ys, xs, theta, demod)
    with pytest.raises(ValueError, match="does not demodulate"):
        tf.filter_pixels(tf.image_tensors(inp, torch.float32, demod), ys, xs, theta, plain)


def test_output_spikes_in_the_demodulated_space_keep_fine_texture_and_remove_fireflies(rng):
    """A pixel-fine random texture under smooth light: the output-space spike test takes some texture pixels for
    spikes and replaces them; in the demodulated space (FilterConfig.output_spike_space) only the firefly in
    the light is a spike, and every other pixel comes back exactly."""
    from lbf.inference.method import spikes_removed

    h, w = 24, 28
    albedo = np.where(rng.uniform(size=(h, w, 1)) < 0.3, 0.9, 0.15).astype(np.float32) * np.ones(3, np.float32)
    features = np.zeros((h, w, 13), np.float32)
    features[..., group_slices()[ch.TEXTURE1]] = albedo
    m = dm.remodulation_factor(features)
    light = np.linspace(1.0, 1.5, w, dtype=np.float32)[None, :, None] * np.ones((h, 1, 3), np.float32)
    light[10, 12] = 40.0  # a firefly left in the filtered light
    image = light * m
    cfg = FilterConfig(albedo_demodulation=True, output_spike_space="demodulated")
    out = spikes_removed(image, cfg, features)
    changed = np.any(out != image, axis=2)
    assert changed[10, 12] and changed.sum() == 1
    np.testing.assert_allclose(out[10, 12], np.median(light[9:12, 11:14].reshape(-1, 3), axis=0) * m[10, 12],
                               rtol=1e-6)
    plain = spikes_removed(image, replace(cfg, output_spike_space="output"), features)
    assert np.any(plain != image, axis=2).sum() > 1  # texture taken for spikes
    with pytest.raises(ValueError, match="features"):
        spikes_removed(image, cfg)
    with pytest.raises(ValueError, match="output_spike_space"):
        FilterConfig(output_spike_space="albedo")
