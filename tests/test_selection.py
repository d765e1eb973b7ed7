"""'lbf-select' (lbf.filter.selection, lbf.inference.method.SelectingLBFDenoiser): the estimates and the weights
by hand, the better candidate preferred on seeded noise, the kernel's weight sums as the output's derivative,
one scale equal to plain LBF, tiles equal to untiled, bad settings refused, the command."""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from lbf.filter.selection import SelectionConfig, blend_candidates, blend_weights, cross_half_error, sure_error


def test_cross_half_error_by_hand():
    fa = np.array([[[1.0, 0.0, 2.0]]])
    fb = np.array([[[3.0, 0.0, 2.0]]])
    ca = np.array([[[0.0, 1.0, 2.0]]])
    cb = np.array([[[2.0, 1.0, 0.0]]])
    out = np.array([[[1.0, 0.0, 3.0]]])
    # per channel ((fa-cb)^2 + (fb-ca)^2)/2 - (fa-fb)^2/4: (1+9)/2-1 = 4, (1+1)/2-0 = 1, (4+0)/2-0 = 2
    want = (4.0 / 1.01 + 1.0 / 0.01 + 2.0 / 9.01) / 3.0
    got = cross_half_error(fa, fb, ca, cb, out)
    assert got.shape == (1, 1)
    assert got[0, 0] == pytest.approx(want, rel=1e-12)


def test_sure_error_by_hand():
    f = np.array([[[1.0, 0.5, 2.0]]])
    c = np.array([[[0.0, 0.5, 1.0]]])
    v = np.array([[[0.1, 0.2, 0.4]]])
    inv_w = np.array([[0.25]])
    out = np.array([[[1.0, 0.0, 3.0]]])
    # per channel (f - c)^2 + v (1 + 2/Σw): 1 + 0.15, 0 + 0.3, 1 + 0.6
    want = (1.15 / 1.01 + 0.3 / 0.01 + 1.6 / 9.01) / 3.0
    assert sure_error(f, c, v, inv_w, out)[0, 0] == pytest.approx(want, rel=1e-12)


def test_blend_weights_by_hand():
    errors = np.stack([np.full((3, 4), 1.0), np.full((3, 4), 2.0)])
    w = blend_weights(errors, radius=1, tau=0.5)  # box means of constants are the constants
    # scale = mean(|1|, |2|) = 1.5; weights exp(0) and exp(-1 / (0.5 * 1.5)), normalised
    w1 = math.exp(-1.0 / 0.75)
    np.testing.assert_allclose(w[0], 1.0 / (1.0 + w1), rtol=1e-12)
    np.testing.assert_allclose(w[1], w1 / (1.0 + w1), rtol=1e-12)


def test_blend_weights_equal_estimates_share_equally_and_smoothing_averages(rng):
    e = rng.normal(size=(3, 6, 7))
    np.testing.assert_allclose(blend_weights(np.stack([e[0]] * 3), 2, 0.05), 1.0 / 3.0, rtol=1e-12)
    # a single low estimate in candidate 0 at one pixel: with radius 1 it pulls its 3x3 neighbours too
    errors = np.ones((2, 5, 5))
    errors[0, 2, 2] = -8.0
    w = blend_weights(errors, radius=1, tau=0.1)
    assert (w[0, 1:4, 1:4] > 0.99).all()
    assert w[0, 0, 0] == pytest.approx(0.5)


def test_blend_candidates_prefers_the_unbiased_candidate(rng):
    """Candidate 0 is the truth, candidate 1 the truth + 0.3 (the same from either half): the estimate from
    seeded noisy halves must give (almost) all weight to candidate 0, whose error is the smaller."""
    h, w = 40, 40
    truth = np.full((h, w, 3), 0.5, np.float32)
    half_a = truth + rng.normal(0.0, 0.2, truth.shape).astype(np.float32)
    half_b = truth + rng.normal(0.0, 0.2, truth.shape).astype(np.float32)
    cands = np.stack([truth, truth + np.float32(0.3)])
    errors = np.stack([cross_half_error(c, c, half_a, half_b, cands[0]) for c in cands])
    out = blend_candidates(cands, errors, SelectionConfig(scales=(1.0, 2.0), radius=3))
    assert out.dtype == np.float32 and out.shape == (h, w, 3)
    assert float(np.abs(out - truth).mean()) < 0.01  # the biased candidate is 0.3 off everywhere
    # SURE from the full noisy colour (the mean of the halves, variance 0.02) says the same
    color = (half_a + half_b) / 2
    sure = np.stack([sure_error(c, color, np.full_like(color, 0.02), np.full((h, w), 0.1), cands[0]) for c in cands])
    assert float(np.abs(blend_candidates(cands, sure, SelectionConfig(radius=3)) - truth).mean()) < 0.01
    np.testing.assert_array_equal(blend_candidates(cands[:1], errors[:1], SelectionConfig(scales=(1.0,))), truth)
    with pytest.raises(ValueError):
        blend_candidates(cands, errors[:1], SelectionConfig())


