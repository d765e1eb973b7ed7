"""The "paper" preset (lbf.presets): every switched behaviour on tiny hand-computed inputs, the inference
(numba) and training (torch / numba) filters agreeing with it on, and the configs travelling with a model."""
from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest

from lbf import presets
from lbf.features.config import FeatureConfig
from lbf.filter.config import FilterConfig
from lbf.filter_inputs import FilterInputs

F32 = np.float32


def _inputs(color: np.ndarray, offset: np.ndarray | None = None) -> FilterInputs:
    """Constant features (so only the spatial and colour terms act), variance 0.5."""
    h, w = color.shape[:2]
    return FilterInputs(color.astype(F32), np.full((h, w, 3), 0.5, F32), np.zeros((h, w, 13), F32),
                        np.full((h, w, 13), 0.5, F32), np.zeros((h, w, 36), F32), 8,
                        None if offset is None else offset.astype(F32))


def _random_inputs(rng: np.random.Generator, h: int, w: int) -> FilterInputs:
    base = rng.random((h, w, 3))
    color = (base + 0.3 * rng.standard_normal((h, w, 3))).clip(0)
    yy, xx = np.mgrid[0:h, 0:w] / max(h, w)
    feats = np.stack([np.sin(3 * yy + k) * np.cos(2 * xx - k) for k in range(13)], -1)
    feats = feats + 0.02 * rng.standard_normal((h, w, 13))
    return FilterInputs(color.astype(F32), (0.01 + 0.05 * rng.random((h, w, 3))).astype(F32), feats.astype(F32),
                        (0.0005 + 0.002 * rng.random((h, w, 13))).astype(F32), rng.random((h, w, 36)).astype(F32),
                        8, rng.uniform(-0.5, 0.5, (h, w, 2)).astype(F32))


# ---------------------------------------------------------------- the preset itself

def test_paper_preset_sets_every_listed_difference():
    assert presets.feature_config("ours") == FeatureConfig()
    ours = FilterConfig(albedo_demodulation=True, variant="bilateral_color", color_guard_radius=6,
                        output_spike_space="demodulated")
    assert presets.filter_config("ours") == ours  # lbf train's recipe
    fc, gc = presets.feature_config("paper"), presets.filter_config("paper")
    assert (fc.color_spike_test, fc.spike_ddof, fc.mad, fc.prefilter_count_outside) == \
        ("variance", 1, "per_channel", True)
    assert (gc.output_spike_ddof, gc.output_spike_min_neighbours, gc.spatial, gc.color_coefficient) == \
        (1, 3, "mean_position", 0.01)
    assert gc.exponent_cutoff == 87.0
    assert presets.preset_of(fc, gc) == "paper"
    assert presets.preset_of(FeatureConfig(), ours) == "ours"
    assert presets.preset_of(FeatureConfig(), FilterConfig()) == "custom"  # a model trained before demodulation
    assert presets.preset_of(FeatureConfig(), FilterConfig(albedo_demodulation=True)) == "custom"  # before the guard
    assert presets.preset_of(FeatureConfig(), replace(ours, output_spike_space="output")) == "custom"
    assert gc.albedo_demodulation is False and (gc.variant, gc.color_guard_radius) == ("bilateral", 0)
    assert presets.preset_of(replace(fc, mad="group"), gc) == "custom"
    assert {r[1] for r in presets.differences("paper")} == {*presets.PAPER_FEATURES, *presets.PAPER_FILTER}
    with pytest.raises(ValueError, match="unknown preset"):
        presets.feature_config("authors")


def test_config_validation():
    with pytest.raises(ValueError, match="exponent_cutoff"):
        FilterConfig(exponent_cutoff=88.0)
    with pytest.raises(ValueError, match="mean_position"):
        FilterConfig(spatial="mean_position", variant="nlm")
    with pytest.raises(ValueError, match="output_spike_min_neighbours"):
        FilterConfig(output_spike_min_neighbours=1)
    with pytest.raises(ValueError, match="spike_ddof"):
        FeatureConfig(spike_ddof=2)
    with pytest.raises(ValueError, match="mad"):
        FeatureConfig(mad="median")


