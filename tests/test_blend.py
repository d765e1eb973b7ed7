"""The noisy blend (FilterConfig.noisy_blend, lbf.filter.blend): α = 1 − exp(−β) by hand, the blended output
against the plain filter's by hand, both implementations equal, the gradient in β by finite differences, the
network's extra output and its starting value, an exported model through `lbf denoise`'s pipeline."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from lbf import channels as ch
from lbf.filter import blend as bl
from lbf.filter import fast
from lbf.filter.config import TYPICAL_THETA, FilterConfig
from lbf.filter_inputs import FilterInputs
from _gradcheck import assert_central_differences

BLENDED = FilterConfig(radius=3, variant="bilateral_color", color_guard_radius=2, color_distance="compressed",
                       albedo_demodulation=True, noisy_blend=True)


def _inputs(rng, h: int = 11, w: int = 13) -> FilterInputs:
    f32 = np.float32
    color = (0.2 + rng.random((h, w, 3))).astype(f32)
    color[5, 6] = 4.0  # a highlight, so the guard has something to guard
    features = (0.02 * rng.random((h, w, 13))).astype(f32)  # close enough for the neighbours to count
    return FilterInputs(color, (0.01 * rng.random((h, w, 3))).astype(f32), features,
                        (1e-3 + 1e-3 * rng.random((h, w, 13))).astype(f32), np.zeros((h, w, 36), f32), 8)


def _theta(rng, h: int = 11, w: int = 13) -> np.ndarray:
    theta = (0.05 + 0.1 * rng.random((h, w, 8))).astype(np.float32)
    theta[..., 6] = 0.5 + rng.random((h, w))
    theta[..., 7] = 3.0 * rng.random((h, w))  # α from 0 to 0.95
    return theta


def test_theta_names_and_weight_by_hand():
    assert BLENDED.theta_names == ch.THETA_NAMES + (ch.THETA_COLOR_WEIGHT, ch.THETA_NOISY_BLEND)
    assert BLENDED.num_theta == 8 and replace(BLENDED, noisy_blend=False).num_theta == 7
    assert FilterConfig(noisy_blend=True).num_theta == 7
    np.testing.assert_allclose(bl.blend_weight(np.array([0.0, np.log(2.0), np.log(4.0), 30.0])),
                               [0.0, 0.5, 0.75, 1.0], rtol=1e-6)
    # an untrained network's blend keeps more than 99 % of the filtered colour
    assert 0.99 < float(bl.blend_weight(np.float32(TYPICAL_THETA[ch.THETA_NOISY_BLEND]))) < 1.0
    with pytest.raises(ValueError, match="noisy_blend"):
        FilterConfig(noisy_blend=1)


def test_blended_output_by_hand(rng):
    """apply_filter with the blend = α·(the plain filter with the other seven θ) + (1 − α)·the noisy colour;
    β = 0 gives the noisy colour itself, a large β the plain filter."""
    inp, theta = _inputs(rng), _theta(rng)
    plain = replace(BLENDED, noisy_blend=False)
    filtered = fast.apply_filter(inp, theta[..., :7], plain)
    assert np.abs(filtered - inp.color).max() > 0.05  # the filter does average here, so the blend is seen
    alpha = 1.0 - np.exp(-theta[..., 7:8].astype(np.float64))
    want = alpha * filtered + (1.0 - alpha) * inp.color
    np.testing.assert_allclose(fast.apply_filter(inp, theta, BLENDED), want, rtol=2e-6, atol=1e-7)
    zero, big = theta.copy(), theta.copy()
    zero[..., 7], big[..., 7] = 0.0, 40.0
    np.testing.assert_array_equal(fast.apply_filter(inp, zero, BLENDED), inp.color)
    np.testing.assert_array_equal(fast.apply_filter(inp, big, BLENDED), filtered)
    with pytest.raises(ValueError, match="expected"):
        fast.apply_filter(inp, theta[..., :7], BLENDED)  # the blend's β is missing


torch = pytest.importorskip("torch")


def test_training_filter_equals_inference_filter(rng):
    from lbf.filter import torch_filter as tf

    inp, theta = _inputs(rng), _theta(rng)
    want = fast.apply_filter(inp, theta, BLENDED)
    for backend in ("numba", "torch"):
        np.testing.assert_allclose(tf.filter_image(inp, theta, BLENDED, torch.float64, backend=backend), want,
                                   rtol=1e-4, atol=1e-7)


def test_gradient_in_beta_by_finite_differences(rng):
    """d out / d β = exp(−β)·(f − c̄): central differences of the training filter in float64 agree, and the
    other θ still get a gradient through α·f."""
    from lbf.filter import torch_filter as tf

    inp, theta = _inputs(rng), _theta(rng)
    img = tf.image_tensors(inp, torch.float64, BLENDED)
    ys, xs = torch.tensor([2, 5, 8]), torch.tensor([3, 7, 10])
    weights = torch.tensor([[1.0, -2.0, 0.5]], dtype=torch.float64)
    grad = assert_central_differences(lambda t: (tf.filter_pixels(img, ys, xs, t, BLENDED) * weights).sum(1),
                                      torch.from_numpy(theta[ys, xs].astype(np.float64)), (0, 3, 7))
    assert grad[:, 7].abs().min() > 0


def test_network_has_the_extra_output_and_starts_near_the_plain_filter():
    from lbf.model import LBFNet

    net = LBFNet(n_outputs=8, extra_theta=(ch.THETA_COLOR_WEIGHT, ch.THETA_NOISY_BLEND),
                 theta_floor=[0.0] * 6 + [0.3, 0.0])
    with torch.no_grad():
        theta = net(torch.zeros(4, 36)).numpy()
    assert theta.shape == (4, 8)
    np.testing.assert_allclose(theta[:, 7], TYPICAL_THETA[ch.THETA_NOISY_BLEND], rtol=0.05)
    np.testing.assert_allclose(theta[:, 6], TYPICAL_THETA[ch.THETA_COLOR_WEIGHT], rtol=0.05)


def test_exported_model_drives_the_blend_in_lbf_denoise(tmp_path, tiny_buffers):
    """A checkpoint of a blending filter exports with its 8th output and config; LBFDenoiser then blends:
    its output equals the pipeline's with the network's θ by hand."""
    pytest.importorskip("onnx")
    from lbf.config import config_to_dict
    from lbf.export.onnx_export import export_checkpoint
    from lbf.features import prepare_inputs
    from lbf.features.spikes import remove_output_spikes
    from lbf.inference.method import LBFDenoiser
    from lbf.model import LBFNet

    cfg = replace(BLENDED, radius=5)
    torch.manual_seed(0)
    net = LBFNet(n_outputs=cfg.num_theta, extra_theta=cfg.theta_names[6:])
    with torch.no_grad():
        net.output.bias[7] = -1.0  # α ≈ 0.27: the blend is far from the plain filter
    ckpt = {**net.to_checkpoint(), "filter_config": config_to_dict(cfg),
            "feature_names": list(ch.SECONDARY_FEATURE_NAMES), "theta_names": list(cfg.theta_names),
            "train_config": {"variant": cfg.variant, "noisy_blend": True}}
    path = tmp_path / "blend.onnx"
    export_checkpoint(ckpt, path)
    den = LBFDenoiser(model=path, tile=0)
    assert den.config.noisy_blend and den.model.num_theta == 8
    buffers, _ = tiny_buffers
    got = den.denoise(buffers)
    inputs = prepare_inputs(buffers, den.feature_config)
    theta = den.theta_for(inputs)
    assert 0.2 < float(bl.blend_weight(theta[..., 7]).mean()) < 0.35
    want = remove_output_spikes(fast.apply_filter(inputs, theta, cfg), ddof=cfg.output_spike_ddof,
                                min_neighbours=cfg.output_spike_min_neighbours)
    np.testing.assert_array_equal(got, want)
    unblended = fast.apply_filter(inputs, theta[..., :7], replace(cfg, noisy_blend=False))
    assert np.abs(want - unblended).mean() > 0.1 * np.abs(unblended - inputs.color).mean()
