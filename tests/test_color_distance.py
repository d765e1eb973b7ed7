"""The bilateral colour term's "compressed" and "compressed_local" colour distances: the transforms,
hand-computed weights, the three implementations against each other, the highlight leak both remove (the
rising-error case of issue 12) and the lone firefly "compressed" keeps and "compressed_local" averages away."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from lbf.filter import fast
from lbf.filter.config import COLOR_VAR_EPS, FilterConfig, distance_color, local_level
from lbf.filter_inputs import FilterInputs

torch = pytest.importorskip("torch")

from lbf.filter import torch_filter as tf  # noqa: E402

from test_filter import random_inputs  # noqa: E402

COMPRESSED = FilterConfig(color_distance="compressed")
LOCAL = FilterConfig(color_distance="compressed_local")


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
    with pytest.raises(ValueError, match="nlm"):
        FilterConfig(variant="nlm", color_distance="compressed_local")
    with pytest.raises(ValueError, match="mean_position"):
        FilterConfig(spatial="mean_position", color_distance="compressed_local")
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


def test_local_level_and_distance_by_hand():
    """m = min(c, brightest 8-neighbour), outside the image 0: a lone peak drops to its brightest neighbour, two
    bright neighbours confirm each other down to the dimmer one, everything else keeps its own colour; the
    variance is var·(1+m)^-4 next to the compressed u = c/(1+c)."""
    c = np.array([[0.0, 0.5, 0.0],
                  [0.25, 9.0, 3.0],
                  [0.0, 0.0, 0.0]], np.float32)[None].repeat(3, 0)
    c[1, 0, 0] = 2.0  # channel 1: a second peak in a corner, its brightest neighbour is 9
    m = local_level(c)
    want = np.array([[0.0, 0.5, 0.0],
                     [0.25, 3.0, 3.0],
                     [0.0, 0.0, 0.0]], np.float32)
    np.testing.assert_array_equal(m[0], want)
    np.testing.assert_array_equal(m[2], want)
    want[0, 0] = 2.0
    np.testing.assert_array_equal(m[1], want)
    single = np.array([[[7.0]]], np.float32)  # no neighbour at all: level 0
    np.testing.assert_array_equal(local_level(single), [[[0.0]]])
    v = np.full_like(c, 16.0)
    u, dv = distance_color(c, v, "compressed_local")
    np.testing.assert_array_equal(u, distance_color(c, v, "compressed")[0])
    np.testing.assert_allclose(dv[0, 1], [16 / 1.25 ** 4, 16 / 4 ** 4, 16 / 4 ** 4], rtol=1e-6)
    np.testing.assert_allclose(dv[0, 0], [16.0, 16 / 1.5 ** 4, 16.0], rtol=1e-6)
    assert u.dtype == dv.dtype == np.float32
    with pytest.raises(ValueError, match="planar"):
        distance_color(c[0], v[0], "compressed_local")


@pytest.mark.parametrize("backend", ["numba", "torch"])
def test_hand_computed_1x3_compressed_local(backend):
    """Three pixels in a row, r = 1, θ = 0: a firefly (c = 15, var 50) between dim pixels (c = 1 and 0.5,
    var 0.01). Its level is its brightest neighbour's, 1, so its compared variance is 50/2⁴ (the
    "compressed" one: 50/16⁴); written out weight by weight."""
    f32 = np.float32
    cs, vs = [1.0, 15.0, 0.5], [0.01, 50.0, 0.01]
    color = np.array([[[c] * 3 for c in cs]], f32)
    var = np.array([[[v] * 3 for v in vs]], f32)
    inp = FilterInputs(color, var, np.zeros((1, 3, 13), f32), np.ones((1, 3, 13), f32),
                       np.zeros((1, 3, 36), f32), 4)
    lam = 0.5
    theta = np.zeros((1, 3, 6), f32)
    u = [c / (1 + c) for c in cs]

    def expected(levels):
        dv = [v / (1 + m) ** 4 for v, m in zip(vs, levels)]
        out = []
        for i in range(3):
            js = [j for j in (i - 1, i, i + 1) if 0 <= j < 3]
            w = [np.exp(-lam * 3 * (u[i] - u[j]) ** 2 / (COLOR_VAR_EPS + dv[i] + dv[j])) for j in js]
            out.append(sum(wk * cs[j] for wk, j in zip(w, js)) / sum(w))
        return out

    want_local = expected([1.0, 1.0, 0.5])  # pixel 0: min(1, 15); firefly: min(15, max(1, 0.5)); pixel 2: own
    want_cmp = expected(cs)
    for cfg, want in ((replace(LOCAL, radius=1, color_coefficient=lam), want_local),
                      (replace(COMPRESSED, radius=1, color_coefficient=lam), want_cmp)):
        got = tf.filter_image(inp, theta, cfg, dtype=torch.float64, backend=backend)
        np.testing.assert_allclose(got[0, :, 0], want, rtol=1e-6)
        np.testing.assert_allclose(fast.apply_filter(inp, theta, cfg)[0, :, 0], want, rtol=1e-5)
    # the firefly keeps most of itself with "compressed" and is pulled far down with "compressed_local"
    assert want_cmp[1] > 14.0 and want_local[1] < 7.0


@pytest.mark.parametrize("mode", ["compressed", "compressed_local"])
@pytest.mark.parametrize("h, w, radius", [(17, 75, 5), (6, 140, 27)])
def test_compressed_fast_matches_both_training_backends(rng, h, w, radius, mode):
    """The inference kernel (bands, packed compared colour) against the numba and torch training filters, on
    HDR-ish colour (a bright block), odd sizes and a window wider than the image."""
    inp = random_inputs(rng, h, w)
    color = inp.color.copy()
    color[2:5, 3:7] *= 40.0
    color[h // 2, w - 5] = 60.0  # a lone firefly
    inp = replace(inp, color=color, color_var=inp.color_var * (1 + color) ** 2)
    cfg = FilterConfig(radius=radius, color_distance=mode)
    theta = (0.05 * rng.random((h, w, 6))).astype(np.float32)
    got = fast.apply_filter(inp, theta, cfg)
    for backend in ("numba", "torch"):
        np.testing.assert_allclose(got, tf.filter_image(inp, theta, cfg, backend=backend), rtol=1e-4, atol=1e-6)
    others = [d for d in ("linear", "compressed", "compressed_local") if d != mode]
    for other in others:
        assert np.abs(got - fast.apply_filter(inp, theta, replace(cfg, color_distance=other))).max() > 1e-2


@pytest.mark.parametrize("mode", ["compressed", "compressed_local"])
def test_compressed_gradient_matches_torch_autograd(rng, mode):
    """∂ĉ/∂θ of the numba backward (moments) equals torch's for the compressed terms."""
    h, w = 9, 11
    inp = random_inputs(rng, h, w)
    inp = replace(inp, color=inp.color * 5, color_var=inp.color_var * 30)
    cfg = FilterConfig(radius=3, color_distance=mode)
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


