"""The oracle-θ ceiling (lbf.train.oracle): per-pixel θ fitted to the reference through the filter."""
from __future__ import annotations

import math

import numpy as np
import pytest

pytest.importorskip("torch")

from lbf.filter.config import FilterConfig  # noqa: E402
from lbf.train import oracle  # noqa: E402


@pytest.fixture
def tiny_inputs(tiny_buffers):
    """(FilterInputs, reference) of a 16x16 crop of the 32x32 synthetic scene at 8 spp."""
    from lbf.features import prepare_inputs

    buffers, ref = tiny_buffers
    return prepare_inputs(buffers).crop(8, 24, 8, 24), np.ascontiguousarray(ref.mean[8:24, 8:24])


def _fixed_theta_loss(inputs, reference, ys, xs, fcfg, theta):
    """relMSE (eps 0.01) of the filter with one θ (K,) at pixels (ys, xs), exactly (θ not floored)."""
    import torch

    from lbf.filter.torch_filter import filter_pixels, image_tensors

    img = image_tensors(inputs, torch.float32)
    th = torch.from_numpy(np.broadcast_to(theta, (ys.shape[0], theta.shape[0])).copy())
    with torch.no_grad():
        pred = filter_pixels(img, torch.from_numpy(ys), torch.from_numpy(xs), th, fcfg).numpy()
    return oracle._relmse(pred, reference[ys, xs], 0.01)


@pytest.mark.parametrize("variant, distance", [("bilateral", "linear"), ("nlm", "linear"),
                                               ("bilateral", "compressed")])
def test_oracle_loss_decreases_and_ends_below_the_fixed_theta(tiny_inputs, variant, distance):
    inputs, ref = tiny_inputs
    fcfg = FilterConfig(radius=4, variant=variant, color_distance=distance)
    ys, xs = oracle.score_pixels(4, 16, 16, 1)
    start = oracle.fixed_theta(variant)
    fit = oracle.fit_theta(inputs, ref, ys, xs, fcfg, start, oracle.FitSettings(iterations=20, lr=0.3,
                                                                                 chunk_pixels=40))
    fixed = _fixed_theta_loss(inputs, ref, ys, xs, fcfg, start)
    assert fit.history[-1] < fit.history[0]                  # Adam's path goes down
    assert fit.loss.mean() < 0.8 * fixed                      # and ends well below one θ for all pixels
    assert np.all(fit.loss <= fit.loss_start + 1e-12)         # no pixel ends above where it started
    # the reported output is the filter at the kept θ, and its loss is the reported loss
    assert math.isclose(oracle._relmse(fit.output, ref[ys, xs], 0.01), float(fit.loss.mean()), rel_tol=1e-4)
    assert fit.theta.shape == (ys.shape[0], fcfg.num_theta) and np.all(fit.theta > 0)


def test_oracle_theta_stays_in_the_networks_range(tiny_inputs):
    """θ = softplus(min(z, 10)) as lbf.model outputs it: never above softplus(10), never 0."""
    inputs, ref = tiny_inputs
    ys, xs = oracle.score_pixels(4, 16, 16, 4)
    fit = oracle.fit_theta(inputs, ref, ys, xs, FilterConfig(radius=2), np.full(6, 9.9, np.float32),
                           oracle.FitSettings(iterations=5, lr=2.0))
    assert np.all(fit.theta > 0) and np.all(fit.theta <= math.log1p(math.exp(10.0)) + 1e-4)


def test_score_pixels_is_the_strided_grid_inside_the_border():
    ys, xs = oracle.score_pixels(2, 9, 8, 3)
    assert ys.tolist() == [2, 2, 5, 5] and xs.tolist() == [2, 5, 2, 5]
    with pytest.raises(oracle.UsageError, match="border"):
        oracle.score_pixels(4, 8, 8, 1)