def test_train_config_preset_and_override(tmp_path):
    from lbf.train.cli import build_parser
    from lbf.config import config_from_args
    from lbf.train.config import TrainConfig, with_preset
    from lbf.train.loop import filter_config_of

    args = build_parser().parse_args(["--preset", "paper", "--mad", "group"])
    cfg = config_from_args(TrainConfig, args, with_preset(TrainConfig(), args.preset))
    assert cfg.preset == "paper" and cfg.mad == "group" and cfg.spike_ddof == 1
    assert filter_config_of(cfg) == presets.filter_config("paper")
    assert cfg.feature_config() == presets.feature_config("paper", mad="group")
    assert cfg.hidden == (10,) and TrainConfig().hidden == (20,)  # the paper's network, ours twice as wide
    # "ours" trains the learned colour weight with the compressed distance (--color-distance auto) on the
    # prefiltered guide (--color-guide), demodulated (its output spikes tested there too) and guarded
    assert filter_config_of(TrainConfig()) == FilterConfig(color_distance="compressed_prefiltered",
                                                           albedo_demodulation=True, variant="bilateral_color",
                                                           color_guard_radius=6, output_spike_space="demodulated")
    assert TrainConfig().feature_config() == FeatureConfig()
    assert with_preset(cfg, "ours") == replace(TrainConfig(), preset="ours")


# ---------------------------------------------------------------- 1. pre-filter spikes: n-1 std, variance only

def _window_case() -> np.ndarray:
    """(1, 3, 3): neighbours four 0 and four 2 (mean 1, population std 1, sample std sqrt(8/7) = 1.069),
    centre 3.05 (2.05 from the mean: above 2 population sigmas, below 2 sample sigmas = 2.138)."""
    a = np.array([[0, 2, 0], [2, 3.05, 2], [0, 2, 0]], F32)
    return a[None]


def test_window_spike_test_sample_std():
    from lbf.features.spikes import spike_mask_planar

    a = _window_case()
    assert spike_mask_planar(a, 1, 2.0)[1, 1]
    assert not spike_mask_planar(a, 1, 2.0, ddof=1)[1, 1]
    b = a.copy()
    b[0, 1, 1] = 3.2  # 2.2 from the mean: above both
    assert spike_mask_planar(b, 1, 2.0, ddof=1)[1, 1]


def test_prepare_inputs_variance_only_spike_rule():
    """'variance': the colour mean is left as rendered (a firefly the default removes stays), the variance of
    the firefly (a variance spike) is replaced by its 3x3 median."""
    from lbf import channels as ch
    from lbf.features import prepare_inputs
    from lbf.synthetic import synthetic_buffers

    b = synthetic_buffers(64, 64, 8, seed=4)[0]
    col = b[ch.COLOR]
    mean, var = col.mean.copy(), col.var.copy()
    mean[30, 30] = 500.0
    var[30, 30] = 1e4
    # the halves too, so that the robust variance sees the firefly
    h0, h1 = col.half0.copy(), col.half1.copy()
    h0[30, 30], h1[30, 30] = 900.0, 100.0
    feats = dict(b.features)
    feats[ch.COLOR] = replace(col, mean=mean, var=var, half0=h0, half1=h1)
    b = replace(b, features=feats)
    ours = prepare_inputs(b)
    paper = prepare_inputs(b, presets.feature_config("paper"))
    assert ours.color[30, 30, 0] < 50  # our colour-mean test removed it
    np.testing.assert_array_equal(paper.color, mean)  # the authors' rule keeps every mean
    from lbf.features.variance import robust_variance

    rv = robust_variance(feats[ch.COLOR])
    assert rv[30, 30].min() > 100 * rv[0:10, 0:10].max()  # a variance spike
    np.testing.assert_array_equal(paper.color_var[30, 30], np.median(rv[29:32, 29:32], axis=(0, 1)))


# ---------------------------------------------------------------- 2. MAD per channel, mirrored blocks

def test_mirror_index():
    from lbf.features.secondary import _mirror

    assert [_mirror(i, 5) for i in (-4, -3, -1, 0, 4, 5, 6, 8)] == [3, 2, 0, 0, 4, 4, 3, 1]
    assert [_mirror(i, 2) for i in (-4, -3, -2, -1, 2, 3, 4)] == [0, 1, 1, 0, 1, 0, 0]


def test_even_aligned_2x2_mean_hand_computed():
    from lbf.features.secondary import _avg2_even

    a = np.arange(9, dtype=F32).reshape(1, 3, 3)  # [[0 1 2] [3 4 5] [6 7 8]]
    out = np.empty_like(a)
    _avg2_even(0, 3, a, out)
    # blocks {0,1}x{0,1} -> 2, {0,1}x{2} -> 3.5, {2}x{0,1} -> 6.5, {2}x{2} -> 8
    np.testing.assert_array_equal(out[0], [[2, 2, 3.5], [2, 2, 3.5], [6.5, 6.5, 8]])


