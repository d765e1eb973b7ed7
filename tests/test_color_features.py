"""Colour-noise features (FeatureConfig.color_features, lbf.features.color): hand-computed values, the
42-feature pipeline through prepare_inputs and the checkpoint check (tiles, export, lbf denoise and training:
tests/test_context_features.py, for both kinds of extra inputs)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from lbf import channels as ch
from lbf.features import FeatureConfig, preprocess_halo, prepare_inputs, PREPROCESS_HALO
from lbf.features.color import COLOR_FEATURE_REACH, color_features
from lbf.synthetic import synthetic_buffers

from _feature_models import extra_input_checkpoint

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


def _color_checkpoint(radius: int = 5):
    return extra_input_checkpoint(radius, color_features=True)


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
