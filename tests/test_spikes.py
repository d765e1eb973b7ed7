"""Spike removal before (colour, 55x55 / 10 sigma) and after (8 neighbours / 2 sigma) filtering."""
from __future__ import annotations

import numpy as np
import pytest

from lbf.features.spikes import color_spike_mask, remove_color_spikes, remove_output_spikes


def _ramp(h: int = 9, w: int = 9) -> np.ndarray:
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    return np.stack([0.1 * x, 0.05 * y + 0.2, 0.02 * (x + y) + 0.5], -1).astype(np.float32)


def test_output_spikes_leave_smooth_images_alone():
    ramp = _ramp()
    np.testing.assert_array_equal(remove_output_spikes(ramp), ramp)  # centre == mean of its neighbours
    const = np.full((6, 7, 3), 0.25, np.float32)
    np.testing.assert_array_equal(remove_output_spikes(const), const)


def test_output_spike_is_replaced_by_its_3x3_median():
    img = _ramp()
    img[4, 4, 1] = 5.0  # green spike; the other channels are untouched ramp values
    out = remove_output_spikes(img)
    # median of the 3x3 green window: 8 ramp values 0.2 + 0.05*{3,3,3,4,4,5,5,5} and the spike -> 0.2 + 0.05*4
    np.testing.assert_allclose(out[4, 4], [0.4, 0.4, 0.66], rtol=1e-6)
    # a neighbour has the spike among its own neighbours (large sigma): left alone
    np.testing.assert_array_equal(out[3, 3], img[3, 3])
    np.testing.assert_array_equal(out[0, 0], img[0, 0])


def test_output_spike_threshold_is_two_sigma_of_the_neighbours():
    base = np.zeros((3, 3, 1), np.float32)
    base[0, :, 0] = [1, -1, 1]
    base[2, :, 0] = [-1, 1, -1]
    base[1, 0, 0], base[1, 2, 0] = 1, -1  # 8 neighbours +-1: mean 0, population sigma 1
    below, above = base.copy(), base.copy()
    below[1, 1, 0] = 1.9
    above[1, 1, 0] = 2.1
    assert remove_output_spikes(below)[1, 1, 0] == pytest.approx(1.9)
    assert remove_output_spikes(above)[1, 1, 0] == pytest.approx(1.0)  # median of {-1 x4, 1 x4, 2.1}


def test_output_spike_at_an_edge_uses_the_truncated_median():
    img = np.zeros((4, 5, 3), np.float32)
    img[0, 1:4, :] = [[1.0], [0.0], [2.0]]
    img[1, 1:4, :] = [[3.0], [1.0], [1.0]]
    img[0, 2, :] = 100.0
    out = remove_output_spikes(img)
    # 2x3 edge window {1, 100, 2, 3, 1, 1}: even count -> mean of the middle two (1, 2) = 1.5
    np.testing.assert_allclose(out[0, 2], 1.5)
    # corners have 3 neighbours only and are never flagged
    img[0, 0, :] = 100.0
    np.testing.assert_array_equal(remove_output_spikes(img)[0, 0], 100.0)


def _spike_window(rng, h=60, w=60):
    c = (1.0 + 0.1 * rng.standard_normal((h, w, 3))).astype(np.float32)
    return c


def test_color_spike_threshold_is_ten_sigma_of_the_window_without_centre(rng):
    c = _spike_window(rng)
    y, x = 30, 30
    win = c[y - 27:y + 28, x - 27:x + 28, 0].astype(np.float64).ravel()
    win = np.delete(win, 27 * 55 + 27)  # exclude the centre
    mu, sigma = win.mean(), win.std()  # population std
    below, above = c.copy(), c.copy()
    below[y, x, 0] = mu + 9.5 * sigma
    above[y, x, 0] = mu + 10.5 * sigma
    assert not color_spike_mask(below)[y, x]
    assert color_spike_mask(above)[y, x]


def test_color_spike_replaces_colour_and_variance_by_medians(rng):
    c = _spike_window(rng, 40, 44)
    var = (0.01 + 0.001 * rng.random(c.shape)).astype(np.float32)
    c[20, 21] = [50.0, 1.0, 1.0]  # a red firefly
    var[20, 21] = [100.0, 0.01, 0.01]
    out_c, out_v, mask = remove_color_spikes(c, var)
    assert mask.sum() == 1 and mask[20, 21]
    np.testing.assert_allclose(out_c[20, 21], np.median(c[19:22, 20:23], axis=(0, 1)), rtol=1e-6)
    np.testing.assert_allclose(out_v[20, 21], np.median(var[19:22, 20:23], axis=(0, 1)), rtol=1e-6)
    keep = ~mask
    np.testing.assert_array_equal(out_c[keep], c[keep])
    np.testing.assert_array_equal(out_v[keep], var[keep])


def test_color_spikes_leave_noise_alone(rng):
    c = _spike_window(rng, 48, 48)
    assert not color_spike_mask(c).any()
    const = np.full((30, 30, 3), 0.7, np.float32)
    assert not color_spike_mask(const).any()