def _mad_reference(raw: np.ndarray, gstart: list[int]) -> np.ndarray:
    """The definition, written with numpy: mirrored (np.pad 'symmetric') 8x8 blocks, even 2x2 means, 3x3 max,
    channel means."""
    nc, h, w = raw.shape
    p = np.pad(raw.astype(np.float64), ((0, 0), (4, 4), (4, 4)), mode="symmetric")
    mad = np.empty((nc, h, w))
    for c in range(nc):
        for y in range(h):
            for x in range(w):
                blk = p[c, y:y + 8, x:x + 8]
                hh = 0.5 * (blk[0::2, 0::2] - blk[0::2, 1::2] - blk[1::2, 0::2] + blk[1::2, 1::2])
                mad[c, y, x] = np.median(np.abs(hh)) / 0.6745
    avg = np.empty_like(mad)
    for y in range(h):
        for x in range(w):
            avg[:, y, x] = mad[:, y - y % 2:y - y % 2 + 2, x - x % 2:x - x % 2 + 2].mean(axis=(1, 2))
    dil = np.empty_like(avg)
    for y in range(h):
        for x in range(w):
            dil[:, y, x] = avg[:, max(0, y - 1):y + 2, max(0, x - 1):x + 2].max(axis=(1, 2))
    return np.stack([dil[a:b].mean(0) for a, b in zip(gstart[:-1], gstart[1:])])


@pytest.mark.parametrize("h,w", [(9, 11), (3, 5), (16, 8)])
def test_mad_per_channel_matches_definition(rng, h, w):
    from lbf.features.secondary import mad_per_channel

    raw = rng.standard_normal((4, h, w)).astype(F32)
    got = mad_per_channel(raw, np.array([0, 3, 4]))
    np.testing.assert_allclose(got, _mad_reference(raw, [0, 3, 4]), rtol=2e-6, atol=1e-7)


def test_mad_mirrored_border_hand_computed():
    """A column ramp a[y, x] = x on an 8x8 image plus a checker on row 0: at pixel (0, 0) the mirrored block's
    rows are 3 2 1 0 0 1 2 3, so the row pair (-1, 0) -> (0, 0) holds the same row twice: HH = 0 there."""
    from lbf.features.secondary import _mad_mirrored

    a = np.zeros((1, 8, 8), F32)
    a[0, 0, :] = [1, -1, 1, -1, 1, -1, 1, -1]  # row 0 only: |HH| = 1 in cells whose row pair has row 0 once
    out = np.empty_like(a)
    _mad_mirrored(0, 8, a, out)
    # pixel (0, 0): row pairs (3,2) (1,0) (0,1) (2,3): two pairs hold row 0 once -> 8 cells |HH| = 1, 8 zero:
    # median = (0 + 1) / 2
    assert out[0, 0, 0] == pytest.approx(0.5 / 0.6745, rel=1e-6)
    # pixel (1, 0): rows -3..4 -> 2 1 0 0 1 2 3 4: pair (0, 0) cancels, (2, 1) and (1, 2), (3, 4) have no row 0
    assert out[0, 1, 0] == 0.0


# ---------------------------------------------------------------- 3. post-filter spikes: n-1 std, corners

def test_output_spikes_sample_std_hand_computed():
    from lbf.features.spikes import remove_output_spikes

    img = np.repeat(_window_case()[0][:, :, None], 3, axis=2)
    ours = remove_output_spikes(img)
    paper = remove_output_spikes(img, ddof=1, min_neighbours=3)
    assert ours[1, 1, 0] == 2.0  # flagged: its 3x3 median (0 0 0 0 2 2 2 2 3.05 -> 2)
    assert paper[1, 1, 0] == pytest.approx(3.05)  # within 2 sample sigmas: kept


def test_output_spikes_corners_hand_computed():
    """2x2 image: pixel (1, 1) = 9, the others 0. Its 3 neighbours are 0 (sigma 0): a spike, tested only
    when corners count; (0, 0)'s neighbours 0 0 9 (mean 3, population std 4.24) leave it alone."""
    from lbf.features.spikes import remove_output_spikes

    img = np.zeros((2, 2, 3), F32)
    img[1, 1] = 9.0
    np.testing.assert_array_equal(remove_output_spikes(img), img)
    out = remove_output_spikes(img, ddof=1, min_neighbours=3)
    np.testing.assert_array_equal(out, np.zeros_like(img))  # median of 0 0 0 9 (even count: (0 + 0) / 2)


