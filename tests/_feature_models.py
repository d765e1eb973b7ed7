"""A small untrained LBF checkpoint for a feature config with extra network inputs (colour or context
features), shared by the tests that export it and denoise with it."""
from __future__ import annotations

import dataclasses

import pytest


def extra_input_checkpoint(radius: int = 5, **train_flags):
    """(checkpoint dict, FilterConfig) of an LBFNet with hidden (4,) for TrainConfig(radius, **train_flags);
    the weights of every input after the paper's 36 are raised, so a dropped or shuffled extra feature
    changes θ."""
    torch = pytest.importorskip("torch")
    from lbf.config import config_to_dict
    from lbf.model import LBFNet
    from lbf.train.config import TrainConfig
    from lbf.train.loop import filter_config_of

    tcfg = TrainConfig(radius=radius, **train_flags)
    fcfg = filter_config_of(tcfg)
    names = tcfg.feature_config().feature_names
    torch.manual_seed(0)
    net = LBFNet(n_inputs=len(names), hidden=(4,), n_outputs=fcfg.num_theta)
    with torch.no_grad():
        net.hidden_layers[0].weight[:, 36:] += 0.5
    return {**net.to_checkpoint(), "filter_config": dataclasses.asdict(fcfg),
            "feature_config": dataclasses.asdict(tcfg.feature_config()),
            "feature_names": list(names), "theta_names": list(fcfg.theta_names),
            "train_config": config_to_dict(tcfg)}, fcfg
