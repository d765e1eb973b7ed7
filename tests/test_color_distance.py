"""The bilateral colour term's "compressed" colour distance: the transform, hand-computed weights, the three
implementations against each other, and the highlight leak it removes (the rising-error case of issue 12)."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from lbf.filter import fast
from lbf.filter.config import COLOR_VAR_EPS, FilterConfig, distance_color
from lbf.filter_inputs import FilterInputs

torch = pytest.importorskip("torch")

from lbf.filter import torch_filter as tf  # noqa: E402

from test_filter import random_inputs  # noqa: E402

COMPRESSED = FilterConfig(color_distance="compressed")


def test_distance_color_by_hand():
    """u = c/(1+c), var·(1+c)^-4; negative colour counts as 0; 'linear' returns its inputs."""
    c = np.array([[0.0, 1.0, 3.0], [-1.0, 0.25, 9.0]], np.float32)
    v = np.array([[1.0, 16.0, 256.0], [2.0, 0.5, 1e4]], np.float32)
    u, dv = distance_color(c, v, "compressed")
    np.testing.assert_allclose(u, [[0.0, 0.5, 0.75], [0.0, 0.2, 0.9]], rtol=1e-6)
    np.testing.assert_allclose(dv, [[1.0, 1.0, 1.0], [2.0, 0.5 / 1.25 ** 4, 1.0]], rtol=1e-6)
    assert u.dtype == dv.dtype == np.float32
    lc, lv = distance_color(c, v, "linear")
    assert lc is c and lv is v
    with pytest.raises(ValueError, match="color_distance"):
        distance_color(c, v, "log")


def test_config_rejects_unknown_distance_and_nlm():
    with pytest.raises(ValueError, match="color_distance"):
        FilterConfig(color_distance="log")
    with pytest.raises(ValueError, match="nlm"):
        FilterConfig(variant="nlm", color_distance="compressed")
    assert FilterConfig().color_distance == "linear"  # the LBF paper's term stays the default


@pytest.mark.parametrize("backend", ["numba", "torch"])
def test_hand_computed_1x2_compressed(backend):
    """Two pixels, r = 1, θ = 0: only the colour term acts. Pixel 0 (c = 1, var 0.04) sees pixel 1
    (c = 3, var 4): w = exp(−λ Σ_c (0.5 − 0.75)² / (0.04/16 + 4/256)) per channel, written out."""
    f32 = np.float32
    color = np.array([[[1.0] * 3, [3.0] * 3]], f32)
    var = np.array([[[0.04] * 3, [4.0] * 3]], f32)
    inp = FilterInputs(color, var, np.zeros((1, 2, 13), f32), np.ones((1, 2, 13), f32),
                       np.zeros((1, 2, 36), f32), 8)
    cfg = replace(COMPRESSED, radius=1, color_coefficient=0.5)
    theta = np.zeros((1, 2, 6), f32)
    w = np.exp(-0.5 * 3 * 0.25 ** 2 / (COLOR_VAR_EPS + 0.04 / 16 + 4 / 256))
    want0 = (1.0 + w * 3.0) / (1 + w)
    want1 = (3.0 + w * 1.0) / (1 + w)
    got = tf.filter_image(inp, theta, cfg, dtype=torch.float64, backend=backend)
    np.testing.assert_allclose(got[0, :, 0], [want0, want1], rtol=1e-6)
    np.testing.assert_allclose(fast.apply_filter(inp, theta, cfg)[0, :, 0], [want0, want1], rtol=1e-5)
    # the linear term gives a different weight: exp(−0.5·3·4/4.04)
    wl = np.exp(-0.5 * 3 * 4.0 / (COLOR_VAR_EPS + 4.04))
    lin = tf.filter_image(inp, theta, replace(cfg, color_distance="linear"), dtype=torch.float64, backend=backend)
    np.testing.assert_allclose(lin[0, 0, 0], (1.0 + wl * 3.0) / (1 + wl), rtol=1e-6)


@pytest.mark.parametrize("h, w, radius", [(17, 75, 5), (6, 140, 27)])
def test_compressed_fast_matches_both_training_backends(rng, h, w, radius):
    """The inference kernel (bands, packed compared colour) against the numba and torch training filters, on
    HDR-ish colour (a bright block), odd sizes and a window wider than the image."""
    inp = random_inputs(rng, h, w)
    color = inp.color.copy()
    color[2:5, 3:7] *= 40.0
    inp = replace(inp, color=color, color_var=inp.color_var * (1 + color) ** 2)
    cfg = replace(COMPRESSED, radius=radius)
    theta = (0.05 * rng.random((h, w, 6))).astype(np.float32)
    got = fast.apply_filter(inp, theta, cfg)
    for backend in ("numba", "torch"):
        np.testing.assert_allclose(got, tf.filter_image(inp, theta, cfg, backend=backend), rtol=1e-4, atol=1e-6)
    assert np.abs(got - fast.apply_filter(inp, theta, replace(cfg, color_distance="linear"))).max() > 1e-2


def test_compressed_gradient_matches_torch_autograd(rng):
    """∂ĉ/∂θ of the numba backward (moments) equals torch's for the compressed term."""
    h, w = 9, 11
    inp = random_inputs(rng, h, w)
    inp = replace(inp, color=inp.color * 5, color_var=inp.color_var * 30)
    cfg = replace(COMPRESSED, radius=3)
    img = tf.image_tensors(inp, torch.float64)
    ys, xs = (torch.from_numpy(a.ravel()) for a in np.mgrid[0:h, 0:w])
    theta = torch.from_numpy((0.05 * rng.random((h * w, 6))))
    g = torch.from_numpy(rng.standard_normal((h * w, 3)))
    grads = []
    for backend in ("numba", "torch"):
        t = theta.clone().requires_grad_(True)
        (tf.filter_pixels(img, ys, xs, t, cfg, backend=backend) * g).sum().backward()
        grads.append(t.grad.numpy())
    np.testing.assert_allclose(grads[0], grads[1], rtol=1e-8, atol=1e-12)
    assert np.abs(grads[0]).max() > 1e-4