# ---------------------------------------------------------------- 4. NL-means prefilter counts outside pixels

@pytest.mark.parametrize("count_outside", [False, True])
def test_prefilter_out_of_image_counting_hand_computed(count_outside):
    """1x2 image, one channel f = (0, 1), v = 0.5: the only pair is (0, +1); its pixel distance is
    1 / (1e-10 + 1) = 1 and only p = 0 is valid, so the patch mean D is 1 (ours) or 1/49, the weight
    box mean W = exp(-1) (ours) or exp(-1/49) / 25; f~_0 = W / (1 + W)."""
    from lbf.features.prefilter import nlm_prefilter

    m = np.array([[[0.0], [1.0]]], F32)
    v = np.full_like(m, 0.5)
    om, ov = nlm_prefilter(m, v, (1,), count_outside=count_outside)
    wgt = math.exp(-1 / 49) / 25 if count_outside else math.exp(-1)
    assert om[0, 0, 0] == pytest.approx(wgt / (1 + wgt), rel=1e-4)
    assert om[0, 1, 0] == pytest.approx(1 / (1 + wgt), rel=1e-4)
    assert ov[0, 0, 0] == pytest.approx(0.5, rel=1e-6)


# ---------------------------------------------------------------- 5./6. mean raster position, cutoff, lambda

IMPLS = ["fast", "numba", "torch"]


def _filter(impl: str, inputs: FilterInputs, theta: np.ndarray, cfg: FilterConfig) -> np.ndarray:
    if impl == "fast":
        from lbf.filter.fast import apply_filter

        return apply_filter(inputs, theta, cfg)
    torch = pytest.importorskip("torch")
    from lbf.filter.torch_filter import filter_image

    dtype = torch.float32 if impl == "numba" else torch.float64
    return filter_image(inputs, theta, cfg, dtype=dtype, backend="numba" if impl == "numba" else "torch")


@pytest.mark.parametrize("impl", IMPLS)
def test_mean_position_spatial_term_hand_computed(impl):
    """1x2 image, colour (0, 1), only θ0 = 1: pixel centres 1 apart give w = e^-1; mean positions
    x0 + 0.25 and x1 - 0.25 are 0.5 apart, w = e^-0.25; the output at pixel 0 is w / (1 + w)."""
    color = np.array([[[0, 0, 0], [1, 1, 1]]], F32)
    off = np.array([[[0.25, 0.1], [-0.25, 0.1]]], F32)  # equal y offsets: no vertical distance
    inp = _inputs(color, off)
    theta = np.zeros((1, 2, 6), F32)
    theta[..., 0] = 1.0
    for spatial, s2 in (("pixel", 1.0), ("mean_position", 0.25)):
        cfg = FilterConfig(radius=1, color_coefficient=0.0, spatial=spatial)
        out = _filter(impl, inp, theta, cfg)
        wgt = math.exp(-s2)
        assert out[0, 0, 0] == pytest.approx(wgt / (1 + wgt), rel=2e-5)
        assert out[0, 1, 1] == pytest.approx(1 / (1 + wgt), rel=2e-5)


@pytest.mark.parametrize("impl", IMPLS)
def test_mean_position_vertical_and_diagonal(impl):
    """2x2 image, colour 1 at (1, 1) only, θ0 = 1: at (0, 0) the three neighbours' squared distances of the
    mean positions are written out."""
    color = np.zeros((2, 2, 3), F32)
    color[1, 1] = 1.0
    off = np.zeros((2, 2, 2), F32)
    off[0, 0] = (0.2, -0.3)
    off[1, 1] = (-0.4, 0.1)
    off[0, 1] = (0.0, 0.5)
    inp = _inputs(color, off)
    theta = np.zeros((2, 2, 6), F32)
    theta[..., 0] = 1.0
    out = _filter(impl, inp, theta, FilterConfig(radius=1, color_coefficient=0.0, spatial="mean_position"))
    # p_j - p_i from (0, 0): to (0, 1): (1 - 0.2, 0.5 + 0.3); to (1, 0): (-0.2, 1 + 0.3); to (1, 1): (1 - 0.6, 1 + 0.4)
    w01, w10, w11 = math.exp(-(0.8 ** 2 + 0.8 ** 2)), math.exp(-(0.2 ** 2 + 1.3 ** 2)), math.exp(-(0.4 ** 2 + 1.4 ** 2))
    assert out[0, 0, 0] == pytest.approx(w11 / (1 + w01 + w10 + w11), rel=2e-5)


