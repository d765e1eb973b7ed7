"""Context features (FeatureConfig.context_radius, lbf.features.context): the box mean by hand, the
72-input pipeline through prepare_inputs, tiles, export, lbf denoise and training."""
from __future__ import annotations

import numpy as np
import pytest

from lbf import channels as ch
from lbf.features import PREPROCESS_HALO, FeatureConfig, prepare_inputs, preprocess_halo
from lbf.features.color import COLOR_FEATURE_REACH
from lbf.features.context import replicated_box_mean, with_context
from lbf.synthetic import synthetic_buffers

from _feature_models import extra_input_checkpoint

CONTEXT = FeatureConfig(context_radius=2)


def test_names_config_and_halo():
    names = CONTEXT.feature_names
    assert len(names) == 72 and names[:36] == ch.SECONDARY_FEATURE_NAMES
    assert names[36:] == tuple(f"{n}.box5" for n in ch.SECONDARY_FEATURE_NAMES)
    both = FeatureConfig(color_features=True, context_radius=1).feature_names
    assert len(both) == 84 and both[42:] == tuple(f"{n}.box3" for n in both[:42])
    assert preprocess_halo(CONTEXT) == PREPROCESS_HALO + 2
    assert preprocess_halo(FeatureConfig(color_features=True, context_radius=3)) == \
        PREPROCESS_HALO + COLOR_FEATURE_REACH + 3
    for bad in (-1, 17, True, 1.5):
        with pytest.raises(ValueError, match="context_radius"):
            FeatureConfig(context_radius=bad)


def test_box_mean_by_hand():
    x = np.arange(12, dtype=np.float32).reshape(3, 4, 1)  # rows 0 1 2 3 / 4 5 6 7 / 8 9 10 11
    got = replicated_box_mean(x, 1)[..., 0]
    # corner (0, 0): rows {0, 0, 1} (edge row repeated) x columns {0, 0, 1}
    corner = (0 + 0 + 1 + 0 + 0 + 1 + 4 + 4 + 5) / 9
    assert got[0, 0] == pytest.approx(corner, rel=1e-6)
    assert got[1, 1] == pytest.approx(np.mean([0, 1, 2, 4, 5, 6, 8, 9, 10]), rel=1e-6)  # interior: plain mean
    assert got[2, 3] == pytest.approx((6 + 7 + 7 + 10 + 11 + 11 + 10 + 11 + 11) / 9, rel=1e-6)
    np.testing.assert_array_equal(replicated_box_mean(x, 0), x)
    assert with_context(x, 0) is x


def test_box_mean_matches_a_direct_window_sum(rng):
    x = rng.random((13, 17, 3), dtype=np.float32)
    r = 3
    p = np.pad(x.astype(np.float64), ((r, r), (r, r), (0, 0)), mode="edge")
    want = np.zeros_like(x, dtype=np.float64)
    for dy in range(2 * r + 1):
        for dx in range(2 * r + 1):
            want += p[dy:dy + 13, dx:dx + 17]
    np.testing.assert_allclose(replicated_box_mean(x, r), want / (2 * r + 1) ** 2, rtol=1e-5)
    assert replicated_box_mean(x, r).dtype == np.float32


@pytest.mark.parametrize("shape, r", [((13, 17, 3), 3), ((5, 4, 2), 8), ((1, 1, 1), 1)])
def test_box_mean_adds_in_the_documented_order(rng, shape, r):
    """Bit for bit the float32 sums of the docstring: the 2r+1 edge-replicated rows in order -r..r, then the
    columns of that in order, times 1/(2r+1)² (images smaller than the box included)."""
    x = (rng.random(shape, dtype=np.float32) * 10.0 ** rng.uniform(-6, 3, shape)).astype(np.float32)
    h, w = shape[:2]
    p = np.pad(x, ((r, r), (0, 0), (0, 0)), mode="edge")
    rows = p[0:h].copy()
    for dy in range(1, 2 * r + 1):
        rows += p[dy:dy + h]
    p = np.pad(rows, ((0, 0), (r, r), (0, 0)), mode="edge")
    want = p[:, 0:w].copy()
    for dx in range(1, 2 * r + 1):
        want += p[:, dx:dx + w]
    want *= np.float32(1.0 / (2 * r + 1) ** 2)
    np.testing.assert_array_equal(replicated_box_mean(x, r), want)