def _highlight_scene(rng: np.random.Generator, spp: int) -> tuple[FilterInputs, np.ndarray]:
    """A dim background (true 0.5, a small per-sample variance) around a 2×2 caustic: true 20, reached by a
    sample with probability 1/8 carrying 160, so its per-sample variance is 160²/8 − 20² = 2800. Colour means
    and variances of the mean at ``spp`` are drawn; features are flat (no feature can tell them apart)."""
    f32 = np.float32
    h = w = 24
    truth = np.full((h, w, 3), 0.5)
    truth[10:12, 10:12] = 20.0
    var1 = np.full((h, w, 3), 0.05)
    var1[10:12, 10:12] = 2800.0
    hits = rng.binomial(spp, 1 / 8, (h, w, 1)).astype(np.float64)
    mean = truth + rng.standard_normal((h, w, 3)) * np.sqrt(var1 / spp)
    mean[10:12, 10:12] = (hits[10:12, 10:12] * 160.0 / spp).repeat(3, -1)
    var = var1 / spp
    inp = FilterInputs(mean.clip(0).astype(f32), var.astype(f32), np.zeros((h, w, 13), f32),
                       np.full((h, w, 13), 1.0, f32), np.zeros((h, w, 36), f32), spp)
    return inp, truth.astype(f32)


def test_compressed_keeps_a_noisy_highlight_out_of_its_dim_surroundings(rng):
    """The rising-error case of issue 12 in miniature: with the linear term, a bright and very noisy highlight
    looks close to its dim neighbours (its own variance makes the colour distance small) and is averaged into
    them; with the compressed term the ring around it stays near its true 0.5."""
    spp = 32
    inp, truth = _highlight_scene(rng, spp)
    theta = np.zeros((24, 24, 6), np.float32)
    theta[..., 0] = 0.02  # σ_s = 5 px, the fixed-θ ablation's spatial θ
    ring = np.zeros((24, 24), bool)
    ring[7:15, 7:15] = True
    ring[10:12, 10:12] = False
    lin = fast.apply_filter(inp, theta, FilterConfig(radius=6))
    cmp_ = fast.apply_filter(inp, theta, replace(COMPRESSED, radius=6))
    rel = lambda img: float(np.mean((img[ring] - truth[ring]) ** 2 / (truth[ring] ** 2 + 0.01)))  # noqa: E731
    # measured over generator seeds 0-5: linear 0.50-1.45 (ring mean 0.86-1.11), compressed 2e-5-0.0095
    assert rel(lin) > 0.3
    assert rel(cmp_) < 0.02
    assert rel(cmp_) < rel(lin) / 25