@pytest.mark.parametrize("impl", IMPLS)
def test_exponent_cutoff(impl):
    """θ0 = 1, neighbours at squared distance 1: cutoff 0.5 drops them (output = own colour), 87 keeps them."""
    color = np.array([[[0, 0, 0], [1, 1, 1]]], F32)
    inp = _inputs(color, np.zeros((1, 2, 2), F32))
    theta = np.zeros((1, 2, 6), F32)
    theta[..., 0] = 1.0
    for spatial in ("pixel", "mean_position"):
        cut = _filter(impl, inp, theta, FilterConfig(radius=1, color_coefficient=0.0, exponent_cutoff=0.5,
                                                     spatial=spatial))
        np.testing.assert_array_equal(cut, color)
        keep = _filter(impl, inp, theta, FilterConfig(radius=1, color_coefficient=0.0, exponent_cutoff=87.0,
                                                      spatial=spatial))
        assert keep[0, 0, 0] == pytest.approx(math.exp(-1) / (1 + math.exp(-1)), rel=2e-5)


def test_mean_position_needs_screen_offsets():
    inp = _inputs(np.zeros((2, 2, 3), F32))
    with pytest.raises(ValueError, match="screen_offset"):
        _filter("fast", inp, np.zeros((2, 2, 6), F32), FilterConfig(radius=1, spatial="mean_position"))