@pytest.mark.parametrize("mode", ["compressed", "compressed_local"])
def test_compressed_keeps_a_noisy_highlight_out_of_its_dim_surroundings(rng, mode):
    """The rising-error case of issue 12 in miniature: with the linear term, a bright and very noisy highlight
    looks close to its dim neighbours (its own variance makes the colour distance small) and is averaged into
    them; with the compressed terms the ring around it stays near its true 0.5 ("compressed_local" too: the
    four highlight pixels confirm each other's level)."""
    spp = 32
    inp, truth = _highlight_scene(rng, spp)
    theta = np.zeros((24, 24, 6), np.float32)
    theta[..., 0] = 0.02  # σ_s = 5 px, the fixed-θ ablation's spatial θ
    ring = np.zeros((24, 24), bool)
    ring[7:15, 7:15] = True
    ring[10:12, 10:12] = False
    lin = fast.apply_filter(inp, theta, FilterConfig(radius=6))
    cmp_ = fast.apply_filter(inp, theta, FilterConfig(radius=6, color_distance=mode))
    rel = lambda img: float(np.mean((img[ring] - truth[ring]) ** 2 / (truth[ring] ** 2 + 0.01)))  # noqa: E731
    # measured over generator seeds 0-5: linear 0.50-1.45 (ring mean 0.86-1.11), compressed 2e-5-0.0095
    assert rel(lin) > 0.3
    assert rel(cmp_) < 0.02
    assert rel(cmp_) < rel(lin) / 25


def test_compressed_local_averages_away_a_lone_firefly(rng):
    """The 4-spp regression of "compressed" in miniature (held-out 0006_indirect): a dim background (true 0.5)
    with lone fireflies, pixels one of whose 4 samples carried 160 (mean 40.4, sample variance of the mean
    1600). With "compressed" a firefly's own derivative (1+c)⁻² makes its compared variance tiny, so it rejects
    its dim neighbours and survives the filter; with "compressed_local" its level is its brightest neighbour's,
    it keeps a large variance and takes its neighbourhood in, as with the linear term. Spike tests off (filter
    only): the fireflies stand for those the pre-filter test misses."""
    f32 = np.float32
    h = w = 32
    spp = 4
    truth = np.full((h, w, 3), 0.5)
    mean = truth + rng.standard_normal((h, w, 3)) * np.sqrt(0.05 / spp)
    var = np.full((h, w, 3), 0.05 / spp)
    flies = [(5, 6), (8, 25), (16, 16), (24, 9), (26, 27)]
    for y, x in flies:
        mean[y, x] = 0.5 + 160.0 / spp - 0.5 / spp
        var[y, x] = (120.0 ** 2 + 3 * 40.0 ** 2) / 3 / spp  # sample variance / spp = 1600
    inp = FilterInputs(mean.clip(0).astype(f32), var.astype(f32), np.zeros((h, w, 13), f32),
                       np.ones((h, w, 13), f32), np.zeros((h, w, 36), f32), spp)
    theta = np.zeros((h, w, 6), np.float32)
    theta[..., 0] = 0.02
    out = {d: fast.apply_filter(inp, theta, FilterConfig(radius=6, color_distance=d))
           for d in ("linear", "compressed", "compressed_local")}
    at = lambda img: np.array([img[y, x, 0] for y, x in flies])  # noqa: E731
    rel = lambda img: float(np.mean((img - truth) ** 2 / (truth ** 2 + 0.01)))  # noqa: E731
    # measured over generator seeds 0-5: firefly outputs compressed 15.4-17.5, compressed_local 0.87-0.97,
    # linear 0.88-0.99; image relMSE compressed 4.55-4.67, compressed_local 0.30-0.31, linear 0.28-0.29
    assert at(out["compressed"]).min() > 10.0
    assert at(out["compressed_local"]).max() < 3.0
    assert rel(out["compressed_local"]) < rel(out["compressed"]) / 5
    assert rel(out["compressed_local"]) < 1.5 * rel(out["linear"])


def test_compressed_local_widens_the_tile_halo_by_one_pixel():
    """Each pixel's compared variance depends on its 8 neighbours: one more pixel of tile halo."""
    from lbf.inference.method import pipeline_halo

    assert pipeline_halo(LOCAL) == pipeline_halo(COMPRESSED) + 1
