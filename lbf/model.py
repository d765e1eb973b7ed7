"""LBFNet: the per-pixel MLP mapping 36 secondary features to the filter parameters θ."""
from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np
import torch
from torch import nn

from lbf import channels as ch

#: Caps of the released LBF code: sigmoid input clamped to [-10, 80], softplus input to <= 10.
SIGMOID_CLAMP = (-10.0, 80.0)
SOFTPLUS_CAP = 10.0
#: Added to the feature standard deviation when standardising, z = (v − μ)/(σ + STD_EPS).
STD_EPS = 1e-6
#: A feature whose training standard deviation is at most this fraction of its mean's magnitude (or 0) was
#: constant over the training images (e.g. the sampling rate 1/spp of a single-spp dataset; float32 holds
#: ~7 digits, so a smaller spread is rounding): it is standardised to 0 instead of divided by STD_EPS.
#: Its weights never saw a non-zero input, and (v − μ)/1e-6 of another value would saturate every hidden
#: unit; folding 1/1e-6 into the exported first layer would also cost the export its float32 accuracy.
CONSTANT_FEATURE_REL_STD = 1e-6

#: The untrained net outputs filter.config.TYPICAL_THETA (at the training-mean input), so it already
#: filters sensibly; values below this floor (world: 0) start at the floor, as softplus never reaches 0.
INITIAL_THETA_FLOOR = 1e-3


def _inverse_softplus(y: float) -> float:
    return y + math.log(-math.expm1(-y))


def _as_buffer(values: Any, n: int, default: float, name: str) -> torch.Tensor:
    if values is None:
        return torch.full((n,), default, dtype=torch.float32)
    t = torch.as_tensor(np.asarray(values, dtype=np.float32)).reshape(-1)
    if t.shape[0] != n:
        raise ValueError(f"{name} has {t.shape[0]} values, expected {n}")
    if not torch.isfinite(t).all():
        raise ValueError(f"{name} holds NaN/Inf")
    return t.clone()


