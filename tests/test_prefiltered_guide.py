"""The prefiltered colour guide (FilterConfig.color_distance "compressed_prefiltered", lbf.filter.config): the
guide by hand from the compressed colour and the features' prefilter, the filter compares it but averages the
noisy colour, both implementations and the training gradient agree, tiles equal the whole image."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from lbf.features.prefilter import PREFILTER_REACH, nlm_prefilter_planar
from lbf.filter import fast
from lbf.filter.config import GUIDE_CONSISTENCY, FilterConfig, distance_color, prefiltered_guide
from lbf.filter_inputs import FilterInputs
from _gradcheck import assert_central_differences

GUIDED = FilterConfig(radius=4, variant="bilateral_color", color_distance="compressed_prefiltered",
                      color_guard_radius=2, albedo_demodulation=True)


def _inputs(rng, h: int = 21, w: int = 23) -> FilterInputs:
    f32 = np.float32
    color = (0.3 + 0.2 * rng.random((h, w, 3))).astype(f32)
    color[:, w // 2:] *= 3.0  # a shading edge the features do not see
    color[10, 5] = 6.0        # and a firefly
    var = (0.02 * rng.random((h, w, 3))).astype(f32)
    features = (0.02 * rng.random((h, w, 13))).astype(f32)
    return FilterInputs(color, var, features, (1e-3 + 1e-3 * rng.random((h, w, 13))).astype(f32),
                        np.zeros((h, w, 36), f32), 4)


def test_guide_by_hand(rng):
    inp = _inputs(rng)
    col, var = np.moveaxis(inp.color, -1, 0), np.moveaxis(inp.color_var, -1, 0)
    u = col / (1 + col)
    uvar = var / (1 + col) ** 4
    pu, pv = nlm_prefilter_planar(u.astype(np.float32), uvar.astype(np.float32), np.array([0, 3]))
    w = np.exp(-((pu - u) ** 2).mean(0) / (GUIDE_CONSISTENCY * uvar.mean(0) + 1e-12))
    got_u, got_v = distance_color(col, var, "compressed_prefiltered")
    np.testing.assert_allclose(got_u, u + w * (pu - u), rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(got_v, uvar + w * (pv - uvar), rtol=1e-4, atol=1e-9)
    assert np.abs(got_u - u).max() > 1e-3  # the prefilter does change the compared colour
    # some pixels (the edge, the firefly's surroundings) were changed by more than their noise explains and keep
    # mostly their own u; others take mostly the prefiltered one
    assert w.min() < 0.5 < w.max()
    gu, gv = prefiltered_guide(u.astype(np.float64), uvar.astype(np.float64))
    assert gu.dtype == gv.dtype == np.float64  # the torch reference's float64 tensors stay float64
    with pytest.raises(ValueError, match="planar"):
        distance_color(inp.color[..., :2], inp.color_var[..., :2], "compressed_prefiltered")


def test_filter_compares_the_guide_and_averages_the_noisy_colour(rng):
    """apply_filter with the mode = the bilateral kernel on the packed channels with the guide in the compared
    colour and variance slots; it differs from the plain compressed distance's output."""
    inp, theta = _inputs(rng), (0.02 + 0.05 * rng.random((21, 23, 7))).astype(np.float32)
    plain = replace(GUIDED, color_guard_radius=0, albedo_demodulation=False)
    got = fast.apply_filter(inp, theta, plain)
    pk = fast._pack_inputs(inp, theta, fast.color_coefficients(theta, plain), replace(plain, color_distance="compressed"))
    gu, gv = distance_color(np.moveaxis(inp.color, -1, 0), np.moveaxis(inp.color_var, -1, 0), "compressed_prefiltered")
    pk[fast._D:fast._D + 3], pk[fast._V:fast._V + 3] = gu, gv
    np.testing.assert_array_equal(got, fast._run_bilateral(pk, plain.radius))
    assert np.abs(got - fast.apply_filter(inp, theta, replace(plain, color_distance="compressed"))).max() > 1e-3
    with pytest.raises(ValueError, match="nlm"):
        FilterConfig(variant="nlm", color_distance="compressed_prefiltered")


torch = pytest.importorskip("torch")


def test_training_filter_equals_inference_filter(rng):
    from lbf.filter import torch_filter as tf

    inp = _inputs(rng)
    theta = (0.02 + 0.05 * rng.random((21, 23, 7))).astype(np.float32)
    theta[..., 6] = 0.5 + rng.random((21, 23))
    want = fast.apply_filter(inp, theta, GUIDED)
    for backend in ("numba", "torch"):
        np.testing.assert_allclose(tf.filter_image(inp, theta, GUIDED, torch.float64, backend=backend), want,
                                   rtol=1e-4, atol=1e-6)
    img = tf.image_tensors(inp, torch.float64, GUIDED)
    ys, xs = torch.tensor([3, 10, 15]), torch.tensor([4, 11, 20])
    assert_central_differences(lambda t: tf.filter_pixels(img, ys, xs, t, GUIDED).sum(1),
                               torch.from_numpy(theta[ys, xs].astype(np.float64)), (0, 3, 6), rtol=1e-4, atol=1e-8)


def test_tiles_equal_the_whole_image_with_the_grown_halo(tmp_path, tiny_buffers):
    """pipeline_halo grows by the prefilter's reach for this mode, and a tiled LBF run is bit-identical."""
    pytest.importorskip("onnx")
    from lbf import channels as ch
    from lbf.config import config_to_dict
    from lbf.export.onnx_export import export_checkpoint
    from lbf.inference.method import LBFDenoiser, pipeline_halo
    from lbf.model import LBFNet

    cfg = replace(GUIDED, radius=5)
    assert pipeline_halo(cfg) == pipeline_halo(replace(cfg, color_distance="compressed")) + PREFILTER_REACH
    torch.manual_seed(0)
    net = LBFNet(n_outputs=cfg.num_theta, extra_theta=cfg.theta_names[6:])
    ckpt = {**net.to_checkpoint(), "filter_config": config_to_dict(cfg),
            "feature_names": list(ch.SECONDARY_FEATURE_NAMES), "theta_names": list(cfg.theta_names),
            "train_config": {"variant": cfg.variant, "color_distance": cfg.color_distance}}
    path = tmp_path / "guide.onnx"
    export_checkpoint(ckpt, path)
    buffers, _ = tiny_buffers
    whole = LBFDenoiser(model=path, tile=0).denoise(buffers)
    np.testing.assert_array_equal(LBFDenoiser(model=path, tile=16).denoise(buffers), whole)
