"""lbf.datagen.adaptive: continuing a render matches one render; budget exactness; estimator sanity."""
from __future__ import annotations

import numpy as np
import pytest

from lbf import channels as ch


@pytest.fixture
def mi(mitsuba_variant):
    import mitsuba

    import lbf.datagen.integrator  # noqa: F401  (registers lbf_features)

    return mitsuba


def _cornell(mi, size: int):
    d = mi.cornell_box()
    d["sensor"]["film"].update(width=size, height=size, rfilter={"type": "box"})
    return mi.load_dict(d)


def _block_z(mean_a, var_a, mean_b, var_b, block: int = 4) -> np.ndarray:
    """z-scores of block-mean differences (per channel); noise-free blocks left out."""
    h, w, c = mean_a.shape

    def blocks(x):
        return x[: h // block * block, : w // block * block].reshape(h // block, block, w // block, block, c)

    n = block * block
    d = blocks(mean_a).mean((1, 3)) - blocks(mean_b).mean((1, 3))
    v = (blocks(var_a).sum((1, 3)) + blocks(var_b).sum((1, 3))) / (n * n)
    keep = v > 1e-12
    return d[keep] / np.sqrt(v[keep])


def test_two_iterations_match_one_render(mi):
    from lbf.datagen.adaptive import ProgressiveRender
    from lbf.datagen.renderer import render_buffers

    scene = _cornell(mi, 32)
    one = render_buffers(scene, 16, seed=5)
    prog = ProgressiveRender(scene, seed=6, total_spp=16)
    prog.add(np.full((32, 32), 8))
    prog.add(np.full((32, 32), 8))
    two = prog.buffers()
    assert (two.spp_map == 16).all() and two.spp == 16
    z = _block_z(one.color, one[ch.COLOR].var, two.color, two[ch.COLOR].var)
    assert z.size > 100
    assert abs(z.mean()) < 4.0 / np.sqrt(z.size) * 3 and 0.6 < z.std() < 1.5
    # variances of the mean agree (same n): ratio of medians near 1 (means are firefly-dominated)
    ratio = np.median(two[ch.COLOR].var) / np.median(one[ch.COLOR].var)
    assert 0.85 < ratio < 1.18
    # half buffers each hold half of every pixel's samples: mean = (half0 + half1) / 2
    c = two[ch.COLOR]
    np.testing.assert_allclose((c.half0 + c.half1) / 2, c.mean, rtol=1e-5, atol=1e-6)


def test_non_uniform_counts_and_seeds_never_repeat(mi, monkeypatch):
    from lbf.datagen.adaptive import ProgressiveRender

    scene = _cornell(mi, 24)
    prog = ProgressiveRender(scene, seed=3, total_spp=8)
    seeds = []
    orig = prog.runner.trace_pixels

    def spy(pixels, counts, seed, *a):
        seeds.append(seed)
        return orig(pixels, counts, seed, *a)

    monkeypatch.setattr(prog.runner, "trace_pixels", spy)
    prog.add(np.full((24, 24), 4))
    more = np.zeros((24, 24), np.int64)
    more[:, :12] = 12
    prog.add(more)
    prog.add(more)
    b = prog.buffers()
    assert len(seeds) == 6 and len(set(seeds)) == 6
    assert (b.spp_map[:, :12] == 28).all() and (b.spp_map[:, 12:] == 4).all() and b.spp == 16
    # each side's variance of the mean matches a uniform render at that side's count
    from lbf.datagen.renderer import render_buffers

    var = b[ch.COLOR].var
    for n, side in ((28, np.s_[:, :12]), (4, np.s_[:, 12:])):
        u = render_buffers(scene, n, seed=40 + n)
        ratio = np.median(var[side]) / np.median(u[ch.COLOR].var[side])
        assert 0.8 < ratio < 1.25, (n, ratio)
        z = _block_z(b.color[side], var[side], u.color[side], u[ch.COLOR].var[side])
        assert abs(z.mean()) < 0.5 and z.std() < 1.5


@pytest.mark.parametrize("strategy", ["uniform", "threshold", "lbf"])
def test_render_adaptive_meets_the_budget_exactly(mi, strategy):
    from lbf.datagen.adaptive import render_adaptive

    scene = _cornell(mi, 24)
    res = render_adaptive(scene, 8, seed=1, strategy=strategy, initial_spp=4, iterations=2)
    m = res.buffers.spp_map
    assert m.sum() == 8 * 24 * 24 and res.buffers.spp == 8
    assert (m % 2 == 0).all() and m.min() >= 4 and m.max() <= 32
    assert len(res.maps) == 3
    if strategy == "uniform":
        assert (m == 8).all()


@pytest.mark.parametrize("clip", [0.5, None])
def test_clipped_lbf_allocation_meets_the_budget_exactly(mi, clip):
    from lbf.datagen.adaptive import render_adaptive

    scene = _cornell(mi, 24)
    res = render_adaptive(scene, 8, seed=1, strategy="lbf", initial_spp=4, iterations=2, clip_quantile=clip)
    m = res.buffers.spp_map
    assert m.sum() == 8 * 24 * 24 and (m % 2 == 0).all() and m.min() >= 4 and m.max() <= 32


def test_error_estimates_rank_the_true_error(mi):
    """Each estimator's map correlates (Spearman) with the true per-pixel error of its method."""
    from lbf.datagen.renderer import render_buffers, render_reference
    from lbf.methods import create_method
    from lbf.metrics import relmse_map
    from lbf.sampling import ThresholdSampler, smooth_error, spearman

    scene = _cornell(mi, 32)
    bufs = render_buffers(scene, 8, seed=11)
    ref = render_reference(scene, 1024, seed=12, progress=False).mean
    noisy_true = smooth_error(relmse_map(bufs.color, ref), 2)
    rho = {"threshold": spearman(smooth_error(ThresholdSampler().error_estimate(bufs), 2), noisy_true)}
    for name in ("lbf", "sure"):
        m = create_method(name)
        true = smooth_error(relmse_map(m.denoise(bufs), ref), 2)
        rho[name] = spearman(smooth_error(m.error_estimate(bufs), 2), true)
    assert all(r > 0.3 for r in rho.values()), rho


def test_padded_wavefronts_trace_the_same_samples(mi):
    """trace_pixels pads the wavefront to a bucket size; the real samples equal an unpadded trace."""
    from lbf.datagen.renderer import _PassRunner, wavefront_bucket

    assert [wavefront_bucket(n) for n in (1, 1024, 1025, 2049, 5000)] == [1024, 1024, 2048, 3072, 5120]
    assert wavefront_bucket(3_000_000, limit=1 << 21) == 3_000_000  # one huge pixel set is never cut
    runner = _PassRunner(_cornell(mi, 16), 4, 8, 0)
    pixels = np.array([3, 17, 40, 41, 200])
    counts = np.array([2, 4, 2, 6, 2])
    mean, m2 = runner.trace_pixels(pixels, counts, 11, True, None)
    # the same wavefront without padding, through the shared tracer
    sampler = mi.load_dict({"type": "independent"})
    sampler.set_sample_count(1)
    sampler.set_samples_per_wavefront(1)
    sampler.seed(11, int(counts.sum()))
    block = np.repeat(np.arange(5, dtype=np.uint32), counts)
    s1, s2, _ = runner._trace_wavefront(sampler, mi.UInt32(pixels.astype(np.uint32)[block]), mi.UInt32(block), 5,
                                        int(counts.sum()), True, None, False)
    np.testing.assert_allclose(mean, s1 / counts[:, None], rtol=1e-6, atol=1e-9)
    assert np.abs(mean).sum() > 0 and mean.shape == (5, s1.shape[1]) and m2.shape == mean.shape


def test_chunks_cut_greedily_and_give_an_oversized_pixel_its_own_slice():
    from lbf.datagen.adaptive import _chunks

    # limit 10: [3, 4, 2] = 9, then 12 alone (over the limit), then [5, 0, 5] = 10, then [1]
    counts = np.array([3, 4, 2, 12, 5, 0, 5, 1])
    assert _chunks(counts, 10) == [slice(0, 3), slice(3, 4), slice(4, 7), slice(7, 8)]
    assert _chunks(np.array([], np.int64), 10) == [slice(0, 0)]
    assert _chunks(np.array([2, 2]), 100) == [slice(0, 2)]