def test_prepare_inputs_appends_the_box_means():
    b = synthetic_buffers(40, 36, 8, seed=2)[0]
    base, ext = prepare_inputs(b), prepare_inputs(b, CONTEXT)
    assert ext.secondary.shape == (40, 36, 72) and np.isfinite(ext.secondary).all()
    np.testing.assert_array_equal(ext.secondary[..., :36], base.secondary)
    np.testing.assert_array_equal(ext.secondary[..., 36:], replicated_box_mean(base.secondary, 2))
    assert np.abs(ext.secondary[..., 36:] - base.secondary).max() > 0  # the box does average


@pytest.mark.parametrize("config", [CONTEXT, FeatureConfig(color_features=True),
                                    FeatureConfig(color_features=True, context_radius=2)])
def test_tiles_match_untiled(config):
    """A crop with preprocess_halo of context reproduces the whole image's extra features bit for bit."""
    halo = preprocess_halo(config)
    b = synthetic_buffers(64 + 2 * halo + 8, 90, 8, seed=6)[0]
    full = prepare_inputs(b, config)
    y0 = 64
    part = prepare_inputs(b.crop(y0, b.height, 0, b.width), config)
    np.testing.assert_array_equal(part.secondary[halo:], full.secondary[y0:][halo:])


@pytest.mark.parametrize("flags, extra_halo", [({"context_radius": 2}, 2), ({"color_features": True}, 10)])
def test_model_with_extra_inputs_exports_and_denoises_tiled(tmp_path, flags, extra_halo):
    """72 or 42 inputs through export and LBFDenoiser: the model carries the config and the feature names,
    tiles equal the whole image."""
    pytest.importorskip("onnx")
    import json

    from lbf.export.onnx_export import export_checkpoint
    from lbf.filter.fast import apply_filter
    from lbf.inference.method import LBFDenoiser, pipeline_halo, spikes_removed
    from lbf.inference.onnx_model import KEY_FEATURES

    config = FeatureConfig(**flags)
    ckpt, fcfg = extra_input_checkpoint(5, **flags)
    meta = export_checkpoint(ckpt, tmp_path / "m.onnx")
    assert json.loads(meta[KEY_FEATURES]) == list(config.feature_names)
    den = LBFDenoiser(model=tmp_path / "m.onnx", tile=0)
    assert den.feature_config == config
    assert den.halo == pipeline_halo(fcfg, config) == pipeline_halo(fcfg) + extra_halo
    b = synthetic_buffers(150, 140, 8, seed=3)[0]
    whole = den.denoise(b)
    inp = prepare_inputs(b, config)
    want = spikes_removed(apply_filter(inp, den.model.predict(inp.secondary), fcfg), fcfg, inp.features)
    np.testing.assert_array_equal(whole, want)
    np.testing.assert_array_equal(LBFDenoiser(model=tmp_path / "m.onnx", tile=64).denoise(b), whole)


@pytest.mark.parametrize("flags, n_inputs", [({"context_radius": 1}, 72), ({"color_features": True}, 42),
                                             ({"color_features": True, "context_radius": 1}, 84)])
def test_train_flags_train_the_extra_inputs(tmp_path, flags, n_inputs):
    """lbf train with colour and/or context features: the network's width and the checkpoint's record."""
    pytest.importorskip("torch")
    from lbf.synthetic import write_synthetic_dataset
    from lbf.train.checkpoint import load_checkpoint
    from lbf.train.config import TrainConfig
    from lbf.train.loop import train

    data = tmp_path / "data"
    write_synthetic_dataset(data, scenes=2, size=20, spp_levels=(4,))
    cfg = TrainConfig(data=str(data), out=str(tmp_path / "run"), spp=(4,), val_scenes=1, epochs=1,
                      steps_per_epoch=2, batch_pixels=64, images_per_batch=1, radius=3, seed=1, progress=False,
                      **flags)
    train(cfg, log=lambda s: None)
    ck = load_checkpoint(tmp_path / "run" / "checkpoints" / "last.pt")
    assert ck["init_kwargs"]["n_inputs"] == n_inputs
    assert tuple(ck["feature_names"]) == FeatureConfig(**flags).feature_names
    for k, v in flags.items():
        assert ck["feature_config"][k] == v
    assert np.isfinite(ck["metrics"]["val_relmse"])