class LBFNet(nn.Module):
    """MLP 36 → hidden (sigmoid) → K (softplus, plus ``theta_floor`` when given), input standardisation inside.

    forward(raw_secondary (N, n_inputs) float) -> theta (N, n_outputs), every value > 0, order
    channels.THETA_NAMES (+ ``extra_theta``: the name of output 7, default THETA_NLM_COLOR, or the names of
    outputs 7, 8, …; they only set the initial biases and are not stored). ``feature_mean``/``feature_std``
    (n_inputs,) are stored as buffers (saved with the state dict); defaults 0 and 1.
    """

    def __init__(self, n_inputs: int = 36, hidden: Sequence[int] = (10,), n_outputs: int = 6,
                 feature_mean: Any = None, feature_std: Any = None, extra_theta: str | Sequence[str] | None = None,
                 theta_floor: Sequence[float] | None = None) -> None:
        super().__init__()
        #: Names of the outputs after the 6 of THETA_NAMES (each starts at its TYPICAL_THETA): THETA_NLM_COLOR
        #: unless given.
        self.extra_theta_names: tuple[str, ...] = (
            (ch.THETA_NLM_COLOR,) if extra_theta is None
            else (str(extra_theta),) if isinstance(extra_theta, str) else tuple(str(n) for n in extra_theta))
        hidden = tuple(int(h) for h in hidden)
        if n_inputs < 1 or n_outputs < 1 or any(h < 1 for h in hidden):
            raise ValueError(f"layer sizes must be >= 1: n_inputs={n_inputs}, hidden={hidden}, n_outputs={n_outputs}")
        self.init_kwargs: dict[str, Any] = {"n_inputs": int(n_inputs), "hidden": list(hidden),
                                            "n_outputs": int(n_outputs)}
        floor = _as_buffer(theta_floor, int(n_outputs), 0.0, "theta_floor")
        if (floor < 0).any():
            raise ValueError(f"theta_floor {floor.tolist()} has negative values")
        #: θ = floor + softplus(·): a lower bound per output; only models built with one store it, so the
        #: graph (and the bits) of every other model are unchanged
        self.has_theta_floor = bool((floor > 0).any())
        if self.has_theta_floor:
            self.init_kwargs["theta_floor"] = [float(v) for v in np.asarray(theta_floor, dtype=np.float64).reshape(-1)]
        self.register_buffer("theta_floor", floor, persistent=False)
        self.register_buffer("feature_mean", _as_buffer(feature_mean, n_inputs, 0.0, "feature_mean"))
        std = _as_buffer(feature_std, n_inputs, 1.0, "feature_std")
        if (std < 0).any():
            raise ValueError("feature_std has negative values")
        self.register_buffer("feature_std", std)
        sizes = (int(n_inputs),) + hidden
        self.hidden_layers = nn.ModuleList(nn.Linear(a, b) for a, b in zip(sizes[:-1], sizes[1:]))
        self.output = nn.Linear(sizes[-1], int(n_outputs))
        self._init_output()

    def _init_output(self) -> None:
        from lbf.filter.config import TYPICAL_THETA

        names = ch.THETA_NAMES + self.extra_theta_names
        with torch.no_grad():
            # Small output weights: θ starts near TYPICAL_THETA and the hidden layer steers it from there.
            self.output.weight.mul_(0.1)
            for k in range(self.output.out_features):
                target = max(TYPICAL_THETA[names[k]], INITIAL_THETA_FLOOR) if k < len(names) else 0.1
                # with a floor, the softplus part starts at what the floor leaves of the typical value
                target = max(target - float(self.theta_floor[k]), INITIAL_THETA_FLOOR)
                self.output.bias[k] = _inverse_softplus(target)

    def constant_features(self) -> torch.Tensor:
        """(n_inputs,) bool: features that were constant over the training images (CONSTANT_FEATURE_REL_STD)."""
        return self.feature_std <= CONSTANT_FEATURE_REL_STD * self.feature_mean.abs()

    def standardise(self, raw: torch.Tensor) -> torch.Tensor:
        """z = (v − μ)/(σ + 1e-6), (N, n_inputs); 0 for the constant features (constant_features)."""
        z = (raw - self.feature_mean) / (self.feature_std + STD_EPS)
        const = self.constant_features()
        return torch.where(const, torch.zeros((), dtype=z.dtype), z) if bool(const.any()) else z

    def forward(self, raw_secondary: torch.Tensor) -> torch.Tensor:
        x = self.standardise(raw_secondary.to(self.feature_mean.dtype))
        for layer in self.hidden_layers:
            x = torch.sigmoid(layer(x).clamp(*SIGMOID_CLAMP))
        theta = nn.functional.softplus(self.output(x).clamp(max=SOFTPLUS_CAP))
        return theta + self.theta_floor if self.has_theta_floor else theta

    def set_standardisation(self, mean: Any, std: Any) -> None:
        """Replace the stored standardisation (e.g. with training-set statistics)."""
        n = self.init_kwargs["n_inputs"]
        self.feature_mean.copy_(_as_buffer(mean, n, 0.0, "feature_mean"))
        self.feature_std.copy_(_as_buffer(std, n, 1.0, "feature_std"))

    def to_checkpoint(self) -> dict[str, Any]:
        """{'class', 'init_kwargs', 'state_dict'}: everything from_checkpoint needs (torch.save-able)."""
        return {"class": "LBFNet", "init_kwargs": dict(self.init_kwargs),
                "state_dict": {k: v.detach().cpu().clone() for k, v in self.state_dict().items()}}

    @classmethod
    def from_checkpoint(cls, checkpoint: dict[str, Any]) -> "LBFNet":
        """Rebuild a net from to_checkpoint()'s dict (weights and standardisation included)."""
        if checkpoint.get("class") != "LBFNet" or "init_kwargs" not in checkpoint or "state_dict" not in checkpoint:
            raise ValueError("not an LBFNet checkpoint (needs class='LBFNet', init_kwargs, state_dict)")
        net = cls(**checkpoint["init_kwargs"])
        net.load_state_dict(checkpoint["state_dict"])
        return net
