"""A firefly whose mean survives the colour-spike test must not be spread by the filter (issue 12, step 5).

Reproduction of the rising-error case in miniature: a bright, noise-free highlight inflates the
55x55 window's sigma, so the 10-sigma test on the colour *mean* lets a firefly beside it through;
its variance stays huge, the bilateral colour term divides by it, and every neighbour averages the
firefly in. The variance-spike test (lbf.features.spikes.remove_variance_spikes_planar) replaces
that variance by its 3x3 median: the firefly is then rejected as a neighbour and, isolated, removed
by the post-filter spike test.
"""
from __future__ import annotations

import numpy as np

from lbf import channels as ch
from lbf.buffers import buffers_from_arrays
from lbf.features.spikes import color_spike_mask, remove_variance_spikes_planar
from lbf.stats import stats_from_samples

BACKGROUND = 0.05
FIREFLY = (24, 20)


def _firefly_buffers(rng: np.random.Generator, spp: int = 8):
    """40x40 buffers: dark diffuse background with mild noise, a 6x6 noise-free highlight (3.0) in a
    corner and one firefly sample (8.0 in every channel) at FIREFLY; flat features."""
    h = w = 40
    col = BACKGROUND * (1.0 + 0.3 * rng.standard_normal((h, w, spp, 3)))
    col[2:8, 2:8] = 3.0
    col[FIREFLY[0], FIREFLY[1]] = BACKGROUND
    col[FIREFLY[0], FIREFLY[1], 0] = 8.0  # one path that found the light: mean 1.0 at 8 spp
    clean = {ch.SCREEN: np.stack(np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5), -1),
             ch.WORLD: np.zeros((h, w, 3)), ch.NORMAL: np.broadcast_to([0.0, 0.0, 1.0], (h, w, 3)),
             ch.TEXTURE1: np.full((h, w, 3), 0.5), ch.TEXTURE2: np.full((h, w, 3), 0.5),
             ch.VISIBILITY: np.ones((h, w, 1))}
    arrays = {}
    for f, val in clean.items():
        s = np.repeat(np.asarray(val, np.float64)[:, :, None, :], spp, axis=2)
        for stat, arr in stats_from_samples(s.astype(np.float32)).items():
            arrays[f"{f}.{stat}"] = arr
    for stat, arr in stats_from_samples(col.astype(np.float32)).items():
        arrays[f"{ch.COLOR}.{stat}"] = arr
    return buffers_from_arrays(arrays, spp)


def test_the_firefly_passes_the_mean_test_but_not_the_variance_test(rng):
    from lbf.features import prepare_inputs

    buffers = _firefly_buffers(rng)
    assert not color_spike_mask(buffers.color)[FIREFLY]        # the highlight hides it from the mean test
    inputs = prepare_inputs(buffers)
    # its variance is now the 3x3 median's, the size of its neighbours' (was ~10^4 x larger)
    around = np.delete(inputs.color_var[FIREFLY[0] - 1:FIREFLY[0] + 2, FIREFLY[1] - 1:FIREFLY[1] + 2, 0].ravel(), 4)
    assert inputs.color_var[FIREFLY][0] <= around.max()


def test_a_surviving_firefly_is_not_spread_over_its_neighbours(rng):
    from lbf.inference.method import FixedThetaDenoiser

    out = FixedThetaDenoiser().denoise(_firefly_buffers(rng))
    y, x = FIREFLY
    ring = out[y - 3:y + 4, x - 3:x + 4, 0]
    # without the variance test: 1.12x the background on the 7x7 block and at the firefly itself
    assert abs(float(ring.mean()) / BACKGROUND - 1.0) < 0.05
    assert abs(float(out[y, x, 0]) / BACKGROUND - 1.0) < 0.05


def test_variance_spikes_are_replaced_by_the_median_of_the_raw_variance(rng):
    raw = (0.01 + 0.001 * rng.random((3, 40, 44))).astype(np.float32)
    raw[:, 20, 21] = [100.0, 0.01, 0.01]
    given = raw * 2.0                         # stands for the variance after the colour-mean test
    out, mask = remove_variance_spikes_planar(raw, given)
    assert mask.sum() == 1 and mask[20, 21]
    np.testing.assert_allclose(out[:, 20, 21], np.median(raw[:, 19:22, 20:23], axis=(1, 2)), rtol=1e-6)
    keep = ~mask
    np.testing.assert_array_equal(out[:, keep], given[:, keep])   # elsewhere the given variance is kept
