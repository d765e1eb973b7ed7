"""The LBF filter: hand-computed outputs, torch vs numba agreement, gradients, invariants."""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from lbf import _parallel
from lbf.filter.config import FilterConfig
from lbf.filter_inputs import FilterInputs

torch = pytest.importorskip("torch")

from lbf.filter import torch_filter as tf  # noqa: E402


def random_inputs(rng: np.random.Generator, h: int, w: int, noise: float = 0.3) -> FilterInputs:
    """Random but plausible inputs: smooth-ish colour with noise, a feature edge, positive variances."""
    f32 = np.float32
    base = rng.random((h, w, 3)).astype(f32)
    color = (base + noise * rng.standard_normal((h, w, 3))).clip(0).astype(f32)
    color_var = (0.01 + 0.05 * rng.random((h, w, 3))).astype(f32)
    yy, xx = np.mgrid[0:h, 0:w] / max(h, w)
    smooth = np.stack([np.sin(3 * yy + k) * np.cos(2 * xx - k) for k in range(13)], -1)
    features = (smooth + 0.02 * rng.standard_normal((h, w, 13))).astype(f32)
    features[:, : w // 2, 12] = 0.0  # a visibility edge
    feature_var = (0.0005 + 0.002 * rng.random((h, w, 13))).astype(f32)
    feature_var[rng.random((h, w, 13)) < 0.1] = 0.0  # some below the 1e-4 floor
    secondary = rng.random((h, w, 36)).astype(f32)
    return FilterInputs(color, color_var, features, feature_var, secondary, 8)


def constant_features(h: int, w: int, color: np.ndarray) -> FilterInputs:
    f32 = np.float32
    return FilterInputs(color.astype(f32), np.full((h, w, 3), 0.5, f32), np.zeros((h, w, 13), f32),
                        np.full((h, w, 13), 0.5, f32), np.zeros((h, w, 36), f32), 8)


def torch_at(inputs: FilterInputs, theta: np.ndarray, config: FilterConfig, dtype=torch.float64,
             backend: str = "numba") -> np.ndarray:
    return tf.filter_image(inputs, theta, config, dtype=dtype, backend=backend)


BACKENDS = pytest.mark.parametrize("backend", ["numba", "torch"])


# ---------------------------------------------------------------- hand-computed

@BACKENDS
def test_hand_computed_3x3_spatial_features_colour(backend):
    """3×3 image, r=1, centre and corner pixels; every weight written out by hand."""
    color = np.arange(27, dtype=np.float32).reshape(3, 3, 3) / 10.0
    inp = constant_features(3, 3, color)
    # pixel (1, 2) differs in world.X by 1: with σ² = 0.5 at the centre the distance is 1/0.5 = 2
    feats = inp.features.copy()
    feats[1, 2, 0] = 1.0
    inp = replace(inp, features=feats)
    theta = np.zeros((3, 3, 6), np.float32)
    theta[..., 0] = 1.0   # spatial: edge neighbours e=1, corners e=2
    theta[..., 1] = 0.5   # world: pixel (1,2) gets + 0.5 * 2 = 1
    cfg = FilterConfig(radius=1, color_coefficient=0.0)
    out = torch_at(inp, theta, cfg, backend=backend)
    e1, e2 = math.exp(-1), math.exp(-2)
    # centre (1,1): edges (0,1),(1,0),(2,1) weight e^-1, (1,2) weight e^-2, corners e^-2
    w = {(1, 1): 1.0, (0, 1): e1, (1, 0): e1, (2, 1): e1, (1, 2): e2,
         (0, 0): e2, (0, 2): e2, (2, 0): e2, (2, 2): e2}
    expect = sum(wt * color[p] for p, wt in w.items()) / sum(w.values())
    np.testing.assert_allclose(out[1, 1], expect, rtol=1e-6)
    # corner (0,0): only (0,0), (0,1), (1,0), (1,1) exist
    expect00 = (color[0, 0] + e1 * color[0, 1] + e1 * color[1, 0] + e2 * color[1, 1]) / (1 + 2 * e1 + e2)
    np.testing.assert_allclose(out[0, 0], expect00, rtol=1e-6)
    # pixel (1,2) as centre: its own σ² is 0.5 too, so every neighbour differs by 1/0.5 = 2 → +1
    w12 = {(1, 2): 1.0, (0, 2): math.exp(-1 - 1), (2, 2): math.exp(-1 - 1), (1, 1): math.exp(-1 - 1),
           (0, 1): math.exp(-2 - 1), (2, 1): math.exp(-2 - 1)}
    expect12 = sum(wt * color[p] for p, wt in w12.items()) / sum(w12.values())
    np.testing.assert_allclose(out[1, 2], expect12, rtol=1e-6)


@BACKENDS
def test_hand_computed_colour_term_and_variance_floor(backend):
    """Colour distance Σ(Δc)²/(1e-10+σ²_i+σ²_j) times λ; feature variance floored at 1e-4."""
    color = np.zeros((3, 3, 3), np.float32)
    color[0, 1] = [1.0, 0.0, 0.0]      # Δ² = 1 in R; σ² 0.5 + 0.5 → distance 1
    inp = constant_features(3, 3, color)
    fv = inp.feature_var.copy()
    fv[1, 1, 3] = 0.0                  # centre normal.X variance 0 → floored to 1e-4
    feats = inp.features.copy()
    feats[1, 0, 3] = 0.01              # Δ² = 1e-4 → distance 1e-4 / 1e-4 = 1
    inp = replace(inp, features=feats, feature_var=fv)
    theta = np.zeros((3, 3, 6), np.float32)
    theta[..., 2] = 3.0                # normal: pixel (1,0) gets exponent 3
    cfg = FilterConfig(radius=1, color_coefficient=2.0)   # pixel (0,1) gets exponent 2
    out = torch_at(inp, theta, cfg, backend=backend)
    wsum = 7 + math.exp(-2) + math.exp(-3)
    np.testing.assert_allclose(out[1, 1], [math.exp(-2) / wsum, 0, 0], rtol=1e-6, atol=1e-12)


# ---------------------------------------------------------------- invariants

@BACKENDS
@pytest.mark.parametrize("variant", ["bilateral", "nlm"])
def test_constant_image_stays_constant(rng, variant, backend):
    inp = random_inputs(rng, 9, 11)
    inp = replace(inp, color=np.full_like(inp.color, 0.7))
    cfg = FilterConfig(radius=3, variant=variant, nlm_patch_radius=1)
    theta = rng.random((9, 11, cfg.num_theta)).astype(np.float32)
    out = torch_at(inp, theta, cfg, backend=backend)
    np.testing.assert_allclose(out, 0.7, rtol=1e-6)


@BACKENDS
def test_zero_theta_zero_lambda_is_box_mean(rng, backend):
    inp = random_inputs(rng, 8, 10)
    cfg = FilterConfig(radius=2, color_coefficient=0.0)
    out = torch_at(inp, np.zeros((8, 10, 6), np.float32), cfg, backend=backend)
    c = inp.color.astype(np.float64)
    expect = np.zeros_like(c)
    for y in range(8):
        for x in range(10):
            expect[y, x] = c[max(0, y - 2):y + 3, max(0, x - 2):x + 3].reshape(-1, 3).mean(0)
    np.testing.assert_allclose(out, expect, rtol=1e-5)


@BACKENDS
@pytest.mark.parametrize("variant", ["bilateral", "nlm"])
def test_output_depends_only_on_own_theta(rng, variant, backend):
    inp = random_inputs(rng, 7, 7)
    cfg = FilterConfig(radius=2, variant=variant, nlm_patch_radius=1)
    img = tf.image_tensors(inp, torch.float64)
    theta = 0.3 * torch.rand(49, cfg.num_theta, dtype=torch.float64, generator=torch.Generator().manual_seed(3))
    ys, xs = torch.arange(49) // 7, torch.arange(49) % 7
    base = tf.filter_pixels(img, ys, xs, theta, cfg, backend=backend)
    changed = theta.clone()
    changed[24] *= 5.0                 # pixel (3, 3)
    out = tf.filter_pixels(img, ys, xs, changed, cfg, backend=backend)
    diff = (out - base).abs().sum(1)
    assert diff[24] > 1e-6
    assert torch.all(diff[torch.arange(49) != 24] == 0)
    # a subset of pixels gives the same outputs as the full evaluation
    sub = torch.tensor([0, 24, 48, 5])
    np.testing.assert_allclose(tf.filter_pixels(img, ys[sub], xs[sub], theta[sub], cfg, backend=backend).numpy(),
                               base[sub].numpy(), rtol=1e-12)


@BACKENDS
def test_nlm_distance_hand_computed(backend):
    """Patch radius 0: d² = max(0, mean_c [(Δu)² − (V_i + min(V_i,V_j))]/(V_i+V_j))."""
    color = np.zeros((1, 2, 3), np.float32)
    color[0, 1] = [2.0, 0.0, 1.0]
    inp = constant_features(1, 2, color)
    cv = np.full((1, 2, 3), 0.5, np.float32)
    cv[0, 1] = [1.5, 0.5, 0.5]
    inp = replace(inp, color_var=cv)
    cfg = FilterConfig(radius=1, variant="nlm", nlm_patch_radius=0)
    img = tf.image_tensors(inp, torch.float64)
    d = tf.nlm_color_distance(img, torch.tensor([0]), torch.tensor([0]), cfg, backend=backend)[0]
    # offset (0, +1) is index 5 in the 3×3 row-major window
    r = (4 - (0.5 + 0.5)) / 2.0
    g = (0 - 1.0) / 1.0
    b = (1 - 1.0) / 1.0
    assert d[5].item() == pytest.approx(max(0.0, (r + g + b) / 3), rel=1e-9)
    assert d[4].item() == 0.0          # self distance: mean of −1 clamped at 0


# ---------------------------------------------------------------- gradients

@BACKENDS
@pytest.mark.parametrize("variant", ["bilateral", "nlm", "bilateral_color"])
def test_gradcheck(rng, variant, backend):
    inp = random_inputs(rng, 6, 7)
    cfg = FilterConfig(radius=2, variant=variant, nlm_patch_radius=1, color_coefficient=0.05)
    img = tf.image_tensors(inp, torch.float64)
    ys = torch.tensor([0, 2, 3, 5, 1])
    xs = torch.tensor([0, 3, 6, 2, 4])
    theta = (0.05 + torch.rand(5, cfg.num_theta, dtype=torch.float64,
                               generator=torch.Generator().manual_seed(1))).requires_grad_()
    assert torch.autograd.gradcheck(lambda t: tf.filter_pixels(img, ys, xs, t, cfg, backend=backend), (theta,),
                                    eps=1e-6, atol=1e-7)


@BACKENDS
def test_gradient_matches_autograd_of_direct_formula(rng, backend):
    """Custom backward equals autograd through a plain dense implementation (float64, r=2)."""
    inp = random_inputs(rng, 5, 5)
    cfg = FilterConfig(radius=2)
    img = tf.image_tensors(inp, torch.float64)
    theta = (0.1 + torch.rand(25, 6, dtype=torch.float64, generator=torch.Generator().manual_seed(2)))
    ys, xs = torch.arange(25) // 5, torch.arange(25) % 5
    t1 = theta.clone().requires_grad_()
    loss1 = (tf.filter_pixels(img, ys, xs, t1, cfg, backend=backend) ** 2).sum()
    loss1.backward()
    # dense: every pixel pair of the 5×5 image is within r=2 in both axes
    t2 = theta.clone().requires_grad_()
    c, v = img.color, img.color_var
    f, a = img.features, 1.0 / img.feature_var.clamp_min(1e-4)
    pos = torch.stack([ys, xs], 1).double()
    s2 = ((pos[:, None] - pos[None]) ** 2).sum(-1)
    groups = [slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12), slice(12, 13)]
    e = t2[:, :1] * s2
    for k, g in enumerate(groups):
        e = e + t2[:, k + 1:k + 2] * ((f[:, None, g] - f[None, :, g]) ** 2 * a[:, None, g]).sum(-1)
    e = e + cfg.color_coefficient * ((c[:, None] - c[None]) ** 2 / (1e-10 + v[:, None] + v[None])).sum(-1)
    w = torch.exp(-e)
    out2 = (w @ c) / w.sum(1, keepdim=True)
    (out2 ** 2).sum().backward()
    np.testing.assert_allclose(t1.grad.numpy(), t2.grad.numpy(), rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("variant", ["bilateral", "nlm", "bilateral_color"])
def test_backends_agree_forward_and_gradient(rng, variant):
    """numba and torch backends, float32, r=6 on random pixels: outputs and gradients."""
    inp = random_inputs(rng, 21, 17)
    cfg = FilterConfig(radius=6, variant=variant, nlm_patch_radius=2, color_coefficient=0.3)
    img = tf.image_tensors(inp, torch.float32)
    gen = torch.Generator().manual_seed(5)
    ys, xs = torch.randint(0, 21, (300,), generator=gen), torch.randint(0, 17, (300,), generator=gen)
    theta = 0.05 * torch.rand(300, cfg.num_theta, generator=gen)
    dist = {b: tf.nlm_color_distance(img, ys, xs, cfg, backend=b) for b in ("numba", "torch")} \
        if variant == "nlm" else {"numba": None, "torch": None}
    if variant == "nlm":
        np.testing.assert_allclose(dist["numba"].numpy(), dist["torch"].numpy(), rtol=1e-4, atol=1e-5)
    outs, grads = {}, {}
    weight = torch.rand(300, 3, generator=gen)
    for b in ("numba", "torch"):
        t = theta.clone().requires_grad_()
        outs[b] = tf.filter_pixels(img, ys, xs, t, cfg, color_dist=dist[b], backend=b)
        (outs[b] * weight).sum().backward()
        grads[b] = t.grad
    np.testing.assert_allclose(outs["numba"].detach().numpy(), outs["torch"].detach().numpy(), rtol=1e-4, atol=1e-6)
    g_n, g_t = grads["numba"].numpy(), grads["torch"].numpy()
    np.testing.assert_allclose(g_n, g_t, rtol=1e-3, atol=1e-4 * np.abs(g_t).max())
    assert np.abs(g_t).max() > 0


@pytest.mark.parametrize("variant", ["bilateral", "nlm", "bilateral_color"])
@pytest.mark.parametrize("threads", [1, 2])
def test_filter_pixels_batch_is_filter_pixels_per_image(rng, variant, threads):
    """One batched call over three images (one of them twice, sizes differing) gives each image's own
    filter_pixels outputs and θ gradients bit for bit, on 1 or 2 threads; the torch backend too."""
    cfg = FilterConfig(radius=5, variant=variant, nlm_patch_radius=2, color_coefficient=0.3)
    imgs = [tf.image_tensors(random_inputs(rng, h, w), torch.float32) for h, w in ((13, 17), (9, 70), (16, 16))]
    imgs.append(imgs[0])
    gen = torch.Generator().manual_seed(3)
    yss = [torch.randint(0, im.height, (n,), generator=gen) for im, n in zip(imgs, (40, 7, 64, 25))]
    xss = [torch.randint(0, im.width, (y.shape[0],), generator=gen) for im, y in zip(imgs, yss)]
    thetas = [0.05 * torch.rand(y.shape[0], cfg.num_theta, generator=gen) for y in yss]
    weights = [torch.rand(y.shape[0], 3, generator=gen) for y in yss]
    try:
        _parallel.set_num_threads(threads)
        for backend in ("numba", "torch"):
            alone, alone_grads = [], []
            for im, ys, xs, th, wt in zip(imgs, yss, xss, thetas, weights):
                t = th.clone().requires_grad_()
                out = tf.filter_pixels(im, ys, xs, t, cfg, backend=backend)
                (out * wt).sum().backward()
                alone.append(out.detach())
                alone_grads.append(t.grad)
            ts = [th.clone().requires_grad_() for th in thetas]
            outs = tf.filter_pixels_batch(imgs, yss, xss, ts, cfg, backend=backend)
            sum((o * wt).sum() for o, wt in zip(outs, weights)).backward()
            for a, o, ga, t in zip(alone, outs, alone_grads, ts):
                assert torch.equal(a, o.detach()) and torch.equal(ga, t.grad)
            assert max(float(g.abs().max()) for g in alone_grads) > 0
    finally:
        _parallel.set_num_threads(None)
    with pytest.raises(ValueError, match="one ys, xs, theta"):
        tf.filter_pixels_batch(imgs, yss[:2], xss, thetas, cfg)
    assert tf.filter_pixels_batch([], [], [], [], cfg) == []


# shapes that reach every branch of the numba kernels' packed image: the centre in the last (double-width)
# block (W − 1 + r >= 64·blocks), two 64-lane chunks per window row (2r + 1 > 64), rows cut at the top/bottom
PACKED_SHAPES = [(9, 70, 6), (7, 64, 3), (11, 150, 33)]


def _edge_pixels(h: int, w: int, n: int, gen) -> tuple:
    """n random pixels plus the four corners and the right and left columns of rows 0 and h // 2."""
    ys = torch.randint(0, h, (n,), generator=gen)
    xs = torch.randint(0, w, (n,), generator=gen)
    ey = torch.tensor([0, 0, h - 1, h - 1, h // 2, h // 2, 0, h // 2])
    ex = torch.tensor([0, w - 1, 0, w - 1, w - 1, 0, w - 2, w - 3])
    return torch.cat([ys, ey]), torch.cat([xs, ex])


@pytest.mark.parametrize("variant", ["bilateral", "nlm", "bilateral_color"])
@pytest.mark.parametrize("h,w,radius", PACKED_SHAPES)
def test_moment_backward_matches_torch_float32(rng, variant, h, w, radius):
    """numba's one-pass forward + moment backward (float32) against the torch backend's recomputing backward
    in float64: outputs and θ gradients within 1e-4 relative, on wide images and at the image borders."""
    inp = random_inputs(rng, h, w)
    cfg = FilterConfig(radius=radius, variant=variant, nlm_patch_radius=1, color_coefficient=0.3)
    gen = torch.Generator().manual_seed(7)
    ys, xs = _edge_pixels(h, w, 120, gen)
    n = ys.shape[0]
    theta = 0.02 * torch.rand(n, cfg.num_theta, generator=gen)
    theta[:, 1:6] *= 0.1  # weak feature terms: far neighbours keep a weight
    weight = torch.rand(n, 3, generator=gen) - 0.5
    res = {}
    for b, dt in (("numba", torch.float32), ("torch", torch.float64)):
        img = tf.image_tensors(inp, dt)
        dist = tf.nlm_color_distance(img, ys, xs, cfg, backend="torch") if variant == "nlm" else None
        t = theta.to(dt).clone().requires_grad_()
        out = tf.filter_pixels(img, ys, xs, t, cfg, color_dist=dist, backend=b)
        (out * weight.to(dt)).sum().backward()
        res[b] = out.detach().double().numpy(), t.grad.double().numpy()
    (o32, g32), (o64, g64) = res["numba"], res["torch"]
    assert np.isfinite(o32).all() and np.isfinite(g32).all()
    np.testing.assert_allclose(o32, o64, rtol=1e-4, atol=1e-6)
    # per pixel and θ: relative to that pixel's largest |∂L/∂θ_k| (the gradients of one pixel
    # differ by orders of magnitude between θ_0, which multiplies squared pixel distances, and the rest)
    err = np.abs(g32 - g64) / (np.abs(g64).max(1, keepdims=True) + 1e-9)
    assert err.max() < 1e-4, (err.max(), np.unravel_index(err.argmax(), err.shape))
    assert np.abs(g64).max() > 1e-3


@pytest.mark.parametrize("variant", ["bilateral", "nlm", "bilateral_color"])
def test_gradcheck_float64_packed_shapes(rng, variant):
    """float64 gradcheck of the numba backend with two chunks per window row, at both image borders."""
    h, w, radius = 5, 70, 33
    inp = random_inputs(rng, h, w)
    cfg = FilterConfig(radius=radius, variant=variant, nlm_patch_radius=1, color_coefficient=0.05)
    img = tf.image_tensors(inp, torch.float64)
    ys = torch.tensor([0, 2, 4, 1, 3, 2])
    xs = torch.tensor([0, 69, 35, 66, 5, 40])
    theta = (0.01 + 0.05 * torch.rand(6, cfg.num_theta, dtype=torch.float64,
                                      generator=torch.Generator().manual_seed(4))).requires_grad_()
    assert torch.autograd.gradcheck(lambda t: tf.filter_pixels(img, ys, xs, t, cfg), (theta,), eps=1e-6, atol=1e-7)


def test_numba_forward_without_gradient_is_the_same(rng):
    """The forward without moments (no_grad, or θ not requiring a gradient) gives the same output."""
    inp = random_inputs(rng, 9, 70)
    cfg = FilterConfig(radius=6, variant="bilateral_color", color_coefficient=0.3)
    img = tf.image_tensors(inp, torch.float32)
    gen = torch.Generator().manual_seed(8)
    ys, xs = _edge_pixels(9, 70, 50, gen)
    theta = 0.05 * torch.rand(ys.shape[0], cfg.num_theta, generator=gen)
    with_grad = tf.filter_pixels(img, ys, xs, theta.clone().requires_grad_(), cfg)
    with torch.no_grad():
        plain = tf.filter_pixels(img, ys, xs, theta, cfg)
    np.testing.assert_allclose(with_grad.detach().numpy(), plain.numpy(), rtol=1e-6, atol=1e-7)
    assert not plain.requires_grad


def test_bad_theta_shape_raises(rng):
    inp = random_inputs(rng, 4, 4)
    img = tf.image_tensors(inp, torch.float32)
    with pytest.raises(ValueError, match="theta has shape"):
        tf.filter_pixels(img, torch.tensor([0]), torch.tensor([0]), torch.zeros(1, 7), FilterConfig())
    with pytest.raises(ValueError, match="outside"):
        tf.filter_pixels(img, torch.tensor([4]), torch.tensor([0]), torch.zeros(1, 6), FilterConfig())


def test_config_validation():
    assert FilterConfig().num_theta == 6
    assert FilterConfig(variant="nlm").num_theta == 7
    with pytest.raises(ValueError):
        FilterConfig(variant="box")
    with pytest.raises(ValueError):
        FilterConfig(radius=-1)


# ---------------------------------------------------------------- numba implementation

fast = pytest.importorskip("lbf.filter.fast")


def test_fast_exp_accuracy():
    e = np.linspace(-5.0, 30.0, 20001).astype(np.float32)
    approx = fast.exp_neg_array(e).astype(np.float64)
    exact = np.exp(-e.astype(np.float64))
    assert np.max(np.abs(approx / exact - 1)) < 3e-6


@pytest.mark.parametrize("variant", ["bilateral", "nlm", "bilateral_color"])
@pytest.mark.parametrize("tile", [(8, 16), (64, 64)])
def test_fast_matches_torch(rng, variant, tile):
    inp = random_inputs(rng, 19, 23)
    cfg = FilterConfig(radius=4, variant=variant, nlm_patch_radius=2, color_coefficient=0.2)
    theta = (0.05 * rng.random((19, 23, cfg.num_theta))).astype(np.float32)
    theta[:3, :3, 0] = 5.0            # strong spatial term: exercises the cutoff and the offset skip
    got = fast.apply_filter(inp, theta, cfg, tile=tile)
    want = torch_at(inp, theta, cfg)
    assert got.dtype == np.float32 and got.shape == (19, 23, 3)
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-6)
    # the filter actually filters: far from the input
    assert np.abs(got - inp.color).mean() > 0.05


def test_fast_box_mean_and_constant(rng):
    inp = random_inputs(rng, 6, 9)
    cfg = FilterConfig(radius=1, color_coefficient=0.0)
    out = fast.apply_filter(inp, np.zeros((6, 9, 6), np.float32), cfg)
    c = inp.color.astype(np.float64)
    np.testing.assert_allclose(out[2, 4], c[1:4, 3:6].reshape(-1, 3).mean(0), rtol=1e-5)
    np.testing.assert_allclose(out[0, 0], c[0:2, 0:2].reshape(-1, 3).mean(0), rtol=1e-5)
    const = replace(inp, color=np.full_like(inp.color, 2.5))
    out = fast.apply_filter(const, rng.random((6, 9, 7)).astype(np.float32), FilterConfig(radius=2, variant="nlm"))
    np.testing.assert_allclose(out, 2.5, rtol=1e-5)


def test_fast_rejects_bad_theta(rng):
    inp = random_inputs(rng, 4, 4)
    with pytest.raises(ValueError, match="theta has shape"):
        fast.apply_filter(inp, np.zeros((4, 4, 6), np.float32), FilterConfig(variant="nlm"))
    bad = np.zeros((4, 4, 6), np.float32)
    bad[0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        fast.apply_filter(inp, bad, FilterConfig())
    bad[0, 0, 0] = -0.1
    with pytest.raises(ValueError, match="negative"):
        fast.apply_filter(inp, bad, FilterConfig())


def test_pairs_count():
    # 3x3 image, r=1: per axis 2+3+2 = 7 neighbours → 49 pairs
    assert fast.pairs(3, 3, 1) == 49
    assert fast.pairs(1280, 720, 27) < 1280 * 720 * 55 * 55


# ---------------------------------------------------------------- per-pixel colour weight ("bilateral_color")

@BACKENDS
def test_color_weight_scales_lambda_per_pixel(rng, backend):
    """θ_colour multiplies λ at its own centre pixel: with θ_colour = 1 the output is the bilateral
    filter's, with θ_colour = 3 (or 0) it is the bilateral filter with λ·3 (or λ = 0), pixel by pixel."""
    from lbf.filter import fast

    inp = random_inputs(rng, 7, 8)
    base = FilterConfig(radius=2, color_coefficient=0.4)
    cc = replace(base, variant="bilateral_color")
    assert cc.num_theta == 7 and cc.theta_names[-1] == "color_weight"
    th6 = (0.05 + 0.1 * rng.random((7, 8, 6))).astype(np.float32)
    weight = np.where(rng.random((7, 8)) < 0.5, 3.0, 0.0).astype(np.float32)
    weight[0, :] = 1.0
    th7 = np.concatenate([th6, weight[..., None]], -1)
    got = torch_at(inp, th7, cc, backend=backend)
    for lam_factor in (0.0, 1.0, 3.0):
        want = torch_at(inp, th6, replace(base, color_coefficient=0.4 * lam_factor), backend=backend)
        m = weight == lam_factor
        np.testing.assert_allclose(got[m], want[m], rtol=1e-6, atol=1e-7)
    # the inference filter agrees with the training filter (float32 against float64, fast exp)
    np.testing.assert_allclose(fast.apply_filter(inp, th7, cc), got, rtol=1e-4, atol=1e-6)
    # and the colour weight matters here
    assert np.abs(got - torch_at(inp, th6, base, backend=backend)).max() > 1e-3


def test_color_weight_gradient_is_colour_distance_term(rng):
    """∂ĉ_i/∂θ_colour = −Σ_j (w_ij/W_i)·λD_c(i,j)·(c̄_j − ĉ_i): numba backward against central differences."""
    inp = random_inputs(rng, 6, 6)
    cfg = FilterConfig(radius=2, variant="bilateral_color", color_coefficient=0.3)
    img = tf.image_tensors(inp, torch.float64)
    ys, xs = torch.tensor([1, 4, 0]), torch.tensor([2, 3, 5])
    theta = 0.05 + 0.2 * torch.rand(3, 7, dtype=torch.float64, generator=torch.Generator().manual_seed(3))
    theta[:, 1:6] = 1e-4  # weak feature terms: many neighbours keep a weight
    theta[:, 6] = torch.tensor([0.5, 1.0, 2.0], dtype=torch.float64)
    g = torch.tensor([[1.0, -0.5, 0.25]], dtype=torch.float64)
    t = theta.clone().requires_grad_()
    (tf.filter_pixels(img, ys, xs, t, cfg) * g).sum().backward()
    h = 1e-6
    for n in range(3):
        tp, tm = theta.clone(), theta.clone()
        tp[n, 6] += h
        tm[n, 6] -= h
        fd = ((tf.filter_pixels(img, ys, xs, tp, cfg) - tf.filter_pixels(img, ys, xs, tm, cfg)) * g).sum() / (2 * h)
        assert abs(float(t.grad[n, 6]) - float(fd)) < 1e-7 + 1e-6 * abs(float(fd))
    assert float(t.grad[:, 6].abs().min()) > 1e-4


def _bilateral_with_lambda(inp, theta, cfg, lam, **kw):
    col, cvar, feat, coef, theta0 = fast.planar_inputs(inp, theta, cfg)
    return fast.bilateral(col, cvar, feat, coef, theta0, lam, cfg.radius, **kw)


@pytest.mark.parametrize("h, w, radius", [(15, 150, 6), (5, 140, 66)])
def test_fast_bilateral_per_pixel_lambda_matches_torch(rng, h, w, radius):
    """λ read at the centre pixel: each pixel equals torch run with that pixel's λ. Widths span several
    64-column chunks; r = 66 needs two blocks of horizontal offsets; every pixel of (5, 140) is near a border."""
    inp = random_inputs(rng, h, w)
    values = np.array([0.0, 0.1, 0.4], np.float32)
    lam = values[rng.integers(0, 3, (h, w))]
    cfg = FilterConfig(radius=radius)
    theta = (0.05 * rng.random((h, w, 6))).astype(np.float32)
    theta[:2, -3:, 0] = 5.0   # the spatial cutoff and the offset skip
    got = _bilateral_with_lambda(inp, theta, cfg, lam)
    want = np.empty_like(got)
    for v in values:
        ref = torch_at(inp, theta, replace(cfg, color_coefficient=float(v)))
        want[lam == v] = ref[lam == v]
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-6)
    # λ does something: a constant λ gives another result
    assert np.abs(got - _bilateral_with_lambda(inp, theta, cfg, np.full((h, w), 0.1, np.float32))).max() > 1e-3


def test_fast_exp2_accuracy():
    """The bilateral kernel's base-2 exponential 2^(−e) on the exponents it sees (0 .. cutoff·log2 e)."""
    e = np.linspace(0.0, 30.0 * np.log2(np.e), 20001).astype(np.float32)
    approx = fast.exp2_neg_array(e).astype(np.float64)
    exact = np.exp2(-e.astype(np.float64))
    assert np.max(np.abs(approx / exact - 1)) < 5e-7


@pytest.mark.parametrize("band_h", [1, 4, 7])
def test_fast_bilateral_bands_match_torch(rng, band_h):
    """Bands shorter than the radius: a row receives partial sums from up to radius / band_h + 1 bands above
    it; the result is still the filter (against torch), and the same bits on 1 or 2 threads."""
    h, w, r = 23, 70, 5
    inp = random_inputs(rng, h, w)
    cfg = FilterConfig(radius=r, color_coefficient=0.3)
    theta = (0.05 * rng.random((h, w, 6))).astype(np.float32)
    theta[-4:, :3, 0] = 5.0  # the cutoff and the offset skip in the last band
    lam = np.full((h, w), 0.3, np.float32)
    got = _bilateral_with_lambda(inp, theta, cfg, lam, band_h=band_h)
    np.testing.assert_allclose(got, torch_at(inp, theta, cfg), rtol=1e-4, atol=1e-6)
    try:
        for n in (1, 2):
            _parallel.set_num_threads(n)
            np.testing.assert_array_equal(_bilateral_with_lambda(inp, theta, cfg, lam, band_h=band_h), got)
    finally:
        _parallel.set_num_threads(None)


def test_fast_bilateral_independent_of_tiles_threads_and_aligned_crops(rng):
    """Same bits for any tile argument, 1 or 2 threads, and a crop starting at a multiple of 64 columns or
    rows (as lbf.inference.tiling cuts them) for the pixels whose window lies inside the crop."""
    h, w, r = 90, 200, 5
    inp = random_inputs(rng, h, w)
    cfg = FilterConfig(radius=r, color_coefficient=0.3)
    theta = (0.05 * rng.random((h, w, 6))).astype(np.float32)
    lam = (0.5 * rng.random((h, w))).astype(np.float32)
    full = _bilateral_with_lambda(inp, theta, cfg, lam)
    assert h > 2 * fast.BAND_H  # several bands
    for tile in [(8, 16), (3, 70), (64, 64)]:
        np.testing.assert_array_equal(_bilateral_with_lambda(inp, theta, cfg, lam, tile=tile), full)
    try:
        for n in (1, 2):
            _parallel.set_num_threads(n)
            np.testing.assert_array_equal(_bilateral_with_lambda(inp, theta, cfg, lam), full)
    finally:
        _parallel.set_num_threads(None)
    x0 = 64
    crop = _bilateral_with_lambda(inp.crop(0, h, x0, w), theta[:, x0:], cfg, lam[:, x0:])
    np.testing.assert_array_equal(crop[:, r:], full[:, x0 + r:])
    assert np.abs(crop[:, :r] - full[:, x0:x0 + r]).max() > 0  # the crop's own border pixels do differ
    y0 = 64
    crop = _bilateral_with_lambda(inp.crop(y0, h, 0, w), theta[y0:], cfg, lam[y0:])
    np.testing.assert_array_equal(crop[r:], full[y0 + r:])
    assert np.abs(crop[:r] - full[y0:y0 + r]).max() > 0
    # apply_filter is this filter with a constant λ
    np.testing.assert_array_equal(fast.apply_filter(inp, theta, cfg, tile=(8, 32)),
                                  _bilateral_with_lambda(inp, theta, cfg, np.full((h, w), 0.3, np.float32)))


@pytest.mark.parametrize("variant", ["bilateral", "bilateral_color"])
@pytest.mark.parametrize("distance", ["linear", "compressed", "compressed_local"])
def test_apply_filter_packs_like_the_planar_path(rng, variant, distance):
    """apply_filter packs the kernel's channels straight from the HWC inputs: the same bits as the planar
    inputs through fast.bilateral, for every colour distance and a per-pixel colour weight."""
    h, w = 21, 70
    inp = random_inputs(rng, h, w)
    cfg = FilterConfig(radius=5, variant=variant, color_distance=distance)
    theta = (0.05 + 0.5 * rng.random((h, w, cfg.num_theta))).astype(np.float32)
    col, cvar, feat, coef, theta0 = fast.planar_inputs(inp, theta, cfg)
    want = fast.bilateral(col, cvar, feat, coef, theta0, fast.color_coefficients(theta, cfg), cfg.radius,
                          color_distance=distance)
    np.testing.assert_array_equal(fast.apply_filter(inp, theta, cfg), want)


def test_feature_coefficients_are_the_numpy_formula(rng):
    """θ_group / max(floor, σ²) per channel, bit for bit as numpy computes it (maximum, 1/x, × θ of the
    channel's group), variances below the floor included; the packed channels are that × log2(e)."""
    from lbf.filter_inputs import group_slices

    h, w = 7, 19
    inp = random_inputs(rng, h, w)
    inp = replace(inp, feature_var=np.where(rng.random(inp.feature_var.shape) < 0.3, np.float32(1e-6),
                                            inp.feature_var).astype(np.float32))
    cfg = FilterConfig(radius=3)
    theta = (0.05 + rng.random((h, w, cfg.num_theta))).astype(np.float32)
    want = 1 / np.maximum(np.moveaxis(inp.feature_var, 2, 0), np.float32(cfg.feature_var_floor))
    for g, sl in enumerate(group_slices().values()):
        want[sl] *= theta[None, :, :, 1 + g]
    got = fast._feature_coefficients(inp, theta, cfg)
    np.testing.assert_array_equal(got, want)
    pk = fast._pack_inputs(inp, theta, fast.color_coefficients(theta, cfg), cfg)
    np.testing.assert_array_equal(pk[fast._K:fast._K + want.shape[0]], want * np.float32(1.4426950408889634))


def _nlm_planar(inp, theta, cfg, **kw):
    col, cvar, feat, coef, theta0 = fast.planar_inputs(inp, theta, cfg)
    return fast.nlm(col, cvar, feat, coef, theta0, theta[..., 6], cfg.radius, cfg.nlm_patch_radius, **kw)


@pytest.mark.parametrize("h, w, radius, patch_r, band_h", [(23, 70, 5, 3, 7), (19, 45, 4, 1, 1), (9, 300, 6, 2, 4),
                                                           (5, 140, 66, 3, 32)])
def test_fast_nlm_bands_match_torch(rng, h, w, radius, patch_r, band_h):
    """The banded nlm kernel against torch: bands shorter than the radius (partial sums from several bands
    above), the 7-tap and the generic patch sums, two 256-column superchunks (w = 300), r = 66 with two blocks
    of horizontal offsets, every pixel near a border in (5, 140); the same bits on 1 or 2 threads."""
    inp = random_inputs(rng, h, w)
    cfg = FilterConfig(radius=radius, variant="nlm", nlm_patch_radius=patch_r)
    theta = (0.05 * rng.random((h, w, 7))).astype(np.float32)
    theta[..., 6] = 0.2 + rng.random((h, w))
    theta[-3:, :3, 0] = 5.0  # the cutoff and the offset skip
    got = _nlm_planar(inp, theta, cfg, band_h=band_h)
    want = torch_at(inp, theta, cfg)
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-6)
    # θ_nlm matters: a 10x larger one changes the result
    th10 = theta.copy()
    th10[..., 6] *= 10
    assert np.abs(_nlm_planar(inp, th10, cfg, band_h=band_h) - got).max() > 1e-3
    try:
        for n in (1, 2):
            _parallel.set_num_threads(n)
            np.testing.assert_array_equal(_nlm_planar(inp, theta, cfg, band_h=band_h), got)
    finally:
        _parallel.set_num_threads(None)


def test_fast_nlm_aligned_crops_match_the_full_image(rng):
    """The nlm kernel: a crop starting at a multiple of 64 columns gives its inner pixels (window and patch
    inside the crop) the same bits, and so does any tile argument or thread count. A crop at a multiple of 64
    rows: the pixels below its first band and the r rows its pairs reach (a band's column sums start at its
    top row, so the first band's distances see the crop's clamped border; lbf.inference.method.pipeline_halo
    adds BAND_H rows for nlm)."""
    h, w, r = 160, 330, 4
    inp = random_inputs(rng, h, w)
    cfg = FilterConfig(radius=r, variant="nlm", nlm_patch_radius=3)
    theta = (0.05 * rng.random((h, w, 7))).astype(np.float32)
    theta[..., 6] = 0.5 + rng.random((h, w))
    full = fast.apply_filter(inp, theta, cfg)
    np.testing.assert_array_equal(fast.apply_filter(inp, theta, cfg, tile=(8, 16)), full)
    try:
        for n in (1, 2):
            _parallel.set_num_threads(n)
            np.testing.assert_array_equal(fast.apply_filter(inp, theta, cfg), full)
    finally:
        _parallel.set_num_threads(None)
    m = r + cfg.nlm_patch_radius
    for x0 in (64, 128):
        crop = fast.apply_filter(inp.crop(0, h, x0, w), theta[:, x0:], cfg)
        np.testing.assert_array_equal(crop[:, m:], full[:, x0 + m:])
        assert np.abs(crop[:, :m] - full[:, x0:x0 + m]).max() > 0
    y0 = 64
    crop = fast.apply_filter(inp.crop(y0, h, 64, w), theta[y0:, 64:], cfg)
    top = fast.BAND_H + r
    np.testing.assert_array_equal(crop[top:, m:], full[y0 + top:, 64 + m:])
    assert np.abs(crop[:m] - full[y0:y0 + m, 64:]).max() > 0


def test_fast_nlm_rejects_large_patch(rng):
    inp = random_inputs(rng, 6, 6)
    cfg = FilterConfig(radius=1, variant="nlm", nlm_patch_radius=fast.NLM_MAX_PATCH_RADIUS + 1)
    with pytest.raises(ValueError, match="nlm_patch_radius"):
        fast.apply_filter(inp, np.zeros((6, 6, 7), np.float32), cfg)


def _pair_rows(rng):
    """Random packed scratch rows of the bilateral kernel: A (stride CA) and a ring of three partner rows
    (stride CB), with positive coefficients, variances and factors, partner limits at the cutoff."""
    nch, ca, cb = fast._NCH, fast.CA, fast.CB
    ra = rng.random(nch * ca).astype(np.float32)
    ring = rng.random(3 * nch * cb).astype(np.float32)
    for buf, stride, rows in ((ra, ca, 1), (ring, cb, 3)):
        for r in range(rows):
            base = r * nch * stride
            for ch, scale in ((fast._T, 0.05), (fast._L, 2.0)):
                buf[base + ch * stride:base + ch * stride + stride] *= scale
            buf[base + fast._M * stride:base + (fast._M + 1) * stride] = fast._CUTOFF2
    return ra, ring


def test_two_row_pair_block_equals_two_one_row_passes(rng):
    """_pair_block2 (explicit vector code for two partner rows) against _pair_pass run once per row: the
    same weights and sums to float32 rounding, for A's sums (both rows) and each partner's."""
    from numba import njit

    nch, ca, cb = fast._NCH, fast.CA, fast.CB
    ra, ring = _pair_rows(rng)
    s2 = (np.float32(5.0), np.float32(10.0))
    rows = (0, 2)  # ring slots of the two partner rows (not adjacent: any two slots)
    kb = 7         # partner lanes start 7 columns into the scratch row (an unaligned dx)

    @njit
    def by_block(ra, ring, aa, abr):
        for j in range(0, ca, 16):
            fast._pair_block2(ra, aa, j, ring, abr,
                              (rows[0] * nch * cb + kb + j, rows[1] * nch * cb + kb + j,
                               rows[0] * 4 * cb + kb + j, rows[1] * 4 * cb + kb + j), s2)

    @njit
    def by_pass(ra, ring, aa, abr):
        for i in range(2):
            fast._pair_pass(ra, ring[rows[i] * nch * cb + kb:], aa, abr[rows[i] * 4 * cb + kb:], ca, s2[i])

    results = []
    for fn in (by_block, by_pass):
        aa = np.ones(4 * ca, np.float32)
        abr = np.ones(3 * 4 * cb, np.float32)
        fn(ra, ring, aa, abr)
        results.append((aa, abr))
    (aa1, abr1), (aa2, abr2) = results
    assert (aa1[:ca] > 1.0).all() and (abr1[kb:kb + ca] > 1.0).any()  # the pairs did add weight
    np.testing.assert_allclose(aa1, aa2, rtol=2e-6)
    np.testing.assert_allclose(abr1, abr2, rtol=2e-6)
    untouched = np.ones(4 * cb, np.float32)
    np.testing.assert_array_equal(abr1[4 * cb:8 * cb], untouched)  # slot 1 is no partner row
