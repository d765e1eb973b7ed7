"""LBFNet: shapes, standardisation, caps, checkpoint round trip."""
from __future__ import annotations

import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from lbf.filter.config import TYPICAL_THETA  # noqa: E402
from lbf.model import INITIAL_THETA_FLOOR, LBFNet  # noqa: E402


def test_shapes_and_positive_outputs():
    torch.manual_seed(0)
    net = LBFNet()
    out = net(torch.randn(17, 36) * 100)
    assert out.shape == (17, 6)
    assert torch.all(out > 0)
    net7 = LBFNet(hidden=(8, 5), n_outputs=7)
    assert net7(torch.randn(3, 36)).shape == (3, 7)


def test_initial_output_near_typical_theta():
    torch.manual_seed(0)
    net = LBFNet()
    theta = net(torch.zeros(4, 36))
    expect = torch.tensor([max(TYPICAL_THETA[k], INITIAL_THETA_FLOOR)
                           for k in ("spatial", "world", "normal", "texture1", "texture2", "visibility")])
    # output weights are scaled by 0.1 so the hidden layer moves θ by at most ~30% at init
    assert torch.all((theta / expect - 1).abs() < 0.5)


def test_standardisation_by_hand():
    """With a single linear path the standardised input can be read back exactly."""
    mean = np.arange(36, dtype=np.float32)
    std = np.full(36, 2.0, np.float32)
    net = LBFNet(feature_mean=mean, feature_std=std)
    x = torch.from_numpy(mean + 4.0).reshape(1, 36)
    z = net.standardise(x)
    np.testing.assert_allclose(z.numpy(), 4.0 / (2.0 + 1e-6), rtol=1e-6)


def test_features_constant_in_training_standardise_to_zero():
    """A feature with training std 0 (e.g. the sampling rate of a single-spp dataset) is ignored, whatever its
    value at inference; the others keep (v − μ)/(σ + 1e-6)."""
    mean = np.full(36, 1.0, np.float32)
    mean[30] = 0.25  # 1/spp of a 4-spp-only training set
    std = np.full(36, 2.0, np.float32)
    std[30] = 0.0
    std[5] = 1e-8 * 1.0  # below 1e-6 of its mean: rounding noise of a constant, also ignored
    net = LBFNet(feature_mean=mean, feature_std=std)
    assert net.constant_features().nonzero().flatten().tolist() == [5, 30]
    x = torch.from_numpy(mean + 4.0).reshape(1, 36)
    x[0, 30] = 0.125  # an 8-spp input: without the rule z = -125000, every hidden unit saturated
    z = net.standardise(x).numpy()[0]
    assert z[30] == 0.0 and z[5] == 0.0
    np.testing.assert_allclose(np.delete(z, [5, 30]), 4.0 / (2.0 + 1e-6), rtol=1e-6)
    # a feature whose std is small in absolute terms but not relative to its mean still counts
    small = LBFNet(feature_mean=np.zeros(36, np.float32), feature_std=np.full(36, 1e-3, np.float32))
    assert not small.constant_features().any()


def test_caps():
    net = LBFNet(n_inputs=1, hidden=(1,), n_outputs=1)
    with torch.no_grad():
        net.hidden_layers[0].weight.fill_(1.0)
        net.hidden_layers[0].bias.fill_(0.0)
        net.output.weight.fill_(100.0)
        net.output.bias.fill_(0.0)
    # hidden sigmoid(≈1)·100 = 100 > 10: softplus input capped at 10
    out = net(torch.tensor([[1000.0]]))
    assert out.item() == pytest.approx(math.log1p(math.exp(10.0)), rel=1e-6)
    # sigmoid input clamped at -10 for a very negative input: softplus(100·sigmoid(−10))
    out = net(torch.tensor([[-1e6]]))
    s = 1 / (1 + math.exp(10.0))
    assert out.item() == pytest.approx(math.log1p(math.exp(100 * s)), rel=1e-5)


def test_checkpoint_round_trip(tmp_path):
    torch.manual_seed(1)
    net = LBFNet(hidden=(6, 4), n_outputs=7, feature_mean=np.ones(36), feature_std=np.full(36, 3.0))
    path = tmp_path / "net.pt"
    torch.save(net.to_checkpoint(), path)
    back = LBFNet.from_checkpoint(torch.load(path))
    x = torch.randn(5, 36)
    assert back.init_kwargs == {"n_inputs": 36, "hidden": [6, 4], "n_outputs": 7}
    assert torch.equal(back(x), net(x))
    assert torch.equal(back.feature_std, net.feature_std)
    with pytest.raises(ValueError):
        LBFNet.from_checkpoint({"state_dict": {}})


def test_theta_floor_bounds_the_output_and_keeps_the_initial_value():
    """theta = floor + softplus(.): never below the floor, however negative the pre-activation; the untrained net
    still starts near the typical value (the softplus part starts at typical - floor); the floor travels with
    the checkpoint and a net without one keeps its old init_kwargs."""
    torch.manual_seed(0)
    floor = [0.0] * 6 + [0.25]
    net = LBFNet(n_outputs=7, extra_theta="color_weight", theta_floor=floor)
    assert net.init_kwargs["theta_floor"] == floor
    with torch.no_grad():
        net.output.bias[6] = -50.0  # softplus(-50) ~ 2e-22: theta is the floor
    x = torch.randn(64, 36) * 10
    theta = net(x)
    assert torch.all(theta[:, 6] >= 0.25) and theta[:, 6].min().item() == pytest.approx(0.25, abs=1e-6)
    back = LBFNet.from_checkpoint(net.to_checkpoint())
    assert torch.equal(back(x), theta)
    fresh = LBFNet(n_outputs=7, extra_theta="color_weight", theta_floor=floor)
    start = fresh(torch.zeros(4, 36))[:, 6]
    assert torch.all((start / TYPICAL_THETA["color_weight"] - 1).abs() < 0.5)  # typical 1.0, as without a floor
    assert "theta_floor" not in LBFNet(n_outputs=7).init_kwargs
    assert "theta_floor" not in LBFNet(n_outputs=7, theta_floor=[0.0] * 7).init_kwargs
    with pytest.raises(ValueError, match="negative"):
        LBFNet(n_outputs=7, theta_floor=[0.0] * 6 + [-0.1])
    with pytest.raises(ValueError, match="6 values, expected 7"):
        LBFNet(n_outputs=7, theta_floor=[0.1] * 6)


def test_bad_standardisation_rejected():
    with pytest.raises(ValueError):
        LBFNet(feature_mean=np.zeros(5))
