"""Colour-noise features (FeatureConfig.color_features, lbf.features.color): hand-computed values, the
42-feature pipeline through prepare_inputs, tiles, training, export and lbf denoise."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from lbf import channels as ch
from lbf.features import FeatureConfig, preprocess_halo, prepare_inputs, PREPROCESS_HALO
from lbf.features.color import COLOR_FEATURE_REACH, color_features
from lbf.synthetic import synthetic_buffers

COLOR = FeatureConfig(color_features=True)


def test_names_and_config():
    assert len(ch.COLOR_FEATURE_NAMES) == 6
    assert FeatureConfig().feature_names == ch.SECONDARY_FEATURE_NAMES
    assert COLOR.feature_names == ch.SECONDARY_FEATURE_NAMES + ch.COLOR_FEATURE_NAMES
    assert preprocess_halo(None) == preprocess_halo(FeatureConfig()) == PREPROCESS_HALO
    assert preprocess_halo(COLOR) == PREPROCESS_HALO + COLOR_FEATURE_REACH
    with pytest.raises(ValueError, match="color_features"):
        FeatureConfig(color_features=1)


def test_constant_colour_hand_computed():
    """Flat colour c with variance v everywhere: no local variation, the noise terms are closed forms."""
    c, v = 0.5, 0.02
    color = np.full((12, 13, 3), c, np.float32)
    var = np.full((12, 13, 3), v, np.float32)
    f = color_features(color, var).astype(np.float64)
    c64, v64 = float(np.float32(c)), float(np.float32(v))
    rel = math.log(v64 / (c64 * c64 + 0.01) + 1e-6)
    np.testing.assert_allclose(f[..., 0], rel, rtol=1e-6)
    np.testing.assert_allclose(f[..., 1], rel, rtol=1e-6)
    np.testing.assert_allclose(f[..., 2], math.log(1e-6), atol=1e-4)  # contrast 0 (up to float rounding)
    snr0 = math.log(1e-10 / (v64 + 1e-10))
    np.testing.assert_allclose(f[..., 3], snr0, atol=1e-3)
    np.testing.assert_allclose(f[..., 4], snr0, atol=1e-3)
    np.testing.assert_allclose(f[..., 5], math.log(1e-6), rtol=1e-6)  # no gradient


def test_channel_means_and_3x3_gradient_by_hand():
    """L and V are RGB means; a vertical step of height 1 in L gives (1 + 1 + 1)/9 = 1/3 horizontal
    difference at the two columns beside it: energy (1/3)^2 / 2."""
    h, w = 9, 10
    color = np.zeros((h, w, 3), np.float32)
    color[:, 5:, 0] = 3.0  # L = 1 right of the step
    var = np.zeros((h, w, 3), np.float32)
    var[..., 2] = 0.03  # V = 0.01 everywhere
    f = color_features(color, var).astype(np.float64)
    want_edge = math.log((1.0 / 3.0) ** 2 / 2.0 / (0.01 + 1e-10) + 1e-6)
    np.testing.assert_allclose(f[4, 4, 5], want_edge, rtol=1e-5)
    np.testing.assert_allclose(f[4, 5, 5], want_edge, rtol=1e-5)
    np.testing.assert_allclose(f[4, 1, 5], math.log(1e-6), rtol=1e-6)
    # pixel noise: V / (L^2 + eps) with L = 0 left, 1 right
    np.testing.assert_allclose(f[4, 0, 0], math.log(0.01 / 0.01 + 1e-6), atol=1e-6)
    np.testing.assert_allclose(f[4, 9, 0], math.log(0.01 / 1.01 + 1e-6), atol=1e-6)


def test_snr_separates_detail_from_noise(rng):
    """Pure noise of the stated variance: local variation over noise near log 1 = 0 (its 7x7 std is the noise);
    the same noise plus a strong step: clearly larger beside the step."""
    h, w = 40, 40
    sigma2 = 0.04
    noise = rng.normal(0.0, math.sqrt(sigma2), (h, w)).astype(np.float32)
    base = 1.0 + noise
    color = np.repeat(base[..., None], 3, axis=2)
    var = np.full((h, w, 3), sigma2, np.float32)
    flat = color_features(color, var)
    inner = (slice(10, 30), slice(10, 30))
    assert abs(float(np.median(flat[inner + (3,)]))) < 0.3
    assert abs(float(np.median(flat[inner + (4,)]))) < 0.15
    color[:, 20:] += 4.0
    step = color_features(color, var)
    assert float(step[20, 19, 3]) > float(np.median(flat[inner + (3,)])) + 3.0
    assert float(step[20, 19, 4]) > 2.0


def test_prepare_inputs_appends_after_the_36():
    b = synthetic_buffers(40, 36, 8, seed=2)[0]
    base, ext = prepare_inputs(b), prepare_inputs(b, COLOR)
    assert base.secondary.shape == (40, 36, 36) and ext.secondary.shape == (40, 36, 42)
    assert ext.secondary.dtype == np.float32 and np.isfinite(ext.secondary).all()
    np.testing.assert_array_equal(ext.secondary[..., :36], base.secondary)
    np.testing.assert_array_equal(ext.secondary[..., 36:], color_features(base.color, base.color_var))
    for name in ("color", "color_var", "features", "feature_var"):
        np.testing.assert_array_equal(getattr(ext, name), getattr(base, name))


def test_tiles_match_untiled():
    """A crop with preprocess_halo of context reproduces the whole image's colour features bit for bit."""
    halo = preprocess_halo(COLOR)
    b = synthetic_buffers(64 + 2 * halo + 8, 90, 8, seed=6)[0]
    full = prepare_inputs(b, COLOR)
    y0 = 64
    part = prepare_inputs(b.crop(y0, b.height, 0, b.width), COLOR)
    np.testing.assert_array_equal(part.secondary[halo:], full.secondary[y0:][halo:])