def test_summary_table_gives_the_geometric_mean_of_ratios_to_oidn():
    rows = [{"scene": s, "spp": 4, "method": m, "relmse_b": v}
            for s, m, v in [("a", "oidn", 0.01), ("a", "lbf", 0.02), ("b", "oidn", 0.04), ("b", "lbf", 0.02)]]
    text = oracle.summary_markdown(rows, "relmse_b", methods=("lbf", "oidn"))
    # ratios 2 and 0.5: geometric mean 1
    assert "| geo-mean ratio to oidn | 1.000 (2) | 1.000 (2) |" in text
    assert "| a | 0.0200 | 0.0100 |" in text


def test_config_refuses_bad_values():
    with pytest.raises(oracle.UsageError, match="--stride"):
        oracle.OracleConfig(stride=0).validate()
    with pytest.raises(oracle.UsageError, match="--variants"):
        oracle.OracleConfig(variants=("box",)).validate()


def test_apply_theta_reproduces_the_fitted_output(tiny_inputs):
    inputs, ref = tiny_inputs
    fcfg = FilterConfig(radius=3, variant="nlm")
    ys, xs = oracle.score_pixels(3, 16, 16, 2)
    fit = oracle.fit_theta(inputs, ref, ys, xs, fcfg, oracle.fixed_theta("nlm"),
                           oracle.FitSettings(iterations=4, lr=0.3))
    out = oracle.apply_theta(inputs, ys, xs, fit.theta, fcfg, chunk_pixels=7)
    np.testing.assert_allclose(out, fit.output, rtol=1e-5, atol=1e-7)


def test_second_input_scores_every_method_on_the_other_realisation(tmp_path):
    """With the same dataset as its own 'second realisation' every relmse_x equals relmse_a (same θ, same
    input); another dataset's scenes are refused by seed."""
    from lbf.synthetic import write_synthetic_dataset

    data = tmp_path / "d"
    write_synthetic_dataset(data, scenes=1, size=24, spp_levels=(4,))
    cfg = oracle.OracleConfig(data=str(data), out=str(tmp_path / "o"), spp=(4,), variants=("bilateral",),
                              iterations=2, radius=2, border=4, stride=4, second_input=str(data), progress=False)
    rows = oracle.run(cfg)
    assert {r["method"] for r in rows} == {"noisy", "cbf", "lbf", "oidn", "oracle-bilateral"}
    for r in rows:
        assert r["relmse_x"] != "" and math.isclose(float(r["relmse_x"]), float(r["relmse_a"]), rel_tol=1e-5)
    other = tmp_path / "e"
    write_synthetic_dataset(other, scenes=1, size=24, spp_levels=(4,), seed=5)
    with pytest.raises(oracle.UsageError, match="--second-input"):
        oracle.run(oracle.OracleConfig(**{**cfg.__dict__, "out": str(tmp_path / "o2"), "second_input": str(other)}))


def test_joint_fit_over_realisations_is_the_mean_loss(tiny_inputs):
    from dataclasses import replace

    inputs, ref = tiny_inputs
    fcfg = FilterConfig(radius=3)
    ys, xs = oracle.score_pixels(3, 16, 16, 3)
    settings = oracle.FitSettings(iterations=3, lr=0.3)
    start = oracle.fixed_theta("bilateral")
    one = oracle.fit_theta(inputs, ref, ys, xs, fcfg, start, settings)
    twice = oracle.fit_theta([inputs, inputs], ref, ys, xs, fcfg, start, settings)
    np.testing.assert_allclose(twice.theta, one.theta, rtol=1e-6)  # the same problem, the same path
    rng = np.random.default_rng(5)
    other = replace(inputs, color=(inputs.color * (1 + 0.3 * rng.standard_normal(inputs.color.shape))).astype(np.float32))
    other_alone = oracle.fit_theta(other, ref, ys, xs, fcfg, start, oracle.FitSettings(iterations=0))
    joint = oracle.fit_theta([inputs, other], ref, ys, xs, fcfg, start, settings)
    # the starting loss of the joint fit is the mean of the two inputs' starting losses
    np.testing.assert_allclose(joint.loss_start, (one.loss_start + other_alone.loss_start) / 2, rtol=1e-5)
    np.testing.assert_allclose(joint.output, oracle.apply_theta(inputs, ys, xs, joint.theta, fcfg), rtol=1e-5,
                               atol=1e-7)  # the output is the first realisation's