@pytest.mark.parametrize("variant,spatial", [("bilateral_color", "pixel"), ("bilateral", "pixel"),
                                             ("bilateral", "mean_position")])
def test_filter_scales_equal_one_filter_per_scaled_theta(rng, variant, spatial):
    """apply_filter_scales (one pass of the pair kernel for every scale) against apply_filter of the guarded θ
    times each scale, guard off; the unscaled image equals apply_filter's bit for bit."""
    from lbf.filter import fast
    from lbf.filter.color_guard import guard_color, guarded_theta
    from lbf.filter.config import FilterConfig
    from lbf.filter_inputs import FilterInputs

    h, w, f32 = 29, 37, np.float32
    cfg = FilterConfig(radius=5, variant=variant, spatial=spatial,
                       color_distance="linear" if spatial == "mean_position" else "compressed",
                       color_guard_radius=2 if variant == "bilateral_color" else 0)
    color = rng.gamma(1.0, 0.3, (h, w, 3)).astype(f32)
    color[10, 12] = 6.0  # a highlight the guard acts on
    inp = FilterInputs(color, rng.uniform(1e-3, 0.05, (h, w, 3)).astype(f32), rng.normal(size=(h, w, 13)).astype(f32),
                       rng.uniform(1e-3, 0.1, (h, w, 13)).astype(f32), np.zeros((h, w, 36), f32), 8,
                       screen_offset=rng.uniform(-0.5, 0.5, (h, w, 2)).astype(f32))
    theta = rng.uniform(0.01, 0.6, (h, w, cfg.num_theta)).astype(f32)
    theta[..., 0] = rng.uniform(0.005, 0.05, (h, w))
    scales = (1.0, 0.5, 2.0, 0.7)
    got = fast.apply_filter_scales(inp, theta, cfg, scales)
    assert got.shape == (4, h, w, 3) and got.dtype == np.float32
    np.testing.assert_array_equal(got[0], fast.apply_filter(inp, theta, cfg))
    guarded = guarded_theta(theta, guard_color(inp, cfg), cfg)
    for k, s in enumerate(scales):
        want = fast.apply_filter(inp, guarded * np.float32(s), fast.scaled_config(cfg, s))
        if s in (0.5, 2.0):  # powers of two: every product exact
            np.testing.assert_array_equal(got[k], want)
        np.testing.assert_allclose(got[k], want, rtol=2e-6, atol=1e-7)
    assert fast.scaled_config(cfg, 2.0).color_guard_radius == 0
    with pytest.raises(ValueError):
        fast.apply_filter_scales(inp, theta, cfg, (1.0, -1.0))
    if fast.has_pair_kernel(cfg):
        inv = np.empty((4, h, w), f32)
        again = fast.apply_filter_scales(inp, theta, cfg, scales, inverse_weights=inv)
        np.testing.assert_array_equal(again, got)
        assert ((inv > 0) & (inv <= 1)).all()  # the centre's own weight is 1 of Σw >= 1
    else:
        with pytest.raises(ValueError):
            fast.apply_filter_scales(inp, theta, cfg, scales, inverse_weights=np.empty((4, h, w), f32))