def _color_checkpoint(radius: int = 5):
    torch = pytest.importorskip("torch")
    from lbf.config import config_to_dict
    from lbf.model import LBFNet
    from lbf.train.config import TrainConfig
    from lbf.train.loop import filter_config_of

    tcfg = TrainConfig(radius=radius, color_features=True)
    fcfg = filter_config_of(tcfg)
    torch.manual_seed(0)
    net = LBFNet(n_inputs=42, hidden=(4,), n_outputs=fcfg.num_theta)
    with torch.no_grad():  # let the colour inputs move theta, so a dropped or shuffled feature shows
        net.hidden_layers[0].weight[:, 36:] += 0.5
    return {**net.to_checkpoint(), "filter_config": dataclasses.asdict(fcfg),
            "feature_config": dataclasses.asdict(tcfg.feature_config()),
            "feature_names": list(COLOR.feature_names), "theta_names": list(fcfg.theta_names),
            "train_config": config_to_dict(tcfg)}, fcfg


def test_model_with_colour_features_exports_and_denoises_tiled(tmp_path):
    """42 inputs through export and LBFDenoiser: the model carries the config, tiles equal the whole image."""
    pytest.importorskip("onnx")
    import json

    from lbf.export.onnx_export import export_checkpoint
    from lbf.features.spikes import remove_output_spikes
    from lbf.filter.fast import apply_filter
    from lbf.inference.method import LBFDenoiser, pipeline_halo

    ckpt, fcfg = _color_checkpoint()
    meta = export_checkpoint(ckpt, tmp_path / "m.onnx")
    from lbf.inference.onnx_model import KEY_FEATURES

    assert json.loads(meta[KEY_FEATURES]) == list(COLOR.feature_names)
    den = LBFDenoiser(model=tmp_path / "m.onnx", tile=0)
    assert den.feature_config == COLOR and den.halo == pipeline_halo(fcfg, COLOR) == pipeline_halo(fcfg) + 10
    b = synthetic_buffers(150, 140, 8, seed=3)[0]
    whole = den.denoise(b)
    inp = prepare_inputs(b, COLOR)
    want = remove_output_spikes(apply_filter(inp, den.model.predict(inp.secondary), fcfg))
    np.testing.assert_array_equal(whole, want)
    tiled = LBFDenoiser(model=tmp_path / "m.onnx", tile=64).denoise(b)
    np.testing.assert_array_equal(tiled, whole)


def test_feature_list_must_match_the_config(tmp_path):
    pytest.importorskip("onnx")
    from lbf.export.onnx_export import export_checkpoint
    from lbf.train.checkpoint import CheckpointError, validate_checkpoint

    ckpt, _ = _color_checkpoint()
    bad = {**ckpt, "feature_names": list(ch.SECONDARY_FEATURE_NAMES)}
    with pytest.raises(CheckpointError, match="different secondary-feature list"):
        validate_checkpoint(bad)
    with pytest.raises(CheckpointError, match="different secondary-feature list"):
        export_checkpoint(bad, tmp_path / "bad.onnx")
    assert not (tmp_path / "bad.onnx").exists()


def test_train_flag_trains_42_inputs(tmp_path):
    pytest.importorskip("torch")
    from lbf.synthetic import write_synthetic_dataset
    from lbf.train.checkpoint import load_checkpoint
    from lbf.train.config import TrainConfig
    from lbf.train.loop import train

    data = tmp_path / "data"
    write_synthetic_dataset(data, scenes=2, size=20, spp_levels=(4,))
    cfg = TrainConfig(data=str(data), out=str(tmp_path / "run"), spp=(4,), val_scenes=1, epochs=1,
                      steps_per_epoch=2, batch_pixels=64, images_per_batch=1, radius=3, seed=1, progress=False,
                      color_features=True)
    train(cfg, log=lambda s: None)
    ck = load_checkpoint(tmp_path / "run" / "checkpoints" / "last.pt")
    assert ck["init_kwargs"]["n_inputs"] == 42
    assert tuple(ck["feature_names"]) == COLOR.feature_names
    assert ck["feature_config"]["color_features"] is True
    assert np.isfinite(ck["metrics"]["val_relmse"])
