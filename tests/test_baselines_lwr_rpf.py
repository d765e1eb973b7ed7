"""Tests of the LWR and RPF baselines on tiny hand-made and synthetic inputs."""
from __future__ import annotations

import numpy as np
import pytest

from lbf import channels as ch
from lbf.buffers import BufferError, PixelBuffers, buffers_from_arrays
from lbf.methods import create_method
from lbf.stats import stats_from_samples


def make_buffers(color: np.ndarray, texture: np.ndarray | None = None, rand: np.ndarray | None = None,
                 world_z: np.ndarray | None = None) -> PixelBuffers:
    """PixelBuffers (with sample records) from per-sample colour (H, W, S, 3).

    Geometry is a flat plane facing the camera; ``texture`` (H, W, 3) is noise-free per pixel;
    ``rand`` (H, W, S, 5) are the random parameters (default: seeded uniform).
    """
    h, w, s, _ = color.shape
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    rep = lambda a: np.repeat(a[:, :, None], s, axis=2).astype(np.float32)  # noqa: E731
    z = np.ones_like(x) if world_z is None else world_z
    tex = np.full((h, w, 3), 0.5, np.float32) if texture is None else texture
    # screen jitter inside the pixel; the plane's world position follows it
    jit = np.random.default_rng(3).random((h, w, s, 2), dtype=np.float32)
    sx, sy = x[:, :, None] + jit[..., 0], y[:, :, None] + jit[..., 1]
    samples = {
        ch.SCREEN: np.stack([sx, sy], -1),
        ch.COLOR: color.astype(np.float32),
        ch.WORLD: np.stack([sx / w, sy / h, rep(z)], -1).astype(np.float32),
        ch.NORMAL: rep(np.broadcast_to(np.array([0.0, 0.0, 1.0], np.float32), (h, w, 3))),
        ch.TEXTURE1: rep(tex),
        ch.TEXTURE2: rep(np.full((h, w, 3), 0.5, np.float32)),
        ch.VISIBILITY: np.ones((h, w, s, 1), np.float32),
    }
    arrays = {f"{f}.{st}": v for f in ch.PRIMARY_FEATURES for st, v in stats_from_samples(samples[f]).items()}
    if rand is None:
        rand = np.random.default_rng(7).random((h, w, s, len(ch.SAMPLE_RANDOM_CHANNELS)), dtype=np.float32)
    records = np.concatenate([samples[f] for f in ch.PRIMARY_FEATURES] + [rand.astype(np.float32)], axis=-1)
    return buffers_from_arrays(arrays, s, {"renderer": "test"}, records)


def noisy_flat(rng: np.random.Generator, h: int = 32, w: int = 32, s: int = 8, level: float = 0.5,
               rel_noise: float = 0.5) -> np.ndarray:
    return level * (1.0 + rel_noise * rng.standard_normal((h, w, s, 3)))