def test_inverse_weight_sums_are_the_outputs_derivative(rng):
    """With the colour term off (θ_colour = 0) the weights do not depend on the colour, so raising one pixel's
    colour by δ raises its own output by δ·w_qq/Σw = δ/Σw: the inverse weight sum apply_filter_scales reports."""
    from lbf.filter import fast
    from lbf.filter.config import FilterConfig
    from lbf.filter_inputs import FilterInputs

    h, w, f32 = 23, 31, np.float32
    cfg = FilterConfig(radius=4, variant="bilateral_color")
    inp = FilterInputs(rng.uniform(0.1, 1.0, (h, w, 3)).astype(f32), np.full((h, w, 3), 0.01, f32),
                       rng.normal(0.0, 0.1, (h, w, 13)).astype(f32), rng.uniform(0.01, 0.1, (h, w, 13)).astype(f32),
                       np.zeros((h, w, 36), f32), 8)
    theta = rng.uniform(0.001, 0.01, (h, w, 7)).astype(f32)
    theta[..., 0] = 0.05
    theta[..., 6] = 0.0
    inv = np.empty((2, h, w), f32)
    base = fast.apply_filter_scales(inp, theta, cfg, (1.0, 2.0), inverse_weights=inv)
    q, delta = (11, 13), 0.5
    color = inp.color.copy()
    color[q] += delta
    moved = fast.apply_filter_scales(replace(inp, color=color), theta, cfg, (1.0, 2.0))
    assert 0.02 < inv[0][q] < 0.5  # many neighbours take part
    for k in range(2):
        np.testing.assert_allclose((moved[k][q] - base[k][q]) / delta, inv[k][q], rtol=1e-3)
    assert inv[1][q] > inv[0][q]  # the sharper scale keeps more of the pixel's own colour


def test_selection_config_refuses_bad_settings():
    for bad in ({"scales": ()}, {"scales": (1.0, 0.0)}, {"scales": (1.0, float("nan"))}, {"radius": -1},
                {"radius": 1.5}, {"tau": 0.0}, {"tau": float("inf")}, {"estimate": "oracle"}):
        with pytest.raises(ValueError):
            SelectionConfig(**bad)


def test_one_scale_is_plain_lbf_and_tiles_equal_untiled():
    from lbf.inference.method import LBFDenoiser, SelectingLBFDenoiser
    from lbf.synthetic import synthetic_buffers

    bufs, _ = synthetic_buffers(36, 44, 8, seed=3)
    plain = LBFDenoiser(tile=0).denoise(bufs)
    np.testing.assert_array_equal(SelectingLBFDenoiser(tile=0, scales=(1.0,)).denoise(bufs), plain)
    select = SelectingLBFDenoiser(tile=0, selector="softmin")  # the soft minimum (the shipped selector: test_selector)
    assert select.selector is None and select.selection.scales == (1.0, 0.5, 2.0)
    assert select.halo == LBFDenoiser(tile=0).halo + select.selection.radius
    whole = select.denoise(bufs)
    assert whole.shape == (36, 44, 3) and whole.dtype == np.float32 and np.isfinite(whole).all()
    assert not np.array_equal(whole, plain)
    np.testing.assert_array_equal(SelectingLBFDenoiser(tile=16, selector="softmin").denoise(bufs), whole)
    cross = SelectingLBFDenoiser(tile=0, estimate="cross").denoise(bufs)
    assert np.isfinite(cross).all() and not np.array_equal(cross, whole)
    np.testing.assert_array_equal(SelectingLBFDenoiser(tile=16, estimate="cross").denoise(bufs), cross)


def test_lbf_select_command(tmp_path):
    from lbf import exr
    from lbf.cli import main
    from lbf.inference.method import DEFAULT_MODEL
    from lbf.synthetic import synthetic_buffers

    bufs, _ = synthetic_buffers(32, 32, 8, seed=4)
    src = tmp_path / "in.exr"
    exr.write_buffers(src, bufs)
    out = tmp_path / "out.exr"
    assert main(["denoise", str(src), "-o", str(out), "--method", "lbf-select", "--model", str(DEFAULT_MODEL),
                 "--quiet"]) == 0
    image = exr.read_rgb(out)
    assert image.shape == (32, 32, 3) and np.isfinite(image).all()
    assert main(["denoise", str(src), "-o", str(tmp_path / "x.exr"), "--method", "cbf", "--model",
                 str(DEFAULT_MODEL), "--quiet"]) == 2  # --model is for the network methods only