@pytest.mark.parametrize("variant", ["bilateral", "bilateral_color"])
@pytest.mark.parametrize("h,w,radius", [(9, 70, 6), (11, 150, 33), (13, 17, 4)])
def test_paper_filter_inference_and_training_agree(rng, variant, h, w, radius):
    """The paper preset's filter (mean positions, no cutoff, λ 0.01): inference kernel (fast, float32), numba
    training kernel (float32, with the moment backward) and torch (float64) agree; gradients too."""
    torch = pytest.importorskip("torch")
    from lbf.filter import torch_filter as tf
    from lbf.filter.fast import apply_filter

    inp = _random_inputs(rng, h, w)
    cfg = presets.filter_config("paper", radius=radius, variant=variant)
    theta = (0.02 * rng.random((h, w, cfg.num_theta))).astype(F32)
    theta[..., 1:6] *= 0.1
    if variant == "bilateral_color":
        theta[..., 6] = 1.0 + rng.random((h, w))
    got = apply_filter(inp, theta, cfg)
    want = tf.filter_image(inp, theta, cfg, dtype=torch.float64, backend="torch")
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-6)
    pix = tf.filter_image(inp, theta, replace(cfg, spatial="pixel"), dtype=torch.float64, backend="torch")
    assert np.abs(pix - want).max() > 1e-4  # the mean positions matter here
    gen = torch.Generator().manual_seed(3)
    ys, xs = torch.randint(0, h, (150,), generator=gen), torch.randint(0, w, (150,), generator=gen)
    weight = torch.rand(150, 3, generator=gen) - 0.5
    th = torch.from_numpy(theta[ys.numpy(), xs.numpy()])
    res = {}
    for b, dt in (("numba", torch.float32), ("torch", torch.float64)):
        img = tf.image_tensors(inp, dt)
        t = th.to(dt).clone().requires_grad_()
        out = tf.filter_pixels(img, ys, xs, t, cfg, backend=b)
        (out * weight.to(dt)).sum().backward()
        res[b] = out.detach().double().numpy(), t.grad.double().numpy()
    (o32, g32), (o64, g64) = res["numba"], res["torch"]
    np.testing.assert_allclose(o32, o64, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(o64, want[ys.numpy(), xs.numpy()], rtol=1e-5, atol=1e-7)
    err = np.abs(g32 - g64) / (np.abs(g64).max(1, keepdims=True) + 1e-9)
    assert err.max() < 1e-4
    assert np.abs(g64).max() > 1e-3


def test_paper_filter_gradcheck_float64(rng):
    torch = pytest.importorskip("torch")
    from lbf.filter import torch_filter as tf

    inp = _random_inputs(rng, 5, 70)
    cfg = presets.filter_config("paper", radius=33)
    img = tf.image_tensors(inp, torch.float64)
    ys, xs = torch.tensor([0, 2, 4, 1, 3, 2]), torch.tensor([0, 69, 35, 66, 5, 40])
    theta = (0.01 + 0.05 * torch.rand(6, 6, dtype=torch.float64,
                                      generator=torch.Generator().manual_seed(4))).requires_grad_()
    assert torch.autograd.gradcheck(lambda t: tf.filter_pixels(img, ys, xs, t, cfg), (theta,), eps=1e-6, atol=1e-7)


# ---------------------------------------------------------------- whole pipeline

def test_screen_offset_from_buffers():
    from lbf.features import screen_offset
    from lbf.synthetic import synthetic_buffers

    b = synthetic_buffers(12, 10, 8, seed=2)[0]
    off = screen_offset(b)
    from lbf import channels as ch

    pos = b[ch.SCREEN].mean.astype(np.float64)
    yy, xx = np.mgrid[0:12, 0:10]
    np.testing.assert_allclose(off, pos - np.stack([xx, yy], -1) - 0.5, atol=1e-5)
    assert np.abs(off).max() <= 0.5 and np.abs(off).max() > 0.05
    crop = screen_offset(b.crop(3, 9, 4, 10))
    np.testing.assert_array_equal(crop, off[3:9, 4:10])


def test_paper_pipeline_tiles_match_untiled():
    """prepare_inputs with the paper features on 64-aligned crops (what lbf denoise's tiles are) equals the
    whole image's result inside the crop, away from the crop's border."""
    from lbf.features import PREPROCESS_HALO, prepare_inputs
    from lbf.synthetic import synthetic_buffers

    b = synthetic_buffers(64 + 2 * PREPROCESS_HALO + 8, 96, 8, seed=6)[0]
    fc = presets.feature_config("paper")
    full = prepare_inputs(b, fc)
    y0 = 64
    part = prepare_inputs(b.crop(y0, b.height, 0, b.width), fc)
    inner = slice(PREPROCESS_HALO, None)
    for name in ("color", "color_var", "features", "feature_var", "secondary", "screen_offset"):
        np.testing.assert_array_equal(getattr(part, name)[inner], getattr(full, name)[y0:][inner], err_msg=name)


def test_paper_features_differ_from_ours():
    from lbf.features import prepare_inputs
    from lbf.synthetic import synthetic_buffers

    b = synthetic_buffers(40, 40, 4, seed=1)[0]
    ours, paper = prepare_inputs(b), prepare_inputs(b, presets.feature_config("paper"))
    assert not np.array_equal(ours.secondary[..., 0:5], paper.secondary[..., 0:5])  # MAD
    assert not np.array_equal(ours.features, paper.features)  # prefilter at the border


def test_model_carries_the_preset(tmp_path):
    """A checkpoint trained with the preset exports both configs into the ONNX metadata; LBFDenoiser then
    runs the paper pipeline (preprocessing, filter, post-filter) without flags."""
    torch = pytest.importorskip("torch")
    pytest.importorskip("onnx")
    import dataclasses

    from lbf.config import config_to_dict
    from lbf.export.onnx_export import export_checkpoint
    from lbf.features import prepare_inputs
    from lbf.features.spikes import remove_output_spikes
    from lbf.filter.fast import apply_filter
    from lbf.inference.method import LBFDenoiser
    from lbf.model import LBFNet
    from lbf.synthetic import synthetic_buffers
    from lbf.train.config import TrainConfig, with_preset
    from lbf.train.loop import filter_config_of

    tcfg = replace(with_preset(TrainConfig(), "paper"), radius=5)
    fcfg = filter_config_of(tcfg)
    net = LBFNet(n_inputs=36, hidden=(4,), n_outputs=fcfg.num_theta)
    from lbf import channels as ch

    ckpt = {**net.to_checkpoint(), "filter_config": dataclasses.asdict(fcfg),
            "feature_config": dataclasses.asdict(tcfg.feature_config()),
            "feature_names": list(ch.SECONDARY_FEATURE_NAMES), "theta_names": list(fcfg.theta_names),
            "train_config": config_to_dict(tcfg)}
    meta = export_checkpoint(ckpt, tmp_path / "m.onnx")
    assert json.loads(meta["lbf.feature_config"]) == dataclasses.asdict(presets.feature_config("paper"))
    den = LBFDenoiser(model=tmp_path / "m.onnx", tile=0)
    assert den.feature_config == presets.feature_config("paper") and den.config == fcfg
    assert "screen.mean" in den.reads
    b = synthetic_buffers(24, 20, 8, seed=3)[0]
    got = den.denoise(b)
    inp = prepare_inputs(b, presets.feature_config("paper"))
    want = remove_output_spikes(apply_filter(inp, den.model.predict(inp.secondary), fcfg), ddof=1, min_neighbours=3)
    np.testing.assert_array_equal(got, want)