def step_color(rng: np.random.Generator, h: int, w: int, s: int, lo: float, hi: float, noise: float) -> np.ndarray:
    x = np.arange(w)[None, :, None, None]
    base = np.where(x < w // 2, lo, hi) * np.ones((h, w, s, 3))
    return base + noise * rng.standard_normal((h, w, s, 3))


def edge_contrast(img: np.ndarray) -> float:
    """Mean colour step between the two columns beside the middle edge (rows away from borders)."""
    w = img.shape[1]
    return float(img[4:-4, w // 2].mean() - img[4:-4, w // 2 - 1].mean())


# ---------------------------------------------------------------- LWR

def test_lwr_registry_and_shape(tiny_buffers):
    bufs, ref = tiny_buffers
    m = create_method("lwr")
    assert m.name == "lwr" and m.needs_samples is False
    out = m.denoise(bufs)
    assert out.shape == (32, 32, 3) and out.dtype == np.float32
    assert (out >= 0).all()
    # the toy scene: LWR must beat the noisy input in MSE by a clear margin
    err_in = np.mean((bufs.color - ref.mean) ** 2)
    err_out = np.mean((out - ref.mean) ** 2)
    assert err_out < 0.5 * err_in


def test_lwr_flat_noise_reduced(rng):
    bufs = make_buffers(noisy_flat(rng))
    out = create_method("lwr").denoise(bufs)
    err_in = np.mean((bufs.color - 0.5) ** 2)
    err_out = np.mean((out - 0.5) ** 2)
    # a 19x19 window over a flat 32x32 image averages >= ~100 pixels: expect >= 20x lower MSE
    assert err_out < err_in / 20


def test_lwr_keeps_edge_seen_in_texture(rng):
    h = w = 32
    color = step_color(rng, h, w, 8, 0.4, 0.6, 0.3)
    tex = np.where(np.arange(w)[None, :, None] < w // 2, 0.2, 0.8) * np.ones((h, w, 3))
    with_edge = create_method("lwr").denoise(make_buffers(color, texture=tex.astype(np.float32)))
    without = create_method("lwr").denoise(make_buffers(color))
    # true step 0.2: kept (within 25%) when the texture shows the edge, blurred (< half) when not
    assert edge_contrast(with_edge) > 0.15
    assert edge_contrast(without) < 0.1


def test_lwr_converged_input_unchanged():
    h = w = 24
    y, x = np.mgrid[0:h, 0:w]
    img = np.stack([0.1 + x / w, 0.2 + 0.5 * ((x // 4 + y // 4) % 2), 0.3 + y / h], -1)
    color = np.repeat(img[:, :, None], 4, axis=2)  # identical samples: zero variance
    bufs = make_buffers(color)
    assert bufs[ch.COLOR].var.max() == 0
    out = create_method("lwr").denoise(bufs)
    np.testing.assert_allclose(out, bufs.color, atol=2e-3)


def test_lwr_bands_match_single_band(tiny_buffers):
    bufs, _ = tiny_buffers
    whole = create_method("lwr", band_rows=64).denoise(bufs)
    banded = create_method("lwr", band_rows=5).denoise(bufs)
    np.testing.assert_allclose(banded, whole, rtol=0, atol=1e-6)


def test_lwr_rejects_bad_params():
    with pytest.raises(ValueError):
        create_method("lwr", radius=0)


# ---------------------------------------------------------------- RPF

SMALL_BOXES = (15, 9, 5)  # tiny images: the port's 45/30 boxes would span the whole image


def test_rpf_registry_shape_and_missing_samples(tiny_buffers):
    bufs, ref = tiny_buffers
    m = create_method("rpf")
    assert m.name == "rpf" and m.needs_samples is True
    with pytest.raises(BufferError, match="per-sample records"):
        m.denoise(bufs)  # tiny_buffers has no sample records
    from lbf.synthetic import synthetic_buffers

    sb, ref = synthetic_buffers(24, 24, 8, seed=1, with_samples=True)
    out = m.denoise(sb)  # the published (port) boxes 45/30/15/5
    assert out.shape == (24, 24, 3) and out.dtype == np.float32
    assert np.isfinite(out).all() and (out >= 0).all()


def test_rpf_is_seeded(rng):
    bufs = make_buffers(noisy_flat(rng, 16, 16))
    a = create_method("rpf", boxes=SMALL_BOXES, seed=3).denoise(bufs)
    b = create_method("rpf", boxes=SMALL_BOXES, seed=3).denoise(bufs)
    c = create_method("rpf", boxes=SMALL_BOXES, seed=4).denoise(bufs)
    np.testing.assert_array_equal(a, b)
    assert np.abs(a - c).max() > 0


def test_rpf_flat_noise_reduced(rng):
    bufs = make_buffers(noisy_flat(rng, 24, 24))
    out = create_method("rpf", boxes=SMALL_BOXES).denoise(bufs)
    err_in = np.mean((bufs.color - 0.5) ** 2)
    err_out = np.mean((out - 0.5) ** 2)
    # noise not explained by position: colour term off, samples pooled over the boxes
    assert err_out < err_in / 10


def test_rpf_keeps_edge_seen_in_texture(rng):
    h = w = 24
    color = step_color(rng, h, w, 8, 0.4, 0.6, 0.3)
    tex = (np.where(np.arange(w)[None, :, None] < w // 2, 0.2, 0.8) * np.ones((h, w, 3))).astype(np.float32)
    with_edge = create_method("rpf", boxes=SMALL_BOXES).denoise(make_buffers(color, texture=tex))
    without = create_method("rpf", boxes=SMALL_BOXES).denoise(make_buffers(color))
    assert edge_contrast(with_edge) > 0.15  # true step 0.2
    assert edge_contrast(without) < 0.1


def test_rpf_converged_input_unchanged():
    h = w = 20
    y, x = np.mgrid[0:h, 0:w]
    check = ((x // 5 + y // 5) % 2).astype(np.float32)
    img = np.stack([0.2 + 0.6 * check, 0.5 - 0.3 * check, 0.1 + 0.2 * check], -1)
    color = np.repeat(img[:, :, None], 8, axis=2)  # identical samples; texture shows the pattern
    out = create_method("rpf", boxes=SMALL_BOXES).denoise(make_buffers(color, texture=img))
    np.testing.assert_allclose(out, img, atol=1e-5)


def test_rpf_dependency_on_random_parameters():
    """Colour driven by lens u (depth-of-field-like) -> W^r_c high, alpha 0; driven by x -> W^r_c low."""
    h = w = 24
    s = 8
    rand = np.random.default_rng(11).random((h, w, s, len(ch.SAMPLE_RANDOM_CHANNELS)), dtype=np.float32)
    lens_u = rand[..., ch.SAMPLE_RANDOM_CHANNELS.index("lens.U")]
    dof = np.repeat((0.2 + 0.6 * lens_u)[..., None], 3, axis=-1)
    x = np.arange(w, dtype=np.float32)[None, :, None, None]
    ramp = np.broadcast_to(0.2 + 0.6 * x / w, (h, w, s, 3)).copy()
    rpf = create_method("rpf", boxes=SMALL_BOXES)
    r_dof = rpf.denoise_with_diagnostics(make_buffers(dof, rand=rand))
    r_ramp = rpf.denoise_with_diagnostics(make_buffers(ramp, rand=rand))
    inner = (0, slice(4, -4), slice(4, -4))  # first iteration, away from the borders
    assert r_dof.wrc[inner].mean() > 0.8
    assert r_ramp.wrc[inner].mean() < 0.2
    assert r_dof.alpha[inner].max() == 0.0  # colour term off: it is noise of the random parameters
    assert r_ramp.alpha[inner].mean() > 0.3
    # the lens-driven colour is filtered towards its mean 0.5; the ramp keeps its gradient
    assert np.abs(r_dof.image[4:-4, 4:-4] - 0.5).mean() < 0.05
    np.testing.assert_allclose(r_ramp.image, ramp.mean(axis=2), atol=0.03)  # steps of 0.025 per pixel


def test_rpf_rejects_bad_params():
    with pytest.raises(ValueError):
        create_method("rpf", sample_fraction=0.0)
    with pytest.raises(ValueError):
        create_method("rpf", sigma2=-1.0)


def test_lwr_depth_proxy_keeps_depth_edge(rng):
    """Our buffers hold no camera depth: the world-position proxy must still separate a depth jump."""
    h = w = 32
    color = step_color(rng, h, w, 8, 0.4, 0.6, 0.3)
    z = np.where(np.arange(w)[None, :] < w // 2, 1.0, 2.0) * np.ones((h, w))
    out = create_method("lwr").denoise(make_buffers(color, world_z=z.astype(np.float32)))
    assert edge_contrast(out) > 0.15  # without the jump the same colour is blurred (< 0.1, test above)
